"""The fine grid the coarse pass chooses contains the whole object: tilted boards, separate objects at
different depths, objects beyond the search cube's nominal depth.

"Visible footprint" of a board: the board points that the capture can see head-on, i.e. where the path
ellipsoid of some (laser spot, sensor point) pair is tangent to the board. For a board point s with normal
n and a sensor point w, the mirror image of the direction to w about n must hit the wall inside the area
the laser spots span (for a confocal capture, w = L: the board normal through s hits the scanned area).
Points outside it reflect no first return towards the wall's scanned area; backprojection cannot place
them and they are left out of the coverage measure.

Coverage: a visible board sample counts as covered when a surface point lies within 1 cm of it laterally
(in x, y) and within 1.5 cm of its depth.
"""

import math

import numba
import numpy as np
import pytest
from scipy.spatial import cKDTree

from nlos_lab.forward import render_paired
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow, default_setup
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.scan import Scan
from nlos_lab.scenes import Scene, mesh_samples, patch
from nlos_lab.simulate import simulate_scan


def board(centre, width_m, height_m, tilt_deg, spacing_m):
    """A rectangle (two triangles) tilted by ``tilt_deg`` about the vertical axis: deeper towards +x."""
    t = math.radians(tilt_deg)
    u = np.array([math.cos(t), 0.0, math.sin(t)])
    v = np.array([0.0, 1.0, 0.0])
    c = np.asarray(centre, dtype=np.float64)
    verts = np.array([c - u * width_m / 2 - v * height_m / 2, c + u * width_m / 2 - v * height_m / 2,
                      c + u * width_m / 2 + v * height_m / 2, c - u * width_m / 2 + v * height_m / 2])
    return mesh_samples(verts, np.array([[0, 1, 2], [0, 2, 3]]), spacing_m=spacing_m, two_sided=True, name="board")


def visible(scene: Scene, laser_spots, sensor_points) -> np.ndarray:
    """(M,) bool: the board's visible footprint (module docstring)."""
    lo, hi = laser_spots.min(axis=0), laser_spots.max(axis=0)
    n = scene.normals
    vis = np.zeros(len(scene.points), dtype=bool)
    for w in sensor_points:
        b = w - scene.points
        b /= np.linalg.norm(b, axis=1)[:, None]
        a = 2 * np.einsum("ij,ij->i", n, b)[:, None] * n - b
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -scene.points[:, 2] / a[:, 2]
        hit = scene.points + t[:, None] * a
        vis |= (t > 0) & np.all((hit[:, :2] >= lo[:2]) & (hit[:, :2] <= hi[:2]), axis=1)
    return vis


def coverage(points, truth) -> float:
    if len(points) == 0:
        return 0.0
    near = cKDTree(points[:, :2]).query_ball_point(truth[:, :2], 0.01)
    return float(np.mean([any(abs(points[j, 2] - g[2]) <= 0.015 for j in idx)
                          for idx, g in zip(near, truth, strict=True)]))


def inside(grid, points) -> np.ndarray:
    idx = grid.world_to_voxel(points)
    return np.all((idx >= -0.5) & (idx <= np.asarray(grid.shape) - 0.5), axis=1)


@pytest.fixture(scope="module")
def confocal_board():
    return confocal_board_scan()


def confocal_board_scan():
    """A 40 × 30 cm board tilted 30° (0.65–0.85 m from the wall) behind a confocal 64 × 64 scan over 0.8 m,
    rendered by the forward model (16 ps bins, 30 ps response), Poisson noise at 500 counts peak."""
    n = 64
    xs = np.linspace(-0.4, 0.4, n)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n, n))], axis=-1).reshape(-1, 3)
    bin_s = 16e-12
    setup = Setup([0.1, 0.0, 0.6], [-0.1, 0.0, 0.6], spots, spots, [0.0, 0.0, 1.0], TimeWindow(0.0, bin_s, 1),
                  fwhm_s=30e-12)
    scene = board((-0.2, 0.0, 0.75), 0.40, 0.30, 30.0, 0.004)
    # measurement n's path through s is r1_n + |L_n − s| + |s − S_n| + r4_n (not the (N, P) product of pairs)
    pts = scene.points[::50]
    paths = (setup.r1()[None, :] + np.linalg.norm(setup.laser_spots[None] - pts[:, None], axis=2)
             + np.linalg.norm(setup.wall_pixels[None] - pts[:, None], axis=2) + setup.r4()[None, :])
    setup = setup.with_window(TimeWindow(float(paths.min()) / C_M_PER_S - 20 * bin_s, bin_s, 384))
    # 4096 one-measurement renders: each is tiny, so waking the thread pool for each costs more than it saves
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        counts = render_paired(setup, scene)
    finally:
        numba.set_num_threads(threads)
    counts *= 500.0 / counts.max()
    images = np.random.default_rng(0).poisson(counts).astype(np.float32)
    n_meas = setup.n_positions
    scan = Scan(setup=setup, images=images, acquired=np.ones(n_meas, bool), jitter_s=np.zeros(n_meas),
                power=np.ones(n_meas), layout="paired")
    return scan, scene


@pytest.mark.slow
def test_tilted_board_of_a_confocal_capture_is_inside_the_grid_and_covered(confocal_board):
    """The default command (balanced, no box) on the large tilted board: its far end lies deeper than the
    search cube's nominal 0.8 m and is dimmer than the near end, yet the fine grid contains the whole
    visible board and ≥ 90 % of it is covered by surface points within 1.5 cm of its depth."""
    scan, scene = confocal_board
    vis = visible(scene, scan.setup.laser_spots, scan.setup.laser_spots[::97])
    assert vis.mean() > 0.8                      # the test is about a board the capture sees almost whole
    recon = reconstruct(scan, preset("balanced"))
    truth = scene.points[vis]
    assert inside(recon.grid, truth).mean() >= 0.99
    assert coverage(recon.points, truth) >= 0.90
    # and the surface stays on the board
    dist, _ = cKDTree(scene.points).query(recon.points)
    assert np.mean(dist <= 0.015) >= 0.95


def streak_board_scan():
    scene = board((-0.1, 0.0, 0.25), 0.20, 0.15, 30.0, 0.002)
    return simulate_scan(scene, default_setup(n_positions=60, n_pixels=336), seed=0), scene


@pytest.mark.slow
def test_tilted_board_on_the_streak_bench_is_inside_the_grid_and_covered():
    """A 20 × 15 cm board tilted 30° at 25 cm on the paper's bench (60 positions, 336 pixels): the coarse
    pass's confident voxels stop short of its dimmer far end; the grid still contains the visible board
    and ≥ 90 % of it is covered."""
    scan, scene = streak_board_scan()
    vis = visible(scene, scan.setup.laser_spots, scan.setup.wall_pixels)
    recon = reconstruct(scan, preset("balanced"))
    truth = scene.points[vis]
    assert inside(recon.grid, truth).mean() >= 0.99
    assert coverage(recon.points, truth) >= 0.90


@pytest.mark.slow
def test_two_objects_twenty_centimetres_apart_in_depth_are_both_inside():
    """A 3 cm patch at 20 cm and a 6 cm patch at 40 cm (the search cube's nominal far face) on the bench
    with 4 ps bins: both inside the fine grid, both found at their depths (within 1 cm)."""
    a = patch(centre=(-0.04, 0.0, 0.20), size_m=0.03)
    b = patch(centre=(0.04, 0.0, 0.40), size_m=0.06)
    scene = Scene("two patches", *(np.concatenate([getattr(a, k), getattr(b, k)])
                                   for k in ("points", "normals", "areas", "albedo")))
    scan = simulate_scan(scene, default_setup(n_positions=24, n_pixels=168, time_bin_s=4e-12), seed=0)
    recon = reconstruct(scan, preset("fast"))
    for part in (a, b):
        assert inside(recon.grid, part.points).all()
        near = recon.points[np.linalg.norm(recon.points - part.centroid(), axis=1) < 0.03]
        assert len(near) >= 5
        assert abs(np.median(near[:, 2]) - part.centroid()[2]) <= 0.01


@pytest.mark.slow
def test_a_grid_over_the_voxel_limit_gets_a_coarser_voxel_not_a_smaller_box(confocal_board):
    """With a voxel limit too small for the board at the requested 1 mm voxel, backprojection's fine grid
    takes a coarser voxel that the limit allows instead of cutting the object's extent: it still holds the
    whole visible board, and the reconstruction records why its voxel differs from the one asked for."""
    scan, scene = confocal_board
    recon = reconstruct(scan, preset("balanced").with_(method="bp", voxel_size_m=1e-3, max_voxels=1_000_000))
    assert recon.grid.n_voxels <= 1_000_000 and float(recon.grid.voxel_size.max()) > 1e-3
    assert "1 M" in recon.parameters["coarse"]["voxel_note"] or "limit" in recon.parameters["coarse"]["voxel_note"]
    vis = visible(scene, scan.setup.laser_spots, scan.setup.laser_spots[::97])
    assert inside(recon.grid, scene.points[vis]).mean() >= 0.99
