"""Simulated confocal captures through the default command (``auto``: the light-cone transform on the
capture's own lattice): objects far apart in depth, a wide and long capture, and columns with nothing in them.

The transients come from the project's forward model (third bounce, Lambertian cosines, the detector's
bin-integrated Gaussian response), one sensor spot on each laser spot, with Poisson noise.
"""

import math

import numba
import numpy as np
import pytest
from scipy.spatial import cKDTree

from nlos_lab.forward import render_paired
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.scan import Scan
from nlos_lab.scenes import Scene, letters_iti, patch

LASER_XYZ = np.array([0.1, 0.0, 0.6])
SENSOR_XYZ = np.array([-0.1, 0.0, 0.6])
NEAR_M, FAR_M = 0.35, 0.65


def confocal_scan(scene: Scene, *, n: int, wall_m: float, bin_s: float, n_bins: int | None = None, peak=400.0,
                  seed=0) -> Scan:
    xs = np.linspace(-wall_m / 2, wall_m / 2, n)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    spots = np.stack([gx, gy, np.zeros_like(gx)], axis=-1).reshape(-1, 3)
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, np.array([0.0, 0.0, 1.0]), TimeWindow(0.0, bin_s, 1),
                  fwhm_s=30e-12)
    lo, hi = setup.path_range(scene.points)
    start = max(0.0, lo / C_M_PER_S - 40 * bin_s)
    bins = int(math.ceil((hi / C_M_PER_S - start) / bin_s)) + 40 if n_bins is None else n_bins
    setup = setup.with_window(TimeWindow(start, bin_s, bins))
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)            # the forward model's per-spot calls are tiny: threads only cost
        counts = render_paired(setup, scene)
    finally:
        numba.set_num_threads(threads)
    counts *= peak / counts.max()
    images = np.random.default_rng(seed).poisson(counts).astype(np.float32)
    m = setup.n_positions
    return Scan(setup=setup, images=images, acquired=np.ones(m, bool), jitter_s=np.zeros(m), power=np.ones(m),
                layout="paired")


def joined(name, parts) -> Scene:
    return Scene(name=name, points=np.concatenate([p.points for p in parts]),
                 normals=np.concatenate([p.normals for p in parts]), areas=np.concatenate([p.areas for p in parts]),
                 albedo=np.concatenate([p.albedo for p in parts]),
                 part=np.concatenate([np.full(len(p.points), k) for k, p in enumerate(parts)]))


@pytest.fixture(scope="module")
def two_letters():
    """The T of letters-iti at 35 cm and the left I at 65 cm (30 cm apart in depth), 32 × 32 scan points over
    0.4 m, 8 ps bins."""
    letters = letters_iti(depths_m=(FAR_M, NEAR_M, NEAR_M))
    scene = joined("T near, I far", [letters.subset(letters.part == 1), letters.subset(letters.part == 0)])
    return confocal_scan(scene, n=32, wall_m=0.4, bin_s=8e-12), scene


def _on(points, part_points, radius_m):
    """Points whose (x, y) lie within ``radius_m`` of the part's footprint."""
    dist, _ = cKDTree(part_points[:, :2]).query(points[:, :2])
    return points[dist <= radius_m]


@pytest.mark.slow
def test_two_letters_thirty_centimetres_apart_are_both_recovered_by_default(two_letters):
    """Both letters get surface points on their footprints, within one depth sample (3 mm at balanced) of
    their depths, although the far one returns about a tenth of the near one's light."""
    scan, scene = two_letters
    recon = reconstruct(scan, preset("balanced"))
    assert recon.parameters["method"] == "lct" and recon.parameters["own_grid"]
    step = float(recon.grid.voxel_size[2])
    for k, depth in ((0, NEAR_M), (1, FAR_M)):
        on = _on(recon.points, scene.points[scene.part == k], 0.005)
        assert len(on) >= 5, f"letter {k}: {len(on)} points"
        assert abs(np.median(on[:, 2]) - depth) <= step, f"letter {k} at {np.median(on[:, 2]):.4f} m"


@pytest.mark.slow
def test_no_surface_where_nothing_is(two_letters):
    """Most of the 32 × 32 columns see neither letter; no surface point lies more than 2 cm from one."""
    scan, scene = two_letters
    recon = reconstruct(scan, preset("balanced"))
    assert len(recon.points) > 0
    dist, _ = cKDTree(scene.points).query(recon.points)
    assert float(dist.max()) <= 0.02, f"a point {dist.max() * 100:.1f} cm from every object"


@pytest.mark.slow
def test_a_wide_long_capture_runs_by_default():
    """32 × 32 points over a 1 m wall, 4096 bins of 4 ps (2.5 m of depth), a 12 cm patch 1 m away: the default
    command reconstructs it on its own lattice (no grid refused for its size: the lattice holds the whole
    window) and puts surface points on the patch within two depth samples of its depth, and nowhere else."""
    scene = patch(centre=(0.2, -0.15, 1.0), size_m=0.12)
    scan = confocal_scan(scene, n=32, wall_m=1.0, bin_s=4e-12, n_bins=4096, peak=800.0)
    assert scan.images.shape == (1024, 1, 4096)
    recon = reconstruct(scan, preset("balanced"))
    assert recon.parameters["own_grid"] and recon.grid.shape[:2] == (32, 32)
    assert recon.grid.extent_m[2] >= 2.0
    pitch = 1.0 / 31
    on = _on(recon.points, scene.points, pitch / 2)
    assert len(on) >= 4 and len(on) == len(recon.points)
    assert abs(np.median(on[:, 2]) - 1.0) <= 2 * float(recon.grid.voxel_size[2])
