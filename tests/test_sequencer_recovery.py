"""A whole scan acquired through the sequencer (real drivers, simulated rig) recovers the hidden scene:
the same checks as the reconstruction's own accuracy tests, on data that went galvo → camera → calibration
checks → crash-safe file."""

import numpy as np
import pytest
from protocol_texts import protocol_text

from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.app.bench import open_sim_bench
from nlos_lab.io.scanfile import read_scan
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint
from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene

# 30 positions in 4 lines (the default bench pattern), 336 pixels: the size of the reconstruction
# tests' letters scan, so the same accuracy applies; the camera's 1 ns sweep has 512 rows of ~1.95 ps.
PROTOCOL = protocol_text("letters-hil", positions=30, lines=4, scene="letters-iti", camera={"time_range_s": 1e-9})


@pytest.fixture(scope="module")
def recon(tmp_path_factory):
    out = tmp_path_factory.mktemp("hil") / "letters.h5"
    with open_sim_bench("letters-iti", seed=2, n_pixels=336) as bench:
        outcome = ScanRunner(parse_protocol(PROTOCOL), bench, out).run()
    assert outcome.state == "done", outcome.reason
    scan = read_scan(out)
    assert scan.time_axis_s is not None            # the camera's non-linear axis, resampled on read
    return reconstruct(scan, preset("balanced"))


@pytest.mark.slow
def test_each_letter_at_its_true_depth_within_1mm(recon):
    scene = make_scene("letters-iti")
    depths = []
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = on_footprint(recon.points, scene.points[scene.part == k])
        assert on.sum() >= 10, f"letter {k}: only {on.sum()} surface points on its footprint"
        depths.append(dominant_depth(recon.points[on, 2]))
        assert depths[-1] == pytest.approx(depth, abs=1e-3), f"letter {k}"
    assert np.all(np.diff(depths) > 0.015)          # three layers told apart, in order
