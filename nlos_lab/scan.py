"""The in-memory scan: geometry, raw streak images and the calibration that corrects them on read.

Raw counts are never modified here; :meth:`Scan.corrected_images` returns corrected copies, made by
:class:`FrameCorrection`, the one frame correction of the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nlos_lab.errors import InvalidParameterError, MalformedItemError
from nlos_lab.geometry import Setup

EVENT_DTYPE = np.dtype([
    ("time", "S32"),        # ISO-8601 UTC time of the event
    ("position", "<i4"),    # laser position index, -1 for scan-wide events
    ("kind", "S16"),        # reference | accepted | rejected | retake | recalibrate | fault | note
    ("reason", "S128"),     # human-readable reason
    ("jitter_s", "<f8"),    # measured calibration-spot time offset (s), NaN if not measured
    ("power", "<f8"),       # measured relative laser power, NaN if not measured
])


LAYOUTS = ("product", "paired")
"""Scan layouts: the streak product (every pixel for every laser position) or paired measurements."""


@dataclass(frozen=True)
class CalibrationSpot:
    """The calibration spot: a direct reflection at a known wall point inside the camera's view.

    ``pixel`` is the centre pixel it lands on, ``half_width_px`` how many pixels either side it
    covers (reconstruction ignores those pixels), ``time_s`` its nominal arrival time (the reference),
    ``counts`` its nominal integrated counts at reference power.
    """

    pixel: int
    half_width_px: int
    time_s: float
    counts: float
    wall_point: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def pixel_slice(self, n_pixels: int) -> slice:
        return slice(max(0, self.pixel - self.half_width_px), min(n_pixels, self.pixel + self.half_width_px + 1))

    def pixel_mask(self, n_pixels: int) -> np.ndarray:
        """Boolean (P,) mask, True for pixels that the spot does NOT cover (usable for reconstruction)."""
        mask = np.ones(n_pixels, dtype=bool)
        mask[self.pixel_slice(n_pixels)] = False
        return mask


@dataclass
class GroundTruth:
    scene: str
    points: np.ndarray
    normals: np.ndarray
    jitter_s: np.ndarray | None = None   # injected jitter (simulated scans), (N,) s
    power: np.ndarray | None = None      # injected power drift, (N,)


@dataclass
class Scan:
    """A (possibly partial) scan: ``images`` (N, P, T) raw counts, time last."""

    setup: Setup
    images: np.ndarray
    acquired: np.ndarray
    jitter_s: np.ndarray
    power: np.ndarray
    background: np.ndarray | None = None
    flat_field: np.ndarray | None = None
    time_axis_s: np.ndarray | None = None
    events: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=EVENT_DTYPE))
    calibration_spot: CalibrationSpot | None = None
    ground_truth: GroundTruth | None = None
    protocol: str = ""
    created: str = ""
    software_version: str = ""
    # paired captures: "product" = every pixel for every laser position, images (N, P, T);
    # "paired" = measurement i is (laser spot L_i, sensor spot setup.wall_pixels[i]), images (N, 1, T)
    layout: str = "product"

    def __post_init__(self):
        n, p, t = self.setup.n_positions, self.setup.n_pixels, self.setup.n_bins
        # --- paired layout ---
        if self.layout not in LAYOUTS:
            raise MalformedItemError(f"scan layout {self.layout!r} is unknown; allowed: {', '.join(LAYOUTS)}")
        if self.layout == "paired":
            if p != n:
                raise MalformedItemError(
                    f"a paired scan needs one sensor spot per laser spot, got {n} laser spots and {p} sensor spots")
            p = 1
        # --- end of the paired layout ---
        if self.images.shape != (n, p, t):
            raise MalformedItemError(
                f"images have shape {self.images.shape}, the geometry needs (N={n}, P={p}, T={t})")
        for name, arr in (("acquired", self.acquired), ("jitter_s", self.jitter_s), ("power", self.power)):
            if np.shape(arr) != (n,):
                raise MalformedItemError(f"{name} has shape {np.shape(arr)}, expected ({n},)")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.images.shape)

    @property
    def is_paired(self) -> bool:
        """True for a paired capture: one sensor spot per laser spot, images (N, 1, T)."""
        return self.layout == "paired"

    def usable_pixels(self) -> np.ndarray:
        """Boolean (P,) mask of pixels free of the calibration spot."""
        if self.calibration_spot is None:
            return np.ones(self.setup.n_pixels, dtype=bool)
        return self.calibration_spot.pixel_mask(self.setup.n_pixels)

    @property
    def frame_correction(self) -> FrameCorrection:
        """The correction this scan's frames get on read (its background, flat field and time axis)."""
        return FrameCorrection(self.background, self.flat_field, self.time_axis_s, self.setup.window.bin_centres_s())

    def corrected_image(self, i: int, *, resample_time_axis: bool = True) -> np.ndarray:
        """Position ``i`` corrected by :attr:`frame_correction`: (raw − background) / flat_field / power,
        float32 (P, T), on the linear time axis (see :class:`FrameCorrection`)."""
        if not 0 <= i < self.setup.n_positions:
            raise InvalidParameterError(f"position {i} is outside 0..{self.setup.n_positions - 1}")
        return self.frame_correction.apply(self.images[i], self.power[i], resample_time_axis=resample_time_axis)

    def corrected_images(self, *, resample_time_axis: bool = True) -> np.ndarray:
        """All positions corrected (see :meth:`corrected_image`), float32 (N, P, T); unacquired are 0."""
        out = np.zeros(self.images.shape, dtype=np.float32)
        correction = self.frame_correction
        for i in np.flatnonzero(self.acquired):
            out[i] = correction.apply(self.images[i], self.power[i], resample_time_axis=resample_time_axis)
        return out


@dataclass(frozen=True, eq=False)
class FrameCorrection:
    """How a recorded frame becomes a corrected one: the scan file's ``/calibration`` applied on read.

    The one implementation of the correction, used by :meth:`Scan.corrected_image` (every reconstruction of a
    file) and by the sequencer for the frames it hands to the live reconstruction, built there from the very
    file it writes, so that a live and a final reconstruction of the same frames see the same numbers.

    ``background`` (P, T) counts (the dark frame) and ``flat_field`` (P, T) (relative gain of the streak tube
    per pixel and bin) may be None; ``time_axis_s`` (T,) s is the centre time of each recorded row when the
    camera's sweep is not linear (None: the rows are already the linear bins), and ``linear_centres_s`` (T,) s
    the centres of the linear bins of the scan's time window, onto which such rows are resampled.
    """

    background: np.ndarray | None
    flat_field: np.ndarray | None
    time_axis_s: np.ndarray | None
    linear_centres_s: np.ndarray

    def apply(self, raw: np.ndarray, power: float, *, resample_time_axis: bool = True) -> np.ndarray:
        """(raw − background) / flat_field / power in float32, in that order, (P, T); then resampled onto the
        linear time axis (unless ``resample_time_axis`` is False). A power that is not a positive finite number
        (an unacquired position) is not divided out. Jitter is not applied here: it is a time offset, applied
        with sub-bin accuracy by the reconstruction. ``raw`` is never modified."""
        img = np.array(raw, dtype=np.float32)
        if self.background is not None:
            img -= self.background
        if self.flat_field is not None:
            img /= self.flat_field
        power = float(power)
        if power > 0 and np.isfinite(power):
            img /= np.float32(power)
        if resample_time_axis and self.time_axis_s is not None:
            img = resample_to_linear_axis(img, self.time_axis_s, self.linear_centres_s)
        return img


def resample_to_linear_axis(img: np.ndarray, axis_s: np.ndarray, linear_s: np.ndarray) -> np.ndarray:
    """Resample (P, T) rows sampled at centre times ``axis_s`` onto ``linear_s`` (linear interpolation,
    zero outside), conserving counts per unit time."""
    axis_s = np.asarray(axis_s, dtype=np.float64)
    if np.any(np.diff(axis_s) <= 0):
        raise MalformedItemError("time_axis must be strictly increasing")
    # counts per bin -> density, interpolate, back to counts per linear bin
    widths = np.gradient(axis_s)
    lin_width = float(linear_s[1] - linear_s[0]) if len(linear_s) > 1 else float(widths[0])
    out = np.empty((img.shape[0], len(linear_s)), dtype=np.float32)
    for j in range(img.shape[0]):
        out[j] = np.interp(linear_s, axis_s, img[j] / widths, left=0.0, right=0.0) * lin_width
    return out
