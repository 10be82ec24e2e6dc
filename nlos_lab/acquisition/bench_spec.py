"""What bench to open, as data: the simulated rig, the rig a partial scan file was started on, or real devices.

The composition root opens a bench from one of these (:func:`nlos_lab.app.bench.open_bench`), and every face
describes its bench with them: the command line, the scripting API, the window. Each checks its own fields when
it is made, so a request that cannot be opened is refused, with what is wrong, before any device is started.

* :class:`SimRigSpec`: the simulated GD-2 and SC-1 on the simulated rig (scene, seed, camera size, noise);
* :class:`ResumedRigSpec`: exactly the simulated rig a partial scan file records (its scene, seed, pixels,
  time rows and noise), to finish it;
* :class:`RealBenchSpec`: real devices by address, and the bench's measured geometry from exactly one source:
  a bench description file, an earlier scan file of this bench, or the values themselves.

Only the model and the bench-file format here (no device, no sequencer): the simulators build their rig from a
:class:`SimRigSpec` too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nlos_lab.cli_checks import check_seed
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS, DEFAULT_SCENE, DEFAULT_SEED
from nlos_lab.io.benchfile import BenchDescription
from nlos_lab.noise import NoiseModel
from nlos_lab.scenes import Scene

TRANSPORTS = ("pty", "tcp")
"""How the simulated GD-2 is reached: its pseudo-terminal, or its TCP socket (``socket://127.0.0.1:PORT``)."""
PIXEL_RANGE = (1, 65535)
BIN_RANGE = (8, 65535)
"""Camera pixels and time rows a simulated SC-1 can have (16-bit frame dimensions; the calibration spot needs
a few rows before the scene's light)."""


def _check_transport(transport: str) -> None:
    if transport not in TRANSPORTS:
        raise InvalidParameterError(f"transport must be 'pty' or 'tcp', got {transport!r}")


def check_camera_size(n_pixels, n_bins, *, pixels_name: str = "n_pixels", bins_name: str = "n_bins") -> None:
    """The simulated camera's pixels P and time rows T, each an integer in its range."""
    for name, value, (lo, hi) in ((pixels_name, n_pixels, PIXEL_RANGE), (bins_name, n_bins, BIN_RANGE)):
        if isinstance(value, bool) or int(value) != value or not lo <= value <= hi:
            raise InvalidParameterError(f"{name} must be an integer {lo} ... {hi}, got {value!r}")


@dataclass(frozen=True)
class SimRigSpec:
    """The simulated rig: ``scene`` (a scene name, an .obj/.ply mesh path in metres, or a Scene) behind the
    paper's wall, noise drawn from ``seed``, an SC-1 of ``n_pixels`` x ``n_bins``, the noise model ``noise``
    (None: the default), devices answering at once unless ``realistic_timing``, the GD-2 reached over
    ``transport`` ("pty" or "tcp")."""

    scene: str | Scene = DEFAULT_SCENE
    seed: int = DEFAULT_SEED
    n_pixels: int = DEFAULT_PIXELS
    n_bins: int = DEFAULT_BINS
    noise: NoiseModel | None = None
    realistic_timing: bool = False
    transport: str = "pty"

    def __post_init__(self):
        if not isinstance(self.scene, str | Scene) or (isinstance(self.scene, str) and not self.scene.strip()):
            raise InvalidParameterError(f"scene must be a scene name, a mesh path or a Scene, got {self.scene!r}")
        check_seed(self.seed)
        check_camera_size(self.n_pixels, self.n_bins)
        _check_transport(self.transport)


@dataclass(frozen=True)
class ResumedRigSpec:
    """The simulated rig the partial scan file ``scan`` was started on (its recorded scene, seed and rig), to
    finish it; a file recorded on a real bench is refused when the bench is opened."""

    scan: str | Path
    realistic_timing: bool = False
    transport: str = "pty"

    def __post_init__(self):
        if not isinstance(self.scan, str | Path) or not str(self.scan).strip():
            raise InvalidParameterError(f"scan must be the path of a partial scan file, got {self.scan!r}")
        _check_transport(self.transport)


@dataclass(frozen=True)
class RealBenchSpec:
    """Real devices: ``galvo`` (a pyserial port or URL), ``camera`` ("VID:PID[:SERIAL]" or
    ``remoteex://HOST[:PORT]``), reached on ``camera_backend`` (a pyusb backend) if given, else over the bridge
    ``camera_sim`` (HOST:PORT of ``nlos-lab sim-devices``), else ``$NLOS_SC1_SIM``, else the USB bus; and the
    bench's measured geometry from exactly one of ``bench_file`` (a bench description, TOML),
    ``geometry_scan`` (an earlier scan file of this bench) or ``geometry`` (the values).

    A real bench without a geometry source is refused: the devices cannot tell where the wall pixels are, and
    assuming the paper's nominal bench would reconstruct a real scene in the wrong place without a word."""

    galvo: str = ""
    camera: str = ""
    bench_file: str | Path | None = None
    geometry_scan: str | Path | None = None
    geometry: BenchDescription | None = None
    camera_sim: str | None = None
    camera_backend: object = None

    def __post_init__(self):
        missing = [n for n, v in (("galvo", self.galvo), ("camera", self.camera)) if not v]
        if missing:
            raise InvalidParameterError(f"a real bench needs {' and '.join(missing)} (or SimRigSpec for the "
                                        "simulated rig)")
        given = [n for n in ("bench_file", "geometry_scan", "geometry") if getattr(self, n) not in (None, "")]
        if not given:
            raise InvalidParameterError(
                "a real bench needs its measured geometry (laser and camera origins, wall pixels, time origin, "
                "calibration spot): give a bench description file (nlos-lab sim-devices --write-bench writes the "
                "simulated rig's), an earlier scan file of this bench, or the values as a BenchDescription; "
                "the paper's nominal bench is not assumed for real devices")
        if len(given) > 1:
            raise InvalidParameterError(f"give one source of the bench geometry, not {' and '.join(given)}")
        if self.geometry is not None and not isinstance(self.geometry, BenchDescription):
            raise InvalidParameterError("geometry must be a BenchDescription (geometry, time_origin_s, "
                                        f"calibration_spot[, dark_counts_per_bin]), got {type(self.geometry).__name__}")


BenchSpec = SimRigSpec | ResumedRigSpec | RealBenchSpec
"""Any bench :func:`nlos_lab.app.bench.open_bench` opens."""
