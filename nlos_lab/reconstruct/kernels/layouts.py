"""How the kernels lay streak images out in memory: zero padding, pixel-major and time-major rows.

Every layout pads each pixel's time axis with :data:`PAD_FRONT` zero bin in front and :data:`PAD_BACK`
behind, so that a kernel clamping the fractional bin x into [0, T + 1] reads zeros for every path outside
the window and needs no branch (see :mod:`gather`).

* **pixel-major** (:func:`pad_images`): (N, P·stride), one padded row of T + 3 bins per pixel, rows rounded
  up to 16 floats;
* **time-major** (:func:`time_major_images`): (N, (T + 3)·P'), one row of P' pixels per padded bin, what the
  gather kernel reads (consecutive pixels are the vector lanes);
* **window** (:func:`window.window_images`): pixel-major with wide padding, what the window kernels read.

:func:`copy_padded_rows` converts between them; the kernels' image indices are 32-bit
(:data:`INDEX_LIMIT`).
"""

from __future__ import annotations

import numba
import numpy as np

from nlos_lab import jit_cache

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

PAD_FRONT = 1
PAD_BACK = 2
INDEX_LIMIT = 2**31 - 1        # the kernel's image indices are int32

LAYOUTS = ("pixel-major", "time-major", "window")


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


def time_major_rows(n_bins: int) -> int:
    """Rows (time samples) of the time-major images: T plus one zero bin in front and two behind."""
    return n_bins + PAD_FRONT + PAD_BACK


def time_major_stride(n_pixels: int) -> int:
    """Row length (pixels) of the time-major images, rounded up to 16 floats for aligned rows."""
    return ((n_pixels + 15) // 16) * 16


def time_major_images(images: np.ndarray) -> np.ndarray:
    """(N, P, T) images → (N, (T + 3)·P') float32, time-major, zero padded as the kernel reads them.

    Row r of position n holds bin r − 1 of every pixel (rows 0, T + 1 and T + 2 are zeros).
    """
    n, p, t = images.shape
    stride = time_major_stride(p)
    out = np.zeros((n, time_major_rows(t), stride), dtype=np.float32)
    out[:, PAD_FRONT:PAD_FRONT + t, :p] = np.swapaxes(images, 1, 2)
    return out.reshape(n, -1)


@numba.njit(parallel=True, nogil=True, cache=True)
def copy_padded_rows(src, n_pix, n_bins, src_t, src_j, src_off, out, out_t, out_j, out_off):
    """Copy rows r = 0 … T + 2 of every pixel's padded time axis (PAD_FRONT zero, T bins, PAD_BACK zeros)
    between image layouts: sample (r, j) of position i sits at ``off + r·t + j·j_step`` in each (the
    time-major layout has t = row stride, j_step = 1; the pixel-major ones t = 1, j_step = row length)."""
    rows = n_bins + PAD_FRONT + PAD_BACK
    for i in numba.prange(src.shape[0]):
        for j in range(n_pix):
            for r in range(rows):
                out[i, out_off + r * out_t + j * out_j] = src[i, src_off + r * src_t + j * src_j]


def time_major_from_padded(padded: np.ndarray, n_pixels: int, n_bins: int) -> np.ndarray:
    """The time-major images from :func:`pad_images`' pixel-major ones (same values, same zero padding)."""
    stride = time_major_stride(n_pixels)
    rows = time_major_rows(n_bins)
    out = np.zeros((padded.shape[0], rows * stride), dtype=np.float32)
    copy_padded_rows(np.ascontiguousarray(padded, dtype=np.float32), int(n_pixels), int(n_bins), 1,
                     int(padded_row_stride(n_bins)), 0, out, int(stride), 1, 0)
    return out


def time_rows_too_large(n_bins: int, stride: int) -> bool:
    return time_major_rows(n_bins) * stride > INDEX_LIMIT
