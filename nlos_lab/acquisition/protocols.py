"""Scan protocols: TOML files that say what to scan, how to set the camera, and how to calibrate.

Two kinds: a streak scan (:class:`Protocol`: laser spots, ``[camera]``, ``[calibration]``) and a confocal
raster for a SPAD + TCSPC unit (:class:`ConfocalProtocol`, ``[scan] pattern = "confocal"``: an N × N grid,
``[tcspc]``, ``[reference]``); :func:`parse_protocol` returns the one the file describes.

A protocol is data, validated on load: every error names the key, the value and what is allowed.
The schema is documented in docs/protocols.md; the shipped protocols are in ``protocols/`` of the repository,
installed as the package data of ``nlos_lab.protocol_files``.
Units follow the key names: ``_m`` metres, ``_s`` seconds, ``_px`` camera pixels.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from nlos_lab.acquisition.limits import DEFAULT_CAMERA_LIMITS, PTU_REPLAY_LIMITS, DeviceLimits
from nlos_lab.errors import ProtocolFileError
from nlos_lab.geometry import DEFAULT_WALL_HEIGHT_M, DEFAULT_WALL_WIDTH_M, laser_spot_pattern

TIME_RANGES_S = DEFAULT_CAMERA_LIMITS["time_range_s"].choices
"""The time ranges a protocol may ask for when the camera it will run on is not known (the SC-1's), s."""
PROTOCOLS_DIR = Path(str(importlib.resources.files("nlos_lab.protocol_files")))
"""The folder of the shipped protocols, wherever the package is installed (a checkout, a wheel)."""


def _num(sec: str, key: str, value, lo=None, hi=None, integer=False, lo_open=False):
    name = f"[{sec}] {key}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolFileError(f"{name} = {value!r}: expected {'an integer' if integer else 'a number'}")
    if integer and (not isinstance(value, int) and not float(value).is_integer()):
        raise ProtocolFileError(f"{name} = {value!r}: expected an integer")
    if not math.isfinite(value):
        raise ProtocolFileError(f"{name} = {value!r}: expected a finite number")
    if lo is not None and (value <= lo if lo_open else value < lo) or hi is not None and value > hi:
        lo_txt = "-inf" if lo is None else f"{lo:g}"
        hi_txt = "inf" if hi is None else f"{hi:g}"
        bracket = "(" if lo_open else "["
        raise ProtocolFileError(f"{name} = {value!r} is out of range: allowed {bracket}{lo_txt}, {hi_txt}]")
    return int(value) if integer else float(value)


MAX_EXPLICIT_SPOTS = 10_000
"""Most spots an explicit ``spots_m`` list may hold (the same cap as ``positions`` of the lines pattern)."""

MAX_TEXT = 10_000
"""Longest name, description, scene or path (characters)."""


def _str(sec, key, value, choices=None, *, multiline: bool = False):
    if not isinstance(value, str):
        raise ProtocolFileError(f"[{sec}] {key} = {value!r}: expected a string")
    allowed = "\n\t" if multiline else ""
    bad = next((c for c in value if (ord(c) < 32 or 127 <= ord(c) < 160) and c not in allowed), None)
    if bad is not None:
        raise ProtocolFileError(f"[{sec}] {key} = {value[:60]!r} holds the control character {bad!r}; "
                                f"{'text' if multiline else 'names'} may not")
    if len(value) > MAX_TEXT:
        raise ProtocolFileError(f"[{sec}] {key} is {len(value)} characters long; at most {MAX_TEXT}")
    if choices is not None and value not in choices:
        raise ProtocolFileError(f"[{sec}] {key} = {value!r}: allowed values are {', '.join(map(repr, choices))}")
    return value


def _check_keys(sec: str, table: dict, allowed: set[str]) -> None:
    if not isinstance(table, dict):
        raise ProtocolFileError(f"[{sec}] must be a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ProtocolFileError(
            f"[{sec}] has unknown key {unknown[0]!r}; allowed keys: {', '.join(sorted(allowed))}")


@dataclass(frozen=True)
class CameraRequest:
    """What a protocol asks of the camera, with the protocol's defaults for keys it leaves out (a scan's
    working point: gain 40, external trigger), as opposed to the camera's own state
    (:class:`~nlos_lab.acquisition.devices.CameraSettings`)."""

    time_range_s: float = 1e-9
    mcp_gain: int = 40
    exposure_s: float = 0.01
    frames_summed: int = 1
    trigger: str = "external"
    trigger_delay_s: float = 0.0

    def as_changes(self) -> dict:
        """The request as keyword arguments of :meth:`StreakCamera.configure
        <nlos_lab.acquisition.devices.StreakCamera.configure>`."""
        return {"time_range_s": self.time_range_s, "mcp_gain": self.mcp_gain, "exposure_s": self.exposure_s,
                "frames_summed": self.frames_summed, "trigger_mode": self.trigger,
                "trigger_delay_s": self.trigger_delay_s}


@dataclass(frozen=True)
class CalibrationPolicy:
    jitter_tolerance_s: float = 10e-12     # |jitter| up to this is recorded and corrected; beyond: retake
    power_tolerance: float = 0.2           # |power - 1| up to this is corrected; beyond: retake
    spot_shift_tolerance_px: float = 1.5   # the spot moved more than this: pointing shift
    max_retakes: int = 3                   # per position, then the scan pauses with the reason
    reference_every: int = 0               # re-measure the reference every N positions (0: only when needed)


@dataclass(frozen=True)
class Protocol:
    name: str
    description: str
    spots_m: np.ndarray                    # (N, 3) wall points
    camera: CameraRequest
    calibration: CalibrationPolicy
    output: str = "scan.h5"
    scene: str | None = None               # the simulated rig's hidden scene
    source: str = field(default="", repr=False)   # the TOML text as loaded

    @property
    def n_positions(self) -> int:
        return len(self.spots_m)

    @property
    def is_confocal(self) -> bool:
        return False


@dataclass(frozen=True)
class TcspcRequest:
    """What a confocal protocol asks of the TCSPC unit: the dwell per point, the bin width, how many bins of
    each histogram the scan file keeps (the window opens ``direct_gap_s`` after the latest direct reflection
    of the grid, so the wall's own light stays out of it), the count rate above which a histogram is
    retaken (pile-up), and the input channel (1-based)."""

    dwell_s: float = 0.01
    bin_width_s: float = 8e-12
    n_bins: int = 512
    direct_gap_s: float = 0.2e-9
    max_count_rate_hz: float = 2e6
    channel: int = 1


@dataclass(frozen=True)
class ReferencePolicy:
    """The wall's direct reflection as each point's time and power reference: its time, against the one
    measured at the start of the scan, may move by ``jitter_tolerance_s``; its height, corrected for the
    spot's distance and angle, may differ from the reference's by ``power_tolerance``; beyond either, or on a
    count rate above the limit, the point is retaken, up to ``max_retakes`` times before the scan pauses."""

    jitter_tolerance_s: float = 10e-12
    power_tolerance: float = 0.2
    max_retakes: int = 3


@dataclass(frozen=True)
class ConfocalProtocol:
    """A confocal raster: ``points`` × ``points`` wall points over a square of side ``side_m`` centred on
    ``centre_m`` (x, y), line by line along x; laser and sensing spot sit on the same point."""

    name: str
    description: str
    points: int
    side_m: float
    centre_m: tuple[float, float]
    spots_m: np.ndarray                    # (points², 3) wall points, raster order
    tcspc: TcspcRequest
    reference: ReferencePolicy
    output: str = "scan.h5"
    scene: str | None = None
    source: str = field(default="", repr=False)

    @property
    def n_positions(self) -> int:
        return len(self.spots_m)

    @property
    def pitch_m(self) -> float:
        return self.side_m / (self.points - 1)

    @property
    def is_confocal(self) -> bool:
        return True


def confocal_grid(points: int, side_m: float, centre_m=(0.0, 0.0)) -> np.ndarray:
    """(points², 3) wall points of a square raster: line by line (y), each line along x, as a scanning TCSPC
    set-up records its image (pixel k = line k // points, column k % points)."""
    pitch = side_m / (points - 1)
    iy, ix = np.divmod(np.arange(points * points), points)
    return np.stack([centre_m[0] + (ix - (points - 1) / 2) * pitch, centre_m[1] + (iy - (points - 1) / 2) * pitch,
                     np.zeros(points * points)], axis=1)


_TOP = {"name", "description", "scan", "camera", "calibration", "output", "simulation"}
_SCAN = {"pattern", "positions", "lines", "line_span_m", "gap_m", "reach_m", "spots_m"}
_CAMERA = {"time_range_s", "mcp_gain", "exposure_s", "frames_summed", "trigger", "trigger_delay_s"}
_CAL = {"jitter_tolerance_s", "power_tolerance", "spot_shift_tolerance_px", "max_retakes", "reference_every"}
_OUTPUT = {"path"}
_SIM = {"scene"}
_CONFOCAL_TOP = {"name", "description", "scan", "tcspc", "reference", "output", "simulation"}
_CONFOCAL_SCAN = {"pattern", "points", "side_m", "centre_m"}
_TCSPC = {"dwell_s", "bin_width_s", "bins", "time_window_s", "direct_gap_s", "max_count_rate_hz", "channel"}
_REFERENCE = {"jitter_tolerance_s", "power_tolerance", "max_retakes"}
MAX_CONFOCAL_POINTS = 100
"""Most points per line of a confocal raster (100² = 10,000 points, the cap on positions of every pattern)."""
MAX_CONFOCAL_SIDE_M = 5.0
"""Largest side and farthest centre of a confocal raster (m); whether the galvo reaches every point is the
bench's dry run."""
MAX_TCSPC_BINS = 32768
"""Most bins a kept window may hold (a T3 record's time since the sync has 15 bits)."""


def parse_protocol(text: str, origin: str = "<protocol>", camera_limits: DeviceLimits | None = None,
                   tcspc_limits: DeviceLimits | None = None) -> Protocol | ConfocalProtocol:
    """Parse and validate protocol TOML text; raises ProtocolFileError naming key, value and range.

    ``[camera]`` values are checked against ``camera_limits``, the limits of the camera the protocol will
    run on (a bench's ``camera.limits``) where it is known, else against the default camera's (the SC-1's).
    A confocal protocol's ``[tcspc]`` values are checked against ``tcspc_limits`` (the detector's table, e.g.
    :func:`nlos_lab.drivers.tcspc.tcspc_limits_for_address`) where it is known, else against what any
    PicoQuant unit or recording allows (bin widths of 1 ps x 2**k); the unit checks its own again when the
    scan configures it.
    """
    lim = DEFAULT_CAMERA_LIMITS if camera_limits is None else camera_limits
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProtocolFileError(f"{origin}: not valid TOML: {err}") from err
    scan_table = data.get("scan")
    if isinstance(scan_table, dict) and scan_table.get("pattern") == "confocal":
        return _parse_confocal(data, text, origin, tcspc_limits)
    _check_keys("top level", data, _TOP)
    name = _str("top level", "name", data.get("name", Path(origin).stem))
    description = _str("top level", "description", data.get("description", ""), multiline=True)
    if "scan" not in data:
        raise ProtocolFileError(f"{origin}: missing [scan] table (what to scan)")
    scan = data["scan"]
    _check_keys("scan", scan, _SCAN)
    pattern = _str("scan", "pattern", scan.get("pattern", "lines"), ("lines", "explicit"))
    if pattern == "lines":
        extra = sorted({"spots_m"} & set(scan))
        if extra:
            raise ProtocolFileError("[scan] spots_m is only allowed with pattern = 'explicit'")
        n = _num("scan", "positions", scan.get("positions", 60), 1, 10_000, integer=True)
        lines = _num("scan", "lines", scan.get("lines", 4), 1, 100, integer=True)
        span = _num("scan", "line_span_m", scan.get("line_span_m", 0.18), 0, DEFAULT_WALL_WIDTH_M)
        gap = _num("scan", "gap_m", scan.get("gap_m", 0.03), 0, DEFAULT_WALL_HEIGHT_M / 2, lo_open=True)
        reach = _num("scan", "reach_m", scan.get("reach_m", 0.18), gap, DEFAULT_WALL_HEIGHT_M / 2, lo_open=True)
        spots = laser_spot_pattern(n, n_lines=lines, line_span_m=span, gap_m=gap, reach_m=reach)
    else:
        bad = sorted(set(scan) - {"pattern", "spots_m"})
        if bad:
            raise ProtocolFileError(f"[scan] {bad[0]} is only allowed with pattern = 'lines'")
        raw = scan.get("spots_m")
        if not isinstance(raw, list) or not raw:
            raise ProtocolFileError("[scan] spots_m must be a non-empty list of [x, y] wall points in metres")
        if len(raw) > MAX_EXPLICIT_SPOTS:
            raise ProtocolFileError(f"[scan] spots_m lists {len(raw):,} spots; at most {MAX_EXPLICIT_SPOTS:,}")
        rows = []
        for k, row in enumerate(raw):
            if not isinstance(row, list) or len(row) != 2:
                raise ProtocolFileError(f"[scan] spots_m[{k}] = {row!r}: expected [x, y] in metres")
            x = _num("scan", f"spots_m[{k}][0]", row[0], -DEFAULT_WALL_WIDTH_M / 2, DEFAULT_WALL_WIDTH_M / 2)
            y = _num("scan", f"spots_m[{k}][1]", row[1], -DEFAULT_WALL_HEIGHT_M / 2, DEFAULT_WALL_HEIGHT_M / 2)
            rows.append((x, y, 0.0))
        spots = np.asarray(rows, dtype=np.float64)
    cam = data.get("camera", {})
    _check_keys("camera", cam, _CAMERA)
    tr = _num("camera", "time_range_s", cam.get("time_range_s", 1e-9))
    ranges = lim["time_range_s"]
    if not ranges.allows(tr, rel_tol=1e-6):
        raise ProtocolFileError(f"[camera] time_range_s = {tr!r}: allowed values are {ranges.choices_text()}")

    def _setting(key: str, default):
        r = lim[key]
        return _num("camera", key, cam.get(key, default), r.minimum, r.maximum, integer=r.integer)

    camera = CameraRequest(
        time_range_s=tr,
        mcp_gain=_setting("mcp_gain", 40),
        exposure_s=_setting("exposure_s", 0.01),
        frames_summed=_setting("frames_summed", 1),
        trigger=_str("camera", "trigger", cam.get("trigger", "external"), lim["trigger_mode"].choices),
        trigger_delay_s=_setting("trigger_delay_s", 0.0),
    )
    cal = data.get("calibration", {})
    _check_keys("calibration", cal, _CAL)
    policy = CalibrationPolicy(
        jitter_tolerance_s=_num("calibration", "jitter_tolerance_s", cal.get("jitter_tolerance_s", 10e-12),
                                0, 1e-9, lo_open=True),
        power_tolerance=_num("calibration", "power_tolerance", cal.get("power_tolerance", 0.2), 0, 0.9,
                             lo_open=True),
        spot_shift_tolerance_px=_num("calibration", "spot_shift_tolerance_px",
                                     cal.get("spot_shift_tolerance_px", 1.5), 0, 100, lo_open=True),
        max_retakes=_num("calibration", "max_retakes", cal.get("max_retakes", 3), 0, 100, integer=True),
        reference_every=_num("calibration", "reference_every", cal.get("reference_every", 0), 0, 100_000,
                             integer=True),
    )
    out = data.get("output", {})
    _check_keys("output", out, _OUTPUT)
    output = check_output_path(_str("output", "path", out.get("path", f"{name}.h5")))
    sim = data.get("simulation", {})
    _check_keys("simulation", sim, _SIM)
    scene = _str("simulation", "scene", sim["scene"]) if "scene" in sim else None
    if not name.strip():
        raise ProtocolFileError("[top level] name is empty")
    return Protocol(name, description, spots, camera, policy, output, scene, text)


def _parse_confocal(data: dict, text: str, origin: str, lim: DeviceLimits | None) -> ConfocalProtocol:
    lim = PTU_REPLAY_LIMITS if lim is None else lim
    for streak_only in ("camera", "calibration"):
        if streak_only in data:
            raise ProtocolFileError(f"[{streak_only}] is for streak scans; a confocal protocol (pattern = 'confocal') "
                                    "sets the detector in [tcspc] and its checks in [reference]")
    _check_keys("top level", data, _CONFOCAL_TOP)
    name = _str("top level", "name", data.get("name", Path(origin).stem))
    if not name.strip():
        raise ProtocolFileError("[top level] name is empty")
    description = _str("top level", "description", data.get("description", ""), multiline=True)
    scan = data["scan"]
    _check_keys("scan", scan, _CONFOCAL_SCAN)
    points = _num("scan", "points", scan.get("points", 32), 2, MAX_CONFOCAL_POINTS, integer=True)
    side = _num("scan", "side_m", scan.get("side_m", 0.4), 0, MAX_CONFOCAL_SIDE_M, lo_open=True)
    centre = scan.get("centre_m", [0.0, 0.0])
    if not isinstance(centre, list) or len(centre) != 2:
        raise ProtocolFileError(f"[scan] centre_m = {centre!r}: expected [x, y] in metres")
    cx, cy = (_num("scan", f"centre_m[{k}]", v, -MAX_CONFOCAL_SIDE_M, MAX_CONFOCAL_SIDE_M)
              for k, v in enumerate(centre))
    tc = data.get("tcspc", {})
    _check_keys("tcspc", tc, _TCSPC)
    dwell = lim["dwell_s"]
    dwell_s = _num("tcspc", "dwell_s", tc.get("dwell_s", 0.01), dwell.minimum, dwell.maximum)
    width = _num("tcspc", "bin_width_s", tc.get("bin_width_s", 8e-12), 0, 1e-6, lo_open=True)
    widths = lim["bin_width_s"]
    if widths.choices is not None and not widths.allows(width, rel_tol=1e-6):
        raise ProtocolFileError(f"[tcspc] bin_width_s = {width!r}: allowed values on the {lim.model} are "
                                f"{widths.choices_text()} s")
    if "bins" in tc and "time_window_s" in tc:
        raise ProtocolFileError("[tcspc] give bins or time_window_s (the kept window), not both")
    if "time_window_s" in tc:
        window = _num("tcspc", "time_window_s", tc["time_window_s"], width, MAX_TCSPC_BINS * width)
        n_bins = int(round(window / width))
        if not math.isclose(n_bins * width, window, rel_tol=1e-6):
            raise ProtocolFileError(f"[tcspc] time_window_s = {window!r} is not a whole number of bins of "
                                    f"{width:g} s; give e.g. {n_bins * width:g}")
    else:
        n_bins = _num("tcspc", "bins", tc.get("bins", 512), 1, MAX_TCSPC_BINS, integer=True)
    rate = lim["count_rate_hz"]
    request = TcspcRequest(
        dwell_s=dwell_s, bin_width_s=width, n_bins=n_bins,
        direct_gap_s=_num("tcspc", "direct_gap_s", tc.get("direct_gap_s", 0.2e-9), 0, 100e-9),
        max_count_rate_hz=_num("tcspc", "max_count_rate_hz", tc.get("max_count_rate_hz", 2e6), 0,
                               min(rate.maximum, 1e9), lo_open=True),
        channel=_num("tcspc", "channel", tc.get("channel", 1), 1, lim["channel"].maximum, integer=True))
    ref = data.get("reference", {})
    _check_keys("reference", ref, _REFERENCE)
    policy = ReferencePolicy(
        jitter_tolerance_s=_num("reference", "jitter_tolerance_s", ref.get("jitter_tolerance_s", 10e-12), 0, 1e-9,
                                lo_open=True),
        power_tolerance=_num("reference", "power_tolerance", ref.get("power_tolerance", 0.2), 0, 0.9, lo_open=True),
        max_retakes=_num("reference", "max_retakes", ref.get("max_retakes", 3), 0, 100, integer=True))
    out = data.get("output", {})
    _check_keys("output", out, _OUTPUT)
    output = check_output_path(_str("output", "path", out.get("path", f"{name}.h5")))
    sim = data.get("simulation", {})
    _check_keys("simulation", sim, _SIM)
    scene = _str("simulation", "scene", sim["scene"]) if "scene" in sim else None
    return ConfocalProtocol(name, description, points, side, (cx, cy), confocal_grid(points, side, (cx, cy)),
                            request, policy, output, scene, text)


def check_output_path(text: str) -> str:
    """A protocol's ``[output] path``: a relative file name inside the working folder (docs/protocols.md).

    A protocol is data that may come from anyone, so it may not write outside the folder the scan runs in:
    absolute paths, ``..`` and a home-folder ``~`` are refused (``nlos-lab scan --out`` writes anywhere).
    """
    name = "[output] path"
    if not text.strip():
        raise ProtocolFileError(f"{name} is empty; give a file name such as 'scan.h5'")
    pure = PurePosixPath(text.replace("\\", "/"))
    if pure.is_absolute() or (len(text) > 1 and text[1] == ":"):
        raise ProtocolFileError(f"{name} = {text!r} is absolute; a protocol writes inside the working folder "
                                "(give a relative name, or pass --out on the command line to write elsewhere)")
    if ".." in pure.parts or text.startswith("~"):
        raise ProtocolFileError(f"{name} = {text!r} leaves the working folder; give a name inside it (or pass "
                                "--out on the command line to write elsewhere)")
    if pure.name in ("", "."):
        raise ProtocolFileError(f"{name} = {text!r} names a folder, not a file")
    return text


def load_protocol(path, camera_limits: DeviceLimits | None = None,
                  tcspc_limits: DeviceLimits | None = None) -> Protocol | ConfocalProtocol:
    """Load a protocol file (a path, or the name of a shipped protocol such as ``paper-60``); ``camera_limits``
    and ``tcspc_limits`` as for :func:`parse_protocol`."""
    text, origin = _read_protocol(path)
    return parse_protocol(text, origin=origin, camera_limits=camera_limits, tcspc_limits=tcspc_limits)


def is_confocal_protocol(path) -> bool:
    """Whether the protocol file ``path`` (or shipped name) describes a confocal raster, before its values are
    checked against the devices it will run on (which depend on the kind)."""
    text, origin = _read_protocol(path)
    try:
        scan = tomllib.loads(text).get("scan")
    except tomllib.TOMLDecodeError as err:
        raise ProtocolFileError(f"{origin}: not valid TOML: {err}") from err
    return isinstance(scan, dict) and scan.get("pattern") == "confocal"


def _read_protocol(path) -> tuple[str, str]:
    if any(ord(c) < 32 for c in str(path)):
        raise ProtocolFileError(f"protocol file name {str(path)!r} holds a control character")
    p = Path(path)
    if not p.exists() and (PROTOCOLS_DIR / f"{path}.toml").exists():
        p = PROTOCOLS_DIR / f"{path}.toml"
    if not p.is_file():
        shipped = ", ".join(sorted(x.stem for x in PROTOCOLS_DIR.glob("*.toml"))) if PROTOCOLS_DIR.is_dir() else ""
        raise ProtocolFileError(f"protocol file {str(path)!r} does not exist (shipped protocols: {shipped})")
    try:
        return p.read_text(), str(p)
    except (OSError, UnicodeDecodeError) as err:
        raise ProtocolFileError(f"cannot read protocol {p}: {err}") from err
