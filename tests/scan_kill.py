"""Killing a scan process once a SWMR reader sees enough positions in its file (what a crash or `kill -9` does)."""

import os
import signal
import time
from pathlib import Path

import h5py


def kill_when_acquired(proc, out: Path, n: int, *, timeout_s: float, stderr_path: Path) -> list[int]:
    """Follow ``out`` with a SWMR reader until it shows ``n`` acquired positions, then SIGKILL ``proc``; the
    counts the reader saw, in order. Fails with the scan's stderr if it ends before, and kills it in any case."""
    seen = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if out.exists():
                try:
                    with h5py.File(out, "r", swmr=True) as h5:
                        seen.append(int(h5["streak/acquired"][()].sum()))
                except (OSError, KeyError):
                    pass                        # the writer is creating the file
            if seen and seen[-1] >= n:
                break
            assert proc.poll() is None, stderr_path.read_text()
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    return seen
