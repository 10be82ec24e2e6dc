"""Memory estimates and the refusal of reconstructions that would not fit (nlos_lab.reconstruct.memory).

The estimate must bound what a reconstruction really allocates (measured with ``tracemalloc``, which
sees numpy's allocations), stay within a small factor of it, and the full-grid fine pass must stream
positions: its peak must not grow with the number of positions (beyond the scan's own data, which exists
before the reconstruction starts and is not counted).
"""

import tracemalloc

import numpy as np
import pytest

from nlos_lab.errors import MemoryBudgetError
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.memory import KERNEL_SCRATCH_BYTES, available_bytes, pass_estimate, prepared_bytes
from nlos_lab.reconstruct.testing.synthetic import point_scan

BOX = (-0.06, 0.06, -0.06, 0.06, 0.2, 0.3)
POINTS = np.array([[0.0, 0.0, 0.25], [0.02, 0.01, 0.24]])


def scan_of(n_positions, n_pixels=64, n_bins=512):
    setup = default_setup(n_positions=n_positions, n_pixels=n_pixels, n_bins=n_bins)
    setup, _ = fit_time_window(setup, POINTS, margin_bins=40)
    return point_scan(setup, POINTS)


def traced_peak(fn) -> int:
    fn()                                    # numba compilation and caches outside the measurement
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
@pytest.mark.parametrize("adaptive", [False, True])
def test_estimate_bounds_the_measured_peak_within_a_factor_two(adaptive):
    """Estimate (without the fixed allowance for numba's own allocations, which tracemalloc cannot see)
    ≥ the traced peak of a 2 mm box reconstruction, and ≤ twice it."""
    scan = scan_of(8)
    params = preset("balanced").with_(voxel_size_m=0.002, pixel_factor=1, adaptive=adaptive)
    out = {}

    def run():
        out["r"] = reconstruct(scan, params, box=BOX)

    peak = traced_peak(run)
    grid = out["r"].grid
    est = pass_estimate(grid.n_voxels, n_positions=8, n_pixels=64, n_bins=512, pixel_factor=1, time_factor=1,
                        chunk=params.chunk_positions, adaptive=adaptive)
    predicted = est.peak_bytes - KERNEL_SCRATCH_BYTES
    assert grid.n_voxels > 100_000, "the voxels must dominate the peak for the test to mean something"
    assert peak <= predicted <= 2 * peak


@pytest.mark.slow
def test_full_grid_peak_does_not_grow_with_positions():
    """32 positions instead of 8 (4 per kernel call): 24 more positions of data (6 MB as float32) must
    add less than a quarter of that to the peak — the prepared images of only one chunk exist at a time."""
    params = preset("balanced").with_(voxel_size_m=0.004, pixel_factor=1, chunk_positions=4)
    small, large = scan_of(8, n_bins=1024), scan_of(32, n_bins=1024)
    peaks = [traced_peak(lambda s=s: reconstruct(s, params, box=BOX)) for s in (small, large)]
    extra_data = 24 * 64 * 1024 * 4
    assert peaks[1] - peaks[0] < 0.25 * extra_data
    # while preparing everything at once (the adaptive refinement does) would hold them all
    assert prepared_bytes(32, 64, 1024) - prepared_bytes(8, 64, 1024) >= extra_data


@pytest.mark.slow
def test_refuses_what_does_not_fit_the_configured_budget():
    scan = scan_of(8)
    params = preset("balanced").with_(voxel_size_m=0.001, memory_budget_bytes=100_000_000)
    with pytest.raises(MemoryBudgetError) as err:
        reconstruct(scan, params, box=BOX)
    msg = str(err.value)
    assert "fine pass" in msg and "configured memory budget" in msg
    assert "coarser voxels" in msg and "--voxel-size" in msg and "smaller box" in msg
    # the suggested voxel size fits
    suggested = float(msg.split("--voxel-size ")[1].split()[0])
    assert suggested > 0.001
    rec = reconstruct(scan, params.with_(voxel_size_m=suggested), box=BOX)
    assert rec.heatmap.size > 0


def test_refuses_before_allocating_the_grid():
    """A grid far beyond the budget is refused at once, not after a failed allocation."""
    scan = scan_of(4)
    params = preset("balanced").with_(voxel_size_m=0.0004, memory_budget_bytes=10_000_000,
                                      max_voxels=10**9)
    tracemalloc.start()
    try:
        with pytest.raises(MemoryBudgetError):
            reconstruct(scan, params, box=BOX)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000


def test_default_budget_is_the_available_memory():
    avail = available_bytes()
    assert avail is None or avail > 0
    with open("/proc/meminfo") as f:
        text = f.read()
    if "MemAvailable:" in text:
        kb = int(text.split("MemAvailable:")[1].split()[0])
        assert avail == pytest.approx(kb * 1024, rel=0.5)


def test_invalid_budget_is_refused():
    from nlos_lab.errors import InvalidParameterError

    with pytest.raises(InvalidParameterError, match="memory_budget_bytes"):
        preset("balanced").with_(memory_budget_bytes=0)
