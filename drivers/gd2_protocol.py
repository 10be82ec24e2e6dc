"""GD-2 wire protocol (host side): framing, checksums, reply parsing and the ERR-code mapping.

Every line in both directions is ``BODY*HH\\n`` where ``HH`` is the XOR of the bytes of ``BODY`` as two
upper-case hex digits (see docs/devices_gd2.md for the choices made where the manual is silent).
"""

from __future__ import annotations

import re

from nlos_lab.errors import (
    DeviceProtocolError,
    DeviceRefusedError,
    GalvoBusyError,
    GalvoCommandError,
    InterlockError,
    InvalidParameterError,
    LimitError,
    NotArmedError,
    ServoFaultError,
)

BAUDRATE = 115_200
MAX_LINE_BYTES = 80
"""Longest line, counted with its ``*HH`` checksum and without the ``\\n``."""
BANNER = "GD2 READY"
BANNER_WAIT_S = 2.0
"""The manual: the board sends its banner within 2 s of a reset."""
BANNER_GIVE_UP_S = 2.5
"""The manual: a host that sees no banner in 2.5 s sends ``*IDN?`` once."""
STATUS_BITS = {"armed": 0, "moving": 1, "x_servo_fault": 2, "y_servo_fault": 3, "over_temperature": 4,
               "interlock_open": 5}

_HEX = frozenset(b"0123456789ABCDEF")


class FrameError(DeviceProtocolError):
    """A received line is not a valid ``BODY*HH`` frame (missing or wrong checksum, not ASCII)."""


def checksum(body: bytes) -> int:
    """XOR of all bytes of ``body``."""
    value = 0
    for byte in body:
        value ^= byte
    return value


def frame(body: str) -> bytes:
    """The bytes the host sends for a command body: ``BODY*HH\\n``."""
    try:
        raw = body.encode("ascii")
    except UnicodeEncodeError as err:
        raise InvalidParameterError(f"GD-2 commands are ASCII, got {body!r}") from err
    if b"\n" in raw or b"\r" in raw:
        raise InvalidParameterError(f"a GD-2 command must be a single line, got {body!r}")
    line = raw + b"*%02X" % checksum(raw)
    if len(line) > MAX_LINE_BYTES:
        raise InvalidParameterError(
            f"GD-2 lines are at most {MAX_LINE_BYTES} bytes, {body!r} makes {len(line)}")
    return line + b"\n"


def unframe(line: bytes) -> str:
    """The body of a received line (without its ``\\n``); FrameError if the frame or checksum is bad.

    A trailing ``\\r`` is tolerated. The checksum must be two upper-case hex digits after the last ``*``.
    """
    if line.endswith(b"\r"):
        line = line[:-1]
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 3:
        raise FrameError(f"line without a '*HH' checksum: {line!r}")
    body, digits = line[:star], line[star + 1:]
    if not set(digits) <= _HEX:
        raise FrameError(f"checksum {digits!r} is not two upper-case hex digits in {line!r}")
    if int(digits, 16) != checksum(body):
        raise FrameError(f"checksum mismatch in {line!r}: body XOR is {checksum(body):02X}")
    if any(b < 0x20 or b > 0x7E for b in body):
        raise FrameError(f"non-printable bytes in {line!r}")
    return body.decode("ascii")


# replies ---------------------------------------------------------------------------------------------
_INT = r"-?\d+"
_RE_OK = re.compile(r"OK")
_RE_MOVE = re.compile(r"OK (\d+)")
_RE_POS = re.compile(rf"POS ({_INT}) ({_INT})")
_RE_STAT = re.compile(r"STAT ([0-9A-Fa-f]{1,2})")
_RE_LIM = re.compile(rf"LIM ({_INT}) ({_INT})")
_RE_VPD = re.compile(r"VPD (\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)")
_RE_IDN = re.compile(r"GD2,([^,]+),([^,]+)")
_RE_FAULT = re.compile(r"FAULT ([0-9A-Fa-f]{1,2})")
_RE_ERR = re.compile(r"ERR (\d+)(?: (.*))?")


def parse_ok(body: str):
    return () if _RE_OK.fullmatch(body) else None


def parse_move(body: str):
    """``OK <settle_us>`` -> settle time in seconds."""
    m = _RE_MOVE.fullmatch(body)
    return None if m is None else int(m.group(1)) * 1e-6


def parse_pos(body: str):
    m = _RE_POS.fullmatch(body)
    return None if m is None else (int(m.group(1)), int(m.group(2)))


def parse_stat(body: str):
    m = _RE_STAT.fullmatch(body)
    return None if m is None else int(m.group(1), 16)


def parse_lim(body: str):
    m = _RE_LIM.fullmatch(body)
    return None if m is None else (int(m.group(1)), int(m.group(2)))


def parse_vpd(body: str):
    m = _RE_VPD.fullmatch(body)
    if m is None:
        return None
    value = float(m.group(1))
    return value if value > 0 else None


def parse_idn(body: str):
    """``GD2,<serial>,<firmware>`` -> (serial, firmware)."""
    m = _RE_IDN.fullmatch(body)
    return None if m is None else (m.group(1), m.group(2))


def parse_fault(body: str):
    """``FAULT <flags>`` -> flags, or None for any other line."""
    m = _RE_FAULT.fullmatch(body)
    return None if m is None else int(m.group(1), 16)


def parse_err(body: str):
    """``ERR <code> <word>`` -> (code, word), or None for any other line."""
    m = _RE_ERR.fullmatch(body)
    return None if m is None else (int(m.group(1)), m.group(2) or "")


ERR_CHECKSUM = 1
ERR_UNKNOWN = 2
ERR_ARGUMENT = 3
ERR_LIMITS = 4
ERR_NOT_ARMED = 5
ERR_SERVO = 6
ERR_INTERLOCK = 7
ERR_BUSY = 8
RETRYABLE_ERRORS = frozenset({ERR_CHECKSUM, ERR_BUSY})
"""ERR codes after which the command was not executed and may simply be sent again."""

_ERROR_CLASSES: dict[int, tuple[type[DeviceRefusedError], str]] = {
    ERR_CHECKSUM: (GalvoCommandError, "the board saw a bad checksum"),
    ERR_UNKNOWN: (GalvoCommandError, "unknown command"),
    ERR_ARGUMENT: (GalvoCommandError, "bad argument"),
    ERR_LIMITS: (LimitError, "out of the board's soft limits"),
    ERR_NOT_ARMED: (NotArmedError, "not armed"),
    ERR_SERVO: (ServoFaultError, "servo fault (did not settle within 50 ms or a servo reports a fault)"),
    ERR_INTERLOCK: (InterlockError, "the laser safety interlock is open"),
    ERR_BUSY: (GalvoBusyError, "busy with a previous command"),
}


def error_for(command: str, code: int, word: str) -> DeviceRefusedError:
    """The exception for the board's ``ERR <code> <word>`` reply to ``command``."""
    cls, meaning = _ERROR_CLASSES.get(code, (DeviceRefusedError, "unknown error code"))
    return cls(f"GD-2 refused {command!r}: ERR {code} {word} ({meaning})", code=code)
