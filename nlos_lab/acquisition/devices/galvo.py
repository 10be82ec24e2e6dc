"""The two-axis galvo scanner interface (a DAC driving two mirror servos).

Codes are the DAC's integer command codes, their range the model's limits table (``code`` in
:mod:`nlos_lab.acquisition.limits`, the GD-2's by default); positions on the wall are metres in the world frame.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

from nlos_lab.acquisition.devices.base import Device, Identity
from nlos_lab.acquisition.limits import DEFAULT_GALVO_LIMITS, DeviceLimits
from nlos_lab.errors import (
    DeviceDisconnectedError,
    DeviceStateError,
    GalvoResetError,
    InvalidParameterError,
    LimitError,
    NotArmedError,
)
from nlos_lab.galvo_optics import GalvoOptics, default_optics

CODE_MIN = int(DEFAULT_GALVO_LIMITS["code"].minimum)
CODE_MAX = int(DEFAULT_GALVO_LIMITS["code"].maximum)
"""The default galvo's DAC code range (an instance's is ``device_limits["code"]``)."""

_GALVO_FLAG_NAMES = ("armed", "moving", "x_servo_fault", "y_servo_fault", "over_temperature",
                     "interlock_open")


@dataclass(frozen=True)
class GalvoStatus:
    """The controller's status flags decoded, plus the fault reports seen since the last status.

    ``flags`` is one byte in this interface's layout: bit 0 armed, 1 moving, 2 x servo fault, 3 y servo
    fault, 4 over-temperature, 5 interlock open (a driver whose controller numbers them otherwise translates).
    ``fault_events`` holds the flags of every unsolicited fault report that arrived since the previous
    :meth:`GalvoScanner.status` call, oldest first.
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
            raise InvalidParameterError(f"galvo status flags must fit in one byte, got {flags:#x}")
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


class GalvoScanner(Device):
    """A two-axis galvo scanner driven by DAC codes.

    Settings: soft limits ``limits_codes`` (min, max) in codes, applied to both channels, within the
    model's DAC range (``device_limits["code"]``, handed in by the driver); ``volts_per_degree`` (V per
    mechanical degree, read from the board); the optics model (:class:`~nlos_lab.galvo_optics.GalvoOptics`)
    used by :meth:`point_at`.

    Every move is checked here (integer codes, soft limits, armed) before any hook is called, so an
    out-of-limit move never reaches the wire. When a hook reports a disconnect, the next call first
    reconnects (the board then comes back disarmed; the soft limits set here are sent to it again).
    """

    kind = "galvo"

    def __init__(self, optics: GalvoOptics | None = None, limits: DeviceLimits = DEFAULT_GALVO_LIMITS) -> None:
        super().__init__()
        self._device_limits = limits
        code = limits["code"]
        self._code_range = (int(code.minimum), int(code.maximum))
        self._optics = optics
        self._armed = False
        self._limits = self._code_range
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
            raise InvalidParameterError(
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
        except DeviceDisconnectedError:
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

    def _as_code(self, name: str, value) -> int:
        if isinstance(value, bool) or not hasattr(value, "__index__"):
            raise InvalidParameterError(f"{name} must be an integer DAC code, got {value!r}")
        code = int(value.__index__())
        lo, hi = self._code_range
        if not lo <= code <= hi:
            raise self._refused(LimitError, f"{name} = {code} is outside the DAC range [{lo}, {hi}]")
        return code

    # settings --------------------------------------------------------------------------------------
    @property
    def device_limits(self) -> DeviceLimits:
        """The model's limits table (the DAC code range); the soft limits within it are :attr:`limits_codes`."""
        return self._device_limits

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
            raise InvalidParameterError(f"optics must be a GalvoOptics, got {type(optics).__name__}")
        vpd = self._volts_per_degree
        if vpd is not None and abs(optics.volts_per_degree - vpd) > 1e-9 * vpd:
            raise InvalidParameterError(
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
        """Set the soft limits (codes, both channels) within the DAC range: min_code < max_code."""
        lo = self._as_code("min_code", min_code)
        hi = self._as_code("max_code", max_code)
        if lo >= hi:
            raise InvalidParameterError(f"soft limits need min_code < max_code, got {lo} >= {hi}")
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
        """Soft reset: outputs to 0 V, disarmed; the soft limits set here are sent again."""
        with self._lock:
            self._call(self._do_reset)
            self._armed = False
            self._setpoint = None
            self._call(self._resync)

    def check_codes(self, x_code: int, y_code: int) -> tuple[int, int]:
        """Validate codes against the DAC range and the soft limits without moving (a dry run)."""
        x = self._as_code("x_code", x_code)
        y = self._as_code("y_code", y_code)
        lo, hi = self._limits
        for name, code in (("x_code", x), ("y_code", y)):
            if not lo <= code <= hi:
                raise self._refused(LimitError,
                                    f"{name} = {code} is outside the soft limits [{lo}, {hi}] codes")
        return x, y

    def move_codes(self, x_code: int, y_code: int) -> GalvoMove:
        """Move both mirrors to the given codes; returns once the servos have settled."""
        with self._lock:
            x, y = self.check_codes(x_code, y_code)
            self._require_open()
            if not self._armed:
                raise self._refused(NotArmedError,
                                    f"{self.kind}: MOVE {x} {y} refused: the outputs are not armed (call arm())")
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
        """The controller's flags, with the fault reports that arrived since the previous call."""
        with self._lock:
            flags, events = self._call(self._do_status)
            st = GalvoStatus.from_flags(flags, events)
            self._armed = st.armed
            return st

    # hooks -----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _do_reconnect(self) -> Identity:
        """Open the link to the board again after a disconnect; return its identity."""

    @abc.abstractmethod
    def _do_arm(self) -> None:
        """Let the outputs follow the setpoint."""

    @abc.abstractmethod
    def _do_disarm(self) -> None:
        """Ramp the outputs to 0 V."""

    @abc.abstractmethod
    def _do_reset(self) -> None:
        """Soft reset: outputs to 0 V, disarmed, limits to full range."""

    @abc.abstractmethod
    def _do_move(self, x_code: int, y_code: int) -> float:
        """Move and return the settle time in seconds."""

    @abc.abstractmethod
    def _do_position(self) -> tuple[int, int]:
        """The position read back from the servo feedback, codes (x, y)."""

    @abc.abstractmethod
    def _do_status(self) -> tuple[int, tuple[int, ...]]:
        """Return (flags, flags of each fault report received since the previous call), laid out as in
        :class:`GalvoStatus`."""

    @abc.abstractmethod
    def _do_set_limits(self, min_code: int, max_code: int) -> None:
        """Send the soft limits (codes, both channels)."""

    @abc.abstractmethod
    def _do_get_limits(self) -> tuple[int, int]:
        """Read the soft limits (codes, both channels)."""

    @abc.abstractmethod
    def _do_get_vpd(self) -> float:
        """Read the servo drivers' scale, V per mechanical degree."""
