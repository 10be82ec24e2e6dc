"""A simulated GD-2 galvo board: the manual's wire protocol with fault injection, and its optics.

:class:`SimGD2` is transport-neutral: a server (:mod:`nlos_lab.sim_devices.serial_servers`) attaches a
:class:`SimLink` when the host opens the port (that is the DTR reset: the board resets and sends its
banner ``boot_s`` later), feeds it the bytes the host sends and writes out what :meth:`SimLink.take_output`
returns. Replies are framed ``BODY*HH\\n`` with the XOR checksum; commands with a bad checksum get
``ERR 1 checksum``; a command that arrives while a reply is still pending gets ``ERR 8 busy`` (sent after
the pending reply, so replies stay in order); a fault that starts is announced to every link with
``FAULT <flags>`` (the full STAT flags).

Instant by default: replies are due at once (``OK <settle_us>`` still reports the modelled settle time).
With ``realistic_timing=True`` a MOVE's reply is sent after its settle time and a stuck servo's ``ERR 6``
after 50 ms. Fault knobs act on the next ``n`` replies (optionally only to one command name):
:meth:`drop_replies`, :meth:`delay_replies`, :meth:`corrupt_replies`, :meth:`bad_checksum_replies`;
:meth:`corrupt_commands` damages incoming commands; :meth:`servo_fault`, :meth:`stick_servo`,
:meth:`set_interlock`, :meth:`set_over_temperature`, :meth:`disconnect`, :meth:`power_cycle`.

:meth:`SimGD2.beam_wall_point` tells the simulated camera which wall point the laser lights now.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
from nlos_lab.sim_devices.gd2_firmware import GD2Firmware, err

from nlos_lab.errors import InvalidParameterError
from nlos_lab.galvo_optics import GalvoOptics, default_optics

_log = logging.getLogger(__name__)

MAX_LINE_BYTES = 80
BANNER_BODY = "GD2 READY"


def xor_checksum(body: bytes) -> int:
    value = 0
    for byte in body:
        value ^= byte
    return value


def frame_line(body: str, *, bad_checksum: bool = False) -> bytes:
    raw = body.encode("ascii")
    cs = xor_checksum(raw) ^ (0x01 if bad_checksum else 0)
    return raw + b"*%02X\n" % cs


def check_line(line: bytes) -> str | None:
    """The command body of a received line, or None when its checksum is missing or wrong."""
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 3:
        return None
    body, digits = line[:star], line[star + 1:]
    if not all(d in b"0123456789ABCDEF" for d in digits) or int(digits, 16) != xor_checksum(body):
        return None
    try:
        return body.decode("ascii")
    except UnicodeDecodeError:
        return None


@dataclass
class _Fault:
    kind: str
    remaining: int
    command: str | None
    delay_s: float = 0.0


class SimLink:
    """One open connection of the host to the simulated board (one pty open, one TCP client)."""

    def __init__(self, sim: SimGD2, name: str):
        self.sim = sim
        self.name = name
        self.rx = bytearray()
        self.outbox: list[tuple[float, bytes]] = []
        self.dropped = False
        """Set by :meth:`SimGD2.disconnect`: the server must close this connection."""
        self.ready_at = 0.0
        """Until then the board is still booting: commands are lost, as the manual says."""

    def feed(self, data: bytes, now: float | None = None) -> None:
        self.sim._feed(self, data, time.monotonic() if now is None else now)

    def take_output(self, now: float | None = None) -> bytes:
        """The bytes due to be sent by ``now``, in order."""
        now = time.monotonic() if now is None else now
        with self.sim._lock:
            out = bytearray()
            while self.outbox and self.outbox[0][0] <= now:
                out += self.outbox.pop(0)[1]
            return bytes(out)

    def next_due(self) -> float | None:
        with self.sim._lock:
            return self.outbox[0][0] if self.outbox else None

    def _schedule(self, due: float, data: bytes) -> None:
        self.outbox.append((due, data))
        self.outbox.sort(key=lambda item: item[0])  # stable: equal times keep their order


class SimGD2:
    """A GD-2 board with its scanner optics. Thread-safe; servers and tests may call it concurrently."""

    def __init__(self, *, serial: str = "SN0042", firmware: str = "1.3.0", volts_per_degree: float = 0.5,
                 optics: GalvoOptics | None = None, realistic_timing: bool = False, boot_s: float = 0.05):
        self.firmware = GD2Firmware(serial, firmware, volts_per_degree)
        self.optics = optics if optics is not None else default_optics(volts_per_degree=volts_per_degree)
        if abs(self.optics.volts_per_degree - volts_per_degree) > 1e-12:
            raise InvalidParameterError("the sim's optics must use the board's volts_per_degree")
        self.realistic_timing = bool(realistic_timing)
        self.boot_s = float(boot_s)
        """Time from the reset (port opened) to the banner. The manual allows up to 2 s; the default is
        short but not zero, so the banner comes after pyserial has flushed its input on open."""
        self._lock = threading.RLock()
        self._links: list[SimLink] = []
        self._faults: list[_Fault] = []
        self._corrupt_commands = 0
        self.received_lines: list[bytes] = []
        """Every line the host sent, as received (with its ``\\n``)."""
        self.sent_lines: list[bytes] = []
        """Every line the board sent (after fault injection), in scheduling order."""
        self.opens = 0
        """How often a host opened the port (each open resets the board)."""

    # links -----------------------------------------------------------------------------------------
    def attach(self, name: str = "link") -> SimLink:
        """A host opened the port: the board resets (DTR) and sends its banner after ``boot_s``."""
        with self._lock:
            link = SimLink(self, name)
            self._links.append(link)
            self.opens += 1
            _log.debug("simulated GD-2 %s: host opened the %s link (open %d); resetting", self.firmware.serial,
                       name, self.opens)
            self.firmware.reset()
            link.ready_at = time.monotonic() + self.boot_s
            self._send(link, link.ready_at, BANNER_BODY)
            return link

    def detach(self, link: SimLink) -> None:
        with self._lock:
            if link in self._links:
                self._links.remove(link)

    @property
    def links(self) -> tuple[SimLink, ...]:
        with self._lock:
            return tuple(self._links)

    def _send(self, link: SimLink, due: float, body: str, *, bad_checksum: bool = False,
              corrupt: bool = False) -> None:
        data = frame_line(body, bad_checksum=bad_checksum)
        if corrupt and len(data) > 4:
            damaged = bytearray(data)
            damaged[len(body) // 2] ^= 0x04  # one flipped bit in the body; the checksum no longer fits
            data = bytes(damaged)
        self.sent_lines.append(data)
        link._schedule(due, data)

    def _broadcast_fault(self, now: float, started: int) -> None:
        if started:
            for link in self._links:
                self._send(link, now, f"FAULT {self.firmware.flags:02X}")

    # the wire --------------------------------------------------------------------------------------
    def _feed(self, link: SimLink, data: bytes, now: float) -> None:
        with self._lock:
            link.rx += data
            while True:
                nl = link.rx.find(b"\n")
                if nl < 0:
                    if len(link.rx) > 4 * MAX_LINE_BYTES:
                        link.rx.clear()  # garbage without an end of line: the board's buffer overflows
                    return
                raw = bytes(link.rx[:nl + 1])
                del link.rx[:nl + 1]
                self._handle(link, raw, now)

    def _handle(self, link: SimLink, raw: bytes, now: float) -> None:
        self.received_lines.append(raw)
        line = raw[:-1]
        if line.endswith(b"\r"):
            line = line[:-1]
        if not line or now < link.ready_at:
            return  # empty lines are ignored; commands before the banner are lost
        pending = [due for due, _ in link.outbox if due > now]
        if len(line) > MAX_LINE_BYTES:
            body, reply = None, err(3)
        else:
            body = check_line(line)
            if body is not None and self._corrupt_commands > 0:
                self._corrupt_commands -= 1
                body = None
            reply = err(1) if body is None else None
        if pending:  # the previous reply is still on its way: refuse, in order
            self._reply(link, max(pending), err(8), None)
            return
        if reply is not None:
            self._reply(link, now, reply, None)
            return
        result = self.firmware.execute(body)
        self._broadcast_fault(now, result.fault_started)
        due = now + (result.delay_s if self.realistic_timing else 0.0)
        self._reply(link, due, result.body, body.partition(" ")[0])

    def _reply(self, link: SimLink, due: float, body: str, command: str | None) -> None:
        fault = None
        for f in self._faults:
            if f.remaining > 0 and (f.command is None or f.command == command):
                fault = f
                break
        if fault is None:
            self._send(link, due, body)
            return
        fault.remaining -= 1
        self._faults = [f for f in self._faults if f.remaining > 0]
        if fault.kind == "drop":
            return
        if fault.kind == "delay":
            self._send(link, due + fault.delay_s, body)
        elif fault.kind == "corrupt":
            self._send(link, due, body, corrupt=True)
        elif fault.kind == "bad_checksum":
            self._send(link, due, body, bad_checksum=True)

    # fault knobs -----------------------------------------------------------------------------------
    def _add_fault(self, kind: str, n: int, command: str | None, delay_s: float = 0.0) -> None:
        if int(n) != n or n < 1:
            raise InvalidParameterError(f"n must be a positive integer, got {n}")
        with self._lock:
            self._faults.append(_Fault(kind, int(n), command, float(delay_s)))
        _log.debug("simulated GD-2 %s: fault injected: %s the next %d replies%s", self.firmware.serial, kind,
                   n, f" to {command}" if command else "")

    def drop_replies(self, n: int = 1, command: str | None = None) -> None:
        """Execute the next ``n`` commands (named ``command``, if given) but send no reply."""
        self._add_fault("drop", n, command)

    def delay_replies(self, delay_s: float, n: int = 1, command: str | None = None) -> None:
        """Send the next ``n`` replies ``delay_s`` late."""
        if not delay_s >= 0:
            raise InvalidParameterError(f"delay_s must be >= 0, got {delay_s}")
        self._add_fault("delay", n, command, delay_s)

    def corrupt_replies(self, n: int = 1, command: str | None = None) -> None:
        """Flip a bit in the body of the next ``n`` replies (their checksum then fails)."""
        self._add_fault("corrupt", n, command)

    def bad_checksum_replies(self, n: int = 1, command: str | None = None) -> None:
        """Send the next ``n`` replies with a wrong checksum."""
        self._add_fault("bad_checksum", n, command)

    def corrupt_commands(self, n: int = 1) -> None:
        """Damage the next ``n`` received commands on the way in: the board answers ``ERR 1 checksum``."""
        if int(n) != n or n < 1:
            raise InvalidParameterError(f"n must be a positive integer, got {n}")
        with self._lock:
            self._corrupt_commands += int(n)

    def servo_fault(self, axis: str = "x") -> None:
        """A servo driver reports a fault now (latched until RST): FAULT line, then MOVE gives ERR 6."""
        if axis not in ("x", "y"):
            raise InvalidParameterError(f"axis must be 'x' or 'y', got {axis!r}")
        with self._lock:
            self._broadcast_fault(time.monotonic(), self.firmware.set_servo_fault(axis))

    def stick_servo(self, axis: str | None = "x") -> None:
        """Make a servo unable to settle: the next MOVE answers ``ERR 6 servo`` (after 50 ms if realistic)."""
        from nlos_lab.sim_devices.gd2_firmware import FLAG_X_SERVO, FLAG_Y_SERVO

        if axis not in (None, "x", "y"):
            raise InvalidParameterError(f"axis must be 'x', 'y' or None, got {axis!r}")
        with self._lock:
            self.firmware.stuck_axes = {None: 0, "x": FLAG_X_SERVO, "y": FLAG_Y_SERVO}[axis]

    def set_interlock(self, is_open: bool) -> None:
        """Open (True) or close the laser interlock; opening disarms the board and sends a FAULT line."""
        with self._lock:
            self._broadcast_fault(time.monotonic(), self.firmware.set_interlock(is_open))

    def set_over_temperature(self, hot: bool) -> None:
        with self._lock:
            self._broadcast_fault(time.monotonic(), self.firmware.set_over_temperature(hot))

    def disconnect(self) -> None:
        """Drop every open connection (the USB cable pulled); hosts may connect again afterwards."""
        _log.debug("simulated GD-2 %s: fault injected: every link dropped", self.firmware.serial)
        with self._lock:
            for link in self._links:
                link.dropped = True
                link.outbox.clear()

    def power_cycle(self) -> None:
        """Reset the board as a power cycle does: state reset and a banner on every open link."""
        _log.debug("simulated GD-2 %s: fault injected: power cycle", self.firmware.serial)
        with self._lock:
            self.firmware.reset()
            now = time.monotonic()
            for link in self._links:
                link.outbox.clear()
                link.ready_at = now + self.boot_s
                self._send(link, link.ready_at, BANNER_BODY)

    # read-outs -------------------------------------------------------------------------------------
    @property
    def move_commands(self) -> int:
        return self.firmware.move_commands

    @property
    def moves(self) -> int:
        """Physical moves: MOVE commands that changed the setpoint (a resent MOVE does not move again)."""
        return self.firmware.moves

    @property
    def armed(self) -> bool:
        return self.firmware.armed

    def position_codes(self) -> tuple[int, int]:
        with self._lock:
            return self.firmware.position

    def beam_wall_point(self) -> np.ndarray | None:
        """The wall point (3,) m the beam lights now, from the sim's own optics; None while disarmed."""
        with self._lock:
            if not self.firmware.armed:
                return None
            hit = self.optics.wall_points_or_nan(np.asarray(self.firmware.position, dtype=np.float64))
        return None if np.isnan(hit[0]) else hit
