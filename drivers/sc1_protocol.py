"""SC-1 streak camera wire protocol (host side): request codes, parameter ids and byte layouts.

Everything here follows ``shared/devices/streak-camera-sc1.md``: control is vendor requests on
endpoint 0 (``bmRequestType`` 0xC0 for IN, 0x40 for OUT), multi-byte values little-endian; frames
arrive on bulk endpoint 0x81 as one transfer each, a 64-byte header then the payload.

Pure functions, no I/O: the driver in :mod:`nlos_lab.drivers.sc1` does the USB calls. Parse functions raise
:class:`FrameDamagedError` / :class:`~nlos_lab.errors.DeviceProtocolError` with what did not check.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import DeviceProtocolError

DEFAULT_VID = 0x1209
DEFAULT_PID = 0x5C01
INTERFACE = 0
EP_FRAMES_IN = 0x81
BULK_PACKET_SIZE = 512

REQTYPE_IN = 0xC0   # device-to-host | vendor | device recipient
REQTYPE_OUT = 0x40  # host-to-device | vendor | device recipient

GET_INFO = 0x01
SET_PARAM = 0x10
GET_PARAM = 0x11
START = 0x20
ABORT = 0x21
GET_STATUS = 0x30
GET_TIME_AXIS = 0x31

INFO_SIZE = 64
STATUS_SIZE = 8
PARAM_SIZE = 8
HEADER_SIZE = 64

INFO_MAGIC = b"SC1I"
FRAME_MAGIC = b"SC1F"
PROTOCOL_VERSION = 1
HEADER_VERSION = 1

PARAM_TIME_RANGE = 1
PARAM_MCP_GAIN = 2
PARAM_EXPOSURE = 3
PARAM_TRIGGER_MODE = 4
PARAM_FRAMES_SUMMED = 5
PARAM_TRIGGER_DELAY = 6
PARAM_SHUTTER = 7

FLAG_SATURATED = 0x0001
FLAG_MISSED_TRIGGER = 0x0002

STATE_NAMES = {0: "idle", 1: "exposing", 2: "reading out", 3: "error"}
ERROR_NONE = 0
ERROR_OUT_OF_RANGE = 1
ERROR_BUSY = 2
ERROR_NO_TRIGGER = 3
ERROR_TUBE_PROTECTION = 4
ERROR_UNKNOWN_REQUEST = 5
ERROR_NAMES = {
    ERROR_NONE: "none",
    ERROR_OUT_OF_RANGE: "value out of range",
    ERROR_BUSY: "busy (parameter change during an acquisition)",
    ERROR_NO_TRIGGER: "no trigger (external mode, no laser sync seen)",
    ERROR_TUBE_PROTECTION: "tube protection (overexposure; shutter closed, gain set to 0)",
    ERROR_UNKNOWN_REQUEST: "unknown request",
}

# magic, protocol version, width, height, bits per pixel, reserved, serial (16), firmware (8)
_INFO = struct.Struct("<4sHHHBB16s8s")
# state, last error, frames remaining, sensor temperature (deg C)
_STATUS = struct.Struct("<BBHf")
# magic, header version, header size, frame index, width, height, bytes per pixel, flags,
# timestamp (ns since power-up), exposure (s), payload size, payload CRC-32
_HEADER = struct.Struct("<4sHHIHHHHQdII")
_PARAM = struct.Struct("<d")


class FrameDamagedError(DeviceProtocolError):
    """One frame did not check (magic, sizes or CRC): it was damaged in transfer and must be re-acquired."""


@dataclass(frozen=True)
class Info:
    protocol_version: int
    width: int
    height: int
    bits_per_pixel: int
    serial: str
    firmware: str


@dataclass(frozen=True)
class Status:
    state: int
    last_error: int
    frames_remaining: int
    temperature_c: float

    @property
    def state_name(self) -> str:
        return STATE_NAMES.get(self.state, f"unknown state {self.state}")

    @property
    def error_name(self) -> str:
        return ERROR_NAMES.get(self.last_error, f"unknown error code {self.last_error}")


@dataclass(frozen=True)
class FrameHeader:
    frame_index: int
    width: int
    height: int
    bytes_per_pixel: int
    flags: int
    timestamp_ns: int
    exposure_s: float
    payload_size: int
    payload_crc: int


def _ascii_field(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")


def parse_info(data: bytes) -> Info:
    """Decode the 64-byte GET_INFO reply."""
    data = bytes(data)
    if len(data) != INFO_SIZE:
        raise DeviceProtocolError(f"GET_INFO returned {len(data)} bytes, the manual says {INFO_SIZE}")
    magic, version, width, height, bpp, _reserved, serial, firmware = _INFO.unpack_from(data)
    if magic != INFO_MAGIC:
        raise DeviceProtocolError(f"GET_INFO magic is {magic!r}, expected {INFO_MAGIC!r}: not an SC-1?")
    return Info(version, width, height, bpp, _ascii_field(serial), _ascii_field(firmware))


def parse_status(data: bytes) -> Status:
    """Decode the 8-byte GET_STATUS reply."""
    data = bytes(data)
    if len(data) != STATUS_SIZE:
        raise DeviceProtocolError(f"GET_STATUS returned {len(data)} bytes, the manual says {STATUS_SIZE}")
    state, last_error, remaining, temperature = _STATUS.unpack(data)
    return Status(state, last_error, remaining, float(temperature))


def pack_param(value: float) -> bytes:
    """The 8-byte data stage of SET_PARAM: the value as a little-endian float64."""
    return _PARAM.pack(float(value))


def parse_param(data: bytes) -> float:
    data = bytes(data)
    if len(data) != PARAM_SIZE:
        raise DeviceProtocolError(f"GET_PARAM returned {len(data)} bytes, the manual says {PARAM_SIZE}")
    return _PARAM.unpack(data)[0]


def parse_time_axis(data: bytes, height: int) -> np.ndarray:
    """Decode GET_TIME_AXIS: ``height`` little-endian float32 seconds -> float64 (height,)."""
    data = bytes(data)
    if len(data) != 4 * height:
        raise DeviceProtocolError(f"GET_TIME_AXIS returned {len(data)} bytes, expected 4 x {height} rows")
    axis = np.frombuffer(data, dtype="<f4").astype(np.float64)
    if not np.all(np.isfinite(axis)) or np.any(np.diff(axis) <= 0):
        raise DeviceProtocolError("GET_TIME_AXIS is not a finite, strictly increasing list of times")
    return axis


def parse_header(data: bytes) -> FrameHeader:
    """Decode and check a frame header (magic, header version and size, bytes per pixel)."""
    if len(data) < HEADER_SIZE:
        raise FrameDamagedError(f"transfer of {len(data)} bytes is shorter than the "
                                f"{HEADER_SIZE}-byte header")
    (magic, version, size, index, width, height, bytes_pp, flags, ts_ns, exposure,
     payload_size, crc) = _HEADER.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise FrameDamagedError(f"frame magic is {bytes(magic)!r}, expected {FRAME_MAGIC!r}")
    if version != HEADER_VERSION or size != HEADER_SIZE:
        raise FrameDamagedError(f"frame header version {version} size {size}, expected "
                                f"version {HEADER_VERSION} size {HEADER_SIZE}")
    if bytes_pp != 2:
        raise FrameDamagedError(f"frame says {bytes_pp} bytes per pixel, the SC-1 sends 2")
    return FrameHeader(index, width, height, bytes_pp, flags, ts_ns, exposure, payload_size, crc)


def parse_frame(transfer: bytes, width: int, height: int) -> tuple[FrameHeader, np.ndarray]:
    """Check one frame transfer and return its header and the image in wire layout (height, width).

    Checks: header magic/version/size, the frame's width and height against the camera's, the payload
    size against ``height x width x 2`` and against the bytes received, and the CRC-32 (zlib) of the
    payload. Any failure raises :class:`FrameDamagedError`; no image is returned from a bad frame.
    """
    transfer = bytes(transfer)
    header = parse_header(transfer)
    if (header.width, header.height) != (width, height):
        raise FrameDamagedError(f"frame is {header.width} x {header.height}, "
                                f"the camera is {width} x {height}")
    expected = width * height * 2
    if header.payload_size != expected:
        raise FrameDamagedError(f"frame payload size field is {header.payload_size}, expected {expected}")
    payload = transfer[HEADER_SIZE:]
    if len(payload) != expected:
        raise FrameDamagedError(f"received {len(payload)} payload bytes, the header says {expected}")
    crc = zlib.crc32(payload) & 0xFFFFFFFF
    if crc != header.payload_crc:
        raise FrameDamagedError(f"payload CRC-32 is {crc:#010x}, the header says {header.payload_crc:#010x}")
    image = np.frombuffer(payload, dtype="<u2").reshape(height, width)
    return header, image
