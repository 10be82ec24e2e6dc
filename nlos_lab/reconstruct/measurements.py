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

import math
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError, NonFiniteDataError, ReconstructionError
from nlos_lab.geometry import Setup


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


BIN_OFFSET_LIMIT = 2.0**23
"""Largest |bin offset| a kernel may compute: the kernels hold offsets in float32, floor them to integer
window starts and rebase them (``a − ⌊min a⌋``); below 2²³ every integer part is exact in float32 with a
bit to spare for the sum of two offsets, and the indices stay far inside int32."""


def _grid_corners(grid) -> np.ndarray:
    """The 8 corner voxel centres (m): every voxel centre lies in their convex hull."""
    last = np.asarray(grid.shape, dtype=np.float64) - 1
    steps = np.asarray(grid.voxel_size, dtype=np.float64)[:, None] * np.asarray(grid.axes, dtype=np.float64)
    corners = [grid.origin + np.array([a, b, c]) @ steps
               for a in (0, last[0]) for b in (0, last[1]) for c in (0, last[2])]
    return np.asarray(corners)


def check_bin_offsets(grid, laser_spots, r1, jitter_s, pixels, r4, time_start_s: float, time_bin_s: float) -> float:
    """Refuse (ReconstructionError) geometry and timing whose bin offsets a kernel could not represent.

    Every kernel computes, per voxel s, laser i and pixel j, the fractional bin
    x = (D/c + jitter_i − time_start)/time_bin − 0.5 with D = r1_i + |L_i − s| + |s − w_j| + r4_j, split in
    float32 terms. A distance to a point is convex, so over the grid's voxel centres it is largest at a
    corner: |x| ≤ (D_max/c + max|jitter| + |time_start|)/time_bin + 2 with D_max from the 8 corners. Returns
    that bound (bins); above :data:`BIN_OFFSET_LIMIT` (or non-finite) the offsets would lose their integer
    parts or overflow to Inf — which the kernels' window and index arithmetic cannot survive — so it is
    refused here, before any kernel runs.
    """
    from nlos_lab.geometry import C_M_PER_S

    values = [np.asarray(v, dtype=np.float64).reshape(-1) for v in (laser_spots, r1, jitter_s, pixels, r4)]
    dt = float(time_bin_s)
    if not all(np.all(np.isfinite(v)) for v in values) or not (math.isfinite(dt) and dt > 0) \
            or not math.isfinite(float(time_start_s)):
        raise ReconstructionError("the geometry or time axis handed to the backprojection holds a non-finite value "
                                  "(or a time bin that is not positive); nothing can be backprojected")
    lasers = np.asarray(laser_spots, dtype=np.float64).reshape(-1, 3)
    pix = np.asarray(pixels, dtype=np.float64).reshape(-1, 3)
    if len(lasers) == 0 or len(pix) == 0:
        return 0.0
    corners = _grid_corners(grid)
    r2 = float(np.max(np.linalg.norm(corners[:, None, :] - lasers[None, :, :], axis=2)))
    r3 = float(np.max(np.linalg.norm(corners[:, None, :] - pix[None, :, :], axis=2)))
    d_max = float(np.max(values[1])) + r2 + r3 + float(np.max(values[4]))
    jit = float(np.max(np.abs(values[2]))) if values[2].size else 0.0
    bound = (d_max / C_M_PER_S + jit + abs(float(time_start_s))) / dt + 2.0
    if not bound <= BIN_OFFSET_LIMIT:
        raise ReconstructionError(
            f"the bin offsets of paths through this grid reach {bound:.3g} time bins of {dt:.3g} s, more than the "
            f"{BIN_OFFSET_LIMIT:.3g} bins the kernels represent exactly; check the scan's time bin and time start "
            "and the grid (a smaller box, or coarser time bins via --downsample)")
    return bound
