"""A simulated confocal SPAD scan written as photons: the T3 image PTU a scanning TCSPC set-up records.

A confocal scanner lights and looks at the same wall spot, point after point of an N × N raster centred on
the wall's origin, and a TCSPC unit time-tags every detected photon against the laser's sync. Per scan point
the expected delay-time histogram holds

* the **direct reflection** off the wall: the path laser → spot → sensor, 2·|origin − spot|/c after the pulse
  leaves the scanner (plus the sync's delay), with the collected light falling as cos θ / r² across the wall;
* the hidden scene's **third bounce**, by the forward model (:func:`nlos_lab.forward.render_paired` on the
  paired set-up, as the confocal captures of the benchmarks are rendered);
* both seen through the **detector's time response**: the forward model's bin-integrated Gaussian (FWHM
  ``fwhm_s``) with an exponential diffusion tail holding ``tail_fraction`` of the light;
* **dark counts**, uniform over the sync period, and optional **afterpulsing**: a fraction of detections
  followed by a second one after an exponential delay, wrapped onto the period.

The counts are scaled to a realistic photon budget per dwell (a SPAD sees at most a few % of the sync rate,
else pile-up distorts the histogram: refused), drawn from Poisson with the seed, and written with ptufile as a
GenericT3 image PTU (line markers, ``ImgHdr_PixResol`` the pitch in µm), which PicoQuant's snAPI replays.
Deterministic per seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.forward import render_paired
from nlos_lab.geometry import C_M_PER_S, FWHM_TO_SIGMA, Setup, TimeWindow
from nlos_lab.scenes import Scene, make_scene

MAX_RATE_FRACTION = 0.05
"""Photons per sync period a SPAD may count before pile-up distorts the histogram (the usual 1–5 % rule)."""


@dataclass(frozen=True)
class ConfocalPhotons:
    """What :func:`write_confocal_photons` wrote: the drawn counts and the truth they were drawn from."""

    path: Path
    counts: np.ndarray          # (N, N, T) photons per point and delay bin, as written
    spots: np.ndarray           # (N·N, 3) m, raster order (line by line, each line along x)
    pitch_m: float
    bin_s: float
    sync_hz: float
    time_origins_s: np.ndarray  # (N·N,) delay time of each point's direct reflection (the true time origin)
    origin_m: np.ndarray        # (3,) the scanner (laser and sensor)
    scene: Scene


def raster_spots(n_points: int, side_m: float) -> tuple[np.ndarray, float]:
    """(n·n, 3) wall points of an n × n raster over ``side_m`` centred on the origin, line by line along x,
    and its pitch."""
    pitch = side_m / (n_points - 1)
    idx = np.arange(n_points * n_points)
    iy, ix = np.divmod(idx, n_points)
    spots = np.stack([(ix - (n_points - 1) / 2) * pitch, (iy - (n_points - 1) / 2) * pitch, np.zeros(idx.size)], 1)
    return spots, pitch


def _gaussian_bins(centres_s: np.ndarray, sigma_s: float, bin_s: float, n_bins: int) -> np.ndarray:
    """(N, T) fractions of unit impulses at ``centres_s`` landing in each bin (bin-integrated Gaussian)."""
    from scipy.special import ndtr

    edges = np.arange(n_bins + 1) * bin_s
    cdf = ndtr((edges[None, :] - centres_s[:, None]) / sigma_s)
    return np.diff(cdf, axis=1)


def _tail(expected: np.ndarray, fraction: float, tail_s: float, bin_s: float) -> np.ndarray:
    """The detector's diffusion tail: (1 − f)·x + f·(x ∗ exponential of ``tail_s``), along the last axis."""
    if fraction <= 0:
        return expected
    k = np.arange(int(math.ceil(10 * tail_s / bin_s)) + 1)
    kernel = np.exp(-k * bin_s / tail_s)
    kernel /= kernel.sum()
    t = expected.shape[-1]
    size = 1 << int(math.ceil(math.log2(t + len(k))))
    conv = np.fft.irfft(np.fft.rfft(expected, size, axis=-1) * np.fft.rfft(kernel, size), size, axis=-1)[..., :t]
    return (1 - fraction) * expected + fraction * np.maximum(conv, 0.0)


def _afterpulses(expected: np.ndarray, probability: float, delay_s: float, bin_s: float) -> np.ndarray:
    """Afterpulses of the detections ``expected`` (N, T): a circular convolution over the sync period with an
    exponential delay of mean ``delay_s`` (each detection is followed by one with ``probability``)."""
    t = expected.shape[-1]
    k = np.arange(t)
    period = t * bin_s
    wrapped = np.exp(-k * bin_s / delay_s) / (1.0 - math.exp(-period / delay_s))
    wrapped = np.roll(wrapped, 1)           # an afterpulse comes after its photon, never in the same bin
    wrapped /= wrapped.sum()
    return probability * np.fft.irfft(np.fft.rfft(expected, axis=-1) * np.fft.rfft(wrapped), t, axis=-1).clip(0)


def _check(name: str, value: float, lo: float, hi: float, *, lo_open: bool = False) -> float:
    value = float(value)
    if not math.isfinite(value) or value < lo or value > hi or (lo_open and value <= lo):
        raise InvalidParameterError(f"{name} = {value!r} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return value


def write_confocal_photons(path, *, scene: Scene | str = "letters-iti", n_points: int = 32, side_m: float = 0.4,
                           seed: int = 0, origin_m=(0.0, 0.0, 0.5), sync_hz: float = 40e6, bin_s: float = 8e-12,
                           dwell_s: float = 1e-3, sync_delay_s: float = 0.0, fwhm_s: float = 30e-12,
                           tail_fraction: float = 0.1, tail_s: float = 60e-12, direct_photons: float = 800.0,
                           signal_peak_counts: float = 40.0, dark_rate_hz: float = 1000.0,
                           afterpulse_probability: float = 0.0, afterpulse_delay_s: float = 50e-9,
                           overwrite: bool = False) -> ConfocalPhotons:
    """Render, draw and write the confocal capture of ``scene`` as a T3 image PTU at ``path``.

    ``direct_photons``: photons of the direct reflection at the point nearest the scanner;
    ``signal_peak_counts``: expected counts of the hidden scene's brightest bin over the whole scan;
    ``dark_rate_hz``: the detector's dark count rate; ``afterpulse_probability``: chance that a detection is
    followed by an afterpulse (mean delay ``afterpulse_delay_s``); ``sync_delay_s``: the delay time at which
    the pulse leaves the scanner. Refused when a point would count more than :data:`MAX_RATE_FRACTION` of the
    syncs of its dwell.
    """
    import ptufile

    path = Path(path)
    if path.exists() and not overwrite:
        raise InvalidParameterError(f"{path} already exists; refusing to overwrite it")
    if int(n_points) != n_points or not 2 <= n_points <= 512:
        raise InvalidParameterError(f"n_points = {n_points!r}: the raster has 2 to 512 points per line")
    n_points = int(n_points)
    sync_hz = _check("sync_hz", sync_hz, 1e3, 1e9)
    bin_s = _check("bin_s", bin_s, 1e-13, 1e-9)
    _check("side_m", side_m, 0, 10, lo_open=True)
    _check("dwell_s", dwell_s, 0, 100, lo_open=True)
    _check("fwhm_s", fwhm_s, 0, 1e-9, lo_open=True)
    _check("tail_fraction", tail_fraction, 0, 1)
    _check("tail_s", tail_s, 0, 1e-6, lo_open=True)
    _check("afterpulse_probability", afterpulse_probability, 0, 0.5)
    _check("afterpulse_delay_s", afterpulse_delay_s, 0, 1e-3, lo_open=True)
    for name, value in (("direct_photons", direct_photons), ("signal_peak_counts", signal_peak_counts),
                        ("dark_rate_hz", dark_rate_hz)):
        _check(name, value, 0, 1e9)
    scene = make_scene(scene) if isinstance(scene, str) else scene
    period = 1.0 / sync_hz
    n_bins = math.floor(period / bin_s)          # the delay bins of one sync period (as ptufile counts them)
    if n_bins > 32768:
        raise InvalidParameterError(f"a sync period of {period:g} s holds {n_bins} bins of {bin_s:g} s; T3 records "
                                    "hold at most 32768")
    origin = np.asarray(origin_m, dtype=np.float64)
    spots, pitch = raster_spots(n_points, side_m)
    n = len(spots)
    r = np.linalg.norm(spots - origin, axis=1)
    t0 = 2 * r / C_M_PER_S + sync_delay_s
    if t0.max() + 10 * fwhm_s >= period:
        raise InvalidParameterError(f"the direct reflection arrives {t0.max():g} s after the sync, beyond its period "
                                    f"of {period:g} s")
    # the hidden scene's third bounce, rendered where it can arrive (the rest of the period holds none of it)
    setup = Setup(origin, origin, spots, spots, [0.0, 0.0, 1.0], TimeWindow(0.0, bin_s, 1), fwhm_s=fwhm_s)
    lo, hi = setup.path_range(scene.points[::max(1, len(scene.points) // 400)])
    first = max(0, int((lo / C_M_PER_S + sync_delay_s) / bin_s) - 40)
    last = min(n_bins, int(math.ceil((hi / C_M_PER_S + sync_delay_s) / bin_s)) + 40)
    expected = np.zeros((n, n_bins), dtype=np.float64)
    if last > first and signal_peak_counts > 0:
        window = TimeWindow(first * bin_s - sync_delay_s, bin_s, last - first)
        threads = numba.get_num_threads()
        numba.set_num_threads(1)            # thousands of one-measurement renders: the thread pool costs more
        try:
            third = render_paired(setup.with_window(window), scene)[:, 0, :].astype(np.float64)
        finally:
            numba.set_num_threads(threads)
        if third.max() > 0:
            expected[:, first:last] = third * (signal_peak_counts / third.max())
    # the direct reflection: the wall spot as a Lambertian patch seen from the scanner, cos θ / r²
    collected = (origin[2] / r) / r**2
    expected += (direct_photons * collected / collected.max())[:, None] * _gaussian_bins(
        t0, fwhm_s * FWHM_TO_SIGMA, bin_s, n_bins)
    expected = _tail(expected, tail_fraction, tail_s, bin_s)
    expected += dark_rate_hz * dwell_s / n_bins
    if afterpulse_probability > 0:
        expected += _afterpulses(expected, afterpulse_probability, afterpulse_delay_s, bin_s)
    budget = MAX_RATE_FRACTION * dwell_s * sync_hz
    if expected.sum(axis=1).max() > budget:
        raise InvalidParameterError(f"a point would count {expected.sum(axis=1).max():.0f} photons in its dwell of "
                                    f"{dwell_s:g} s, more than the {budget:.0f} ({MAX_RATE_FRACTION:.0%} of the syncs) "
                                    "a SPAD counts without pile-up: lower the photons or lengthen the dwell")
    counts = np.random.default_rng(seed).poisson(expected).astype(np.uint32)
    image = counts.reshape(n_points, n_points, n_bins)
    data = image.astype(np.uint16) if counts.max(initial=0) <= 65535 else image
    tags = {"HW_InpChannels": 1, "CreatorSW_Name": "nlos-lab confocal photon simulator",
            "File_Comment": f"simulated confocal scan of {scene.name}, seed {seed}"}
    tmp = path.with_name(f".{path.name}.partial")
    try:
        ptufile.imwrite(tmp, data, global_resolution=period, tcspc_resolution=bin_s, pixel_time=dwell_s,
                        record_type=ptufile.PtuRecordType.GenericT3, pixel_resolution=pitch * 1e6, tags=tags)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return ConfocalPhotons(path=path, counts=image, spots=spots, pitch_m=pitch, bin_s=bin_s, sync_hz=sync_hz,
                           time_origins_s=t0, origin_m=origin, scene=scene)
