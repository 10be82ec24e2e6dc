"""Which backprojection kernel runs, and the typed front end that runs it.

:func:`selected_kernel` picks the kernel (the call's choice, else $NLOS_KERNEL, else the window kernel on
CPUs with AVX-512F), :func:`kernel_layout` the image layout it reads, and :func:`run_kernel` runs it.
The gather kernel lives in :mod:`nlos_lab.reconstruct.kernels.gather`, the window kernel in
:mod:`nlos_lab.reconstruct.kernels.window` (which builds on the image layouts of
:mod:`nlos_lab.reconstruct.kernels.layouts` and the gather kernel's voxel helpers); this module sits above
both, so that neither needs the other at call time and the two stay free of an import circle. It converts
images between the layouts and refuses, in Python, what no kernel may see.
"""

from __future__ import annotations

import os

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.reconstruct.kernels import window as W
from nlos_lab.reconstruct.kernels.gather import TILE_U, TILE_V, all_tiles, backproject_tiles, kernel_args
from nlos_lab.reconstruct.kernels.layouts import (
    INDEX_LIMIT,
    LAYOUTS,
    time_major_from_padded,
    time_major_images,
    time_major_stride,
    time_rows_too_large,
)
from nlos_lab.reconstruct.measurements import check_bin_offsets

KERNEL_ENV = "NLOS_KERNEL"     # "window", "gather" or unset (window where the CPU has AVX-512F)
KERNELS = ("window", "gather")


def selected_kernel(requested: str | None = None) -> str:
    """Which backprojection kernel runs: ``requested``, else $NLOS_KERNEL, else the window kernel
    (:mod:`window`) on CPUs with AVX-512F and the gather kernel (:mod:`gather`) elsewhere."""
    from nlos_lab.reconstruct.kernels.simd import avx512_available

    name = requested if requested is not None else (os.environ.get(KERNEL_ENV) or None)
    if name is None:
        return "window" if avx512_available() else "gather"
    if name not in KERNELS:
        raise InvalidParameterError(f"unknown backprojection kernel {name!r} (from "
                                    f"{'the call' if requested else KERNEL_ENV}); allowed: {', '.join(KERNELS)}")
    if name == "window" and not avx512_available():
        raise InvalidParameterError("the window kernel needs a CPU with AVX-512F, which numba does not see here; "
                                    f"use the gather kernel ({KERNEL_ENV}=gather)")
    return name


def kernel_layout(kernel: str | None = None) -> str:
    """The image layout the selected kernel reads: "window" (:func:`window.window_images`) or
    "time-major" (:func:`layouts.time_major_images`); callers that prepare images build them in it."""
    return "window" if selected_kernel(kernel) == "window" else "time-major"


def layout_images(images: np.ndarray, layout: str) -> np.ndarray:
    """(N, P, T) images → float32 in ``layout`` ("time-major" or "window")."""
    if layout == "window":
        return W.window_images(images)
    if layout == "time-major":
        return time_major_images(images)
    raise ValueError(f"unknown image layout {layout!r}; allowed: time-major, window")


def run_kernel(heat: np.ndarray, grid, laser_spots, r1, jitter_s, pixels, r4, images, n_bins: int,
               time_start_s: float, time_bin_s: float, alpha: float, tile_u: int = TILE_U,
               tile_v: int = TILE_V, *, layout: str = "pixel-major", tiles: np.ndarray | None = None,
               kernel: str | None = None) -> int:
    """Typed front end of the backprojection kernels; ``heat`` (float64, flat) is updated in place.

    ``images`` in ``layout``: "pixel-major" (:func:`layouts.pad_images`), "time-major"
    (:func:`layouts.time_major_images`) or "window" (:func:`window.window_images`); images not in the
    selected kernel's layout (:func:`kernel_layout`) are converted here, so callers that backproject
    often prepare them in it. ``tiles``: only these tiles (see :func:`gather.all_tiles`; default every tile
    of the grid). ``kernel``: see :func:`selected_kernel`. Returns the number of (voxel group, laser)
    pairs the window kernel summed without its window (0 for the gather kernel).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown image layout {layout!r}; allowed: {', '.join(LAYOUTS)}")
    n_pix = int(np.asarray(pixels).shape[0])
    stride = time_major_stride(n_pix)
    if time_rows_too_large(n_bins, stride) or n_pix * W.window_row(n_bins) > INDEX_LIMIT:
        raise ValueError(f"images of {n_pix} pixels × {n_bins} bins exceed the kernel's 32-bit indices")
    # no kernel may see an offset that float32 cannot hold exactly (or Inf/NaN): refused here, in Python
    check_bin_offsets(grid, laser_spots, r1, jitter_s, pixels, r4, time_start_s, time_bin_s)
    geometry = kernel_args(grid, laser_spots, r1, jitter_s, pixels, r4, time_start_s, time_bin_s)
    tiles = all_tiles(grid.shape, tile_u, tile_v) if tiles is None else np.ascontiguousarray(tiles, np.int64)
    inv_c_dt = 1.0 / (C_M_PER_S * time_bin_s)
    if layout == "pixel-major":
        images, layout = time_major_from_padded(images, n_pix, n_bins), "time-major"
    if selected_kernel(kernel) == "window":
        rows = images if layout == "window" else W.windows_from_time_major(images, n_pix, n_bins)
        return int(W.backproject_windows(heat, *geometry, rows, int(W.window_row(n_bins)), int(n_bins), inv_c_dt,
                                         float(alpha), tiles, int(tile_u), int(tile_v), int(W.CHUNK_PIXELS)))
    if layout == "window":
        images = W.time_major_from_windows(images, n_pix, n_bins)
    backproject_tiles(heat, *geometry, images, int(stride), int(n_bins), inv_c_dt, float(alpha), tiles,
                      int(tile_u), int(tile_v))
    return 0
