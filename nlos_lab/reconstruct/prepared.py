"""A scan's measurements made ready for the kernel once, for backprojecting several grids.

:class:`PreparedScan` holds the acquired positions of a scan corrected (background, flat field, power:
``Scan.corrected_image``), with the calibration-spot pixels dropped, pixels grouped and time bins summed
as in :mod:`measurements`, laid out and zero padded as the selected kernel reads them (:func:`selection.kernel_layout`:
time-major for the gather kernel, pixel-major rows with wide padding for the window kernel), in float32.
It is built one position at a time, so building it needs the stack itself (≈ the raw data's size,
4 bytes per pixel group and bin) plus one position's working copies, whatever the number of positions.

The adaptive refinement backprojects the same measurements onto several grids (one per level), and the
streaming pipeline onto the coarse and the fine grid: preparing them once saves the per-position
correction and grouping on every pass. The values are those :class:`Backprojector` feeds the kernel
(the same float64 group sums rounded to float32), so the heatmaps agree with it.
"""

from __future__ import annotations

import numba
import numpy as np

from nlos_lab import jit_cache
from nlos_lab.reconstruct.kernels.gather import TILE_U, TILE_V
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT, time_major_rows, time_major_stride
from nlos_lab.reconstruct.kernels.selection import kernel_layout, run_kernel
from nlos_lab.reconstruct.kernels.window import EXTRA, window_row
from nlos_lab.reconstruct.measurements import check_factor, check_image, check_jitter, pixel_groups

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()


@numba.njit(nogil=True, cache=True)
def group_into(image, members, starts, counts, time_factor, out, t_step, g_step, offset):
    """Sum ``image`` (P, T) over each group's member pixels and over ``time_factor`` bins, into ``out`` at
    ``offset + (output bin + PAD_FRONT)·t_step + group·g_step`` (time-major: t_step = row stride, g_step = 1;
    window layout: t_step = 1, g_step = row length), in float64 rounded to float32.

    Same additions in the same order as ``PixelGroups.apply`` then ``downsample_time`` (members first, in
    float64, then the bins of an output bin), so the values equal what :class:`Backprojector` feeds the kernel.
    """
    n_bins = image.shape[1]
    n_out = (n_bins + time_factor - 1) // time_factor
    for g in range(starts.shape[0]):
        m0 = starts[g]
        for t in range(n_out):
            acc = 0.0
            for b in range(t * time_factor, min(n_bins, (t + 1) * time_factor)):
                s = 0.0
                for m in range(m0, m0 + counts[g]):
                    s += np.float64(image[members[m], b])
                acc += s
            out[offset + (t + PAD_FRONT) * t_step + g * g_step] = np.float32(acc)


class PreparedScan:
    """Kernel-ready measurements of ``scan``'s ``positions`` (default: every acquired position)."""

    def __init__(self, scan, *, pixel_factor: int = 1, time_factor: int = 1, positions=None):
        setup = scan.setup
        self.setup = setup
        self.time_factor = check_factor("time downsampling factor", time_factor)
        self.groups = pixel_groups(setup, scan.usable_pixels(), pixel_factor)
        if positions is None:
            positions = np.flatnonzero(np.asarray(scan.acquired, dtype=bool))
        self.positions = [int(i) for i in positions]
        self.n_bins = -(-setup.n_bins // self.time_factor)
        self.time_bin_s = setup.time_bin_s * self.time_factor
        self.time_start_s = setup.time_start_s
        n_groups = self.groups.n_groups
        self.layout = kernel_layout()
        if self.layout == "window":
            row = window_row(self.n_bins)
            size, steps = n_groups * row, (1, row, EXTRA)
        else:
            stride = time_major_stride(n_groups)
            size, steps = time_major_rows(self.n_bins) * stride, (stride, 1, 0)
        self.images = np.zeros((len(self.positions), size), dtype=np.float32)
        members = np.ascontiguousarray(np.concatenate(self.groups.members), dtype=np.int64)
        counts = np.array([len(m) for m in self.groups.members], dtype=np.int64)
        starts = np.ascontiguousarray(np.cumsum(counts) - counts)
        self.jitter_s = np.empty(len(self.positions))
        for q, i in enumerate(self.positions):
            img = check_image(i, scan.corrected_image(i), (setup.n_pixels, setup.n_bins))
            self.jitter_s[q] = check_jitter(i, scan.jitter_s[i])
            group_into(np.ascontiguousarray(img, dtype=np.float32), members, starts, counts, self.time_factor,
                       self.images[q], *steps)
        self.laser_spots = setup.laser_spots[self.positions]
        self.r1 = setup.r1()[self.positions]

    @property
    def n_measurements(self) -> int:
        """(position, pixel group) pairs: the updates per voxel."""
        return len(self.positions) * self.groups.n_groups

    @property
    def nbytes(self) -> int:
        return int(self.images.nbytes)

    def backproject(self, heat: np.ndarray, grid, alpha: float, *, tiles=None, tile_u: int = TILE_U,
                    tile_v: int = TILE_V, chunk: int | None = None, progress=None) -> None:
        """Add every prepared position to ``heat`` (float64, flat over ``grid``), ``chunk`` positions per
        kernel call (each call adds its positions' contributions in order, as :class:`Backprojector`
        does), only over ``tiles`` if given (see :func:`kernels.gather.all_tiles`)."""
        n = len(self.positions)
        step = n if chunk is None else max(1, int(chunk))
        for start in range(0, n, step):
            sl = slice(start, min(n, start + step))
            run_kernel(heat, grid, self.laser_spots[sl], self.r1[sl], self.jitter_s[sl], self.groups.wall_points,
                       self.groups.r4, self.images[sl], self.n_bins, self.time_start_s, self.time_bin_s, alpha,
                       tile_u, tile_v, layout=self.layout, tiles=tiles)
            if progress is not None:
                progress(sl.stop, n)
