"""Hamamatsu HPD-TA / HiPic RemoteEx wire protocol (host side): message framing, value formats, replies.

Everything here follows ``shared/devices/hamamatsu-remoteex.md``: ASCII messages ending with ``\\r``;
commands ``Name(arg1,arg2,...)``; replies ``EC,Name[,value,...]`` matched to their command by name
(case-insensitive); EC 4 and 5 are asynchronous notices, not replies; times are written
``<integer> <unit>`` (``1 ns``, ``500 ps``), other numbers without trailing zeros.

Pure functions, no I/O: the driver in :mod:`drivers.remoteex` does the socket calls.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import DeviceProtocolError, InvalidParameterError

DEFAULT_PORT = 1001                 # command port; the data port is the next one
TERMINATOR = b"\r"
GREETING = "RemoteEx Ready"
DATA_GREETING = "RemoteEx Data Ready"

EC_OK = 0
EC_SYNTAX = 1
EC_UNKNOWN = 2
EC_NOT_POSSIBLE = 3
EC_NOTICE = 4
EC_NOTICE_2 = 5
EC_MISSING = 6
EC_CANNOT_EXECUTE = 7
EC_EXECUTION = 8
EC_NO_TCP_DATA = 9
EC_OUT_OF_RANGE = 10
NOTICE_CODES = (EC_NOTICE, EC_NOTICE_2)
EC_NAMES = {
    EC_OK: "OK",
    EC_SYNTAX: "invalid syntax",
    EC_UNKNOWN: "unknown command or parameter",
    EC_NOT_POSSIBLE: "currently not possible",
    EC_MISSING: "parameter missing",
    EC_CANNOT_EXECUTE: "cannot be executed now (an acquisition is running)",
    EC_EXECUTION: "error during execution",
    EC_NO_TCP_DATA: "data cannot be sent over TCP",
    EC_OUT_OF_RANGE: "parameter out of range",
}

# DevParamInfoEx parameter types (the handbook's numbering)
PARAM_TYPE_BOOL = 0
PARAM_TYPE_NUMERIC = 1
PARAM_TYPE_LIST = 2
PARAM_TYPE_STRING = 3
PARAM_TYPE_TIME = 4
PARAM_TYPE_DISPLAY = 5

TIME_UNITS_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "ps": 1e-12, "fs": 1e-15}
_WRITE_UNITS = (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9), ("ps", 1e-12), ("fs", 1e-15))
_TIME_RE = re.compile(r"^\s*([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*(s|ms|us|µs|ns|ps|fs)\s*$")
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9]*$")


@dataclass(frozen=True)
class Reply:
    """One message from the command port: ``code`` (EC), command ``name``, the values after it."""

    code: int
    name: str
    values: tuple[str, ...]

    @property
    def is_notice(self) -> bool:
        return self.code in NOTICE_CODES

    @property
    def code_text(self) -> str:
        return EC_NAMES.get(self.code, f"unknown error code {self.code}")


def format_command(name: str, *args) -> bytes:
    """``Name(arg1,arg2,...)\\r`` as bytes. Arguments are written as they are (see :func:`format_number`,
    :func:`format_time` for the value formats); commas, parentheses and carriage returns are refused."""
    if not _NAME_RE.match(name):
        raise InvalidParameterError(f"RemoteEx command name must be letters and digits, got {name!r}")
    parts = []
    for arg in args:
        text = str(arg)
        if any(ch in text for ch in ",()\r\n"):
            raise InvalidParameterError(f"RemoteEx argument {text!r} of {name} contains , ( ) or a line break")
        parts.append(text)
    return f"{name}({','.join(parts)})".encode("ascii") + TERMINATOR


def format_number(value) -> str:
    """An integer as digits, a float without trailing zeros (``0.5``, ``2``, ``1e-05``)."""
    v = float(value)
    if not math.isfinite(v):
        raise InvalidParameterError(f"RemoteEx numbers must be finite, got {value!r}")
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return format(v, ".12g")


def format_time(seconds: float) -> str:
    """A time as ``<integer> <unit>`` with one space, in the largest unit that keeps it an integer
    (``1e-9`` -> ``1 ns``, ``3.5e-9`` -> ``3500 ps``, ``0.01`` -> ``10 ms``, ``0`` -> ``0 ns``)."""
    v = float(seconds)
    if not math.isfinite(v) or v < 0:
        raise InvalidParameterError(f"RemoteEx times must be finite and >= 0 s, got {seconds!r}")
    if v == 0:
        return "0 ns"
    for unit, scale in _WRITE_UNITS:
        n = v / scale
        if n >= 1 and abs(n - round(n)) <= 1e-6 * n:
            return f"{int(round(n))} {unit}"
    raise InvalidParameterError(f"RemoteEx time {v!r} s is not a whole number of femtoseconds")


def parse_time(text: str) -> float:
    """``"1 ns"`` / ``"500 ps"`` / ``"2.5us"`` -> seconds."""
    m = _TIME_RE.match(str(text))
    if not m:
        raise DeviceProtocolError(f"RemoteEx time {text!r} is not '<number> <unit>' with a unit of "
                                  f"{', '.join(u for u in TIME_UNITS_S if u != 'µs')}")
    return float(m.group(1)) * TIME_UNITS_S[m.group(2)]


def time_unit_s(text: str) -> float:
    """The unit of a time string in seconds (``"500 ps"`` -> 1e-12): the scaling table is in this unit."""
    m = _TIME_RE.match(str(text))
    if not m:
        raise DeviceProtocolError(f"RemoteEx time {text!r} is not '<number> <unit>'")
    return TIME_UNITS_S[m.group(2)]


def split_lines(buffer: bytearray) -> list[str]:
    """Take every complete ``\\r``-terminated message out of ``buffer`` (what stays is a partial one)."""
    out = []
    while True:
        end = buffer.find(TERMINATOR)
        if end < 0:
            return out
        raw = bytes(buffer[:end])
        del buffer[:end + 1]
        raw = raw.strip(b"\n")   # tolerate \r\n from a server that sends it
        try:
            out.append(raw.decode("ascii"))
        except UnicodeDecodeError:
            out.append(raw.decode("latin-1"))


def parse_reply(line: str) -> Reply:
    """``"0,DevParamGet,1 ns"`` -> Reply(0, "DevParamGet", ("1 ns",)). Raises on a line with no EC."""
    parts = line.split(",")
    try:
        code = int(parts[0])
    except ValueError:
        raise DeviceProtocolError(f"RemoteEx sent {line!r}, which does not start with an error code") from None
    name = parts[1].strip() if len(parts) > 1 else ""
    return Reply(code, name, tuple(parts[2:]))


def same_command(a: str, b: str) -> bool:
    return a.strip().lower() == b.strip().lower()


@dataclass(frozen=True)
class ImageHeader:
    """What ``ImgDataGet(current,Data)`` says about the pixels that follow on the data port."""

    width: int            # iDX, pixels along a row (space)
    height: int           # iDY, rows (time)
    bytes_per_pixel: int  # 2 (uint16) or 4 (uint32)
    kind: str

    @property
    def n_bytes(self) -> int:
        return self.width * self.height * self.bytes_per_pixel


def parse_image_header(reply: Reply) -> ImageHeader:
    if len(reply.values) < 3:
        raise DeviceProtocolError(f"ImgDataGet reply {reply.values!r} lacks iDX, iDY, BytesPerPixel")
    try:
        width, height, bpp = (int(v) for v in reply.values[:3])
    except ValueError:
        raise DeviceProtocolError(f"ImgDataGet reply {reply.values!r}: iDX, iDY, BytesPerPixel are not "
                                  "integers") from None
    if width < 1 or height < 1 or bpp not in (2, 4):
        raise DeviceProtocolError(f"ImgDataGet says {width} x {height} pixels of {bpp} bytes; expected "
                                  "positive sizes and 2 or 4 bytes per pixel")
    return ImageHeader(width, height, bpp, reply.values[3] if len(reply.values) > 3 else "")


def decode_image(raw: bytes, header: ImageHeader) -> np.ndarray:
    """Raw little-endian pixels, rows of time -> (height, width) uint16 or uint32, as on the wire."""
    if len(raw) != header.n_bytes:
        raise DeviceProtocolError(f"image data is {len(raw)} bytes, ImgDataGet announced {header.n_bytes}")
    dtype = "<u2" if header.bytes_per_pixel == 2 else "<u4"
    return np.frombuffer(raw, dtype=dtype).reshape(header.height, header.width)


def parse_scaling_count(reply: Reply) -> int:
    if not reply.values:
        raise DeviceProtocolError("ImgDataGet(ScalingTable) reply carries no value count")
    try:
        n = int(reply.values[0])
    except ValueError:
        raise DeviceProtocolError(f"ImgDataGet(ScalingTable) count {reply.values[0]!r} is not an integer") from None
    if n < 1:
        raise DeviceProtocolError(f"ImgDataGet(ScalingTable) announces {n} values")
    return n


def decode_scaling_table(raw: bytes, n: int, unit_s: float) -> np.ndarray:
    """``n`` little-endian float32 row times in the time range's unit -> float64 seconds, checked."""
    if len(raw) != 4 * n:
        raise DeviceProtocolError(f"scaling table is {len(raw)} bytes, expected 4 x {n} values")
    axis = np.frombuffer(raw, dtype="<f4").astype(np.float64) * unit_s
    if not np.all(np.isfinite(axis)) or np.any(np.diff(axis) <= 0):
        raise DeviceProtocolError("the vertical scaling table is not a finite, strictly increasing list of times")
    return axis


@dataclass(frozen=True)
class ParamInfo:
    """``DevParamInfoEx``: the parameter's type, current value, and its allowed list or numeric range."""

    label: str
    kind: int
    current: str
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None


def parse_param_info(reply: Reply) -> ParamInfo:
    """Values ``label,type,current,...``: a list (type 2) continues ``count,entry1,...``; a numeric
    parameter (type 1) ``min,max``."""
    v = reply.values
    if len(v) < 3:
        raise DeviceProtocolError(f"DevParamInfoEx reply {v!r} lacks label, type and current value")
    try:
        kind = int(v[1])
    except ValueError:
        raise DeviceProtocolError(f"DevParamInfoEx type {v[1]!r} is not an integer") from None
    if kind == PARAM_TYPE_LIST:
        try:
            count = int(v[3])
        except (IndexError, ValueError):
            raise DeviceProtocolError(f"DevParamInfoEx list reply {v!r} lacks its entry count") from None
        entries = tuple(s.strip() for s in v[4:])
        if len(entries) != count or count == 0:
            raise DeviceProtocolError(f"DevParamInfoEx announces {count} entries and sends {len(entries)}")
        return ParamInfo(v[0], kind, v[2].strip(), choices=entries)
    if kind == PARAM_TYPE_NUMERIC:
        try:
            lo, hi = float(v[3]), float(v[4])
        except (IndexError, ValueError):
            raise DeviceProtocolError(f"DevParamInfoEx numeric reply {v!r} lacks min and max") from None
        return ParamInfo(v[0], kind, v[2].strip(), minimum=lo, maximum=hi)
    return ParamInfo(v[0], kind, v[2].strip())


@dataclass(frozen=True)
class AsyncStatus:
    """``AsyncCommandStatus()``: commands pending, preparing and active, and the active command's name."""

    pending: int
    preparing: int
    active: int
    command: str

    @property
    def idle(self) -> bool:
        return self.pending == 0 and self.preparing == 0 and self.active == 0


def parse_async_status(reply: Reply) -> AsyncStatus:
    v = reply.values
    if len(v) < 3:
        raise DeviceProtocolError(f"AsyncCommandStatus reply {v!r} lacks iPending, iPreparing, iActive")
    try:
        pending, preparing, active = (int(x) for x in v[:3])
    except ValueError:
        raise DeviceProtocolError(f"AsyncCommandStatus reply {v!r}: iPending, iPreparing, iActive are not "
                                  "integers") from None
    return AsyncStatus(pending, preparing, active, v[3].strip() if len(v) > 3 else "")


def parse_binning(text: str) -> tuple[int, int]:
    """``"2 x 2"`` -> (2, 2)."""
    m = re.match(r"^\s*(\d+)\s*x\s*(\d+)\s*$", str(text))
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise DeviceProtocolError(f"binning {text!r} is not '<h> x <v>'")
    return int(m.group(1)), int(m.group(2))


def format_binning(h: int, v: int) -> str:
    return f"{int(h)} x {int(v)}"
