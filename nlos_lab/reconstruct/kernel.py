"""The backprojection kernel (numba), in gather form.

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

Voxels are processed in tiles (``prange`` over tiles, GIL released): a tile is an 8 × 8 block of
voxels in (u, v) at one w. Lateral neighbours at the same depth have almost the same path lengths, so a
tile touches only a few bins of each image row (a tile along w would sweep whole rows: at 3 mm voxels
the path grows by ~10 bins per voxel in depth), and inside a tile the loop runs over lasers outside and
voxels inside, so those bins stay in cache while the tile's voxels use them.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from nlos_lab.geometry import C_M_PER_S

PAD_FRONT = 1
PAD_BACK = 2
TILE_U = 8
TILE_V = 8

# No 'nnan'/'ninf': the data are checked finite before they get here, but the clamps must keep their
# IEEE meaning. Reassociation lets LLVM vectorise the pixel sum.
FASTMATH = {"nsz", "arcp", "contract", "reassoc", "afn"}


def padded_row_stride(n_bins: int) -> int:
    """Row length of the padded images (T + 3 rounded up to 16 floats for aligned rows)."""
    return ((n_bins + PAD_FRONT + PAD_BACK + 15) // 16) * 16


def pad_images(images: np.ndarray) -> np.ndarray:
    """(N, P, T) float images → (N, P·stride) float32, zero padded as the kernel needs."""
    n, p, t = images.shape
    stride = padded_row_stride(t)
    out = np.zeros((n, p, stride), dtype=np.float32)
    out[:, :, PAD_FRONT:PAD_FRONT + t] = images
    return out.reshape(n, p * stride)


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


def run_kernel(heat: np.ndarray, grid, laser_spots, r1, jitter_s, pixels, r4, padded_images, n_bins: int,
               time_start_s: float, time_bin_s: float, alpha: float, tile_u: int = TILE_U,
               tile_v: int = TILE_V) -> None:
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
