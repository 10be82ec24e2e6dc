"""The pieces the fast kernels add for speed, each against the plain definition it must reproduce.

* the time-major image layout the kernel reads (both ways of building it, same values, zero padding);
* :class:`PreparedScan` (measurements corrected and grouped once) against :class:`Backprojector` and the
  slow reference, with a calibration spot, downsampling and sub-bin jitter;
* the block-wise reach test of the coarse pass against the per-voxel test it replaces (same mask).
"""

import numpy as np
import pytest

from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.reconstruct.backprojection import Backprojector
from nlos_lab.reconstruct.coarse import path_ranges, reachable_mask, window_path_range
from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
from nlos_lab.reconstruct.kernels.layouts import (
    PAD_FRONT,
    pad_images,
    time_major_from_padded,
    time_major_images,
    time_major_rows,
    time_major_stride,
)
from nlos_lab.reconstruct.measurements import downsample_time, pixel_groups
from nlos_lab.reconstruct.prepared import PreparedScan
from nlos_lab.reconstruct.testing.reference import reference_backprojection
from nlos_lab.scan import CalibrationSpot, Scan


@pytest.mark.slow
def test_time_major_layout_holds_bin_r_minus_1_of_every_pixel_in_row_r():
    rng = np.random.default_rng(0)
    images = rng.random((3, 21, 37)).astype(np.float32)
    tm = time_major_images(images)
    rows, stride = time_major_rows(37), time_major_stride(21)
    assert stride % 16 == 0 and stride >= 21 and rows == 37 + 3
    view = tm.reshape(3, rows, stride)
    np.testing.assert_array_equal(view[:, PAD_FRONT:PAD_FRONT + 37, :21], images.transpose(0, 2, 1))
    assert not view[:, 0].any() and not view[:, 38:].any() and not view[:, :, 21:].any()
    np.testing.assert_array_equal(time_major_from_padded(pad_images(images), 21, 37), tm)


def _scan(rng):
    setup = default_setup(n_positions=5, n_pixels=40, n_bins=120, time_bin_s=5e-12)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]), margin_bins=30)
    images = rng.random((5, 40, 120)).astype(np.float32)
    acquired = np.array([True, True, False, True, True])
    jitter = rng.normal(0, 2 * setup.time_bin_s, 5)
    spot = CalibrationSpot(pixel=12, half_width_px=2, time_s=setup.time_start_s, counts=100.0)
    return Scan(setup=setup, images=images, acquired=acquired, jitter_s=jitter, power=np.ones(5),
                calibration_spot=spot)


@pytest.mark.slow
@pytest.mark.usefixtures("each_kernel")
@pytest.mark.parametrize("factors", [(1, 1), (3, 2)])
def test_prepared_scan_backprojects_like_the_backprojector_and_the_reference(factors):
    """Same heatmap as Backprojector (float64 rounding) and as the reference definition (float32 level)."""
    rng = np.random.default_rng(5)
    scan = _scan(rng)
    pf, tf = factors
    grid = VoxelGrid.from_world_box([-0.02, -0.03, 0.22], [0.03, 0.02, 0.28], [0.01, 0.008, 0.006])
    prep = PreparedScan(scan, pixel_factor=pf, time_factor=tf)
    assert prep.positions == [0, 1, 3, 4]
    heat = np.zeros(grid.n_voxels)
    prep.backproject(heat, grid, 1.0, chunk=3)
    bp = Backprojector(scan.setup, grid, usable_pixels=scan.usable_pixels(), pixel_factor=pf, time_factor=tf)
    bp.add_scan(scan, chunk=3)
    np.testing.assert_allclose(heat.reshape(grid.shape), bp.heatmap, rtol=1e-12, atol=0)
    groups = pixel_groups(scan.setup, scan.usable_pixels(), pf)
    imgs = np.stack([downsample_time(groups.apply(scan.corrected_image(i)), tf) for i in prep.positions])
    ref = reference_backprojection(grid, scan.setup.laser_spots[prep.positions], scan.setup.laser_origin,
                                   groups.wall_points, scan.setup.camera_origin, imgs, scan.jitter_s[prep.positions],
                                   scan.setup.time_start_s, scan.setup.time_bin_s * tf, 1.0)
    scale = np.abs(ref).max()
    assert scale > 0
    np.testing.assert_allclose(heat.reshape(grid.shape) / scale, ref / scale, rtol=0, atol=2e-5)


@pytest.mark.parametrize("voxel_m", [0.005, 0.008, 0.011])
def test_block_reach_test_equals_the_per_voxel_test(voxel_m):
    """Deciding 2³ blocks first (2-Lipschitz bound) gives exactly the per-voxel mask."""
    setup = default_setup(n_positions=8, n_pixels=48)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]))
    jitter = np.array([1e-12, -2e-12])
    cube = VoxelGrid.from_extent(wall_frame(setup.wall_normal), np.array([-0.2, -0.2, 0.0]),
                                 np.array([0.2, 0.2, 0.4]), voxel_m)
    mask = reachable_mask(setup, cube, jitter)
    lo, hi = path_ranges(setup, cube.centres().reshape(-1, 3))
    w_lo, w_hi = window_path_range(setup, jitter)
    slack = 2 * cube.half_diagonal_m
    expected = ((hi + slack >= w_lo) & (lo - slack <= w_hi)).reshape(cube.shape)
    assert expected.any() and not expected.all(), "the cube must cross the reach's boundary"
    np.testing.assert_array_equal(mask, expected)
