"""f-k migration of confocal captures: the Stolt mapping against its direct reference, the hidden patch and
letters at their depths, and the one-line refusal of captures that are not confocal on a planar grid.

The confocal transients come from the project's forward model (third bounce, Lambertian cosines, the
camera's bin-integrated Gaussian response), one laser spot = sensor spot at a time, with per-measurement
timing jitter and laser power drift injected as an acquisition would record them (the scan's jitter and
power hold them; reconstruction must undo both) and Poisson noise.
"""

import math

import numpy as np
import pytest
from confocal_lattice import LASER_XYZ, NORMAL, SENSOR_XYZ
from confocal_lattice import blank_scan as _blank_scan
from confocal_lattice import lattice_spots as _spots
from scipy.spatial import cKDTree

from nlos_lab.errors import MemoryBudgetError, ReconstructionError
from nlos_lab.forward import render_expected
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow, default_setup
from nlos_lab.reconstruct import fk, preset, reconstruct
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.reconstruct.testing.fk_reference import reference_migrate, reference_wave_at_wall
from nlos_lab.scan import Scan
from nlos_lab.scenes import LETTERS_DEPTH_M, letters_iti, patch


def _confocal_scan(scene, *, nx=32, ny=None, wall_x=0.4, wall_y=None, bin_s=8e-12, jitter_s=3e-12, angle_deg=0.0,
                   peak=500.0, seed=0):
    """A paired confocal scan of ``scene`` with jitter, power drift and Poisson noise on an nx × ny grid."""
    ny = nx if ny is None else ny
    wall_y = wall_x if wall_y is None else wall_y
    rng = np.random.default_rng(seed)
    spots = _spots(nx, ny, wall_x, wall_y, angle_deg)
    n = len(spots)
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, NORMAL, TimeWindow(0.0, bin_s, 1))
    lo, hi = setup.path_range(scene.points)
    n_bins = int(math.ceil((hi - lo) / C_M_PER_S / bin_s)) + 40
    setup = setup.with_window(TimeWindow(lo / C_M_PER_S - 20 * bin_s, bin_s, n_bins))
    jitter = rng.normal(0.0, jitter_s, n)
    expected = np.zeros((n, 1, n_bins))
    for i in range(n):
        one = Setup(LASER_XYZ, SENSOR_XYZ, spots[i:i + 1], spots[i:i + 1], NORMAL, setup.window, fwhm_s=setup.fwhm_s)
        expected[i] = render_expected(one, scene, time_offsets_s=jitter[i:i + 1])[0]
    power = rng.uniform(0.8, 1.2, n)
    counts = expected * (peak / expected.max()) * power[:, None, None]
    images = rng.poisson(counts).astype(np.float32)
    return Scan(setup=setup, images=images, acquired=np.ones(n, dtype=bool), jitter_s=jitter, power=power,
                layout="paired")


@pytest.fixture(scope="module")
def small_scan():
    """8 × 6 spots (pitches 4.3 and 3.6 cm), a 4 cm patch 20 cm away, 24 ps bins: small enough for the
    direct reference."""
    return _confocal_scan(patch(centre=(0.02, -0.01, 0.2), size_m=0.04), nx=8, ny=6, wall_x=0.3, wall_y=0.18,
                          bin_s=24e-12, jitter_s=5e-12)


def test_transients_are_read_at_their_round_trip(small_scan):
    """Each corrected transient (power divided out) is read at the arrival time of the half round trip z of
    the lattice, 2z/c + (r1 + r4)/c + jitter, and turned into the one-way wave z·√τ: as np.interp does it."""
    cg = fk.check_confocal_grid(small_scan)
    lattice = fk.depth_lattice(small_scan, None)
    fast = fk.wave_at_wall(small_scan, cg, lattice)
    ref = reference_wave_at_wall(small_scan, cg, lattice.z_first_m, lattice.dz_m, lattice.n)
    assert ref.max() > 0
    assert np.max(np.abs(fast - ref)) <= 1e-5 * ref.max()


@pytest.mark.slow
def test_stolt_migration_equals_the_direct_reference(small_scan):
    """The FFT + numba Stolt interpolation equals the same mapping written as explicit Fourier sums and
    np.interp (float64), at nodes inside and outside the scanned aperture, on a non-square grid with
    different pitches along u and v."""
    cg = fk.check_confocal_grid(small_scan)
    assert cg.shape == (8, 6)
    grid = VoxelGrid.from_world_box([-0.1, -0.1, 0.12], [0.1, 0.1, 0.28], 0.01)
    lattice = fk.depth_lattice(small_scan, grid, normal=cg.axes[2])
    psi0 = fk.wave_at_wall(small_scan, cg, lattice)
    half = lattice.n // 2
    a_range, b_range, p_range = (-3, 10), (-2, 8), (-half - 4, lattice.n - half + 4)
    fast = fk.migrate(psi0, cg.pitch_m, lattice, a_range, b_range, p_range).values
    ref = reference_migrate(psi0.astype(np.float64), cg.pitch_m, lattice.z_first_m, lattice.dz_m,
                            fk.padded_sizes(psi0.shape), np.arange(*a_range), np.arange(*b_range),
                            np.arange(*p_range))
    assert fast.shape == ref.shape
    assert np.max(np.abs(fast - ref)) <= 1e-4 * ref.max()


@pytest.mark.slow
def test_patch_is_recovered_at_its_depth():
    """`reconstruct --method fk` on the capture's own lattice (one column per scan point, no coarse pass, no
    resampling) puts a 3 cm patch at (3, −2, 25) cm within one depth sample (3 mm) of its depth and within one
    spot pitch (13 mm) laterally, with a surface point on every scan point in front of the patch, with jitter
    and power drift corrected."""
    centre = np.array([0.03, -0.02, 0.25])
    scan = _confocal_scan(patch(centre=tuple(centre), size_m=0.03))
    recon = reconstruct(scan, preset("balanced").with_(method="fk"))
    assert recon.parameters["own_grid"] and recon.parameters["coarse"] is None
    pts = recon.points
    spots = scan.setup.laser_spots
    in_front = int(np.sum(np.all(np.abs(spots[:, :2] - centre[:2]) < 0.015, axis=1)))
    assert in_front >= 4
    assert np.sum(np.all(np.abs(pts[:, :2] - centre[:2]) < 0.015, axis=1)) >= in_front
    assert abs(np.median(pts[:, 2]) - centre[2]) <= 0.003
    assert np.linalg.norm(np.median(pts[:, :2], axis=0) - centre[:2]) <= 0.013
    assert np.all(np.abs(pts[:, :2] - centre[:2]) <= 0.015 + 0.013)


@pytest.mark.slow
def test_letters_are_recovered_at_their_depths():
    """The letters I, T, I at 22, 24 and 26 cm: the surface points over each letter lie within one depth
    sample (3 mm) of that letter's depth, and at least 90 % of the scan points in front of each letter
    (laterally within 3 mm of its surface samples, which are 1 mm apart) carry a surface point."""
    scene = letters_iti()
    scan = _confocal_scan(scene)
    recon = reconstruct(scan, preset("balanced").with_(method="fk"))
    pts = recon.points
    spots = scan.setup.laser_spots[:, :2]
    for letter, depth in enumerate(LETTERS_DEPTH_M):
        tree = cKDTree(scene.points[scene.part == letter][:, :2])
        dist, _ = tree.query(pts[:, :2])
        over = pts[dist < 0.01]
        front = spots[tree.query(spots)[0] < 0.003]
        hit = cKDTree(over[:, :2]).query(front)[0] < 1e-6
        assert len(front) >= 5 and hit.mean() >= 0.9, f"letter {letter}: {hit.sum()} of {len(front)} scan points"
        assert abs(np.median(over[:, 2]) - depth) <= 0.003, f"letter {letter}"


@pytest.fixture(scope="module")
def patch_scan():
    return _confocal_scan(patch(centre=(0.03, -0.02, 0.25), size_m=0.03), nx=24, angle_deg=20.0, seed=3)


@pytest.mark.slow
def test_rotated_grid_and_rotated_spot_lattice_find_the_same_point(patch_scan):
    """With the spot lattice turned 20° in the wall plane, the brightest voxel of an axis-aligned grid and of
    a grid turned 30° about the normal and tilted 20° lie at the patch, within 1.5 voxel of each other."""
    cg = fk.check_confocal_grid(patch_scan)
    assert cg.shape == (24, 24)
    params = ReconParams()
    peaks = []
    for axes in (np.eye(3), _rotation(30.0, 20.0)):
        grid = VoxelGrid.from_world_box([-0.06, -0.08, 0.2], [0.12, 0.04, 0.3], 0.003, axes=axes)
        vol = fk.fk_volume(patch_scan, grid, params)
        assert vol.dtype == np.float32 and vol.shape == grid.shape and vol.min() >= 0
        peaks.append(grid.voxel_to_world(np.unravel_index(np.argmax(vol), vol.shape)))
    assert np.linalg.norm(peaks[0] - peaks[1]) <= 1.5 * math.sqrt(3) * 0.003
    assert abs(peaks[0][2] - 0.25) <= 0.003
    assert np.linalg.norm(peaks[0][:2] - [0.03, -0.02]) <= 0.018


def _rotation(spin_deg, tilt_deg):
    a, t = math.radians(spin_deg), math.radians(tilt_deg)
    spin = np.array([[math.cos(a), math.sin(a), 0], [-math.sin(a), math.cos(a), 0], [0, 0, 1]])
    tilt = np.array([[1, 0, 0], [0, math.cos(t), math.sin(t)], [0, -math.sin(t), math.cos(t)]])
    return tilt @ spin


def test_measurement_order_does_not_matter(small_scan):
    """The measurements listed in another order (as a scanner may record them) give the same volume."""
    order = np.random.default_rng(1).permutation(small_scan.setup.n_positions)
    s = small_scan.setup
    shuffled = Scan(setup=s.subset(positions=order, pixels=order), images=small_scan.images[order],
                    acquired=small_scan.acquired[order], jitter_s=small_scan.jitter_s[order],
                    power=small_scan.power[order], layout="paired")
    grid = VoxelGrid.from_world_box([-0.05, -0.06, 0.15], [0.09, 0.04, 0.25], 0.01)
    a = fk.fk_volume(small_scan, grid, ReconParams())
    b = fk.fk_volume(shuffled, grid, ReconParams())
    assert a.max() > 0
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-5 * a.max())


def test_zero_and_extreme_data_give_finite_volumes(small_scan):
    """Zero transients give a zero volume; a single hot bin and saturated (constant) transients give finite,
    non-negative volumes; an unacquired measurement counts as zero."""
    grid = VoxelGrid.from_world_box([-0.05, -0.06, 0.15], [0.09, 0.04, 0.25], 0.01)
    n, _, t = small_scan.images.shape
    for images in (np.zeros((n, 1, t)), _hot_bin(n, t), np.full((n, 1, t), 65535.0)):
        scan = Scan(setup=small_scan.setup, images=images.astype(np.float32), acquired=np.ones(n, dtype=bool),
                    jitter_s=np.zeros(n), power=np.ones(n), layout="paired")
        vol = fk.fk_volume(scan, grid, ReconParams())
        assert np.all(np.isfinite(vol)) and vol.min() >= 0
        if not images.any():
            assert vol.max() == 0
    acquired = np.ones(n, dtype=bool)
    acquired[5] = False
    part = Scan(setup=small_scan.setup, images=small_scan.images, acquired=acquired, jitter_s=small_scan.jitter_s,
                power=small_scan.power, layout="paired")
    assert np.all(np.isfinite(fk.fk_volume(part, grid, ReconParams())))


def _hot_bin(n, t):
    images = np.zeros((n, 1, t))
    images[n // 2, 0, t // 2] = 1e4
    return images


def _one_line(err):
    text = str(err.value)
    assert "\n" not in text and text.startswith("f-k migration needs a confocal capture on a regular planar grid")
    return text


def test_streak_scan_is_refused():
    setup = default_setup(n_positions=3, n_pixels=5, n_bins=8)
    scan = Scan(setup=setup, images=np.zeros((3, 5, 8), np.float32), acquired=np.ones(3, dtype=bool),
                jitter_s=np.zeros(3), power=np.ones(3))
    with pytest.raises(ReconstructionError) as err:
        fk.check_confocal_grid(scan)
    assert "streak layout" in _one_line(err)


def test_reconstruct_refuses_a_streak_scan_for_fk_before_the_coarse_pass():
    """A capture f-k cannot migrate is refused before any backprojection: no pass reports progress."""
    from nlos_lab.reconstruct.params import preset
    from nlos_lab.reconstruct.pipeline import reconstruct

    setup = default_setup(n_positions=3, n_pixels=5, n_bins=8)
    scan = Scan(setup=setup, images=np.zeros((3, 5, 8), np.float32), acquired=np.ones(3, dtype=bool),
                jitter_s=np.zeros(3), power=np.ones(3))
    messages = []
    with pytest.raises(ReconstructionError) as err:
        reconstruct(scan, preset("fast").with_(method="fk"), progress=messages.append)
    assert "streak layout" in _one_line(err)
    assert messages == []


def _moved(index, delta):
    spots = _spots(6, 5, 0.25, 0.2)
    spots[index] += delta
    return spots


@pytest.mark.parametrize("spots, sensors, says", [
    (_spots(6, 5, 0.25, 0.2), _spots(6, 5, 0.25, 0.2) + [0.02, 0, 0], "not confocal: sensor spot 0 is 20.00 mm"),
    (_moved(7, [0, 0, 0.006]), None, "not on one plane: spot 7"),
    (_moved(12, [0.02, 0, 0]), None, "not on a regular grid: spot 12"),
    (_spots(6, 5, 0.25, 0.2)[1:], None, "1 of the 6 × 5 nodes have no measurement"),
    (np.concatenate([_spots(6, 5, 0.25, 0.2), _spots(6, 5, 0.25, 0.2)[:1]]), None, "share the same laser spot"),
    (_spots(6, 1, 0.25, 0.2), None, "single line"),
], ids=["sensor-off-laser", "off-plane", "irregular", "missing-node", "duplicate", "line"])
def test_captures_not_confocal_on_a_planar_grid_are_refused_in_one_line(spots, sensors, says):
    with pytest.raises(ReconstructionError) as err:
        fk.check_confocal_grid(_blank_scan(spots, sensors))
    assert says in _one_line(err)


def test_grid_description():
    """A 6 × 5 grid 25 × 20 cm turned 20° in the wall plane: its shape, pitches and node positions."""
    spots = _spots(6, 5, 0.25, 0.2, angle_deg=20.0)
    cg = fk.check_confocal_grid(_blank_scan(spots))
    assert cg.shape == (6, 5)
    assert cg.pitch_m == pytest.approx((0.05, 0.05))
    nodes = cg.origin + (cg.index * np.asarray(cg.pitch_m)) @ cg.axes[:2]
    np.testing.assert_allclose(nodes, spots, atol=1e-12)
    np.testing.assert_allclose(cg.axes[2], NORMAL)


def test_migration_beyond_the_memory_budget_is_refused(small_scan):
    grid = VoxelGrid.from_world_box([-0.05, -0.06, 0.15], [0.09, 0.04, 0.25], 0.01)
    with pytest.raises(MemoryBudgetError, match="f-k migration of 8 × 6 spots") as err:
        fk.fk_volume(small_scan, grid, ReconParams(memory_budget_bytes=1000))
    assert "\n" not in str(err.value)


def test_corrections_match_the_scans_own(small_scan):
    """All transients corrected at once equal Scan.corrected_image row by row (background, flat field and
    power divided out; unacquired measurements zero)."""
    n, _, t = small_scan.images.shape
    rng = np.random.default_rng(2)
    acquired = np.ones(n, dtype=bool)
    acquired[[3, 17]] = False
    scan = Scan(setup=small_scan.setup, images=small_scan.images + 7, acquired=acquired, jitter_s=small_scan.jitter_s,
                power=small_scan.power, background=np.full((1, t), 7.0, np.float32),
                flat_field=rng.uniform(0.9, 1.1, (1, t)).astype(np.float32), layout="paired")
    rows = fk.corrected_rows(scan)
    for i in range(n):
        expected = scan.corrected_image(i)[0] if acquired[i] else np.zeros(t, np.float32)
        np.testing.assert_array_equal(rows[i], expected)


def test_resampling_is_trilinear_interpolation():
    """The resampling into the grid equals scipy's trilinear interpolation (map_coordinates, order 1) at the
    voxels' lattice coordinates, 0 outside the lattice, for an oblique affine map."""
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(4)
    values = rng.random((7, 6, 9)).astype(np.float32)
    # generic (random) coefficients: no voxel falls exactly on the lattice's edge, where "inside" is ambiguous
    base = np.array([-0.7, 0.3, -1.2]) + rng.uniform(-0.01, 0.01, 3)
    steps = np.array([[0.9, 0.1, 0.2], [-0.15, 0.8, 0.05], [0.1, -0.05, 1.1]]) + rng.uniform(-0.01, 0.01, (3, 3))
    out = np.empty((8, 7, 10), dtype=np.float32)
    fk._trilinear(values, base, steps, out)
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in out.shape), indexing="ij"), axis=-1).reshape(-1, 3)
    coords = (base + idx @ steps).T
    expected = map_coordinates(values.astype(np.float64), coords, order=1, mode="constant", cval=0.0, prefilter=False)
    assert np.count_nonzero(expected) > 100 and np.count_nonzero(expected == 0) > 10
    np.testing.assert_allclose(out.reshape(-1), expected, rtol=0, atol=1e-6)


def test_depth_step_follows_the_voxels():
    """Bins are summed until the depth step c·Δt/2 reaches half the smallest voxel: 4 ps bins (0.6 mm) give
    2 for 3 mm voxels and 1 for 1.7 mm voxels; the preset's own time factor is the least."""
    setup = Setup(LASER_XYZ, SENSOR_XYZ, _spots(4, 4, 0.1, 0.1), _spots(4, 4, 0.1, 0.1), NORMAL,
                  TimeWindow(0.0, 4e-12, 32))
    scan = Scan(setup=setup, images=np.zeros((16, 1, 32), np.float32), acquired=np.ones(16, dtype=bool),
                jitter_s=np.zeros(16), power=np.ones(16), layout="paired")
    grid = VoxelGrid.from_world_box([-0.05, -0.05, 0.2], [0.05, 0.05, 0.3], 0.003)
    fine = VoxelGrid.from_world_box([-0.05, -0.05, 0.2], [0.05, 0.05, 0.3], 0.0017)
    assert fk.depth_time_factor(scan, grid, ReconParams()) == 2
    assert fk.depth_time_factor(scan, fine, ReconParams()) == 1
    assert fk.depth_time_factor(scan, fine, ReconParams(time_factor=3)) == 3


def test_grid_beyond_the_time_window_is_refused(small_scan):
    """A grid 3 m from the wall, far beyond what the capture's window records: one clear line."""
    grid = VoxelGrid.from_world_box([-0.05, -0.05, 3.0], [0.05, 0.05, 3.1], 0.01)
    with pytest.raises(ReconstructionError, match="holds no light from the grid") as err:
        fk.fk_volume(small_scan, grid, ReconParams())
    assert "\n" not in str(err.value)
