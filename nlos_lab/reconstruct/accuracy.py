"""Accuracy of a reconstruction against a known surface (simulated scans carry their ground truth).

* Chamfer distance: the mean of (mean distance from each reconstructed point to the nearest true
  surface sample) and (mean distance from each true sample to the nearest reconstructed point), m.
* Outlier fraction: the share of reconstructed points farther than ``outlier_m`` from the true surface.
* Dominant depth of a planar target: the most frequent depth (the peak of a Gaussian kernel density with
  ``bandwidth_m``) of the reconstructed points whose (x, y) lies on the target's footprint. Backprojection
  ghosts of extended surfaces spread over other depths; the mode is the target's own depth, which a mean
  or median pulled by the ghosts is not.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def chamfer_distance(points: np.ndarray, truth: np.ndarray) -> float:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0 or len(gt) == 0:
        return float("inf")
    d_pg, _ = cKDTree(gt).query(pts)
    d_gp, _ = cKDTree(pts).query(gt)
    return 0.5 * (float(d_pg.mean()) + float(d_gp.mean()))


def outlier_fraction(points: np.ndarray, truth: np.ndarray, outlier_m: float = 0.01) -> float:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return float("nan")
    d, _ = cKDTree(np.asarray(truth, dtype=np.float64)).query(pts)
    return float(np.mean(d > outlier_m))


def on_footprint(points: np.ndarray, footprint_xy: np.ndarray, radius_m: float = 0.002) -> np.ndarray:
    """(K,) bool: reconstructed points whose (x, y) is within ``radius_m`` of a footprint sample."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    d, _ = cKDTree(np.asarray(footprint_xy, dtype=np.float64)[:, :2]).query(pts[:, :2])
    return d <= radius_m


def dominant_depth(depths: np.ndarray, bandwidth_m: float = 0.002, step_m: float = 1e-4) -> float:
    """The mode of a Gaussian kernel density of ``depths`` (m); NaN for no depths."""
    z = np.asarray(depths, dtype=np.float64).reshape(-1)
    z = z[np.isfinite(z)]
    if len(z) == 0:
        return float("nan")
    grid = np.arange(z.min() - 3 * bandwidth_m, z.max() + 3 * bandwidth_m + step_m, step_m)
    density = np.zeros_like(grid)
    for chunk in np.array_split(z, max(1, len(z) // 512)):
        density += np.exp(-0.5 * ((grid[:, None] - chunk[None, :]) / bandwidth_m) ** 2).sum(axis=1)
    return float(grid[int(np.argmax(density))])


def front_depth_under(points: np.ndarray, truth: np.ndarray, radius_m: float = 0.003) -> np.ndarray:
    """For each point, the depth (z) of the true surface the wall sees there: the smallest z of the true
    samples within ``radius_m`` in (x, y); NaN where there is none."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    tree = cKDTree(gt[:, :2])
    out = np.full(len(pts), np.nan)
    for q, near in enumerate(tree.query_ball_point(pts[:, :2], radius_m)):
        if near:
            out[q] = gt[near, 2].min()
    return out
