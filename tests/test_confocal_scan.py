"""Hardware in the loop for confocal scans: `nlos-lab scan` drives the simulated GD-2 on its pseudo-terminal
through the real driver and PicoQuant's snAPI replays the rig's T3 image PTU through its file device (one
recorded pixel per scan point, reached by seek), into a paired scan file that the default reconstruction reads.

The rig (nlos_lab.sim_devices.confocal_photons): the letters I, T, I at 22, 24 and 26 cm behind a 32 × 32 raster
over 0.4 m, seen from a scanner 0.5 m in front of the wall, 10 ms per point. Each scan starts one snAPI replay
(more than a second), so the module runs three: the uninterrupted scan, the killed one and its resume.
"""

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from nlos_lab.sim_devices.confocal_photons import write_confocal_photons
from scan_kill import kill_when_acquired

from nlos_lab.acquisition.protocols import load_protocol
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.scanfile import read_scan
from nlos_lab.reconstruct.accuracy import on_footprint
from nlos_lab.reconstruct.job import ReconJob, run_job
from nlos_lab.scenes import LETTERS_DEPTH_M

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("snAPI") is None, reason="snAPI is not installed")]

PROTOCOL = "confocal-32"


def scan_command(*args):
    return [sys.executable, "-m", "nlos_lab", "scan", *args]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("confocal")
    dwell_s = load_protocol(PROTOCOL).tcspc.dwell_s
    return write_confocal_photons(d / "letters.ptu", scene="letters-iti", n_points=32, side_m=0.4, dwell_s=dwell_s)


@pytest.fixture(scope="module")
def uninterrupted(rig):
    out = rig.path.with_name("ref.h5")
    res = subprocess.run(scan_command("--protocol", PROTOCOL, "--sim", "--tcspc", f"ptu:{rig.path}", "--out", str(out)),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return out


def test_the_letters_come_back_at_their_depths(rig, uninterrupted, tmp_path):
    """Every point is accepted with its direct reflection within a few ps of the path scanner → point → scanner
    (the recording's true time origin), and the default reconstruction of the file puts each letter's surface
    points on its footprint within one depth sample of its depth (22, 24, 26 cm)."""
    scan = read_scan(uninterrupted)
    assert scan.layout == "paired" and scan.acquired.all() and scan.setup.n_positions == 32 * 32
    np.testing.assert_allclose(scan.setup.laser_spots, rig.spots, atol=1e-9)
    # the recorded offset of each point is its direct reflection against the geometry: the recording has none
    measured = scan.jitter_s + 2 * np.linalg.norm(rig.spots - rig.origin_m, axis=1) / C_M_PER_S
    assert np.max(np.abs(measured - rig.time_origins_s)) < rig.bin_s
    # the kept window starts after every point's direct reflection: the wall's own light is not in the file
    assert scan.setup.time_start_s > rig.time_origins_s.max()
    result = run_job(ReconJob(out=tmp_path / "recon.h5", capture=uninterrupted))
    rec = result.recon
    step = float(rec.grid.voxel_size[2])
    scene = rig.scene
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = rec.points[on_footprint(rec.points, scene.points[scene.part == k], radius_m=0.005)]
        assert len(on) >= 5, f"letter {k}: {len(on)} points on its footprint"
        assert abs(np.median(on[:, 2]) - depth) <= step, f"letter {k} at {np.median(on[:, 2]):.4f} m, not {depth} m"


def test_a_killed_scan_resumes_to_the_same_counts(rig, uninterrupted, tmp_path):
    """SIGKILL in the middle of the scan leaves a valid file whose points are those of the uninterrupted scan;
    `--resume --sim` (the recording taken from the file) seeks the replay to the first missing point and
    finishes it to the same counts, time offsets and powers as the uninterrupted scan."""
    out = tmp_path / "killed.h5"
    with (tmp_path / "stderr.txt").open("w") as err_file:
        proc = subprocess.Popen(scan_command("--protocol", PROTOCOL, "--sim", "--tcspc", f"ptu:{rig.path}", "--out",
                                             str(out)), stdout=subprocess.DEVNULL, stderr=err_file)
    kill_when_acquired(proc, out, 300, timeout_s=300, stderr_path=tmp_path / "stderr.txt")
    ref = read_scan(uninterrupted)
    partial = read_scan(out)
    done = np.flatnonzero(partial.acquired)
    assert 300 <= len(done) < 32 * 32 and np.array_equal(done, np.arange(len(done)))
    assert np.array_equal(partial.images[done], ref.images[done])
    # the kill may land after a point's histogram is written and before its acquired flag is: that one row may
    # hold data, is not acquired, and the resume measures it again; no row after it holds anything
    rest = partial.images[done[-1] + 1:].reshape(len(partial.images) - done[-1] - 1, -1)
    written = np.flatnonzero(rest.any(axis=1))
    assert written.size == 0 or np.array_equal(written, [0]), f"rows past the last acquired point: {written}"

    res = subprocess.run(scan_command("--resume", str(out), "--sim"), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    final = read_scan(out)
    assert final.acquired.all()
    assert np.array_equal(final.images, ref.images)
    assert np.array_equal(final.jitter_s, ref.jitter_s)
    assert np.array_equal(final.power, ref.power)
