"""Adaptive refinement (nlos_lab.reconstruct.adaptive) against the full fine grid.

The criterion: the surfaces adaptive refinement finds match the full fine grid's — depths within
0.2 mm — while it backprojects fewer voxels. Scans are smaller than the paper's (as the recovery tests):
depth comes from the time resolution, which fewer pixels and positions do not change.
"""

import numpy as np
import pytest

from nlos_lab.geometry import default_setup
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint
from nlos_lab.reconstruct.adaptive import (
    block_tiles,
    computed_mask,
    level_factors,
    level_grid,
    tile_size,
    trusted,
)
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels.gather import all_tiles
from nlos_lab.reconstruct.prepared import PreparedScan
from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene
from nlos_lab.simulate import simulate_scan

# module fixtures reconstruct whole simulated scans (seconds each); the fast lane leaves them out
pytestmark = pytest.mark.slow

DEPTH_TOL_M = 0.2e-3


def compare(scan, params):
    full = reconstruct(scan, params.with_(adaptive=False))
    adaptive = reconstruct(scan, params.with_(adaptive=True))
    return full, adaptive


def assert_same_surfaces(full, adaptive):
    """Same fine grid; every column with a surface in both has the same depth within 0.2 mm, and at least
    98 % of the full grid's surface columns are found."""
    assert adaptive.grid.shape == full.grid.shape
    np.testing.assert_allclose(adaptive.grid.origin, full.grid.origin)
    f, a = full.depth_map, adaptive.depth_map
    assert np.isfinite(f).sum() >= 10, "the test case must have surfaces"
    both = np.isfinite(f) & np.isfinite(a)
    assert both.sum() >= 0.98 * np.isfinite(f).sum()
    assert np.max(np.abs(f[both] - a[both])) <= DEPTH_TOL_M


@pytest.fixture(scope="module")
def letters():
    scene = make_scene("letters-iti")
    scan = simulate_scan(scene, setup=default_setup(n_positions=30, n_pixels=336), seed=2)
    # the fine preset's 1.7 mm voxels (where refinement pays); pixels /4 only to keep the test short
    return scene, compare(scan, preset("fine").with_(pixel_factor=4))


def test_letters_adaptive_matches_full_grid(letters):
    """letters-iti at the fine voxel size: same surfaces, same per-letter depth error within 0.2 mm, and
    fewer voxel·measurement updates than the full grid (refinement skipped empty blocks)."""
    scene, (full, adaptive) = letters
    assert_same_surfaces(full, adaptive)
    for k, depth in enumerate(LETTERS_DEPTH_M):
        err = []
        for rec in (full, adaptive):
            on = on_footprint(rec.points, scene.points[scene.part == k])
            assert on.sum() >= 10
            err.append(abs(dominant_depth(rec.points[on, 2]) - depth))
        assert abs(err[0] - err[1]) <= DEPTH_TOL_M, f"letter {k}"
    assert adaptive.timings["updates"] < full.timings["updates"]
    levels = adaptive.timings["adaptive_levels"]
    assert [lv["voxel_size_m"] for lv in levels] == sorted((lv["voxel_size_m"] for lv in levels), reverse=True)
    assert levels[-1]["voxel_size_m"] == pytest.approx(full.grid.voxel_size.max())
    assert levels[-1]["active_blocks"] < levels[-1]["total_blocks"]


def test_outside_the_active_blocks_nothing_is_reported(letters):
    """No surface point may come from a voxel that was not backprojected: there the three stages are 0."""
    _, (_, adaptive) = letters
    heat = adaptive.heatmap
    zero = heat == 0
    assert zero.any() and (~zero).any()
    assert np.all(adaptive.confidence[zero] <= 0)
    idx = np.round(adaptive.grid.world_to_voxel(adaptive.points)).astype(int)
    assert np.all(heat[tuple(idx.T)] != 0)


def test_inside_the_active_blocks_the_heatmap_is_the_full_grids(letters):
    """Same kernel, same voxels, same order of additions: the heatmaps agree to float64 rounding."""
    _, (full, adaptive) = letters
    done = adaptive.heatmap != 0
    np.testing.assert_allclose(adaptive.heatmap[done], full.heatmap[done], rtol=1e-12, atol=0)


def test_patch_with_a_box_starts_from_every_block():
    """With --box there is no coarse pass: refinement starts from all blocks and still matches the full grid."""
    scene = make_scene("patch")
    scan = simulate_scan(scene, setup=default_setup(n_positions=16, n_pixels=168), seed=3)
    c = scene.points.mean(axis=0)
    box = (c[0] - 0.03, c[0] + 0.03, c[1] - 0.03, c[1] + 0.03, c[2] - 0.03, c[2] + 0.03)
    full, adaptive = compare(scan, preset("balanced").with_(pixel_factor=4))
    assert_same_surfaces(full, adaptive)
    full_box = reconstruct(scan, preset("balanced").with_(pixel_factor=4), box=box)
    ad_box = reconstruct(scan, preset("balanced").with_(pixel_factor=4, adaptive=True), box=box)
    assert_same_surfaces(full_box, ad_box)
    assert len(ad_box.timings["adaptive_levels"]) == 4          # 8, 4, 2, 1 fine voxels: no coarse pass caps it


def test_level_factors_stop_at_the_coarse_voxel_and_the_block():
    assert level_factors(1.7e-3, 8e-3, 8) == [4, 2, 1]
    assert level_factors(3e-3, 8e-3, 8) == [2, 1]
    assert level_factors(1e-3, None, 8) == [8, 4, 2, 1]
    assert level_factors(1e-3, None, 6) == [2, 1]


def test_level_grid_covers_the_fine_grid_from_the_same_corner():
    """A level voxel is the union of factor³ fine voxels: same lower corner, same axes."""
    fine = VoxelGrid.from_world_box([-0.05, -0.04, 0.2], [0.05, 0.04, 0.27], 0.003)
    for f in (2, 4):
        g = level_grid(fine, f)
        lo_fine = fine.origin - 0.5 * fine.voxel_size @ fine.axes
        lo_level = g.origin - 0.5 * g.voxel_size @ g.axes
        np.testing.assert_allclose(lo_level, lo_fine, atol=1e-12)
        assert all(gs * f >= fs for gs, fs in zip(g.shape, fine.shape, strict=True))


@pytest.mark.parametrize("per_block", [1, 2, 4, 8])
def test_tiles_cover_the_active_blocks_and_exactly_the_computed_voxels(per_block):
    rng = np.random.default_rng(per_block)
    nb = (5, 4, 3)
    shape = (nb[0] * per_block - 1, nb[1] * per_block, nb[2] * per_block - (per_block > 1))
    active = rng.random(nb) < 0.3
    tile = tile_size(per_block)
    assert tile >= 8 and tile % per_block == 0
    tiles = block_tiles(active, shape, per_block, tile)
    covered = np.zeros(shape, bool)
    for a0, b0, c in tiles:
        assert not covered[a0:a0 + tile, b0:b0 + tile, c].any(), "tiles must not overlap"
        covered[a0:a0 + tile, b0:b0 + tile, c] = True
    np.testing.assert_array_equal(covered, computed_mask(active, shape, per_block, tile))
    blocks = np.repeat(np.repeat(np.repeat(active, per_block, 0), per_block, 1), per_block, 2)
    assert np.all(covered[blocks[:shape[0], :shape[1], :shape[2]]])


def test_filter_is_trusted_only_where_its_taps_were_computed():
    """A computed block next to uncomputed zeros: the jump would look like a surface to −∂²/∂w²."""
    computed = np.zeros((2, 2, 10), bool)
    computed[:, :, 2:6] = True
    t = trusted(computed, "d2w", (1, 1, 1), 3e-3)
    np.testing.assert_array_equal(t[0, 0], [False, False, False, True, True, False, False, False, False, False])
    full = np.ones((2, 2, 5), bool)
    assert trusted(full, "d2w", (1, 1, 1), 3e-3).all()          # the grid's own ends repeat their edge value


def test_tile_subset_equals_the_full_grid_on_its_voxels():
    """The kernel run on a list of tiles fills exactly those voxels, with the full run's values."""
    scene = make_scene("patch")
    scan = simulate_scan(scene, setup=default_setup(n_positions=6, n_pixels=64), seed=4)
    grid = VoxelGrid.from_world_box([-0.03, -0.03, 0.22], [0.03, 0.03, 0.28], 0.004)
    prep = PreparedScan(scan)
    full = np.zeros(grid.n_voxels)
    prep.backproject(full, grid, 1.0, tile_u=4, tile_v=4)
    tiles = all_tiles(grid.shape, 4, 4)[::3]
    part = np.zeros(grid.n_voxels)
    prep.backproject(part, grid, 1.0, tiles=tiles, tile_u=4, tile_v=4)
    mask = np.zeros(grid.shape, bool)
    for a0, b0, c in tiles:
        mask[a0:a0 + 4, b0:b0 + 4, c] = True
    mask = mask.ravel()
    assert np.abs(full).max() > 0
    np.testing.assert_array_equal(part[~mask], 0)
    np.testing.assert_allclose(part[mask], full[mask], rtol=1e-12, atol=0)
