"""What bench to open, as data: the simulated rig, the rig a partial scan file was started on, or real devices.

The composition root opens a bench from one of these (:func:`nlos_lab.app.bench.open_bench`), and every face
describes its bench with them: the command line, the scripting API, the window. Each checks its own fields when
it is made, so a request that cannot be opened is refused, with what is wrong, before any device is started.

* :class:`SimRigSpec`: the simulated GD-2 and SC-1 on the simulated rig (scene, seed, camera size, noise);
* :class:`ResumedRigSpec`: exactly the simulated rig a partial scan file records (its scene, seed, pixels,
  time rows and noise), to finish it;
* :class:`RealBenchSpec`: real devices by address, and the bench's measured geometry from exactly one source:
  a bench description file, an earlier scan file of this bench, or the values themselves.
* :class:`SimConfocalSpec`: the simulated GD-2 as a confocal scanner plus a time-resolved detector by address
  (``ptu:PATH``: a recording replayed through snAPI's file device, or ``picoquant:SERIAL``).

A real bench with a time-resolved detector instead of a camera is a :class:`RealBenchSpec` with ``tcspc`` set
(``"picoquant:SERIAL"`` or ``"ptu:PATH"``): a confocal bench, whose geometry (the scanner, the time origin) comes
from the same sources.

Only the model and the bench-file format here (no device, no sequencer): the simulators build their rig from a
:class:`SimRigSpec` too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from nlos_lab.cli_checks import check_seed
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS, DEFAULT_SCENE, DEFAULT_SEED
from nlos_lab.io.benchfile import BenchDescription
from nlos_lab.noise import NoiseModel
from nlos_lab.scenes import Scene

TCSPC_SCHEMES = ("picoquant:", "ptu:")
"""How a time-resolved detector's address begins (``nlos_lab.drivers.tcspc`` parses the rest)."""
TRANSPORTS = ("pty", "tcp")
"""How the simulated GD-2 is reached: its pseudo-terminal, or its TCP socket (``socket://127.0.0.1:PORT``)."""
PIXEL_RANGE = (1, 65535)
BIN_RANGE = (8, 65535)
"""Camera pixels and time rows a simulated SC-1 can have (16-bit frame dimensions; the calibration spot needs
a few rows before the scene's light)."""


def _check_transport(transport: str) -> None:
    if transport not in TRANSPORTS:
        raise InvalidParameterError(f"transport must be 'pty' or 'tcp', got {transport!r}")


def check_tcspc_address(address, name: str = "tcspc") -> str:
    """A time-resolved detector's address: ``picoquant:SERIAL``, ``picoquant:`` or ``ptu:PATH``."""
    if not isinstance(address, str) or not address.strip().lower().startswith(TCSPC_SCHEMES) \
            or address.strip().lower() == "ptu:":
        raise InvalidParameterError(f"{name} must be picoquant:SERIAL, picoquant: (the only unit) or ptu:PATH (a "
                                    f"PTU recording), got {address!r}")
    return address.strip()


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
    tcspc: str = ""
    """A time-resolved detector's address instead of ``camera``: a confocal bench (see the module docstring)."""

    def __post_init__(self):
        if self.camera and self.tcspc:
            raise InvalidParameterError("a bench has a camera or a time-resolved detector (tcspc), not both")
        if self.tcspc:
            check_tcspc_address(self.tcspc)
        missing = [n for n, v in (("galvo", self.galvo), ("camera or tcspc", self.camera or self.tcspc)) if not v]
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


@dataclass(frozen=True)
class SimConfocalSpec:
    """The simulated GD-2 as a confocal scanner at ``scanner_m`` (aimed at the wall's origin) plus the
    time-resolved detector at ``tcspc`` (``ptu:PATH`` replays a recording, e.g. one written by
    :mod:`nlos_lab.sim_devices.confocal_photons`, whose defaults these are): ``time_origin_s`` is the path time
    at the sync's delay 0 (minus the recording's sync delay), ``fwhm_s`` the detector's time response,
    ``scene`` the scene the recording shows (recorded in the scan file), the GD-2 reached over ``transport``."""

    tcspc: str
    scanner_m: tuple[float, float, float] = (0.0, 0.0, 0.5)
    time_origin_s: float = 0.0
    fwhm_s: float = 30e-12
    scene: str = ""
    transport: str = "pty"

    def __post_init__(self):
        check_tcspc_address(self.tcspc)
        pos = tuple(self.scanner_m) if isinstance(self.scanner_m, tuple | list) else ()
        if len(pos) != 3 or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                                    for v in pos) or pos[2] <= 0:
            raise InvalidParameterError(f"scanner_m must be (x, y, z) in metres with z > 0 (in front of the wall), "
                                        f"got {self.scanner_m!r}")
        for name, value, lo, hi in (("time_origin_s", self.time_origin_s, -1e-6, 1e-6),
                                    ("fwhm_s", self.fwhm_s, 1e-13, 1e-9)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
                raise InvalidParameterError(f"{name} must be a number {lo:g} ... {hi:g} s, got {value!r}")
        if not isinstance(self.scene, str):
            raise InvalidParameterError(f"scene must be a scene name, got {self.scene!r}")
        _check_transport(self.transport)


BenchSpec = SimRigSpec | ResumedRigSpec | RealBenchSpec | SimConfocalSpec
"""Any bench :func:`nlos_lab.app.bench.open_bench` opens."""
