"""Where to reconstruct: the volume the time window can reach, and the box around the object.

Reach: a hidden point s can only show up in the data if some path through it,
``D(s) = r1_i + |L_i − s| + |s − w_j| + r4_j``, lands inside the time window. Over all (i, j) the
path through s spans [D_min(s), D_max(s)] with D_min = min_i(r1 + r2) + min_j(r3 + r4) and D_max the
same with max. D is 2-Lipschitz in s (r2 and r3 are each 1-Lipschitz), so a voxel whose centre has
[D_min − 2h, D_max + 2h] disjoint from the window (h = half the voxel diagonal) contains no reachable
point: that test is exact, not a heuristic. The window's own reach is extended by the camera's time
response (3 FWHM) and the measured jitter.

The search volume of the coarse pass is the paper's 40 cm cube in front of the wall (laterally centred on
the laser spots and pixels, from the wall out to 40 cm along its normal), cut down to the bounding box of
its reachable voxels; for a wider wall in use (imported captures) the cube is as wide as that
wall (:func:`coarse_search_extent`, used for every scan).

The object: voxels of the coarse confidence at or above a threshold. Their confidence-weighted principal
axes orient the fine grid: w is the principal axis closest to the wall normal (flipped to face away from
the wall), u the remaining axis of largest spread, v = w × u. The fine grid covers the object's voxels
(each grown by half a coarse voxel) plus a margin.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy import ndimage

from nlos_lab import jit_cache
from nlos_lab.errors import InvalidParameterError, ReconstructionError
from nlos_lab.geometry import C_M_PER_S, Setup
from nlos_lab.reconstruct.filters import normalised
from nlos_lab.reconstruct.grid import VoxelGrid, check_voxel_size, wall_frame

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

SEARCH_SIZE_M = (0.40, 0.40, 0.40)
MAX_DEPTH_FACTOR = 3.0      # the search volume reaches at most this many times its nominal depth

# fastmath lets LLVM vectorise the square roots and the min/max reductions (the inputs are finite geometry)
@numba.njit(parallel=True, nogil=True, fastmath=True, cache=True)
def _path_ranges(points, laser_spots, r1, pixels, r4, out_lo, out_hi):
    for q in numba.prange(points.shape[0]):
        sx, sy, sz = points[q, 0], points[q, 1], points[q, 2]
        lo_l, hi_l = math.inf, -math.inf
        for i in range(laser_spots.shape[0]):
            d = r1[i] + math.sqrt((sx - laser_spots[i, 0]) ** 2 + (sy - laser_spots[i, 1]) ** 2
                                  + (sz - laser_spots[i, 2]) ** 2)
            lo_l = min(lo_l, d)
            hi_l = max(hi_l, d)
        lo_p, hi_p = math.inf, -math.inf
        for j in range(pixels.shape[0]):
            d = r4[j] + math.sqrt((sx - pixels[j, 0]) ** 2 + (sy - pixels[j, 1]) ** 2 + (sz - pixels[j, 2]) ** 2)
            lo_p = min(lo_p, d)
            hi_p = max(hi_p, d)
        out_lo[q] = lo_l + lo_p
        out_hi[q] = hi_l + hi_p


def path_ranges(setup: Setup, points: np.ndarray, pixels=None) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest total path (m) through each point (M, 3) over every (laser, pixel) pair."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    pix = setup.wall_pixels if pixels is None else np.asarray(pixels, dtype=np.float64)
    r4 = np.linalg.norm(pix - setup.camera_origin, axis=1)
    lo = np.empty(len(pts))
    hi = np.empty(len(pts))
    _path_ranges(pts, np.ascontiguousarray(setup.laser_spots), setup.r1(), np.ascontiguousarray(pix), r4, lo, hi)
    return lo, hi


def window_path_range(setup: Setup, jitter_s=None) -> tuple[float, float]:
    """Path lengths (m) that can land in the window, allowing for the time response and the jitter."""
    jit = np.zeros(1) if jitter_s is None else np.asarray(jitter_s, dtype=np.float64)
    jit = jit[np.isfinite(jit)] if np.any(np.isfinite(jit)) else np.zeros(1)
    spread_s = 3.0 * setup.fwhm_s
    t_lo = setup.time_start_s - float(jit.max()) - spread_s
    t_hi = setup.window.time_end_s - float(jit.min()) + spread_s
    return t_lo * C_M_PER_S, t_hi * C_M_PER_S


def reachable_mask(setup: Setup, grid: VoxelGrid, jitter_s=None) -> np.ndarray:
    """(nu, nv, nw) bool: voxels that may contain a point whose paths reach the window (exact test).

    Decided first on blocks of 2 × 2 × 2 voxels: a voxel centre is within h (half a voxel diagonal) of its
    block's centre, so its path range lies within 2h of the block centre's (2-Lipschitz). A block whose
    centre's range, widened or narrowed by 2h, settles the test for every voxel settles it; only the voxels
    of the other blocks (near the reach's boundary) are tested one by one. Same answer as testing every
    voxel, for about an eighth of the path ranges.
    """
    w_lo, w_hi = window_path_range(setup, jitter_s)
    h = grid.half_diagonal_m
    slack = 2.0 * h
    shape = np.asarray(grid.shape)
    if np.any(shape < 4):
        lo, hi = path_ranges(setup, grid.centres().reshape(-1, 3))
        return ((hi + slack >= w_lo) & (lo - slack <= w_hi)).reshape(grid.shape)
    vs = np.asarray(grid.voxel_size, dtype=np.float64)
    nb = -(-shape // 2)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), axis=-1).reshape(-1, 3)
    centres = grid.origin + ((2 * idx + 0.5) * vs) @ np.asarray(grid.axes, dtype=np.float64)
    lo_b, hi_b = path_ranges(setup, centres)
    surely_in = (hi_b - 2 * h + slack >= w_lo) & (lo_b + 2 * h - slack <= w_hi)
    surely_out = (hi_b + 2 * h + slack < w_lo) | (lo_b - 2 * h - slack > w_hi)
    block_of = lambda m: np.repeat(np.repeat(np.repeat(m.reshape(nb), 2, 0), 2, 1), 2, 2)[  # noqa: E731
        :shape[0], :shape[1], :shape[2]]
    mask = block_of(surely_in)
    todo = np.argwhere(~block_of(surely_in | surely_out))
    if len(todo):
        lo, hi = path_ranges(setup, grid.voxel_to_world(todo).reshape(-1, 3))
        mask[tuple(todo.T)] = (hi + slack >= w_lo) & (lo - slack <= w_hi)
    return mask


def wall_centre(setup: Setup) -> np.ndarray:
    """The centre of the wall area in use: the middle of the laser spots' and pixels' bounding box."""
    pts = np.concatenate([setup.laser_spots, setup.wall_pixels])
    return (pts.min(axis=0) + pts.max(axis=0)) / 2


def reach_depth_m(setup: Setup, jitter_s=None) -> float:
    """An upper bound (m) on the distance from the wall of any point the time window can record.

    A point at distance z from the wall has r2 ≥ z and r3 ≥ z, so every path through it is at least
    min r1 + min r4 + 2z long; beyond (longest recordable path − min r1 − min r4) / 2 nothing is reachable.
    """
    _, w_hi = window_path_range(setup, jitter_s)
    r4 = np.linalg.norm(setup.wall_pixels - setup.camera_origin, axis=1)
    return max(0.0, (w_hi - float(setup.r1().min()) - float(r4.min())) / 2.0)


def capture_search_size_m(setup: Setup, minimum_m: float = 0.40) -> tuple[float, float, float]:
    """Size (m) of the coarse pass's search cube for a capture: the paper's 40 cm, or the wall area in use.

    Imported captures (y-tal, paired scanners) often use relay walls of a metre or more; the search volume
    then spans the wall area in use laterally and as far from the wall. For the lab's own bench (laser
    spots and pixels within 36 cm) it is the paper's 40 cm cube, unchanged.
    """
    pts = np.concatenate([setup.laser_spots, setup.wall_pixels])
    extent = float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    size = max(float(minimum_m), extent)
    return (size, size, size)


def coarse_search_extent(setup: Setup, coarse_voxel_m: float) -> tuple[tuple[float, float, float], float]:
    """The coarse pass's search cube (m) and voxel size (m) for ``setup``.

    The cube is :func:`capture_search_size_m`; its voxels are ``coarse_voxel_m`` or wider, so the cube keeps
    at most the paper's 40 cm / 8 mm = 50 voxels a side (unchanged for the lab's own bench).
    """
    size = capture_search_size_m(setup)
    return size, max(float(coarse_voxel_m), size[0] / 50.0)


def search_grid(setup: Setup, voxel_size: float, *, size_m=SEARCH_SIZE_M, jitter_s=None) -> VoxelGrid:
    """The coarse grid: the search cube in front of the wall, cut to the bounding box of reachable voxels.

    The cube reaches at least as deep as the time window can record (:func:`reach_depth_m`, at most
    :data:`MAX_DEPTH_FACTOR` times its size): an object the window records beyond the cube's nominal depth
    is still searched, so the fine grid can contain all of it.
    """
    axes = wall_frame(setup.wall_normal)
    centre = wall_centre(setup) @ axes.T
    size = np.array(size_m, dtype=np.float64)
    size[2] = max(size[2], min(reach_depth_m(setup, jitter_s), MAX_DEPTH_FACTOR * size[2]))
    lo = np.array([centre[0] - size[0] / 2, centre[1] - size[1] / 2, centre[2]])
    hi = np.array([centre[0] + size[0] / 2, centre[1] + size[1] / 2, centre[2] + size[2]])
    cube = VoxelGrid.from_extent(axes, lo, hi, voxel_size)
    mask = reachable_mask(setup, cube, jitter_s)
    if not mask.any():
        w_lo, w_hi = window_path_range(setup, jitter_s)
        raise ReconstructionError(
            f"the time window (paths {w_lo:.3f}–{w_hi:.3f} m) reaches no point of the "
            f"{size[0]:.2f} × {size[1]:.2f} × {size[2]:.2f} m search volume in front of the wall")
    idx = np.argwhere(mask)
    first, last = idx.min(axis=0), idx.max(axis=0)
    return VoxelGrid(origin=cube.voxel_to_world(first), axes=axes, voxel_size=cube.voxel_size,
                     shape=tuple(int(n) for n in last - first + 1))


def check_box_reach(setup: Setup, grid: VoxelGrid, jitter_s=None, sample_m: float = 0.01) -> None:
    """Raise unless some point of ``grid``'s box can be reached by a path inside the time window."""
    extent = grid.extent_m
    n = np.maximum(1, np.ceil(extent / sample_m)).astype(int)
    probe = VoxelGrid.from_extent(grid.axes, grid.origin @ grid.axes.T - grid.voxel_size / 2,
                                  grid.origin @ grid.axes.T - grid.voxel_size / 2 + extent, extent / n)
    if reachable_mask(setup, probe, jitter_s).any():
        return
    lo, hi = path_ranges(setup, probe.centres().reshape(-1, 3))
    w_lo, w_hi = window_path_range(setup, jitter_s)
    raise InvalidParameterError(
        f"the box is outside the time window's reach: its paths span {lo.min():.3f}–{hi.max():.3f} m, the "
        f"window records {w_lo:.3f}–{w_hi:.3f} m")


def object_voxels(conf: np.ndarray, grid: VoxelGrid, threshold: float, heat: np.ndarray | None = None,
                  min_heat: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World positions (K, 3) and confidences (K,) of the object's voxels.

    The object is the voxels at or above ``threshold``, grouped into connected parts (26-neighbourhood,
    bridging one-voxel gaps); with ``heat`` given, parts whose peak heatmap value is below ``min_heat``
    times the global maximum are dropped. Those are the backprojection's ghost shells, which appear when
    few laser positions are scanned: their second derivative is strong but the ellipsoids of only some
    positions meet there, so their heat stays well below a real surface's.
    """
    return masked_voxels(object_mask(conf, threshold, heat, min_heat), conf, grid)


def masked_voxels(mask: np.ndarray, conf: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """World positions (K, 3) and confidences (K,) of the voxels of ``mask``."""
    idx = np.argwhere(mask)
    return grid.voxel_to_world(idx).reshape(-1, 3), conf[tuple(idx.T)]


def object_mask(conf: np.ndarray, threshold: float, heat: np.ndarray | None = None,
                min_heat: float = 0.0) -> np.ndarray:
    """(nu, nv, nw) bool: the object's voxels of :func:`object_voxels`."""
    mask = conf >= threshold
    if heat is not None and min_heat > 0 and mask.any():
        labels, n = ndimage.label(ndimage.binary_dilation(mask, structure=np.ones((3, 3, 3))),
                                  structure=np.ones((3, 3, 3)))
        labels = labels * mask
        peak = ndimage.maximum(heat, labels, index=np.arange(1, n + 1))
        top = float(np.max(heat))
        keep = np.flatnonzero(np.asarray(peak) >= min_heat * top) + 1 if top > 0 else np.zeros(0, int)
        mask = np.isin(labels, keep)
    return mask


def extent_voxels(core: np.ndarray, filtered: np.ndarray, grid: VoxelGrid, grow_v: float,
                  heat: np.ndarray | None = None, min_heat: float = 0.0) -> np.ndarray:
    """World positions (K, 3) of the voxels the fine grid must contain: the object's voxels (``core``, bool)
    and every voxel connected to them (26-neighbourhood) whose normalised filtered value V reaches ``grow_v``
    and, with ``heat`` given, whose heat reaches ``min_heat`` times the maximum.

    The confidence keeps a surface only where V ≥ V0 of the *global* maximum, so the dimmer parts of an
    extended object (the far end of a tilted board) fail it at the coarse voxels although the fine pass
    recovers them; their V still stands above the background, they are connected to the confident part,
    and their heat stays near the object's (measured on the tilted boards of tests/test_recon_grid_extent.py:
    V 0.18–0.3, heat 0.56–0.71 of the maximum). The heat condition is the ghost test of
    :func:`object_voxels`: the arcs beside a compact patch have V above ``grow_v`` too but far less heat, and
    growing into them only enlarged the grid and let their ghosts in. ``grow_v`` ≤ 0: the core alone.
    """
    mask = np.asarray(core, dtype=bool)
    if grow_v > 0 and mask.any():
        low = normalised(filtered) >= grow_v
        if heat is not None and min_heat > 0:
            low &= np.asarray(heat) >= min_heat * float(np.max(heat))
        labels, _ = ndimage.label(low | mask, structure=np.ones((3, 3, 3)))
        keep = np.unique(labels[mask])
        mask = np.isin(labels, keep[keep > 0])
    return grid.voxel_to_world(np.argwhere(mask)).reshape(-1, 3)


def principal_axes(points: np.ndarray, weights: np.ndarray, wall_normal) -> np.ndarray:
    """Rows u, v, w from the weighted principal axes (see the module docstring); wall frame if degenerate."""
    n = np.asarray(wall_normal, dtype=np.float64)
    if len(points) < 4 or not np.all(np.isfinite(weights)) or weights.sum() <= 0:
        return wall_frame(n)
    w = weights / weights.sum()
    mean = w @ points
    d = points - mean
    cov = (d * w[:, None]).T @ d
    evals, evecs = np.linalg.eigh(cov)
    if not np.all(np.isfinite(evecs)) or evals[-1] <= 0:
        return wall_frame(n)
    vecs = evecs.T                                    # rows, ascending variance
    k_w = int(np.argmax(np.abs(vecs @ n)))
    ax_w = vecs[k_w] * np.sign(vecs[k_w] @ n)
    rest = [k for k in (2, 1, 0) if k != k_w]         # largest remaining variance first
    ax_u = vecs[rest[0]]
    ax_v = np.cross(ax_w, ax_u)
    return np.stack([ax_u, ax_v, ax_w])


def fine_grid(points: np.ndarray, weights: np.ndarray, coarse: VoxelGrid, wall_normal, voxel_size,
              margin_m: float, orient: str = "pca", extent_points: np.ndarray | None = None) -> VoxelGrid:
    """The fine grid around the object's coarse voxels (oriented by ``orient``: "pca" or "wall").

    ``points``/``weights`` orient it; along every axis its extent covers ``points`` and ``extent_points``
    (:func:`extent_voxels`), each grown by half a coarse voxel's diagonal plus ``margin_m``."""
    if orient not in ("pca", "wall"):
        raise InvalidParameterError(f"unknown grid orientation {orient!r}; choose 'pca' or 'wall'")
    if len(points) == 0:
        raise ReconstructionError("the coarse pass found no object above the confidence threshold; "
                                  "give the volume with --box")
    size = check_voxel_size(voxel_size)
    axes = principal_axes(points, weights, wall_normal) if orient == "pca" else wall_frame(wall_normal)
    cover = points if extent_points is None or len(extent_points) == 0 else np.concatenate([points, extent_points])
    coords = cover @ axes.T
    grow = coarse.half_diagonal_m + float(margin_m)
    return VoxelGrid.from_extent(axes, coords.min(axis=0) - grow, coords.max(axis=0) + grow, size)
