"""The window's reconstruction views (offscreen, pytest-qt): the intensity seen from the wall is the default
view, lies where the object is in the world frame, never shows the filter's negative side lobes, and the
View box switches between intensity, depth, confidence and the signed filtered heatmap."""

import numpy as np
import pytest

from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import write_scan
from nlos_lab.reconstruct import preset, reconstruct, write_reconstruction
from nlos_lab.reconstruct.filters import second_derivative_w
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.testing.synthetic import point_scan

pytest.importorskip("pytestqt")
WAIT_MS = 60_000

POINT = np.array([[-0.02, 0.015, 0.25]])      # left (negative x), up (positive y)
BOX = (-0.035, 0.035, -0.035, 0.035, 0.23, 0.27)
VOXEL = 0.004


@pytest.fixture(scope="module")
def point_recon(tmp_path_factory):
    """A reconstruction file of one point scatterer (30 positions, 64 pixels, 4 mm voxels in BOX)."""
    tmp = tmp_path_factory.mktemp("intensity")
    setup = default_setup(n_positions=30, n_pixels=64)
    setup, _ = fit_time_window(setup, POINT)
    scan_path = tmp / "point.h5"
    scan = point_scan(setup, POINT, dtype=np.uint16)
    write_scan(scan_path, scan)
    recon = reconstruct(scan, preset("fast").with_(voxel_size_m=VOXEL), box=BOX, source_scan=str(scan_path))
    path = tmp / "point-recon.h5"
    write_reconstruction(path, recon)
    return path, recon


def _drawn(view, name):
    """The image of view ``name`` and the world mm (x, y) of each of its pixels, read back from the plot."""
    image = np.asarray(view.items[name].image, dtype=np.float64)
    nx, ny = image.shape
    xy = np.array([[view.plotted_point(name, i, j) for j in range(ny)] for i in range(nx)])
    return image, xy[..., 0], xy[..., 1]


def _grab(view):
    shot = view.grab().toImage()
    return np.frombuffer(shot.constBits(), dtype=np.uint8, count=shot.sizeInBytes()).copy()


@pytest.mark.slow
def test_the_intensity_view_of_a_point_scatterer_is_bright_where_the_point_is(qtbot, window, point_recon):
    """Opened from its file, the reconstruction is shown as its intensity first: the brightest pixel lies
    where the filtered volume's brightest voxel is (within half a voxel and a pixel), near the point's world
    x, y (30 positions × 64 pixels leave a spot whose brightest voxel may be up to two voxels off its
    centre; a mirrored view would be 50 mm off), the half-maximum spot centred on the point within a
    voxel; the filter's negative side lobes (the volume has some) show nowhere."""
    path, recon = point_recon
    assert float(recon.filtered.min()) < -0.05 * float(recon.filtered.max())
    assert window.open_file(path, "reconstruction")
    qtbot.waitUntil(lambda: window.recon.renders > 0 and path.name in window.recon.summary.text(), timeout=WAIT_MS)
    view = window.recon
    assert view.view == "intensity" and view.view_choice.currentText() == "Intensity"
    assert view.stack.currentWidget() is view.layouts["intensity"]
    image, x_mm, y_mm = _drawn(view, "intensity")
    assert np.all(np.diff(x_mm, axis=0) > 0) and np.all(np.diff(y_mm, axis=1) > 0)    # x right, y up
    finite = image[np.isfinite(image)]
    assert finite.size > 100 and finite.min() >= 0.0 and finite.max() == pytest.approx(1.0)
    i, j = np.unravel_index(np.nanargmax(image), image.shape)
    peak = recon.grid.voxel_to_world(np.array(np.unravel_index(np.argmax(recon.filtered), recon.grid.shape),
                                              dtype=float)) * 1e3
    pixel_mm = x_mm[1, 0] - x_mm[0, 0]
    voxel_mm = VOXEL * 1e3
    assert abs(x_mm[i, j] - peak[0]) <= voxel_mm / 2 + pixel_mm and abs(y_mm[i, j] - peak[1]) <= voxel_mm / 2 + pixel_mm
    p_mm = POINT[0] * 1e3
    assert np.hypot(x_mm[i, j] - p_mm[0], y_mm[i, j] - p_mm[1]) < 2.5 * voxel_mm
    spot = image > 0.5
    assert abs(x_mm[spot].mean() - p_mm[0]) < voxel_mm and abs(y_mm[spot].mean() - p_mm[1]) < voxel_mm
    # its colour bar says what it is and runs from 0 to the brightest
    bar = view.bars["intensity"]
    assert (bar.getAxis("left").labelText or bar.axis.labelText) == "intensity (relative)"
    assert tuple(bar.levels()) == pytest.approx((0.0, 1.0))


@pytest.mark.slow
def test_switching_views_changes_what_the_window_draws_and_the_choice_stays(qtbot, window, point_recon):
    """Picking Depth, Confidence or Filtered in the View box shows that view (another picture on screen and
    its own key); the choice stays when the next reconstruction is drawn, and Intensity brings it back."""
    path, recon = point_recon
    view = window.recon
    view.show_volume(recon.grid, recon.filtered, recon.confidence, recon.depth_map, "first")
    assert view.render()
    shots = {"intensity": _grab(view)}
    keys = {"intensity": view.key.text()}
    for name, label in (("depth", "Depth"), ("confidence", "Confidence"), ("filtered", "Filtered (signed)")):
        view.view_choice.setCurrentIndex(view.view_choice.findText(label))       # as the user picks it
        assert view.view == name and view.stack.currentWidget() is view.layouts[name]
        shots[name] = _grab(view)
        keys[name] = view.key.text()
    names = list(shots)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            assert not np.array_equal(shots[names[a]], shots[names[b]]), (names[a], names[b])
            assert keys[names[a]] != keys[names[b]]
    view.set_view("depth")
    view.show_volume(recon.grid, recon.filtered, recon.confidence, recon.depth_map, "second")
    assert view.render() and view.view == "depth" and "second" in view.summary.text()
    depth_shot = _grab(view)
    view.set_view("intensity")
    assert view.stack.currentWidget() is view.layouts["intensity"] and view.key.text() == keys["intensity"]
    assert not np.array_equal(_grab(view), depth_shot)
    with pytest.raises(ValueError, match="intensity"):
        view.set_view("heat")


@pytest.mark.slow
@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_the_intensity_view_puts_a_blob_at_its_world_xy_and_clips_negative_values(qtbot, window, tilt_deg):
    """A grid turned by 180° about the wall normal (u = −x, v = −y), optionally tilted about y, holding the
    −∂²/∂w² filtered heatmap of a blob on a negative floor: the intensity view's brightest pixel is at the
    blob's world x, y; lines of sight far from the blob, where every voxel is negative, show 0."""
    t = np.radians(tilt_deg)
    w = np.array([np.sin(t), 0.0, np.cos(t)])
    u = np.array([-np.cos(t), 0.0, np.sin(t)])
    v = np.cross(w, u)
    grid = VoxelGrid(origin=[0.06, 0.05, 0.20], axes=np.stack([u, v, w]), voxel_size=[0.004] * 3, shape=(30, 25, 12))
    blob = grid.voxel_to_world([21.0, 7.0, 6.0])                 # not at the grid's centre
    heat = np.exp(-np.sum((grid.centres() - blob) ** 2, axis=-1) / (2 * 0.006 ** 2))
    filtered = second_derivative_w(heat)
    filtered -= 0.2 * filtered.max()
    assert (filtered < 0).mean() > 0.5
    view = window.recon
    view.show_volume(grid, filtered.astype(np.float32), np.zeros(grid.shape, np.float32),
                     np.full(grid.shape[:2], np.nan), "blob")
    assert view.render()
    image, x_mm, y_mm = _drawn(view, "intensity")
    i, j = np.unravel_index(np.nanargmax(image), image.shape)
    assert abs(x_mm[i, j] - blob[0] * 1e3) <= 4 and abs(y_mm[i, j] - blob[1] * 1e3) <= 4
    finite = np.isfinite(image)
    assert image[finite].min() == 0.0 and image[finite].max() == pytest.approx(1.0)
    far = finite & (np.hypot(x_mm - blob[0] * 1e3, y_mm - blob[1] * 1e3) > 30)
    assert far.sum() > 50 and np.all(image[far] == 0.0)
