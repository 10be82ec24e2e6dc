"""Surfaces from the confidence volume: a depth map and a point cloud.

Along each column (a, b, :) of the grid (parallel to w, away from the wall) every local maximum of the
confidence that reaches ``threshold`` is a surface point. Its depth is refined below one voxel from the
heatmap at the maximum and its two neighbours along w: the heatmap's peak across a surface is the
camera's Gaussian time response seen through the geometry, so a Gaussian through the three samples
(a parabola through their logarithms, δ = ½(l₋ − l₊)/(l₋ − 2l₀ + l₊)) places it without the bias a
plain parabola has when the voxels are as wide as the peak (measured: ≤ 0.2 mm at 1–5 mm voxels against
up to 1.3 mm). Where the three heat values are not all positive or do not make a peak, a parabola through
the filtered values is used; δ is kept only when |δ| ≤ ½, else 0; columns' end voxels get δ = 0.
The point is the world position of the fractional voxel index (a, b, c + δ).

The depth map holds, per column, the distance from the wall plane (along its normal) of the most
confident point; NaN where the column has none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlos_lab.reconstruct.grid import VoxelGrid


@dataclass
class Surface:
    depth_map: np.ndarray         # (nu, nv) m, NaN where no point
    points: np.ndarray            # (K, 3) m, world frame
    confidence: np.ndarray        # (K,) confidence of each point's voxel
    columns: np.ndarray           # (K, 2) int, the (a, b) column of each point


def _parabolic_offset(fm: np.ndarray, f0: np.ndarray, fp: np.ndarray) -> np.ndarray:
    curvature = fm - 2.0 * f0 + fp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = 0.5 * (fm - fp) / curvature
    ok = (curvature < 0) & np.isfinite(delta) & (np.abs(delta) <= 0.5)
    return np.where(ok, delta, 0.0)


def _gaussian_offset(hm: np.ndarray, h0: np.ndarray, hp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Peak offset of a Gaussian through three positive samples (a parabola through their logarithms)."""
    ok = (hm > 0) & (h0 > 0) & (hp > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lm, l0, lp = np.log(np.where(ok, hm, 1.0)), np.log(np.where(ok, h0, 1.0)), np.log(np.where(ok, hp, 1.0))
    delta = _parabolic_offset(lm, l0, lp)
    ok &= (lm - 2 * l0 + lp) < 0
    return delta, ok


def extract_surface(conf: np.ndarray, filtered: np.ndarray, grid: VoxelGrid, wall_point, wall_normal,
                    threshold: float = 0.5, heatmap: np.ndarray | None = None) -> Surface:
    """Surface points and depth map (see the module docstring)."""
    conf = np.asarray(conf, dtype=np.float64)
    filt = np.asarray(filtered, dtype=np.float64)
    nu, nv, nw = grid.shape
    neg = np.full((nu, nv, 1), -np.inf)
    prev = np.concatenate([neg, conf[:, :, :-1]], axis=2)
    nxt = np.concatenate([conf[:, :, 1:], neg], axis=2)
    peak = (conf >= threshold) & (conf >= prev) & (conf > nxt)
    a, b, c = np.nonzero(peak)
    cm = np.clip(c - 1, 0, nw - 1)
    cp = np.clip(c + 1, 0, nw - 1)
    interior = (c > 0) & (c < nw - 1)
    delta = _parabolic_offset(filt[a, b, cm], filt[a, b, c], filt[a, b, cp])
    if heatmap is not None:
        heat = np.asarray(heatmap, dtype=np.float64)
        g_delta, g_ok = _gaussian_offset(heat[a, b, cm], heat[a, b, c], heat[a, b, cp])
        delta = np.where(g_ok, g_delta, delta)
    delta = np.where(interior, delta, 0.0)
    idx = np.stack([a, b, c + delta], axis=1).astype(np.float64)
    points = grid.voxel_to_world(idx) if len(idx) else np.zeros((0, 3))
    point_conf = conf[a, b, c]
    n = np.asarray(wall_normal, dtype=np.float64)
    depth = (points - np.asarray(wall_point, dtype=np.float64)) @ n if len(points) else np.zeros(0)
    depth_map = np.full((nu, nv), np.nan)
    best = np.full((nu, nv), -np.inf)
    for q in range(len(a)):      # per column keep the most confident point (K is small)
        if point_conf[q] > best[a[q], b[q]]:
            best[a[q], b[q]] = point_conf[q]
            depth_map[a[q], b[q]] = depth[q]
    return Surface(depth_map=depth_map, points=np.asarray(points, dtype=np.float64).reshape(-1, 3),
                   confidence=point_conf, columns=np.stack([a, b], axis=1))
