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

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_FWHM_S, Setup, TimeWindow
from nlos_lab.io import reader_limits as L
from nlos_lab.scan import CalibrationSpot

_KEYS = {"laser_origin_m", "camera_origin_m", "wall_normal", "wall_pixels_m", "time_origin_s", "fwhm_s",
         "dark_counts_per_bin", "calibration_spot"}
_SPOT_KEYS = {"pixel", "half_width_px", "time_s", "counts", "wall_point_m"}


@dataclass(frozen=True)
class BenchDescription:
    """What a real bench's devices cannot tell: its visible geometry, time origin and calibration spot."""

    geometry: Setup
    time_origin_s: float
    calibration_spot: CalibrationSpot
    dark_counts_per_bin: float | None = None
    source: str = ""          # where it came from, in words (shown by the GUI)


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


def _nested_numbers(value, key: str, origin: str):
    """A TOML number or (nested) list of numbers as floats; booleans, strings and tables are refused."""
    if isinstance(value, bool) or isinstance(value, str | dict) or value is None:
        shown = repr(value)[:40]
        raise InvalidParameterError(f"bench description {origin}: {key} holds {shown}; expected numbers")
    if isinstance(value, list):
        return [_nested_numbers(v, key, origin) for v in value]
    if not isinstance(value, int | float):
        raise InvalidParameterError(f"bench description {origin}: {key} holds {value!r}; expected numbers")
    return float(value)


def _vec(data, key, shape, origin: str = ""):
    if key not in data:
        raise InvalidParameterError(f"bench description {origin}: missing {key}")
    raw = _nested_numbers(data[key], key, origin)
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except ValueError:            # ragged lists
        raise InvalidParameterError(f"bench description {origin}: {key} must be a regular array of shape "
                                    f"{shape}") from None
    if (shape[0] is not None and arr.shape != shape) or arr.ndim != len(shape) or \
            (len(shape) == 2 and arr.shape[1] != shape[1]):
        raise InvalidParameterError(f"bench description {origin}: {key} must have shape "
                                    f"{tuple('n' if d is None else d for d in shape)}, got {arr.shape}")
    L.check_points(InvalidParameterError, key, arr, origin=f"bench description {origin}")
    return arr


def _number(table, key: str, origin: str, *, lo=None, hi=None, integer: bool = False, default=None, why: str = ""):
    """One TOML number (an integer with ``integer``) within [lo, hi]; bool, text and NaN refused."""
    if key not in table:
        if default is None:
            raise InvalidParameterError(f"bench description {origin}: missing {key}")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidParameterError(f"bench description {origin}: {key} = {value!r} must be "
                                    f"{'an integer' if integer else 'a number'}")
    if integer and not isinstance(value, int):
        raise InvalidParameterError(f"bench description {origin}: {key} = {value!r} must be an integer")
    L.check_range(InvalidParameterError, key, float(value), lo, hi, origin=f"bench description {origin}", why=why)
    return int(value) if integer else float(value)


def load_bench_description(path) -> BenchDescription:
    """Read and validate a bench description (TOML): every value typed, finite and in range
    (docs/formats.md, "What the reader accepts"); one InvalidParameterError line otherwise."""
    try:
        path = Path(path)
        text = path.read_text()
        data = tomllib.loads(text)
    except FileNotFoundError:
        raise InvalidParameterError(f"bench description {str(path)!r} does not exist") from None
    except (OSError, ValueError, UnicodeDecodeError) as err:     # TOMLDecodeError is a ValueError, as is a NUL
        raise InvalidParameterError(f"bench description {str(path)!r}: {' '.join(str(err).split())[:160]}") \
            from err
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise InvalidParameterError(f"bench description {path}: unknown key {unknown[0]!r}; allowed: "
                                    f"{', '.join(sorted(_KEYS))}")
    pixels = _vec(data, "wall_pixels_m", (None, 3), path)
    L.check_count(InvalidParameterError, "wall_pixels_m: number of pixels", len(pixels), L.MAX_PIXELS,
                  origin=f"bench description {path}")
    t0 = _number(data, "time_origin_s", path, lo=-L.TIME_START_LIMIT_S, hi=L.TIME_START_LIMIT_S,
                 why="seconds since the pulse left the laser")
    fwhm = _number(data, "fwhm_s", path, lo=L.FWHM_S[0], hi=L.FWHM_S[1], default=DEFAULT_FWHM_S)
    spot = data.get("calibration_spot")
    if not isinstance(spot, dict) or set(spot) != _SPOT_KEYS:
        raise InvalidParameterError(f"bench description {path}: [calibration_spot] needs exactly "
                                    f"{', '.join(sorted(_SPOT_KEYS))}")
    n_pix = len(pixels)
    where = f"{path} [calibration_spot]"
    pixel = _number(spot, "pixel", where, lo=0, hi=n_pix - 1, integer=True,
                    why=f"a pixel of the {n_pix} in wall_pixels_m, so the spot can be masked")
    half = _number(spot, "half_width_px", where, lo=0, hi=n_pix - 1, integer=True)
    time_s = _number(spot, "time_s", where, lo=-L.TIME_START_LIMIT_S, hi=L.TIME_START_LIMIT_S)
    counts = _number(spot, "counts", where, lo=0, hi=None)
    point = _vec(spot, "wall_point_m", (3,), where)
    dark = _number(data, "dark_counts_per_bin", path, lo=0, hi=65535, default=-1.0)
    geometry = Setup(_vec(data, "laser_origin_m", (3,), path), _vec(data, "camera_origin_m", (3,), path), pixels,
                     pixels[:1], _vec(data, "wall_normal", (3,), path), TimeWindow(float(t0), 1e-12, 1),
                     fwhm_s=fwhm)
    cal = CalibrationSpot(pixel, half, time_s, counts, tuple(float(x) for x in point))
    return BenchDescription(geometry, float(t0), cal, None if dark < 0 else float(dark),
                            source=f"bench description {path}")
