"""The recording stage: expected photon counts → the counts a streak camera records.

Separate from the light transport (``nlos_lab.forward``): the same expected image can be recorded
many times with different noise. Per acquisition the model draws a timing jitter (the laser–camera
synchronisation drifts: every arrival in the frame, the calibration spot's included, shifts by the
same time) and a laser power factor (every photon count, the calibration spot's included, scales by
it). Recording adds the calibration spot, dark counts and Poisson shot noise and clips to 16 bits.
Deterministic for a given ``numpy.random.Generator`` state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import Setup
from nlos_lab.scan import CalibrationSpot

SATURATION_COUNTS = 65535


@dataclass(frozen=True)
class NoiseModel:
    """What the camera and laser add to the expected image. Times in s, counts per bin.

    jitter_rms_s: rms of the per-acquisition timing offset (laser–camera synchronisation).
    power_rms: rms of the relative laser power about 1 (power drift between acquisitions).
    dark_counts_per_bin: mean dark counts in every (pixel, bin), known from a closed-shutter frame.
    shot_noise: Poisson statistics of the photon counts (off: the expected counts, rounded).
    calibration_counts: integrated counts of the calibration spot at reference power (0: no spot).
    """

    jitter_rms_s: float = 2.0e-12
    power_rms: float = 0.03
    dark_counts_per_bin: float = 0.5
    shot_noise: bool = True
    calibration_counts: float = 200_000.0

    def __post_init__(self):
        for name in ("jitter_rms_s", "power_rms", "dark_counts_per_bin", "calibration_counts"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InvalidParameterError(f"NoiseModel.{name} must be finite and >= 0, got {value}")
        if self.power_rms >= 0.5:
            raise InvalidParameterError(f"NoiseModel.power_rms must be < 0.5, got {self.power_rms}")

    def draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-acquisition (jitter_s, power) for ``n`` acquisitions."""
        jitter = rng.normal(0.0, self.jitter_rms_s, n) if self.jitter_rms_s > 0 else np.zeros(n)
        power = 1.0 + (rng.normal(0.0, self.power_rms, n) if self.power_rms > 0 else np.zeros(n))
        return jitter, np.clip(power, 0.05, None)

    def record(self, expected: np.ndarray, rng: np.random.Generator, power: float = 1.0,
               spot_image: np.ndarray | None = None) -> np.ndarray:
        """Recorded uint16 counts (P, T) from ``expected`` (P, T, already rendered with the jitter).

        ``spot_image`` is the calibration spot's expected counts at reference power, rendered at the
        same jitter (:func:`calibration_spot_image`); it is scaled by ``power`` like the scene.
        """
        lam = np.asarray(expected, dtype=np.float64) * power
        if spot_image is not None:
            lam = lam + spot_image * power
        lam = lam + self.dark_counts_per_bin
        counts = rng.poisson(lam) if self.shot_noise else np.rint(lam)
        return np.minimum(counts, SATURATION_COUNTS).astype(np.uint16)


def calibration_spot_image(setup: Setup, spot: CalibrationSpot, jitter_s: float = 0.0,
                           pixel_shift: float = 0.0) -> np.ndarray:
    """Expected counts (P, T) of the calibration spot at reference power.

    In time: the camera's Gaussian response, integrated over each bin, centred on ``spot.time_s +
    jitter_s``. Across pixels: a Gaussian of σ = half_width/2 pixels centred on ``spot.pixel +
    pixel_shift`` (a laser pointing shift moves it), normalised to ``spot.counts`` in all.
    """
    out = np.zeros((setup.n_pixels, setup.n_bins))
    if spot.counts <= 0:
        return out
    from scipy.special import erf

    t_rel = (spot.time_s + jitter_s - setup.time_start_s) / setup.time_bin_s   # in bins
    edges = np.arange(setup.n_bins + 1, dtype=np.float64)
    cdf = 0.5 * (1 + erf((edges - t_rel) * setup.time_bin_s / (setup.sigma_s * math.sqrt(2))))
    profile_t = np.diff(cdf)
    sigma_px = max(spot.half_width_px / 2.0, 0.5)
    pix = np.arange(setup.n_pixels, dtype=np.float64)
    pcdf = 0.5 * (1 + erf((np.append(pix, setup.n_pixels) - 0.5 - (spot.pixel + pixel_shift))
                          / (sigma_px * math.sqrt(2))))
    profile_p = np.diff(pcdf)
    return spot.counts * profile_p[:, None] * profile_t[None, :]
