"""What the readers accept: the ranges of values a real instrument can produce, with margin, in SI units.

Every reader (scan file, y-tal capture, bench description) checks what it reads against these ranges and
refuses anything beyond with a one-line error naming the item, its value and the allowed range. The ranges
are wide — every bench we know of sits well inside them — but they keep absurd values (a time bin of
1e-22 s, a camera 1e9 m away, a declared billion positions) from reaching the reconstruction, whose
float32 bin offsets and 32-bit indices they would overflow. docs/formats.md ("What the reader accepts")
lists them with the reason for each.

Only numpy here (the core's rule); the HDF5 side of the checks is in :mod:`nlos_lab.io.h5items`.
"""

from __future__ import annotations

import math

import numpy as np

from nlos_lab.errors import NlosLabError
from nlos_lab.io import system_memory

TIME_BIN_S = (1e-15, 1e-6)
"""Bin width: from 1 fs (ten times finer than the fastest streak cameras' ~100 fs resolution) to 1 µs
(300 m of light path per bin, coarser than any time-of-flight instrument used for NLOS)."""

TIME_START_LIMIT_S = 1e-4
"""|time_start|: 100 µs is 30 km of light path, far beyond any bench plus any trigger delay."""

JITTER_LIMIT_S = 1e-4
"""|jitter| (a per-position time offset; y-tal imports that exclude the first and last bounces store
−(r1 + r4)/c here): the same 30 km of path."""

FWHM_S = (1e-15, 1e-6)
"""The camera's time response: the same range as the bin width."""

COORDINATE_LIMIT_M = 100.0
"""|x|, |y|, |z| of every point (laser and camera origins, wall pixels, laser and sensor spots, ground
truth): NLOS benches span metres; 100 m leaves a wide margin and keeps path lengths finite and small."""

MAX_POSITIONS = 4_194_304
"""Laser positions (or paired measurements): 2048 × 2048, beyond the largest confocal scans (~512 × 512)."""

MAX_PIXELS = 1_048_576
"""Camera pixels (or sensor spots of a product capture): streak cameras have ≤ 4096, SPAD grids ≤ 1024²."""

MAX_BINS = 1_048_576
"""Time bins: streak cameras record ≤ 4096, TCSPC histograms ≤ 65 536."""

MAX_SAMPLES = 2**34
"""Positions × pixels × bins: 16 G samples (32 GiB as 16-bit counts); larger declarations are refused
before anything is read (see also :func:`check_memory_for`)."""

MAX_POWER = 1e6
"""Relative laser power: positive and finite; beyond a factor of 10⁶ from the reference is no drift."""

MAX_EVENTS = 10_000_000
"""Calibration events recorded in a scan file (a few per position)."""

PTU_PITCH_M = (1e-5, 1.0)
"""Scan pitch of a PTU raster scan (m): from 10 µm (finer than any galvo step on a relay wall) to 1 m. A PTU
header's pixel size (``ImgHdr_PixResol``, µm) outside it is no relay-wall scan, e.g. the 1 µm that ptufile
writes when nobody gave one: the pitch must then be given."""

MAX_PTU_RECORDS = 2**31
"""TTTR records of one PTU file (4 bytes each: 8 GiB); a header declaring more is refused before reading."""

MAX_PTU_CHANNELS = 64
"""Detector channels of a T3 record (GenericT3 holds 63 plus the sync)."""

MAX_PTU_BINS = 32_768
"""Delay-time bins of a T3 record (15 bits in GenericT3 and HydraHarp T3)."""

def _name(item: str, origin: str | None) -> str:
    return f"{origin}: {item}" if origin else item


def check_range(error: type[NlosLabError], item: str, value: float, lo: float | None, hi: float | None, *,
                origin: str | None = None, why: str = "", lo_open: bool = False) -> float:
    """``value`` if it is finite and lo ≤ value ≤ hi (lo < value with ``lo_open``); ``error`` otherwise."""
    value = float(value)
    bad = not math.isfinite(value) or (lo is not None and (value <= lo if lo_open else value < lo)) or (
        hi is not None and value > hi)
    if bad:
        lo_txt = "-inf" if lo is None else f"{lo:g}"
        hi_txt = "inf" if hi is None else f"{hi:g}"
        reason = f" ({why})" if why else ""
        raise error(f"{_name(item, origin)} = {value!r} is outside the range a real instrument produces: "
                    f"allowed {'(' if lo_open else '['}{lo_txt}, {hi_txt}]{reason}")
    return value


def check_points(error: type[NlosLabError], item: str, arr: np.ndarray, *, origin: str | None = None) -> np.ndarray:
    """``arr`` (any shape, float) if every value is finite and within ±COORDINATE_LIMIT_M."""
    arr = np.asarray(arr, dtype=np.float64)
    finite = np.isfinite(arr)
    if not np.all(finite):
        idx = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise error(f"{_name(item, origin)} holds a non-finite value ({arr[idx]}) at index {list(idx)}; "
                    "positions must be finite (m)")
    if arr.size and float(np.max(np.abs(arr))) > COORDINATE_LIMIT_M:
        idx = tuple(int(i) for i in np.unravel_index(int(np.argmax(np.abs(arr))), arr.shape))
        raise error(f"{_name(item, origin)} holds {float(arr[idx])!r} m at index {list(idx)}: coordinates must lie "
                    f"within ±{COORDINATE_LIMIT_M:g} m of the wall's origin")
    return arr


def check_count(error: type[NlosLabError], item: str, value: int, hi: int, *, origin: str | None = None,
                lo: int = 1) -> int:
    """An integer count lo ≤ value ≤ hi."""
    if not lo <= int(value) <= hi:
        raise error(f"{_name(item, origin)} is {int(value):,}; allowed {lo:,} to {hi:,}")
    return int(value)


def check_sizes(error: type[NlosLabError], n: int, p: int, t: int, *, origin: str | None = None,
                what: str = "images") -> None:
    """Positions, pixels and bins each within their bound and their product within MAX_SAMPLES."""
    check_count(error, f"{what}: number of positions", n, MAX_POSITIONS, origin=origin)
    check_count(error, f"{what}: number of pixels", p, MAX_PIXELS, origin=origin)
    check_count(error, f"{what}: number of time bins", t, MAX_BINS, origin=origin)
    if n * p * t > MAX_SAMPLES:
        raise error(f"{_name(what, origin)} declare {n:,} × {p:,} × {t:,} = {n * p * t:,} samples, more than the "
                    f"{MAX_SAMPLES:,} a reader accepts")


def check_memory_for(error: type[NlosLabError], what: str, n_bytes: int, *, origin: str | None = None) -> None:
    """Refuse reading ``n_bytes`` when that is more than half the memory available now."""
    avail = system_memory.available_bytes()
    if avail is not None and n_bytes > avail // 2:
        raise error(f"{_name(what, origin)} would need {n_bytes / 2**30:.1f} GiB to read, more than half the "
                    f"{avail / 2**30:.1f} GiB of memory available")



def check_setup(error: type[NlosLabError], setup, *, origin: str | None = None) -> None:
    """The ranges above for a whole bench setup (what a writer checks before it creates a file, so that no scan
    is recorded into a file the reader would then refuse)."""
    check_range(error, "time_bin_s", setup.time_bin_s, *TIME_BIN_S, origin=origin)
    check_range(error, "time_start_s", setup.time_start_s, -TIME_START_LIMIT_S, TIME_START_LIMIT_S, origin=origin)
    check_range(error, "fwhm_s", setup.fwhm_s, *FWHM_S, origin=origin)
    for name in ("laser_origin", "camera_origin", "wall_pixels", "laser_spots"):
        check_points(error, name, getattr(setup, name), origin=origin)
    check_count(error, "number of laser positions", setup.n_positions, MAX_POSITIONS, origin=origin)
    check_count(error, "number of pixels", setup.n_pixels, MAX_POSITIONS, origin=origin)
    check_count(error, "number of time bins", setup.n_bins, MAX_BINS, origin=origin)
