"""Phasor fields (Liu et al. 2019): a virtual wave of wavelength λ filters every transient, then the real and
imaginary parts are backprojected; the volume is |V| (already band-passed: it is the filtered stage).
Takes every capture, at 2–4× backprojection's time, for finer lateral detail (docs/reconstruction.md)."""

from __future__ import annotations

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.reconstruct.methods.base import Method, MethodOption, parse_number
from nlos_lab.reconstruct.methods.bp import backprojection_kernel


def _wavelength(text: str) -> float:
    value = parse_number(text, "--wavelength")
    if value <= 0:
        raise InvalidParameterError(f"--wavelength must be a positive length in metres, got {text}")
    return value


def _cycles(text: str) -> float:
    value = parse_number(text, "--cycles")
    if not 1 <= value <= 100:
        raise InvalidParameterError(f"--cycles must be a number of cycles from 1 to 100, got {text}")
    return value


def _pulse(setup, grid, params, time_factor: int):
    """The virtual pulse on ``grid`` (the defaults filled in from its voxel), at ``time_factor``-summed bins."""
    from nlos_lab.reconstruct.phasor import phasor_pulse

    return phasor_pulse(params, setup.time_bin_s, time_factor, voxel_size_m=float(np.max(grid.voxel_size)))


class PhasorFields(Method):
    name = "phasor"
    title = "phasor fields"
    summary = "phasor-field virtual waves (--wavelength, --cycles); any capture, finer lateral detail than bp"
    options = (
        MethodOption("wavelength_m", "--wavelength", "phasor: virtual wavelength in metres (default: 4 fine voxels, "
                     "at least 4 time bins of path length), e.g. 0.012", _wavelength, metavar="M"),
        MethodOption("pulse_cycles", "--cycles", "phasor: cycles of the virtual pulse within its Gaussian envelope "
                     "(number from 1 to 100; default 3)", _cycles, metavar="N"),
    )

    def check(self, scan, params) -> None:
        from nlos_lab.reconstruct.phasor import phasor_pulse

        super().check(scan, params)
        phasor_pulse(params, scan.setup.time_bin_s, params.time_factor)   # a λ the bins cannot carry is refused

    def volume(self, scan, grid, params, *, pixel_factor, time_factor, chunk, report, note):
        from nlos_lab.reconstruct.phasor import phasor_backprojector

        pb = phasor_backprojector(scan, grid, params, pixel_factor=pixel_factor, time_factor=time_factor)
        paired = getattr(scan, "is_paired", False)
        pb.add_scan(scan, chunk=params.chunk_positions if paired else chunk, progress=report)
        return pb.heatmap, pb.updates

    def surface_options(self, setup, grid, params) -> dict:
        from nlos_lab.reconstruct.coarse import falloff_at

        # |V| is an envelope about a pulse σ wide in depth: maxima within its ±3σ (1.5σ of path) are one peak
        pulse = _pulse(setup, grid, params, params.time_factor)
        return {"falloff": lambda points: falloff_at(setup, points, params.alpha), "envelope": True,
                "merge_m": 1.5 * pulse.sigma_m}

    def extra_voxels(self, grid) -> int:
        return grid.n_voxels        # the imaginary part's accumulator and the magnitude

    def kernel(self, scan) -> str:
        return backprojection_kernel(scan)

    def record(self, scan, grid, params) -> dict:
        pulse = _pulse(scan.setup, grid, params, params.time_factor)
        return {"wavelength_m": pulse.wavelength_m, "pulse_cycles": pulse.cycles}

    def live_accumulator(self, setup, grid, params, *, usable_pixels, pixel_factor, time_factor):
        from nlos_lab.reconstruct.phasor import PhasorBackprojector

        pulse = _pulse(setup, grid, params, time_factor)
        return PhasorBackprojector(setup, grid, pulse, usable_pixels=usable_pixels, pixel_factor=pixel_factor,
                                   time_factor=time_factor, alpha=params.alpha)

