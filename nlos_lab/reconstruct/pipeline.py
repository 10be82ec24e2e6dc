"""The whole reconstruction: coarse pass → fine grid → backprojection → filter → confidence → surfaces.

Progress is reported as :class:`ReconProgress` objects, one stage at a time (:data:`COARSE_PASS`, then
:data:`FINE_PASS`): each stage starts at ``done = 0`` and ends at ``done == total``. A pass that backprojects
laser positions counts them (``total`` = the acquired positions); a pass that counts nothing (a Fourier-domain
method, adaptive refinement) runs from 0/1 to 1/1 with its steps as messages. A progress callable that
raises stops the reconstruction there (between stages, or between chunks of positions).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nlos_lab.errors import MemoryBudgetError, ReconstructionError
from nlos_lab.reconstruct import methods
from nlos_lab.reconstruct.adaptive import refine
from nlos_lab.reconstruct.coarse import (
    capture_resolution,
    check_box_reach,
    coarse_search_extent,
    extent_voxels,
    falloff_compensation,
    fit_fine_grid,
    masked_voxels,
    object_mask,
    search_grid,
)
from nlos_lab.reconstruct.filters import confidence
from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
from nlos_lab.reconstruct.measurements import check_image
from nlos_lab.reconstruct.memory import check_fits, pass_estimate
from nlos_lab.reconstruct.methods import Method
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.reconstruct.prepared import PreparedScan
from nlos_lab.reconstruct.surfaces import Surface, extract_surface
from nlos_lab.saturation import saturation_report

COARSE_PASS = "coarse pass"
FINE_PASS = "fine pass"


@dataclass(frozen=True)
class ReconProgress:
    """How far one stage of a reconstruction is: ``done`` of ``total`` units (laser positions, or 0/1 → 1/1
    for a stage that counts none), and a one-line ``message`` for people (``str()`` gives it)."""

    stage: str
    done: int
    total: int
    message: str

    def __post_init__(self):
        if not (isinstance(self.total, int) and self.total >= 1 and isinstance(self.done, int)
                and 0 <= self.done <= self.total):
            raise ValueError(f"progress of {self.stage!r} needs 0 <= done <= total and total >= 1, "
                             f"got {self.done}/{self.total}")

    @property
    def fraction(self) -> float:
        """The share of this stage done, 0 to 1."""
        return self.done / self.total

    def __str__(self) -> str:
        return self.message


Progress = Callable[[ReconProgress], None]


class _Stage:
    """The progress of one pass, sent to ``sink``: counted positions (``count``), or steps that count
    nothing (``note``, at 0/1) closed by ``finish`` at 1/1."""

    def __init__(self, sink: Progress | None, stage: str, total: int):
        self.sink, self.stage, self.total, self.done = sink, stage, max(1, int(total)), 0

    def _send(self, message: str) -> None:
        if self.sink is not None:
            self.sink(ReconProgress(self.stage, self.done, self.total, message))

    def note(self, message: str) -> None:
        self._send(message)

    def count(self, done: int, total: int) -> None:
        self.total = max(1, int(total))
        self.done = min(max(0, int(done)), self.total)
        self._send(f"{self.stage}: backprojected {done}/{total} laser positions")

    def finish(self, what: str) -> None:
        """Close the stage at done == total, unless its last count already got there."""
        if self.done < self.total:
            self.done = self.total
            self._send(f"{self.stage}: {what} done")


@dataclass
class Volume:
    """One pass's grid and its three stages."""

    grid: VoxelGrid
    heatmap: np.ndarray
    filtered: np.ndarray
    confidence: np.ndarray
    updates: int
    backprojection_s: float


@dataclass
class Reconstruction:
    grid: VoxelGrid
    heatmap: np.ndarray
    filtered: np.ndarray
    confidence: np.ndarray
    surface: Surface
    parameters: dict
    timings: dict
    source_scan: str = ""
    coarse: Volume | None = field(default=None, repr=False)

    @property
    def depth_map(self) -> np.ndarray:
        return self.surface.depth_map

    @property
    def points(self) -> np.ndarray:
        return self.surface.points


def check_scan_data(scan) -> list[int]:
    """The acquired positions, after checking their raw images and jitter are finite."""
    acquired = np.flatnonzero(np.asarray(scan.acquired, dtype=bool))
    if len(acquired) == 0:
        raise ReconstructionError("the scan has no acquired laser position to reconstruct from")
    for i in acquired:
        check_image(int(i), scan.images[i], scan.images.shape[1:])
    return [int(i) for i in acquired]


def _volume(scan, grid: VoxelGrid, params: ReconParams, *, pixel_factor: int, time_factor: int, window: int,
            stage: _Stage, chunk: int | None = -1, kept_voxels: int = 0, method: Method | None = None) -> Volume:
    """One pass over ``grid`` by ``method`` (the coarse pass is always backprojection; docs/reconstruction.md)."""
    method = method or methods.coarse_method()
    label = stage.stage
    chunk = params.chunk_positions if chunk == -1 else chunk
    kept_voxels += method.extra_voxels(grid)
    if grid.n_voxels > params.max_voxels:
        raise MemoryBudgetError(
            f"the {label} grid {grid.shape} has {grid.n_voxels:,} voxels, more than the limit of "
            f"{params.max_voxels:,} (~{16 * grid.n_voxels / 1e9:.1f} GB); use coarser voxels or a smaller box")
    if method.counts_updates:
        check_memory(scan, grid, params, label, pixel_factor=pixel_factor, time_factor=time_factor, chunk=chunk,
                     kept_voxels=kept_voxels)
    t0 = time.perf_counter()
    heat, updates = method.volume(scan, grid, params, pixel_factor=pixel_factor, time_factor=time_factor,
                                  chunk=chunk, report=stage.count, note=stage.note)
    if tuple(np.shape(heat)) != tuple(grid.shape):
        raise ReconstructionError(f"{method.title} returned a volume of shape {np.shape(heat)}, expected {grid.shape}")
    t_bp = time.perf_counter() - t0
    stage.finish(method.title)
    filt = method.filtered(heat, grid, params)
    conf = confidence(filt, k=params.conf_k, v0=params.conf_v0, window=window)
    return Volume(grid=grid, heatmap=heat, filtered=filt, confidence=conf, updates=updates, backprojection_s=t_bp)


def check_memory(scan, grid: VoxelGrid, params: ReconParams, label: str, *, pixel_factor: int, time_factor: int,
                 chunk: int | None, adaptive: bool = False, kept_voxels: int = 0) -> None:
    """Refuse (MemoryBudgetError) a pass whose estimated peak memory exceeds the budget (memory.py)."""
    if getattr(scan, "is_paired", False):
        return      # paired captures have their own data layout; the voxel limit still applies
    n_positions = int(np.count_nonzero(np.asarray(scan.acquired, dtype=bool)))
    est = pass_estimate(grid.n_voxels, n_positions=n_positions, n_pixels=int(np.count_nonzero(scan.usable_pixels())),
                        n_bins=scan.setup.n_bins, pixel_factor=pixel_factor, time_factor=time_factor, chunk=chunk,
                        adaptive=adaptive, kept_voxels=kept_voxels)
    check_fits(est, params, label, grid.shape, float(np.max(grid.voxel_size)))


def _adaptive_volume(scan, grid: VoxelGrid, params: ReconParams, positions, coarse_voxel_m, stage: _Stage,
                     kept_voxels=0):
    """The fine pass by adaptive refinement (adaptive.py); levels no coarser than ``coarse_voxel_m`` (m)."""
    if grid.n_voxels > params.max_voxels:
        raise MemoryBudgetError(
            f"the fine pass grid {grid.shape} has {grid.n_voxels:,} voxels, more than the limit of "
            f"{params.max_voxels:,} (~{16 * grid.n_voxels / 1e9:.1f} GB); use coarser voxels or a smaller box")
    check_memory(scan, grid, params, "fine pass (adaptive)", pixel_factor=params.pixel_factor,
                 time_factor=params.time_factor, chunk=None, adaptive=True, kept_voxels=kept_voxels)
    prepared = PreparedScan(scan, pixel_factor=params.pixel_factor, time_factor=params.time_factor,
                            positions=positions)
    vol = refine(prepared, grid, params, coarse_voxel_m=coarse_voxel_m, progress=stage.note)
    stage.finish("adaptive refinement")
    return vol


def reconstruct(scan, params: ReconParams | None = None, *, box=None, grid: VoxelGrid | None = None,
                progress: Progress | None = None, source_scan: str = "") -> Reconstruction:
    """Reconstruct ``scan``.

    Without ``box``/``grid`` a coarse pass over the reachable search volume finds the object and sets the
    fine grid; ``box`` = (x0, x1, y0, y1, z0, z1) m in the world frame, or an explicit ``grid``, skips it.
    ``progress`` receives a :class:`ReconProgress` per step (see the module docstring).
    """
    params = params or ReconParams()
    t_start = time.perf_counter()
    setup = scan.setup
    positions = check_scan_data(scan)
    saturation = saturation_report(scan, positions)     # refuses mostly saturated data before any work
    requested = params.method
    method = methods.choose(requested, scan)
    params = params.with_(method=method.name)
    method.check(scan, params)          # a capture or parameter the method cannot use is refused before any work
    timings: dict = {}
    coarse_vol = None
    coarse_info: dict = {}
    coarsest_level_m = None
    if grid is None and box is not None:
        lo = np.array(box[0::2], dtype=np.float64)
        hi = np.array(box[1::2], dtype=np.float64)
        grid = VoxelGrid.from_world_box(lo, hi, params.voxel_size_m, axes=wall_frame(setup.wall_normal))
    adaptive = method.adaptive(scan, params)
    # the fine pass counts laser positions where its method backprojects them one chunk at a time
    fine = _Stage(progress, FINE_PASS, len(positions) if method.counts_updates and not adaptive else 1)
    on_own_grid = grid is None and method.own_grid
    if on_own_grid:
        grid = method.capture_grid(scan, params)        # the capture's own lattice: no search, no resampling
        fine.note(f"{method.title} on the capture's own lattice: {grid.shape} samples")
    elif grid is not None:
        grid.check_facing(setup.wall_normal)
        check_box_reach(setup, grid, scan.jitter_s[positions])
    else:
        t0 = time.perf_counter()
        # captures imported from y-tal may span a wider relay wall: the search cube covers it
        search_size_m, coarse_voxel_m = coarse_search_extent(setup, params.coarse_voxel_m)
        search = search_grid(setup, coarse_voxel_m, jitter_s=scan.jitter_s[positions], size_m=search_size_m)
        coarse = _Stage(progress, COARSE_PASS, len(positions))
        coarse.note(f"coarse pass: {search.shape} voxels of {coarse_voxel_m * 1e3:.1f} mm")
        coarse_vol = _volume(scan, search, params, pixel_factor=params.coarse_pixel_factor,
                             time_factor=params.coarse_time_factor, window=params.coarse_conf_window,
                             stage=coarse, chunk=None)
        core = object_mask(coarse_vol.confidence, params.coarse_threshold, heat=coarse_vol.heatmap,
                           min_heat=params.coarse_min_heat,
                           compensation=falloff_compensation(setup, search, params.alpha))
        pts, weights = masked_voxels(core, coarse_vol.confidence, search)
        extent = extent_voxels(core, coarse_vol.filtered, search, params.coarse_extent_v, heat=coarse_vol.heatmap,
                               min_heat=params.coarse_min_heat)
        grid, voxel_note = fit_fine_grid(
            pts, weights, search, setup.wall_normal, params.voxel_size_m, params.margin_m, params.orient,
            extent_points=extent, max_voxels=params.max_voxels,
            resolution=capture_resolution(scan, pixel_factor=params.pixel_factor, time_factor=params.time_factor))
        if voxel_note is not None:
            coarse.note(voxel_note)
        timings["coarse_s"] = time.perf_counter() - t0
        timings["coarse_backprojection_s"] = coarse_vol.backprojection_s
        timings["coarse_updates"] = coarse_vol.updates
        coarse_info = {"grid": search.to_dict(), "object_voxels": len(pts), "extent_voxels": len(extent),
                       "voxel_note": voxel_note}
        coarsest_level_m = float(np.max(search.voxel_size))
    fine.note(f"fine pass: {grid.shape} voxels of {' × '.join(f'{v * 1e3:.2f}' for v in grid.voxel_size)} mm, "
              f"{len(positions)} positions")
    if adaptive:
        vol = _adaptive_volume(scan, grid, params, positions, coarsest_level_m, fine,
                               kept_voxels=0 if coarse_vol is None else coarse_vol.grid.n_voxels)
        timings["adaptive_levels"] = [level.to_dict() for level in vol.levels]
    else:
        vol = _volume(scan, grid, params, pixel_factor=params.pixel_factor, time_factor=params.time_factor,
                      window=params.conf_window, stage=fine,
                      kept_voxels=0 if coarse_vol is None else coarse_vol.grid.n_voxels, method=method)
    t0 = time.perf_counter()
    wall_point = setup.laser_spots.mean(axis=0)
    surface = extract_surface(vol.confidence, vol.filtered, grid, wall_point, setup.wall_normal, params.threshold,
                              heatmap=vol.heatmap, **method.surface_options(setup, grid, params))
    timings["surface_s"] = time.perf_counter() - t0
    timings["backprojection_s"] = vol.backprojection_s
    timings["updates"] = int(vol.updates)
    timings["updates_per_s"] = vol.updates / vol.backprojection_s if vol.backprojection_s > 0 else None
    timings["total_s"] = time.perf_counter() - t_start
    parameters = params.to_dict()
    parameters["grid"] = grid.to_dict()
    parameters["box_m"] = None if box is None else [float(b) for b in box]
    parameters["coarse"] = coarse_info or None
    parameters["positions_used"] = len(positions)
    parameters["pixels_used"] = int(np.count_nonzero(scan.usable_pixels()))
    parameters["kernel"] = method.kernel(scan)
    parameters["saturation"] = saturation
    parameters["method_requested"] = requested
    parameters["own_grid"] = bool(on_own_grid)
    parameters.update(method.record(scan, grid, params))    # the defaults the method filled in
    parameters["adaptive_used"] = bool(adaptive)
    return Reconstruction(grid=grid, heatmap=vol.heatmap, filtered=vol.filtered, confidence=vol.confidence,
                          surface=surface, parameters=parameters, timings=timings, source_scan=source_scan,
                          coarse=coarse_vol)
