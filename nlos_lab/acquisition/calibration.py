"""Calibration-spot analysis: arrival time, intensity and pixel of the spot in a recorded frame.

The spot is the time and intensity reference of every acquisition (the paper's Methods): its time
offset from the reference is the frame's jitter, its integrated counts relative to the reference are
the laser power, and a change of its pixel means the laser pointing moved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import Setup
from nlos_lab.scan import CalibrationSpot


@dataclass(frozen=True)
class SpotMeasurement:
    time_s: float        # centroid arrival time of the spot
    counts: float        # integrated counts above the dark level
    pixel: float         # centroid pixel
    found: bool          # False when no spot stands above the noise

    def jitter_s(self, reference: SpotMeasurement | CalibrationSpot) -> float:
        return self.time_s - reference.time_s

    def power(self, reference: SpotMeasurement | CalibrationSpot) -> float:
        return self.counts / reference.counts if reference.counts > 0 else math.nan


def measure_spot(image, setup: Setup, spot: CalibrationSpot, dark_counts_per_bin: float | None = None,
                 search_px: int = 12, time_centres_s=None, search_s: float = 40e-12) -> SpotMeasurement:
    """Measure the calibration spot in a (P, T) frame.

    Looks within ``search_px`` pixels of the spot's nominal pixel and ``search_s`` of its nominal time
    (so the hidden scene's light, which may be brighter per bin, is never taken for it); the dark level is
    ``dark_counts_per_bin`` when known, else the median of that region. The arrival time is the
    centroid over ±5 σ of the time response around the brightest bin, in bin-centre times; for a
    Gaussian response that spans several bins the centroid is unbiased to far below a picosecond.
    ``time_centres_s`` (T,) gives each bin's centre time when the camera's sweep is not linear.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.shape != (setup.n_pixels, setup.n_bins):
        raise InvalidParameterError(f"frame has shape {img.shape}, expected ({setup.n_pixels}, {setup.n_bins})")
    p0 = max(0, spot.pixel - search_px)
    p1 = min(setup.n_pixels, spot.pixel + search_px + 1)
    region = img[p0:p1]
    dark = float(np.median(region)) if dark_counts_per_bin is None else float(dark_counts_per_bin)
    signal = region - dark
    profile_t = signal.sum(axis=0)
    centres = (setup.window.bin_centres_s() if time_centres_s is None
               else np.asarray(time_centres_s, dtype=np.float64))
    near = np.abs(centres - spot.time_s) <= search_s
    if not near.any():
        return SpotMeasurement(math.nan, 0.0, math.nan, False)
    k_peak = int(np.flatnonzero(near)[np.argmax(profile_t[near])])
    half = int(math.ceil(5 * setup.sigma_s / setup.time_bin_s))
    k0, k1 = max(0, k_peak - half), min(setup.n_bins, k_peak + half + 1)
    window = signal[:, k0:k1]
    total = float(window.sum())
    noise = math.sqrt(max(dark, 1.0) * window.size)
    if not total > 5 * noise:
        return SpotMeasurement(math.nan, 0.0, math.nan, False)
    t_centres = centres[k0:k1]
    time_s = float((window.sum(axis=0) * t_centres).sum() / total)
    pixel = float((window.sum(axis=1) * np.arange(p0, p1)).sum() / total)
    return SpotMeasurement(time_s, total, pixel, True)
