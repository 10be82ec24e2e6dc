"""The backprojection kernel before the tiled and window kernels (pixel-major images, 8 × 8 tiles, numba indexing).

Kept only as the baseline of ``bench/backprojection.py``, which times it in the same run as the current
kernel (``nlos_lab.reconstruct.kernels.gather``). Not used by the package.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from nlos_lab.geometry import C_M_PER_S
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT, padded_row_stride


@numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
def backproject_tiles(heat, origin, axes, voxel_size, shape, laser_spots, r1, a_offset_bins, pixels, r4,
                      images, stride, n_bins, inv_c_dt, alpha, tile_u, tile_v):
    """Add the contributions of the given lasers to ``heat`` (float64, flat, C order over ``shape``).

    ``a_offset_bins[i]`` = (jitter_i − time_start)/time_bin − 0.5 + PAD_FRONT, per laser.
    ``images`` (N, P·stride) float32 padded (see :func:`pad_images`); ``inv_c_dt`` = 1/(c·time_bin).
    """
    nu, nv, nw = shape[0], shape[1], shape[2]
    n_las = laser_spots.shape[0]
    n_pix = pixels.shape[0]
    tiles_u = (nu + tile_u - 1) // tile_u
    tiles_v = (nv + tile_v - 1) // tile_v
    n_tiles = tiles_u * tiles_v * nw
    x_max = np.float32(n_bins + PAD_FRONT)         # clamp target: a zero bin, and the bin after it is zero
    unit_alpha = alpha == 1.0
    zero_alpha = alpha == 0.0
    for t in numba.prange(n_tiles):
        # a tile is a tile_u × tile_v block of voxels in one w layer: neighbours at the same depth have
        # nearly the same paths, so the tile reads only a few bins of each image row
        c = t % nw
        b0 = ((t // nw) % tiles_v) * tile_v
        a0 = (t // (nw * tiles_v)) * tile_u
        a_end = min(nu, a0 + tile_u)
        b_end = min(nv, b0 + tile_v)
        nt = (a_end - a0) * (b_end - b0)
        flats = np.empty(nt, dtype=np.int64)
        q = 0
        for a in range(a0, a_end):
            for b in range(b0, b_end):
                flats[q] = (a * nv + b) * nw + c
                q += 1
        a_bins = np.empty((nt, n_las), dtype=np.float32)
        w_las = np.empty((nt, n_las), dtype=np.float64)
        b_bins = np.empty((nt, n_pix), dtype=np.float32)
        w_pix = np.empty((nt, n_pix), dtype=np.float32)
        path_pix = np.empty(n_pix, dtype=np.float64)
        acc = np.empty(nt, dtype=np.float64)
        for q in range(nt):
            flat = flats[q]
            a = flat // (nv * nw)
            b = (flat // nw) % nv
            sx = origin[0] + a * voxel_size[0] * axes[0, 0] + b * voxel_size[1] * axes[1, 0] \
                + c * voxel_size[2] * axes[2, 0]
            sy = origin[1] + a * voxel_size[0] * axes[0, 1] + b * voxel_size[1] * axes[1, 1] \
                + c * voxel_size[2] * axes[2, 1]
            sz = origin[2] + a * voxel_size[0] * axes[0, 2] + b * voxel_size[1] * axes[1, 2] \
                + c * voxel_size[2] * axes[2, 2]
            r_min = math.inf
            for j in range(n_pix):
                dx = sx - pixels[j, 0]
                dy = sy - pixels[j, 1]
                dz = sz - pixels[j, 2]
                r3 = math.sqrt(dx * dx + dy * dy + dz * dz)
                path = r3 + r4[j]
                path_pix[j] = path
                if path < r_min:
                    r_min = path
                if unit_alpha:
                    w_pix[q, j] = r3
                elif zero_alpha:
                    w_pix[q, j] = 1.0
                else:
                    w_pix[q, j] = r3 ** alpha
            for j in range(n_pix):
                b_bins[q, j] = (path_pix[j] - r_min) * inv_c_dt
            for i in range(n_las):
                dx = sx - laser_spots[i, 0]
                dy = sy - laser_spots[i, 1]
                dz = sz - laser_spots[i, 2]
                r2 = math.sqrt(dx * dx + dy * dy + dz * dz)
                a_bins[q, i] = (r1[i] + r2 + r_min) * inv_c_dt + a_offset_bins[i]
                if unit_alpha:
                    w_las[q, i] = r2
                elif zero_alpha:
                    w_las[q, i] = 1.0
                else:
                    w_las[q, i] = r2 ** alpha
            acc[q] = heat[flat]
        for i in range(n_las):
            img = images[i]
            for q in range(nt):
                a_i = a_bins[q, i]
                bq = b_bins[q]
                wq = w_pix[q]
                s = np.float32(0.0)
                for j in range(n_pix):
                    x = min(max(a_i + bq[j], np.float32(0.0)), x_max)
                    k = np.int32(x)
                    f = x - np.float32(k)
                    base = j * stride + k
                    lo = img[base]
                    s += wq[j] * (lo + f * (img[base + 1] - lo))
                acc[q] += w_las[q, i] * np.float64(s)
        for q in range(nt):
            heat[flats[q]] = acc[q]


def run_baseline(heat: np.ndarray, grid, laser_spots, r1, jitter_s, pixels, r4, padded_images, n_bins: int,
                 time_start_s: float, time_bin_s: float, alpha: float, tile_u: int = 8,
                 tile_v: int = 8) -> None:
    """Typed front end of :func:`backproject_tiles`; ``heat`` (float64, flat) is updated in place."""
    jitter = np.asarray(jitter_s, dtype=np.float64)
    a_offset = (jitter - time_start_s) / time_bin_s - 0.5 + PAD_FRONT
    backproject_tiles(
        heat, np.ascontiguousarray(grid.origin, dtype=np.float64), np.ascontiguousarray(grid.axes),
        np.ascontiguousarray(grid.voxel_size), np.asarray(grid.shape, dtype=np.int64),
        np.ascontiguousarray(laser_spots, dtype=np.float64), np.ascontiguousarray(r1, dtype=np.float64),
        np.ascontiguousarray(a_offset), np.ascontiguousarray(pixels, dtype=np.float64),
        np.ascontiguousarray(r4, dtype=np.float64), padded_images,
        int(padded_row_stride(n_bins)), int(n_bins), 1.0 / (C_M_PER_S * time_bin_s), float(alpha),
        int(tile_u), int(tile_v))
