"""Numerical stability of the reconstruction at the extremes: nothing may go NaN/Inf silently or crash.

Every case either produces finite results that agree with the float64 reference, or raises a clear,
specific error.
"""

import numpy as np
import pytest

from nlos_lab.errors import InvalidParameterError, NonFiniteDataError, ReconstructionError
from nlos_lab.geometry import Setup, TimeWindow, camera_line, default_setup, fit_time_window, laser_spot_pattern
from nlos_lab.reconstruct import ReconParams, reconstruct
from nlos_lab.reconstruct.backprojection import Backprojector
from nlos_lab.reconstruct.filters import confidence, second_derivative_w
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.surfaces import extract_surface
from nlos_lab.reconstruct.testing.reference import reference_backprojection
from nlos_lab.reconstruct.testing.synthetic import point_scan
from nlos_lab.scan import Scan

pytestmark = pytest.mark.usefixtures("each_kernel")   # every test on each kernel (conftest)

BOX = [-0.02, 0.02, -0.02, 0.02, 0.23, 0.27]


def setup_for(point=(0.0, 0.0, 0.25), n_positions=4, n_pixels=16, n_bins=128):
    setup = default_setup(n_positions=n_positions, n_pixels=n_pixels, n_bins=n_bins)
    setup, _ = fit_time_window(setup, np.array([point]))
    return setup


def heat_of(setup, grid, images, jitter):
    bp = Backprojector(setup, grid)
    bp.add_positions(range(setup.n_positions), images, jitter)
    return bp.heatmap


def reference(setup, grid, images, jitter):
    return reference_backprojection(grid, setup.laser_spots, setup.laser_origin, setup.wall_pixels,
                                    setup.camera_origin, images, jitter, setup.time_start_s, setup.time_bin_s)


def assert_all_finite(recon):
    for name in ("heatmap", "filtered", "confidence", "points"):
        assert np.all(np.isfinite(getattr(recon, name))), name
    assert not np.any(np.isinf(recon.depth_map))


def scan_of(setup, images, jitter=None):
    n = setup.n_positions
    return Scan(setup=setup, images=images, acquired=np.ones(n, bool),
                jitter_s=np.zeros(n) if jitter is None else np.asarray(jitter, float), power=np.ones(n))


def test_voxels_on_and_next_to_the_wall():
    """r2 or r3 = 0 exactly (a voxel on a laser spot, one on a pixel's wall point) and 1 nm off the wall."""
    setup = Setup(laser_origin=[0.08, 0.0, 0.58], camera_origin=[-0.08, 0.0, 0.58],
                  wall_pixels=camera_line(8), laser_spots=[[0.0375, 0.0, 0.0], [0.05, -0.05, 0.0]],
                  wall_normal=[0, 0, 1], window=TimeWindow(0.0, 8e-12, 512))
    # start the window at the shortest path through the wall region so near-wall voxels get data
    lo, _ = setup.path_range(np.array([[0.0, 0.0, 1e-3]]))
    setup = setup.with_window(TimeWindow(lo / 299_792_458.0 - 50e-12, 8e-12, 512))
    rng = np.random.default_rng(0)
    images = rng.random((2, 8, 512)).astype(np.float32)
    # voxel (0, 0, 0) sits exactly on pixel 4's wall point (r3 = 0); voxel (2, 0, 0) on laser spot 0,
    # which is also pixel 5's wall point (r2 = r3 = 0); the next layers are 1 nm and 2 nm off the wall
    grid = VoxelGrid(origin=[0.0125, 0.0, 0.0], axes=np.eye(3), voxel_size=[0.0125, 0.0125, 1e-9],
                     shape=(3, 2, 3))
    assert np.allclose(grid.voxel_to_world([0, 0, 0]), setup.wall_pixels[4])
    assert np.allclose(grid.voxel_to_world([2, 0, 0]), setup.laser_spots[0])
    assert np.allclose(grid.voxel_to_world([2, 0, 0]), setup.wall_pixels[5])
    heat = heat_of(setup, grid, images, [0.0, 0.0])
    assert np.all(np.isfinite(heat))
    ref = reference(setup, grid, images, [0.0, 0.0])
    np.testing.assert_allclose(heat, ref, rtol=0, atol=2e-5 * ref.max())
    conf = confidence(second_derivative_w(heat))
    surf = extract_surface(conf, second_derivative_w(heat), grid, [0, 0, 0], [0, 0, 1], heatmap=heat)
    assert np.all(np.isfinite(conf)) and np.all(np.isfinite(surf.points))


def test_far_object_and_far_bench_keep_path_precision():
    """A point 5 m from the wall seen by a laser and camera 100 m away (paths ≈ 210 m, bins of 0.6 mm).

    The kernel must agree with the float64 reference, and the heatmap along the column through the point
    must peak at the point's depth. In bins, D/(c·dt) ≈ 350 000 here: float32 holds that to ≈ 0.03 bin
    only, so the kernel must form the fractional bin from offsets taken in float64 (see kernels/gather.py).
    """
    spots = laser_spot_pattern(4)
    setup = Setup(laser_origin=[0.08, 0.0, 100.0], camera_origin=[-0.08, 0.0, 100.0],
                  wall_pixels=camera_line(16), laser_spots=spots, wall_normal=[0, 0, 1],
                  window=TimeWindow(0.0, 2e-12, 256))
    point = np.array([0.0, 0.0, 5.0])
    setup, fits = fit_time_window(setup, point[None], margin_bins=60)
    assert fits
    scan = point_scan(setup, point[None])
    grid = VoxelGrid.from_world_box([-0.0025, -0.0025, 4.99], [0.0025, 0.0025, 5.01], [0.005, 0.005, 0.0005])
    heat = heat_of(setup, grid, scan.images, scan.jitter_s)
    ref = reference(setup, grid, scan.images, scan.jitter_s)
    np.testing.assert_allclose(heat, ref, rtol=0, atol=1e-4 * ref.max())
    column = heat[0, 0]
    depths = grid.voxel_to_world(np.stack([np.zeros(grid.shape[2]), np.zeros(grid.shape[2]),
                                           np.arange(grid.shape[2])], 1))[:, 2]
    assert abs(depths[np.argmax(column)] - 5.0) <= grid.voxel_size[2]


def test_saturated_16bit_images():
    """Every pixel at 65535 counts: sums stay finite (float64 accumulation) and match the reference; the
    whole reconstruction refuses such a scan with the saturation check's message instead of a surface."""
    setup = setup_for(n_positions=3, n_pixels=8)
    images = np.full((3, 8, setup.n_bins), np.iinfo(np.uint16).max, dtype=np.uint16)
    scan = scan_of(setup, images)
    grid = VoxelGrid.from_world_box(BOX[0::2], BOX[1::2], 0.01)
    heat = heat_of(setup, grid, scan.corrected_images(), scan.jitter_s)
    ref = reference(setup, grid, images.astype(np.float64), np.zeros(3))
    np.testing.assert_allclose(heat, ref, rtol=0, atol=2e-5 * ref.max())
    with pytest.raises(ReconstructionError, match="saturated"):
        reconstruct(scan, ReconParams(voxel_size_m=0.005), box=BOX)


def test_all_zero_images():
    """No signal: zero heatmap, zero confidence (not 0/0), no points, depth map all NaN ('none')."""
    setup = setup_for(n_positions=3, n_pixels=8)
    scan = scan_of(setup, np.zeros((3, 8, setup.n_bins), dtype=np.uint16))
    recon = reconstruct(scan, ReconParams(voxel_size_m=0.005), box=BOX)
    assert_all_finite(recon)
    assert not recon.heatmap.any() and not recon.confidence.any()
    assert len(recon.points) == 0 and np.all(np.isnan(recon.depth_map))
    with pytest.raises(ReconstructionError, match="no object"):
        reconstruct(scan, ReconParams(voxel_size_m=0.005))


def test_single_position_single_pixel():
    setup = setup_for(n_positions=1, n_pixels=1)
    scan = point_scan(setup, np.array([[0.0, 0.0, 0.25]]))
    grid = VoxelGrid.from_world_box(BOX[0::2], BOX[1::2], 0.005)
    heat = heat_of(setup, grid, scan.images, scan.jitter_s)
    ref = reference(setup, grid, scan.images, scan.jitter_s)
    assert ref.max() > 0
    np.testing.assert_allclose(heat, ref, rtol=0, atol=2e-5 * ref.max())
    assert_all_finite(reconstruct(scan, ReconParams(voxel_size_m=0.005), box=BOX))


def test_one_voxel_grid():
    setup = setup_for(n_positions=2, n_pixels=8)
    scan = point_scan(setup, np.array([[0.0, 0.0, 0.25]]))
    grid = VoxelGrid(origin=[0.0, 0.0, 0.25], axes=np.eye(3), voxel_size=0.003, shape=(1, 1, 1))
    heat = heat_of(setup, grid, scan.images, scan.jitter_s)
    ref = reference(setup, grid, scan.images, scan.jitter_s)
    np.testing.assert_allclose(heat, ref, rtol=2e-5)
    recon = reconstruct(scan, ReconParams(), grid=grid)
    assert_all_finite(recon)
    assert recon.heatmap.shape == (1, 1, 1) and recon.depth_map.shape == (1, 1)


def test_voxels_whose_paths_fall_outside_the_window():
    """Voxels 2 m away from a window placed at 25 cm get exactly 0 (no wrap, no clamping to the edge)."""
    setup = setup_for(n_positions=2, n_pixels=8)
    images = np.ones((2, 8, setup.n_bins), dtype=np.float32)
    far = VoxelGrid.from_world_box([-0.02, -0.02, 2.0], [0.02, 0.02, 2.04], 0.01)
    near_wall = VoxelGrid.from_world_box([-0.02, -0.02, 0.001], [0.02, 0.02, 0.02], 0.01)
    assert not heat_of(setup, far, images, [0.0, 0.0]).any()
    assert not heat_of(setup, near_wall, images, [0.0, 0.0]).any()
    with pytest.raises(InvalidParameterError, match="outside the time window's reach"):
        reconstruct(scan_of(setup, images), ReconParams(), box=[-0.02, 0.02, -0.02, 0.02, 2.0, 2.04])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_jitter_larger_than_the_window(sign):
    """A jitter of twice the window length moves every path out of the window: zero heat, no crash."""
    setup = setup_for(n_positions=2, n_pixels=8)
    images = np.ones((2, 8, setup.n_bins), dtype=np.float32)
    span = setup.n_bins * setup.time_bin_s
    grid = VoxelGrid.from_world_box(BOX[0::2], BOX[1::2], 0.01)
    heat = heat_of(setup, grid, images, [sign * 2 * span] * 2)
    assert np.all(np.isfinite(heat)) and not heat.any()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_data_is_rejected(bad):
    setup = setup_for(n_positions=2, n_pixels=8)
    images = np.ones((2, 8, setup.n_bins), dtype=np.float32)
    images[1, 3, 17] = bad
    grid = VoxelGrid.from_world_box(BOX[0::2], BOX[1::2], 0.01)
    bp = Backprojector(setup, grid)
    with pytest.raises(NonFiniteDataError, match=r"position 1 .* pixel 3, bin 17"):
        bp.add_position(1, images[1], 0.0)
    with pytest.raises(NonFiniteDataError, match="position 1"):
        reconstruct(scan_of(setup, images), ReconParams(), box=BOX)


def test_non_finite_jitter_of_an_acquired_position_is_rejected():
    setup = setup_for(n_positions=2, n_pixels=8)
    images = np.ones((2, 8, setup.n_bins), dtype=np.float32)
    with pytest.raises(NonFiniteDataError, match="jitter of laser position 0"):
        reconstruct(scan_of(setup, images, jitter=[np.nan, 0.0]), ReconParams(), box=BOX)


@pytest.mark.parametrize("size", [0.0, -0.003, np.nan, [0.003, 0.0, 0.003]])
def test_non_positive_voxel_sizes_are_rejected(size):
    with pytest.raises(InvalidParameterError, match="voxel size|voxel_size"):
        VoxelGrid.from_world_box(BOX[0::2], BOX[1::2], size)


@pytest.mark.parametrize("size", [0.0, -1e-3])
def test_non_positive_voxel_size_parameter_is_rejected(size):
    with pytest.raises(InvalidParameterError, match="voxel_size_m must be a positive number"):
        ReconParams(voxel_size_m=size)


@pytest.mark.parametrize("box", [[0.02, 0.02, -0.02, 0.02, 0.23, 0.27], [-0.02, 0.02, -0.02, 0.02, 0.27, 0.23]])
def test_empty_boxes_are_rejected(box):
    setup = setup_for(n_positions=2, n_pixels=8)
    scan = scan_of(setup, np.ones((2, 8, setup.n_bins), dtype=np.float32))
    with pytest.raises(InvalidParameterError, match="empty box"):
        reconstruct(scan, ReconParams(), box=box)
    with pytest.raises(InvalidParameterError, match="positive integers"):
        VoxelGrid(origin=[0, 0, 0], axes=np.eye(3), voxel_size=0.01, shape=(4, 0, 4))


def _fk_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("nlos_lab.reconstruct.fk") is not None


NEW_METHODS = ["phasor", pytest.param("fk", marks=pytest.mark.skipif(
    not _fk_available(), reason="f-k migration (nlos_lab/reconstruct/fk.py) is not in this tree yet"))]


def _confocal_scan(images_of):
    """A small confocal capture on a planar 6 × 6 grid (what f-k needs; phasor takes it too)."""
    xs = np.linspace(-0.1, 0.1, 6)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((6, 6))], axis=-1).reshape(-1, 3)
    setup = Setup([0.1, 0.0, 0.6], [-0.1, 0.0, 0.6], spots, spots, [0, 0, 1.0], TimeWindow(0.0, 4e-12, 1))
    d = setup.path_lengths(np.array([0.0, 0.0, 0.25])).diagonal()
    setup = setup.with_window(TimeWindow(d.min() / 299_792_458.0 - 40 * 4e-12, 4e-12, 128))
    n = len(spots)
    return Scan(setup=setup, images=images_of((n, 1, 128)), acquired=np.ones(n, bool), jitter_s=np.zeros(n),
                power=np.ones(n), layout="paired")


def _scan_for(method, images_of):
    if method == "fk":
        return _confocal_scan(images_of)
    setup = setup_for(n_positions=3, n_pixels=8)
    return scan_of(setup, images_of((3, 8, setup.n_bins)))


@pytest.mark.parametrize("method", NEW_METHODS)
def test_new_methods_on_all_zero_images(method):
    """No signal: zero volume and confidence, no points, for phasor and f-k as for backprojection."""
    scan = _scan_for(method, lambda shape: np.zeros(shape, dtype=np.uint16))
    recon = reconstruct(scan, ReconParams(voxel_size_m=0.005, method=method), box=BOX)
    assert_all_finite(recon)
    assert not recon.heatmap.any() and not recon.confidence.any()
    assert len(recon.points) == 0 and np.all(np.isnan(recon.depth_map))


@pytest.mark.parametrize("method", NEW_METHODS)
def test_new_methods_on_saturated_images(method):
    """Every fifth bin clipped at 65535 counts (below the share the saturation check refuses), the rest
    zero: finite stages, non-negative magnitude."""
    def images_of(shape):
        img = np.zeros(shape, dtype=np.uint16)
        img[..., ::5] = np.iinfo(np.uint16).max
        return img

    scan = _scan_for(method, images_of)
    recon = reconstruct(scan, ReconParams(voxel_size_m=0.005, method=method), box=BOX)
    assert_all_finite(recon)
    assert recon.heatmap.min() >= 0


@pytest.mark.parametrize("method", NEW_METHODS)
def test_new_methods_on_a_single_hot_bin(method):
    """One bin of one measurement at 65535, the rest zero: a finite volume with signal somewhere."""
    def images_of(shape):
        img = np.zeros(shape, dtype=np.uint16)
        img[0, 0, shape[2] // 2] = np.iinfo(np.uint16).max
        return img

    recon = reconstruct(_scan_for(method, images_of), ReconParams(voxel_size_m=0.005, method=method), box=BOX)
    assert_all_finite(recon)
    assert recon.heatmap.max() > 0 and recon.heatmap.min() >= 0


def test_phasor_wavelength_shorter_than_two_bins_is_refused():
    """2 ps bins hold 0.6 mm of path: a 1 mm virtual wavelength is refused with the limit in the message."""
    scan = _scan_for("phasor", lambda shape: np.ones(shape, dtype=np.uint16))
    with pytest.raises(InvalidParameterError, match=r"shorter than two time bins.*--wavelength 0\.0012"):
        reconstruct(scan, ReconParams(method="phasor", wavelength_m=1e-3), box=BOX)
