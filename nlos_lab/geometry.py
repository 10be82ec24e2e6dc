"""Bench geometry: laser, camera, relay wall, laser spots, path lengths and the time-bin mapping.

World frame (see ARCHITECTURE.md): the diffuse relay wall is the plane z = 0 and +z points into the
hidden space. The laser origin B, the camera origin C and the hidden scene are all at z > 0.

A photon leaves B at t = 0, hits the wall at laser spot L, a hidden point s, the wall at the point w
that a camera pixel sees, and reaches C. Its path length is

    D = r1 + r2 + r3 + r4 = |B - L| + |L - s| + |s - w| + |w - C|

and it lands in time bin k = floor((D / c - time_start_s) / time_bin_s).

Everything here is in SI units: metres and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from nlos_lab.errors import GeometryError, InvalidParameterError

C_M_PER_S = 299_792_458.0
"""Speed of light in vacuum, m/s (air changes paths by ~0.03 %, below our calibration accuracy)."""

FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))

# The paper's bench (Velten et al. 2012): a 25 cm wide, 40 cm high wall, a 672-pixel streak camera
# line, ~60 laser positions, 512 bins of 2 ps, 15 ps FWHM time response.
DEFAULT_WALL_WIDTH_M = 0.25
DEFAULT_WALL_HEIGHT_M = 0.40
DEFAULT_PIXELS = 672
DEFAULT_BINS = 512
DEFAULT_TIME_BIN_S = 2e-12
DEFAULT_FWHM_S = 15e-12
DEFAULT_POSITIONS = 60
DEFAULT_CAMERA_LINE_LENGTH_M = 0.20
DEFAULT_LASER_ORIGIN_M = (0.08, 0.0, 0.58)
DEFAULT_CAMERA_ORIGIN_M = (-0.08, 0.0, 0.58)

# The simulated rig's defaults, the one home every face reads them from (the rig, the bench opener, the
# command line's options, the simulators' firmware, the window): the paper's camera above (DEFAULT_PIXELS x
# DEFAULT_BINS), the scene it hides when none is named and the seed of its noise draws.
DEFAULT_SCENE = "patch"
DEFAULT_SEED = 0
MAX_SEED = 2**63 - 1
"""Seeds are recorded in scan files as 64-bit integers; numpy's generators take any non-negative integer."""


def _as_vec3(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise GeometryError(f"{name} must be a 3-vector in metres, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _as_points(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise GeometryError(f"{name} must be an (n, 3) array of points in metres with n >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.all(np.isfinite(arr), axis=1))[0, 0])
        raise GeometryError(f"{name} must be finite; row {bad} is {arr[bad].tolist()}")
    return arr


@dataclass(frozen=True)
class TimeWindow:
    """The camera's time axis: ``n_bins`` bins of ``time_bin_s``, bin 0 starting at ``time_start_s``.

    ``time_start_s`` is the arrival time (since the pulse left the laser origin) of the left edge of bin 0.
    """

    time_start_s: float
    time_bin_s: float
    n_bins: int

    def __post_init__(self):
        if not math.isfinite(self.time_start_s):
            raise GeometryError(f"time_start_s must be finite, got {self.time_start_s}")
        if not (math.isfinite(self.time_bin_s) and self.time_bin_s > 0):
            raise GeometryError(f"time_bin_s must be a positive number of seconds, got {self.time_bin_s}")
        if int(self.n_bins) != self.n_bins or self.n_bins < 1:
            raise GeometryError(f"n_bins must be a positive integer, got {self.n_bins}")

    @property
    def time_end_s(self) -> float:
        return self.time_start_s + self.n_bins * self.time_bin_s

    @property
    def path_range_m(self) -> tuple[float, float]:
        """The range of total path lengths D (m) that land inside the window."""
        return self.time_start_s * C_M_PER_S, self.time_end_s * C_M_PER_S

    def bin_of_path(self, path_m):
        """Time bin index for path length(s) D in metres: floor((D/c - time_start) / time_bin).

        Returns an integer array (or int); values outside [0, n_bins) mean outside the window.
        """
        k = np.floor((np.asarray(path_m, dtype=np.float64) / C_M_PER_S - self.time_start_s) / self.time_bin_s)
        return k.astype(np.int64)

    def bin_centres_s(self) -> np.ndarray:
        return self.time_start_s + (np.arange(self.n_bins) + 0.5) * self.time_bin_s


@dataclass(frozen=True)
class Setup:
    """The visible geometry of the bench and the camera's time window.

    Attributes (SI units):
        laser_origin: B, (3,) m
        camera_origin: C, (3,) m
        wall_pixels: w_j, (P, 3) m, the wall point that camera pixel j sees
        laser_spots: L_i, (N, 3) m, the wall point of laser position i
        wall_normal: (3,) unit normal of the wall, pointing into the hidden space
        window: the time axis
        fwhm_s: full width at half maximum of the camera's (Gaussian) time response
    """

    laser_origin: np.ndarray
    camera_origin: np.ndarray
    wall_pixels: np.ndarray
    laser_spots: np.ndarray
    wall_normal: np.ndarray
    window: TimeWindow
    fwhm_s: float = DEFAULT_FWHM_S
    wall_size_m: tuple[float, float] = field(default=(DEFAULT_WALL_WIDTH_M, DEFAULT_WALL_HEIGHT_M))

    def __post_init__(self):
        object.__setattr__(self, "laser_origin", _as_vec3("laser_origin", self.laser_origin))
        object.__setattr__(self, "camera_origin", _as_vec3("camera_origin", self.camera_origin))
        object.__setattr__(self, "wall_pixels", _as_points("wall_pixels", self.wall_pixels))
        object.__setattr__(self, "laser_spots", _as_points("laser_spots", self.laser_spots))
        n = _as_vec3("wall_normal", self.wall_normal)
        norm = float(np.linalg.norm(n))
        if not abs(norm - 1.0) < 1e-6:
            raise GeometryError(f"wall_normal must be a unit vector, its length is {norm}")
        object.__setattr__(self, "wall_normal", n)
        if not (math.isfinite(self.fwhm_s) and self.fwhm_s > 0):
            raise GeometryError(f"fwhm_s must be a positive number of seconds, got {self.fwhm_s}")

    # sizes -------------------------------------------------------------------------------------------
    @property
    def n_positions(self) -> int:
        return int(self.laser_spots.shape[0])

    @property
    def n_pixels(self) -> int:
        return int(self.wall_pixels.shape[0])

    @property
    def n_bins(self) -> int:
        return int(self.window.n_bins)

    @property
    def time_start_s(self) -> float:
        return self.window.time_start_s

    @property
    def time_bin_s(self) -> float:
        return self.window.time_bin_s

    @property
    def sigma_s(self) -> float:
        """Standard deviation of the Gaussian time response, s."""
        return self.fwhm_s * FWHM_TO_SIGMA

    # path lengths -------------------------------------------------------------------------------------
    def r1(self) -> np.ndarray:
        """|B - L_i| for every laser position, (N,) m."""
        return np.linalg.norm(self.laser_spots - self.laser_origin, axis=1)

    def r4(self) -> np.ndarray:
        """|w_j - C| for every pixel, (P,) m."""
        return np.linalg.norm(self.wall_pixels - self.camera_origin, axis=1)

    def path_lengths(self, point) -> np.ndarray:
        """Total path D (m) through hidden point ``point`` for every (laser position, pixel): (N, P)."""
        s = _as_vec3("point", point)
        r2 = np.linalg.norm(self.laser_spots - s, axis=1)
        r3 = np.linalg.norm(self.wall_pixels - s, axis=1)
        return (self.r1() + r2)[:, None] + (r3 + self.r4())[None, :]

    def path_range(self, points) -> tuple[float, float]:
        """Smallest and largest total path (m) over the given hidden points and every (L, w) pair."""
        pts = _as_points("points", points)
        lo, hi = math.inf, -math.inf
        r1, r4 = self.r1(), self.r4()
        for chunk in np.array_split(pts, max(1, len(pts) // 2048)):
            r2 = np.linalg.norm(self.laser_spots[None, :, :] - chunk[:, None, :], axis=2) + r1
            r3 = np.linalg.norm(self.wall_pixels[None, :, :] - chunk[:, None, :], axis=2) + r4
            lo = min(lo, float((r2.min(axis=1) + r3.min(axis=1)).min()))
            hi = max(hi, float((r2.max(axis=1) + r3.max(axis=1)).max()))
        return lo, hi

    def with_window(self, window: TimeWindow) -> Setup:
        return replace(self, window=window)

    def subset(self, positions=None, pixels=None) -> Setup:
        """The same bench with only some laser positions and/or pixels (index arrays or slices)."""
        spots = self.laser_spots if positions is None else self.laser_spots[positions]
        pix = self.wall_pixels if pixels is None else self.wall_pixels[pixels]
        return replace(self, laser_spots=np.atleast_2d(spots), wall_pixels=np.atleast_2d(pix))


def camera_line(n_pixels: int = DEFAULT_PIXELS, length_m: float = DEFAULT_CAMERA_LINE_LENGTH_M,
                centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The wall points seen by a streak camera's pixel line: ``n_pixels`` points along x, (P, 3) m.

    The line is horizontal (along x), centred on ``centre``; pixel j sees the centre of its segment.
    """
    if int(n_pixels) != n_pixels or n_pixels < 1:
        raise InvalidParameterError(f"n_pixels must be a positive integer, got {n_pixels}")
    if not (math.isfinite(length_m) and length_m > 0):
        raise InvalidParameterError(f"camera line length must be positive (m), got {length_m}")
    c = _as_vec3("centre", centre)
    pitch = length_m / n_pixels
    x = (np.arange(n_pixels) + 0.5) * pitch - length_m / 2
    pts = np.zeros((int(n_pixels), 3))
    pts[:, 0] = x
    return pts + c


def laser_spot_pattern(n_positions: int = DEFAULT_POSITIONS, n_lines: int = 4,
                       line_span_m: float = 0.18, gap_m: float = 0.03, reach_m: float = 0.18) -> np.ndarray:
    """Laser spots in ``n_lines`` vertical lines (perpendicular to the camera line), (N, 3) m.

    The lines sit at x evenly spread over ±``line_span_m``/2; along each line the spots lie above and
    below the camera line (y = 0), at ``gap_m`` ≤ |y| ≤ ``reach_m``, so no single-bounce light from a
    laser spot enters the camera. Positions are distributed over the lines as evenly as possible.
    """
    if int(n_positions) != n_positions or n_positions < 1:
        raise InvalidParameterError(f"n_positions must be a positive integer, got {n_positions}")
    if int(n_lines) != n_lines or n_lines < 1:
        raise InvalidParameterError(f"n_lines must be a positive integer, got {n_lines}")
    if not (0 < gap_m < reach_m):
        raise InvalidParameterError(f"need 0 < gap_m < reach_m, got gap_m={gap_m}, reach_m={reach_m}")
    n_lines = min(int(n_lines), int(n_positions))
    xs = np.linspace(-line_span_m / 2, line_span_m / 2, n_lines) if n_lines > 1 else np.array([0.0])
    counts = np.full(n_lines, n_positions // n_lines)
    counts[: n_positions % n_lines] += 1
    spots = []
    for x, count in zip(xs, counts, strict=True):
        if count == 0:
            continue
        n_above = (count + 1) // 2
        n_below = count - n_above
        for n_side, sign in ((n_above, 1.0), (n_below, -1.0)):
            if n_side == 0:
                continue
            ys = np.linspace(gap_m, reach_m, n_side) if n_side > 1 else np.array([(gap_m + reach_m) / 2])
            for y in ys:
                spots.append((x, sign * y, 0.0))
    return np.asarray(spots, dtype=np.float64)


def default_setup(n_positions: int = DEFAULT_POSITIONS, n_pixels: int = DEFAULT_PIXELS,
                  n_bins: int = DEFAULT_BINS, time_bin_s: float = DEFAULT_TIME_BIN_S,
                  time_start_s: float | None = None, fwhm_s: float = DEFAULT_FWHM_S) -> Setup:
    """The paper's bench with a time window placed for a scene about 25 cm in front of the wall.

    ``time_start_s`` defaults to the window that holds the returns of the paper's hidden volume
    (points between 15 and 35 cm from the wall, on axis); use :func:`fit_time_window` to place the
    window on a given scene.
    """
    setup = Setup(
        laser_origin=np.array(DEFAULT_LASER_ORIGIN_M),
        camera_origin=np.array(DEFAULT_CAMERA_ORIGIN_M),
        wall_pixels=camera_line(n_pixels),
        laser_spots=laser_spot_pattern(n_positions),
        wall_normal=np.array([0.0, 0.0, 1.0]),
        window=TimeWindow(0.0, time_bin_s, n_bins),
        fwhm_s=fwhm_s,
    )
    if time_start_s is None:
        probe = np.array([[0.0, 0.0, 0.25]])
        lo, _ = setup.path_range(probe)
        time_start_s = lo / C_M_PER_S - 44 * time_bin_s
    return setup.with_window(TimeWindow(float(time_start_s), time_bin_s, n_bins))


def fit_time_window(setup: Setup, points, margin_bins: int = 44) -> tuple[Setup, bool]:
    """Place the time window so that the returns of ``points`` start ``margin_bins`` after bin 0.

    Returns the new setup and whether every return fits inside the window (the latest arrival plus
    three time-response widths before the window's end). The first ``margin_bins`` bins leave room
    for the calibration spot and the rising edge of the time response.
    """
    lo, hi = setup.path_range(points)
    t0 = lo / C_M_PER_S - margin_bins * setup.time_bin_s
    window = TimeWindow(t0, setup.time_bin_s, setup.n_bins)
    fits = hi / C_M_PER_S + 3 * setup.fwhm_s <= window.time_end_s
    return setup.with_window(window), bool(fits)
