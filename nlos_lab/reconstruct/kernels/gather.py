"""The backprojection kernel (numba), in gather form.

The image layouts it reads are in :mod:`layouts`; which kernel runs, and its typed front end, in
:mod:`selection`.

For every voxel centre s, every laser position i and every (grouped) pixel j, the photon path
through s is ``D = r1_i + |L_i − s| + |s − w_j| + r4_j``. It is recorded at time ``D/c + jitter_i``
(the scan's jitter: corrected time = t − jitter), i.e. at the fractional bin position

    x = (D/c + jitter_i − time_start) / time_bin − 0.5        (0 = centre of bin 0)

The voxel receives ``(r2·r3)^α · I_ij(x)``, where ``I_ij(x)`` is the image linearly interpolated
between bin centres and 0 outside the window (bins −1 and T are zero; nothing wraps).

The work is split so that the inner loop (over pixels) does no square roots and no powers:

    x = A_i + B_j,
    A_i = (r1_i + r2_i + R)/(c·dt) + (jitter_i − t0)/dt − 0.5 + 1,
    B_j = (r3_j + r4_j − R)/(c·dt)

with ``R`` the smallest ``r3 + r4`` of the voxel (so B_j ≥ 0 is small and float32 keeps ~1e-5 bin
accuracy even for a camera 100 m away), and the weight ``(r2·r3)^α = r2^α · r3^α`` is split the same way:

    heat[s] += Σ_i r2_i^α · Σ_j r3_j^α · I_ij(A_i + B_j)

A_i, r2^α (per voxel and laser) and B_j, r3^α (per voxel and pixel) are computed once per voxel in
float64 and stored in float32. The images are padded with one zero bin in front and two behind (the
``+ 1`` in A_i) so that clamping x into [0, T + 1] reads zeros for every path outside the window:
the inner loop has no branch. The pixel sum of one (voxel, laser) is accumulated in float32 — at most
a few hundred positive terms — and added into a float64 accumulator per voxel, so 40 000 measurements
lose nothing (see docs/reconstruction.md).

Voxels are processed in tiles (``prange`` over tiles, GIL released): a tile is a 16 × 16 block of
voxels in (u, v) at one w. Lateral neighbours at the same depth have almost the same path lengths, so a
tile touches only a few bins of each image row (a tile along w would sweep whole rows: at 3 mm voxels
the path grows by ~10 bins per voxel in depth), and inside a tile the loop runs over lasers outside and
voxels inside, so those bins stay in cache while the tile's voxels use them.

Memory layout: the inner loop is a gather (two loads per update, bins k and k + 1 of pixel j), so its
speed is set by how many cache lines the gathered lanes touch. The kernel reads the images **time-major**
(:func:`layouts.time_major_images`: ``(N, T + 3, P')``, pixels contiguous): the vector lanes are consecutive
pixels, whose paths differ by about a bin, so their loads often share cache lines, and bin k + 1 is one
row further. Indices are 32-bit and read through :func:`load_at` (no negative-index wrap-around test, so
LLVM emits 32-bit-index ``vgatherdps`` instead of 64-bit-index gathers with a fix-up per lane). The
arithmetic is the same, in the same order, as the earlier pixel-major kernel (bench/_kernel_pixel_major.py): results are
bit-identical to it. ``bench/backprojection.py`` measures the kernel against a gather-only kernel with
the same loads and no arithmetic (the practical ceiling).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

from nlos_lab import jit_cache
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

TILE_U = 16
TILE_V = 16


@intrinsic
def load_at(typingctx, arr, idx):
    """``arr[idx]`` of a contiguous 1-D array, without numba's negative-index wrap-around (idx >= 0)."""
    if not isinstance(arr, types.Array) or arr.ndim != 1 or not isinstance(idx, types.Integer):
        return None
    sig = arr.dtype(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        index = args[1]
        if index.type.width < 64:
            index = builder.sext(index, ir.IntType(64))
        return builder.load(builder.gep(ary.data, [index], inbounds=True))

    return sig, codegen


@numba.njit(nogil=True, inline="always", cache=True)
def voxel_centre(origin, axes, voxel_size, a, b, c):
    """The centre of voxel (a, b, c): ``origin`` (voxel (0, 0, 0)'s centre) + a·du·u + b·dv·v + c·dw·w, with
    the unit axes u, v, w the rows of ``axes`` (inlined, so the caller's fastmath flags apply)."""
    x = origin[0] + a * voxel_size[0] * axes[0, 0] + b * voxel_size[1] * axes[1, 0] + c * voxel_size[2] * axes[2, 0]
    y = origin[1] + a * voxel_size[0] * axes[0, 1] + b * voxel_size[1] * axes[1, 1] + c * voxel_size[2] * axes[2, 1]
    z = origin[2] + a * voxel_size[0] * axes[0, 2] + b * voxel_size[1] * axes[1, 2] + c * voxel_size[2] * axes[2, 2]
    return x, y, z


@numba.njit(nogil=True, fastmath=FASTMATH, cache=True)
def tile_terms(tile, shape, origin, axes, voxel_size, laser_spots, r1, a_offset_bins, pixels, r4, inv_c_dt, alpha,
               tile_u, tile_v):
    """The voxels of the tile that starts at voxel ``tile`` = (a0, b0, c) and their per-laser and per-pixel
    terms (see the module docstring): voxels a0 ≤ a < a0 + tile_u, b0 ≤ b < b0 + tile_v (cut at the grid's
    edge) in layer c.

    Returns (flat indices (nt,), A (nt, N) f4, r2^α (nt, N) f8, B (nt, P) f4, r3^α (nt, P) f4).
    """
    nu, nv, nw = shape[0], shape[1], shape[2]
    n_las = laser_spots.shape[0]
    n_pix = pixels.shape[0]
    a0, b0, c = tile[0], tile[1], tile[2]
    a_end = min(nu, a0 + tile_u)
    b_end = min(nv, b0 + tile_v)
    nt = (a_end - a0) * (b_end - b0)
    unit_alpha = alpha == 1.0
    zero_alpha = alpha == 0.0
    flats = np.empty(nt, dtype=np.int64)
    a_bins = np.empty((nt, n_las), dtype=np.float32)
    w_las = np.empty((nt, n_las), dtype=np.float64)
    b_bins = np.empty((nt, n_pix), dtype=np.float32)
    w_pix = np.empty((nt, n_pix), dtype=np.float32)
    path_pix = np.empty(n_pix, dtype=np.float64)
    r3_pix = np.empty(n_pix, dtype=np.float64)
    q = 0
    for a in range(a0, a_end):
        for b in range(b0, b_end):
            flats[q] = (a * nv + b) * nw + c
            sx, sy, sz = voxel_centre(origin, axes, voxel_size, a, b, c)
            # simple loops (no branch, no reduction mixed with stores) so that LLVM vectorises the square roots
            for j in range(n_pix):
                dx = sx - pixels[j, 0]
                dy = sy - pixels[j, 1]
                dz = sz - pixels[j, 2]
                r3 = math.sqrt(dx * dx + dy * dy + dz * dz)
                r3_pix[j] = r3
                path_pix[j] = r3 + r4[j]
            r_min = path_pix.min()
            for j in range(n_pix):
                b_bins[q, j] = (path_pix[j] - r_min) * inv_c_dt
            if unit_alpha:
                for j in range(n_pix):
                    w_pix[q, j] = r3_pix[j]
            elif zero_alpha:
                for j in range(n_pix):
                    w_pix[q, j] = 1.0
            else:
                for j in range(n_pix):
                    w_pix[q, j] = r3_pix[j] ** alpha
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
            q += 1
    return flats, a_bins, w_las, b_bins, w_pix


def all_tiles(shape, tile_u: int = TILE_U, tile_v: int = TILE_V) -> np.ndarray:
    """(M, 3) int64: the first voxel (a0, b0, c) of every tile of a grid of ``shape``, layer fastest."""
    a0, b0, c = np.meshgrid(np.arange(0, shape[0], tile_u), np.arange(0, shape[1], tile_v), np.arange(shape[2]),
                            indexing="ij")
    return np.ascontiguousarray(np.stack([a0.ravel(), b0.ravel(), c.ravel()], axis=1), dtype=np.int64)


@numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
def backproject_tiles(heat, origin, axes, voxel_size, shape, laser_spots, r1, a_offset_bins, pixels, r4,
                      images, stride, n_bins, inv_c_dt, alpha, tiles, tile_u, tile_v):
    """Add the contributions of the given lasers to the voxels of ``tiles`` ((M, 3) first voxels, see
    :func:`all_tiles`; tiles must not overlap) in ``heat`` (float64, flat, C order over ``shape``).

    ``a_offset_bins[i]`` = (jitter_i − time_start)/time_bin − 0.5 + PAD_FRONT, per laser.
    ``images`` (N, (T + 3)·stride) float32 time-major (see :func:`layouts.time_major_images`), ``stride`` its
    row length in pixels; ``inv_c_dt`` = 1/(c·time_bin).
    """
    n_las = laser_spots.shape[0]
    n_pix = pixels.shape[0]
    x_max = np.float32(n_bins + PAD_FRONT)         # clamp target: a zero bin, and the bin after it is zero
    row = np.int32(stride)
    for t in numba.prange(tiles.shape[0]):
        flats, a_bins, w_las, b_bins, w_pix = tile_terms(tiles[t], shape, origin, axes, voxel_size, laser_spots, r1,
                                                         a_offset_bins, pixels, r4, inv_c_dt, alpha, tile_u, tile_v)
        nt = flats.shape[0]
        acc = np.empty(nt, dtype=np.float64)
        for q in range(nt):
            acc[q] = heat[flats[q]]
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
                    base = np.int32(k * row + np.int32(j))
                    lo = load_at(img, base)
                    s += wq[j] * (lo + f * (load_at(img, np.int32(base + row)) - lo))
                acc[q] += w_las[q, i] * np.float64(s)
        for q in range(nt):
            heat[flats[q]] = acc[q]


def kernel_args(grid, laser_spots, r1, jitter_s, pixels, r4, time_start_s: float, time_bin_s: float) -> tuple:
    """The geometry arguments of the kernels, typed and contiguous."""
    jitter = np.asarray(jitter_s, dtype=np.float64)
    a_offset = (jitter - time_start_s) / time_bin_s - 0.5 + PAD_FRONT
    return (np.ascontiguousarray(grid.origin, dtype=np.float64), np.ascontiguousarray(grid.axes, dtype=np.float64),
            np.ascontiguousarray(grid.voxel_size, dtype=np.float64), np.asarray(grid.shape, dtype=np.int64),
            np.ascontiguousarray(laser_spots, dtype=np.float64), np.ascontiguousarray(r1, dtype=np.float64),
            np.ascontiguousarray(a_offset), np.ascontiguousarray(pixels, dtype=np.float64),
            np.ascontiguousarray(r4, dtype=np.float64))
