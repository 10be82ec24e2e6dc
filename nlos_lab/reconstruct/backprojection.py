"""Backprojection of streak images onto a voxel grid, batch or one laser position at a time.

:class:`Backprojector` holds the geometry, the pixel grouping and a float64 heatmap. Adding the
positions one by one (:meth:`Backprojector.add_position`, what the live view does as each position is
acquired) gives the same heatmap as adding them all at once (:meth:`Backprojector.add_positions`):
each position's contribution to a voxel is computed by the same code and added to the same float64
accumulator in the order the positions arrive.

Images passed in are *corrected* images (background, flat field and power applied, e.g.
``Scan.corrected_image(i)``), (P, T) on the scan's full pixel line; the calibration-spot pixels are
dropped and the downsampling applied here. Jitter is applied as a sub-bin time shift inside the kernel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import Setup
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels.selection import kernel_layout, layout_images, run_kernel, selected_kernel
from nlos_lab.reconstruct.measurements import (
    check_batch,
    check_factor,
    check_image,
    check_jitter,
    downsample_time,
    pixel_groups,
)
from nlos_lab.reconstruct.scan_chunks import add_scan_in_chunks


class Backprojector:
    """Accumulates the heatmap of ``grid`` from laser positions of ``setup``.

    Args:
        setup: the bench geometry and time window of the scan.
        grid: the voxel grid.
        usable_pixels: (P,) bool, False for pixels to ignore (the calibration spot); default all.
        pixel_factor, time_factor: downsampling of the input (see :mod:`measurements`).
        alpha: exponent of the distance weight (r2·r3)^α.
    """

    def __init__(self, setup: Setup, grid: VoxelGrid, *, usable_pixels=None, pixel_factor: int = 1,
                 time_factor: int = 1, alpha: float = 1.0):
        if not np.isfinite(alpha) or alpha < 0:
            raise InvalidParameterError(f"alpha must be a finite number >= 0, got {alpha}")
        selected_kernel()      # refuses a bad NLOS_KERNEL now, not at the first position
        self.setup = setup
        self.grid = grid
        self.alpha = float(alpha)
        self.time_factor = check_factor("time downsampling factor", time_factor)
        self.groups = pixel_groups(setup, usable_pixels, pixel_factor)
        self.n_bins = -(-setup.n_bins // self.time_factor)
        self.time_bin_s = setup.time_bin_s * self.time_factor
        self.time_start_s = setup.time_start_s
        self.r1 = setup.r1()
        self._heat = np.zeros(grid.n_voxels, dtype=np.float64)
        self.positions_added: list[int] = []
        self._added: set[int] = set()
        self.updates = 0

    @property
    def n_measurements_per_position(self) -> int:
        return self.groups.n_groups

    @property
    def heatmap(self) -> np.ndarray:
        """The float64 heatmap (nu, nv, nw) so far (a view; do not modify)."""
        return self._heat.reshape(self.grid.shape)

    def _prepare(self, i: int, image, jitter_s) -> tuple[np.ndarray, float]:
        if not 0 <= i < self.setup.n_positions:
            raise InvalidParameterError(f"laser position {i} is outside 0..{self.setup.n_positions - 1}")
        if i in self._added:
            raise InvalidParameterError(f"laser position {i} was already added to this reconstruction")
        img = check_image(i, image, (self.setup.n_pixels, self.setup.n_bins))
        jitter = check_jitter(i, jitter_s)
        grouped = downsample_time(self.groups.apply(img), self.time_factor)
        return grouped, jitter

    def add_position(self, i: int, image, jitter_s: float) -> None:
        """Backproject laser position ``i``: its corrected (P, T) image and its jitter (s)."""
        self.add_positions([i], [image], [jitter_s])

    def add_positions(self, positions: Sequence[int], images, jitter_s, *,
                      chunk: int | None = None, progress: Callable[[int, int], None] | None = None) -> None:
        """Backproject several positions in one kernel call (or ``chunk`` positions per call)."""
        positions, jitter_s = check_batch(positions, images, jitter_s, "laser position")
        if len(positions) == 0:
            return
        step = len(positions) if chunk is None else max(1, int(chunk))
        for start in range(0, len(positions), step):
            idx = positions[start:start + step]
            prepared = [self._prepare(i, images[start + q], jitter_s[start + q]) for q, i in enumerate(idx)]
            stack = np.stack([p[0] for p in prepared]).astype(np.float32)
            layout = kernel_layout()
            run_kernel(self._heat, self.grid, self.setup.laser_spots[idx], self.r1[idx],
                       [p[1] for p in prepared], self.groups.wall_points, self.groups.r4, layout_images(stack, layout),
                       self.n_bins, self.time_start_s, self.time_bin_s, self.alpha, layout=layout)
            self.positions_added.extend(idx)
            self._added.update(idx)
            self.updates += self.grid.n_voxels * len(idx) * self.groups.n_groups
            if progress is not None:
                progress(len(self.positions_added), len(positions))

    def add_scan(self, scan, *, chunk: int | None = None, progress=None) -> None:
        """Backproject every acquired position of ``scan`` not added yet."""
        add_scan_in_chunks(self, scan, chunk=chunk, progress=progress)


def backproject_scan(scan, grid: VoxelGrid, *, pixel_factor: int = 1, time_factor: int = 1,
                     alpha: float = 1.0, chunk: int | None = None, progress=None) -> Backprojector:
    """Batch backprojection of every acquired position of ``scan`` (calibration-spot pixels skipped)."""
    if getattr(scan, "is_paired", False):
        # paired captures (one laser spot and one sensor spot per measurement) have their own kernel;
        # pixel downsampling does not apply to them, time downsampling does
        from nlos_lab.reconstruct.paired import PairedBackprojector

        bp = PairedBackprojector(scan.setup, grid, time_factor=time_factor, alpha=alpha)
        bp.add_scan(scan, chunk=chunk, progress=progress)
        return bp
    bp = Backprojector(scan.setup, grid, usable_pixels=scan.usable_pixels(), pixel_factor=pixel_factor,
                       time_factor=time_factor, alpha=alpha)
    bp.add_scan(scan, chunk=chunk, progress=progress)
    return bp
