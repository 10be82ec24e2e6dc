"""The bench window opens finished files into the same views (offscreen, pytest-qt)."""

import numpy as np
import pytest
from nlos_lab.ui.world_frame import MAX_VIEW_VOXELS, volume_pitch_m

from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.reconstruct import preset, reconstruct, write_reconstruction
from nlos_lab.reconstruct.world_views import depth_image, max_projections
from nlos_lab.scenes import make_scene
from nlos_lab.simulate import simulate_scan

pytest.importorskip("pytestqt")
WAIT_MS = 30_000


@pytest.fixture(scope="module")
def scan_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("files") / "sim.h5"
    write_scan(path, simulate_scan(make_scene("patch"), n_positions=4, seed=2))
    return path



@pytest.mark.slow
def test_open_a_scan_file_shows_its_images_calibration_and_a_reconstruction(qtbot, window, scan_file):
    assert window.open_file(scan_file, "scan")
    qtbot.waitUntil(lambda: window.banner.title_is("Scan file opened"), timeout=WAIT_MS)
    qtbot.waitUntil(lambda: window.recon.renders > 0 and window.streak.renders > 0, timeout=WAIT_MS)
    scan = read_scan(scan_file)
    # the streak view shows the last acquired position's raw image, log-scaled
    assert not window.streak.follow.isChecked() and window.streak.position.value() == 3
    np.testing.assert_allclose(window.streak.image_item.image, np.log1p(scan.images[3].astype(np.float32)))
    # the calibration history holds the file's accepted positions and their stored corrections
    qtbot.waitUntil(lambda: window.calibration.count("accepted") == 4, timeout=WAIT_MS)
    np.testing.assert_allclose(sorted(p[1] for p in window.calibration.points["accepted"]),
                               sorted(scan.jitter_s * 1e12))
    assert "4 positions" in window.recon.summary.text()
    # another position can be picked
    window.streak.position.setValue(1)
    qtbot.waitUntil(lambda: np.allclose(window.streak.image_item.image,
                                        np.log1p(scan.images[1].astype(np.float32))), timeout=WAIT_MS)


@pytest.mark.slow
def test_open_a_reconstruction_file_shows_its_stages_and_its_source_scan(qtbot, window, scan_file, tmp_path):
    recon = reconstruct(read_scan(scan_file), preset("fast"), source_scan=str(scan_file))
    path = tmp_path / "recon.h5"
    write_reconstruction(path, recon)
    assert window.open_file(path, "reconstruction")
    qtbot.waitUntil(lambda: window.banner.title_is("Reconstruction file opened"), timeout=WAIT_MS)
    qtbot.waitUntil(lambda: window.recon.renders > 0, timeout=WAIT_MS)
    # the views show the file's stages resampled into the world frame (as the figures resample them, [x, y]
    # for pyqtgraph), depth in mm
    pitch = volume_pitch_m(recon.grid)
    for name, volume in (("filtered", recon.filtered), ("confidence", recon.confidence)):
        expected = max_projections(volume, recon.grid, pitch, MAX_VIEW_VOXELS)["xy"].data.T
        np.testing.assert_allclose(window.recon.items[name].image, expected, equal_nan=True, rtol=1e-6)
    shown_mm = window.recon.items["depth"].image
    np.testing.assert_allclose(shown_mm, depth_image(recon.depth_map, recon.grid).data.T * 1e3, equal_nan=True,
                               rtol=1e-6)
    # every depth drawn is the depth of one of the file's columns (resampling moves columns, not depths)
    columns_mm = recon.depth_map[np.isfinite(recon.depth_map)] * 1e3
    drawn = shown_mm[np.isfinite(shown_mm)]
    assert drawn.size and np.all(np.min(np.abs(drawn[:, None] - columns_mm[None, :]), axis=1) < 1e-3)
    assert "reconstruction" in window.recon.summary.text()
    qtbot.waitUntil(lambda: window.streak.renders > 0 and window.calibration.count("accepted") == 4, timeout=WAIT_MS)


def test_a_file_that_is_not_an_nlos_lab_file_is_refused_in_the_window(qtbot, window, tmp_path):
    junk = tmp_path / "notes.h5"
    junk.write_text("not hdf5")
    assert window.open_file(junk, "scan")
    qtbot.waitUntil(lambda: window.banner.isVisible() and window.banner.level == "error", timeout=WAIT_MS)
    text = window.banner.plain_text()
    assert "Cannot open the scan file" in text and "What to do" in text and "Traceback" not in text
    window.banner.hide()
    assert window.open_file(tmp_path / "missing.h5", "reconstruction")
    qtbot.waitUntil(lambda: window.banner.isVisible(), timeout=WAIT_MS)
    assert "missing.h5" in window.banner.plain_text()
