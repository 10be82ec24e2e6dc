"""The paired-measurement backprojection kernel against the slow, obvious reference, and its physics."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nlos_lab.errors import InvalidParameterError, NonFiniteDataError
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.reconstruct.backprojection import backproject_scan
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels.layouts import pad_images
from nlos_lab.reconstruct.kernels.paired import run_paired_kernel, selected_paired_kernel
from nlos_lab.reconstruct.kernels.paired_window import MARGIN_BINS, group_half_span, window_fits
from nlos_lab.reconstruct.kernels.simd import avx512_available
from nlos_lab.reconstruct.paired import PairedBackprojector
from nlos_lab.reconstruct.testing.reference import reference_backprojection
from nlos_lab.reconstruct.testing.synthetic import point_images
from nlos_lab.scan import Scan

BIN_S = 8e-12


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _bench(rng, m: int, confocal: bool, n_bins: int = 48):
    lasers = np.c_[rng.uniform(-0.2, 0.2, (m, 2)), np.zeros(m)]
    sensors = lasers.copy() if confocal else np.c_[rng.uniform(-0.2, 0.2, (m, 2)), np.zeros(m)]
    b, c = np.array([0.3, 0.1, 0.6]), np.array([-0.3, 0.0, 0.5])
    axes = _rotation(0.4)
    grid = VoxelGrid.from_extent(axes, np.array([-0.05, -0.04, 0.2]), np.array([0.05, 0.04, 0.26]),
                                 [0.02, 0.03, 0.015])
    paths = [np.linalg.norm(lasers - b, axis=1) + np.linalg.norm(lasers - s, axis=1)
             + np.linalg.norm(sensors - s, axis=1) + np.linalg.norm(sensors - c, axis=1)
             for s in grid.centres().reshape(-1, 3)]
    t0 = float(np.min(paths)) / C_M_PER_S - 6 * BIN_S
    setup = Setup(b, c, sensors, lasers, np.array([0.0, 0.0, 1.0]), TimeWindow(t0, BIN_S, n_bins))
    return setup, grid


def _reference(setup, grid, images, jitter, alpha):
    """The paired backprojection is the sum over measurements of one-laser, one-pixel streak backprojections."""
    return sum(reference_backprojection(grid, setup.laser_spots[n], setup.laser_origin, setup.wall_pixels[n:n + 1],
                                        setup.camera_origin, images[n:n + 1], [jitter[n]], setup.time_start_s,
                                        setup.time_bin_s, alpha)
               for n in range(setup.n_positions))


@pytest.mark.slow
@pytest.mark.parametrize("confocal", [False, True])
@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.0])
def test_kernel_matches_the_reference(confocal, alpha):
    """Random transients, sub-bin jitter, a rotated anisotropic grid: the kernel equals the definition
    (path r1 + r2 + r3 + r4 to the voxel centre, linear interpolation between bin centres, zero outside the
    window, weight (r2·r3)^α) to float32 accuracy."""
    rng = np.random.default_rng(7 + int(confocal) + int(10 * alpha))
    setup, grid = _bench(rng, 10, confocal)
    images = rng.uniform(0.0, 1.0, (10, 1, setup.n_bins)).astype(np.float32)
    jitter = rng.uniform(-5e-12, 5e-12, 10)
    bp = PairedBackprojector(setup, grid, alpha=alpha)
    bp.add_positions(range(10), list(images), jitter)
    ref = _reference(setup, grid, images, jitter, alpha)
    assert ref.max() > 0
    assert np.max(np.abs(bp.heatmap - ref)) <= 2e-5 * np.max(np.abs(ref))
    assert bp.updates == grid.n_voxels * 10


def test_time_downsampling_sums_bins():
    """With time_factor 2 the kernel backprojects the transients summed in pairs of bins on 2× wider bins."""
    rng = np.random.default_rng(3)
    setup, grid = _bench(rng, 6, False, n_bins=40)
    images = rng.uniform(0.0, 1.0, (6, 1, 40)).astype(np.float32)
    bp = PairedBackprojector(setup, grid, time_factor=2)
    bp.add_positions(range(6), list(images), np.zeros(6))
    wide = setup.with_window(TimeWindow(setup.time_start_s, 2 * BIN_S, 20))
    ref = _reference(wide, grid, images.reshape(6, 1, 20, 2).sum(axis=3), np.zeros(6), 1.0)
    assert np.max(np.abs(bp.heatmap - ref)) <= 2e-5 * np.max(np.abs(ref))


def test_incremental_equals_batch_and_refuses_repeats():
    """Adding measurements one at a time (any order) gives the batch heatmap to float32 rounding."""
    rng = np.random.default_rng(5)
    setup, grid = _bench(rng, 8, False)
    images = rng.uniform(0.0, 1.0, (8, 1, setup.n_bins)).astype(np.float32)
    jitter = rng.uniform(-3e-12, 3e-12, 8)
    batch = PairedBackprojector(setup, grid)
    batch.add_positions(range(8), list(images), jitter)
    one = PairedBackprojector(setup, grid)
    for i in rng.permutation(8):
        one.add_position(int(i), images[i], jitter[i])
    assert np.max(np.abs(one.heatmap - batch.heatmap)) <= 1e-6 * np.max(np.abs(batch.heatmap))
    with pytest.raises(InvalidParameterError, match="already added"):
        one.add_position(0, images[0], 0.0)


def test_bad_input_is_refused():
    rng = np.random.default_rng(1)
    setup, grid = _bench(rng, 4, True)
    bp = PairedBackprojector(setup, grid)
    with pytest.raises(InvalidParameterError, match="shape"):
        bp.add_position(0, np.zeros((2, setup.n_bins)), 0.0)
    with pytest.raises(InvalidParameterError, match="outside"):
        bp.add_position(4, np.zeros((1, setup.n_bins)), 0.0)
    bad = np.zeros((1, setup.n_bins))
    bad[0, 3] = np.nan
    with pytest.raises(NonFiniteDataError, match="bin 3"):
        bp.add_position(1, bad, 0.0)
    product = Setup(setup.laser_origin, setup.camera_origin, setup.wall_pixels[:3], setup.laser_spots,
                    setup.wall_normal, setup.window)
    with pytest.raises(InvalidParameterError, match="one sensor spot per laser spot"):
        PairedBackprojector(product, grid)


def test_point_scatterer_peaks_at_its_position():
    """A point scatterer's confocal transients (Gaussian pulses at D/c, amplitude 1/(r2·r3)²) backproject to a
    heatmap whose maximum is the voxel holding the point, and ``backproject_scan`` dispatches paired scans."""
    xs = np.linspace(-0.15, 0.15, 7)
    spots = np.array([(x, y, 0.0) for x in xs for y in xs])
    point = np.array([0.02, -0.01, 0.24])
    setup = Setup(np.array([0.1, 0.0, 0.6]), np.array([-0.1, 0.0, 0.6]), spots, spots, np.array([0.0, 0.0, 1.0]),
                  TimeWindow(0.0, 4e-12, 1))
    d = setup.path_lengths(point).diagonal()
    setup = setup.with_window(TimeWindow(d.min() / C_M_PER_S - 20 * 4e-12, 4e-12, 128))
    full = point_images(setup, point[None, :])                      # (N, N, T): every (laser, sensor) pair
    images = full[np.arange(len(spots)), np.arange(len(spots))][:, None, :].astype(np.float32)
    scan = Scan(setup=setup, images=images, acquired=np.ones(len(spots), bool), jitter_s=np.zeros(len(spots)),
                power=np.ones(len(spots)), layout="paired")
    grid = VoxelGrid.from_extent(np.eye(3), point - 0.0205, point + 0.0205, 0.004)
    bp = backproject_scan(scan, grid, pixel_factor=8)
    assert isinstance(bp, PairedBackprojector)
    peak = np.unravel_index(np.argmax(bp.heatmap), grid.shape)
    assert np.linalg.norm(grid.voxel_to_world(peak) - point) <= 0.004


def test_blocks_and_tiles_do_not_change_the_sum():
    """Measurement blocks of 3 and 2 × 3 voxel tiles (blocks and tiles cut mid-grid) give the same heatmap
    as the defaults, to float32 rounding of the per-block partial sums."""
    rng = np.random.default_rng(11)
    setup, grid = _bench(rng, 10, False)
    images = rng.uniform(0.0, 1.0, (10, 1, setup.n_bins)).astype(np.float32)
    jitter = rng.uniform(-5e-12, 5e-12, 10)
    default = PairedBackprojector(setup, grid)
    default.add_positions(range(10), list(images), jitter)
    heat = np.zeros(grid.n_voxels)
    run_paired_kernel(heat, grid, setup.laser_spots, setup.wall_pixels, setup.r1(), setup.r4(), jitter,
                      pad_images(images), setup.n_bins, setup.time_start_s, setup.time_bin_s, 1.0,
                      tile_u=2, tile_v=3, block=3)
    assert np.max(np.abs(heat.reshape(grid.shape) - default.heatmap)) <= 1e-6 * np.max(default.heatmap)


def test_bench_far_from_the_wall_keeps_sub_bin_accuracy():
    """Laser and sensor origins 100 m from the wall: r1 + r4 ≈ 200 m ≈ 83 000 bins of 8 ps, absorbed in
    float64 into each measurement's constant, so the float32 inner loop still matches the reference."""
    rng = np.random.default_rng(13)
    setup, grid = _bench(rng, 8, False)
    far = Setup(np.array([3.0, 1.0, 100.0]), np.array([-2.0, 0.0, 100.0]), setup.wall_pixels, setup.laser_spots,
                setup.wall_normal, TimeWindow(0.0, BIN_S, setup.n_bins))
    paths = [far.r1() + np.linalg.norm(far.laser_spots - s, axis=1) + np.linalg.norm(far.wall_pixels - s, axis=1)
             + far.r4() for s in grid.centres().reshape(-1, 3)]
    far = far.with_window(TimeWindow(float(np.min(paths)) / C_M_PER_S - 6 * BIN_S, BIN_S, setup.n_bins))
    images = rng.uniform(0.0, 1.0, (8, 1, setup.n_bins)).astype(np.float32)
    bp = PairedBackprojector(far, grid)
    bp.add_positions(range(8), list(images), np.zeros(8))
    ref = _reference(far, grid, images, np.zeros(8), 1.0)
    assert ref.max() > 0
    assert np.max(np.abs(bp.heatmap - ref)) <= 2e-5 * np.max(np.abs(ref))


# --- the window kernel (AVX-512): in-register lookups over a 32-bin window per 16-voxel group ------------------

def _window_case(rng, m, confocal, voxel_m, bin_s, n_bins=160, shape=(9, 7, 5), tilt=0.3):
    """``m`` measurements over a 40 cm wall, a rotated grid of ``shape`` voxels of ``voxel_m`` about 25 cm away,
    the window placed so that some paths fall before it and some after."""
    lasers = np.c_[rng.uniform(-0.2, 0.2, (m, 2)), np.zeros(m)]
    sensors = lasers.copy() if confocal else np.c_[rng.uniform(-0.2, 0.2, (m, 2)), np.zeros(m)]
    b, c = np.array([0.3, 0.1, 0.6]), np.array([-0.3, 0.0, 0.5])
    axes = _rotation(tilt)
    half = 0.5 * np.asarray(shape) * voxel_m
    grid = VoxelGrid.from_extent(axes, np.array([0.0, 0.0, 0.25]) - half, np.array([0.0, 0.0, 0.25]) + half,
                                 voxel_m)
    r = [np.linalg.norm(lasers - b, axis=1) + np.linalg.norm(lasers - s, axis=1) + np.linalg.norm(sensors - s, axis=1)
         + np.linalg.norm(sensors - c, axis=1) for s in grid.corners()]
    mid = 0.5 * (float(np.min(r)) + float(np.max(r)))
    t0 = mid / C_M_PER_S - 0.5 * n_bins * bin_s
    setup = Setup(b, c, sensors, lasers, np.array([0.0, 0.0, 1.0]), TimeWindow(t0, bin_s, n_bins))
    images = rng.uniform(0.0, 1.0, (m, 1, n_bins)).astype(np.float32)
    jitter = rng.uniform(-3 * bin_s, 3 * bin_s, m)
    return setup, grid, images, jitter


def _run(setup, grid, images, jitter, kernel, alpha=1.0):
    heat = np.zeros(grid.n_voxels)
    ran = run_paired_kernel(heat, grid, setup.laser_spots, setup.wall_pixels, setup.r1(), setup.r4(), jitter,
                            pad_images(images), setup.n_bins, setup.time_start_s, setup.time_bin_s, alpha,
                            kernel=kernel)
    return heat.reshape(grid.shape), ran.kernel


needs_avx512 = pytest.mark.skipif(not avx512_available(), reason="the window kernel needs a CPU with AVX-512F")


@needs_avx512
@pytest.mark.parametrize("confocal", [True, False])
def test_window_kernel_matches_the_reference(confocal):
    """Fine voxels (3 mm) at 4 ps bins, a rotated grid whose sides are not multiples of the 4 × 4 groups,
    paths before, inside and after the window: the window kernel equals the definition (the path to the voxel
    centre, linear interpolation between bin centres, zero outside the window, weight r2·r3) to float32
    accuracy, as the gather kernel does."""
    rng = np.random.default_rng(21 + int(confocal))
    setup, grid, images, jitter = _window_case(rng, 12, confocal, 0.003, 4e-12, n_bins=64)
    heat, ran = _run(setup, grid, images, jitter, "window")
    assert ran == "window"
    ref = _reference(setup, grid, images, jitter, 1.0)
    centres = grid.centres().reshape(-1, 3)
    paths = (setup.r1() + setup.r4() + np.linalg.norm(centres[:, None] - setup.laser_spots, axis=2)
             + np.linalg.norm(centres[:, None] - setup.wall_pixels, axis=2))
    bins = (paths / C_M_PER_S + jitter - setup.time_start_s) / setup.time_bin_s
    assert np.any(bins < -1) and np.any(bins > setup.n_bins + 1) and ref.max() > 0   # paths before and after it
    # the bin offsets here are ~1000 bins, where float32 resolves 6e-5 bin: both kernels are that close
    gathered, _ = _run(setup, grid, images, jitter, "gather")
    for result in (heat, gathered):
        np.testing.assert_allclose(result / ref.max(), ref / ref.max(), rtol=0, atol=6e-5)


@needs_avx512
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(voxel_mm=st.floats(0.5, 12.0), bin_ps=st.floats(1.0, 16.0), tilt=st.floats(-0.8, 0.8),
       confocal=st.booleans(), nu=st.integers(1, 11), nv=st.integers(1, 11), seed=st.integers(0, 2**16))
def test_window_kernel_on_random_geometry(voxel_mm, bin_ps, tilt, confocal, nu, nv, seed):
    """Random voxel sizes, bin widths, grid orientations and sizes: where the 4 × 4 groups fit the window the
    window kernel runs, else the gather kernel; either way the result equals the definition to float32
    accuracy, and the two kernels agree to the float32 resolution of the bin offsets (thousands of bins at
    the finest bins, where the gather kernel rounds the offset plus path term at that magnitude)."""
    rng = np.random.default_rng(seed)
    setup, grid, images, jitter = _window_case(rng, 24, confocal, voxel_mm * 1e-3, bin_ps * 1e-12, n_bins=96,
                                               shape=(nu, nv, 3), tilt=tilt)
    heat, ran = _run(setup, grid, images, jitter, "window")
    fits = window_fits(grid.voxel_size, 1.0 / (C_M_PER_S * setup.time_bin_s))
    assert ran == ("window" if fits else "gather")
    ref = _reference(setup, grid, images, jitter, 1.0)
    # the scale of the sums: every path's weight r2·r3 times the transients' largest value (1), summed
    centres = grid.centres().reshape(-1, 3)
    weights = (np.linalg.norm(centres[:, None] - setup.laser_spots, axis=2)
               * np.linalg.norm(centres[:, None] - setup.wall_pixels, axis=2))
    scale = float(weights.sum(axis=1).max())
    # the per-measurement bin offsets are stored in float32 (both kernels): at 1 ps bins they are ~3000 bins,
    # resolved to 2.4e-4 bin, and the random transients change by up to their whole value per bin
    offsets = (setup.r1() + setup.r4()) / (C_M_PER_S * setup.time_bin_s) - setup.time_start_s / setup.time_bin_s
    atol = max(3e-5, float(np.spacing(np.float32(np.max(np.abs(offsets))))))
    np.testing.assert_allclose(heat / scale, ref / scale, rtol=0, atol=atol)
    gathered, _ = _run(setup, grid, images, jitter, "gather")
    np.testing.assert_allclose(heat / scale, gathered / scale, rtol=0, atol=atol)


@needs_avx512
def test_window_kernel_incremental_equals_batch():
    """Measurements added one at a time sum to the batch's heatmap (float64 accumulation across calls)."""
    rng = np.random.default_rng(5)
    setup, grid, images, jitter = _window_case(rng, 9, True, 0.003, 4e-12, n_bins=64)
    batch = PairedBackprojector(setup, grid)
    batch.add_positions(range(9), list(images), jitter)
    one = PairedBackprojector(setup, grid)
    for n in range(9):
        one.add_position(n, images[n], jitter[n])
    np.testing.assert_allclose(one.heatmap, batch.heatmap, rtol=1e-6, atol=1e-6 * batch.heatmap.max())


def test_paired_kernel_choice(monkeypatch):
    """The window kernel where AVX-512 exists, α = 1 and the groups fit the window; NLOS_KERNEL=gather, another
    α, or coarse voxels at fine bins choose the gather kernel."""
    fine, coarse = np.full(3, 0.003), np.full(3, 0.03)
    monkeypatch.delenv("NLOS_KERNEL", raising=False)
    expected = "window" if avx512_available() else "gather"
    assert selected_paired_kernel(1.0, voxel_size=fine, time_bin_s=4e-12) == expected
    assert selected_paired_kernel(0.5, voxel_size=fine, time_bin_s=4e-12) == "gather"
    assert selected_paired_kernel(1.0, voxel_size=coarse, time_bin_s=2e-12) == "gather"
    monkeypatch.setenv("NLOS_KERNEL", "gather")
    assert selected_paired_kernel(1.0, voxel_size=fine, time_bin_s=4e-12) == "gather"


def test_group_bound_holds():
    """Every voxel of a 4 × 4 group is within the bound of the group centre's bin position, for spots anywhere
    (the bound the window kernel's window start relies on)."""
    rng = np.random.default_rng(9)
    size = np.array([0.004, 0.003, 0.005])
    inv = 1.0 / (C_M_PER_S * 4e-12)
    offsets = np.array([[(i - 1.5) * size[0], (j - 1.5) * size[1], 0.0] for i in range(4) for j in range(4)])
    centre = np.array([0.01, -0.02, 0.3])
    spots = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)]
    r_c = np.linalg.norm(spots - centre, axis=1)
    r = np.linalg.norm(spots[:, None, :] - (centre + offsets)[None], axis=2)
    spread = np.max(np.abs(2 * (r - r_c[:, None])) * inv)
    assert spread <= group_half_span(size, inv) - MARGIN_BINS + 1e-9
    assert spread > 0.8 * (group_half_span(size, inv) - MARGIN_BINS)       # and it is not loose


@needs_avx512
def test_window_kernel_blocks_do_not_change_the_sum():
    """Blocks of 7 or 100 measurements (not multiples of the 16 measurements whose windows are placed at once,
    the last one short) give the default's heatmap to float32 rounding."""
    rng = np.random.default_rng(11)
    setup, grid, images, jitter = _window_case(rng, 37, True, 0.003, 4e-12, n_bins=64)
    results = []
    for block in (None, 7, 100):
        heat = np.zeros(grid.n_voxels)
        ran = run_paired_kernel(heat, grid, setup.laser_spots, setup.wall_pixels, setup.r1(), setup.r4(), jitter,
                                pad_images(images), setup.n_bins, setup.time_start_s, setup.time_bin_s, 1.0,
                                block=block, kernel="window")
        assert ran.kernel == "window"
        results.append(heat)
    for heat in results[1:]:
        np.testing.assert_allclose(heat, results[0], rtol=0, atol=2e-6 * results[0].max())
