"""Device interfaces that the sequencer drives: one base class per device kind.

Public methods validate their arguments and keep state, then call the implementation's hooks
(methods whose names start with ``_do_``). Real drivers (``drivers/``) and simulated devices
(``sim_devices/``) implement the hooks only, so both raise the same errors for the same mistakes.
The core never names a concrete device.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from nlos_lab.errors import DeviceStateError


@dataclass(frozen=True)
class Identity:
    """What a device says it is."""

    model: str
    serial: str
    firmware: str


class Device:
    """Common life cycle: open/close (idempotent), context manager, identity, one lock per device."""

    kind = "device"

    def __init__(self) -> None:
        self._open = False
        self._identity: Identity | None = None
        self._lock = threading.RLock()

    # life cycle ----------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if not self._open:
                self._identity = self._do_open()
                self._open = True
        return self

    def close(self) -> None:
        """Close the device; safe to call more than once and on a device that never opened."""
        with self._lock:
            if self._open:
                try:
                    self._do_close()
                finally:
                    self._open = False

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def identity(self) -> Identity:
        self._require_open()
        assert self._identity is not None
        return self._identity

    def _require_open(self) -> None:
        if not self._open:
            raise DeviceStateError(f"{self.kind} is not open: call open() (or use it as a context manager) first")

    # hooks ---------------------------------------------------------------------------------------------
    def _do_open(self) -> Identity:
        raise NotImplementedError

    def _do_close(self) -> None:
        raise NotImplementedError


# --- galvo scanner interface (owned by the galvo work; keep edits inside this section) -------------------
# Everything about the GD-2 style two-axis galvo scanner. Codes are the DAC's integer command codes
# (-32768..32767, code x 10/32768 V); positions on the wall are metres in the world frame.
from nlos_lab import errors as _gerr  # noqa: E402  (imports kept inside this section)
from nlos_lab.galvo_optics import CODE_MAX, CODE_MIN, GalvoOptics, default_optics  # noqa: E402


class NotArmedError(_gerr.DeviceRefusedError, DeviceStateError):
    """A move was asked of a galvo whose outputs are not armed (the manual's ``ERR 5``)."""


class GalvoBusyError(_gerr.DeviceRefusedError, DeviceStateError):
    """The galvo board was still busy with a previous command (the manual's ``ERR 8``)."""


class GalvoCommandError(_gerr.DeviceRefusedError, _gerr.DeviceProtocolError):
    """The board rejected a command as malformed: ``ERR 1`` checksum, ``2`` unknown, ``3`` argument."""


class GalvoResetError(DeviceStateError):
    """The board reset itself (its banner arrived unasked): it is disarmed with full-range limits."""


_GALVO_FLAG_NAMES = ("armed", "moving", "x_servo_fault", "y_servo_fault", "over_temperature",
                     "interlock_open")


@dataclass(frozen=True)
class GalvoStatus:
    """The board's status flags (``STAT?``) decoded, plus the ``FAULT`` reports seen since the last status.

    ``fault_events`` holds the flags of every unsolicited ``FAULT <flags>`` line that arrived since the
    previous :meth:`GalvoScanner.status` call, oldest first.
    """

    flags: int
    armed: bool
    moving: bool
    x_servo_fault: bool
    y_servo_fault: bool
    over_temperature: bool
    interlock_open: bool
    fault_events: tuple[int, ...] = ()

    @classmethod
    def from_flags(cls, flags: int, fault_events=()) -> GalvoStatus:
        flags = int(flags)
        if not 0 <= flags <= 0xFF:
            raise _gerr.InvalidParameterError(f"galvo status flags must fit in one byte, got {flags:#x}")
        bits = {name: bool(flags >> i & 1) for i, name in enumerate(_GALVO_FLAG_NAMES)}
        return cls(flags=flags, fault_events=tuple(int(f) for f in fault_events), **bits)

    @property
    def faults(self) -> tuple[str, ...]:
        """Names of the fault flags that are set (servo faults, over-temperature, interlock)."""
        return tuple(name for name in _GALVO_FLAG_NAMES[2:] if getattr(self, name))

    @property
    def ok(self) -> bool:
        return not self.faults


@dataclass(frozen=True)
class GalvoMove:
    """What a move did: the codes commanded, the servo settle time the board reported, the wall target."""

    x_code: int
    y_code: int
    settle_s: float
    wall_point_m: tuple[float, float, float] | None = None


def _as_code(name: str, value) -> int:
    if isinstance(value, bool) or not hasattr(value, "__index__"):
        raise _gerr.InvalidParameterError(f"{name} must be an integer DAC code, got {value!r}")
    code = int(value.__index__())
    if not CODE_MIN <= code <= CODE_MAX:
        raise _gerr.LimitError(f"{name} = {code} is outside the DAC range [{CODE_MIN}, {CODE_MAX}]", code=4)
    return code


class GalvoScanner(Device):
    """A two-axis galvo scanner driven by DAC codes.

    Settings: soft limits ``limits_codes`` (min, max) in codes, applied to both channels, within
    [-32768, 32767]; ``volts_per_degree`` (V per mechanical degree, read from the board); the optics
    model (:class:`~nlos_lab.galvo_optics.GalvoOptics`) used by :meth:`point_at`.

    Every move is checked here (integer codes, soft limits, armed) before any hook is called, so an
    out-of-limit move never reaches the wire. When a hook reports a disconnect, the next call first
    reconnects (the board then comes back disarmed; the soft limits set here are sent to it again).
    """

    kind = "galvo"

    def __init__(self, optics: GalvoOptics | None = None) -> None:
        super().__init__()
        self._optics = optics
        self._armed = False
        self._limits = (CODE_MIN, CODE_MAX)
        self._wanted_limits: tuple[int, int] | None = None
        self._volts_per_degree: float | None = None
        self._setpoint: tuple[int, int] | None = None
        self._link_lost = False

    # life cycle ------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if self._open:
                return self
            super().open()
            try:
                self._resync()
            except BaseException:
                self.close()
                raise
        return self

    def close(self) -> None:
        with self._lock:
            super().close()
            self._armed = False
            self._link_lost = False

    def reconnect(self) -> None:
        """Re-open the link to the board (after a disconnect); the board comes back disarmed."""
        with self._lock:
            self._require_open()
            self._armed = False
            self._link_lost = True
            self._ensure_link()

    def _ensure_link(self) -> None:
        if self._link_lost:
            # the link stays marked lost until the board is back *and* in sync, so a failure here is
            # retried by the next call
            self._identity = self._do_reconnect()
            self._resync()
            self._link_lost = False

    def _resync(self) -> None:
        """Bring the kept state in line with the board: VPD, limits (re-sending ours), armed flag."""
        vpd = self._volts_per_degree = float(self._do_get_vpd())
        if self._optics is None:
            self._optics = default_optics(volts_per_degree=vpd)
        elif abs(self._optics.volts_per_degree - vpd) > 1e-9 * vpd:
            raise _gerr.InvalidParameterError(
                f"the optics model assumes {self._optics.volts_per_degree} V/deg "
                f"but the board reports {vpd} V/deg")
        if self._wanted_limits is not None:
            self._do_set_limits(*self._wanted_limits)
        lo, hi = self._do_get_limits()
        self._limits = (int(lo), int(hi))
        flags, _events = self._do_status()
        self._armed = bool(flags & 1)
        self._setpoint = None

    def _call(self, hook, *args):
        """Run a hook with the link checks: reconnect first if needed, keep state on failures."""
        self._require_open()
        self._ensure_link()
        try:
            return hook(*args)
        except _gerr.DeviceDisconnectedError:
            self._link_lost = True
            self._armed = False
            raise
        except GalvoResetError:
            self._armed = False
            self._resync()
            raise
        except NotArmedError:
            self._armed = False
            raise

    # settings --------------------------------------------------------------------------------------
    @property
    def limits_codes(self) -> tuple[int, int]:
        """Soft limits (min, max) in codes, for both channels."""
        return self._limits

    @property
    def volts_per_degree(self) -> float:
        """The servo drivers' scale in V per mechanical degree, as the board reports it."""
        self._require_open()
        assert self._volts_per_degree is not None
        return self._volts_per_degree

    @property
    def optics(self) -> GalvoOptics | None:
        return self._optics

    @optics.setter
    def optics(self, optics: GalvoOptics) -> None:
        if not isinstance(optics, GalvoOptics):
            raise _gerr.InvalidParameterError(f"optics must be a GalvoOptics, got {type(optics).__name__}")
        vpd = self._volts_per_degree
        if vpd is not None and abs(optics.volts_per_degree - vpd) > 1e-9 * vpd:
            raise _gerr.InvalidParameterError(
                f"the optics model assumes {optics.volts_per_degree} V/deg but the board reports {vpd} V/deg")
        self._optics = optics

    @property
    def is_armed(self) -> bool:
        return self._armed

    @property
    def setpoint_codes(self) -> tuple[int, int] | None:
        """The last codes commanded successfully (None after open, disarm, reset or reconnect)."""
        return self._setpoint

    def set_limits(self, min_code: int, max_code: int) -> None:
        """Set the soft limits (codes, both channels): CODE_MIN <= min_code < max_code <= CODE_MAX."""
        lo = _as_code("min_code", min_code)
        hi = _as_code("max_code", max_code)
        if lo >= hi:
            raise _gerr.InvalidParameterError(f"soft limits need min_code < max_code, got {lo} >= {hi}")
        with self._lock:
            self._call(self._do_set_limits, lo, hi)
            self._limits = (lo, hi)
            self._wanted_limits = (lo, hi)

    # operations ------------------------------------------------------------------------------------
    def arm(self) -> None:
        """Let the outputs follow the setpoint. Refused with InterlockError while the interlock is open."""
        with self._lock:
            self._call(self._do_arm)
            self._armed = True
            self._setpoint = None

    def disarm(self) -> None:
        """Ramp the outputs to 0 V."""
        with self._lock:
            self._call(self._do_disarm)
            self._armed = False
            self._setpoint = None

    def reset(self) -> None:
        """Soft reset (``RST``): outputs to 0 V, disarmed; the soft limits set here are sent again."""
        with self._lock:
            self._call(self._do_reset)
            self._armed = False
            self._setpoint = None
            self._call(self._resync)

    def check_codes(self, x_code: int, y_code: int) -> tuple[int, int]:
        """Validate codes against the DAC range and the soft limits without moving (a dry run)."""
        x = _as_code("x_code", x_code)
        y = _as_code("y_code", y_code)
        lo, hi = self._limits
        for name, code in (("x_code", x), ("y_code", y)):
            if not lo <= code <= hi:
                raise _gerr.LimitError(
                    f"{name} = {code} is outside the soft limits [{lo}, {hi}] codes", code=4)
        return x, y

    def move_codes(self, x_code: int, y_code: int) -> GalvoMove:
        """Move both mirrors to the given codes; returns once the servos have settled."""
        with self._lock:
            x, y = self.check_codes(x_code, y_code)
            self._require_open()
            if not self._armed:
                raise NotArmedError(
                    f"{self.kind}: MOVE {x} {y} refused: the outputs are not armed (call arm())", code=5)
            settle_s = float(self._call(self._do_move, x, y))
            self._setpoint = (x, y)
            return GalvoMove(x, y, settle_s)

    def codes_for(self, wall_point_m) -> tuple[int, int]:
        """The codes that light ``wall_point_m`` (3,) m, checked against the limits; nothing moves."""
        if self._optics is None:
            raise DeviceStateError(f"{self.kind}: no optics model yet (open the device or set .optics)")
        x, y = self._optics.codes_for(wall_point_m)
        return self.check_codes(x, y)

    def point_at(self, wall_point_m) -> GalvoMove:
        """Aim the beam at a wall point (3,) m (z = 0) using the optics model, then move there."""
        with self._lock:
            x, y = self.codes_for(wall_point_m)
            move = self.move_codes(x, y)
            point = tuple(float(v) for v in wall_point_m)
            return GalvoMove(move.x_code, move.y_code, move.settle_s, point)

    def position_codes(self) -> tuple[int, int]:
        """The position read back from the servo feedback, in codes (x, y)."""
        with self._lock:
            x, y = self._call(self._do_position)
            return int(x), int(y)

    def status(self) -> GalvoStatus:
        """The board's flags, with the FAULT reports that arrived since the previous call."""
        with self._lock:
            flags, events = self._call(self._do_status)
            st = GalvoStatus.from_flags(flags, events)
            self._armed = st.armed
            return st

    # hooks -----------------------------------------------------------------------------------------
    def _do_reconnect(self) -> Identity:
        raise NotImplementedError

    def _do_arm(self) -> None:
        raise NotImplementedError

    def _do_disarm(self) -> None:
        raise NotImplementedError

    def _do_reset(self) -> None:
        raise NotImplementedError

    def _do_move(self, x_code: int, y_code: int) -> float:
        """Move and return the settle time in seconds."""
        raise NotImplementedError

    def _do_position(self) -> tuple[int, int]:
        raise NotImplementedError

    def _do_status(self) -> tuple[int, tuple[int, ...]]:
        """Return (flags, FAULT flags received since the previous call)."""
        raise NotImplementedError

    def _do_set_limits(self, min_code: int, max_code: int) -> None:
        raise NotImplementedError

    def _do_get_limits(self) -> tuple[int, int]:
        raise NotImplementedError

    def _do_get_vpd(self) -> float:
        raise NotImplementedError


# --- streak camera interface (owned by the camera work; keep edits inside this section) ------------------
# The SC-1 (and any streak camera) as the sequencer sees it. Imports are local to this section so the
# galvo and camera sections can be edited independently.
import math as _math  # noqa: E402
from dataclasses import fields as _fields  # noqa: E402
from dataclasses import replace as _replace  # noqa: E402
from enum import IntEnum  # noqa: E402

import numpy as _np  # noqa: E402

from nlos_lab.errors import (  # noqa: E402
    DeviceDisconnectedError,
    DeviceProtocolError,
    DeviceRefusedError,
    InvalidParameterError,
    LimitError,
)

CAMERA_TIME_RANGES_S = (0.5e-9, 1e-9, 2e-9, 5e-9, 10e-9)
"""The full-sweep time ranges an SC-1 offers, s."""
CAMERA_MAX_FRAMES = 65535


class CameraValueRefusedError(LimitError):
    """The camera refused a value as out of range (GET_STATUS last error 1)."""


class CameraBusyError(DeviceRefusedError, DeviceStateError):
    """The camera is acquiring and cannot change a parameter or start again (GET_STATUS last error 2)."""


class NoTriggerError(DeviceRefusedError):
    """External trigger mode and no laser sync seen (GET_STATUS last error 3)."""


class TubeProtectionError(DeviceRefusedError):
    """Overexposure: the camera closed its shutter and set the MCP gain to 0 (GET_STATUS last error 4)."""


class UnknownRequestError(DeviceRefusedError, DeviceProtocolError):
    """The camera does not know a request it was sent (GET_STATUS last error 5)."""


class CameraDisconnectedError(DeviceDisconnectedError):
    """The camera dropped off the bus during an acquisition; ``frames`` holds the good frames before it."""

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class FrameTransferError(DeviceProtocolError):
    """Frames kept arriving damaged (magic, sizes or CRC) after the allowed re-acquisitions.

    ``frames`` holds the good frames received; no frame with bad data is ever returned.
    """

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class AcquisitionAbortedError(DeviceStateError):
    """``abort()`` stopped an acquisition; ``frames`` holds the good frames received before it."""

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class TriggerMode(IntEnum):
    INTERNAL = 0
    EXTERNAL = 1  # laser sync


@dataclass(frozen=True)
class CameraSettings:
    """What the camera is set to (SI units). These are also the SC-1's power-up values."""

    time_range_s: float = 1e-9      # full sweep, one of CAMERA_TIME_RANGES_S
    mcp_gain: int = 0               # 0 ... 63
    exposure_s: float = 10e-3       # one frame, 1e-3 ... 10 s
    trigger_mode: TriggerMode = TriggerMode.INTERNAL
    frames_summed: int = 1          # summed on the camera per transferred frame, 1 ... 1000
    trigger_delay_s: float = 0.0    # 0 ... 20e-9 s
    shutter_open: bool = False


CAMERA_SETTING_NAMES = tuple(f.name for f in _fields(CameraSettings))


def _integer_in(name: str, value, lo: int, hi: int, unit: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, int | float | _np.integer | _np.floating):
        raise InvalidParameterError(f"{name} must be an integer {lo} ... {hi}{unit}, got {value!r}")
    if not (_math.isfinite(float(value)) and float(value) == int(value)):
        raise InvalidParameterError(f"{name} must be an integer {lo} ... {hi}{unit}, got {value!r}")
    if not lo <= int(value) <= hi:
        raise InvalidParameterError(f"{name} must be {lo} ... {hi}{unit}, got {int(value)}")
    return int(value)


def _float_in(name: str, value, lo: float, hi: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | _np.integer | _np.floating):
        raise InvalidParameterError(f"{name} must be a number of {unit}, {lo:g} ... {hi:g}, got {value!r}")
    v = float(value)
    if not (_math.isfinite(v) and lo <= v <= hi):
        raise InvalidParameterError(f"{name} must be {lo:g} ... {hi:g} {unit}, got {v!r}")
    return v


def validate_camera_setting(name: str, value):
    """Check one setting against the SC-1's allowed range; return it in canonical form.

    Raises :class:`InvalidParameterError` naming the setting, the value and what is allowed.
    """
    if name == "time_range_s":
        v = _float_in(name, value, 0.0, 1.0, "s")
        for allowed in CAMERA_TIME_RANGES_S:
            if abs(v - allowed) <= 1e-9 * allowed:
                return allowed
        choices = ", ".join(f"{t:g}" for t in CAMERA_TIME_RANGES_S)
        raise InvalidParameterError(f"time_range_s must be one of {choices} s, got {v!r}")
    if name == "mcp_gain":
        return _integer_in(name, value, 0, 63)
    if name == "exposure_s":
        return _float_in(name, value, 1e-3, 10.0, "s")
    if name == "trigger_mode":
        if isinstance(value, str):
            try:
                return TriggerMode[value.upper()]
            except KeyError:
                pass
        elif not isinstance(value, bool) and isinstance(value, int | _np.integer) and value in (0, 1):
            return TriggerMode(int(value))
        raise InvalidParameterError(f"trigger_mode must be 'internal' (0) or 'external' (1), got {value!r}")
    if name == "frames_summed":
        return _integer_in(name, value, 1, 1000, " frames")
    if name == "trigger_delay_s":
        return _float_in(name, value, 0.0, 20e-9, "s")
    if name == "shutter_open":
        if isinstance(value, bool | _np.bool_) or value in (0, 1):
            return bool(value)
        raise InvalidParameterError(f"shutter_open must be True (open) or False (closed), got {value!r}")
    allowed = ", ".join(CAMERA_SETTING_NAMES)
    raise InvalidParameterError(f"unknown camera setting {name!r}; allowed: {allowed}")


@dataclass(frozen=True, eq=False)
class Frame:
    """One transferred frame.

    ``image`` is (P, T) uint16 counts in our convention, pixel first, time last: ``image[p, t]`` is
    spatial pixel ``p`` at time row ``t`` (row 0 earliest). The SC-1 sends rows of time (``height`` rows
    of ``width`` pixels); drivers transpose. ``index`` counts frames since the camera's power-up,
    ``timestamp_s`` is the end of exposure in seconds since power-up (camera clock), ``exposure_s`` the
    exposure of one frame as the camera reports it (the frame integrates ``exposure_s x frames_summed``).
    ``saturated``: some pixels reached 65535. ``missed_trigger``: a trigger was missed during exposure.
    """

    image: _np.ndarray
    index: int
    timestamp_s: float
    exposure_s: float
    saturated: bool
    missed_trigger: bool
    frames_summed: int = 1


@dataclass(frozen=True)
class CameraStatus:
    state: str               # idle | exposing | reading out | error
    last_error: int          # 0 none ... 5 unknown request (manual's codes)
    last_error_text: str
    frames_remaining: int
    temperature_c: float


class StreakCamera(Device):
    """A streak camera: settings with units, ``acquire(n) -> list[Frame]``, ``abort()``, time axis.

    Public methods validate and keep state, then call the hooks; invalid values raise
    :class:`InvalidParameterError` before any hook runs. ``acquire`` runs its hook without holding the
    device lock so that ``abort()`` from another thread can stop it. A hook that raises
    :class:`DeviceDisconnectedError` puts the camera in the ``disconnected`` state: every operation then
    raises that error until :meth:`reconnect` finds the camera again (and re-applies the settings kept).
    """

    kind = "streak camera"

    def __init__(self) -> None:
        super().__init__()
        self._settings = CameraSettings()
        self._shape: tuple[int, int] | None = None
        self._acquiring = False
        self._abort_requested = False  # set by abort(), reset when an acquisition starts; hooks poll it
        self._disconnected: DeviceDisconnectedError | None = None
        self._axis_cache: tuple[float, _np.ndarray] | None = None

    # life cycle ------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if not self._open:
                super().open()
                try:
                    self._shape = self._do_sensor_shape()
                    self._settings = self._do_read_settings()
                except BaseException:
                    self.close()
                    raise
                self._disconnected = None
                self._axis_cache = None
        return self

    @property
    def state(self) -> str:
        if not self._open:
            return "closed"
        if self._disconnected is not None:
            return "disconnected"
        return "acquiring" if self._acquiring else "idle"

    @property
    def settings(self) -> CameraSettings:
        return self._settings

    @property
    def n_pixels(self) -> int:
        """P, spatial pixels per frame (the wire's width)."""
        self._require_usable()
        assert self._shape is not None
        return self._shape[0]

    @property
    def n_bins(self) -> int:
        """T, time rows per frame (the wire's height)."""
        self._require_usable()
        assert self._shape is not None
        return self._shape[1]

    def _require_usable(self) -> None:
        self._require_open()
        if self._disconnected is not None:
            raise DeviceDisconnectedError(f"{self.kind} is disconnected ({self._disconnected}); "
                                          "call reconnect() once it is back on the bus")

    def _call(self, hook, *args):
        try:
            return hook(*args)
        except DeviceDisconnectedError as err:
            self._disconnected = err
            raise

    # operations ------------------------------------------------------------------------------------
    def configure(self, **changes) -> CameraSettings:
        """Change settings, e.g. ``configure(time_range_s=1e-9, exposure_s=0.05, shutter_open=True)``.

        Every value is checked first; nothing is sent if one is invalid. Returns the new settings.
        """
        clean = {name: validate_camera_setting(name, value) for name, value in changes.items()}
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise CameraBusyError("cannot change camera settings during an acquisition; abort() first",
                                      code=2)
            changed = {k: v for k, v in clean.items() if getattr(self._settings, k) != v}
            if not changed:
                return self._settings
            try:
                self._call(self._do_configure, changed)
            except DeviceDisconnectedError:
                raise
            except BaseException:
                try:  # keep our state true to the device after a partial change
                    self._settings = self._call(self._do_read_settings)
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    pass
                raise
            self._settings = _replace(self._settings, **changed)
            if "time_range_s" in changed:
                self._axis_cache = None
            return self._settings

    def acquire(self, n_frames: int = 1) -> list[Frame]:
        """Acquire ``n_frames`` (1 ... 65535) good frames with the current settings and return them."""
        n = _integer_in("n_frames", n_frames, 1, CAMERA_MAX_FRAMES, " frames")
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise CameraBusyError("an acquisition is already running on this camera", code=2)
            self._abort_requested = False
            self._acquiring = True
            settings = self._settings
        try:
            frames = self._call(self._do_acquire, n, settings)
        except DeviceRefusedError:
            # e.g. tube protection: the camera changed its own settings (shutter closed, gain 0)
            try:
                self._settings = self._call(self._do_read_settings)
            except Exception:  # noqa: BLE001 - the refusal is the error to report
                pass
            raise
        finally:
            self._acquiring = False
        if len(frames) != n:
            raise DeviceProtocolError(f"{self.kind} returned {len(frames)} frames, {n} were asked for")
        return frames

    def abort(self) -> None:
        """Stop a running acquisition (frames not yet sent are dropped); harmless when idle."""
        self._require_usable()
        self._abort_requested = True
        self._call(self._do_abort)

    def time_axis_s(self) -> _np.ndarray:
        """Calibrated centre time of each time row, (T,) s since the start of the sweep, as the camera
        reports it for the current time range (the sweep is slightly non-linear)."""
        with self._lock:
            self._require_usable()
            key = self._settings.time_range_s
            if self._axis_cache is None or self._axis_cache[0] != key:
                axis = _np.asarray(self._call(self._do_time_axis), dtype=_np.float64)
                if axis.shape != (self.n_bins,):
                    raise DeviceProtocolError(f"time axis has shape {axis.shape}, expected ({self.n_bins},)")
                axis.setflags(write=False)
                self._axis_cache = (key, axis)
            return self._axis_cache[1]

    def status(self) -> CameraStatus:
        self._require_usable()
        return self._call(self._do_status)

    def reconnect(self, timeout_s: float = 5.0):
        """Find the camera again after it dropped off the bus and re-apply the settings kept here."""
        _float_in("timeout_s", timeout_s, 0.0, 3600.0, "s")
        with self._lock:
            self._require_open()
            self._identity = self._do_reconnect(timeout_s)
            self._shape = self._do_sensor_shape()
            self._disconnected = None
            self._axis_cache = None
            wanted = {f.name: getattr(self._settings, f.name) for f in _fields(CameraSettings)}
            self._call(self._do_configure, wanted)
        return self

    # hooks -----------------------------------------------------------------------------------------
    def _do_sensor_shape(self) -> tuple[int, int]:
        """(P pixels, T time rows)."""
        raise NotImplementedError

    def _do_read_settings(self) -> CameraSettings:
        raise NotImplementedError

    def _do_configure(self, changes: dict) -> None:
        raise NotImplementedError

    def _do_acquire(self, n_frames: int, settings: CameraSettings) -> list[Frame]:
        raise NotImplementedError

    def _do_abort(self) -> None:
        raise NotImplementedError

    def _do_time_axis(self) -> _np.ndarray:
        raise NotImplementedError

    def _do_status(self) -> CameraStatus:
        raise NotImplementedError

    def _do_reconnect(self, timeout_s: float) -> Identity:
        raise NotImplementedError
