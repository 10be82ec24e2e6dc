"""What the backprojection consumes: the usable pixels, optional downsampling, checked images.

Downsampling (the coarse pass and the ``fast`` preset use it):

* pixels: the usable pixels (those free of the calibration spot) are split into runs of adjacent
  pixels and each run into groups of ``pixel_factor``; a group's counts are summed and its wall point
  is the mean of its members' wall points (the camera line is straight, so that is the group centre);
* time: groups of ``time_factor`` bins are summed; the bin width grows by the factor, ``time_start``
  stays, and a last, partial group is padded with zeros (the window does not grow into measured data).

Counts are summed, not averaged, so the heatmap's scale does not depend on the factors' remainders.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError, ReconstructionError
from nlos_lab.geometry import Setup


class NonFiniteDataError(ReconstructionError, ValueError):
    """An image or calibration value holds NaN or Inf."""


def check_factor(name: str, value) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise InvalidParameterError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class PixelGroups:
    """Which original pixels make up each (grouped) pixel, and the groups' wall points."""

    members: tuple[np.ndarray, ...]
    wall_points: np.ndarray      # (P', 3) m
    r4: np.ndarray               # (P',) m, |w − C|

    @property
    def n_groups(self) -> int:
        return len(self.members)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """(P, T) image → (P', T) summed over each group's members (float64)."""
        out = np.empty((self.n_groups, image.shape[1]), dtype=np.float64)
        for g, idx in enumerate(self.members):
            out[g] = image[idx].sum(axis=0, dtype=np.float64)
        return out


def pixel_groups(setup: Setup, usable: np.ndarray | None, factor: int) -> PixelGroups:
    """Group the usable pixels (runs of adjacent usable pixels, ``factor`` at a time)."""
    factor = check_factor("pixel downsampling factor", factor)
    n_pix = setup.n_pixels
    mask = np.ones(n_pix, dtype=bool) if usable is None else np.asarray(usable, dtype=bool)
    if mask.shape != (n_pix,):
        raise InvalidParameterError(f"usable-pixel mask has shape {mask.shape}, expected ({n_pix},)")
    if not mask.any():
        raise ReconstructionError("no usable pixel: the calibration spot covers every pixel")
    members = []
    idx = np.flatnonzero(mask)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1)
    for run in runs:
        for start in range(0, len(run), factor):
            members.append(run[start:start + factor])
    points = np.array([setup.wall_pixels[m].mean(axis=0) for m in members])
    r4 = np.linalg.norm(points - setup.camera_origin, axis=1)
    return PixelGroups(members=tuple(members), wall_points=points, r4=r4)


def downsample_time(image: np.ndarray, factor: int) -> np.ndarray:
    """(P, T) → (P, ceil(T / factor)), summing groups of ``factor`` bins (last group zero-padded)."""
    if factor == 1:
        return image
    p, t = image.shape
    t_out = -(-t // factor)
    padded = np.zeros((p, t_out * factor), dtype=image.dtype)
    padded[:, :t] = image
    return padded.reshape(p, t_out, factor).sum(axis=2)


def check_image(position: int, image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Raise a clear error unless ``image`` has ``shape`` and only finite values."""
    img = np.asarray(image)
    if img.shape != tuple(shape):
        raise InvalidParameterError(
            f"image of laser position {position} has shape {img.shape}, expected (pixels, bins) = {shape}")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        bad = np.argwhere(~np.isfinite(img))[0]
        raise NonFiniteDataError(
            f"image of laser position {position} holds a non-finite value ({img[tuple(bad)]}) at pixel "
            f"{int(bad[0])}, bin {int(bad[1])}; NaN/Inf cannot be backprojected")
    return img


def check_jitter(position: int, jitter_s: float) -> float:
    value = float(jitter_s)
    if not np.isfinite(value):
        raise NonFiniteDataError(
            f"jitter of laser position {position} is {value}; an acquired position needs a finite jitter (s)")
    return value


def check_batch(positions, images, jitter_s, what: str = "laser position") -> tuple[list[int], list[float]]:
    """Positions (as ints, each once), with as many images and jitters; the jitters as a list."""
    positions = [int(i) for i in positions]
    if len(set(positions)) != len(positions):
        raise InvalidParameterError(f"the same {what} is listed twice")
    jitter_s = list(jitter_s)
    if len(images) != len(positions) or len(jitter_s) != len(positions):
        raise InvalidParameterError("positions, images and jitter_s must have the same length")
    return positions, jitter_s
