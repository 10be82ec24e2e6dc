"""The numba backprojection kernel against the slow reference (nlos_lab.reconstruct.testing.reference).

Agreement is to float32 precision: the kernel keeps fractional bin positions in float32 (≈1e-4 bin at
the window's far end) and sums pixels in float32, the reference is float64 throughout.
"""

import numpy as np
import pytest

from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.reconstruct.backprojection import Backprojector, backproject_scan
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.measurements import downsample_time, pixel_groups
from nlos_lab.reconstruct.testing.reference import reference_backprojection
from nlos_lab.reconstruct.testing.synthetic import point_images, point_scan
from nlos_lab.scan import CalibrationSpot, Scan

pytestmark = pytest.mark.usefixtures("each_kernel")   # every test on each kernel (conftest)

RTOL = 2e-5      # relative to the heatmap's maximum


def small_setup(n_positions=4, n_pixels=12, n_bins=96, time_bin_s=6e-12):
    setup = default_setup(n_positions=n_positions, n_pixels=n_pixels, n_bins=n_bins, time_bin_s=time_bin_s)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]), margin_bins=20)
    return setup


def small_grid(voxel=0.01):
    return VoxelGrid.from_world_box([-0.02, -0.02, 0.22], [0.02, 0.02, 0.28], voxel)


def reference(setup, grid, images, jitter, alpha=1.0):
    return reference_backprojection(grid, setup.laser_spots, setup.laser_origin, setup.wall_pixels,
                                    setup.camera_origin, images, jitter, setup.time_start_s,
                                    setup.time_bin_s, alpha)


def assert_close(heat, ref):
    scale = max(float(np.abs(ref).max()), 1e-300)
    assert np.abs(ref).max() > 0, "the test case must have signal"
    np.testing.assert_allclose(heat / scale, ref / scale, rtol=0, atol=RTOL)


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(1)
    setup = small_setup()
    grid = small_grid()
    images = rng.random((setup.n_positions, setup.n_pixels, setup.n_bins)).astype(np.float32)
    jitter = rng.normal(0, 2 * setup.time_bin_s, setup.n_positions)
    return setup, grid, images, jitter


def test_batch_matches_reference(case):
    """Random images (every bin matters) with random sub-bin jitter: kernel == definition."""
    setup, grid, images, jitter = case
    bp = Backprojector(setup, grid)
    bp.add_positions(range(setup.n_positions), images, jitter)
    assert_close(bp.heatmap, reference(setup, grid, images, jitter))


def test_incremental_equals_batch_and_reference(case):
    """Adding positions one at a time, in any order, gives the batch heatmap."""
    setup, grid, images, jitter = case
    batch = Backprojector(setup, grid)
    batch.add_positions(range(setup.n_positions), images, jitter)
    inc = Backprojector(setup, grid)
    for i in (2, 0, 3, 1):
        inc.add_position(i, images[i], jitter[i])
    np.testing.assert_allclose(inc.heatmap, batch.heatmap, rtol=1e-12, atol=0)
    assert_close(inc.heatmap, reference(setup, grid, images, jitter))
    assert inc.updates == batch.updates == grid.n_voxels * setup.n_positions * setup.n_pixels


def test_incremental_in_order_is_bitwise_batch(case):
    """In acquisition order the same float64 additions happen in the same order: identical bits."""
    setup, grid, images, jitter = case
    batch = Backprojector(setup, grid)
    batch.add_positions(range(setup.n_positions), images, jitter)
    inc = Backprojector(setup, grid)
    for i in range(setup.n_positions):
        inc.add_position(i, images[i], jitter[i])
    assert np.array_equal(inc.heatmap, batch.heatmap)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 2.0])
def test_alpha_weights_match_reference(case, alpha):
    setup, grid, images, jitter = case
    bp = Backprojector(setup, grid, alpha=alpha)
    bp.add_positions(range(setup.n_positions), images, jitter)
    assert_close(bp.heatmap, reference(setup, grid, images, jitter, alpha))


def test_oriented_grid_matches_reference(case):
    """A rotated, anisotropic grid: the kernel's voxel positions follow the grid's axes."""
    setup, _, images, jitter = case
    t = np.radians(25)
    axes = np.array([[np.cos(t), 0, -np.sin(t)], [0, 1, 0], [np.sin(t), 0, np.cos(t)]])
    grid = VoxelGrid(origin=[-0.01, -0.015, 0.23], axes=axes, voxel_size=[0.006, 0.009, 0.004], shape=(3, 4, 6))
    bp = Backprojector(setup, grid)
    bp.add_positions(range(setup.n_positions), images, jitter)
    assert_close(bp.heatmap, reference(setup, grid, images, jitter))


def test_half_bin_jitter_is_not_rounded():
    """A single-bin pulse, jitter of 0.5 bin: the result is the interpolated one, not 0 or 1 bin."""
    setup = small_setup(n_positions=1, n_pixels=4)
    grid = small_grid(0.005)
    images = np.zeros((1, 4, setup.n_bins), dtype=np.float32)
    images[0, :, 40] = 1.0
    results = {}
    for shift in (0.0, 0.5, 1.0):
        bp = Backprojector(setup, grid)
        jitter = [shift * setup.time_bin_s]
        bp.add_positions([0], images, jitter)
        results[shift] = bp.heatmap.copy()
        assert_close(results[shift], reference(setup, grid, images, jitter))
    assert not np.allclose(results[0.5], results[0.0], rtol=1e-3)
    assert not np.allclose(results[0.5], results[1.0], rtol=1e-3)


def test_whole_bin_jitter_equals_shifted_image():
    """Physics: a jitter of +3 bins is the same as recording the image 3 bins later without jitter."""
    setup = small_setup(n_positions=2, n_pixels=6)
    grid = small_grid()
    rng = np.random.default_rng(3)
    images = np.zeros((2, 6, setup.n_bins), dtype=np.float32)
    images[:, :, 10:80] = rng.random((2, 6, 70))
    shifted = np.roll(images, 3, axis=2)
    late = Backprojector(setup, grid)
    late.add_positions([0, 1], shifted, [3 * setup.time_bin_s] * 2)
    on_time = Backprojector(setup, grid)
    on_time.add_positions([0, 1], images, [0.0, 0.0])
    assert_close(late.heatmap, on_time.heatmap)


def test_point_heat_peaks_at_the_point():
    """A point scatterer's transients backproject to a heatmap whose maximum is the voxel holding it."""
    setup = small_setup(n_positions=8, n_pixels=32, n_bins=128, time_bin_s=4e-12)
    point = np.array([0.004, -0.006, 0.251])
    scan = point_scan(setup, point[None])
    grid = VoxelGrid.from_world_box([-0.02, -0.02, 0.23], [0.02, 0.02, 0.27], 0.004)
    heat = backproject_scan(scan, grid).heatmap
    peak = np.unravel_index(np.argmax(heat), heat.shape)
    assert np.all(np.abs(grid.world_to_voxel(point) - np.array(peak)) <= 1.0)


def test_calibration_pixels_are_skipped():
    """Pixels under the calibration spot contribute nothing, however bright they are."""
    setup = small_setup(n_positions=2, n_pixels=12)
    grid = small_grid()
    rng = np.random.default_rng(4)
    images = rng.random((2, 12, setup.n_bins)).astype(np.float32)
    spot = CalibrationSpot(pixel=5, half_width_px=1, time_s=setup.time_start_s, counts=1.0)
    bright = images.copy()
    bright[:, 4:7] = 1e6
    scan = Scan(setup=setup, images=bright, acquired=np.ones(2, bool), jitter_s=np.zeros(2), power=np.ones(2),
                calibration_spot=spot)
    heat = backproject_scan(scan, grid).heatmap
    keep = spot.pixel_mask(12)
    ref = reference(setup.subset(pixels=keep), grid, images[:, keep], np.zeros(2))
    assert_close(heat, ref)


def test_unacquired_positions_are_skipped():
    setup = small_setup(n_positions=3, n_pixels=6)
    grid = small_grid()
    images = np.random.default_rng(5).random((3, 6, setup.n_bins)).astype(np.float32)
    acquired = np.array([True, False, True])
    scan = Scan(setup=setup, images=images, acquired=acquired, jitter_s=np.array([0.0, np.nan, 0.0]),
                power=np.ones(3))
    bp = backproject_scan(scan, grid)
    assert bp.positions_added == [0, 2]
    assert_close(bp.heatmap, reference(setup.subset(positions=[0, 2]), grid, images[[0, 2]], np.zeros(2)))


def test_downsampled_input_matches_reference_on_downsampled_data():
    """Pixel groups of 3 and time groups of 4 equal the reference run on the summed, averaged data."""
    setup = small_setup(n_positions=2, n_pixels=12, n_bins=96)
    grid = small_grid()
    images = np.random.default_rng(6).random((2, 12, 96)).astype(np.float32)
    jitter = np.array([1.3e-12, -4.1e-12])
    bp = Backprojector(setup, grid, pixel_factor=3, time_factor=4)
    bp.add_positions([0, 1], images, jitter)
    groups = pixel_groups(setup, None, 3)
    summed = np.stack([downsample_time(groups.apply(img), 4) for img in images])
    coarse = setup.subset(pixels=slice(0, groups.n_groups))
    ref = reference_backprojection(grid, setup.laser_spots, setup.laser_origin, groups.wall_points,
                                   setup.camera_origin, summed, jitter, setup.time_start_s,
                                   4 * setup.time_bin_s)
    assert coarse.n_pixels == 4
    assert_close(bp.heatmap, ref)


def test_point_images_land_where_the_geometry_says():
    """The synthetic transients used by these tests peak in the bin of the point's path length."""
    setup = small_setup(n_positions=2, n_pixels=4)
    point = np.array([0.0, 0.01, 0.25])
    img = point_images(setup, point[None])
    k = setup.window.bin_of_path(setup.path_lengths(point))
    assert np.array_equal(np.argmax(img, axis=2), k)
