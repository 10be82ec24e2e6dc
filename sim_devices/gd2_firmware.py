"""The GD-2 board's command interpreter, as the vendor manual describes it (no I/O, no threads).

:class:`GD2Firmware` turns one received command body into one reply body and keeps the board's state:
setpoint and servo position, armed flag, soft limits, status flags, interlock. Framing, checksums,
timing and fault injection on the wire live in :mod:`nlos_lab.sim_devices.gd2`. This is an implementation of the
manual written independently of the driver (it shares no code with ``drivers/``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from nlos_lab.acquisition.limits import GD2_LIMITS

CODE_MIN = int(GD2_LIMITS["code"].minimum)
CODE_MAX = int(GD2_LIMITS["code"].maximum)
VOLTS_PER_CODE = 10.0 / 32768.0

FLAG_ARMED = 0x01
FLAG_MOVING = 0x02
FLAG_X_SERVO = 0x04
FLAG_Y_SERVO = 0x08
FLAG_OVER_TEMPERATURE = 0x10
FLAG_INTERLOCK_OPEN = 0x20
FAULT_FLAGS = FLAG_X_SERVO | FLAG_Y_SERVO | FLAG_OVER_TEMPERATURE | FLAG_INTERLOCK_OPEN

ERROR_WORDS = {1: "checksum", 2: "unknown", 3: "argument", 4: "limits", 5: "disarmed", 6: "servo",
               7: "interlock", 8: "busy"}
SERVO_TIMEOUT_US = 50_000
"""The manual: a MOVE that does not settle within 50 ms is answered ERR 6."""

_INT = re.compile(r"[-+]?\d+")


def err(code: int) -> str:
    return f"ERR {code} {ERROR_WORDS[code]}"


@dataclass
class FirmwareReply:
    """One reply body and how long the board takes before sending it (servo settling), in seconds."""

    body: str
    delay_s: float = 0.0
    fault_started: int = 0
    """FAULT flags that this command made start (to be announced with a FAULT line)."""


class GD2Firmware:
    """State machine of one GD-2 board."""

    def __init__(self, serial: str = "SN0042", firmware: str = "1.3.0", volts_per_degree: float = 0.5):
        self.serial = serial
        self.firmware = firmware
        self.volts_per_degree = float(volts_per_degree)
        self.interlock_open = False
        self.over_temperature = False
        self.servo_fault_flags = 0
        self.stuck_axes = 0
        """Axes (FLAG_X_SERVO / FLAG_Y_SERVO bits) whose servo will not settle: a MOVE gives ERR 6."""
        self.move_commands = 0
        """MOVE commands executed (a resent MOVE counts again)."""
        self.moves = 0
        """Physical moves: executed MOVEs that changed the setpoint."""
        self.reset()

    # state -----------------------------------------------------------------------------------------
    def reset(self) -> None:
        """What ``RST`` and a power-up do: outputs to 0 V, disarmed, limits to full range."""
        self.armed = False
        self.setpoint = (0, 0)
        self.position = (0, 0)
        self.limits = (CODE_MIN, CODE_MAX)
        self.servo_fault_flags = 0

    @property
    def flags(self) -> int:
        value = FLAG_ARMED if self.armed else 0
        value |= self.servo_fault_flags
        if self.over_temperature:
            value |= FLAG_OVER_TEMPERATURE
        if self.interlock_open:
            value |= FLAG_INTERLOCK_OPEN
        return value

    def settle_us(self, old: tuple[int, int], new: tuple[int, int]) -> int:
        """Settle time model: 300 us plus 200 us per degree below 1 deg, up to 5 ms for a full-scale step."""
        step_codes = max(abs(a - b) for a, b in zip(old, new, strict=True))
        step_deg = step_codes * VOLTS_PER_CODE / self.volts_per_degree
        full_deg = (CODE_MAX - CODE_MIN) * VOLTS_PER_CODE / self.volts_per_degree
        us = 300.0 + 200.0 * min(step_deg, 1.0)
        if step_deg > 1.0:
            us += 4500.0 * (step_deg - 1.0) / max(full_deg - 1.0, 1e-9)
        return int(math.floor(us + 0.5))

    # inputs that are not commands ------------------------------------------------------------------
    def set_interlock(self, is_open: bool) -> int:
        """Open or close the interlock input; returns the fault flags that started (for a FAULT line)."""
        was = self.interlock_open
        self.interlock_open = bool(is_open)
        if self.interlock_open and not was:
            self.armed = False  # outputs ramp to 0 V while the interlock is open
            self.setpoint = self.position = (0, 0)
            return FLAG_INTERLOCK_OPEN
        return 0

    def set_servo_fault(self, axis: str) -> int:
        """Latch a servo fault on axis 'x' or 'y' (cleared by RST); returns the flag that started."""
        bit = {"x": FLAG_X_SERVO, "y": FLAG_Y_SERVO}[axis]
        new = bit & ~self.servo_fault_flags
        self.servo_fault_flags |= bit
        return new

    def set_over_temperature(self, hot: bool) -> int:
        was = self.over_temperature
        self.over_temperature = bool(hot)
        return FLAG_OVER_TEMPERATURE if hot and not was else 0

    # commands --------------------------------------------------------------------------------------
    def execute(self, body: str) -> FirmwareReply:
        """The reply to one command body (checksum already verified and stripped)."""
        name, _, rest = body.partition(" ")
        args = rest.split()
        handler = {
            "*IDN?": self._idn, "RST": self._rst, "ARM": self._arm, "DISARM": self._disarm,
            "MOVE": self._move, "POS?": self._pos, "STAT?": self._stat, "LIM": self._lim, "LIM?": self._lim_q,
            "VPD?": self._vpd,
        }.get(name)
        if handler is None:
            return FirmwareReply(err(2))
        return handler(args)

    @staticmethod
    def _ints(args: list[str], n: int) -> list[int] | None:
        if len(args) != n or not all(_INT.fullmatch(a) for a in args):
            return None
        values = [int(a) for a in args]
        if not all(CODE_MIN <= v <= CODE_MAX for v in values):
            return None
        return values

    def _idn(self, args):
        return FirmwareReply(err(3) if args else f"GD2,{self.serial},{self.firmware}")

    def _rst(self, args):
        if args:
            return FirmwareReply(err(3))
        self.reset()
        return FirmwareReply("OK")

    def _arm(self, args):
        if args:
            return FirmwareReply(err(3))
        if self.interlock_open:
            return FirmwareReply(err(7))
        if self.servo_fault_flags:
            return FirmwareReply(err(6))
        if not self.armed:
            self.armed = True
            self.setpoint = self.position = (0, 0)
        return FirmwareReply("OK")

    def _disarm(self, args):
        if args:
            return FirmwareReply(err(3))
        self.armed = False
        self.setpoint = self.position = (0, 0)
        return FirmwareReply("OK")

    def _move(self, args):
        values = self._ints(args, 2)
        if values is None:
            return FirmwareReply(err(3))
        if not self.armed:
            return FirmwareReply(err(5))
        lo, hi = self.limits
        if not all(lo <= v <= hi for v in values):
            return FirmwareReply(err(4))
        target = (values[0], values[1])
        self.move_commands += 1
        if self.servo_fault_flags:
            return FirmwareReply(err(6))
        old = self.position
        if target != self.setpoint:
            self.moves += 1
        self.setpoint = target
        if self.stuck_axes:
            started = self.stuck_axes & ~self.servo_fault_flags
            self.servo_fault_flags |= self.stuck_axes
            return FirmwareReply(err(6), delay_s=SERVO_TIMEOUT_US * 1e-6, fault_started=started)
        self.position = target
        settle = self.settle_us(old, target)
        return FirmwareReply(f"OK {settle}", delay_s=settle * 1e-6)

    def _pos(self, args):
        if args:
            return FirmwareReply(err(3))
        return FirmwareReply(f"POS {self.position[0]} {self.position[1]}")

    def _stat(self, args):
        return FirmwareReply(err(3) if args else f"STAT {self.flags:02X}")

    def _lim(self, args):
        values = self._ints(args, 2)
        if values is None or values[0] >= values[1]:
            return FirmwareReply(err(3))
        self.limits = (values[0], values[1])
        return FirmwareReply("OK")

    def _lim_q(self, args):
        return FirmwareReply(err(3) if args else f"LIM {self.limits[0]} {self.limits[1]}")

    def _vpd(self, args):
        return FirmwareReply(err(3) if args else f"VPD {self.volts_per_degree:g}")
