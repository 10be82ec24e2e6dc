"""Backprojection of paired captures: one (laser spot, sensor spot, transient) triple per measurement.

Scanning NLOS setups (a SPAD and a laser scanned over the wall, often confocal: both on the same spot) do
not record the streak product (every pixel for every laser position) but a list of measurements.
:class:`PairedBackprojector` accumulates their heatmap with the paired kernels of
:mod:`nlos_lab.reconstruct.kernels.paired` (which states the path, the fractional bin and the weight);
the forward model of such captures is :func:`nlos_lab.forward.render_paired`, the coarse pass's search cube
for them :func:`nlos_lab.reconstruct.coarse.capture_search_size_m`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import Setup
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.kernels.paired import MIN_CHUNK, paired_rows, run_paired_kernel
from nlos_lab.reconstruct.measurements import check_batch, check_factor, check_image, check_jitter, downsample_time


class PairedBackprojector:
    """Accumulates the heatmap of ``grid`` from the measurements of a paired ``setup``.

    A paired setup has one sensor spot per laser spot: measurement i is (``setup.laser_spots[i]``,
    ``setup.wall_pixels[i]``), its corrected transient a (1, T) image. The interface is that of
    :class:`nlos_lab.reconstruct.backprojection.Backprojector`. Pixel downsampling does not apply (each
    measurement has its own pair of spots; ``backproject_scan`` ignores ``pixel_factor`` for paired scans);
    time downsampling sums bins as for streak scans.
    """

    def __init__(self, setup: Setup, grid: VoxelGrid, *, time_factor: int = 1, alpha: float = 1.0):
        if not np.isfinite(alpha) or alpha < 0:
            raise InvalidParameterError(f"alpha must be a finite number >= 0, got {alpha}")
        if setup.n_pixels != setup.n_positions:
            raise InvalidParameterError(
                f"a paired capture needs one sensor spot per laser spot, got {setup.n_positions} laser spots "
                f"and {setup.n_pixels} sensor spots")
        self.setup = setup
        self.grid = grid
        self.alpha = float(alpha)
        self.time_factor = check_factor("time downsampling factor", time_factor)
        self.n_bins = -(-setup.n_bins // self.time_factor)
        self.time_bin_s = setup.time_bin_s * self.time_factor
        self.time_start_s = setup.time_start_s
        self.r1 = setup.r1()
        self.r4 = setup.r4()
        self._heat = np.zeros(grid.n_voxels, dtype=np.float64)
        self.positions_added: list[int] = []
        self._added: set[int] = set()
        self.updates = 0

    n_measurements_per_position = 1

    @property
    def heatmap(self) -> np.ndarray:
        """The float64 heatmap (nu, nv, nw) so far (a view; do not modify)."""
        return self._heat.reshape(self.grid.shape)

    def _prepare(self, idx: list[int], images, jitter_s) -> tuple[np.ndarray, np.ndarray]:
        """Check measurements ``idx`` and their transients (whole arrays at once) → (M, 1, T') float32, jitter."""
        for i in idx:
            if not 0 <= i < self.setup.n_positions:
                raise InvalidParameterError(f"measurement {i} is outside 0..{self.setup.n_positions - 1}")
            if i in self._added:
                raise InvalidParameterError(f"measurement {i} was already added to this reconstruction")
        shape = (1, self.setup.n_bins)
        if any(np.shape(img) != shape for img in images):
            q = next(q for q, img in enumerate(images) if np.shape(img) != shape)
            check_image(idx[q], images[q], shape)                     # raises, naming the measurement
        stack = np.asarray(images, dtype=np.float32).reshape(len(idx), 1, self.setup.n_bins)
        if not np.all(np.isfinite(stack)):
            q = int(np.argwhere(~np.all(np.isfinite(stack), axis=(1, 2)))[0, 0])
            check_image(idx[q], np.asarray(images[q]), shape)         # raises NonFiniteDataError with the bin
        jitter = np.asarray(jitter_s, dtype=np.float64)
        for q in np.flatnonzero(~np.isfinite(jitter)):
            check_jitter(idx[int(q)], jitter[q])                      # raises
        if self.time_factor > 1:
            stack = downsample_time(stack.reshape(len(idx), -1).astype(np.float64),
                                    self.time_factor).reshape(len(idx), 1, -1)
        return np.ascontiguousarray(stack, dtype=np.float32), jitter

    def add_position(self, i: int, image, jitter_s: float) -> None:
        """Backproject measurement ``i``: its corrected (1, T) transient and its jitter (s)."""
        self.add_positions([i], [image], [jitter_s])

    def add_positions(self, positions: Sequence[int], images, jitter_s, *, chunk: int | None = None,
                      progress: Callable[[int, int], None] | None = None) -> None:
        """Backproject several measurements per kernel call (all at once, or ``chunk`` ≥ MIN_CHUNK)."""
        positions, jitter_s = check_batch(positions, images, jitter_s, "measurement")
        if len(positions) == 0:
            return
        step = len(positions) if chunk is None else max(MIN_CHUNK, int(chunk))
        for start in range(0, len(positions), step):
            idx = positions[start:start + step]
            stack, jitter = self._prepare(idx, images[start:start + step], jitter_s[start:start + step])
            run_paired_kernel(self._heat, self.grid, self.setup.laser_spots[idx], self.setup.wall_pixels[idx],
                              self.r1[idx], self.r4[idx], jitter,
                              paired_rows(stack, self.alpha, self.grid.voxel_size, self.time_bin_s), self.n_bins,
                              self.time_start_s,
                              self.time_bin_s, self.alpha)
            self.positions_added.extend(idx)
            self._added.update(idx)
            self.updates += self.grid.n_voxels * len(idx)
            if progress is not None:
                progress(len(self.positions_added), len(positions))

    def add_scan(self, scan, *, chunk: int | None = None, progress=None) -> None:
        """Backproject every acquired measurement of the paired ``scan`` not added yet."""
        from nlos_lab.reconstruct.scan_chunks import add_scan_in_chunks

        add_scan_in_chunks(self, scan, chunk=chunk, progress=progress, min_chunk=MIN_CHUNK)
