"""Backprojection as in the paper: every measurement votes for the voxels whose path length falls in its
bin, weighted by (r2·r3)^α, then the −∂²/∂w² filter (or a Laplacian of Gaussian). Takes every capture;
``auto``'s choice for streak captures (the fastest, and it places planar targets best; docs/benchmarks.md)."""

from __future__ import annotations

import numpy as np

from nlos_lab.reconstruct.methods.base import CONFOCAL, PAIRED, STREAK, Method


class Backprojection(Method):
    name = "bp"
    title = "filtered backprojection"
    summary = "backprojection with the -d2/dw2 filter, the paper's; any capture"

    def auto_rank(self, kind: str) -> int | None:
        return {STREAK: 0, PAIRED: 0, CONFOCAL: 2}.get(kind)

    def volume(self, scan, grid, params, *, pixel_factor, time_factor, chunk, report, note):
        if getattr(scan, "is_paired", False):
            from nlos_lab.reconstruct.backprojection import backproject_scan

            bp = backproject_scan(scan, grid, pixel_factor=pixel_factor, time_factor=time_factor, alpha=params.alpha,
                                  chunk=params.chunk_positions, progress=report)
            return bp.heatmap, bp.updates
        return stream_positions(scan, grid, params, pixel_factor, time_factor, chunk, report)

    def filtered(self, heat, grid, params):
        from nlos_lab.reconstruct.filters import apply_filter

        return apply_filter(heat, params.filter, voxel_size=grid.voxel_size, log_sigma_m=params.log_sigma_m)

    def surface_options(self, setup, grid, params) -> dict:
        from nlos_lab.reconstruct.coarse import falloff_at

        # the heat of a small target falls as 1/(r2·r3)^(2−α); the filter's peaks are sharp, not an envelope
        return {"falloff": lambda points: falloff_at(setup, points, params.alpha), "envelope": False}

    def adaptive(self, scan, params) -> bool:
        return bool(params.adaptive) and not getattr(scan, "is_paired", False)

    def kernel(self, scan) -> str:
        return backprojection_kernel(scan)

    def live_accumulator(self, setup, grid, params, *, usable_pixels, pixel_factor, time_factor):
        from nlos_lab.reconstruct.backprojection import Backprojector

        return Backprojector(setup, grid, usable_pixels=usable_pixels, pixel_factor=pixel_factor,
                             time_factor=time_factor, alpha=params.alpha)


def backprojection_kernel(scan) -> str:
    """The kernel the backprojection of ``scan`` runs on: the paired kernel, or the selected streak kernel."""
    if getattr(scan, "is_paired", False):
        return "paired"
    from nlos_lab.reconstruct.kernels.selection import selected_kernel

    return selected_kernel()


def stream_positions(scan, grid, params, pixel_factor: int, time_factor: int, chunk: int | None,
                     report) -> tuple[np.ndarray, int]:
    """Backproject the acquired positions ``chunk`` at a time (all at once if None): only one chunk's
    prepared images exist at any time, so memory beyond the scan's own data does not grow with positions."""
    from nlos_lab.reconstruct.prepared import PreparedScan

    positions = [int(i) for i in np.flatnonzero(np.asarray(scan.acquired, dtype=bool))]
    heat = np.zeros(grid.n_voxels, dtype=np.float64)
    step = len(positions) if chunk is None else max(1, int(chunk))
    updates = 0
    for start in range(0, len(positions), step):
        prepared = PreparedScan(scan, pixel_factor=pixel_factor, time_factor=time_factor,
                                positions=positions[start:start + step])
        prepared.backproject(heat, grid, params.alpha)
        updates += grid.n_voxels * prepared.n_measurements
        del prepared
        report(min(len(positions), start + step), len(positions))
    return heat.reshape(grid.shape), updates
