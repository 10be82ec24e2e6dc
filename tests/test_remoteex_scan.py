"""Hardware in the loop with a Hamamatsu streak system: a whole scan through the sequencer with the GD-2
driver (on the simulated galvo's pseudo-terminal) and the RemoteEx driver (on the simulated RemoteEx
server, two TCP ports), the camera rendering the letters scene lit where the galvo points; then
``nlos-lab reconstruct`` on the file.

Physics checked: the RemoteEx camera's sweep is non-linear (row u at range x (u + 0.025 sin(pi u)),
up to 25 ps off linear in a 1 ns sweep, i.e. 7.5 mm of path). The scan file stores that axis as
``/streak/time_axis`` (from the vertical scaling table), readers resample onto the linear axis, and
each letter comes back at its true depth within 1 mm (a one-off check reconstructing the same scan with
the axis dropped put the letters 1.6, 3.2 and 3.5 mm off: the 1 mm bound needs the axis).
The first image transfer is cut mid-image (connection closed): the driver reconnects and acquires the
frame again, and no partial image reaches the file.
"""

import subprocess
import sys

import numpy as np
import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.remoteex import SimRemoteEx, scaling_table_s
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.serve import start_galvo_servers
from protocol_texts import protocol_text

from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import Bench, ScanRunner
from nlos_lab.io.scanfile import read_scan
from nlos_lab.reconstruct import read_reconstruction
from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint
from nlos_lab.scan import GroundTruth
from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene

# module fixtures reconstruct whole simulated scans (seconds each); the fast lane leaves them out
pytestmark = pytest.mark.slow

PROTOCOL = protocol_text("letters-remoteex", positions=30, lines=4, scene="letters-iti", camera={"time_range_s": 1e-9})


@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    folder = tmp_path_factory.mktemp("remoteex-hil")
    out = folder / "letters.h5"
    rig = Rig("letters-iti", seed=2, n_pixels=336)
    galvo = SimGD2()
    rig.attach_galvo(galvo)
    pty, _tcp, stop_galvo = start_galvo_servers(galvo)
    camera_sim = SimRemoteEx.from_rig(rig).start()
    camera_sim.faults.close_mid_image = 1
    scene = rig.scene
    bench = Bench(galvo=GD2Galvo(pty), camera=RemoteExCamera("127.0.0.1", camera_sim.port), geometry=rig.setup,
                  time_origin_s=rig.time_origin_s, calibration_spot=rig.calibration_spot,
                  dark_counts_per_bin=rig.noise.dark_counts_per_bin,
                  ground_truth=GroundTruth(scene.name, scene.points, scene.normals),
                  close_hooks=[stop_galvo, camera_sim.stop])
    with bench:
        outcome = ScanRunner(parse_protocol(PROTOCOL), bench, out).run()
        dropped = bench.camera.images_dropped
    assert outcome.state == "done", outcome.reason
    return out, rig, camera_sim, dropped


def test_the_scan_stores_the_cameras_non_linear_time_axis(scanned):
    out, rig, camera_sim, dropped = scanned
    scan = read_scan(out)
    assert scan.acquired.all()
    expected = rig.time_origin_s + scaling_table_s(1e-9, 512)
    assert scan.time_axis_s is not None
    assert np.allclose(scan.time_axis_s, expected, rtol=0, atol=1e-15)      # float32 ns on the wire
    linear = scan.setup.window.bin_centres_s()
    assert np.max(np.abs(scan.time_axis_s - linear)) > 20e-12                # it is far from linear
    assert dropped == 1 and camera_sim.images_sent == camera_sim.acq_starts - 1   # the cut image was not used
    assert all(scan.images[i].max() > 0 for i in range(len(scan.images)))     # no empty (partial) frame


def test_nlos_lab_reconstruct_finds_each_letter_at_its_depth_within_1mm(scanned, tmp_path):
    out = scanned[0]
    recon_path = tmp_path / "recon.h5"
    res = subprocess.run([sys.executable, "-m", "nlos_lab", "reconstruct", str(out), "--out", str(recon_path),
                          "--preset", "balanced"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    points = read_reconstruction(recon_path).points
    scene = make_scene("letters-iti")
    depths = []
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = on_footprint(points, scene.points[scene.part == k])
        assert on.sum() >= 10, f"letter {k}: only {on.sum()} surface points on its footprint"
        depths.append(dominant_depth(points[on, 2]))
        assert depths[-1] == pytest.approx(depth, abs=1e-3), f"letter {k}"
    assert np.all(np.diff(depths) > 0.015)


def test_the_scan_file_names_the_camera_and_galvo_that_recorded_it(scanned):
    """A lab reading a scan months later must see which instrument took it: the sequencer stores the identity
    each device reported when opened (here the simulated C5680 behind RemoteEx, with its readout camera, and
    the simulated GD-2)."""
    import h5py

    out, _rig, camera_sim, _dropped = scanned
    with h5py.File(out, "r") as h5:
        attrs = {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in h5.attrs.items()}
    assert camera_sim.model in attrs["camera_model"] and "RemoteEx" in attrs["camera_model"]
    assert attrs["camera_serial"] == camera_sim.serial
    assert "GD" in attrs["galvo_model"]
    assert attrs["camera_firmware"] and attrs["galvo_serial"]
    # the readout behind the streak tube, from CamParamGet(Setup,CameraInfo)
    assert "readout OrcaFlash 4.0 V3 C13440-20C serial SIM-301730" in attrs["camera_firmware"]
