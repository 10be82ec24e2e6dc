"""The light-cone transform of confocal captures: its stages and the whole transform against the slow
reference, point scatterers found where they are, the volume on the capture's own grid, and the refusals.

The confocal transients come from the project's forward model (third bounce, Lambertian cosines, the
camera's bin-integrated Gaussian response), one laser spot = sensor spot at a time, with per-measurement
timing jitter and laser power drift injected as an acquisition records them (the scan's jitter and power
hold them; the transform must undo both) and Poisson noise.
"""

import math
import tracemalloc

import numba
import numpy as np
import pytest
from confocal_lattice import LASER_XYZ, NORMAL, SENSOR_XYZ
from confocal_lattice import blank_scan as _blank_scan
from confocal_lattice import lattice_spots as _spots

from nlos_lab.errors import InvalidParameterError, MemoryBudgetError, ReconstructionError
from nlos_lab.forward import render_expected
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow, default_setup
from nlos_lab.reconstruct import fk, lct
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.reconstruct.testing import lct_reference as ref
from nlos_lab.scan import Scan
from nlos_lab.scenes import Scene, point


def _points(*positions):
    """Small Lambertian samples facing the wall."""
    pts = np.asarray(positions, dtype=np.float64)
    normals = np.tile([0.0, 0.0, -1.0], (len(pts), 1))
    return Scene("points", pts, normals, np.full(len(pts), 1e-6), np.ones(len(pts)))


def _confocal_scan(scene, *, nx, ny, wall_x, wall_y, bin_s, angle_deg=0.0, margin=6, fwhm_s=40e-12, peak=500.0,
                   seed=0, background=0.0):
    """A paired confocal scan of ``scene`` on an nx × ny grid: jitter (0.3 bin rms), power drift (±20 %),
    Poisson noise, an optional constant background."""
    rng = np.random.default_rng(seed)
    spots = _spots(nx, ny, wall_x, wall_y, angle_deg)
    n = len(spots)
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, NORMAL, TimeWindow(0.0, bin_s, 1), fwhm_s=fwhm_s)
    r14 = setup.r1() + setup.r4()
    dist = np.linalg.norm(spots[None] - scene.points[:, None], axis=2)
    lo, hi = float(np.min(r14 + 2 * dist.min(axis=0))), float(np.max(r14 + 2 * dist.max(axis=0)))
    n_bins = int(math.ceil((hi - lo) / C_M_PER_S / bin_s)) + 2 * margin
    setup = setup.with_window(TimeWindow(lo / C_M_PER_S - margin * bin_s, bin_s, n_bins))
    jitter = rng.normal(0.0, 0.3 * bin_s, n)
    expected = np.zeros((n, 1, n_bins))
    threads = numba.get_num_threads()
    numba.set_num_threads(1)            # hundreds of one-measurement renders: the thread pool costs more
    try:
        for i in range(n):
            one = Setup(LASER_XYZ, SENSOR_XYZ, spots[i:i + 1], spots[i:i + 1], NORMAL, setup.window, fwhm_s=fwhm_s)
            expected[i] = render_expected(one, scene, time_offsets_s=jitter[i:i + 1])[0]
    finally:
        numba.set_num_threads(threads)
    power = rng.uniform(0.8, 1.2, n)
    counts = expected * (peak / expected.max()) * power[:, None, None] + background
    images = rng.poisson(counts).astype(np.float32)
    bg = None if background == 0 else np.full((1, n_bins), background, dtype=np.float32)
    return Scan(setup=setup, images=images, acquired=np.ones(n, dtype=bool), jitter_s=jitter, power=power,
                background=bg, layout="paired")


@pytest.fixture(scope="module")
def small_scan():
    """5 × 4 spots (pitches 5 and 4 cm), a point 20 cm away, 60 ps bins, a background, one measurement not
    acquired: small enough for the dense reference."""
    scan = _confocal_scan(point((0.02, -0.01, 0.2)), nx=5, ny=4, wall_x=0.2, wall_y=0.12, bin_s=60e-12, margin=2,
                          background=3.0)
    acquired = scan.acquired.copy()
    acquired[6] = False
    return Scan(setup=scan.setup, images=scan.images, acquired=acquired, jitter_s=scan.jitter_s, power=scan.power,
                background=scan.background, layout="paired")


def _lattice(scan, time_factor=1):
    cg = lct.confocal_grid(scan)
    return cg, fk.depth_lattice(scan, None, time_factor, normal=cg.axes[2])


@pytest.mark.parametrize("diffuse, snr, time_factor", [(False, 0.8, 1), (True, 0.08, 1), (False, 3.0, 2)],
                         ids=["retroreflective", "diffuse", "bins-summed"])
@pytest.mark.slow
def test_transform_equals_the_dense_reference(small_scan, diffuse, snr, time_factor):
    """The FFT Wiener deconvolution with the numba resamplings equals the same operator written as dense
    matrices and a dense linear solve (float64), on a non-square grid with different pitches along u and v,
    with background, power, jitter, an unacquired measurement and bins summed."""
    cg, lattice = _lattice(small_scan, time_factor)
    assert cg.shape == (5, 4) and lattice.n >= 6
    vol = lct.lct_volume(small_scan, ReconParams(), snr=snr, diffuse=diffuse, time_factor=time_factor)
    assert vol.values.dtype == np.float32 and vol.values.shape == (5, 4, lattice.n)
    assert (vol.z_first_m, vol.dz_m) == (lattice.z_first_m, lattice.dz_m)
    expected = ref.reference_lct(small_scan, cg, lattice.z_first_m, lattice.dz_m, lattice.n,
                                 padded=lct.padded_shape(5, 4, lattice.n), snr=snr, diffuse=diffuse,
                                 subsamples=lct.PSF_SUBSAMPLES, time_factor=time_factor)
    assert expected.max() > 0 and np.mean(expected > 0) < 0.9      # a positive part that clips something
    assert np.max(np.abs(vol.values - expected)) <= 1e-4 * expected.max()


def test_stages_equal_the_reference(small_scan):
    """Each stage on its own: the transients on the lattice, the z → v and v → z operators (both radiometric
    weights) and the light cone, against their entry-by-entry definitions."""
    cg, lattice = _lattice(small_scan)
    args = (lattice.z_first_m, lattice.dz_m, lattice.n)
    tau = lct.transients_on_lattice(small_scan, cg, lattice)
    expected = ref.reference_transients(small_scan, cg, *args)
    assert np.max(np.abs(tau - expected)) <= 1e-5 * np.abs(expected).max()
    for diffuse in (False, True):
        ops = lct.resampling_operators(lattice.n, *args[:2], diffuse)
        fwd, inv = ops.dense()
        np.testing.assert_allclose(fwd, ref.reference_z_to_v(*args, diffuse), rtol=1e-6, atol=1e-7 * fwd.max())
        np.testing.assert_allclose(inv, ref.reference_v_to_z(*args), rtol=1e-6, atol=1e-7 * inv.max())
    cells = ref.reference_v_cells(*args)
    assert ops.dv_m2 == pytest.approx(cells[0][1] - cells[0][0], rel=1e-12)
    padded = lct.padded_shape(5, 4, lattice.n)
    psf = lct.light_cone_psf(padded, (5, 4, ops.nv), cg.pitch_m, ops.dv_m2)
    np.testing.assert_allclose(psf, ref.reference_psf(padded, (5, 4, ops.nv), cg.pitch_m, ops.dv_m2,
                                                       lct.PSF_SUBSAMPLES), atol=1e-6)


def test_resampling_conserves_what_it_should():
    """z → v spreads each z cell over the v cells without loss: column m of the forward operator, times Δv, is
    ∫ r² dr over the cell (retroreflective weights), so Σ_k b_k Δv = Σ_m τ_m ∫ r² dr; v → z keeps ∫ a du: the
    inverse weighted by the z cells' lengths gives every v cell its Δv."""
    ops = lct.resampling_operators(40, 0.05, 0.01, False)
    fwd, inv = ops.dense()
    z_edges = np.maximum(0.05 + (np.arange(41) - 0.5) * 0.01, 0)
    # forward with q = 2: column m sums (times dv) to ∫ r² dr over z cell m
    np.testing.assert_allclose(fwd.sum(axis=0) * ops.dv_m2, np.diff(z_edges ** 3) / 3, rtol=1e-6)
    # inverse: Σ_m |cell m| ρ_m = ∫ a du = Σ_k a_k dv
    np.testing.assert_allclose(np.diff(z_edges) @ inv, np.full(ops.nv, ops.dv_m2), rtol=1e-6)


def _peak_world(vol):
    values = vol.values
    idx = np.unravel_index(np.argmax(values), values.shape)
    return vol.grid().voxel_to_world(np.asarray(idx, dtype=np.float64)), idx


@pytest.fixture(scope="module")
def point_scan():
    """A point 23 cm away between the nodes of a 24 × 20 grid (pitches 13 and 11.6 mm) turned 20° in the wall
    plane, 16 ps bins."""
    return _confocal_scan(point((0.031, -0.018, 0.23)), nx=24, ny=20, wall_x=0.3, wall_y=0.22, bin_s=16e-12,
                          angle_deg=20.0, seed=1)


@pytest.mark.parametrize("diffuse", [False, True], ids=["retroreflective", "diffuse"])
def test_point_is_recovered_at_its_position(point_scan, diffuse):
    """The brightest voxel of the volume sits at the point: within one depth sample along the normal and one
    spot pitch laterally, in the world frame through the volume's grid."""
    vol = lct.lct_volume(point_scan, ReconParams(), diffuse=diffuse)
    where, _ = _peak_world(vol)
    truth = np.array([0.031, -0.018, 0.23])
    assert abs(where[2] - truth[2]) <= vol.dz_m
    assert np.linalg.norm(where[:2] - truth[:2]) <= max(vol.confocal_grid.pitch_m)
    assert vol.values.min() >= 0


def test_two_points_at_different_depths_both_appear():
    """Two points 20 and 30 cm away: around each one's lateral position the volume's maximum lies at its
    depth (within one sample), is a clear peak (at least a fifth of the global maximum), and between them,
    at either depth, the volume is dark."""
    near, far = np.array([-0.06, 0.03, 0.20]), np.array([0.05, -0.04, 0.30])
    scan = _confocal_scan(_points(near, far), nx=24, ny=24, wall_x=0.3, wall_y=0.3, bin_s=16e-12, seed=2)
    vol = lct.lct_volume(scan, ReconParams(), diffuse=True)
    grid = vol.grid()
    values = vol.values
    for p in (near, far):
        a, b, c = np.rint(grid.world_to_voxel(p)).astype(int)
        block = values[a - 1:a + 2, b - 1:b + 2]
        _, _, k = np.unravel_index(np.argmax(block), block.shape)
        assert abs(vol.depths_m()[k] - p[2]) <= vol.dz_m
        assert block.max() >= 0.2 * values.max()
    mid = np.rint(grid.world_to_voxel((near + far) / 2)).astype(int)
    for p in (near, far):
        c = int(np.rint(grid.world_to_voxel(p)[2]))
        assert values[mid[0] - 1:mid[0] + 2, mid[1] - 1:mid[1] + 2, c - 2:c + 3].max() <= 0.1 * values.max()


def test_volume_sits_on_the_capture_grid():
    """Voxel (a, b, c) of the volume's grid is scan node (a, b) moved z_c along the plane's normal: every
    measurement's spot is the centre of voxel (its node, 0) less z_first along the normal, for a lattice turned
    20° with different pitches; the grid faces away from the wall."""
    spots = _spots(7, 5, 0.12, 0.1, angle_deg=20.0)
    order = np.random.default_rng(3).permutation(len(spots))
    spots = spots[order]
    n, t = len(spots), 64
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, NORMAL, TimeWindow(4e-9, 8e-12, t))
    scan = Scan(setup=setup, images=np.zeros((n, 1, t), np.float32), acquired=np.ones(n, dtype=bool),
                jitter_s=np.zeros(n), power=np.ones(n), layout="paired")
    vol = lct.lct_volume(scan, ReconParams())
    grid = vol.grid()
    cg = vol.confocal_grid
    assert grid.shape == vol.values.shape == (7, 5, len(vol.depths_m()))
    grid.check_facing(setup.wall_normal)
    nodes = np.concatenate([cg.index, np.zeros((n, 1))], axis=1)
    np.testing.assert_allclose(grid.voxel_to_world(nodes) - vol.z_first_m * cg.axes[2], spots, atol=1e-9)
    deep = np.concatenate([cg.index, np.full((n, 1), 3.0)], axis=1)
    np.testing.assert_allclose(grid.voxel_to_world(deep) - grid.voxel_to_world(nodes),
                               np.tile(3 * vol.dz_m * NORMAL, (n, 1)), atol=1e-12)
    assert vol.values.max() == 0                     # no light, no volume


def test_measurement_order_does_not_matter(small_scan):
    """The measurements listed in another order (as a scanner may record them) give the same volume."""
    order = np.random.default_rng(1).permutation(small_scan.setup.n_positions)
    s = small_scan.setup
    shuffled = Scan(setup=s.subset(positions=order, pixels=order), images=small_scan.images[order],
                    acquired=small_scan.acquired[order], jitter_s=small_scan.jitter_s[order],
                    power=small_scan.power[order], background=small_scan.background, layout="paired")
    a = lct.lct_volume(small_scan, ReconParams()).values
    b = lct.lct_volume(shuffled, ReconParams()).values
    assert a.max() > 0
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-6 * a.max())


def test_plans_are_reused(small_scan):
    """A second transform of the same kind of capture reuses the Wiener filter and the resampling operators
    (no new cache entry) and gives the same bits."""
    first = lct.lct_volume(small_scan, ReconParams()).values
    filters, ops = lct.wiener_filter.cache_info(), lct.resampling_operators.cache_info()
    again = lct.lct_volume(small_scan, ReconParams()).values
    assert lct.wiener_filter.cache_info().misses == filters.misses
    assert lct.wiener_filter.cache_info().hits == filters.hits + 1
    assert lct.resampling_operators.cache_info().misses == ops.misses
    np.testing.assert_array_equal(again, first)


def test_time_factor_brings_the_depth_step_to_the_presets_voxel():
    """2048 bins of 4 ps (0.6 mm of depth each) are summed in fours for a 2.4 mm voxel (16 ps, as the release
    sums them) and in fives for balanced's 3 mm; the lattice holds the whole window (widened by the spread of
    r1 + r4 over the spots); bins already coarser than the voxel are kept; params.time_factor is a floor."""
    spots = _spots(4, 4, 0.1, 0.1)
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, NORMAL, TimeWindow(5e-9, 4e-12, 2048))
    scan = Scan(setup=setup, images=np.zeros((16, 1, 2048), np.float32), acquired=np.ones(16, dtype=bool),
                jitter_s=np.zeros(16), power=np.ones(16), layout="paired")
    assert lct.lct_time_factor(scan, ReconParams(voxel_size_m=2.4e-3)) == 4
    assert lct.lct_time_factor(scan, ReconParams(voxel_size_m=3e-3)) == 5
    assert lct.lct_time_factor(scan, ReconParams(voxel_size_m=3e-3, time_factor=8)) == 8
    vol = lct.lct_volume(scan, ReconParams(voxel_size_m=2.4e-3))
    assert vol.time_factor == 4 and vol.dz_m == pytest.approx(C_M_PER_S * 16e-12 / 2)
    spread = float(np.ptp(setup.r1() + setup.r4())) / 2
    assert 512 <= vol.values.shape[2] <= 512 + spread / vol.dz_m + 2
    coarse = Scan(setup=setup.with_window(TimeWindow(4e-9, 24e-12, 300)), images=np.zeros((16, 1, 300), np.float32),
                  acquired=np.ones(16, dtype=bool), jitter_s=np.zeros(16), power=np.ones(16), layout="paired")
    assert lct.lct_time_factor(coarse, ReconParams(voxel_size_m=3e-3)) == 1


def _streak_scan():
    setup = default_setup(n_positions=3, n_pixels=5, n_bins=8)
    return Scan(setup=setup, images=np.zeros((3, 5, 8), np.float32), acquired=np.ones(3, dtype=bool),
                jitter_s=np.zeros(3), power=np.ones(3))


@pytest.mark.parametrize("make, says", [
    (_streak_scan, "streak layout"),
    (lambda: _blank_scan(_spots(6, 5, 0.25, 0.2), _spots(6, 5, 0.25, 0.2) + [0.02, 0, 0]),
     "not confocal: sensor spot 0 is 20.00 mm"),
    (lambda: _blank_scan(_spots(6, 5, 0.25, 0.2) + np.where(np.arange(30) == 7, 0.006, 0.0)[:, None] * NORMAL),
     "not on one plane: spot 7"),
], ids=["streak", "sensor-off-laser", "off-plane"])
def test_captures_not_confocal_on_a_planar_grid_are_refused_in_one_line(make, says):
    """Refused with f-k's reason, worded for this method, in one line, before anything is computed."""
    scan = make()
    with pytest.raises(ReconstructionError) as fk_err:
        fk.check_confocal_grid(scan)
    messages = []
    with pytest.raises(ReconstructionError) as err:
        lct.lct_volume(scan, ReconParams(), progress=messages.append)
    text = str(err.value)
    assert "\n" not in text and text.startswith("light-cone transform needs a confocal capture on a regular planar")
    assert says in text
    assert text.split(": ", 1)[1] == str(fk_err.value).split(": ", 1)[1]
    assert messages == []


def test_over_budget_is_refused_before_any_work(small_scan, monkeypatch):
    """With a tiny memory budget the transform is refused with the numbers, in one line, before the transients
    are even read."""
    def untouched(*args, **kwargs):
        raise AssertionError("the transients were read before the memory check")

    monkeypatch.setattr(fk, "corrected_rows", untouched)
    messages = []
    with pytest.raises(MemoryBudgetError, match=r"light-cone transform of 5 × 4 spots × \d+ depth samples would "
                                                r"need about \d+ MB, more than the configured memory budget") as err:
        lct.lct_volume(small_scan, ReconParams(memory_budget_bytes=1000), progress=messages.append)
    assert "\n" not in str(err.value) and messages == []


def test_memory_estimate_bounds_the_measured_peak(point_scan):
    """The estimate is at least the peak of the allocations tracemalloc sees (filter built afresh), and not
    wildly above it."""
    cg, lattice = _lattice(point_scan)
    estimate = lct.lct_estimate_bytes(cg, lattice, point_scan.setup.n_bins)
    lct.wiener_filter.cache_clear()
    lct.lct_volume(point_scan, ReconParams(), snr=0.5)                # kernels compiled, nothing kept
    lct.wiener_filter.cache_clear()
    tracemalloc.start()
    try:
        lct.lct_volume(point_scan, ReconParams(), snr=0.5)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak <= estimate <= 3 * peak


@pytest.mark.parametrize("snr", [0.0, -1.0, float("nan"), True, "0.8"])
def test_bad_snr_is_refused(small_scan, snr):
    with pytest.raises(InvalidParameterError, match="SNR"):
        lct.lct_volume(small_scan, ReconParams(), snr=snr)


@pytest.mark.parametrize("factor", [0, 2.5, True])
def test_bad_time_factor_is_refused(small_scan, factor):
    with pytest.raises(InvalidParameterError, match="time_factor"):
        lct.lct_volume(small_scan, ReconParams(), time_factor=factor)
