"""Feeding a scan to a backprojector in chunks of positions: shared by the streak, paired and phasor
backprojectors (each imports it; none needs another backprojector's module for it).
"""

from __future__ import annotations

import numpy as np


def add_scan_in_chunks(bp, scan, *, chunk: int | None, progress=None, min_chunk: int = 1) -> None:
    """Add every acquired position of ``scan`` that ``bp`` (a streak or paired backprojector) lacks,
    ``chunk`` (at least ``min_chunk``) positions per kernel call, all at once without ``chunk``."""
    todo = [int(i) for i in np.flatnonzero(np.asarray(scan.acquired, dtype=bool)) if int(i) not in bp._added]
    step = len(todo) if chunk is None else max(min_chunk, int(chunk))
    done = len(bp.positions_added)
    for start in range(0, len(todo), max(step, 1)):
        idx = todo[start:start + step]
        bp.add_positions(idx, [scan.corrected_image(i) for i in idx], [scan.jitter_s[i] for i in idx])
        if progress is not None:
            progress(len(bp.positions_added) - done, len(todo))
