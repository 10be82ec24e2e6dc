"""Open a bench: the one place that decides which galvo, which camera and which geometry a scan runs on.

Every face of the project opens its bench here: ``nlos-lab scan`` and ``nlos-lab demo``, the scripting API
(:func:`nlos_lab.app.scripting.open_bench`) and the GUI's connect buttons. Three kinds of bench:

* simulated (``sim=True``): :class:`nlos_lab.sim_devices.gd2.SimGD2` on a pseudo-terminal (or TCP) and the simulated
  SC-1 on a pyusb backend, both rendered by :class:`nlos_lab.sim_devices.rig.Rig` and driven by the REAL
  drivers (``nlos_lab.drivers.gd2.GD2Galvo`` over pyserial, ``nlos_lab.drivers.sc1.SC1Camera`` over pyusb); with
  ``resume`` exactly the rig a partial scan file was started on (its recorded scene, seed, pixels, time rows
  and noise);
* real, by ports: ``galvo`` (a pyserial port or URL) and ``camera`` ("VID:PID[:SERIAL]" or
  ``remoteex://HOST[:PORT]``), the camera reached over the simulated-USB bridge when ``camera_sim``
  (or ``$NLOS_SC1_SIM``) names one;
* and for a real bench its measured geometry, from exactly one source: a bench description file
  (``bench_file``, TOML, see :mod:`nlos_lab.io.benchfile`), an earlier scan file of this bench
  (``geometry_scan``), or the values themselves (``geometry``, ``time_origin_s``, ``calibration_spot``).
  A real bench without a geometry source is refused: the devices cannot tell where the wall pixels are,
  and assuming the paper's nominal bench would reconstruct a real scene in the wrong place without a word.

The devices are returned closed; the scan runner (or the GUI) opens them. This module imports the drivers
and the simulators, which only the composition root may do.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_lab.acquisition.sequencer import Bench, ResumeInfo, read_resume_info
from nlos_lab.cli_checks import MAX_SEED
from nlos_lab.drivers.cameras import camera_from_address
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.errors import InvalidParameterError, ProtocolFileError, ScanFileError
from nlos_lab.geometry import Setup
from nlos_lab.io.benchfile import BenchDescription, load_bench_description
from nlos_lab.noise import NoiseModel
from nlos_lab.scan import CalibrationSpot, GroundTruth
from nlos_lab.scenes import Scene, make_scene
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.serve import start_galvo_servers
from nlos_lab.sim_devices.usb_bridge import backend_from_env


@dataclass
class SimBench(Bench):
    """A Bench with handles on the simulated devices, for fault injection and ground truth."""

    rig: Rig | None = None
    sim_galvo: SimGD2 | None = None
    galvo_pty: str = ""
    galvo_tcp_port: int = 0


def open_bench(*, sim: bool = False, scene: Scene | str = "patch", seed: int = 0, transport: str = "pty",
               n_pixels: int = 672, n_bins: int = 512, noise: NoiseModel | None = None,
               realistic_timing: bool = False, resume: ResumeInfo | str | Path | None = None,
               galvo: str | None = None, camera: str | None = None, camera_sim: str | None = None,
               camera_backend=None, bench_file: str | Path | None = None, geometry_scan: str | Path | None = None,
               geometry: Setup | None = None, time_origin_s: float | None = None,
               calibration_spot: CalibrationSpot | None = None, dark_counts_per_bin: float | None = None) -> Bench:
    """The bench a scan runs on (devices not yet opened); see the module docstring for the three kinds.

    Simulated: ``scene``, ``seed``, ``transport`` ("pty" or "tcp"), ``n_pixels``, ``n_bins``, ``noise``,
    ``realistic_timing``; ``resume`` (a partial scan file or its :class:`~nlos_lab.acquisition.sequencer.ResumeInfo`)
    rebuilds the rig that file was started on instead. Real: ``galvo``, ``camera``, the camera's transport
    (``camera_backend`` a pyusb backend, else ``camera_sim`` HOST:PORT, else ``$NLOS_SC1_SIM``, else the USB
    bus) and one geometry source (``bench_file``, ``geometry_scan``, or ``geometry`` + ``time_origin_s`` +
    ``calibration_spot`` [+ ``dark_counts_per_bin``]).
    """
    if sim:
        real_only = [n for n, v in (("galvo", galvo), ("camera", camera), ("bench_file", bench_file),
                                    ("geometry_scan", geometry_scan), ("geometry", geometry)) if v is not None]
        if real_only:
            raise InvalidParameterError(f"{', '.join(real_only)} describe a real bench; they do not go with sim=True")
        if resume is not None:
            info = resume if isinstance(resume, ResumeInfo) else read_resume_info(resume)
            return open_sim_bench_for(info, transport=transport, realistic_timing=realistic_timing)
        return open_sim_bench(scene, seed=seed, transport=transport, n_pixels=n_pixels, n_bins=n_bins, noise=noise,
                              realistic_timing=realistic_timing)
    missing = [n for n, v in (("galvo", galvo), ("camera", camera)) if not v]
    if missing:
        raise InvalidParameterError(f"a real bench needs {' and '.join(missing)} (or pass sim=True for the "
                                    "simulated rig)")
    where = real_geometry(bench_file=bench_file, geometry_scan=geometry_scan, geometry=geometry,
                          time_origin_s=time_origin_s, calibration_spot=calibration_spot,
                          dark_counts_per_bin=dark_counts_per_bin)
    own_backend = camera_backend is None
    backend = camera_bridge(camera_sim) if own_backend else camera_backend
    try:
        cam = camera_from_address(camera, backend=backend)
        gal = GD2Galvo(galvo)
    except BaseException:
        if own_backend and backend is not None:
            backend.close()
        raise
    bench = Bench(gal, cam, where.geometry, float(where.time_origin_s), where.calibration_spot,
                  where.dark_counts_per_bin)
    if own_backend and backend is not None:
        bench.close_hooks.append(backend.close)      # the bridge's sockets
    return bench


def camera_bridge(camera_sim: str | None = None):
    """How a real-bench camera is reached: the bridge to the SC-1 of ``nlos-lab sim-devices`` at
    ``camera_sim`` (HOST:PORT), else at ``$NLOS_SC1_SIM``; None when neither is set (the USB bus). The
    caller closes a bridge it got."""
    return backend_from_env(camera_sim)


def real_geometry(*, bench_file=None, geometry_scan=None, geometry: Setup | None = None,
                  time_origin_s: float | None = None, calibration_spot: CalibrationSpot | None = None,
                  dark_counts_per_bin: float | None = None) -> BenchDescription:
    """A real bench's geometry from exactly one source; none, or more than one, is refused."""
    given = [n for n, v in (("bench_file", bench_file), ("geometry_scan", geometry_scan)) if v]
    values = {"geometry": geometry, "time_origin_s": time_origin_s, "calibration_spot": calibration_spot}
    if any(v is not None for v in values.values()):
        given.append("geometry")
    if not given:
        raise InvalidParameterError(
            "a real bench needs its measured geometry (laser and camera origins, wall pixels, time origin, "
            "calibration spot): give a bench description file (nlos-lab sim-devices --write-bench writes the "
            "simulated rig's), an earlier scan file of this bench, or geometry, time_origin_s and "
            "calibration_spot; the paper's nominal bench is not assumed for real devices")
    if len(given) > 1:
        raise InvalidParameterError(f"give one source of the bench geometry, not {' and '.join(given)}")
    if bench_file:
        return load_bench_description(bench_file)
    if geometry_scan:
        return geometry_from_scan(geometry_scan)
    lacking = [n for n, v in values.items() if v is None]
    if lacking:
        raise InvalidParameterError(f"a real bench's geometry also needs {', '.join(lacking)}")
    return BenchDescription(geometry, float(time_origin_s), calibration_spot, dark_counts_per_bin, source="given")


def geometry_from_scan(path) -> BenchDescription:
    """Geometry, calibration spot and time origin of the bench that recorded the scan file ``path``."""
    from nlos_lab.acquisition.protocols import parse_protocol
    from nlos_lab.io.scanfile import read_scan

    scan = read_scan(path)
    if scan.calibration_spot is None:
        raise ScanFileError(f"{path} holds no calibration spot; pick a scan recorded on this bench")
    delay = 0.0
    try:  # the trigger delay the file was recorded with (files written by `nlos-lab simulate` store none)
        delay = parse_protocol(scan.protocol, origin=f"{path} (stored protocol)").camera.trigger_delay_s
    except ProtocolFileError:
        pass
    return BenchDescription(scan.setup, scan.setup.time_start_s - delay, scan.calibration_spot,
                         source=f"bench geometry from {path}")


# --- the simulated rig ------------------------------------------------------------------------------------

def scene_spec(scene: Scene | str) -> str:
    """How a scan file records the rig's scene so that a resume can rebuild it: a scene name as given, a mesh
    file as its absolute path, a Scene object by its name."""
    if not isinstance(scene, str):
        return scene.name
    return os.path.abspath(scene) if scene.lower().endswith((".obj", ".ply")) else scene


def rig_description(n_pixels: int, n_bins: int, noise: NoiseModel) -> str:
    """The rig's recorded make-up (JSON): camera pixels, time rows and the noise model's fields."""
    return json.dumps({"n_pixels": int(n_pixels), "n_bins": int(n_bins), "noise": dataclasses.asdict(noise)},
                      sort_keys=True)


def open_sim_bench_for(info: ResumeInfo, *, transport: str = "pty", realistic_timing: bool = False) -> SimBench:
    """The simulated rig a partial scan file was started on (``info``:
    :class:`nlos_lab.acquisition.sequencer.ResumeInfo`)."""
    st = info.sim_settings()
    noise = None if st["noise"] is None else NoiseModel(**st["noise"])
    return open_sim_bench(st["scene"], seed=st["seed"], transport=transport, n_pixels=st["n_pixels"],
                          n_bins=st["n_bins"], noise=noise, realistic_timing=realistic_timing)


def open_sim_bench(scene: Scene | str = "patch", *, seed: int = 0, transport: str = "pty",
                   n_pixels: int = 672, n_bins: int = 512, noise: NoiseModel | None = None,
                   realistic_timing: bool = False) -> SimBench:
    """Start the simulated devices and connect the real drivers to them (devices not yet opened)."""
    if transport not in ("pty", "tcp"):
        raise InvalidParameterError(f"transport must be 'pty' or 'tcp', got {transport!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed <= MAX_SEED:
        raise InvalidParameterError(f"seed must be an integer from 0 to {MAX_SEED} (2**63 - 1), got {seed!r}")
    spec = scene_spec(scene)
    scene = make_scene(scene) if isinstance(scene, str) else scene
    rig = Rig(scene, seed=seed, n_pixels=n_pixels, n_bins=n_bins, noise=noise, realistic_timing=realistic_timing)
    provenance = {"simulation_scene": spec, "simulation_seed": int(seed),
                  "simulation_rig": rig_description(n_pixels, n_bins, rig.noise)}
    sim = SimGD2(realistic_timing=realistic_timing)
    rig.attach_galvo(sim)
    pty_path, tcp_port, stop = start_galvo_servers(sim)
    port = pty_path if transport == "pty" else f"socket://127.0.0.1:{tcp_port}"
    return SimBench(
        galvo=GD2Galvo(port), camera=SC1Camera(backend=rig.usb_backend()), geometry=rig.setup,
        time_origin_s=rig.time_origin_s, calibration_spot=rig.calibration_spot,
        dark_counts_per_bin=rig.noise.dark_counts_per_bin,
        ground_truth=GroundTruth(scene.name, scene.points, scene.normals), close_hooks=[stop], provenance=provenance,
        rig=rig, sim_galvo=sim, galvo_pty=pty_path, galvo_tcp_port=tcp_port)
