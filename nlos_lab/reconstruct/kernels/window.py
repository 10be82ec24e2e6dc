"""The window kernel: the backprojection of :mod:`gather` with in-register lookups (AVX-512 CPUs).

Same sum as the gather kernel (see :mod:`gather` for the path terms ``A_i``, ``B_j`` and the weights),
organised so that its inner loop reads no scattered memory:

* **Groups of 16 voxels** (4 × 4 in (u, v) at one w) are the vector lanes. For one laser position and one
  pixel, a group's 16 paths differ by a few bins (neighbours at the same depth), so all 16 samples lie in
  32 consecutive bins of that pixel's image row. The kernel loads those 32 bins (two vector loads) and picks
  the lanes' samples with two permutations (bins k and k + 1, :mod:`simd`), where the gather kernel gathers
  2 × 16 scattered floats. The group's offsets are rebased per laser and per pixel — ``a' = A − ⌊min A⌋``,
  ``b' = B − ⌊min B_j⌋``, exact in float32 — so that ``⌊a' + b'⌋`` *is* the lane's index in the window.
* **Wide spreads are gathered**: where a (group, laser, pixel)'s spread ``max a' + max b'_j`` exceeds
  28 bins (large voxels at fine time bins: the coarser levels of the adaptive refinement, the coarse pass)
  that step clamps and gathers its two bins from the row instead, with the same arithmetic. Which steps do
  depends only on the geometry of the group, laser and pixel.
* **Four lasers per step** where all four fit the window (a chunk's widest spread): a pixel's offsets and
  weights, the same for every laser, are loaded once for the four lookups.
* **Images pixel-major with wide zero padding** (:func:`window_images`): 32 zeros in front of each row
  and 34 or more behind, so that any window that can touch measured bins lies inside the row and no lane
  needs clamping; a pixel whose window lies wholly in the padding is skipped (its terms are zero).
  :class:`PreparedScan` and :class:`Backprojector` build their images in this layout when this kernel is the
  selected one (:func:`selection.kernel_layout`); other layouts are converted by :func:`selection.run_kernel`.
* **Loop order for cache reuse**: per tile (default 16 × 16 voxels = 16 groups), pixels in chunks of
  :data:`CHUNK_PIXELS`, then lasers, then groups: the chunk's per-pixel terms of all groups (b', weights)
  stay in cache across the lasers, and a laser's image rows are shared by the tile's neighbouring groups.
* The pixel sum of a (group, laser) accumulates in float32 (a few hundred positive terms, as in the gather
  kernel) and is added to the voxel's float64 accumulator, laser after laser, starting from the heatmap's
  value (:func:`add_in_order`). Every path computes a laser's terms with the same instructions (fused
  multiply-adds, no reassociation), so adding positions one at a time or in batches gives identical bits.

Results agree with the gather kernel and the slow reference to float32 rounding (the rebased sum
``a' + b'`` is rounded differently from ``A + B``); ``tests/test_recon_window_kernel.py`` checks both.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from nlos_lab import jit_cache
from nlos_lab.reconstruct.kernels.gather import voxel_centre
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH
from nlos_lab.reconstruct.kernels.layouts import PAD_BACK, PAD_FRONT, copy_padded_rows, time_major_stride
from nlos_lab.reconstruct.kernels.simd import (
    LANES,
    MULTI,
    SPAN_LIMIT,
    WINDOW,
    mixed_sum_unit,
    mixed_sum_weighted,
    multi_load_only,
    multi_sum_unit,
    multi_sum_weighted,
    window_load_only,
    window_sum_unit,
    window_sum_weighted,
)

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

EXTRA = WINDOW              # zeros in front of a row's PAD_FRONT bin, so that any useful window is inside the row
CHUNK_PIXELS = 64
GROUP = 4                   # a group is GROUP × GROUP voxels in (u, v)


def window_row(n_bins: int) -> int:
    """Length of a padded image row: EXTRA + PAD_FRONT + T + PAD_BACK + WINDOW zeros and bins, to 16 floats."""
    return ((EXTRA + PAD_FRONT + n_bins + PAD_BACK + WINDOW + 15) // 16) * 16


def window_images(images: np.ndarray) -> np.ndarray:
    """(N, P, T) images → (N, P·row) float32: row j holds pixel j's bin b at EXTRA + PAD_FRONT + b, zeros elsewhere."""
    n, p, t = images.shape
    row = window_row(t)
    out = np.zeros((n, p, row), dtype=np.float32)
    out[:, :, EXTRA + PAD_FRONT:EXTRA + PAD_FRONT + t] = images
    return out.reshape(n, p * row)


def windows_from_time_major(time_major: np.ndarray, n_pixels: int, n_bins: int) -> np.ndarray:
    """The :func:`window_images` layout from :func:`layouts.time_major_images`' (same values and zeros)."""
    row = window_row(n_bins)
    out = np.zeros((time_major.shape[0], n_pixels * row), dtype=np.float32)
    copy_padded_rows(np.ascontiguousarray(time_major, dtype=np.float32), int(n_pixels), int(n_bins),
                     int(time_major_stride(n_pixels)), 1, 0, out, 1, int(row), EXTRA)
    return out


def time_major_from_windows(windows: np.ndarray, n_pixels: int, n_bins: int) -> np.ndarray:
    """The :func:`layouts.time_major_images` layout from :func:`window_images`' (for the gather kernel)."""
    stride = time_major_stride(n_pixels)
    out = np.zeros((windows.shape[0], (n_bins + PAD_FRONT + PAD_BACK) * stride), dtype=np.float32)
    copy_padded_rows(np.ascontiguousarray(windows, dtype=np.float32), int(n_pixels), int(n_bins), 1,
                     int(window_row(n_bins)), EXTRA, out, int(stride), 1, 0)
    return out


@numba.njit(nogil=True, fastmath=FASTMATH, cache=True)
def fill_group(g, tile, ga, gb, nu_t, nv_t, shape, origin, axes, voxel_size, laser_spots, r1, a_offset_bins, pixels,
               r4, inv_c_dt, alpha, row, lane_q, flats, a_l, k_a, span_a, w_l, b_l, k_b, span_b, start, e_j, wp_l,
               r_l, path):
    """The terms of group ``g`` (voxels ga…ga+3, gb…gb+3 of ``tile``, cut at the tile's real extent
    ``nu_t`` × ``nv_t``) in lane layout, rebased (see the module docstring), with
    the spread of the lanes' offsets per laser (``span_a``) and per pixel (``span_b``).

    The same formulas, in the same order, as :func:`gather.tile_terms` (A, B and the weights of a voxel are
    the gather kernel's), computed with the 16 lanes innermost so that they vectorise. Padding lanes repeat
    a real voxel of the group with zero weights; ``lane_q`` is −1 for them.
    """
    nv = shape[1]
    nw = shape[2]
    n_las = laser_spots.shape[0]
    n_pix = pixels.shape[0]
    unit = alpha == 1.0
    zero = alpha == 0.0
    sx = np.empty(LANES)
    sy = np.empty(LANES)
    sz = np.empty(LANES)
    real = np.empty(LANES, dtype=np.bool_)
    c = tile[2]
    for lane in range(LANES):
        ua = ga + lane // GROUP
        vb = gb + lane % GROUP
        real[lane] = ua < nu_t and vb < nv_t
        a = tile[0] + min(ua, nu_t - 1)
        b = tile[1] + min(vb, nv_t - 1)
        lane_q[g, lane] = lane if real[lane] else -1
        flats[g, lane] = (a * nv + b) * nw + c
        sx[lane], sy[lane], sz[lane] = voxel_centre(origin, axes, voxel_size, a, b, c)
    r_min = np.full(LANES, np.inf)
    for j in range(n_pix):
        for lane in range(LANES):
            dx = sx[lane] - pixels[j, 0]
            dy = sy[lane] - pixels[j, 1]
            dz = sz[lane] - pixels[j, 2]
            r3 = math.sqrt(dx * dx + dy * dy + dz * dz)
            path[j, lane] = r3 + r4[j]
            r_min[lane] = min(r_min[lane], path[j, lane])
            if not unit:
                w = 1.0 if zero else r3 ** alpha
                wp_l[g, j, lane] = np.float32(w) if real[lane] else np.float32(0.0)
    for j in range(n_pix):
        lo = np.float32(np.inf)
        hi = np.float32(-np.inf)
        for lane in range(LANES):
            v = np.float32((path[j, lane] - r_min[lane]) * inv_c_dt)
            b_l[g, j, lane] = v
            lo = min(lo, v)
            hi = max(hi, v)
        span_b[g, j] = hi - lo
        kb = math.floor(lo)
        k_b[g, j] = kb
        for lane in range(LANES):
            b_l[g, j, lane] -= np.float32(kb)
        start[g, j] = j * row + EXTRA + kb
        e_j[g, j] = np.float32(kb / inv_c_dt - r4[j])          # r3 = b'·c·dt + e_j + R (α = 1)
    for lane in range(LANES):
        r_l[g, lane] = np.float32(r_min[lane])
    for i in range(n_las):
        lo = np.float32(np.inf)
        hi = np.float32(-np.inf)
        for lane in range(LANES):
            dx = sx[lane] - laser_spots[i, 0]
            dy = sy[lane] - laser_spots[i, 1]
            dz = sz[lane] - laser_spots[i, 2]
            r2 = math.sqrt(dx * dx + dy * dy + dz * dz)
            v = np.float32((r1[i] + r2 + r_min[lane]) * inv_c_dt + a_offset_bins[i])
            a_l[g, i, lane] = v
            lo = min(lo, v)
            hi = max(hi, v)
            w = r2 if unit else (1.0 if zero else r2 ** alpha)
            w_l[g, i, lane] = w if real[lane] else 0.0
        ka = math.floor(lo)
        k_a[g, i] = ka
        span_a[g, i] = hi - lo
        for lane in range(LANES):
            a_l[g, i, lane] -= np.float32(ka)


@numba.njit(nogil=True, cache=True)
def add_in_order(heat, flats, lane_q, w_l, sums):
    """Each voxel's float64 accumulator: the heatmap's value, then each laser's weighted pixel sum in the
    order of the lasers. The lasers are the outer loop and the 16 lanes the inner one, so every laser's
    addition is the same instruction whatever the number of lasers in the call (an inner loop over the lasers
    would be unrolled, with a remainder loop that may round differently): adding positions in batches or one
    at a time gives the same bits."""
    ng = lane_q.shape[0]
    acc = np.zeros((ng, LANES))
    for g in range(ng):
        for lane in range(LANES):
            if lane_q[g, lane] >= 0:
                acc[g, lane] = heat[flats[g, lane]]
    for i in range(w_l.shape[1]):
        for g in range(ng):
            for lane in range(LANES):
                acc[g, lane] += w_l[g, i, lane] * np.float64(sums[g, i, lane])
    for g in range(ng):
        for lane in range(LANES):
            if lane_q[g, lane] >= 0:
                heat[flats[g, lane]] = acc[g, lane]


def _make_backproject(load_only: bool):
    """The window kernel, or with ``load_only`` the benchmark's ceiling: the same loops and loads with the
    lookups and arithmetic replaced by bitwise ORs of the loaded values (a compile-time constant, so each
    is compiled without the other's branch)."""

    @numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
    def backproject_windows(heat, origin, axes, voxel_size, shape, laser_spots, r1, a_offset_bins, pixels, r4,
                            images, row, n_bins, inv_c_dt, alpha, tiles, tile_u, tile_v, chunk_pixels):
        """Add the given lasers' contributions to the voxels of ``tiles`` in ``heat`` (float64, flat, C order).

        Arguments as :func:`gather.backproject_tiles`, except ``images``: (N, P·row) float32 of
        :func:`window_images`, ``row`` = :func:`window_row`; ``chunk_pixels``: pixels per chunk.
        Returns the number of (group, laser, pixel) steps whose paths spread wider than the window (gathered).
        """
        n_las = laser_spots.shape[0]
        n_pix = pixels.shape[0]
        x_max = np.float32(n_bins + PAD_FRONT)
        unit = alpha == 1.0
        c_dt = np.float32(1.0 / inv_c_dt)
        img = images.ravel()
        img_len = images.shape[1]
        gu = (tile_u + GROUP - 1) // GROUP
        gv = (tile_v + GROUP - 1) // GROUP
        ng = gu * gv
        n_gathered = 0
        for t in numba.prange(tiles.shape[0]):
            nu_t = min(shape[0] - tiles[t, 0], tile_u)
            nv_t = min(shape[1] - tiles[t, 1], tile_v)
            lane_q = np.full((ng, LANES), -1, dtype=np.int64)
            flats = np.zeros((ng, LANES), dtype=np.int64)
            a_l = np.empty((ng, n_las, LANES), dtype=np.float32)
            w_l = np.zeros((ng, n_las, LANES), dtype=np.float64)
            b_l = np.empty((ng, n_pix, LANES), dtype=np.float32)
            wp_l = np.zeros((ng, 1 if unit else n_pix, LANES), dtype=np.float32)
            r_l = np.zeros((ng, LANES), dtype=np.float32)
            k_a = np.empty((ng, n_las), dtype=np.int64)
            span_a = np.empty((ng, n_las), dtype=np.float32)
            k_b = np.empty((ng, n_pix), dtype=np.int64)
            span_b = np.empty((ng, n_pix), dtype=np.float32)
            start = np.empty((ng, n_pix), dtype=np.int64)
            e_j = np.empty((ng, n_pix), dtype=np.float32)
            path = np.empty((n_pix, LANES))
            used = np.zeros(ng, dtype=np.bool_)
            for g in range(ng):
                ga = (g // gv) * GROUP
                gb = (g % gv) * GROUP
                if ga < nu_t and gb < nv_t:
                    used[g] = True
                    fill_group(g, tiles[t], ga, gb, nu_t, nv_t, shape, origin, axes, voxel_size, laser_spots, r1,
                               a_offset_bins, pixels, r4, inv_c_dt, alpha, row, lane_q, flats, a_l, k_a, span_a, w_l,
                               b_l, k_b, span_b, start, e_j, wp_l, r_l, path)
            sums = np.zeros((ng, n_las, LANES), dtype=np.float32)
            gathered = np.zeros(1, dtype=np.int64)
            a_flat = a_l.ravel()
            b_flat = b_l.ravel()
            w_flat = e_j.ravel() if unit else wp_l.ravel()
            r_flat = r_l.ravel()
            s_flat = sums.ravel()
            start_flat = start.ravel()
            kb_flat = k_b.ravel()
            sb_flat = span_b.ravel()
            ka_flat = k_a.ravel()
            n_chunks = (n_pix + chunk_pixels - 1) // chunk_pixels
            chunk_span = np.zeros((ng, n_chunks), dtype=np.float32)      # widest b' spread of a chunk's pixels
            for g in range(ng):
                for j in range(n_pix):
                    chunk_span[g, j // chunk_pixels] = max(chunk_span[g, j // chunk_pixels], span_b[g, j])
            for ch in range(n_chunks):
                c0 = ch * chunk_pixels
                c1 = min(n_pix, c0 + chunk_pixels)
                for i0 in range(0, n_las, MULTI):
                    i1 = min(n_las, i0 + MULTI)
                    for g in range(ng):
                        if not used[g]:
                            continue
                        off = (g * n_las + i0) * LANES
                        if i1 - i0 == MULTI and span_a[g, i0:i1].max() + chunk_span[g, ch] <= SPAN_LIMIT:
                            # MULTI lasers per step where all of them fit the window (offsets loaded once)
                            if load_only:
                                multi_load_only(img, img_len, i0, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i0,
                                                n_bins, c0, c1, s_flat, off)
                            elif unit:
                                multi_sum_unit(img, img_len, i0, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                               a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i0, n_bins,
                                               c0, c1, s_flat, off)
                            else:
                                multi_sum_weighted(img, img_len, i0, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                   a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i0,
                                                   n_bins, c0, c1, s_flat, off)
                            continue
                        for i in range(i0, i1):
                            off = (g * n_las + i) * LANES
                            fits = span_a[g, i] + chunk_span[g, ch] <= SPAN_LIMIT
                            if load_only:
                                window_load_only(img, img_len, i, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                 a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i, n_bins,
                                                 c0, c1, s_flat, off)
                            elif fits and unit:
                                window_sum_unit(img, img_len, i, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i, n_bins,
                                                c0, c1, s_flat, off)
                            elif fits:
                                window_sum_weighted(img, img_len, i, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                    a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i,
                                                    n_bins, c0, c1, s_flat, off)
                            elif unit:
                                mixed_sum_unit(img, img_len, i, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                               a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i, n_bins,
                                               c0, c1, s_flat, off, sb_flat, span_a[g, i], x_max, gathered)
                            else:
                                mixed_sum_weighted(img, img_len, i, b_flat, w_flat, start_flat, kb_flat, g * n_pix,
                                                   a_flat, off, r_flat, g * LANES, c_dt, ka_flat, g * n_las + i,
                                                   n_bins, c0, c1, s_flat, off, sb_flat, span_a[g, i], x_max,
                                                   gathered)
            n_gathered += gathered[0]
            add_in_order(heat, flats, lane_q, w_l, sums)
        return n_gathered

    return backproject_windows


backproject_windows = _make_backproject(load_only=False)
backproject_windows_load_only = _make_backproject(load_only=True)
