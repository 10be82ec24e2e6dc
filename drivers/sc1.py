"""SC-1 streak camera driver over pyusb (``shared/devices/streak-camera-sc1.md``).

Layers: :class:`SC1Camera` (the :class:`~nlos_lab.acquisition.devices.StreakCamera` hooks) ->
:mod:`nlos_lab.drivers.sc1_protocol`
(byte layouts) -> pyusb (``usb.core.find(..., backend=...)``, ``ctrl_transfer``, ``read``). The pyusb
backend is passed in: ``None`` picks pyusb's default (libusb on a real bench), a simulated bus from
``sim_devices`` exercises the same calls.

Behaviour the manual leaves to the host (see docs/devices_sc1.md):
- Frames are read from endpoint 0x81 in 64 KiB reads (a whole number of 512-byte packets); a read that
  returns fewer bytes than asked (a short or zero-length packet) ends the frame's transfer.
- A frame whose magic, sizes or CRC-32 do not check is dropped; after the acquisition the missing frames
  are asked for again with a new START, at most ``max_frame_retries`` times (default 3), then
  :class:`~nlos_lab.acquisition.devices.FrameTransferError` carries the good frames.
- A STALL on endpoint 0 (``USBError`` with errno EPIPE) is followed by GET_STATUS and turned into the
  error its "last error" names. While waiting for a frame, GET_STATUS is polled too, so an acquisition
  that stopped in the camera (no trigger, tube protection) raises that error instead of timing out.
- ``ENODEV`` (the device left the bus) becomes :class:`~nlos_lab.errors.DeviceDisconnectedError`
  (chained); :meth:`SC1Camera.reconnect` finds the camera again by VID:PID and serial.
"""

from __future__ import annotations

import errno
import logging
import time

import usb.core
import usb.util
from nlos_lab.drivers import sc1_protocol as proto

from nlos_lab.acquisition.devices import (
    CameraSettings,
    CameraStatus,
    Frame,
    Identity,
    StreakCamera,
    TriggerMode,
    validate_camera_setting,
)
from nlos_lab.acquisition.limits import SC1_LIMITS
from nlos_lab.errors import (
    AcquisitionAbortedError,
    CameraBusyError,
    CameraDisconnectedError,
    CameraValueRefusedError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceRefusedError,
    DeviceTimeoutError,
    FrameTransferError,
    InvalidParameterError,
    NoTriggerError,
    TubeProtectionError,
    UnknownRequestError,
)

_log = logging.getLogger(__name__)
LOG_BYTES = 120
"""Log lines show at most this many characters of the bytes of a control transfer (frames: their size only)."""

READ_CHUNK_BYTES = 128 * proto.BULK_PACKET_SIZE  # 64 KiB per bulk read
READOUT_S = 0.040
_PARAM_IDS = {
    "time_range_s": proto.PARAM_TIME_RANGE,
    "mcp_gain": proto.PARAM_MCP_GAIN,
    "exposure_s": proto.PARAM_EXPOSURE,
    "trigger_mode": proto.PARAM_TRIGGER_MODE,
    "frames_summed": proto.PARAM_FRAMES_SUMMED,
    "trigger_delay_s": proto.PARAM_TRIGGER_DELAY,
    "shutter_open": proto.PARAM_SHUTTER,
}
_REFUSALS = {
    proto.ERROR_OUT_OF_RANGE: CameraValueRefusedError,
    proto.ERROR_BUSY: CameraBusyError,
    proto.ERROR_NO_TRIGGER: NoTriggerError,
    proto.ERROR_TUBE_PROTECTION: TubeProtectionError,
    proto.ERROR_UNKNOWN_REQUEST: UnknownRequestError,
}
_ADVICE = {
    proto.ERROR_NO_TRIGGER: "; check the laser sync cable or use trigger_mode='internal'",
    proto.ERROR_TUBE_PROTECTION: "; reduce light or MCP gain, then set the gain and open the shutter again",
}


def parse_address(address: str) -> tuple[int, int, str | None]:
    """``"VID:PID[:SERIAL]"`` (hex, e.g. ``"1209:5c01:SC1-0042"``) -> (vendor id, product id, serial)."""
    parts = str(address).split(":", 2)
    if len(parts) < 2:
        raise InvalidParameterError(f"camera address must be VID:PID[:SERIAL] in hex, got {address!r}")
    try:
        vid, pid = int(parts[0], 16), int(parts[1], 16)
    except ValueError:
        raise InvalidParameterError(f"camera address must be VID:PID[:SERIAL] in hex, "
                                    f"got {address!r}") from None
    if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
        raise InvalidParameterError(f"VID and PID are 16-bit numbers, got {address!r}")
    serial = parts[2] if len(parts) == 3 and parts[2] else None
    return vid, pid, serial


def _is_stall(err: usb.core.USBError) -> bool:
    return err.errno == errno.EPIPE or getattr(err, "backend_error_code", None) == -9


def _is_gone(err: usb.core.USBError) -> bool:
    return err.errno == errno.ENODEV or getattr(err, "backend_error_code", None) == -4


class SC1Camera(StreakCamera):
    """The SC-1 on USB, found by vendor/product id and, if given, its serial number string.

    Settings are checked against :data:`~nlos_lab.acquisition.limits.SC1_LIMITS`.
    """

    refusal_codes = {CameraBusyError: proto.ERROR_BUSY}

    def __init__(self, vendor_id: int = proto.DEFAULT_VID, product_id: int = proto.DEFAULT_PID,
                 serial: str | None = None, *, backend=None, control_timeout_ms: int = 1000,
                 max_frame_retries: int = 3, poll_s: float = 0.2):
        super().__init__(limits=SC1_LIMITS)
        if int(max_frame_retries) != max_frame_retries or max_frame_retries < 0:
            raise InvalidParameterError(f"max_frame_retries must be an integer >= 0, "
                                        f"got {max_frame_retries!r}")
        if not 0 < poll_s <= 10:
            raise InvalidParameterError(f"poll_s must be 0 ... 10 s, got {poll_s!r}")
        self.vendor_id, self.product_id, self.serial = int(vendor_id), int(product_id), serial
        self.backend = backend
        self.control_timeout_ms = int(control_timeout_ms)
        self.max_frame_retries = int(max_frame_retries)
        self.poll_s = float(poll_s)
        self._dev: usb.core.Device | None = None
        self._info: proto.Info | None = None
        self.damaged_frames = 0   # frames dropped as damaged since open (for diagnostics)

    @classmethod
    def from_address(cls, address: str, backend=None, **kwargs) -> SC1Camera:
        vid, pid, serial = parse_address(address)
        return cls(vid, pid, serial, backend=backend, **kwargs)

    @property
    def address(self) -> str:
        base = f"{self.vendor_id:04x}:{self.product_id:04x}"
        return f"{base}:{self.serial}" if self.serial else base

    # ------------------------------------------------------------------------------ finding
    def _find(self) -> usb.core.Device:
        try:
            candidates = list(usb.core.find(find_all=True, idVendor=self.vendor_id, idProduct=self.product_id,
                                            backend=self.backend))
        except usb.core.NoBackendError as err:
            raise DeviceNotFoundError("no pyusb backend is available (is libusb installed?) to look for "
                                      f"the SC-1 at {self.address}") from err
        except usb.core.USBError as err:
            raise DeviceError(f"could not list USB devices while looking for {self.address}: {err}") from err
        seen = []
        for dev in candidates:
            if self.serial is None:
                return dev
            try:
                serial = dev.serial_number
            except (usb.core.USBError, ValueError):
                serial = None
            if serial == self.serial:
                return dev
            seen.append(str(serial))
            usb.util.dispose_resources(dev)
        others = f"; other SC-1 serials on the bus: {', '.join(seen)}" if seen else ""
        with_serial = f" and serial {self.serial}" if self.serial else ""
        raise DeviceNotFoundError(f"no SC-1 with VID:PID {self.vendor_id:04x}:{self.product_id:04x}"
                                  f"{with_serial} on the USB bus{others}")

    def _connect(self) -> Identity:
        dev = self._find()
        try:
            dev.set_configuration()
            usb.util.claim_interface(dev, proto.INTERFACE)
        except usb.core.USBError as err:
            usb.util.dispose_resources(dev)
            if _is_gone(err):
                raise DeviceDisconnectedError(f"SC-1 at {self.address} left the bus while opening") from err
            raise DeviceError(f"cannot configure the SC-1 at {self.address} or claim interface 0: {err}"
                              ) from err
        self._dev = dev
        try:
            info = proto.parse_info(self._ctrl_in(proto.GET_INFO, 0, proto.INFO_SIZE, "GET_INFO"))
            if info.protocol_version != proto.PROTOCOL_VERSION or info.bits_per_pixel != 16:
                raise DeviceProtocolError(f"SC-1 speaks protocol version {info.protocol_version} with "
                                          f"{info.bits_per_pixel} bits per pixel; this driver knows version "
                                          f"{proto.PROTOCOL_VERSION} with 16")
            if self.serial is not None and info.serial != self.serial:
                raise DeviceProtocolError(f"GET_INFO says serial {info.serial!r}, the USB descriptor said "
                                          f"{self.serial!r}")
        except BaseException:
            self._release()
            raise
        self._info = info
        return Identity(model="SC-1", serial=info.serial, firmware=info.firmware)

    def _release(self) -> None:
        if self._dev is not None:
            try:
                usb.util.dispose_resources(self._dev)
            except usb.core.USBError:
                pass
            self._dev = None

    # ------------------------------------------------------------------------------ control transfers
    def _usb_failed(self, err: usb.core.USBError, what: str):
        """Translate a pyusb error of ``what`` into ours and raise it (chained)."""
        _log.log(logging.WARNING if _is_gone(err) else logging.DEBUG, "SC-1 %s: %s failed: %s", self._serial_text(),
                 what, err)
        if _is_gone(err):
            raise DeviceDisconnectedError(f"SC-1 {self._serial_text()} dropped off the USB bus during "
                                          f"{what}; call reconnect() once it is back") from err
        if _is_stall(err):
            status = self._read_status(after=what)
            raise self._refusal(status.last_error, f"SC-1 refused {what}") from err
        if isinstance(err, usb.core.USBTimeoutError):
            raise DeviceTimeoutError(f"SC-1 {self._serial_text()} did not answer {what} within "
                                     f"{self.control_timeout_ms} ms") from err
        raise DeviceError(f"USB error during {what} with SC-1 {self._serial_text()}: {err}") from err

    def _serial_text(self) -> str:
        return self._info.serial if self._info else self.address

    @staticmethod
    def _refusal(code: int, prefix: str) -> DeviceRefusedError:
        name = proto.ERROR_NAMES.get(code, f"unknown error code {code}")
        cls = _REFUSALS.get(code, DeviceRefusedError)
        if code == proto.ERROR_NONE:
            return DeviceRefusedError(f"{prefix} (STALL) but GET_STATUS reports no error", code=0)
        return cls(f"{prefix}: {name}{_ADVICE.get(code, '')}", code=code)

    def _ctrl_in(self, request: int, value: int, length: int, what: str) -> bytes:
        assert self._dev is not None
        try:
            data = self._dev.ctrl_transfer(proto.REQTYPE_IN, request, value, 0, length,
                                           timeout=self.control_timeout_ms)
        except usb.core.USBError as err:
            self._usb_failed(err, what)
        data = bytes(data)
        _log.debug("SC-1 %s: %s (request %#04x, value %d, %d bytes asked) <- %d bytes %.*r", self._serial_text(),
                   what, request, value, length, len(data), LOG_BYTES, data)
        return data

    def _ctrl_out(self, request: int, value: int, data: bytes | None, what: str) -> None:
        assert self._dev is not None
        _log.debug("SC-1 %s: %s (request %#04x, value %d) -> %.*r", self._serial_text(), what, request, value,
                   LOG_BYTES, b"" if data is None else data)
        try:
            self._dev.ctrl_transfer(proto.REQTYPE_OUT, request, value, 0, data,
                                    timeout=self.control_timeout_ms)
        except usb.core.USBError as err:
            self._usb_failed(err, what)

    def _read_status(self, after: str | None = None) -> proto.Status:
        assert self._dev is not None
        try:
            raw = self._dev.ctrl_transfer(proto.REQTYPE_IN, proto.GET_STATUS, 0, 0, proto.STATUS_SIZE,
                                          timeout=self.control_timeout_ms)
        except usb.core.USBError as err:
            if _is_gone(err):
                raise DeviceDisconnectedError(f"SC-1 {self._serial_text()} dropped off the USB bus") from err
            context = f" after {after} was refused" if after else ""
            _log.log(logging.WARNING if _is_gone(err) else logging.DEBUG, "SC-1 %s: GET_STATUS failed%s: %s",
                     self._serial_text(), context, err)
            raise DeviceError(f"GET_STATUS failed{context}: {err}") from err
        status = proto.parse_status(bytes(raw))
        if _log.isEnabledFor(logging.DEBUG):
            _log.debug("SC-1 %s: GET_STATUS <- state %s, last error %s, %d frames remaining, %.1f C",
                       self._serial_text(), status.state_name, status.error_name, status.frames_remaining,
                       status.temperature_c)
        return status

    # ------------------------------------------------------------------------------ hooks
    def _do_open(self) -> Identity:
        return self._connect()

    def _do_close(self) -> None:
        self._release()

    def _do_sensor_shape(self) -> tuple[int, int]:
        assert self._info is not None
        return self._info.width, self._info.height

    def _do_read_settings(self) -> CameraSettings:
        values = {}
        for name, pid in _PARAM_IDS.items():
            reply = self._ctrl_in(proto.GET_PARAM, pid, proto.PARAM_SIZE, f"GET_PARAM {name}")
            raw = proto.parse_param(reply)
            if name == "trigger_mode":
                values[name] = TriggerMode(int(raw))
            elif name == "shutter_open":
                values[name] = bool(raw)
            else:
                try:
                    values[name] = validate_camera_setting(name, raw, self.limits)
                except InvalidParameterError as err:
                    raise DeviceProtocolError(f"SC-1 reports {name} = {raw!r}, outside its own range"
                                              ) from err
        return CameraSettings(**values)

    def _do_configure(self, changes: dict) -> None:
        for name, value in changes.items():
            self._ctrl_out(proto.SET_PARAM, _PARAM_IDS[name], proto.pack_param(float(value)),
                           f"SET_PARAM {name} = {float(value)!r}")

    def _do_time_axis(self):
        assert self._info is not None
        raw = self._ctrl_in(proto.GET_TIME_AXIS, 0, 4 * self._info.height, "GET_TIME_AXIS")
        return proto.parse_time_axis(raw, self._info.height)

    def _do_status(self) -> CameraStatus:
        st = self._read_status()
        return CameraStatus(state=st.state_name, last_error=st.last_error, last_error_text=st.error_name,
                            frames_remaining=st.frames_remaining, temperature_c=st.temperature_c)

    def _do_abort(self) -> None:
        self._ctrl_out(proto.ABORT, 0, None, "ABORT")

    def _do_reconnect(self, timeout_s: float) -> Identity:
        _log.warning("SC-1 %s: reconnecting (up to %g s)", self.address, timeout_s)
        self._release()
        self._info = None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self._connect()
            except (DeviceNotFoundError, DeviceDisconnectedError) as err:
                if time.monotonic() >= deadline:
                    raise DeviceNotFoundError(f"SC-1 {self.address} did not come back on the USB bus within "
                                              f"{timeout_s:g} s") from err
                time.sleep(0.05)

    def _do_acquire(self, n_frames: int, settings: CameraSettings) -> list[Frame]:
        frames: list[Frame] = []
        wanted = n_frames
        damage: list[str] = []
        try:
            for attempt in range(self.max_frame_retries + 1):
                self._ctrl_out(proto.START, wanted, None, f"START {wanted} frames")
                bad = self._collect(wanted, settings, frames, damage)
                if bad == 0:
                    return frames
                self.damaged_frames += bad
                _log.warning("SC-1 %s: %d of %d frames arrived damaged (last: %s)%s", self._serial_text(), bad,
                             wanted, damage[-1], "; asking for them again" if attempt < self.max_frame_retries
                             else "")
                wanted = bad
                if attempt == self.max_frame_retries:
                    raise FrameTransferError(
                        f"{bad} of {n_frames} frames still arrived damaged after {self.max_frame_retries} "
                        f"re-acquisitions (last: {damage[-1]}); {len(frames)} good frames are attached",
                        frames)
        except DeviceDisconnectedError as err:
            if isinstance(err, CameraDisconnectedError):
                raise
            raise CameraDisconnectedError(f"{err} (after {len(frames)} of {n_frames} frames; they are "
                                          "attached as .frames)", frames) from err
        except AcquisitionAbortedError as err:
            # abort() may have reached the camera before our START did: make sure it has stopped
            self._ctrl_out(proto.ABORT, 0, None, "ABORT")
            raise AcquisitionAbortedError(f"{err} after {len(frames)} of {n_frames} frames", frames) from None
        except DeviceError as err:  # refusals, timeouts: keep the good frames with the error
            if not hasattr(err, "frames"):
                err.frames = list(frames)
            raise
        raise AssertionError("unreachable")

    def _collect(self, count: int, settings: CameraSettings, frames: list[Frame], damage: list[str]) -> int:
        """Read ``count`` frame transfers; append the good ones to ``frames``; return how many were bad."""
        assert self._info is not None
        width, height = self._info.width, self._info.height
        bad = 0
        frame_s = settings.exposure_s * settings.frames_summed + READOUT_S
        for _ in range(count):
            transfer = self._read_transfer(frame_s, width * height * 2 + proto.HEADER_SIZE)
            try:
                header, wire = proto.parse_frame(transfer, width, height)
            except proto.FrameDamagedError as err:
                bad += 1
                damage.append(str(err))
                continue
            _log.debug("SC-1 %s: frame %d received (%d bytes, flags %#x)", self._serial_text(), header.frame_index,
                       len(transfer), header.flags)
            image = wire.T.copy()  # wire rows are time: (T, P) -> our (P, T)
            image.setflags(write=False)
            frames.append(Frame(image=image, index=header.frame_index, timestamp_s=header.timestamp_ns * 1e-9,
                                exposure_s=header.exposure_s,
                                saturated=bool(header.flags & proto.FLAG_SATURATED),
                                missed_trigger=bool(header.flags & proto.FLAG_MISSED_TRIGGER),
                                frames_summed=settings.frames_summed))
        return bad

    def _read_transfer(self, frame_s: float, expected_bytes: int) -> bytes:
        """One whole transfer from endpoint 0x81: read until a short or zero-length packet."""
        assert self._dev is not None
        deadline = time.monotonic() + frame_s + self.control_timeout_ms / 1000.0
        chunks: list[bytes] = []
        total = 0
        limit = 4 * expected_bytes + READ_CHUNK_BYTES
        while True:
            if self._abort_requested:
                raise AcquisitionAbortedError("acquisition aborted")
            timeout_ms = self.control_timeout_ms if chunks else max(1, int(self.poll_s * 1000))
            try:
                data = self._dev.read(proto.EP_FRAMES_IN, READ_CHUNK_BYTES, timeout=timeout_ms)
            except usb.core.USBTimeoutError as err:
                if chunks:
                    raise DeviceTimeoutError(f"SC-1 stopped sending in the middle of a frame ({total} bytes "
                                             f"received)") from err
                self._check_still_acquiring(deadline, frame_s)
                continue
            except usb.core.USBError as err:
                self._usb_failed(err, "a frame transfer")
            chunks.append(bytes(data))
            total += len(data)
            if len(data) < READ_CHUNK_BYTES or total > limit:
                return b"".join(chunks)

    def _check_still_acquiring(self, deadline: float, frame_s: float) -> None:
        """No data yet: find out from GET_STATUS whether a frame can still come, raise if not."""
        if self._abort_requested:
            raise AcquisitionAbortedError("acquisition aborted")
        st = self._read_status()
        if st.state == 3 or st.last_error != proto.ERROR_NONE:
            raise self._refusal(st.last_error, "SC-1 stopped the acquisition")
        if st.state == 0 and st.frames_remaining == 0:
            if self._abort_requested:
                raise AcquisitionAbortedError("acquisition aborted")
            raise DeviceProtocolError("SC-1 is idle with no frames remaining but the driver expected more "
                                      "(was the acquisition aborted from elsewhere?)")
        if time.monotonic() > deadline:
            raise DeviceTimeoutError(f"no frame from the SC-1 within {frame_s:.3f} s (exposure x frames "
                                     f"summed + readout) plus {self.control_timeout_ms} ms; "
                                     f"status: {st.state_name}")
