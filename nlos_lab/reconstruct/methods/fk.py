"""f-k migration (Lindell, Wetzstein, O'Toole 2019) of confocal captures on a regular planar grid
(nlos_lab.reconstruct.fk): on the capture's own lattice by default, or resampled into a given box."""

from __future__ import annotations

import numpy as np

from nlos_lab.errors import ReconstructionError
from nlos_lab.reconstruct.methods.base import CONFOCAL, Method


def confocal_refusal(scan, title: str) -> str | None:
    """Why ``scan`` is not a confocal capture on a regular planar grid (one line), or None."""
    from nlos_lab.reconstruct.fk import confocal_grid_for

    try:
        confocal_grid_for(scan, title)
    except ReconstructionError as err:
        return str(err)
    return None


def is_lattice_grid(scan, grid, time_factor: int) -> bool:
    """Whether ``grid`` is the capture's own lattice at ``time_factor`` (so no resampling is needed)."""
    from nlos_lab.reconstruct.fk import lattice_grid, same_grid

    return same_grid(lattice_grid(scan, time_factor), grid)


class ConfocalLatticeMethod(Method):
    """A Fourier-domain method of confocal captures on a regular planar grid, on the capture's own lattice:
    it needs the whole capture at once and counts no voxel × measurement updates."""

    own_grid = True
    has_live = False
    counts_updates = False
    confocal_rank = 0           # its rank for auto on confocal captures

    def refusal(self, scan) -> str | None:
        return confocal_refusal(scan, self.title)

    def auto_rank(self, kind: str) -> int | None:
        return self.confocal_rank if kind == CONFOCAL else None

    def capture_grid(self, scan, params):
        from nlos_lab.reconstruct.fk import lattice_grid, lattice_time_factor

        return lattice_grid(scan, lattice_time_factor(scan, params))


class FkMigration(ConfocalLatticeMethod):
    name = "fk"
    title = "f-k migration"
    summary = "f-k migration; confocal captures on a planar grid, on the capture's own lattice"
    confocal_rank = 1

    def volume(self, scan, grid, params, *, pixel_factor, time_factor, chunk, report, note):
        from nlos_lab.reconstruct.fk import fk_volume, lattice_time_factor

        tf = lattice_time_factor(scan, params)
        use = params.with_(time_factor=tf) if is_lattice_grid(scan, grid, tf) else params
        vol = np.asarray(fk_volume(scan, grid, use, progress=note), dtype=np.float64)
        if vol.shape != tuple(grid.shape):
            raise ReconstructionError(f"f-k migration returned a volume of shape {vol.shape}, expected {grid.shape}")
        return vol, 0

    def kernel(self, scan) -> str:
        return "fk"
