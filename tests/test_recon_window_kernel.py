"""The window kernel (AVX-512) against the slow reference and the gather kernel, where its paths differ.

The general agreement (random images, jitter, α, oriented grids, paths outside the window, incremental =
batch) runs for both kernels in test_recon_kernel.py and test_recon_stability.py; here: the layouts, the
choice between the window lookup and a gather for paths spread wider than the window, the steps over four
lasers at once, tiles cut at the grid's edge, a subset of tiles, and random geometry against the gather
kernel (the choice of kernel: test_recon_kernel_choice.py).
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nlos_lab.geometry import TimeWindow, default_setup, fit_time_window
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels import layouts as K
from nlos_lab.reconstruct.kernels import selection as F
from nlos_lab.reconstruct.kernels import window as W
from nlos_lab.reconstruct.kernels.gather import all_tiles
from nlos_lab.reconstruct.kernels.simd import avx512_available
from nlos_lab.reconstruct.testing.reference import reference_backprojection

pytestmark = pytest.mark.skipif(not avx512_available(), reason="the window kernel needs a CPU with AVX-512F")

RTOL = 2e-5      # of the heatmap's maximum, as for the gather kernel (float32 bin positions and pixel sums)


def problem(n_bins=160, time_bin_s=4e-12, n_pixels=24, n_positions=5, seed=0):
    setup = default_setup(n_positions=n_positions, n_pixels=n_pixels, n_bins=n_bins, time_bin_s=time_bin_s)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]), margin_bins=20)
    rng = np.random.default_rng(seed)
    images = rng.random((n_positions, n_pixels, n_bins)).astype(np.float32)
    jitter = rng.normal(0, 2 * setup.time_bin_s, n_positions)
    return setup, images, jitter


def run(setup, grid, images, jitter, alpha=1.0, kernel="window", **kw):
    heat = np.zeros(grid.n_voxels)
    pixels = setup.wall_pixels
    r4 = np.linalg.norm(pixels - setup.camera_origin, axis=1)
    n_plain = F.run_kernel(heat, grid, setup.laser_spots, setup.r1(), jitter, pixels, r4,
                           K.time_major_images(images), setup.n_bins, setup.time_start_s, setup.time_bin_s, alpha,
                           layout="time-major", kernel=kernel, **kw)
    return heat.reshape(grid.shape), n_plain


def reference(setup, grid, images, jitter, alpha=1.0):
    return reference_backprojection(grid, setup.laser_spots, setup.laser_origin, setup.wall_pixels,
                                    setup.camera_origin, images, jitter, setup.time_start_s, setup.time_bin_s, alpha)


def assert_close(heat, ref):
    scale = float(np.abs(ref).max())
    assert scale > 0, "the test case must have signal"
    np.testing.assert_allclose(heat / scale, ref / scale, rtol=0, atol=RTOL)


def test_window_layout_from_time_major_equals_the_direct_layout():
    """Bin b of pixel j at EXTRA + PAD_FRONT + b of row j, zeros around it, whichever way it is built."""
    rng = np.random.default_rng(3)
    images = rng.random((3, 21, 37)).astype(np.float32)
    direct = W.window_images(images)
    row = W.window_row(37)
    assert row % 16 == 0 and row >= W.EXTRA + K.PAD_FRONT + 37 + K.PAD_BACK + W.WINDOW
    view = direct.reshape(3, 21, row)
    first = W.EXTRA + K.PAD_FRONT
    np.testing.assert_array_equal(view[:, :, first:first + 37], images)
    assert not view[:, :, :first].any() and not view[:, :, first + 37:].any()
    np.testing.assert_array_equal(W.windows_from_time_major(K.time_major_images(images), 21, 37), direct)
    np.testing.assert_array_equal(W.time_major_from_windows(direct, 21, 37), K.time_major_images(images))


@pytest.mark.parametrize("alpha", [1.0, 0.0, 0.5])
def test_fine_voxels_take_the_window_path_and_match_the_reference(alpha):
    """2 mm voxels at 4 ps bins: a group's 16 paths span a few bins, every (group, laser) uses the window."""
    setup, images, jitter = problem()
    grid = VoxelGrid.from_world_box([-0.01, -0.012, 0.235], [0.01, 0.012, 0.26], 0.002)
    heat, n_gathered = run(setup, grid, images, jitter, alpha)
    assert n_gathered == 0
    assert_close(heat, reference(setup, grid, images, jitter, alpha))


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_coarse_voxels_at_fine_bins_are_gathered_and_match_the_reference(alpha):
    """3 cm voxels at 1 ps bins: a group's paths spread over far more than the 32-bin window, so those
    (group, laser, pixel) steps gather their bins (clamped into the row); the heatmap is still the
    definition's."""
    setup, images, jitter = problem(n_bins=600, time_bin_s=1e-12)
    grid = VoxelGrid.from_world_box([-0.06, -0.06, 0.2], [0.06, 0.06, 0.29], 0.03)
    heat, n_gathered = run(setup, grid, images, jitter, alpha)
    assert n_gathered > 0
    assert_close(heat, reference(setup, grid, images, jitter, alpha))


def test_mixed_paths_equal_the_gather_kernel_to_float32_rounding():
    """Middle-sized voxels, where some steps fit the window and some do not (and whole blocks of four
    lasers fit or not): the window kernel agrees with the gather kernel voxel by voxel, and both with the
    reference."""
    setup, images, jitter = problem(n_bins=400, time_bin_s=1.5e-12, n_pixels=40, n_positions=8, seed=4)
    grid = VoxelGrid.from_world_box([-0.05, -0.04, 0.22], [0.05, 0.04, 0.28], 0.008)
    win, n_gathered = run(setup, grid, images, jitter)
    gather, _ = run(setup, grid, images, jitter, kernel="gather")
    steps = (-(-grid.shape[0] // 4) * -(-grid.shape[1] // 4) * grid.shape[2]) * setup.n_positions * setup.n_pixels
    assert 0 < n_gathered < steps
    assert_close(win, gather)
    assert_close(win, reference(setup, grid, images, jitter))


def test_edge_tiles_and_a_subset_of_tiles():
    """A grid whose sides are not multiples of the 4 × 4 groups or the tiles, computed over a subset of
    8 × 8 tiles (as the adaptive refinement does): the tiles' voxels are the reference's, the rest stays 0."""
    setup, images, jitter = problem()
    grid = VoxelGrid.from_world_box([-0.013, -0.011, 0.24], [0.013, 0.011, 0.25], 0.002)
    assert grid.shape[0] % 4 and grid.shape[1] % 4
    tiles = all_tiles(grid.shape, 8, 8)[::3]
    heat, _ = run(setup, grid, images, jitter, tile_u=8, tile_v=8, tiles=tiles)
    mask = np.zeros(grid.shape, dtype=bool)
    for a0, b0, c in tiles:
        mask[a0:a0 + 8, b0:b0 + 8, c] = True
    ref = reference(setup, grid, images, jitter)
    assert_close(np.where(mask, heat, 0.0), np.where(mask, ref, 0.0))
    assert not heat[~mask].any()


def test_adding_to_an_existing_heatmap_continues_it_bit_for_bit():
    """Two calls (positions 0–1, then 2–4) give the same bits as one call, in which positions 0–3 go
    through the four-laser steps: the float64 accumulator starts from the heatmap, and every path (window,
    gather, one or four lasers per step) computes a laser's terms with the same arithmetic."""
    setup, images, jitter = problem(n_bins=400, time_bin_s=1.5e-12, n_pixels=40, n_positions=5, seed=4)
    grid = VoxelGrid.from_world_box([-0.05, -0.04, 0.22], [0.05, 0.04, 0.28], 0.008)
    pixels = setup.wall_pixels
    r4 = np.linalg.norm(pixels - setup.camera_origin, axis=1)
    tm = K.time_major_images(images)
    one = np.zeros(grid.n_voxels)
    F.run_kernel(one, grid, setup.laser_spots, setup.r1(), jitter, pixels, r4, tm, setup.n_bins,
                 setup.time_start_s, setup.time_bin_s, 1.0, layout="time-major", kernel="window")
    two = np.zeros(grid.n_voxels)
    for sl in (slice(0, 2), slice(2, 5)):
        F.run_kernel(two, grid, setup.laser_spots[sl], setup.r1()[sl], jitter[sl], pixels, r4, tm[sl],
                     setup.n_bins, setup.time_start_s, setup.time_bin_s, 1.0, layout="time-major", kernel="window")
    assert np.array_equal(one, two)


@pytest.mark.parametrize("given", ["pixel-major", "time-major", "window"])
@pytest.mark.parametrize("kernel", ["gather", "window"])
def test_images_in_any_layout_give_the_same_heatmap(given, kernel):
    """run_kernel converts images that are not in the kernel's layout: same heatmap whatever is given."""
    setup, images, jitter = problem(n_positions=3)
    grid = VoxelGrid.from_world_box([-0.01, -0.01, 0.24], [0.01, 0.01, 0.25], 0.004)
    pixels = setup.wall_pixels
    r4 = np.linalg.norm(pixels - setup.camera_origin, axis=1)
    made = {"pixel-major": K.pad_images, "time-major": K.time_major_images, "window": W.window_images}
    heats = []
    for layout in ("time-major" if kernel == "gather" else "window", given):
        heat = np.zeros(grid.n_voxels)
        F.run_kernel(heat, grid, setup.laser_spots, setup.r1(), jitter, pixels, r4, made[layout](images),
                     setup.n_bins, setup.time_start_s, setup.time_bin_s, 1.0, layout=layout, kernel=kernel)
        heats.append(heat)
    assert np.array_equal(heats[0], heats[1]) and heats[0].any()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(voxel_mm=st.floats(1.0, 30.0), bin_ps=st.floats(0.5, 8.0), tilt_deg=st.floats(-40.0, 40.0),
       depth_m=st.floats(0.12, 0.6), window_shift_bins=st.integers(-150, 150), alpha=st.sampled_from([1.0, 0.0, 1.5]),
       seed=st.integers(0, 2**16))
def test_window_kernel_equals_the_gather_kernel_on_random_geometry(voxel_mm, bin_ps, tilt_deg, depth_m,
                                                                   window_shift_bins, alpha, seed):
    """Any voxel size against any bin width (window lookups, gathered steps or both), tilted grids, a time
    window shifted so that paths fall before, inside or after it: the window kernel computes the gather
    kernel's heatmap to float32 rounding. A lane read from the wrong bin of its window would show here."""
    rng = np.random.default_rng(seed)
    n_bins = 96
    setup = default_setup(n_positions=5, n_pixels=20, n_bins=n_bins, time_bin_s=bin_ps * 1e-12)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, depth_m]]), margin_bins=30)
    w = setup.window
    setup = setup.with_window(TimeWindow(w.time_start_s + window_shift_bins * w.time_bin_s, w.time_bin_s, w.n_bins))
    images = rng.random((5, 20, n_bins)).astype(np.float32)
    jitter = rng.normal(0, 2 * setup.time_bin_s, 5)
    t = np.radians(tilt_deg)
    axes = np.array([[np.cos(t), 0, -np.sin(t)], [0, 1, 0], [np.sin(t), 0, np.cos(t)]])
    v = voxel_mm * 1e-3
    grid = VoxelGrid(origin=[-3 * v, -2.5 * v, depth_m], axes=axes, voxel_size=[v, 0.8 * v, v], shape=(7, 6, 3))
    win, _ = run(setup, grid, images, jitter, alpha)
    gather, _ = run(setup, grid, images, jitter, alpha, kernel="gather")
    scale = max(float(np.abs(gather).max()), 1e-30)
    np.testing.assert_allclose(win / scale, gather / scale, rtol=0, atol=RTOL)
