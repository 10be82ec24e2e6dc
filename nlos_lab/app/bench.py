"""Open a bench: the one place that decides which galvo, which camera and which geometry a scan runs on.

Every face of the project opens its bench here: ``nlos-lab scan`` and ``nlos-lab demo``, the scripting API
(:mod:`nlos_lab.app.scripting`) and the GUI's connect buttons. What to open is a bench spec
(:mod:`nlos_lab.acquisition.bench_spec`), which has checked its own fields:

* :class:`SimRigSpec`: :class:`nlos_lab.sim_devices.gd2.SimGD2` on a pseudo-terminal (or TCP) and the simulated
  SC-1 on a pyusb backend, both rendered by :class:`nlos_lab.sim_devices.rig.Rig` (assembled by
  :func:`nlos_lab.sim_devices.run_rig.start_rig`, as ``nlos-lab sim-devices`` assembles it) and driven by the
  REAL drivers (``nlos_lab.drivers.gd2.GD2Galvo`` over pyserial, ``nlos_lab.drivers.sc1.SC1Camera`` over pyusb);
* :class:`ResumedRigSpec`: exactly the rig a partial scan file was started on (its recorded scene, seed, pixels,
  time rows and noise);
* :class:`RealBenchSpec`: real devices by address (the camera reached over the simulated-USB bridge when
  ``camera_sim`` or ``$NLOS_SC1_SIM`` names one) and the bench's measured geometry from exactly one source: a
  bench description file (TOML, see :mod:`nlos_lab.io.benchfile`), an earlier scan file of this bench, or the
  values themselves; with ``tcspc`` instead of ``camera`` a confocal bench (the geometry's laser origin is the
  scanner, its time origin the path time at the detector's sync);
* :class:`SimConfocalSpec`: the simulated GD-2 as a confocal scanner and the time-resolved detector by address
  (``nlos_lab.drivers.tcspc.tcspc_from_address``: ``ptu:PATH`` replays a recording through snAPI's file device).

The devices are returned closed; the scan runner (or the GUI) opens them. This module imports the drivers
and the simulators, which only the composition root may do.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import numpy as np

from nlos_lab.acquisition.bench_spec import BenchSpec, RealBenchSpec, ResumedRigSpec, SimConfocalSpec, SimRigSpec
from nlos_lab.acquisition.confocal import ConfocalBench
from nlos_lab.acquisition.sequencer import Bench, read_resume_info
from nlos_lab.drivers.cameras import camera_from_address
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.drivers.tcspc import tcspc_from_address
from nlos_lab.errors import InvalidParameterError, ProtocolFileError, ScanFileError, SequencerError
from nlos_lab.galvo_optics import default_optics
from nlos_lab.geometry import DEFAULT_SCENE
from nlos_lab.io.benchfile import BenchDescription, load_bench_description
from nlos_lab.noise import NoiseModel
from nlos_lab.scan import GroundTruth
from nlos_lab.scenes import Scene
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.run_rig import start_rig
from nlos_lab.sim_devices.serve import start_galvo_servers
from nlos_lab.sim_devices.usb_bridge import backend_from_env

__all__ = ["BenchSpec", "RealBenchSpec", "ResumedRigSpec", "SimBench", "SimConfocalSpec", "SimRigSpec", "open_bench"]


@dataclass
class SimBench(Bench):
    """A Bench with handles on the simulated devices, for fault injection and ground truth."""

    rig: Rig | None = None
    sim_galvo: SimGD2 | None = None
    galvo_pty: str = ""
    galvo_tcp_port: int = 0


def open_bench(spec: BenchSpec) -> Bench | ConfocalBench:
    """The bench ``spec`` describes (devices not yet opened); see the module docstring for the kinds."""
    if isinstance(spec, SimRigSpec):
        return open_sim_bench(spec)
    if isinstance(spec, ResumedRigSpec):
        return open_sim_bench(resumed_rig(spec))
    if isinstance(spec, SimConfocalSpec):
        return open_sim_confocal_bench(spec)
    if not isinstance(spec, RealBenchSpec):
        raise InvalidParameterError(f"open_bench takes a SimRigSpec, ResumedRigSpec or RealBenchSpec (or, for a "
                                    f"confocal scan, a SimConfocalSpec), got {type(spec).__name__}")
    where = real_geometry(spec)
    if spec.tcspc:
        return real_confocal_bench(spec, where)
    own_backend = spec.camera_backend is None
    backend = camera_bridge(spec.camera_sim) if own_backend else spec.camera_backend
    try:
        cam = camera_from_address(spec.camera, backend=backend)
        gal = GD2Galvo(spec.galvo)
    except BaseException:
        if own_backend and backend is not None:
            backend.close()
        raise
    bench = Bench(gal, cam, where.geometry, float(where.time_origin_s), where.calibration_spot,
                  where.dark_counts_per_bin)
    if own_backend and backend is not None:
        bench.close_hooks.append(backend.close)      # the bridge's sockets
    return bench


def real_confocal_bench(spec: RealBenchSpec, where: BenchDescription) -> ConfocalBench:
    """A real confocal bench: the GD-2 as the scanner at the geometry's laser origin (the nominal optics aimed
    at the wall's origin) and the time-resolved detector at ``spec.tcspc``."""
    geo = where.geometry
    scanner = geo.laser_origin
    galvo = GD2Galvo(spec.galvo, optics=default_optics(position_m=scanner))
    return ConfocalBench(galvo, tcspc_from_address(spec.tcspc), scanner, float(where.time_origin_s), geo.fwhm_s,
                         np.asarray(geo.wall_normal, dtype=np.float64))


def open_sim_confocal_bench(spec: SimConfocalSpec) -> ConfocalBench:
    """The simulated GD-2 (served on a pty and TCP, driven by the real driver) as a confocal scanner at
    ``spec.scanner_m`` aimed at the wall's origin, and the detector at ``spec.tcspc`` (devices not yet opened).
    A ``ptu:`` recording is recorded by its absolute path, so a resume replays the same file."""
    optics = default_optics(position_m=spec.scanner_m)
    sim = SimGD2(optics=optics)
    pty, tcp_port, stop = start_galvo_servers(sim)
    port = pty if spec.transport == "pty" else f"socket://127.0.0.1:{tcp_port}"
    address = spec.tcspc
    if address.lower().startswith("ptu:"):
        address = "ptu:" + os.path.abspath(address[4:].strip())
    try:
        galvo, detector = GD2Galvo(port, optics=optics), tcspc_from_address(address)
    except BaseException:
        stop()
        raise
    provenance = {"simulation_scene": spec.scene, "simulation_tcspc": address,
                  "simulation_rig": json.dumps({"scanner_m": [float(v) for v in spec.scanner_m],
                                                "time_origin_s": float(spec.time_origin_s),
                                                "fwhm_s": float(spec.fwhm_s)}, sort_keys=True)}
    return ConfocalBench(galvo, detector, np.asarray(spec.scanner_m, dtype=np.float64), float(spec.time_origin_s),
                         float(spec.fwhm_s), close_hooks=[stop], provenance=provenance)


def camera_bridge(camera_sim: str | None = None):
    """How a real-bench camera is reached: the bridge to the SC-1 of ``nlos-lab sim-devices`` at
    ``camera_sim`` (HOST:PORT), else at ``$NLOS_SC1_SIM``; None when neither is set (the USB bus). The
    caller closes a bridge it got."""
    return backend_from_env(camera_sim)


def real_geometry(spec: RealBenchSpec) -> BenchDescription:
    """A real bench's geometry from its one source (the spec has checked there is exactly one)."""
    if spec.bench_file:
        return load_bench_description(spec.bench_file)
    if spec.geometry_scan:
        return geometry_from_scan(spec.geometry_scan)
    return spec.geometry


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


def resumed_rig(spec: ResumedRigSpec) -> SimRigSpec:
    """The rig the partial scan file of ``spec`` was started on; a file recorded on a real bench is refused."""
    info = read_resume_info(spec.scan)
    if not info.simulated:
        raise SequencerError(f"{info.path} was recorded on a real bench; open that bench (RealBenchSpec) to "
                             "finish it")
    st = info.sim_settings()
    return SimRigSpec(st["scene"], seed=st["seed"], n_pixels=st["n_pixels"], n_bins=st["n_bins"],
                      noise=None if st["noise"] is None else NoiseModel(**st["noise"]),
                      realistic_timing=spec.realistic_timing, transport=spec.transport)


def open_sim_bench(spec: SimRigSpec | Scene | str = DEFAULT_SCENE, **rig) -> SimBench:
    """Start the simulated rig of ``spec`` (a :class:`SimRigSpec`, or a scene with the spec's other fields as
    keywords) and connect the real drivers to it (devices not yet opened)."""
    if isinstance(spec, SimRigSpec) and rig:
        raise InvalidParameterError(f"give the rig's {', '.join(rig)} in its SimRigSpec, not beside it")
    spec = spec if isinstance(spec, SimRigSpec) else SimRigSpec(spec, **rig)
    running = start_rig(spec, camera_port=None, remoteex_port=None)    # the SC-1 is reached in-process
    rig = running.rig
    port = running.galvo_pty if spec.transport == "pty" else f"socket://127.0.0.1:{running.galvo_tcp_port}"
    provenance = {"simulation_scene": scene_spec(spec.scene), "simulation_seed": int(spec.seed),
                  "simulation_rig": rig_description(spec.n_pixels, spec.n_bins, rig.noise)}
    try:
        galvo, camera = GD2Galvo(port), SC1Camera(backend=rig.usb_backend())
    except BaseException:
        running.stop()
        raise
    return SimBench(
        galvo=galvo, camera=camera, geometry=rig.setup, time_origin_s=rig.time_origin_s,
        calibration_spot=rig.calibration_spot, dark_counts_per_bin=rig.noise.dark_counts_per_bin,
        ground_truth=GroundTruth(rig.scene.name, rig.scene.points, rig.scene.normals), close_hooks=[running.stop],
        provenance=provenance, rig=rig, sim_galvo=running.galvo, galvo_pty=running.galvo_pty,
        galvo_tcp_port=running.galvo_tcp_port)
