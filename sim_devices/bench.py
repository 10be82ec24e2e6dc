"""The simulated bench behind real transports: SimGD2 on a pty (or TCP), the SC-1 on a pyusb backend.

``open_sim_bench`` returns a :class:`nlos_lab.sequencer.Bench` whose devices are the real drivers
(``drivers.gd2.GD2Galvo`` over pyserial, ``drivers.sc1.SC1Camera`` over pyusb) talking to the
simulated devices, and whose rig renders the hidden scene lit from the spot the galvo points at.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import numpy as np

from drivers.gd2 import GD2Galvo
from drivers.sc1 import SC1Camera
from nlos_lab.cli_checks import MAX_SEED
from nlos_lab.errors import InvalidParameterError
from nlos_lab.noise import NoiseModel
from nlos_lab.scan import GroundTruth
from nlos_lab.scenes import Scene, make_scene
from nlos_lab.sequencer import Bench
from sim_devices.gd2 import SimGD2
from sim_devices.rig import Rig
from sim_devices.serve import start_galvo_servers


@dataclass
class SimBench(Bench):
    """A Bench with handles on the simulated devices, for fault injection and ground truth."""

    rig: Rig | None = None
    sim_galvo: SimGD2 | None = None
    galvo_pty: str = ""
    galvo_tcp_port: int = 0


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


def open_sim_bench_for(info, *, realistic_timing: bool = False) -> SimBench:
    """The simulated rig a partial scan file was started on (``info``: :class:`nlos_lab.sequencer.ResumeInfo`)."""
    st = info.sim_settings()
    noise = None if st["noise"] is None else NoiseModel(**st["noise"])
    return open_sim_bench(st["scene"], seed=st["seed"], n_pixels=st["n_pixels"], n_bins=st["n_bins"], noise=noise,
                          realistic_timing=realistic_timing)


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
