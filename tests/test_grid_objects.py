"""The automatic fine grid: every object kept, the voxel fitted to the limit, the grid turned only for a reason.

The coarse pass is run here the way ``nlos_lab.reconstruct.reconstruct`` runs it: backprojection of the
downsampled input onto the search grid, the filter, the confidence, then the object mask, the extent and
the fine grid of ``nlos_lab.reconstruct.coarse``. The scans are reduced to fit two CPU cores (24 or 20
positions, 168 or 224 pixels). That thins the lateral sampling, but the depths come from the time bins,
which are unchanged.
"""

import math

import numpy as np
import pytest

from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow, default_setup
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.accuracy import on_footprint
from nlos_lab.reconstruct.backprojection import backproject_scan
from nlos_lab.reconstruct.coarse import (
    MIN_TURN_DEG,
    capture_resolution,
    coarse_search_extent,
    extent_voxels,
    falloff_compensation,
    fit_fine_grid,
    fit_voxel_size,
    masked_voxels,
    object_mask,
    principal_axes,
    search_grid,
)
from nlos_lab.reconstruct.filters import apply_filter, confidence
from nlos_lab.reconstruct.grid import voxel_count_for, wall_frame
from nlos_lab.scan import Scan
from nlos_lab.scenes import Scene, letters_iti, mesh_samples, patch
from nlos_lab.simulate import simulate_scan

NEAR_M, FAR_M = 0.35, 0.65


def coarse_pass(scan, params):
    """The search grid and the coarse heatmap, filtered heatmap and confidence, as the pipeline makes them."""
    setup = scan.setup
    acquired = np.asarray(scan.acquired, dtype=bool)
    size, voxel = coarse_search_extent(setup, params.coarse_voxel_m)
    search = search_grid(setup, voxel, jitter_s=scan.jitter_s[acquired], size_m=size)
    heat = backproject_scan(scan, search, pixel_factor=params.coarse_pixel_factor,
                            time_factor=params.coarse_time_factor, alpha=params.alpha).heatmap
    filt = apply_filter(heat, params.filter, voxel_size=search.voxel_size, log_sigma_m=params.log_sigma_m)
    conf = confidence(filt, k=params.conf_k, v0=params.conf_v0, window=params.coarse_conf_window)
    return search, heat, filt, conf


def object_of(scan, params, search, heat, conf, compensate=True):
    comp = falloff_compensation(scan.setup, search, params.alpha) if compensate else None
    return object_mask(conf, params.coarse_threshold, heat=heat, min_heat=params.coarse_min_heat, compensation=comp)


def automatic_grid(scan, params):
    """The fine grid of the coarse pass, and the note of its voxel (None: the requested voxel)."""
    search, heat, filt, conf = coarse_pass(scan, params)
    core = object_of(scan, params, search, heat, conf)
    pts, weights = masked_voxels(core, conf, search)
    extent = extent_voxels(core, filt, search, params.coarse_extent_v, heat=heat, min_heat=params.coarse_min_heat)
    return fit_fine_grid(pts, weights, search, scan.setup.wall_normal, params.voxel_size_m, params.margin_m,
                         params.orient, extent_points=extent, max_voxels=params.max_voxels,
                         resolution=capture_resolution(scan, pixel_factor=params.pixel_factor,
                                                       time_factor=params.time_factor))


def inside(grid, points) -> np.ndarray:
    idx = grid.world_to_voxel(points)
    return np.all((idx >= -0.5) & (idx <= np.asarray(grid.shape) - 0.5), axis=1)


def joined(name, parts) -> Scene:
    keys = ("points", "normals", "areas", "albedo")
    return Scene(name, *(np.concatenate([getattr(p, k) for p in parts]) for k in keys))


@pytest.fixture(scope="module")
def two_depths():
    """The T of letters-iti at 35 cm and the left I at 65 cm, 6.5 cm apart laterally. The bench has 4 ps bins
    and 768 of them (0.92 m of path, enough for both depths), 24 positions and 168 pixels."""
    letters = letters_iti(depths_m=(FAR_M, NEAR_M, NEAR_M))
    near, far = letters.subset(letters.part == 1), letters.subset(letters.part == 0)
    setup = default_setup(n_positions=24, n_pixels=168, time_bin_s=4e-12, n_bins=768)
    scan = simulate_scan(joined("T near, I far", [near, far]), setup, seed=0)
    return scan, near, far


@pytest.mark.slow
def test_two_objects_thirty_centimetres_apart_in_depth_are_both_kept(two_depths):
    """The far letter's peak heat is below coarse_min_heat of the maximum. Its signal falls as 1/(r2²·r3²) and
    the backprojection weight gives back only r2·r3, so on raw heat it would be dropped as a ghost. With the
    fall-off compensated, the fine grid contains both letters, and the reconstruction on that grid puts
    surface points on each letter's footprint within 1 cm of its depth."""
    scan, near, far = two_depths
    params = preset("balanced").with_(method="bp")
    search, heat, _filt, conf = coarse_pass(scan, params)

    def near_far_letter(mask):
        pts, _ = masked_voxels(mask, conf, search)
        return np.count_nonzero(np.linalg.norm(pts - far.centroid(), axis=1) <= 0.05)

    assert near_far_letter(conf >= params.coarse_threshold) > 0         # the coarse pass does see it ...
    assert near_far_letter(object_of(scan, params, search, heat, conf, compensate=False)) == 0  # raw heat drops it
    assert near_far_letter(object_of(scan, params, search, heat, conf)) > 0

    grid, note = automatic_grid(scan, params)
    assert note is None                          # a small grid keeps the requested voxel
    for letter in (near, far):
        assert inside(grid, letter.points).all()
    np.testing.assert_allclose(grid.axes, wall_frame(scan.setup.wall_normal), atol=1e-12)   # two objects: no turn
    recon = reconstruct(scan, params, grid=grid)
    for letter, depth in ((near, NEAR_M), (far, FAR_M)):
        on = on_footprint(recon.points, letter.points, radius_m=0.005)
        assert np.count_nonzero(np.abs(recon.points[on, 2] - depth) <= 0.01) >= 10, f"no surface at {depth} m"


@pytest.mark.slow
def test_the_default_reconstruction_keeps_both_objects(two_depths):
    """``reconstruct`` without a box makes the same grid: both letters inside, surfaces at both depths."""
    scan, near, far = two_depths
    recon = reconstruct(scan, preset("balanced").with_(method="bp"))
    for letter, depth in ((near, NEAR_M), (far, FAR_M)):
        assert inside(recon.grid, letter.points).all()
        on = on_footprint(recon.points, letter.points, radius_m=0.005)
        assert np.count_nonzero(np.abs(recon.points[on, 2] - depth) <= 0.01) >= 10, f"no surface at {depth} m"


def bar(centre, length_m, width_m, angle_deg) -> Scene:
    """A rectangle facing the wall, its long side turned ``angle_deg`` from x about the wall normal."""
    a = math.radians(angle_deg)
    u = np.array([math.cos(a), math.sin(a), 0.0])
    v = np.array([-math.sin(a), math.cos(a), 0.0])
    c = np.asarray(centre, dtype=np.float64)
    verts = np.array([c - u * length_m / 2 - v * width_m / 2, c + u * length_m / 2 - v * width_m / 2,
                      c + u * length_m / 2 + v * width_m / 2, c - u * length_m / 2 + v * width_m / 2])
    return mesh_samples(verts, np.array([[0, 1, 2], [0, 2, 3]]), spacing_m=1e-3, two_sided=True, name="bar")


def coarse_axes(scene):
    scan = simulate_scan(scene, default_setup(n_positions=20, n_pixels=224), seed=1)
    params = preset("balanced").with_(method="bp")
    search, heat, _filt, conf = coarse_pass(scan, params)
    pts, weights = masked_voxels(object_of(scan, params, search, heat, conf), conf, search)
    assert len(pts) >= 10
    return principal_axes(pts, weights, scan.setup.wall_normal), scan.setup.wall_normal


@pytest.mark.slow
def test_a_square_keeps_the_wall_frame():
    """The principal axes of a square are arbitrary, so the grid of a 6 cm square patch facing the wall is
    the wall frame itself, with no turn about the normal and no tilt."""
    axes, normal = coarse_axes(patch(centre=(0.0, 0.0, 0.25), size_m=0.06))
    np.testing.assert_allclose(axes, wall_frame(normal), atol=1e-12)


@pytest.mark.slow
def test_an_elongated_diagonal_bar_turns_the_grid_along_it():
    """A 16 × 4 cm bar at 30° from x, facing the wall: u turns along the bar (to within the MIN_TURN_DEG
    the coarse voxels can place it), and w stays the wall normal."""
    axes, normal = coarse_axes(bar((0.0, 0.0, 0.25), 0.16, 0.04, 30.0))
    along = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    assert abs(axes[0] @ along) >= math.cos(math.radians(MIN_TURN_DEG))
    np.testing.assert_allclose(axes[2], normal, atol=1e-12)


def test_a_bar_along_the_wall_axis_and_objects_at_two_depths_keep_the_wall_frame():
    """A bar along v is elongated, but the wall frame already lies along it: no 90° turn. Two flat objects side
    by side at different depths form a cloud that is tilted, but it is not one surface, so w stays the wall
    normal."""
    g = np.arange(-0.08, 0.08 + 1e-9, 0.008)
    upright = np.array([(0.0, y, 0.25) for y in g] + [(0.008, y, 0.25) for y in g])
    np.testing.assert_allclose(principal_axes(upright, np.ones(len(upright)), [0, 0, 1]), np.eye(3), atol=1e-12)
    square = np.array([(x, y) for x in np.arange(-0.03, 0.031, 0.008) for y in np.arange(-0.03, 0.031, 0.008)])
    near = np.column_stack([square[:, 0], square[:, 1], np.full(len(square), NEAR_M)])
    far = np.column_stack([square[:, 0] + 0.12, square[:, 1], np.full(len(square), FAR_M)])
    both = np.concatenate([near, far])
    np.testing.assert_allclose(principal_axes(both, np.ones(len(both)), [0, 0, 1]), np.eye(3), atol=1e-12)


def test_a_tilted_board_turns_w_along_its_normal():
    """A flat board tilted 30° about y is one surface clearly turned in depth: w follows its normal, so the
    second derivative along w is taken across the board."""
    t = math.radians(30.0)
    u = np.array([math.cos(t), 0.0, math.sin(t)])
    normal = np.array([-math.sin(t), 0.0, math.cos(t)])
    a, b = np.meshgrid(np.arange(-0.1, 0.1001, 0.008), np.arange(-0.075, 0.0751, 0.008), indexing="ij")
    pts = np.array([0.0, 0.0, 0.4]) + a.reshape(-1, 1) * u + b.reshape(-1, 1) * np.array([0.0, 1.0, 0.0])
    axes = principal_axes(pts, np.ones(len(pts)), [0, 0, 1])
    assert axes[2] @ normal == pytest.approx(1.0, abs=1e-9)
    assert abs(axes[0] @ u) == pytest.approx(1.0, abs=1e-9)     # u: the wall's x laid onto the board


def confocal_wall_capture(n=32, width_m=1.0, n_bins=4096, bin_s=4e-12):
    """A confocal n × n capture over a ``width_m`` wall: the laser spot is the sensor spot."""
    xs = np.linspace(-width_m / 2, width_m / 2, n)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n, n))], axis=-1).reshape(-1, 3)
    setup = Setup([0.1, 0.0, 0.6], [-0.1, 0.0, 0.6], spots, spots, [0.0, 0.0, 1.0], TimeWindow(2e-9, bin_s, n_bins),
                  fwhm_s=30e-12)
    m = setup.n_positions
    scan = Scan(setup=setup, images=np.zeros((m, 1, n_bins), dtype=np.float32), acquired=np.ones(m, bool),
                jitter_s=np.zeros(m), power=np.ones(m), layout="paired")
    return scan, width_m / (n - 1)


# the box the coarse pass gives on a wide, long confocal capture (1.19 × 1.01 × 1.50 m: 397 × 337 × 499 at 3 mm)
WIDE_BOX_M = np.array([1.19, 1.01, 1.50])


def test_a_wide_confocal_capture_is_reconstructed_at_the_scan_pitch_not_refused():
    """The box of a 1 m, 4096-bin confocal capture needs about 67 M voxels at 3 mm, more than the 20 M limit.
    Voxels finer than the 3.2 cm scan pitch add nothing across the wall, so the voxel is the pitch across and
    stays 3 mm in depth (the 4 ps bins resolve c·Δt/2 = 0.6 mm, which is finer than that). The result fits,
    and it is no coarser than the requested voxel and what the capture resolves."""
    scan, pitch = confocal_wall_capture()
    limit, requested = 20_000_000, 3e-3
    assert voxel_count_for(WIDE_BOX_M, requested) > limit
    res = capture_resolution(scan, pixel_factor=2, time_factor=1)
    assert res.lateral_m == pytest.approx(pitch, rel=1e-9)
    assert res.depth_m == pytest.approx(C_M_PER_S * scan.setup.time_bin_s / 2, rel=1e-12)
    voxel, note = fit_voxel_size(WIDE_BOX_M, requested, limit, res)
    assert voxel_count_for(WIDE_BOX_M, voxel) <= limit
    np.testing.assert_allclose(voxel, [pitch, pitch, requested], rtol=1e-12)
    assert "\n" not in note and "scan pitch" in note and f"{pitch * 1e3:.3g}" in note


def test_a_voxel_scaled_to_the_limit_is_no_coarser_than_needed():
    """When even the capture's resolution does not fit (a streak bench resolves far finer than 3 mm: its pixel
    line), the voxel grows by the smallest factor that fits. 1 % finer would exceed the limit."""
    setup = default_setup(n_positions=4, n_pixels=672, n_bins=64)
    scan = Scan(setup=setup, images=np.zeros((4, 672, 64), dtype=np.float32), acquired=np.ones(4, bool),
                jitter_s=np.zeros(4), power=np.ones(4))
    res = capture_resolution(scan, pixel_factor=2, time_factor=1)
    assert res.lateral_m < 3e-3 and res.depth_m < 3e-3
    limit = 20_000_000
    voxel, note = fit_voxel_size(WIDE_BOX_M, 3e-3, limit, res)
    assert voxel_count_for(WIDE_BOX_M, voxel) <= limit < voxel_count_for(WIDE_BOX_M, voxel * 0.99)
    np.testing.assert_allclose(voxel, voxel[0], rtol=1e-12)          # the requested cube, scaled
    assert voxel[0] > 3e-3 and "\n" not in note


def test_a_small_grid_keeps_the_requested_voxel():
    """A box that fits the limit at the requested voxel gets that voxel, even where it is finer than the scan
    pitch: what the capture resolves matters only when something has to give."""
    scan, _ = confocal_wall_capture()
    voxel, note = fit_voxel_size([0.12, 0.10, 0.36], 3e-3, 20_000_000, capture_resolution(scan))
    np.testing.assert_allclose(voxel, 3e-3)
    assert note is None
