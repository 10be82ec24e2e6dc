"""The light-cone transform (O'Toole, Lindell, Wetzstein 2018) of confocal captures on a regular planar grid
(nlos_lab.reconstruct.lct): t → t² resampling, 3D Wiener deconvolution with the light-cone PSF, back to
depth, on the capture's own lattice. ``auto``'s choice for confocal captures (docs/benchmarks.md)."""

from __future__ import annotations

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.reconstruct.methods.base import MethodOption, parse_number
from nlos_lab.reconstruct.methods.fk import ConfocalLatticeMethod


def _snr(text: str) -> float:
    value = parse_number(text, "--snr")
    if not 0 < value <= 1e6:
        raise InvalidParameterError(f"--snr must be a signal-to-noise ratio in (0, 1e6], got {text}")
    return value


RADIOMETRY = ("auto", "diffuse", "retroreflective")


def _radiometry(text: str) -> str:
    if text not in RADIOMETRY:
        raise InvalidParameterError(f"--radiometry must be one of {', '.join(RADIOMETRY)}, got {text!r}")
    return text


class LightConeTransform(ConfocalLatticeMethod):
    name = "lct"
    title = "light-cone transform"
    summary = "light-cone transform (--snr, --radiometry); confocal captures on a planar grid, on their own lattice"
    confocal_rank = 0
    options = (
        MethodOption("lct_snr", "--snr", "lct: signal-to-noise ratio of the Wiener deconvolution (default 0.8 for "
                     "retroreflective targets, the value of the Stanford release; lower is smoother, e.g. 0.08 "
                     "for diffuse scenes)", _snr, metavar="R"),
        MethodOption("lct_radiometry", "--radiometry", "lct: the targets' radiometry: diffuse (r^4 weights, "
                     "Lambertian surfaces), retroreflective (r^2, the Stanford charts) or auto (default: diffuse "
                     "unless the capture's constant background is too high for the r^4 weights; "
                     "docs/reconstruction.md)",
                     _radiometry, metavar="auto|diffuse|retroreflective"),
    )

    def volume(self, scan, grid, params, *, pixel_factor, time_factor, chunk, report, note):
        from nlos_lab.reconstruct.fk import lattice_time_factor, same_grid
        from nlos_lab.reconstruct.lct import lct_volume

        result = lct_volume(scan, params, snr=params.option("lct_snr"), time_factor=lattice_time_factor(scan, params),
                            diffuse=diffuse_for(scan, params), progress=note)
        own = result.grid()
        values = np.asarray(result.values, dtype=np.float32)
        if same_grid(own, grid):            # the capture's own lattice: the samples are the voxels
            return values, 0
        return resample_lattice(values, own, grid), 0

    def kernel(self, scan) -> str:
        return "lct"

    def record(self, scan, grid, params) -> dict:
        from nlos_lab.reconstruct.lct import DEFAULT_SNR

        snr = params.option("lct_snr")
        return {"lct_snr": DEFAULT_SNR if snr is None else snr,
                "lct_radiometry": "diffuse" if diffuse_for(scan, params) else "retroreflective"}


def diffuse_for(scan, params) -> bool:
    """Whether the transform takes the diffuse weights: as ``--radiometry`` says, or by the capture for auto."""
    from nlos_lab.reconstruct.lct import auto_diffuse

    choice = params.option("lct_radiometry", "auto")
    return auto_diffuse(scan) if choice == "auto" else choice == "diffuse"


def resample_lattice(values: np.ndarray, lattice, grid) -> np.ndarray:
    """``values`` on the grid ``lattice`` trilinearly interpolated at the voxel centres of ``grid`` (0 outside)."""
    from nlos_lab.reconstruct.fk import _trilinear

    inv = 1.0 / lattice.voxel_size
    base = (lattice.axes @ (grid.origin - lattice.origin)) * inv
    steps = (grid.axes * grid.voxel_size[:, None]) @ lattice.axes.T * inv
    out = np.empty(grid.shape, dtype=np.float32)
    _trilinear(np.ascontiguousarray(values, dtype=np.float32), base, steps, out)
    return out
