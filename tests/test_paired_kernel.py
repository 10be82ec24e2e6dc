"""The paired-measurement backprojection kernel against the slow, obvious reference, and its physics."""

import numpy as np
import pytest

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.reconstruct.backprojection import backproject_scan
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernel import pad_images
from nlos_lab.reconstruct.measurements import NonFiniteDataError
from nlos_lab.reconstruct.paired import PairedBackprojector, run_paired_kernel
from nlos_lab.reconstruct.reference import reference_backprojection
from nlos_lab.reconstruct.synthetic import point_images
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
