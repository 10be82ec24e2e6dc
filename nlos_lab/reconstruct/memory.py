"""How much memory a reconstruction will take, estimated before it starts, and the refusal when it won't fit.

What a reconstruction allocates beyond the scan's own data (which is already in memory):

* per voxel of a pass's grid: the float64 heatmap, the filtered heatmap and the confidence kept in the
  result, and the float64 temporaries of the filter, the confidence (clipped and normalised copy, local
  maximum, ratio, tanh) and the surface extraction (padded copies along w): :data:`BYTES_PER_VOXEL`
  (``tracemalloc`` measures a peak of 56 B per voxel for the full grid and 60 B for the adaptive refinement
  on a 500 000-voxel box; ``tests/test_recon_memory.py`` checks the estimate bounds the measurement);
* a fixed allowance for the kernel's per-thread tile terms and numba's runtime (not seen by tracemalloc);
* the measurements made ready for the kernel (:class:`PreparedScan`: 4 bytes per position, pixel group and
  padded time bin): for the fine pass over the full grid only one chunk of ``chunk_positions`` positions
  at a time (positions are streamed), for the coarse pass (downsampled, small) and for the adaptive
  refinement (which backprojects them once per level) all positions (in the window kernel's layout, with
  its wide zero padding, about 1.1 times the time-major size);
* per position being prepared: its corrected float32 image and float64 grouped copies;
* the coarse pass's volume, which the result keeps, while the fine pass runs.

So the peak grows with the voxels and, for the full-grid fine pass, not with the number of positions.
Before each pass :func:`check_fits` compares the estimate with the budget — ``ReconParams.memory_budget_bytes``
or else the system's available memory (``MemAvailable`` of /proc/meminfo) — and raises
:class:`MemoryBudgetError` with what to change when it would not fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from nlos_lab.errors import MemoryBudgetError
from nlos_lab.io import system_memory
from nlos_lab.io.system_memory import available_bytes  # noqa: F401 - the budget's default, named here too
from nlos_lab.reconstruct.kernels.layouts import time_major_rows, time_major_stride
from nlos_lab.reconstruct.kernels.selection import kernel_layout
from nlos_lab.reconstruct.kernels.window import window_row

BYTES_PER_VOXEL = 64          # float64 stages and temporaries per voxel: 56–60 measured (module docstring)
KERNEL_SCRATCH_BYTES = 64 << 20   # per-thread tile terms, numba runtime, small arrays: a fixed allowance


@dataclass
class MemoryEstimate:
    """Estimated peak bytes of new allocations, with the parts that make it up."""

    parts: dict = field(default_factory=dict)

    @property
    def peak_bytes(self) -> int:
        return int(sum(self.parts.values()))

    def describe(self) -> str:
        return ", ".join(f"{name} {gb(v)}" for name, v in self.parts.items() if v > 0)


def gb(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:.2f} GB" if n_bytes >= 1e8 else f"{n_bytes / 1e6:.0f} MB"


def prepared_bytes(n_positions: int, n_groups: int, n_bins: int) -> int:
    """Bytes of :class:`PreparedScan` for ``n_positions`` positions of ``n_groups`` pixel groups × ``n_bins``,
    in the selected kernel's layout."""
    if kernel_layout() == "window":
        return 4 * int(n_positions) * int(n_groups) * window_row(int(n_bins))
    return 4 * int(n_positions) * time_major_rows(int(n_bins)) * time_major_stride(int(n_groups))


def position_working_bytes(n_pixels: int, n_bins: int) -> int:
    """One position being prepared: corrected float32 image, float64 grouped and time-summed copies."""
    return int(n_pixels) * int(n_bins) * (4 + 4 + 8 + 8)


def pass_estimate(n_voxels: int, *, n_positions: int, n_pixels: int, n_bins: int, pixel_factor: int,
                  time_factor: int, chunk: int | None, adaptive: bool = False, kept_voxels: int = 0) -> MemoryEstimate:
    """The peak of one pass over a grid of ``n_voxels`` (see the module docstring).

    ``chunk``: positions prepared at once (None: all); ``adaptive``: the adaptive refinement (all positions
    prepared, plus the coarser levels' grids, at most 1/7 of the fine one); ``kept_voxels``: voxels of an
    earlier pass whose volume is kept meanwhile (the coarse pass's).
    """
    n_groups = -(-int(n_pixels) // int(pixel_factor))
    t_bins = -(-int(n_bins) // int(time_factor))
    held = n_positions if (chunk is None or adaptive) else min(int(chunk), int(n_positions))
    grid_bytes = BYTES_PER_VOXEL * int(n_voxels)
    if adaptive:
        grid_bytes += grid_bytes // 7
    return MemoryEstimate(parts={
        "grid stages": grid_bytes,
        "prepared measurements": prepared_bytes(held, n_groups, t_bins),
        "position being prepared": position_working_bytes(n_pixels, n_bins),
        "coarse volume kept": 24 * int(kept_voxels),
        "kernel scratch": KERNEL_SCRATCH_BYTES,
    })


def budget_bytes(params) -> tuple[int | None, str]:
    """The budget to compare with, and where it comes from."""
    if getattr(params, "memory_budget_bytes", None) is not None:
        return int(params.memory_budget_bytes), "the configured memory budget"
    return system_memory.available_bytes(), "the memory available (MemAvailable)"


def check_fits(estimate: MemoryEstimate, params, label: str, grid_shape, voxel_size_m: float) -> None:
    """Raise :class:`MemoryBudgetError` if ``estimate`` exceeds the budget, saying what to change."""
    budget, source = budget_bytes(params)
    if budget is None or estimate.peak_bytes <= budget:
        return
    # only the grid's part scales with the voxel size (as its inverse cube)
    grid_part = estimate.parts.get("grid stages", 0)
    room = budget - (estimate.peak_bytes - grid_part)
    if grid_part > 0 and room > 0:
        coarser = voxel_size_m * (grid_part / room) ** (1 / 3) * 1.05
        voxels = f"coarser voxels (--voxel-size {coarser:.4f} or more)"
    else:
        voxels = "coarser voxels"
    raise MemoryBudgetError(
        f"the {label} over {tuple(int(n) for n in grid_shape)} voxels of {voxel_size_m * 1e3:.2f} mm would need "
        f"about {gb(estimate.peak_bytes)} ({estimate.describe()}), more than {source} of {gb(budget)}; use "
        f"{voxels}, a smaller box (--box), or more input downsampling (--downsample)")
