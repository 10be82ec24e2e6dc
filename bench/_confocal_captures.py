"""Simulated confocal captures with ground truth for the speed–accuracy trade-off (bench/tradeoff.py).

A confocal capture lights and looks at the same wall spot, on a regular 64 × 64 grid: the layout f-k
migration needs, and the one SPAD scanners and y-tal's confocal renders record. Two scenes:

* ``letters-confocal``: the letters I, T, I at 22, 24 and 26 cm (the paper's depth test) behind a 0.4 m grid,
  8 ps bins;
* ``board-confocal``: a 35 × 35 cm board tilted 30° about the vertical, centred 75 cm from the wall (depths
  66–84 cm), behind a 0.8 m grid, 16 ps bins — the extended tilted object whose fine grid must not cut it.

Each is rendered by the forward model (``render_paired``: third bounce, Lambertian cosines, the bin-integrated
time response), scaled to 500 counts at the brightest bin, given Poisson noise, and stored as a paired scan
file with its ground truth (so the sweep rows carry Chamfer distance and outliers).
"""

from __future__ import annotations

import numba
import numpy as np

from nlos_lab.forward import render_paired
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.scan import GroundTruth, Scan
from nlos_lab.scenes import make_scene, plane

N_SPOTS = 64
CAPTURES = {
    # name: (scene factory, wall grid side m, bin width s, bins)
    "letters-confocal": (lambda: make_scene("letters-iti"), 0.4, 8e-12, 384),
    "board-confocal": (lambda: plane(centre=(0.0, 0.0, 0.75), size_m=0.35, tilt_deg=30.0, spacing_m=4e-3),
                       0.8, 16e-12, 384),
}


def confocal_capture(name: str, *, n_spots: int = N_SPOTS, seed: int = 0) -> tuple[Scan, object]:
    """The capture ``name`` of :data:`CAPTURES` as a paired Scan with ground truth, and its scene."""
    make, side_m, bin_s, n_bins = CAPTURES[name]
    scene = make()
    xs = np.linspace(-side_m / 2, side_m / 2, n_spots)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n_spots, n_spots))], axis=-1).reshape(-1, 3)
    setup = Setup([0.1, 0.0, 0.6], [-0.1, 0.0, 0.6], spots, spots, [0.0, 0.0, 1.0], TimeWindow(0.0, bin_s, 1),
                  fwhm_s=30e-12)
    # measurement n's path through s is r1_n + |L_n − s| + |s − S_n| + r4_n (not the (N, P) product of pairs)
    pts = scene.points[::max(1, len(scene.points) // 200)]
    paths = (setup.r1()[None, :] + np.linalg.norm(setup.laser_spots[None] - pts[:, None], axis=2)
             + np.linalg.norm(setup.wall_pixels[None] - pts[:, None], axis=2) + setup.r4()[None, :])
    setup = setup.with_window(TimeWindow(float(paths.min()) / C_M_PER_S - 20 * bin_s, bin_s, n_bins))
    threads = numba.get_num_threads()
    numba.set_num_threads(1)            # thousands of one-measurement renders: the thread pool costs more
    try:
        counts = render_paired(setup, scene)
    finally:
        numba.set_num_threads(threads)
    counts *= 500.0 / counts.max()
    images = np.random.default_rng(seed).poisson(counts).astype(np.float32)
    n = setup.n_positions
    truth = GroundTruth(name, scene.points, scene.normals)
    return Scan(setup=setup, images=images, acquired=np.ones(n, bool), jitter_s=np.zeros(n), power=np.ones(n),
                layout="paired", ground_truth=truth), scene
