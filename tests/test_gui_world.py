"""The bench window's views in the world frame, and what a lab does after a scan (offscreen, pytest-qt):
the letters' orientation as seen from the wall, units and placeholders, the final reconstruction off the
GUI thread (with cancel), the 3D view's fallback, resuming a partial scan from the File menu, export."""

import re
import threading

import numpy as np
import pytest

from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.reconstruct import VoxelGrid, preset, read_reconstruction, reconstruct, write_reconstruction
from nlos_lab.reconstruct.world_views import column_points, depth_image
from nlos_lab.scenes import LETTERS_DEPTH_M, LETTERS_X_M, make_scene
from nlos_lab.simulate import simulate_scan

pytest.importorskip("pytestqt")
WAIT_MS = 60_000


@pytest.fixture(scope="module")
def letters_scan(tmp_path_factory):
    path = tmp_path_factory.mktemp("letters") / "letters.h5"
    write_scan(path, simulate_scan(make_scene("letters-iti"), n_positions=30, seed=1))
    return path


@pytest.fixture(scope="module")
def letters_recon(letters_scan):
    """The letters reconstructed on a grid turned by 180° about the wall normal (u along −x, v along −y), the
    case in which a view drawn in (u, v) would show them mirrored and upside down."""
    turned = VoxelGrid.from_world_box([-0.12, -0.10, 0.19], [0.12, 0.10, 0.29], 0.005, axes=np.diag([-1.0, -1.0, 1.0]))
    recon = reconstruct(read_scan(letters_scan), preset("fast"), grid=turned, source_scan=str(letters_scan))
    path = letters_scan.with_name("letters-recon.h5")
    write_reconstruction(path, recon)
    return path, recon


@pytest.mark.slow
def test_a_reconstruction_of_the_letters_is_shown_as_seen_from_the_wall(qtbot, window, letters_recon):
    """The letters I, T, I stand at x = −65, 0, +65 mm, 220, 240, 260 mm from the wall, the T's bar at the top
    (+y). The grid runs along −x and −y here (u·x < 0, v·y < 0), so a view drawn in (u, v) would show
    the T upside down and mirrored; the window's depth image, placed on world x–y axes in mm, must put the bar
    above the stem and the nearest letter (the left I) at negative x."""
    path, recon = letters_recon
    u, v = recon.grid.axes[0], recon.grid.axes[1]
    assert u[0] < -0.5 and v[1] < -0.5          # the case that drew mirrored: grid turned by 180°
    assert window.open_file(path, "reconstruction")
    qtbot.waitUntil(lambda: window.recon.renders > 0 and window.recon.images is not None, timeout=WAIT_MS)
    depth_mm = window.recon.items["depth"].image
    nx, ny = depth_mm.shape
    # where each pixel lies on the plot's axes (mm), read back from the drawn image item
    xy = np.array([[window.recon.plotted_point("depth", i, j) for j in range(ny)] for i in range(nx)])
    x_mm, y_mm = xy[..., 0], xy[..., 1]
    assert np.all(np.diff(x_mm, axis=0) > 0) and np.all(np.diff(y_mm, axis=1) > 0)   # x right, y up
    seen = np.isfinite(depth_mm)
    left = seen & (x_mm < (LETTERS_X_M[0] + 0.02) * 1e3)
    right = seen & (x_mm > (LETTERS_X_M[2] - 0.02) * 1e3)
    assert left.sum() >= 5 and right.sum() >= 5
    # the left I is the nearest letter (22 cm), the right I the farthest (26 cm)
    assert abs(np.median(depth_mm[left]) - LETTERS_DEPTH_M[0] * 1e3) < 10
    assert abs(np.median(depth_mm[right]) - LETTERS_DEPTH_M[2] * 1e3) < 10
    # the T (24 cm, |x| < 30 mm): its bar's ends (15 < |x| < 30 mm) lie above its stem's middle
    t = seen & (np.abs(x_mm) < 30) & (np.abs(depth_mm - LETTERS_DEPTH_M[1] * 1e3) < 10)
    bar = t & (np.abs(x_mm) > 15)
    stem = t & (np.abs(x_mm) < 8)
    assert bar.sum() >= 3 and stem.sum() >= 3
    assert np.median(y_mm[bar]) > 15 and np.median(y_mm[bar]) > np.median(y_mm[stem]) + 10
    assert y_mm[stem].min() < 0                  # the stem reaches down below the letters' middle
    # the surface points of the 3D view are the file's points, in world coordinates
    qtbot.waitUntil(lambda: window.surface3d.renders > 0, timeout=WAIT_MS)
    np.testing.assert_allclose(window.surface3d.points_m, recon.points)


def label(axis) -> str:
    """An axis label as the operator reads it (without its markup)."""
    return re.sub(r"<[^>]+>", "", axis.labelString()).strip()


def bar_label(bar) -> str:
    """The title of a colour bar (pyqtgraph puts it on the bar's axis opposite the ticks)."""
    return bar.getAxis("bottom" if bar.horizontal else "left").labelText or bar.axis.labelText


def test_every_view_states_its_unit_and_placeholders_make_sense(qtbot, window, tmp_path):
    """Axis labels keep their unit (no SI rescaling into "mms" or "(x0.001)"), every image has a colour bar
    with its unit, the depth in mm; loading a 60-position protocol shows "0 / 60 positions"."""
    streak_axes = window.streak.plot.getPlotItem()
    assert label(streak_axes.getAxis("left")) == "arrival time (ns)"
    assert label(streak_axes.getAxis("bottom")) == "camera pixel"
    assert bar_label(window.streak.colour_bar) == "log(1 + counts)"
    for name, plot in window.recon.plots.items():
        assert label(plot.getAxis("bottom")) == "x (mm)" and label(plot.getAxis("left")) == "y (mm)"
        assert not plot.getAxis("left").autoSIPrefix and not plot.getAxis("bottom").autoSIPrefix
        assert bar_label(window.recon.bars[name])
    assert bar_label(window.recon.bars["depth"]) == "depth from the wall (mm)"
    for plot in (window.calibration.jitter_plot, window.calibration.saturation_plot):
        assert not plot.getAxis("left").autoSIPrefix
    assert label(window.calibration.jitter_plot.getAxis("left")) == "jitter (ps)"
    assert label(window.calibration.saturation_plot.getAxis("left")) == "saturated bins (%)"
    x_range, _ = window.recon.plots["depth"].viewRange()
    assert x_range[0] <= -100 and x_range[1] >= 100          # the hidden space before the wall, in mm
    assert window.load_protocol("paper-60")
    assert window.run_panel.progress.text() == "0 / 60 positions"


def test_proposed_file_names_count_on_instead_of_piling_up_suffixes(tmp_path):
    from nlos_lab.ui.panels import unique_path

    base = tmp_path / "paper-60.h5"
    assert unique_path(base) == base
    base.write_bytes(b"")
    first = unique_path(base)
    assert first.name == "paper-60-1.h5"
    first.write_bytes(b"")
    # after a scan into paper-60-1.h5 the window asks for the next name starting from that file
    assert unique_path(first).name == "paper-60-2.h5"
    assert unique_path(base).name == "paper-60-2.h5"


@pytest.mark.slow
def test_the_final_reconstruction_runs_off_the_gui_thread_and_its_result_appears(qtbot, window, letters_scan):
    assert window.open_file(letters_scan, "scan")
    qtbot.waitUntil(lambda: window.post_panel.scan_path == letters_scan and window.post_panel.run_btn.isEnabled(),
                    timeout=WAIT_MS)
    threads = []
    window.final.progress.connect(lambda share, msg: threads.append(threading.current_thread()),
                                  type=__import__("PySide6").QtCore.Qt.ConnectionType.DirectConnection)
    window.post_panel.preset.setCurrentText("fast")
    window.post_panel.run_btn.click()
    assert window.final.busy and window.post_panel.cancel_btn.isEnabled()
    qtbot.waitUntil(lambda: window.final_result is not None, timeout=WAIT_MS)
    done = window.final_result
    assert threads and all(t is not threading.main_thread() for t in threads)
    assert done.out_path == letters_scan.with_name("letters-recon.h5") or done.out_path.name.startswith(
        "letters-recon")
    assert done.out_path.is_file() and done.preset == "fast" and done.method == "bp"
    # as the command line writes it: the surface points beside the file, the file saying the scan was whole
    assert done.ply_path == done.out_path.with_suffix(".ply") and done.ply_path.is_file()
    assert window.banner.title_is("Reconstruction complete") and window.post_panel.progress.value() == 100
    # the result is what the views show, in the world frame
    qtbot.waitUntil(lambda: done.out_path.name in window.recon.summary.text(), timeout=WAIT_MS)
    expected_mm = depth_image(done.recon.depth_map, done.recon.grid).data.T * 1e3
    np.testing.assert_allclose(window.recon.items["depth"].image, expected_mm, equal_nan=True)
    assert np.count_nonzero(np.isfinite(done.recon.depth_map)) > 10 and np.isfinite(expected_mm).any()
    params = read_reconstruction(done.out_path).parameters
    assert params["preset"] == "fast" and params["partial_scan"] is False and params["positions_total"] == 30


@pytest.mark.slow
def test_a_final_reconstruction_can_be_cancelled_and_writes_nothing(qtbot, window, letters_scan, tmp_path):
    scan = tmp_path / "copy.h5"
    scan.write_bytes(letters_scan.read_bytes())
    window.postscan.set_source(scan)
    cancelled = []
    window.final.cancelled.connect(cancelled.append)
    window.post_panel.preset.setCurrentText("balanced")
    assert window.start_final_reconstruction("balanced", "bp")
    window.post_panel.cancel_btn.click()
    qtbot.waitUntil(lambda: bool(cancelled), timeout=WAIT_MS)
    assert "cancelled" in cancelled[0] and window.final_result is None
    # no reconstruction file, no PLY, no temporary name of either
    assert not list(tmp_path.glob("copy-recon*")) and not list(tmp_path.glob(".copy-recon*"))
    qtbot.waitUntil(window.post_panel.run_btn.isEnabled, timeout=WAIT_MS)


@pytest.mark.slow
def test_the_3d_view_falls_back_to_2d_without_an_opengl_context(qtbot, window, letters_recon):
    """Offscreen there is no OpenGL context: the 3D view says so and draws the points seen from the wall."""
    assert window.surface3d.mode == "2d" and "OpenGL" in window.surface3d.fallback_reason
    _, recon = letters_recon
    window.surface3d.show_points(recon.points, "test points")
    assert window.surface3d.render()
    xs, ys = window.surface3d.scatter.getData()
    np.testing.assert_allclose(xs, recon.points[:, 0] * 1e3)
    np.testing.assert_allclose(ys, recon.points[:, 1] * 1e3)
    assert "2D fallback" in window.surface3d.note.text() and "mm" in window.surface3d.depth_label.text()


@pytest.mark.slow
def test_export_writes_the_view_as_an_image_file(qtbot, window, letters_recon, tmp_path):
    from PySide6 import QtGui

    path, _ = letters_recon
    assert window.open_file(path, "reconstruction")
    qtbot.waitUntil(lambda: window.recon.renders > 0, timeout=WAIT_MS)
    for which in ("recon", "surface3d", "window"):
        out = tmp_path / f"{which}.png"
        assert window.export_view(out, which)
        image = QtGui.QImage(str(out))
        assert not image.isNull() and image.width() > 100 and image.height() > 100
    assert window.export_figure(tmp_path / "figure.png") and (tmp_path / "figure.png").stat().st_size > 0
    assert not window.export_view(tmp_path / "view.tiff-not", "recon")
    assert "name the file with one of .png" in window.banner.plain_text()


@pytest.mark.slow
def test_the_share_of_saturated_bins_is_shown_per_position(qtbot, window, tmp_path):
    """A bin at the 16-bit full scale (65535 counts) clipped: the calibration history shows, per position,
    the share of such bins in the accepted frame."""
    from nlos_lab.saturation import saturated_share

    scan = simulate_scan(make_scene("patch"), n_positions=3, seed=0)
    images = np.array(scan.images)
    assert images.dtype == np.uint16
    images[1, :4, :10] = 65535                    # 40 of the 672 × 512 bins of position 1
    scan.images = images
    path = tmp_path / "sat.h5"
    write_scan(path, scan)
    expected = saturated_share(read_scan(path).images)
    assert expected[1] == pytest.approx(40 / images[1].size) and expected[0] == 0 and expected[2] == 0
    assert window.open_file(path, "scan")
    qtbot.waitUntil(lambda: len(window.calibration.saturation) == 3, timeout=WAIT_MS)
    assert window.calibration.saturation == pytest.approx({0: 0.0, 1: 40 / images[1].size, 2: 0.0})


@pytest.mark.slow
def test_the_window_draws_the_depth_image_of_the_figure(qtbot, window, letters_recon, tmp_path):
    """One picture of one reconstruction file: the depth image the window shows is, pixel for pixel, the one
    ``nlos-lab plot`` draws as its panel (a) (the same depths in mm, NaN where no column has a surface, on the
    same world x-y extent), on the grid turned by 180° where a view of its own would have differed."""
    from nlos_lab.reconstruct.figures import reconstruction_figure

    path, _ = letters_recon
    assert window.open_file(path, "reconstruction")
    qtbot.waitUntil(lambda: window.recon.renders > 0 and path.name in window.recon.summary.text(), timeout=WAIT_MS)
    drawn = reconstruction_figure(read_reconstruction(path)).axes[0].images[0]     # panel (a): the depth map
    figure_mm = np.ma.filled(drawn.get_array(), np.nan)
    shown_mm = window.recon.items["depth"].image.T               # pyqtgraph holds it as [x, y]
    assert np.isnan(figure_mm).any() and np.isfinite(figure_mm).sum() >= 50
    assert np.array_equal(shown_mm, figure_mm, equal_nan=True)
    item = window.recon.items["depth"]
    rect = item.mapRectToParent(item.boundingRect())              # where the image lies on the plot's axes (mm)
    assert (rect.left(), rect.right(), rect.top(), rect.bottom()) == pytest.approx(drawn.get_extent(), abs=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_the_window_draws_each_voxel_where_it_is_in_the_world(qtbot, window, tilt_deg):
    """A grid turned by 180° about the wall normal (u = −x, v = −y), optionally with w tilted by ``tilt_deg``
    towards x: one bright voxel must appear in the window's filtered and confidence views at its own world
    (x, y), and a column's surface point at the (x, y) where that column is ``depth`` from the wall, drawn in
    the depth view valued by that depth."""
    t = np.radians(tilt_deg)
    w = np.array([np.sin(t), 0.0, np.cos(t)])
    u = np.array([-np.cos(t), 0.0, np.sin(t)])          # orthonormal, u·x < 0
    v = np.cross(w, u)                                   # = −y
    assert v[1] < -0.99
    grid = VoxelGrid(origin=[0.04, 0.03, 0.20], axes=np.stack([u, v, w]), voxel_size=[0.004, 0.004, 0.004],
                     shape=(20, 15, 10))
    vol = np.zeros(grid.shape, dtype=np.float32)
    vol[5, 9, 7] = 1.0
    depth_map = np.full(grid.shape[:2], np.nan)
    depth_map[12, 3] = 0.215
    view = window.recon
    view.show_volume(grid, vol, vol, depth_map, "one voxel")
    assert view.render()
    bright = grid.voxel_to_world([5, 9, 7]) * 1e3
    for name in ("filtered", "confidence"):
        image = view.items[name].image
        pixel_mm = view.images[name].pitch_m * 1e3
        i, j = np.unravel_index(np.nanargmax(image), image.shape)
        x, y = view.plotted_point(name, i, j)
        assert abs(x - bright[0]) <= pixel_mm and abs(y - bright[1]) <= pixel_mm, name
    (surface,), _ = column_points(depth_map, grid)
    assert surface[2] == pytest.approx(0.215)
    # the surface point lies on its column's line
    idx = grid.world_to_voxel(surface)
    assert idx[0] == pytest.approx(12) and idx[1] == pytest.approx(3)
    depth_mm = view.items["depth"].image
    seen = np.argwhere(np.isfinite(depth_mm))
    assert len(seen) >= 1 and np.allclose(depth_mm[np.isfinite(depth_mm)], 215.0)
    centre = np.mean([view.plotted_point("depth", i, j) for i, j in seen], axis=0)
    pixel_mm = view.images["depth"].pitch_m * 1e3
    assert np.all(np.abs(centre - surface[:2] * 1e3) <= pixel_mm)
