"""Hamamatsu HPD-TA / HiPic RemoteEx wire protocol (host side): message framing, value formats, replies.

Everything here follows ``shared/devices/hamamatsu-remoteex.md``, and its section "Reply layouts (as real
systems send them)" wherever that differs from the rest: a message ends at a CR that is *not* followed by
LF (replies such as ``CamParamGet(Setup,CameraInfo)`` hold CR LF inside); commands ``Name(arg1,arg2,...)``;
replies ``EC,Name[,value,...]`` matched to their command by name (case-insensitive); EC 4 notices and EC 5
warnings (free text) are not replies; times are written ``<integer> <unit>`` (``1 ns``, ``500 ps``), other
numbers without trailing zeros. Every length the peer announces is checked before anything is read.

Pure functions, no I/O: the driver in :mod:`nlos_lab.drivers.remoteex` does the socket calls.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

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
EC_WARNING = 5
EC_MISSING = 6
EC_CANNOT_EXECUTE = 7
EC_EXECUTION = 8
EC_NO_TCP_DATA = 9
EC_OUT_OF_RANGE = 10
NOTICE_CODES = (EC_NOTICE, EC_WARNING)
MAX_MESSAGE_BYTES = 16384
"""The longest message taken from the command port. The longest legal replies (a ``DevParamInfoEx`` list,
``CameraInfo``) are a few hundred bytes; anything longer without its CR is a protocol error."""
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

TIME_UNITS_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "\u03bcs": 1e-6, "ns": 1e-9, "ps": 1e-12,
                "fs": 1e-15}
_WRITE_UNITS = (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9), ("ps", 1e-12), ("fs", 1e-15))
_TIME_RE = re.compile(r"^\s*([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*(s|ms|us|µs|\u03bcs|ns|ps|fs)\s*$")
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
    def is_warning(self) -> bool:
        return self.code == EC_WARNING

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
    return encode_text(f"{name}({','.join(parts)})") + TERMINATOR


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


def decode_text(raw: bytes) -> str:
    """Message bytes -> text: UTF-8 where they are valid UTF-8, else Latin-1 (``µs`` either way)."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def encode_text(text: str) -> bytes:
    """Text -> bytes for the wire: ASCII, and ``µ`` (the only non-ASCII character a value of ours can hold,
    taken from a time range the unit listed) as Latin-1 / Windows-1252."""
    try:
        return text.encode("ascii")
    except UnicodeEncodeError:
        try:
            return text.encode("latin-1")
        except UnicodeEncodeError:
            raise InvalidParameterError(f"RemoteEx text {text!r} holds characters outside Latin-1") from None


class MessageTooLong(DeviceProtocolError):
    """The peer sent more bytes than the longest legal message without ending it."""


class MessageSplitter:
    """Cuts the command port's byte stream into messages: a message ends at a CR *not* followed by LF.

    Bounded: at most ``max_bytes`` are held for one message; more raises :class:`MessageTooLong`. Bytes
    already searched are not searched again. A CR that is the last byte received so far may still be
    followed by an LF (a reply split across TCP segments right there): :attr:`ends_with_cr` says so, and
    :meth:`flush` takes that message when no more bytes come.
    """

    def __init__(self, max_bytes: int = MAX_MESSAGE_BYTES):
        self.max_bytes = int(max_bytes)
        self._buf = bytearray()
        self._scanned = 0           # bytes of _buf known to hold no message end

    @property
    def ends_with_cr(self) -> bool:
        return self._buf.endswith(TERMINATOR)

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[str]:
        """Add ``data``; return every message now known to be complete."""
        self._buf += data
        out = []
        while True:
            end = self._buf.find(TERMINATOR, self._scanned)
            if end < 0 or end + 1 >= len(self._buf):      # no CR, or a CR with nothing after it yet
                self._scanned = len(self._buf) - (1 if end >= 0 else 0)
                break
            if self._buf[end + 1] == 0x0A:               # CR LF: inside the message
                self._scanned = end + 2
                continue
            out.append(self._take(end))
        if len(self._buf) - (1 if self.ends_with_cr else 0) > self.max_bytes:
            size = len(self._buf)
            self._buf.clear()
            self._scanned = 0
            raise MessageTooLong(f"RemoteEx sent {size} bytes without ending the message (CR), more than the "
                                 f"longest legal reply ({self.max_bytes} bytes)")
        return out

    def flush(self) -> list[str]:
        """The message ended by a trailing CR, once it is clear no LF follows (nothing else came)."""
        if not self.ends_with_cr:
            return []
        return [self._take(len(self._buf) - 1)]

    def _take(self, end: int) -> str:
        raw = bytes(self._buf[:end])
        del self._buf[:end + 1]
        self._scanned = 0
        return decode_text(raw)


def split_lines(buffer: bytearray) -> list[str]:
    """Every complete message in ``buffer`` (a trailing CR ends one too), for a finished byte string."""
    splitter = MessageSplitter(max(MAX_MESSAGE_BYTES, len(buffer) + 1))
    out = splitter.feed(bytes(buffer))
    out += splitter.flush()
    buffer[:] = splitter._buf
    return out


def parse_reply(line: str) -> Reply:
    """``"0,DevParamGet,1 ns"`` -> Reply(0, "DevParamGet", ("1 ns",)). Raises on a line with no EC.

    An EC 5 warning is free text: ``Reply(5, "", (text,))``, the text whole (commas and line breaks kept)."""
    head, _, rest = line.partition(",")
    try:
        code = int(head.strip())
    except ValueError:
        raise DeviceProtocolError(f"RemoteEx sent {line[:80]!r}, which does not start with an error code") from None
    if code == EC_WARNING:
        return Reply(code, "", (rest.strip(),))
    parts = rest.split(",") if rest else []
    name = parts[0].strip() if parts else ""
    return Reply(code, name, tuple(parts[1:]))


def same_command(a: str, b: str) -> bool:
    return a.strip().lower() == b.strip().lower()


def _ints(values, names: str, what: str) -> tuple[int, ...]:
    n = len(names.split(","))
    if len(values) < n:
        raise DeviceProtocolError(f"{what} reply {values!r} lacks {names}")
    try:
        return tuple(int(v) for v in values[:n])
    except ValueError:
        raise DeviceProtocolError(f"{what} reply {values!r}: {names} are not integers") from None


@dataclass(frozen=True)
class ImageHeader:
    """What ``ImgDataGet(current,Data)`` (``iDX,iDY,BytesPerPixel,Type``) or ``ImgRingBufferGet(Data,Seq)``
    (the same, then ``Seq,TimestampMs``) says about the pixels that follow on the data port."""

    width: int            # iDX, pixels along a row (space)
    height: int           # iDY, rows (time)
    bytes_per_pixel: int  # 2 (uint16) or 4 (uint32)
    kind: str
    seq: int | None = None
    timestamp_ms: float | None = None

    @property
    def n_bytes(self) -> int:
        return self.width * self.height * self.bytes_per_pixel


def parse_image_header(reply: Reply, expected: tuple[int, int] | None = None) -> ImageHeader:
    """``iDX,iDY,BytesPerPixel,Type``. ``expected`` (width, height): the readout's size; any other size is
    refused here, before a byte of pixels is read."""
    width, height, bpp = _ints(reply.values, "iDX,iDY,BytesPerPixel", "ImgDataGet")
    if width < 1 or height < 1 or bpp not in (2, 4):
        raise DeviceProtocolError(f"ImgDataGet says {width} x {height} pixels of {bpp} bytes; expected "
                                  "positive sizes and 2 or 4 bytes per pixel")
    if expected is not None and (width, height) != tuple(expected):
        raise DeviceProtocolError(f"ImgDataGet announces {width} x {height} pixels, the readout is {expected[0]} x "
                                  f"{expected[1]}: refused before reading the data port")
    kind = reply.values[3].strip() if len(reply.values) > 3 else ""
    return ImageHeader(width, height, bpp, kind)


def parse_ring_buffer_header(reply: Reply, expected: tuple[int, int] | None = None) -> ImageHeader:
    """``ImgRingBufferGet(Data,Seq)``: ``iDX,iDY,BytesPerPixel,Type,Seq,TimestampMs``."""
    head = parse_image_header(reply, expected)
    v = reply.values
    if len(v) < 6:
        raise DeviceProtocolError(f"ImgRingBufferGet reply {v!r} lacks Seq and TimestampMs")
    try:
        seq, stamp = int(v[4]), float(v[5])
    except ValueError:
        raise DeviceProtocolError(f"ImgRingBufferGet reply {v!r}: Seq or TimestampMs is not a number") from None
    if seq < 0 or not math.isfinite(stamp):
        raise DeviceProtocolError(f"ImgRingBufferGet reply {v!r}: Seq or TimestampMs out of range")
    return replace(head, seq=seq, timestamp_ms=stamp)


def decode_image(raw: bytes, header: ImageHeader) -> np.ndarray:
    """Raw little-endian pixels, rows of time -> (height, width) uint16 or uint32, as on the wire."""
    if len(raw) != header.n_bytes:
        raise DeviceProtocolError(f"image data is {len(raw)} bytes, ImgDataGet announced {header.n_bytes}")
    dtype = "<u2" if header.bytes_per_pixel == 2 else "<u4"
    return np.frombuffer(raw, dtype=dtype).reshape(header.height, header.width)


def parse_scaling_count(reply: Reply, expected: int | None = None) -> int:
    """``ImgDataGet(current,ScalingTable,Vertical)``: ``NumberOfValues,Type``. ``expected``: the readout's
    rows; any other count is refused before the table is read."""
    if not reply.values:
        raise DeviceProtocolError("ImgDataGet(ScalingTable) reply carries no value count")
    try:
        n = int(reply.values[0])
    except ValueError:
        raise DeviceProtocolError(f"ImgDataGet(ScalingTable) count {reply.values[0]!r} is not an integer") from None
    if n < 1:
        raise DeviceProtocolError(f"ImgDataGet(ScalingTable) announces {n} values")
    if expected is not None and n != expected:
        raise DeviceProtocolError(f"ImgDataGet(ScalingTable) announces {n} values, the readout has {expected} rows: "
                                  "refused before reading the data port")
    return n


def decode_scaling_table(raw: bytes, n: int, unit_s: float) -> np.ndarray:
    """``n`` little-endian float32 row times in the time range's unit -> float64 seconds, checked."""
    if len(raw) != 4 * n:
        raise DeviceProtocolError(f"scaling table is {len(raw)} bytes, expected 4 x {n} values")
    axis = np.frombuffer(raw, dtype="<f4").astype(np.float64) * unit_s
    if not np.all(np.isfinite(axis)) or np.any(np.diff(axis) <= 0):
        raise DeviceProtocolError("the vertical scaling table is not a finite, strictly increasing list of times")
    return axis


SYNCHROSCAN_TABLE_UNIT_S = 1e-12
"""A synchroscan unit names its time ranges by integer ID; its scaling table is in ps."""


def is_range_id(text: str) -> bool:
    """``"3"``: a synchroscan unit's time range ID, not a time."""
    return bool(re.fullmatch(r"\s*\d+\s*", str(text)))


def scaling_unit_s(time_range: str) -> float:
    """The unit of the scaling table for the time range the unit reports: the range's own prefix
    (``500 ps`` -> ps, ``1 ns`` -> ns, ``2 µs`` -> µs), ps for a synchroscan ID (``3``)."""
    if is_range_id(time_range):
        return SYNCHROSCAN_TABLE_UNIT_S
    return time_unit_s(time_range)


@dataclass(frozen=True)
class ParamInfo:
    """A ``...ParamInfo[Ex]`` reply: the parameter's type, current value, and its allowed list or numeric
    range. ``control``/``status``: ``DevParamInfoEx``'s availability flags (None where the reply has none)."""

    label: str
    kind: int
    current: str
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None
    control: bool | None = None
    status: bool | None = None


def _flag(text: str, what: str) -> bool:
    if text.strip() not in ("0", "1"):
        raise DeviceProtocolError(f"DevParamInfoEx {what} flag {text!r} is not 0 or 1")
    return text.strip() == "1"


def _info_rest(v: tuple[str, ...], label: str, current: str, kind_text: str, what: str, list_kinds,
               **flags) -> ParamInfo:
    try:
        kind = int(kind_text)
    except ValueError:
        raise DeviceProtocolError(f"{what} type {kind_text!r} is not an integer") from None
    label, current = label.strip(), current.strip()
    if kind in list_kinds:
        try:
            count = int(v[0])
        except (IndexError, ValueError):
            raise DeviceProtocolError(f"{what} list reply for {label!r} lacks its entry count") from None
        entries = tuple(e.strip() for e in v[1:])
        if len(entries) != count or count == 0:
            raise DeviceProtocolError(f"{what} for {label!r} announces {count} entries and sends {len(entries)}")
        return ParamInfo(label, kind, current, choices=entries, **flags)
    if kind == PARAM_TYPE_NUMERIC:
        try:
            lo, hi = float(v[0]), float(v[1])
        except (IndexError, ValueError):
            raise DeviceProtocolError(f"{what} numeric reply for {label!r} lacks min and max") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise DeviceProtocolError(f"{what} for {label!r} gives the range {lo:g} ... {hi:g}")
        return ParamInfo(label, kind, current, minimum=lo, maximum=hi, **flags)
    return ParamInfo(label, kind, current, **flags)


def parse_dev_param_info_ex(reply: Reply) -> ParamInfo:
    """``DevParamInfoEx``: ``ControlAvailable,StatusAvailable,Label,Current,Type[,...]``; a list (type 2)
    continues ``Count,Entry1,...``, a numeric parameter (type 1) ``Min,Max``."""
    v = reply.values
    if len(v) < 5:
        raise DeviceProtocolError(f"DevParamInfoEx reply {v!r} lacks ControlAvailable, StatusAvailable, Label, "
                                  "Current and Type")
    return _info_rest(v[5:], v[2], v[3], v[4], "DevParamInfoEx", (PARAM_TYPE_LIST,),
                      control=_flag(v[0], "ControlAvailable"), status=_flag(v[1], "StatusAvailable"))


def parse_cam_param_info_ex(reply: Reply) -> ParamInfo:
    """``CamParamInfoEx``: ``Label,Current,Type[,...]``; a list (type 2) or an exposure time (type 4)
    continues ``Count,Entry1,...``, a numeric one ``Min,Max``."""
    v = reply.values
    if len(v) < 3:
        raise DeviceProtocolError(f"CamParamInfoEx reply {v!r} lacks Label, Current and Type")
    return _info_rest(v[3:], v[0], v[1], v[2], "CamParamInfoEx", (PARAM_TYPE_LIST, PARAM_TYPE_TIME))


def parse_param_info(reply: Reply) -> ParamInfo:
    """``DevParamInfo`` / ``CamParamInfo`` (without Ex): ``Label,Current,Type[,Min,Max]``."""
    v = reply.values
    if len(v) < 3:
        raise DeviceProtocolError(f"{reply.name} reply {v!r} lacks Label, Current and Type")
    return _info_rest(v[3:], v[0], v[1], v[2], reply.name or "ParamInfo", ())


@dataclass(frozen=True)
class AcqStatus:
    """``AcqStatus()``: ``busy|idle,Mode``."""

    busy: bool
    mode: str


def parse_acq_status(reply: Reply) -> AcqStatus:
    v = reply.values
    state = v[0].strip().lower() if v else ""
    if state not in ("busy", "idle"):
        raise DeviceProtocolError(f"AcqStatus reply {v!r} does not start with busy or idle")
    return AcqStatus(state == "busy", v[1].strip() if len(v) > 1 else "")


def parse_camera_info(text: str) -> dict[str, str]:
    """``CamParamGet(Setup,CameraInfo)``: the readout's model on the first line, then ``Key: value`` lines
    (CR LF between them) -> {"model", "product_number", "serial", "firmware", "version", ...}; every key
    in lower case with ``_`` for spaces, ``serial number`` shortened to ``serial``."""
    lines = [ln.strip() for ln in str(text).replace("\r\n", "\n").replace("\r", "\n").split("\n")]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise DeviceProtocolError("CamParamGet(Setup,CameraInfo) answered with no text")
    info = {"model": lines[0]}
    for ln in lines[1:]:
        key, sep, value = ln.partition(":")
        if not sep:
            continue
        key = re.sub(r"\s+", "_", key.strip().lower())
        info["serial" if key == "serial_number" else key] = value.strip()
    return info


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
        raise DeviceProtocolError(f"AsyncCommandStatus reply {v!r} lacks Pending, Preparing, Active")
    try:
        pending, preparing, active = (int(x) for x in v[:3])
    except ValueError:
        raise DeviceProtocolError(f"AsyncCommandStatus reply {v!r}: Pending, Preparing, Active are not "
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
