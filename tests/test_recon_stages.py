"""Grid transforms, filters, confidence, surface extraction, search volume: each stage on its own."""

import numpy as np
import pytest

from nlos_lab.errors import InvalidParameterError, ReconstructionError
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.reconstruct.coarse import (
    check_box_reach,
    fine_grid,
    object_voxels,
    path_ranges,
    principal_axes,
    reachable_mask,
    search_grid,
)
from nlos_lab.reconstruct.filters import apply_filter, confidence, laplacian_of_gaussian, second_derivative_w
from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
from nlos_lab.reconstruct.params import PRESETS, preset
from nlos_lab.reconstruct.surfaces import extract_surface


def rotated_grid():
    t = np.radians(30)
    axes = np.array([[np.cos(t), np.sin(t), 0], [-np.sin(t), np.cos(t), 0], [0, 0, 1.0]])
    return VoxelGrid(origin=[0.01, -0.02, 0.2], axes=axes, voxel_size=[0.002, 0.003, 0.004], shape=(5, 6, 7))


def test_world_voxel_round_trip():
    grid = rotated_grid()
    idx = np.random.default_rng(0).random((20, 3)) * np.array(grid.shape)
    np.testing.assert_allclose(grid.world_to_voxel(grid.voxel_to_world(idx)), idx, atol=1e-12)
    # moving one voxel along w moves voxel_size[2] along axes[2]
    step = grid.voxel_to_world([1, 2, 4]) - grid.voxel_to_world([1, 2, 3])
    np.testing.assert_allclose(step, 0.004 * grid.axes[2], atol=1e-15)
    assert grid.centres().shape == (5, 6, 7, 3)
    np.testing.assert_allclose(grid.centres()[0, 0, 0], grid.origin)


def test_box_grid_covers_the_box():
    grid = VoxelGrid.from_world_box([-0.05, -0.03, 0.2], [0.05, 0.03, 0.3], 0.007)
    corners = grid.corners()
    assert np.all(corners.min(axis=0) <= [-0.05, -0.03, 0.2]) and np.all(corners.max(axis=0) >= [0.05, 0.03, 0.3])
    assert grid.shape == (15, 9, 15)
    assert VoxelGrid.from_dict(grid.to_dict()).shape == grid.shape


def test_grid_rejects_bad_axes_and_facing():
    with pytest.raises(InvalidParameterError, match="orthonormal"):
        VoxelGrid(origin=[0, 0, 0], axes=[[1, 0, 0], [1, 0, 0], [0, 0, 1]], voxel_size=0.01, shape=(2, 2, 2))
    flipped = VoxelGrid(origin=[0, 0, 0.2], axes=[[1, 0, 0], [0, -1, 0], [0, 0, -1]], voxel_size=0.01,
                        shape=(2, 2, 2))
    with pytest.raises(InvalidParameterError, match="away from the wall"):
        flipped.check_facing([0, 0, 1])


def test_wall_frame_is_identity_for_the_standard_wall():
    np.testing.assert_allclose(wall_frame([0, 0, 1]), np.eye(3))
    tilted = wall_frame(np.array([0.0, 0.6, 0.8]))
    np.testing.assert_allclose(tilted @ tilted.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(tilted[2], [0.0, 0.6, 0.8])


def test_second_derivative_of_a_parabola_and_a_ridge():
    """−d²/dw² of a·w² is −2a everywhere inside; a ridge (surface) gives a positive peak at its centre."""
    w = np.arange(12, dtype=float)
    heat = np.broadcast_to(3.0 * w**2, (2, 3, 12))
    out = second_derivative_w(heat)
    np.testing.assert_allclose(out[:, :, 1:-1], -6.0)
    ridge = np.broadcast_to(np.exp(-0.5 * ((w - 6) / 1.5) ** 2), (2, 2, 12))
    f = second_derivative_w(ridge)
    assert np.all(np.argmax(f, axis=2) == 6) and f[0, 0, 6] > 0


def test_log_filter_peaks_on_a_blob():
    g = np.indices((15, 15, 15)).astype(float)
    blob = np.exp(-0.5 * ((g - 7) ** 2).sum(axis=0) / 2.0**2)
    f = laplacian_of_gaussian(blob, 2e-3, [1e-3] * 3)
    assert np.unravel_index(np.argmax(f), f.shape) == (7, 7, 7)
    with pytest.raises(InvalidParameterError, match="positive length"):
        laplacian_of_gaussian(blob, 0.0, [1e-3] * 3)
    with pytest.raises(InvalidParameterError, match="unknown filter"):
        apply_filter(blob, "sobel")


def test_confidence_formula():
    """V' = tanh(20(V − 0.3))·V/m_loc on the clipped, max-normalised filtered heatmap."""
    filt = np.zeros((30, 1, 1))
    filt[5, 0, 0] = 10.0        # global maximum: V = 1
    filt[25, 0, 0] = 4.0        # alone in its window: V = 0.4, m_loc = 0.4
    filt[26, 0, 0] = -7.0       # negative: clipped to 0
    conf = confidence(filt, window=5)
    assert conf[5, 0, 0] == pytest.approx(np.tanh(20 * 0.7))
    assert conf[25, 0, 0] == pytest.approx(np.tanh(20 * 0.1) * 1.0)
    assert conf[26, 0, 0] == 0.0
    assert np.all(conf[10:20] == 0.0)
    # a larger window sees the global peak: m_loc = 1 for the second voxel
    wide = confidence(filt, window=60)
    assert wide[25, 0, 0] == pytest.approx(np.tanh(2.0) * 0.4)


def test_surface_depth_is_sub_voxel():
    """A Gaussian heat ridge centred between voxel centres: the refined depth is the ridge's centre."""
    grid = VoxelGrid(origin=[0, 0, 0.2], axes=np.eye(3), voxel_size=[0.003, 0.003, 0.003], shape=(3, 4, 20))
    true_c = 8.37
    c = np.arange(20)
    heat = np.broadcast_to(np.exp(-0.5 * ((c - true_c) / 0.9) ** 2), grid.shape).copy()
    filt = second_derivative_w(heat)
    conf = confidence(filt, window=20)
    surf = extract_surface(conf, filt, grid, [0, 0, 0], [0, 0, 1], threshold=0.5, heatmap=heat)
    assert len(surf.points) == 12
    np.testing.assert_allclose(surf.depth_map, 0.2 + true_c * 0.003, atol=1e-9)
    np.testing.assert_allclose(surf.points[:, 2], 0.2 + true_c * 0.003, atol=1e-9)


def test_surface_keeps_every_layer_and_the_most_confident_for_depth():
    grid = VoxelGrid(origin=[0, 0, 0.1], axes=np.eye(3), voxel_size=0.01, shape=(1, 1, 20))
    c = np.arange(20)
    heat = (np.exp(-0.5 * ((c - 5) / 1.0) ** 2) + 0.8 * np.exp(-0.5 * ((c - 14) / 1.0) ** 2))[None, None]
    filt = second_derivative_w(heat)
    conf = confidence(filt, window=3)
    surf = extract_surface(conf, filt, grid, [0, 0, 0], [0, 0, 1], heatmap=heat)
    assert len(surf.points) == 2
    assert surf.depth_map[0, 0] == pytest.approx(0.15, abs=1e-3)


def test_reach_is_exact_for_path_ranges():
    """Path ranges computed by the kernel equal the geometry's own path_range."""
    setup = default_setup(n_positions=6, n_pixels=20)
    pts = np.array([[0.0, 0.0, 0.25], [0.1, -0.05, 0.1]])
    lo, hi = path_ranges(setup, pts)
    for q, p in enumerate(pts):
        ref_lo, ref_hi = setup.path_range(p[None])
        assert lo[q] == pytest.approx(ref_lo) and hi[q] == pytest.approx(ref_hi)


def test_search_grid_contains_the_window_and_no_more():
    setup = default_setup(n_positions=8, n_pixels=32)
    setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]))
    grid = search_grid(setup, 0.008)
    mask = reachable_mask(setup, grid)
    assert mask.any()
    # the point the window was placed on is inside the search grid
    idx = grid.world_to_voxel([0.0, 0.0, 0.25])
    assert np.all(idx >= -0.5) and np.all(idx <= np.array(grid.shape) - 0.5)
    # the grid is the bounding box of reachable voxels: each face holds a reachable voxel
    for axis in range(3):
        assert np.take(mask, 0, axis=axis).any() and np.take(mask, -1, axis=axis).any()
    check_box_reach(setup, VoxelGrid.from_world_box([-0.02, -0.02, 0.24], [0.02, 0.02, 0.26], 0.004))
    with pytest.raises(InvalidParameterError, match="outside the time window's reach"):
        check_box_reach(setup, VoxelGrid.from_world_box([-0.02, -0.02, 0.9], [0.02, 0.02, 0.95], 0.004))


def test_principal_axes_of_a_tilted_slab_face_away_from_the_wall():
    rng = np.random.default_rng(2)
    t = np.radians(20)
    normal = np.array([np.sin(t), 0, np.cos(t)])
    u = np.array([np.cos(t), 0, -np.sin(t)])
    pts = rng.normal(size=(500, 1)) * 0.05 * u + rng.normal(size=(500, 1)) * 0.03 * np.array([0, 1, 0]) \
        + rng.normal(size=(500, 1)) * 0.002 * normal + [0, 0, 0.25]
    axes = principal_axes(pts, np.ones(500), [0, 0, 1])
    assert axes[2] @ normal == pytest.approx(1.0, abs=1e-2)
    assert abs(axes[0] @ u) == pytest.approx(1.0, abs=1e-2)
    np.testing.assert_allclose(np.cross(axes[0], axes[1]), axes[2], atol=1e-9)
    coarse = VoxelGrid.from_world_box([-0.1, -0.1, 0.2], [0.1, 0.1, 0.3], 0.008)
    grid = fine_grid(pts, np.ones(500), coarse, [0, 0, 1], 0.003, 0.01)
    inside = grid.world_to_voxel(pts)
    assert np.all(inside >= 0) and np.all(inside <= np.array(grid.shape) - 1)


def test_object_voxels_drop_weak_ghost_parts():
    conf = np.zeros((20, 20, 20))
    heat = np.zeros_like(conf)
    conf[5, 5, 5] = conf[5, 5, 6] = 0.9
    heat[5, 5, 5] = 1.0
    conf[15, 15, 15] = 0.9           # a confident but dim part
    heat[15, 15, 15] = 0.3
    grid = VoxelGrid(origin=[0, 0, 0], axes=np.eye(3), voxel_size=0.01, shape=(20, 20, 20))
    pts, _ = object_voxels(conf, grid, 0.5, heat=heat, min_heat=0.6)
    np.testing.assert_allclose(pts, [[0.05, 0.05, 0.05], [0.05, 0.05, 0.06]])
    with pytest.raises(ReconstructionError, match="no object"):
        fine_grid(np.zeros((0, 3)), np.zeros(0), grid, [0, 0, 1], 0.003, 0.01)


def test_presets():
    assert preset("fine").voxel_size_m == pytest.approx(1.7e-3)
    assert PRESETS["fast"].voxel_size_m > PRESETS["balanced"].voxel_size_m > PRESETS["fine"].voxel_size_m
    with pytest.raises(InvalidParameterError, match="unknown preset 'ultra'"):
        preset("ultra")
