"""The backprojection kernel for NVIDIA GPUs (numba.cuda), optional: the CPU kernel stays the default.

Same definition and the same split of the arithmetic as :mod:`gather` (see its docstring): for a voxel s,
``x = A_i + B_j`` with ``A_i = (r1_i + r2_i + R)/(c·dt) + (jitter_i − t0)/dt − 0.5 + PAD_FRONT`` and
``B_j = (r3_j + r4_j − R)/(c·dt)``, R the smallest ``r3 + r4`` of the voxel, computed in float64 and used
in float32; the image is interpolated linearly between bin centres with zeros outside the window (the
padded pixel-major images of :func:`layouts.pad_images`, clamped into [0, T + 1]); the pixel sum of one
(voxel, laser) is a float32 partial sum added with weight ``r2^α`` into a float64 accumulator.

One GPU thread per voxel; neighbouring threads are neighbouring voxels along w, whose paths differ by a
few bins, so a warp's loads from one image row fall in a few cache lines (pixel-major rows, bins
contiguous). Per thread, the lasers of one launch (at most :data:`MAX_LASERS`) keep their ``A_i``,
``r2^α`` and partial sums in local memory; the pixels are visited once, outside the lasers.

Tested with numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``) against the slow reference on tiny cases
(``tests/test_recon_cuda.py``); GPU timings are quoted only where measured on a GPU.
"""

from __future__ import annotations

import math

import numpy as np
from numba import cuda

from nlos_lab.geometry import C_M_PER_S
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT, pad_images, padded_row_stride
from nlos_lab.reconstruct.measurements import check_bin_offsets

MAX_LASERS = 64          # lasers per launch (local arrays need a size known when compiling)
THREADS = 128


@cuda.jit
def _backproject_voxels(heat, origin, axes, voxel_size, shape, laser_spots, r1, a_offset_bins, pixels, r4,
                        images, stride, n_bins, inv_c_dt, alpha):
    q = cuda.grid(1)
    nu, nv, nw = shape[0], shape[1], shape[2]
    if q >= nu * nv * nw:
        return
    a = q // (nv * nw)
    b = (q // nw) % nv
    c = q % nw
    n_las = laser_spots.shape[0]
    n_pix = pixels.shape[0]
    sx = origin[0] + a * voxel_size[0] * axes[0, 0] + b * voxel_size[1] * axes[1, 0] + c * voxel_size[2] * axes[2, 0]
    sy = origin[1] + a * voxel_size[0] * axes[0, 1] + b * voxel_size[1] * axes[1, 1] + c * voxel_size[2] * axes[2, 1]
    sz = origin[2] + a * voxel_size[0] * axes[0, 2] + b * voxel_size[1] * axes[1, 2] + c * voxel_size[2] * axes[2, 2]
    r_min = math.inf
    for j in range(n_pix):
        dx = sx - pixels[j, 0]
        dy = sy - pixels[j, 1]
        dz = sz - pixels[j, 2]
        r_min = min(r_min, math.sqrt(dx * dx + dy * dy + dz * dz) + r4[j])
    a_bins = cuda.local.array(MAX_LASERS, dtype=np.float32)
    w_las = cuda.local.array(MAX_LASERS, dtype=np.float64)
    sums = cuda.local.array(MAX_LASERS, dtype=np.float32)
    for i in range(n_las):
        dx = sx - laser_spots[i, 0]
        dy = sy - laser_spots[i, 1]
        dz = sz - laser_spots[i, 2]
        r2 = math.sqrt(dx * dx + dy * dy + dz * dz)
        a_bins[i] = (r1[i] + r2 + r_min) * inv_c_dt + a_offset_bins[i]
        w_las[i] = r2 if alpha == 1.0 else (1.0 if alpha == 0.0 else r2 ** alpha)
        sums[i] = 0.0
    x_max = np.float32(n_bins + PAD_FRONT)
    for j in range(n_pix):
        dx = sx - pixels[j, 0]
        dy = sy - pixels[j, 1]
        dz = sz - pixels[j, 2]
        r3 = math.sqrt(dx * dx + dy * dy + dz * dz)
        b_j = np.float32((r3 + r4[j] - r_min) * inv_c_dt)
        w_j = np.float32(r3 if alpha == 1.0 else (1.0 if alpha == 0.0 else r3 ** alpha))
        row = j * stride
        for i in range(n_las):
            x = min(max(a_bins[i] + b_j, np.float32(0.0)), x_max)
            k = int(x)
            f = x - np.float32(k)
            lo = images[i, row + k]
            sums[i] += w_j * (lo + f * (images[i, row + k + 1] - lo))
    acc = heat[q]
    for i in range(n_las):
        acc += w_las[i] * np.float64(sums[i])
    heat[q] = acc


def run_cuda_kernel(heat: np.ndarray, grid, laser_spots, r1, jitter_s, pixels, r4, images, time_start_s: float,
                    time_bin_s: float, alpha: float) -> None:
    """Add ``images`` ((N, P, T) float, the grouped corrected images) to ``heat`` (float64, flat) on the GPU.

    Lasers are sent in launches of at most :data:`MAX_LASERS`, in order, so the float64 accumulation per
    voxel follows the positions' order as on the CPU.
    """
    check_bin_offsets(grid, laser_spots, r1, jitter_s, pixels, r4, time_start_s, time_bin_s)
    images = np.asarray(images, dtype=np.float32)
    n, _, t = images.shape
    jitter = np.asarray(jitter_s, dtype=np.float64)
    a_offset = (jitter - time_start_s) / time_bin_s - 0.5 + PAD_FRONT
    d_heat = cuda.to_device(np.ascontiguousarray(heat, dtype=np.float64))
    geometry = [cuda.to_device(np.ascontiguousarray(v, dtype=np.float64))
                for v in (grid.origin, grid.axes, grid.voxel_size)]
    d_shape = cuda.to_device(np.asarray(grid.shape, dtype=np.int64))
    d_pixels = cuda.to_device(np.ascontiguousarray(pixels, dtype=np.float64))
    d_r4 = cuda.to_device(np.ascontiguousarray(r4, dtype=np.float64))
    blocks = -(-grid.n_voxels // THREADS)
    for start in range(0, n, MAX_LASERS):
        sl = slice(start, min(n, start + MAX_LASERS))
        _backproject_voxels[blocks, THREADS](
            d_heat, *geometry, d_shape, cuda.to_device(np.ascontiguousarray(laser_spots[sl], dtype=np.float64)),
            cuda.to_device(np.ascontiguousarray(r1[sl], dtype=np.float64)),
            cuda.to_device(np.ascontiguousarray(a_offset[sl])), d_pixels, d_r4,
            cuda.to_device(pad_images(images[sl])), padded_row_stride(t), t, 1.0 / (C_M_PER_S * time_bin_s),
            float(alpha))
    heat[:] = d_heat.copy_to_host()
