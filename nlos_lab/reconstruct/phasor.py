"""Phasor-field reconstruction (Liu et al., Nature 2019): virtual waves through the existing backprojection.

Each measured transient h(t) (one pixel of a streak image, or one paired measurement) is filtered with the
complex *virtual illumination pulse*, a carrier of wavelength λ under a Gaussian envelope, written in path
length x = c·t (metres):

    P(x) = exp(i·2π·x/λ) · exp(−x²/(2σ²)),     σ = pulse_cycles · λ / 6

so the envelope's ±3σ span holds ``pulse_cycles`` wavelengths. On the bins (path step δ = c·time_bin) the
filter taps are P(k·δ) for k = −K…K, K = ⌈3σ/δ⌉, divided by the sum of the envelope's taps (unit gain at the
carrier), and the filtered transient is the centred convolution

    H(t) = Σ_k P(k·δ) · h(t − k)     (``np.convolve(h, P, "same")``; the window's edges see zeros outside).

The filter is time-invariant, so it commutes with the jitter shift and the pixel grouping: it is applied
to the pixel groups' sums (the same float64 sums the backprojector makes) at the recorded bin width,
before the time downsampling. The real and imaginary
parts of H are then backprojected, each with the same kernels and weights as backprojection (window or
gather for streak scans, the paired kernel for paired captures): the backprojection is linear, so the two
real volumes are the real and imaginary parts of the phasor field's complex volume V, and the
reconstruction is |V|. Adding positions one by one accumulates V exactly as a batch does (two float64
accumulators), which is what the live view does.

The Nyquist limit of the sampled carrier is two bins per wavelength: a λ shorter than two (downsampled)
bins of path is refused. Defaults (``wavelength_m`` / ``pulse_cycles`` None in :class:`ReconParams`):

* λ = max(4 × the voxel size, 4 × the path length of one downsampled bin): four voxels per wavelength keep
  the envelope of the depth response (σ = λ/4 in depth with 3 cycles, since the path grows twice as fast
  as the depth) about a voxel wide, so its peak is placed within a voxel, and four bins per wavelength keep the
  carrier well sampled in time;
* 3 cycles: the envelope's σ is λ/2 of path (3 mm of depth at λ = 12 mm). Measured on simulated scans
  (docs/reconstruction.md): on the 2 cm patch (24 × 168, ``balanced``) 2 and 3 cycles put every surface
  point at 25.0 cm while 4 cycles let the arcs beside the patch pass the confidence threshold (median point
  depth 5 mm towards the wall); on the mannequin at ``fine`` 2 cycles (a broad band that passes the noise)
  gave 38–50 % outliers and 3 cycles none.

The "filtered" stage of a phasor reconstruction is |V| itself (the virtual wave already band-passes the
data; a −∂²/∂w² on top would only sharpen noise); the confidence and surfaces follow as for backprojection.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import fft as sp_fft

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.reconstruct.measurements import check_batch, check_factor, check_image, check_jitter, pixel_groups

DEFAULT_CYCLES = 3.0
VOXELS_PER_WAVELENGTH = 4.0
BINS_PER_WAVELENGTH = 4.0
FILTER_ROWS = 512          # transients filtered per FFT batch (bounds the float64/complex128 temporaries)


@dataclass(frozen=True)
class PhasorPulse:
    """The virtual illumination pulse on bins of ``bin_path_m`` (m of path per recorded bin)."""

    wavelength_m: float
    cycles: float
    bin_path_m: float

    @property
    def sigma_m(self) -> float:
        return self.cycles * self.wavelength_m / 6.0

    def taps(self) -> np.ndarray:
        """Complex128 taps P(k·δ), k = −K…K, normalised to unit gain of the envelope."""
        half = max(1, int(math.ceil(3.0 * self.sigma_m / self.bin_path_m)))
        x = np.arange(-half, half + 1, dtype=np.float64) * self.bin_path_m
        envelope = np.exp(-0.5 * (x / self.sigma_m) ** 2)
        return envelope * np.exp(2j * np.pi * x / self.wavelength_m) / envelope.sum()

    def to_dict(self) -> dict:
        return {"wavelength_m": self.wavelength_m, "pulse_cycles": self.cycles, "sigma_m": self.sigma_m}


def phasor_pulse(params, time_bin_s: float, time_factor: int = 1, voxel_size_m: float | None = None) -> PhasorPulse:
    """The pulse ``params`` asks for on bins of ``time_bin_s`` (s) summed by ``time_factor``: defaults filled
    in (see the module docstring) and a wavelength shorter than two bins refused."""
    tf = check_factor("time downsampling factor", time_factor)
    bin_path = C_M_PER_S * float(time_bin_s)
    eff_path = bin_path * tf
    voxel = float(params.voxel_size_m if voxel_size_m is None else voxel_size_m)
    wavelength = params.wavelength_m
    if wavelength is None:
        wavelength = max(VOXELS_PER_WAVELENGTH * voxel, BINS_PER_WAVELENGTH * eff_path)
    cycles = DEFAULT_CYCLES if params.pulse_cycles is None else float(params.pulse_cycles)
    if not (math.isfinite(wavelength) and wavelength > 0):
        raise InvalidParameterError(f"the phasor wavelength must be a positive length in metres, got {wavelength!r}")
    if wavelength < 2.0 * eff_path:
        down = f" summed by {tf} (time downsampling)" if tf > 1 else ""
        raise InvalidParameterError(
            f"the phasor wavelength {wavelength * 1e3:.3g} mm is shorter than two time bins "
            f"({time_bin_s * 1e12:.3g} ps bins{down}: {eff_path * 1e3:.3g} mm of path each), so the carrier "
            f"cannot be sampled; use --wavelength {2.0 * eff_path:.3g} or longer")
    return PhasorPulse(wavelength_m=float(wavelength), cycles=cycles, bin_path_m=bin_path)


def filter_transients(images, taps: np.ndarray, dtype=np.complex128) -> np.ndarray:
    """``np.convolve(row, taps, "same")`` of every row of ``images`` (..., T), by FFT, as ``dtype``
    (complex64: single-precision FFTs, relative error ~1e-7 of the row's largest value; what the float32
    kernels read anyway)."""
    single = np.dtype(dtype) == np.complex64
    data = np.asarray(images, dtype=np.float32 if single else np.float64)
    shape = data.shape
    n_bins = shape[-1]
    rows = data.reshape(-1, n_bins)
    half = (len(taps) - 1) // 2
    n_fft = sp_fft.next_fast_len(n_bins + len(taps) - 1)
    spectrum = sp_fft.fft(taps, n_fft).astype(dtype)
    out = np.empty(rows.shape, dtype=dtype)
    for start in range(0, len(rows), FILTER_ROWS):
        block = sp_fft.fft(rows[start:start + FILTER_ROWS], n_fft, axis=-1, workers=-1)
        full = sp_fft.ifft(block * spectrum, axis=-1, workers=-1)
        out[start:start + FILTER_ROWS] = full[:, half:half + n_bins]
    return out.reshape(shape)


class PhasorBackprojector:
    """Accumulates the phasor field's complex volume of ``grid`` (real and imaginary parts backprojected by
    two backprojectors of the scan's kind); the interface of :class:`Backprojector`, ``heatmap`` is |V|.

    Args:
        setup, grid, usable_pixels, pixel_factor, time_factor, alpha: as for :class:`Backprojector`.
        pulse: the virtual pulse (:func:`phasor_pulse`), on the setup's recorded bins.
        paired: a paired capture (one sensor spot per laser spot): the paired kernel is used.
    """

    def __init__(self, setup, grid, pulse: PhasorPulse, *, usable_pixels=None, pixel_factor: int = 1,
                 time_factor: int = 1, alpha: float = 1.0, paired: bool = False):
        expected_path = C_M_PER_S * setup.time_bin_s
        if not math.isclose(pulse.bin_path_m, expected_path, rel_tol=1e-9):
            raise InvalidParameterError(
                f"the phasor pulse is sampled on {pulse.bin_path_m * 1e3:.4g} mm bins but the scan's bins are "
                f"{expected_path * 1e3:.4g} mm of path")
        self.setup = setup
        self.grid = grid
        self.pulse = pulse
        self.paired = bool(paired)
        self._taps = pulse.taps()
        if self.paired:
            from nlos_lab.reconstruct.paired import PairedBackprojector
            self._parts = [PairedBackprojector(setup, grid, time_factor=time_factor, alpha=alpha) for _ in range(2)]
            self._shape = (1, setup.n_bins)
        else:
            # the filter commutes with the pixel sums: group first (as the backprojector would, same float64
            # sums), filter the groups, and backproject them as the pixels of a bench whose wall points are
            # the groups' (same wall points, same r4 = |w − C|): half the filtering at pixel_factor 2
            from nlos_lab.reconstruct.backprojection import Backprojector
            self._groups = pixel_groups(setup, usable_pixels, pixel_factor)
            grouped = replace(setup, wall_pixels=self._groups.wall_points)
            self._parts = [Backprojector(grouped, grid, time_factor=time_factor, alpha=alpha) for _ in range(2)]
            self._shape = (setup.n_pixels, setup.n_bins)

    @property
    def positions_added(self) -> list[int]:
        return self._parts[0].positions_added

    @property
    def _added(self) -> set[int]:
        return self._parts[0]._added

    @property
    def updates(self) -> int:
        """Voxel × measurement updates of both parts (each measurement is backprojected twice)."""
        return self._parts[0].updates + self._parts[1].updates

    @property
    def n_measurements_per_position(self) -> int:
        return self._parts[0].n_measurements_per_position

    @property
    def complex_volume(self) -> np.ndarray:
        """V (nu, nv, nw) complex128 so far."""
        return self._parts[0].heatmap + 1j * self._parts[1].heatmap

    @property
    def heatmap(self) -> np.ndarray:
        """|V| (nu, nv, nw) float64 so far."""
        return np.hypot(self._parts[0].heatmap, self._parts[1].heatmap)

    def add_position(self, i: int, image, jitter_s: float) -> None:
        """Add position ``i`` (streak: its corrected (P, T) image; paired: its (1, T) transient)."""
        self.add_positions([i], [image], [jitter_s])

    def add_positions(self, positions: Sequence[int], images, jitter_s, *, chunk: int | None = None,
                      progress: Callable[[int, int], None] | None = None) -> None:
        what = "measurement" if self.paired else "laser position"
        positions, jitter_s = check_batch(positions, images, jitter_s, what)
        if len(positions) == 0:
            return
        # everything is checked before either part changes, so both parts always hold the same positions
        n = self.setup.n_positions
        seen = set(self._added)
        n_rows = self._shape[0] if self.paired else self._groups.n_groups
        stack = np.empty((len(positions), n_rows, self._shape[1]), dtype=np.float64)
        for q, i in enumerate(positions):
            if not 0 <= i < n:
                raise InvalidParameterError(f"{what} {i} is outside 0..{n - 1}")
            if i in seen:
                raise InvalidParameterError(f"{what} {i} was already added to this reconstruction")
            seen.add(i)
            img = check_image(i, images[q], self._shape)
            stack[q] = img if self.paired else self._groups.apply(img)
            check_jitter(i, jitter_s[q])
        field = filter_transients(stack, self._taps, dtype=np.complex64)
        for part, values in zip(self._parts, (field.real, field.imag), strict=True):
            part.add_positions(positions, np.ascontiguousarray(values, dtype=np.float32), jitter_s, chunk=chunk)
        if progress is not None:
            progress(len(self.positions_added), len(positions))

    def add_scan(self, scan, *, chunk: int | None = None, progress=None) -> None:
        """Add every acquired position of ``scan`` not added yet, ``chunk`` positions at a time."""
        from nlos_lab.reconstruct.scan_chunks import add_scan_in_chunks

        min_chunk = 1
        if self.paired:
            from nlos_lab.reconstruct.kernels.paired import MIN_CHUNK
            min_chunk = MIN_CHUNK
        add_scan_in_chunks(self, scan, chunk=chunk, progress=progress, min_chunk=min_chunk)


def phasor_backprojector(scan, grid, params, *, pixel_factor: int, time_factor: int) -> PhasorBackprojector:
    """A :class:`PhasorBackprojector` for ``scan`` (streak or paired) with the pulse of ``params``."""
    pulse = phasor_pulse(params, scan.setup.time_bin_s, time_factor, voxel_size_m=float(np.max(grid.voxel_size)))
    paired = bool(getattr(scan, "is_paired", False))
    return PhasorBackprojector(scan.setup, grid, pulse, usable_pixels=None if paired else scan.usable_pixels(),
                               pixel_factor=pixel_factor, time_factor=time_factor, alpha=params.alpha, paired=paired)
