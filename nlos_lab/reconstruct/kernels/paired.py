"""The paired backprojection kernel (numba): one (laser spot, sensor spot, transient) triple per measurement.

Scanning NLOS setups (a SPAD and a laser scanned over the wall, often confocal: both on the same spot) do
not record the streak product (every pixel for every laser position) but a list of measurements. For
measurement n with laser spot L_n and sensor spot S_n, the path through voxel centre s is

    D_n(s) = r1_n + |L_n − s| + |s − S_n| + r4_n,    r1_n = |B − L_n|,  r4_n = |S_n − C|

recorded at ``D/c + jitter_n`` (corrected time = t − jitter, as for streak scans), i.e. at the fractional
bin position ``x = (D/c + jitter_n − time_start)/time_bin − 0.5`` (0 = centre of bin 0). The voxel receives
``(r2·r3)^α · I_n(x)``, the transient linearly interpolated between bin centres and 0 outside the window —
exactly the definition of :mod:`nlos_lab.reconstruct.kernels.gather`, with the pixel index tied to the laser index.

Kernel: the per-measurement constant ``a_n = (r1_n + r4_n)/(c·dt) + (jitter_n − t0)/dt − 0.5 + 1`` is
computed in float64 and stored in float32 (after the cancellation of the large terms it is a few thousand
bins at most, so float32 keeps ~1e-4 bin); the spot coordinates are taken relative to the grid's centre so
float32 distances keep ~0.1 µm. Voxels are processed in tiles of 16 × 16 in (u, v) at one w (``prange`` over
tiles; neighbours read nearly the same bins), measurements in blocks of :data:`BLOCK` so the rows a block
reads stay in cache while the tile's voxels use them. Per voxel, the sum over a block's measurements is
the vectorised inner loop (two square roots, or one for a confocal capture where L_n = S_n, one clamp, two
gathers), accumulated in float32 (≤ BLOCK terms) and added into a float64 accumulator per voxel. That loop
lives in a serial function of its own (:func:`_block_sums`): written inside the ``prange`` body, LLVM
vectorised it about half as well. Indices into a block's rows are 32-bit and loaded without numba's
negative-index test, which lets LLVM use 32-bit-index gathers.

The images are padded exactly as the streak kernel's (:mod:`layouts`: one zero bin in front, two behind), so
clamping x into [0, T + 1] reads zeros for every path outside the window.

:class:`nlos_lab.reconstruct.paired.PairedBackprojector` accumulates a heatmap with these kernels.

On AVX-512 CPUs, for α = 1, :func:`run_paired_kernel` runs the window kernel of :mod:`paired_window`
instead (4 × 4 voxel groups as vector lanes, a 32-bin window of each transient looked up in registers)
wherever a group's paths fit its window (:func:`selected_paired_kernel`); this module's kernel serves the rest.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

from nlos_lab import jit_cache
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels import paired_window
from nlos_lab.reconstruct.kernels.gather import voxel_centre
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT, pad_images, padded_row_stride
from nlos_lab.reconstruct.kernels.selection import selected_kernel
from nlos_lab.reconstruct.kernels.window import EXTRA, window_images, window_row
from nlos_lab.reconstruct.measurements import check_bin_offsets

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

BLOCK = 256
"""Measurements per cache block of the kernel."""

PAIRED_TILE_U = 16
PAIRED_TILE_V = 16
"""Voxels per tile (u × v, one w layer), which share the rows a block of measurements reads."""

MIN_CHUNK = 2048
"""Fewest measurements per kernel call when a chunk size is asked for (the kernel vectorises over them)."""


@intrinsic
def _load(typingctx, arr, idx):
    """``arr[idx]`` for a contiguous 1-D array and an index known to be >= 0: no wrap-around test for negative
    indices, so LLVM can vectorise the loads as 32-bit-index gathers (the same helper as the streak kernels'
    :func:`gather.load_at`)."""
    if not isinstance(arr, types.Array) or arr.ndim != 1 or not isinstance(idx, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        index = args[1] if args[1].type.width == 64 else builder.sext(args[1], ir.IntType(64))
        return builder.load(builder.gep(data, [index], inbounds=True))

    return arr.dtype(arr, idx), codegen


@numba.njit(nogil=True, fastmath=FASTMATH, cache=True)
def _block_sums(px, py, pz, lx, ly, lz, ex, ey, ez, a_bins, images, stride, inv, x_max, alpha32, unit_alpha,
                zero_alpha, confocal, acc):
    """``acc[q] +=`` the float32 sum over one block of measurements for every voxel q of a tile.

    A function of its own (not inlined into the ``prange`` body) so LLVM vectorises the reduction over the
    measurements as it does for serial code: inside the parallel loop the same loop ran at half the speed.
    """
    stride32 = np.int32(stride)
    for q in range(px.shape[0]):
        sx, sy, sz = px[q], py[q], pz[q]
        s = np.float32(0.0)
        if confocal and unit_alpha:
            for n in range(lx.shape[0]):
                dx = sx - lx[n]
                dy = sy - ly[n]
                dz = sz - lz[n]
                r2 = np.float32(math.sqrt(dx * dx + dy * dy + dz * dz))
                x = min(max(a_bins[n] + (r2 + r2) * inv, np.float32(0.0)), x_max)
                k = np.int32(x)
                f = x - np.float32(k)
                base = np.int32(n) * stride32 + k
                lo = _load(images, base)
                s += (r2 * r2) * (lo + f * (_load(images, base + np.int32(1)) - lo))
        elif unit_alpha:
            for n in range(lx.shape[0]):
                dx = sx - lx[n]
                dy = sy - ly[n]
                dz = sz - lz[n]
                fx = sx - ex[n]
                fy = sy - ey[n]
                fz = sz - ez[n]
                r2 = np.float32(math.sqrt(dx * dx + dy * dy + dz * dz))
                r3 = np.float32(math.sqrt(fx * fx + fy * fy + fz * fz))
                x = min(max(a_bins[n] + (r2 + r3) * inv, np.float32(0.0)), x_max)
                k = np.int32(x)
                f = x - np.float32(k)
                base = np.int32(n) * stride32 + k
                lo = _load(images, base)
                s += (r2 * r3) * (lo + f * (_load(images, base + np.int32(1)) - lo))
        else:
            for n in range(lx.shape[0]):
                dx = sx - lx[n]
                dy = sy - ly[n]
                dz = sz - lz[n]
                fx = sx - ex[n]
                fy = sy - ey[n]
                fz = sz - ez[n]
                r2 = np.float32(math.sqrt(dx * dx + dy * dy + dz * dz))
                r3 = np.float32(math.sqrt(fx * fx + fy * fy + fz * fz))
                x = min(max(a_bins[n] + (r2 + r3) * inv, np.float32(0.0)), x_max)
                k = np.int32(x)
                f = x - np.float32(k)
                base = np.int32(n) * stride32 + k
                lo = _load(images, base)
                w = np.float32(1.0) if zero_alpha else (r2 * r3) ** alpha32
                s += w * (lo + f * (_load(images, base + np.int32(1)) - lo))
        acc[q] += np.float64(s)


@numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
def backproject_paired_tiles(heat, origin, axes, voxel_size, shape, lasers, sensors, a_bins, images, stride,
                             n_bins, inv_c_dt, alpha, confocal, tile_u, tile_v, block):
    """Add the measurements' contributions to ``heat`` (float64, flat, C order over ``shape``).

    ``origin`` is voxel (0,0,0)'s centre relative to the reference point the float32 ``lasers`` and
    ``sensors`` (M, 3) are given against; ``a_bins`` (M,) float32 as in the module docstring; ``images``
    the M padded rows of ``stride`` floats, flat (see :func:`layouts.pad_images`); ``inv_c_dt`` = 1/(c·time_bin).
    """
    nu, nv, nw = shape[0], shape[1], shape[2]
    n_meas = lasers.shape[0]
    tiles_u = (nu + tile_u - 1) // tile_u
    tiles_v = (nv + tile_v - 1) // tile_v
    n_tiles = tiles_u * tiles_v * nw
    x_max = np.float32(n_bins + PAD_FRONT)
    inv = np.float32(inv_c_dt)
    unit_alpha = alpha == 1.0
    zero_alpha = alpha == 0.0
    alpha32 = np.float32(alpha)
    lx = np.ascontiguousarray(lasers[:, 0])
    ly = np.ascontiguousarray(lasers[:, 1])
    lz = np.ascontiguousarray(lasers[:, 2])
    ex = np.ascontiguousarray(sensors[:, 0])
    ey = np.ascontiguousarray(sensors[:, 1])
    ez = np.ascontiguousarray(sensors[:, 2])
    for t in numba.prange(n_tiles):
        c = t % nw
        b0 = ((t // nw) % tiles_v) * tile_v
        a0 = (t // (nw * tiles_v)) * tile_u
        a_end = min(nu, a0 + tile_u)
        b_end = min(nv, b0 + tile_v)
        nt = (a_end - a0) * (b_end - b0)
        flats = np.empty(nt, dtype=np.int64)
        px = np.empty(nt, dtype=np.float32)
        py = np.empty(nt, dtype=np.float32)
        pz = np.empty(nt, dtype=np.float32)
        acc = np.empty(nt, dtype=np.float64)
        q = 0
        for a in range(a0, a_end):
            for b in range(b0, b_end):
                flat = (a * nv + b) * nw + c
                flats[q] = flat
                x, y, z = voxel_centre(origin, axes, voxel_size, a, b, c)
                px[q], py[q], pz[q] = np.float32(x), np.float32(y), np.float32(z)
                acc[q] = heat[flat]
                q += 1
        # a block of measurements at a time; per voxel the sum over the block's measurements is the
        # vectorised inner loop (a reduction), and the block's rows stay in cache for the tile's voxels
        for n0 in range(0, n_meas, block):
            n1 = min(n_meas, n0 + block)
            _block_sums(px, py, pz, lx[n0:n1], ly[n0:n1], lz[n0:n1], ex[n0:n1], ey[n0:n1], ez[n0:n1],
                        a_bins[n0:n1], images[n0 * stride:n1 * stride], stride, inv, x_max, alpha32, unit_alpha,
                        zero_alpha, confocal, acc)
        for q in range(nt):
            heat[flats[q]] = acc[q]


class PairedRun(NamedTuple):
    """What :func:`run_paired_kernel` ran: ``kernel`` "window" or "gather"."""

    kernel: str


def selected_paired_kernel(alpha: float, kernel: str | None = None, voxel_size=None,
                           time_bin_s: float | None = None) -> str:
    """The paired kernel that runs: the window kernel (:mod:`paired_window`) where the backprojection kernel
    selected by ``kernel`` or $NLOS_KERNEL (:func:`selection.selected_kernel`: by default "window" on CPUs with
    AVX-512F) is "window", α = 1 and (when ``voxel_size`` and ``time_bin_s`` are given) a 4 × 4 voxel group's
    paths fit its 32-bin window (:func:`paired_window.window_fits`); else the gather kernel of this module."""
    if selected_kernel(kernel) != "window" or float(alpha) != 1.0:
        return "gather"
    if voxel_size is not None and time_bin_s is not None:
        if not paired_window.window_fits(voxel_size, 1.0 / (C_M_PER_S * time_bin_s)):
            return "gather"
    return "window"


def paired_rows(images: np.ndarray, alpha: float, voxel_size, time_bin_s: float,
                kernel: str | None = None) -> np.ndarray:
    """(M, 1, T) transients → the padded rows that the paired kernel chosen for these settings reads
    (:func:`selected_paired_kernel`): :func:`window.window_images` or :func:`layouts.pad_images`."""
    if selected_paired_kernel(alpha, kernel, voxel_size, time_bin_s) == "window":
        return window_images(np.asarray(images, dtype=np.float32))
    return pad_images(images)


def run_paired_kernel(heat: np.ndarray, grid: VoxelGrid, lasers, sensors, r1, r4, jitter_s, padded_images,
                      n_bins: int, time_start_s: float, time_bin_s: float, alpha: float,
                      tile_u: int = PAIRED_TILE_U, tile_v: int = PAIRED_TILE_V, block: int | None = None,
                      kernel: str | None = None) -> PairedRun:
    """Typed front end of :func:`backproject_paired_tiles` and of the window kernel
    (:func:`selected_paired_kernel` picks, ``kernel`` as for :func:`selection.selected_kernel`); ``heat``
    (float64, flat) is updated in place.

    ``padded_images`` is (M, stride) or (M, 1·stride) float32 from :func:`layouts.pad_images`, or the rows of
    :func:`window.window_images` (what :func:`paired_rows` gives for the kernel that runs).
    """
    lasers = np.asarray(lasers, dtype=np.float64).reshape(-1, 3)
    sensors = np.asarray(sensors, dtype=np.float64).reshape(-1, 3)
    # no kernel may see an offset that float32 cannot hold exactly (or Inf/NaN): refused here, in Python
    check_bin_offsets(grid, lasers, r1, jitter_s, sensors, r4, time_start_s, time_bin_s)
    ref = grid.origin + 0.5 * (np.asarray(grid.shape) - 1) @ (grid.voxel_size[:, None] * grid.axes)
    a_bins = ((np.asarray(r1, np.float64) + np.asarray(r4, np.float64)) / (C_M_PER_S * time_bin_s)
              + (np.asarray(jitter_s, np.float64) - time_start_s) / time_bin_s - 0.5 + PAD_FRONT)
    confocal = bool(np.array_equal(lasers, sensors))
    geometry = (np.ascontiguousarray(grid.origin - ref, dtype=np.float64), np.ascontiguousarray(grid.axes),
                np.ascontiguousarray(grid.voxel_size), np.asarray(grid.shape, dtype=np.int64),
                np.ascontiguousarray(lasers - ref, dtype=np.float32),
                np.ascontiguousarray(sensors - ref, dtype=np.float32), np.ascontiguousarray(a_bins, dtype=np.float32))
    inv_c_dt = 1.0 / (C_M_PER_S * time_bin_s)
    if selected_paired_kernel(alpha, kernel, grid.voxel_size, time_bin_s) == "window":
        rows = (padded_images if np.shape(padded_images)[-1] == window_row(n_bins)
                else paired_window.window_rows(padded_images, n_bins))
        paired_window.backproject_paired_windows(
            heat, *geometry[:4], len(lasers), paired_window.spot_terms(geometry[4]),
            paired_window.spot_terms(geometry[5]), paired_window.padded_offsets(geometry[6]), rows.reshape(-1),
            int(rows.shape[1]), int(n_bins), inv_c_dt, confocal, int(paired_window.BLOCK if block is None else block),
            paired_window.group_half_span(grid.voxel_size, inv_c_dt))
        return PairedRun("window")
    if np.shape(padded_images)[-1] == window_row(n_bins):
        padded_images = pad_images(np.asarray(padded_images).reshape(-1, 1, window_row(n_bins))[
            :, :, EXTRA + PAD_FRONT:EXTRA + PAD_FRONT + n_bins])
    images = np.ascontiguousarray(padded_images, dtype=np.float32).reshape(-1)
    backproject_paired_tiles(
        heat, *geometry, images, int(padded_row_stride(n_bins)), int(n_bins),
        1.0 / (C_M_PER_S * time_bin_s), float(alpha), confocal, int(tile_u), int(tile_v),
        int(BLOCK if block is None else block))
    return PairedRun("gather")
