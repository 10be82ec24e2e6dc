"""The live picture of a confocal raster: the reconstruction of the rows measured so far, redone as rows complete.

A confocal scan measures its N × N wall points line by line (rows along x). After each completed row the scan
thread hands the rows so far to :class:`RowReconstruction`, which reconstructs them on its own worker thread
with the method the confocal default picks (``method="auto"``: the light-cone transform on the capture's own
lattice), the points not yet measured left unacquired. One reconstruction runs at a time: a row that completes
while one runs is not started on its own, the next idle row takes it in. Measured (bench/confocal_live.py),
such a reconstruction takes less than a row's measuring time at 10 ms dwell on 32 × 32 and 64 × 64 rasters, so
the picture follows the scan. When the scan ends, the rows a busy worker skipped are reconstructed once more
(on the scan thread), so the last picture holds every measured row.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nlos_lab.geometry import Setup
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.scan import Scan


@dataclass(frozen=True)
class RowSnapshot:
    """One live reconstruction of a confocal raster: ``rows`` complete rows (``positions`` points) of
    ``n_rows``, by ``method``, which took ``update_s``."""

    positions: int
    rows: int
    n_rows: int
    method: str
    grid: object
    filtered: np.ndarray
    confidence: np.ndarray
    depth_map: np.ndarray
    update_s: float


class RowReconstruction:
    """Collects a confocal scan's accepted points and reconstructs the completed rows on a worker thread.

    ``setup``: the scan's paired Setup (one measurement per wall point); ``points``: points per row;
    ``on_snapshot(RowSnapshot)`` is called on the worker thread, ``on_error(exception)`` once if a
    reconstruction fails (no further ones are started; without ``on_error`` the failure waits in
    :attr:`error` for whoever closes it). ``params`` default: the confocal default's
    (``method="auto"``).
    """

    def __init__(self, setup: Setup, points: int, *, on_snapshot: Callable[[RowSnapshot], None],
                 on_error: Callable[[BaseException], None] | None = None, params: ReconParams | None = None,
                 thread_setup: Callable[[], None] | None = None):
        n = setup.n_positions
        if points <= 0 or n % points:
            raise ValueError(f"a confocal raster of {n} points has no rows of {points} points")
        self.setup, self.points, self.n_rows = setup, int(points), n // int(points)
        self.params = params or ReconParams()
        self.on_snapshot, self.on_error = on_snapshot, on_error
        self._thread_setup = thread_setup
        self.images = np.zeros((n, 1, setup.n_bins), dtype=np.float32)
        self.acquired = np.zeros(n, dtype=bool)
        self.jitter_s = np.zeros(n)
        self.power = np.ones(n)
        self.failure: BaseException | None = None     # the reconstruction that failed, if one did
        self.error: BaseException | None = None       # that failure when no on_error has reported it
        self.started = 0                    # reconstructions started
        self._shown_positions = 0           # points in the last reconstruction started
        self._worker: threading.Thread | None = None
        self._lock = threading.Lock()

    def complete_rows(self) -> int:
        """Rows whose every point is accepted, counted from the first (the raster's order)."""
        full = self.acquired.reshape(self.n_rows, self.points).all(axis=1)
        return int(np.argmin(full)) if not full.all() else self.n_rows

    def add(self, position: int, image: np.ndarray, jitter_s: float, power: float) -> None:
        """An accepted point (its kept window, (1, T)); starts a reconstruction when it completes a row and no
        reconstruction is running."""
        self.images[position] = np.asarray(image, dtype=np.float32).reshape(1, -1)
        self.acquired[position] = True
        self.jitter_s[position], self.power[position] = float(jitter_s), float(power)
        if (position + 1) % self.points == 0:
            self._start(wait=False)

    def _scan_so_far(self) -> Scan:
        """The scan of the points accepted so far (copies: the scan thread goes on filling the arrays)."""
        return Scan(setup=self.setup, images=self.images.copy(), acquired=self.acquired.copy(),
                    jitter_s=self.jitter_s.copy(), power=self.power.copy(), layout="paired")

    def _start(self, *, wait: bool) -> None:
        with self._lock:
            if self.failure is not None or (self._worker is not None and self._worker.is_alive()):
                return
            rows = self.complete_rows()
            if rows == 0 or int(self.acquired.sum()) == self._shown_positions:
                return
            scan = self._scan_so_far()
            self._shown_positions = int(scan.acquired.sum())
            self.started += 1
            self._worker = threading.Thread(target=self._run, args=(scan, rows), name="ui-confocal-live",
                                            daemon=True)
            self._worker.start()
        if wait:
            self._worker.join()

    def _run(self, scan: Scan, rows: int) -> None:
        from nlos_lab.reconstruct.pipeline import reconstruct

        if self._thread_setup is not None:
            self._thread_setup()
        t0 = time.perf_counter()
        try:
            rec = reconstruct(scan, self.params)
        except BaseException as err:  # noqa: BLE001 - reported once; the scan goes on without the live view
            self.failure = err
            if self.on_error is not None:
                self.on_error(err)
            else:
                self.error = err
            return
        self.on_snapshot(RowSnapshot(int(scan.acquired.sum()), rows, self.n_rows,
                                     str(rec.parameters.get("method", self.params.method)), rec.grid, rec.filtered,
                                     rec.confidence, rec.depth_map, time.perf_counter() - t0))

    def close(self, timeout_s: float = 60.0) -> None:
        """The scan has ended: wait for the running reconstruction, then reconstruct the points it did not
        hold (rows skipped while it ran), so the last picture holds every measured point."""
        worker = self._worker
        if worker is not None:
            worker.join(timeout_s)
        self._start(wait=True)
