"""The slow, obvious backprojection: the oracle the numba kernel is tested against.

Plain loops over voxels and laser positions, numpy over pixels, float64 throughout, written straight
from the definition (see :mod:`nlos_lab.reconstruct.kernels.gather`): the path through the voxel centre, its
fractional bin relative to bin centres (jitter added to the arrival time), the image linearly
interpolated with ``np.interp`` on the bin centres with zero one bin outside the window, weighted by
``(r2·r3)^α``. Only for small problems.
"""

from __future__ import annotations

import numpy as np

from nlos_lab.geometry import C_M_PER_S


def reference_backprojection(grid, laser_spots, laser_origin, pixels, camera_origin, images, jitter_s,
                             time_start_s: float, time_bin_s: float, alpha: float = 1.0) -> np.ndarray:
    """Heatmap (nu, nv, nw) float64 of ``images`` (N, P, T) over ``grid``; nothing hoisted, nothing clever."""
    images = np.asarray(images, dtype=np.float64)
    n_las, n_pix, n_bins = images.shape
    laser_spots = np.asarray(laser_spots, dtype=np.float64).reshape(n_las, 3)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(n_pix, 3)
    jitter = np.asarray(jitter_s, dtype=np.float64).reshape(n_las)
    # sample positions in units of bins: centre of bin k is at k; zero samples at -1 and T
    sample_at = np.arange(-1, n_bins + 1, dtype=np.float64)
    heat = np.zeros(grid.shape, dtype=np.float64)
    for a in range(grid.shape[0]):
        for b in range(grid.shape[1]):
            for c in range(grid.shape[2]):
                s = grid.voxel_to_world([a, b, c])
                total = 0.0
                for i in range(n_las):
                    r1 = np.linalg.norm(laser_spots[i] - laser_origin)
                    r2 = np.linalg.norm(laser_spots[i] - s)
                    r3 = np.linalg.norm(pixels - s, axis=1)
                    r4 = np.linalg.norm(pixels - camera_origin, axis=1)
                    path = r1 + r2 + r3 + r4
                    arrival = path / C_M_PER_S + jitter[i]
                    x = (arrival - time_start_s) / time_bin_s - 0.5
                    for j in range(n_pix):
                        padded = np.concatenate([[0.0], images[i, j], [0.0]])
                        value = np.interp(x[j], sample_at, padded, left=0.0, right=0.0)
                        total += (r2 * r3[j]) ** alpha * value
                heat[a, b, c] = total
    return heat
