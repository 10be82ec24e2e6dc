"""Bench descriptions: the measured visible geometry of a real (or simulated) bench, as TOML.

A scan on real devices needs what the devices cannot tell: where the laser and camera origins are, which
wall point each camera pixel sees, when the sweep opens with zero trigger delay, and where the
calibration spot lands. ``nlos-lab sim-devices --write-bench FILE`` writes the simulated rig's.

    laser_origin_m = [x, y, z]        camera_origin_m = [x, y, z]       wall_normal = [0, 0, 1]
    wall_pixels_m = [[x, y, z], ...]  (one per camera pixel)           time_origin_s = 5.5e-9
    fwhm_s = 15e-12                   dark_counts_per_bin = 0.5 (optional)
    [calibration_spot] pixel, half_width_px, time_s, counts, wall_point_m
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_FWHM_S, Setup, TimeWindow
from nlos_lab.scan import CalibrationSpot

_KEYS = {"laser_origin_m", "camera_origin_m", "wall_normal", "wall_pixels_m", "time_origin_s", "fwhm_s",
         "dark_counts_per_bin", "calibration_spot"}
_SPOT_KEYS = {"pixel", "half_width_px", "time_s", "counts", "wall_point_m"}


@dataclass(frozen=True)
class BenchDescription:
    geometry: Setup
    time_origin_s: float
    calibration_spot: CalibrationSpot
    dark_counts_per_bin: float | None = None


def _fmt(v) -> str:
    return repr(float(v))


def write_bench_description(path, geometry: Setup, time_origin_s: float, spot: CalibrationSpot,
                            dark_counts_per_bin: float | None = None) -> Path:
    vec = lambda a: "[" + ", ".join(_fmt(x) for x in a) + "]"  # noqa: E731
    lines = ["# nlos-lab bench description (metres, seconds)",
             f"laser_origin_m = {vec(geometry.laser_origin)}", f"camera_origin_m = {vec(geometry.camera_origin)}",
             f"wall_normal = {vec(geometry.wall_normal)}", f"time_origin_s = {_fmt(time_origin_s)}",
             f"fwhm_s = {_fmt(geometry.fwhm_s)}"]
    if dark_counts_per_bin is not None:
        lines.append(f"dark_counts_per_bin = {_fmt(dark_counts_per_bin)}")
    lines.append("wall_pixels_m = [\n" + ",\n".join("  " + vec(p) for p in geometry.wall_pixels) + "\n]")
    lines += ["", "[calibration_spot]", f"pixel = {int(spot.pixel)}", f"half_width_px = {int(spot.half_width_px)}",
              f"time_s = {_fmt(spot.time_s)}", f"counts = {_fmt(spot.counts)}",
              f"wall_point_m = {vec(spot.wall_point)}"]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def _vec(data, key, shape):
    try:
        arr = np.asarray(data[key], dtype=np.float64)
    except KeyError:
        raise InvalidParameterError(f"bench description: missing {key}") from None
    except (TypeError, ValueError) as err:
        raise InvalidParameterError(f"bench description: {key} must be numbers: {err}") from err
    if (shape[0] is not None and arr.shape != shape) or arr.ndim != len(shape) or not np.all(np.isfinite(arr)):
        raise InvalidParameterError(f"bench description: {key} must be finite with shape {shape}, got {arr.shape}")
    return arr


def load_bench_description(path) -> BenchDescription:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InvalidParameterError(f"bench description {str(path)!r} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InvalidParameterError(f"bench description {path}: {err}") from err
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise InvalidParameterError(f"bench description {path}: unknown key {unknown[0]!r}; allowed: "
                                    f"{', '.join(sorted(_KEYS))}")
    pixels = _vec(data, "wall_pixels_m", (None, 3))
    t0 = data.get("time_origin_s")
    if not isinstance(t0, int | float) or not math.isfinite(t0):
        raise InvalidParameterError(f"bench description {path}: time_origin_s must be a number of seconds")
    spot = data.get("calibration_spot")
    if not isinstance(spot, dict) or set(spot) != _SPOT_KEYS:
        raise InvalidParameterError(f"bench description {path}: [calibration_spot] needs exactly "
                                    f"{', '.join(sorted(_SPOT_KEYS))}")
    geometry = Setup(_vec(data, "laser_origin_m", (3,)), _vec(data, "camera_origin_m", (3,)), pixels,
                     pixels[:1], _vec(data, "wall_normal", (3,)), TimeWindow(float(t0), 1e-12, 1),
                     fwhm_s=float(data.get("fwhm_s", DEFAULT_FWHM_S)))
    cal = CalibrationSpot(int(spot["pixel"]), int(spot["half_width_px"]), float(spot["time_s"]),
                          float(spot["counts"]), tuple(float(x) for x in _vec(spot, "wall_point_m", (3,))))
    dark = data.get("dark_counts_per_bin")
    return BenchDescription(geometry, float(t0), cal, None if dark is None else float(dark))
