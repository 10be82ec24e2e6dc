"""Simulated SC-1 streak camera firmware: the device side of ``shared/devices/streak-camera-sc1.md``.

The firmware answers USB requests as the camera would: vendor control requests on endpoint 0 (a STALL
where the camera cannot honour one, with the reason left for GET_STATUS), standard string-descriptor
requests (so the host can read the serial number), and frame transfers on bulk endpoint 0x81 with
USB packet semantics (512-byte packets, a transfer ends with a short or zero-length packet).

It is transport-neutral: :mod:`nlos_lab.sim_devices.usb_backend` puts it behind a pyusb backend in-process and
:mod:`nlos_lab.sim_devices.usb_bridge` serves it over a local TCP socket. The byte layouts are written here from
the manual, independently of the driver's packing code, so a packing mistake on either side shows up
in the tests instead of being mirrored.

Frame content comes from ``image_source(ctx) -> (P, T)`` float counts in our (pixel, time) convention;
the firmware rounds and clips to uint16 (flagging saturation), and transposes to the wire's rows of time.
Instant by default (time is simulated on a virtual clock); ``realistic_timing=True`` makes each frame take
``exposure x frames summed + 40 ms`` of real time. Fault knobs are in :class:`SC1Faults`.
"""

from __future__ import annotations

import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nlos_lab.acquisition.limits import SC1_LIMITS
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS

VENDOR_ID = 0x1209
PRODUCT_ID = 0x5C01
EP_IN = 0x81
PACKET_SIZE = 512
READOUT_S = 0.040

# vendor requests (manual, "Vendor requests")
_GET_INFO, _SET_PARAM, _GET_PARAM, _START, _ABORT, _GET_STATUS, _GET_TIME_AXIS = (
    0x01, 0x10, 0x11, 0x20, 0x21, 0x30, 0x31)
_IN_REQUESTS = {_GET_INFO, _GET_PARAM, _GET_STATUS, _GET_TIME_AXIS}
_OUT_REQUESTS = {_SET_PARAM, _START, _ABORT}

STATE_IDLE, STATE_EXPOSING, STATE_READOUT, STATE_ERROR = 0, 1, 2, 3
ERR_NONE, ERR_RANGE, ERR_BUSY, ERR_NO_TRIGGER, ERR_TUBE, ERR_UNKNOWN = 0, 1, 2, 3, 4, 5

TIME_RANGES_S = SC1_LIMITS["time_range_s"].choices
# parameter id -> (name, power-up value)
PARAMS = {
    1: ("time_range_s", 1e-9),
    2: ("mcp_gain", 0.0),
    3: ("exposure_s", 10e-3),
    4: ("trigger_mode", 0.0),
    5: ("frames_summed", 1.0),
    6: ("trigger_delay_s", 0.0),
    7: ("shutter_open", 0.0),
}

SWEEP_NONLINEARITY = 0.03
"""The simulated tube's sweep: row u in (0, 1) is at ``range * (u + a u (1 - u))``, a = 0.03 (3 %)."""


def param_allowed(param_id: int, value: float) -> bool:
    """The manual's allowed values of each parameter (the SC-1's limits table); trigger mode and shutter
    travel as 0.0 / 1.0."""
    if param_id not in PARAMS or not np.isfinite(value):
        return False
    name = PARAMS[param_id][0]
    if name in ("trigger_mode", "shutter_open"):
        return value in (0.0, 1.0)
    return SC1_LIMITS[name].allows(value)


def sweep_time_axis_s(time_range_s: float, height: int,
                      nonlinearity: float = SWEEP_NONLINEARITY) -> np.ndarray:
    """Calibrated centre time of each row, (height,) s since the sweep start (float64)."""
    u = (np.arange(height) + 0.5) / height
    return time_range_s * (u + nonlinearity * u * (1.0 - u))


class Stall(Exception):
    """Endpoint 0 answers the request with a STALL; ``code`` is what GET_STATUS will then report."""

    def __init__(self, code: int, why: str):
        super().__init__(why)
        self.code = code


class Gone(Exception):
    """The camera is not on the bus (unplugged, or it dropped off during this transfer)."""


class NoData(Exception):
    """Nothing arrived on the bulk endpoint within the timeout."""


class Overflow(Exception):
    """The host's buffer was not a whole number of packets and the device sent more than fits."""


@dataclass
class SC1Faults:
    """Fault knobs. Counters apply to the next frames sent and count down as they are used."""

    crc_errors: int = 0               # next k frames: payload corrupted after the CRC was computed
    header_errors: int = 0            # next k frames: header magic corrupted
    missed_triggers: int = 0          # next k frames (external trigger mode): flag "trigger missed"
    stall_next: int | None = None     # next vendor request other than GET_STATUS STALLs with this code
    disconnect_mid_frame: int | None = None  # drop off the bus halfway through the k-th next frame (0 = next)
    disconnect_after_bytes: int | None = None  # where in that frame (default: half, whole packets)
    tube_protection_at_frame: int | None = None  # overexposure trips on frame k of the next acquisition
    laser_sync: bool = True           # laser sync present (external trigger mode needs it)
    overexposure_fraction: float = 0.05  # tube protection trips when more of a frame's pixels saturate
    stuck: bool = False               # firmware hang: says "exposing" but never sends a frame


@dataclass(frozen=True)
class FrameContext:
    """What an image source needs to render one frame."""

    settings: dict
    frame_index: int          # since power-up
    acquisition_frame: int    # 0 ... n-1 within this START
    width: int
    height: int
    time_axis_s: np.ndarray   # (height,) calibrated row centres, s since the sweep start


def ramp_pattern(ctx: FrameContext) -> np.ndarray:
    """Default content: a deterministic (P, T) ramp, distinct along both axes, so layouts can be checked."""
    p = np.arange(ctx.width)[:, None]
    t = np.arange(ctx.height)[None, :]
    return (100 + 7 * p + 131 * t + 17 * (ctx.frame_index % 5)) % 60000.0


@dataclass
class _Transfer:
    data: bytes
    offset: int = 0
    cut_at: int | None = None  # drop off the bus when the host reads past this byte


@dataclass
class _Acquisition:
    total: int
    generated: int = 0
    started_ns: int = 0
    started_monotonic: float = 0.0
    frame_period_s: float = 0.0
    exposure_total_s: float = 0.0


class SC1Firmware:
    """One simulated SC-1 on a simulated USB bus (attach/detach with :meth:`unplug` / :meth:`replug`)."""

    def __init__(self, serial: str = "SC1SIM0001", *, width: int = DEFAULT_PIXELS, height: int = DEFAULT_BINS,
                 image_source: Callable[[FrameContext], np.ndarray] | None = None,
                 realistic_timing: bool = False, vendor_id: int = VENDOR_ID, product_id: int = PRODUCT_ID,
                 firmware_version: str = "1.0-sim", bus: int = 1, address: int = 5,
                 temperature_c: float = -20.0):
        if not (1 <= width <= 65535 and 1 <= height <= 65535):
            raise ValueError(f"width and height must be 1 ... 65535, got {width} x {height}")
        if len(serial.encode("ascii")) > 16 or len(firmware_version.encode("ascii")) > 8:
            raise ValueError("serial is at most 16 ASCII characters, firmware version at most 8")
        self.serial = serial
        self.width, self.height = int(width), int(height)
        self.image_source = image_source or ramp_pattern
        self.realistic_timing = realistic_timing
        self.vendor_id, self.product_id = vendor_id, product_id
        self.firmware_version = firmware_version
        self.bus = bus
        self.address = address
        self.temperature_c = temperature_c
        self.faults = SC1Faults()
        self.attached = True
        self.generation = 0          # bumps on every re-enumeration; old handles are stale
        self.frames_sent = 0         # transfers completed since construction (for tests)
        self.bytes_before_disconnect: int | None = None  # bytes of the cut frame the host had read
        # every control request seen: (bmRequestType, bRequest, wValue, wIndex, OUT data or IN length)
        self.requests: list[tuple[int, int, int, int, bytes | int]] = []
        self._cond = threading.Condition(threading.RLock())
        self._power_up()

    # ----------------------------------------------------------------------------------- bus / power
    def _power_up(self) -> None:
        self._params = {pid: value for pid, (_, value) in PARAMS.items()}
        self._state = STATE_IDLE
        self._last_error = ERR_NONE
        self._frame_index = 0
        self._virtual_ns = 0
        self._power_up_monotonic = time.monotonic()
        self._acq: _Acquisition | None = None
        self._pending: _Transfer | None = None

    def unplug(self) -> None:
        """Drop off the bus (cable pulled or supply failed): every transfer now fails."""
        with self._cond:
            self.attached = False
            self._acq = None
            self._pending = None
            self._cond.notify_all()

    def replug(self) -> None:
        """Come back: a new device address, power-up state (frame index 0, parameters at defaults)."""
        with self._cond:
            self.address = self.address % 127 + 1
            self.generation += 1
            self._power_up()
            self.attached = True

    def descriptors(self) -> dict:
        """USB descriptors as plain fields (one configuration, interface 0, bulk IN 0x81 of 512 bytes)."""
        return {
            "device": dict(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                           bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=self.vendor_id,
                           idProduct=self.product_id, bcdDevice=0x0100, iManufacturer=1, iProduct=2,
                           iSerialNumber=3, bNumConfigurations=1, speed=3),
            "configuration": dict(bLength=9, bDescriptorType=2, wTotalLength=25, bNumInterfaces=1,
                                  bConfigurationValue=1, iConfiguration=0, bmAttributes=0xC0, bMaxPower=50),
            "interface": dict(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
                              bNumEndpoints=1, bInterfaceClass=0xFF, bInterfaceSubClass=0,
                              bInterfaceProtocol=0, iInterface=0),
            "endpoints": [dict(bLength=7, bDescriptorType=5, bEndpointAddress=EP_IN, bmAttributes=2,
                               wMaxPacketSize=PACKET_SIZE, bInterval=0, bRefresh=0, bSynchAddress=0)],
            "strings": {1: "nlos-lab simulated devices", 2: "SC-1 streak camera", 3: self.serial},
        }

    def parameters(self) -> dict:
        """The current parameters by name (float64 values as on the wire)."""
        with self._cond:
            return {name: self._params[pid] for pid, (name, _) in PARAMS.items()}

    def bus_state(self) -> dict:
        with self._cond:
            return {"attached": self.attached, "address": self.address, "bus": self.bus,
                    "generation": self.generation}

    # ------------------------------------------------------------------------------- control endpoint
    def control(self, bm_request_type: int, b_request: int, w_value: int, w_index: int,
                data: bytes | None = None, length: int = 0) -> bytes:
        """One control transfer. Returns the IN data (at most ``length`` bytes) or b"" for OUT.

        Raises :class:`Stall` for a request the camera cannot honour and :class:`Gone` when detached.
        """
        with self._cond:
            if not self.attached:
                raise Gone("SC-1 is not on the bus")
            self.requests.append((bm_request_type, b_request, w_value, w_index,
                                  length if bm_request_type & 0x80 else bytes(data or b"")))
            self._advance()
            if bm_request_type == 0x80 and b_request == 0x06:  # standard GET_DESCRIPTOR, device
                return self._get_descriptor(w_value, w_index)[:length]
            try:
                reply = self._vendor(bm_request_type, b_request, w_value, data or b"")
            except Stall as stall:
                self._last_error = stall.code
                raise
            return reply[:length]

    def _get_descriptor(self, w_value: int, w_index: int) -> bytes:
        kind, index = w_value >> 8, w_value & 0xFF
        if kind != 3:  # descriptors other than strings come from the backend's tables
            raise Stall(ERR_UNKNOWN, f"GET_DESCRIPTOR type {kind} is not served over endpoint 0 here")
        if index == 0:
            return bytes([4, 3, 0x09, 0x04])  # LANGID en-US
        strings = self.descriptors()["strings"]
        if index not in strings:
            raise Stall(ERR_UNKNOWN, f"no string descriptor {index}")
        body = strings[index].encode("utf-16-le")
        return bytes([2 + len(body), 3]) + body

    def _vendor(self, bm_request_type: int, b_request: int, w_value: int, data: bytes) -> bytes:
        if b_request in _IN_REQUESTS:
            if bm_request_type != 0xC0:
                raise Stall(ERR_UNKNOWN, f"request {b_request:#04x} is IN and needs bmRequestType 0xC0")
        elif b_request in _OUT_REQUESTS:
            if bm_request_type != 0x40:
                raise Stall(ERR_UNKNOWN, f"request {b_request:#04x} is OUT and needs bmRequestType 0x40")
        else:
            raise Stall(ERR_UNKNOWN, f"unknown request {b_request:#04x}")
        if b_request != _GET_STATUS and self.faults.stall_next is not None:
            code, self.faults.stall_next = self.faults.stall_next, None
            raise Stall(code, "injected STALL")
        if b_request == _GET_INFO:
            return self._info()
        if b_request == _GET_STATUS:
            return self._status()
        if b_request == _GET_TIME_AXIS:
            axis = sweep_time_axis_s(self._params[1], self.height)
            return axis.astype("<f4").tobytes()
        if b_request == _GET_PARAM:
            if w_value not in self._params:
                raise Stall(ERR_RANGE, f"no parameter {w_value}")
            return struct.pack("<d", self._params[w_value])
        if b_request == _SET_PARAM:
            return self._set_param(w_value, data)
        if b_request == _START:
            return self._start(w_value)
        # ABORT: stop, drop the frames not yet sent (a transfer being read included), clear the error
        self._acq = None
        self._pending = None
        self._state = STATE_IDLE
        self._last_error = ERR_NONE
        self._cond.notify_all()
        return b""

    def _info(self) -> bytes:
        head = struct.pack("<4sHHHBB", b"SC1I", 1, self.width, self.height, 16, 0)
        serial = self.serial.encode("ascii").ljust(16, b"\0")
        firmware = self.firmware_version.encode("ascii").ljust(8, b"\0")
        body = head + serial + firmware
        return body.ljust(64, b"\0")

    def _status(self) -> bytes:
        remaining = 0 if self._acq is None else self._acq.total - self._acq.generated
        remaining += 1 if self._pending is not None else 0
        return struct.pack("<BBHf", self._state, self._last_error, min(remaining, 65535), self.temperature_c)

    def _set_param(self, param_id: int, data: bytes) -> bytes:
        if param_id not in self._params:
            raise Stall(ERR_RANGE, f"no parameter {param_id}")
        if len(data) != 8:
            raise Stall(ERR_UNKNOWN, f"SET_PARAM carries 8 bytes, got {len(data)}")
        if self._busy():
            raise Stall(ERR_BUSY, "parameter change during an acquisition")
        (value,) = struct.unpack("<d", data)
        if not param_allowed(param_id, value):
            raise Stall(ERR_RANGE, f"parameter {param_id} value {value!r} out of range")
        if param_id == 1:
            value = min(TIME_RANGES_S, key=lambda t: abs(t - value))
        self._params[param_id] = float(value)
        return b""

    def _busy(self) -> bool:
        return self._acq is not None or self._pending is not None

    def _start(self, n_frames: int) -> bytes:
        if not SC1_LIMITS["n_frames"].allows(n_frames):
            raise Stall(ERR_RANGE, f"START needs 1 ... 65535 frames, got {n_frames}")
        if self._busy():
            raise Stall(ERR_BUSY, "START during an acquisition")
        exposure_total = self._params[3] * self._params[5]
        self._acq = _Acquisition(total=n_frames, started_ns=self._now_ns(),
                                 started_monotonic=time.monotonic(),
                                 frame_period_s=exposure_total + READOUT_S, exposure_total_s=exposure_total)
        self._state = STATE_EXPOSING
        self._last_error = ERR_NONE
        self._cond.notify_all()
        return b""

    # ------------------------------------------------------------------------------------- timing
    def _now_ns(self) -> int:
        if self.realistic_timing:
            return int((time.monotonic() - self._power_up_monotonic) * 1e9)
        return self._virtual_ns

    def _frame_due_monotonic(self, k: int) -> float:
        assert self._acq is not None
        return self._acq.started_monotonic + (k + 1) * self._acq.frame_period_s

    def _advance(self) -> None:
        """Update the state from the clock (realistic timing) — exposing, reading out, idle."""
        acq = self._acq
        if acq is None:
            if self._state != STATE_ERROR:
                self._state = STATE_READOUT if self._pending is not None else STATE_IDLE
            return
        if self.realistic_timing:
            due = self._frame_due_monotonic(acq.generated)
            self._state = STATE_READOUT if time.monotonic() >= due - READOUT_S else STATE_EXPOSING
        else:
            self._state = STATE_EXPOSING

    # ------------------------------------------------------------------------------------- frames
    def _next_frame(self) -> _Transfer | None:
        """Make the acquisition's next frame transfer, or None (no acquisition, or it stopped in error)."""
        acq = self._acq
        if acq is None:
            return None
        k = acq.generated
        trigger_external = self._params[4] == 1.0
        if trigger_external and not self.faults.laser_sync:
            self._fail(ERR_NO_TRIGGER)
            return None
        if self.faults.tube_protection_at_frame is not None and k >= self.faults.tube_protection_at_frame:
            self.faults.tube_protection_at_frame = None
            self._params[7] = 0.0  # shutter closed
            self._params[2] = 0.0  # gain 0
            self._fail(ERR_TUBE)
            return None
        settings = {name: self._params[pid] for pid, (name, _) in PARAMS.items()}
        ctx = FrameContext(settings=settings, frame_index=self._frame_index, acquisition_frame=k,
                           width=self.width, height=self.height,
                           time_axis_s=sweep_time_axis_s(self._params[1], self.height))
        counts = np.asarray(self.image_source(ctx), dtype=np.float64)
        if counts.shape != (self.width, self.height):
            raise RuntimeError(f"image source returned {counts.shape}, "
                               f"expected ({self.width}, {self.height})")
        image = np.clip(np.rint(np.nan_to_num(counts, nan=0.0)), 0, 65535).astype("<u2")
        saturated = int(np.count_nonzero(image == 65535))
        if saturated > self.faults.overexposure_fraction * image.size and self._params[7] == 1.0:
            self._params[7] = 0.0  # the tube protects itself: shutter closed, gain 0, frame not sent
            self._params[2] = 0.0
            self._fail(ERR_TUBE)
            return None
        flags = 0x0001 if saturated else 0
        if trigger_external and self.faults.missed_triggers > 0:
            self.faults.missed_triggers -= 1
            flags |= 0x0002
        payload = bytearray(np.ascontiguousarray(image.T).tobytes())  # rows of time on the wire
        crc = zlib.crc32(payload) & 0xFFFFFFFF
        timestamp_ns = acq.started_ns + int(round((k * acq.frame_period_s + acq.exposure_total_s) * 1e9))
        if self.realistic_timing:
            timestamp_ns = self._now_ns() - int(READOUT_S * 1e9)
        else:
            self._virtual_ns = acq.started_ns + int(round((k + 1) * acq.frame_period_s * 1e9))
        magic = b"SC1F"
        if self.faults.header_errors > 0:
            self.faults.header_errors -= 1
            magic = b"SC1X"
        if self.faults.crc_errors > 0:
            self.faults.crc_errors -= 1
            payload[len(payload) // 3] ^= 0x5A
        header = struct.pack("<4sHHIHHHHQdII", magic, 1, 64, self._frame_index, self.width, self.height, 2,
                             flags, timestamp_ns, self._params[3], len(payload), crc).ljust(64, b"\0")
        self._frame_index = (self._frame_index + 1) & 0xFFFFFFFF
        acq.generated += 1
        if acq.generated >= acq.total:
            self._acq = None
        transfer = _Transfer(header + bytes(payload))
        if self.faults.disconnect_mid_frame is not None:
            if self.faults.disconnect_mid_frame <= 0:
                self.faults.disconnect_mid_frame = None
                cut = self.faults.disconnect_after_bytes
                transfer.cut_at = (len(transfer.data) // 2) // PACKET_SIZE * PACKET_SIZE if cut is None else cut
            else:
                self.faults.disconnect_mid_frame -= 1
        return transfer

    def _fail(self, code: int) -> None:
        self._acq = None
        self._state = STATE_ERROR
        self._last_error = code

    def bulk_read(self, endpoint: int, length: int, timeout_s: float) -> bytes:
        """Read up to ``length`` bytes from the IN endpoint with packet semantics (see the module doc)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            if not self.attached:
                raise Gone("SC-1 is not on the bus")
            if endpoint != EP_IN:
                raise Stall(ERR_UNKNOWN, f"no endpoint {endpoint:#04x}")
            generation = self.generation
            if self._pending is None and self._acq is not None and self.faults.stuck:
                self._cond.wait(max(0.0, deadline - time.monotonic()))  # the host's timeout runs out
                raise NoData("no frame on endpoint 0x81 within the timeout")
            while self._pending is None:
                if self._acq is None:
                    if self.realistic_timing:
                        self._cond.wait(max(0.0, deadline - time.monotonic()))
                    if not self.attached or self.generation != generation:
                        raise Gone("SC-1 dropped off the bus")
                    if self._pending is None and (self._acq is None or time.monotonic() >= deadline):
                        raise NoData("no frame on endpoint 0x81 within the timeout")
                    continue
                if self.realistic_timing:
                    wait_s = self._frame_due_monotonic(self._acq.generated) - time.monotonic()
                    if wait_s > 0:
                        if time.monotonic() + wait_s > deadline:
                            self._cond.wait(max(0.0, deadline - time.monotonic()))
                            if not self.attached or self.generation != generation:
                                raise Gone("SC-1 dropped off the bus")
                            if time.monotonic() >= deadline:
                                raise NoData("no frame on endpoint 0x81 within the timeout")
                            continue
                        self._cond.wait(wait_s)
                        if not self.attached or self.generation != generation:
                            raise Gone("SC-1 dropped off the bus")
                        continue
                self._pending = self._next_frame()
                if self._pending is None:
                    raise NoData("no frame on endpoint 0x81 within the timeout")
            return self._read_pending(length)

    def _read_pending(self, length: int) -> bytes:
        tr = self._pending
        assert tr is not None
        remaining = len(tr.data) - tr.offset
        if length % PACKET_SIZE and remaining > length:
            self._pending = None
            raise Overflow(f"buffer of {length} bytes is not a whole number of {PACKET_SIZE}-byte packets")
        n = min(length, remaining)
        if tr.cut_at is not None and tr.offset + n > tr.cut_at:
            self.bytes_before_disconnect = tr.offset
            self.unplug()
            raise Gone("SC-1 dropped off the bus in the middle of a frame")
        chunk = tr.data[tr.offset:tr.offset + n]
        tr.offset += n
        ends_short = n < length or (tr.offset == len(tr.data) and len(tr.data) % PACKET_SIZE != 0)
        if ends_short:  # short packet or zero-length packet: the transfer is complete
            self._pending = None
            self.frames_sent += 1
        self._advance()
        return chunk
