"""The whole reconstruction: coarse pass → fine grid → backprojection → filter → confidence → surfaces."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nlos_lab.errors import MemoryBudgetError, ReconstructionError
from nlos_lab.reconstruct.backprojection import backproject_scan
from nlos_lab.reconstruct.coarse import check_box_reach, fine_grid, object_voxels, search_grid
from nlos_lab.reconstruct.filters import apply_filter, confidence
from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
from nlos_lab.reconstruct.measurements import check_image
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.reconstruct.surfaces import Surface, extract_surface

Progress = Callable[[str], None]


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
            progress: Progress | None, label: str) -> Volume:
    if grid.n_voxels > params.max_voxels:
        raise MemoryBudgetError(
            f"the {label} grid {grid.shape} has {grid.n_voxels:,} voxels, more than the limit of "
            f"{params.max_voxels:,} (~{16 * grid.n_voxels / 1e9:.1f} GB); use coarser voxels or a smaller box")

    def report(done, total):
        if progress is not None:
            progress(f"{label}: backprojected {done}/{total} laser positions")

    t0 = time.perf_counter()
    bp = backproject_scan(scan, grid, pixel_factor=pixel_factor, time_factor=time_factor, alpha=params.alpha,
                          chunk=params.chunk_positions, progress=report)
    t_bp = time.perf_counter() - t0
    heat = bp.heatmap
    filt = apply_filter(heat, params.filter, voxel_size=grid.voxel_size, log_sigma_m=params.log_sigma_m)
    conf = confidence(filt, k=params.conf_k, v0=params.conf_v0, window=window)
    return Volume(grid=grid, heatmap=heat, filtered=filt, confidence=conf, updates=bp.updates, backprojection_s=t_bp)


def reconstruct(scan, params: ReconParams | None = None, *, box=None, grid: VoxelGrid | None = None,
                progress: Progress | None = None, source_scan: str = "") -> Reconstruction:
    """Reconstruct ``scan``.

    Without ``box``/``grid`` a coarse pass over the reachable search volume finds the object and sets the
    fine grid; ``box`` = (x0, x1, y0, y1, z0, z1) m in the world frame, or an explicit ``grid``, skips it.
    """
    params = params or ReconParams()
    t_start = time.perf_counter()
    setup = scan.setup
    positions = check_scan_data(scan)
    timings: dict = {}
    coarse_vol = None
    coarse_info: dict = {}
    if grid is None and box is not None:
        lo = np.array(box[0::2], dtype=np.float64)
        hi = np.array(box[1::2], dtype=np.float64)
        grid = VoxelGrid.from_world_box(lo, hi, params.voxel_size_m, axes=wall_frame(setup.wall_normal))
    if grid is not None:
        grid.check_facing(setup.wall_normal)
        check_box_reach(setup, grid, scan.jitter_s[positions])
    else:
        t0 = time.perf_counter()
        search = search_grid(setup, params.coarse_voxel_m, jitter_s=scan.jitter_s[positions])
        if progress is not None:
            progress(f"coarse pass: {search.shape} voxels of {params.coarse_voxel_m * 1e3:.1f} mm")
        coarse_vol = _volume(scan, search, params, pixel_factor=params.coarse_pixel_factor,
                             time_factor=params.coarse_time_factor, window=params.coarse_conf_window,
                             progress=progress, label="coarse pass")
        pts, weights = object_voxels(coarse_vol.confidence, search, params.coarse_threshold,
                                     heat=coarse_vol.heatmap, min_heat=params.coarse_min_heat)
        grid = fine_grid(pts, weights, search, setup.wall_normal, params.voxel_size_m, params.margin_m,
                         params.orient)
        timings["coarse_s"] = time.perf_counter() - t0
        timings["coarse_backprojection_s"] = coarse_vol.backprojection_s
        timings["coarse_updates"] = coarse_vol.updates
        coarse_info = {"grid": search.to_dict(), "object_voxels": len(pts)}
    if progress is not None:
        progress(f"fine pass: {grid.shape} voxels of {params.voxel_size_m * 1e3:.2f} mm, "
                 f"{len(positions)} positions")
    vol = _volume(scan, grid, params, pixel_factor=params.pixel_factor, time_factor=params.time_factor,
                  window=params.conf_window, progress=progress, label="fine pass")
    t0 = time.perf_counter()
    wall_point = setup.laser_spots.mean(axis=0)
    surface = extract_surface(vol.confidence, vol.filtered, grid, wall_point, setup.wall_normal, params.threshold,
                              heatmap=vol.heatmap)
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
    return Reconstruction(grid=grid, heatmap=vol.heatmap, filtered=vol.filtered, confidence=vol.confidence,
                          surface=surface, parameters=parameters, timings=timings, source_scan=source_scan,
                          coarse=coarse_vol)
