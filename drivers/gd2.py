"""Driver for the GD-2 two-axis galvo DAC over a serial line (pyserial).

Layers: :class:`GD2Galvo` (the :class:`~nlos_lab.acquisition.devices.GalvoScanner` hooks) -> command/reply
transactions with retries (this module) -> framing and checksums (:mod:`nlos_lab.drivers.gd2_protocol`) -> the
transport, any pyserial port name or URL opened with :func:`serial.serial_for_url` (``/dev/ttyUSB0``,
``/dev/pts/N``, ``socket://127.0.0.1:PORT``, ``loop://``).

Behaviour on the wire (see docs/devices_gd2.md):
* open: wait up to 2.5 s for the ``GD2 READY`` banner (the board resets when the port opens); with none,
  send ``*IDN?``: a valid reply means the board was already running. A damaged or lost reply to it is
  resent like any command (bounded retries); the error then says whether nothing answered, something
  answered that is no GD-2, or the replies were garbled. With the banner: ``*IDN?`` for the identity.
* one command in flight, under a lock; unsolicited ``FAULT <flags>`` lines are recorded (reported by
  ``status()``), never taken as replies; replies of the wrong form are skipped as stale.
* a reply that is damaged (checksum, framing) or missing (``reply_timeout_s``), or an ``ERR 1``/``ERR 8``,
  makes the driver resend the command (every GD-2 command is idempotent) up to ``retries`` times; then
  DeviceProtocolError / DeviceTimeoutError / the ERR's own error, naming the command.
* pyserial errors become DeviceDisconnectedError (chained); the port is closed and the next call
  reopens it (through :meth:`GalvoScanner._ensure_link`).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import termios
import threading
import time

import serial
from nlos_lab.drivers import gd2_protocol as proto

from nlos_lab.acquisition.devices import GalvoScanner, Identity
from nlos_lab.acquisition.limits import GD2_LIMITS
from nlos_lab.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceTimeoutError,
    GalvoResetError,
    InvalidParameterError,
    LimitError,
    NotArmedError,
)
from nlos_lab.galvo_optics import GalvoOptics

LINK_ERRORS = (serial.SerialException, OSError, termios.error)
"""What a serial link that went away raises: pyserial's own errors, the OS's, and ``termios.error`` from
``flush()`` (``tcdrain``) on a pseudo-terminal or USB adapter whose other end is gone (it is not an OSError)."""

_log = logging.getLogger(__name__)
LOG_BYTES = 120
"""Log lines show at most this many characters of a line sent or received."""

_FAILURE_WORDS = {"timeout": "no reply", "damaged": "damaged reply", "err": "busy or checksum ERR reply"}

READ_POLL_S = 0.02
"""pyserial read timeout while waiting for bytes (the driver keeps its own deadlines)."""
REOPEN_GAP_S = 0.1
"""A port closed by this driver stays closed at least this long before it is opened again, so that the
board (and a simulated board on a pty, which sees opens only as the end of a hang-up) resets cleanly."""


class GD2Galvo(GalvoScanner):
    """A GD-2 board on ``port`` (a pyserial port name or URL).

    Args:
        port: e.g. ``/dev/ttyUSB0``, ``/dev/pts/3``, ``socket://127.0.0.1:5555``.
        optics: the scanner model for :meth:`point_at`; default: the nominal model with the board's VPD.
        reply_timeout_s: how long to wait for each reply (the board answers a MOVE within 50 ms).
        retries: resends after a damaged or missing reply (so at most ``retries + 1`` attempts).
        banner_timeout_s: how long to wait for the banner after opening (the manual: 2.5 s).
        quiet_s: silence waited for before a resend, so late bytes of the failed attempt are discarded.

    A move the interface refuses before sending carries the ``ERR`` number the board would have answered.
    """

    refusal_codes = {LimitError: proto.ERR_LIMITS, NotArmedError: proto.ERR_NOT_ARMED}

    def __init__(self, port: str, *, optics: GalvoOptics | None = None, reply_timeout_s: float = 0.5,
                 retries: int = 3, banner_timeout_s: float = proto.BANNER_GIVE_UP_S, quiet_s: float = 0.02):
        super().__init__(optics=optics, limits=GD2_LIMITS)
        if not isinstance(port, str) or not port:
            raise InvalidParameterError(f"port must be a port name or pyserial URL, got {port!r}")
        for name, value in (("reply_timeout_s", reply_timeout_s), ("banner_timeout_s", banner_timeout_s)):
            if not (isinstance(value, int | float) and 0 < value <= 60):
                raise InvalidParameterError(f"{name} must be in (0, 60] s, got {value!r}")
        if not (isinstance(quiet_s, int | float) and 0 <= quiet_s <= 1):
            raise InvalidParameterError(f"quiet_s must be in [0, 1] s, got {quiet_s!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 10:
            raise InvalidParameterError(f"retries must be an integer in [0, 10], got {retries!r}")
        self.port = port
        self.reply_timeout_s = float(reply_timeout_s)
        self.banner_timeout_s = float(banner_timeout_s)
        self.quiet_s = float(quiet_s)
        self.retries = retries
        self._ser: serial.SerialBase | None = None
        self._closed_at = -REOPEN_GAP_S
        self._rx = bytearray()
        self._io_lock = threading.Lock()
        self._fault_events: list[int] = []
        self.fault_log: list[tuple[float, int]] = []
        """Every ``FAULT`` line received: (time.monotonic() at arrival, flags)."""
        self.discarded_lines: list[bytes] = []
        """Lines that were neither the awaited reply nor a FAULT (stale, damaged, noise), newest last."""
        self._discard_count = 0
        self.banner_seen = False
        """Whether the last open saw the banner (False: the board answered ``*IDN?`` instead)."""

    # transport -------------------------------------------------------------------------------------
    def _open_port(self) -> None:
        gap = self._closed_at + REOPEN_GAP_S - time.monotonic()
        if gap > 0:
            time.sleep(gap)
        try:
            self._ser = serial.serial_for_url(
                self.port, baudrate=proto.BAUDRATE, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE, xonxoff=False, rtscts=False, dsrdtr=False,
                timeout=READ_POLL_S, write_timeout=1.0)
        except (*LINK_ERRORS, ValueError) as err:
            _log.debug("GD-2 port %r cannot be opened: %s", self.port, err)
            raise DeviceNotFoundError(f"cannot open the GD-2 port {self.port!r}: {err}") from err
        self._rx.clear()
        _log.debug("GD-2 port %r opened", self.port)

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        self._rx.clear()
        if ser is not None:
            self._closed_at = time.monotonic()
            sock = getattr(ser, "_socket", None)
            if sock is not None:
                # socket:// -- pyserial's close() leaks the socket when shutdown() fails (the peer is
                # already gone) and then sleeps 0.3 s; close it here instead (REOPEN_GAP_S gives the gap).
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                sock.close()
                ser._socket = None
                ser.is_open = False
                return
            try:
                ser.close()
            except LINK_ERRORS:
                pass  # the port is already gone; nothing more to release

    def _lost(self, err: Exception, command: str | None):
        self._close_port()
        what = f" during {command!r}" if command else ""
        _log.warning("GD-2 on %r disconnected%s: %s", self.port, what, err)
        raise DeviceDisconnectedError(f"GD-2 on {self.port!r} disconnected{what}: {err}") from err

    def _port(self, command: str | None) -> serial.SerialBase:
        if self._ser is None:
            raise DeviceDisconnectedError(f"GD-2 on {self.port!r} is disconnected (port closed)")
        return self._ser

    def _write(self, data: bytes, command: str) -> None:
        ser = self._port(command)
        _log.debug("GD-2 %s -> %.*r", self.port, LOG_BYTES, data)
        try:
            ser.write(data)
            ser.flush()
        except LINK_ERRORS as err:
            self._lost(err, command)

    def _fill(self, command: str | None, wait: bool) -> int:
        """Move available bytes into the receive buffer; with ``wait``, block up to READ_POLL_S."""
        ser = self._port(command)
        try:
            waiting = ser.in_waiting
            if waiting or wait:
                chunk = ser.read(max(1, waiting))
                self._rx += chunk
                return len(chunk)
        except LINK_ERRORS as err:
            self._lost(err, command)
        return 0

    def _read_line(self, deadline: float, command: str | None) -> bytes | None:
        """The next complete line (without ``\\n``), or None at the deadline."""
        while True:
            nl = self._rx.find(b"\n")
            if nl >= 0:
                line = bytes(self._rx[:nl])
                del self._rx[:nl + 1]
                return line
            if len(self._rx) > 4 * proto.MAX_LINE_BYTES:  # runaway garbage: hand it back as one bad line
                line = bytes(self._rx)
                self._rx.clear()
                return line
            if time.monotonic() >= deadline:
                return None
            self._fill(command, wait=True)

    # line classification -----------------------------------------------------------------------------
    @staticmethod
    def _is_banner(line: bytes) -> bool:
        bare = line.rstrip(b"\r")
        if bare == proto.BANNER.encode():
            return True
        try:
            return proto.unframe(bare) == proto.BANNER
        except proto.FrameError:
            return False

    def _record_fault(self, flags: int) -> None:
        _log.warning("GD-2 on %r reports FAULT %#x", self.port, flags)
        self._fault_events.append(flags)
        self.fault_log.append((time.monotonic(), flags))

    def _take_unsolicited(self, line: bytes) -> None:
        """A line that is no reply: a ``FAULT`` report is recorded, anything else discarded."""
        try:
            flags = proto.parse_fault(proto.unframe(line))
        except proto.FrameError:
            flags = None
        if flags is None:
            self._discard(line)
        else:
            self._record_fault(flags)

    def _discard(self, line: bytes) -> None:
        _log.debug("GD-2 %s <- %.*r (discarded: not the awaited reply)", self.port, LOG_BYTES, line)
        self._discard_count += 1
        self.discarded_lines.append(line)
        del self.discarded_lines[:-100]

    def _drain(self, quiet_s: float, command: str) -> None:
        """Throw away stale input before sending (recording FAULT lines); wait for ``quiet_s`` of silence."""
        end = time.monotonic() + quiet_s
        while True:
            if self._fill(command, wait=False):
                end = time.monotonic() + quiet_s
                continue
            if time.monotonic() >= end:
                break
            time.sleep(0.002)
        *lines, rest = bytes(self._rx).split(b"\n")
        self._rx.clear()
        reset = False
        for line in lines:
            if self._is_banner(line):
                reset = True
                continue
            self._take_unsolicited(line)
        if rest:
            self._discard(rest)
        if reset:
            _log.warning("GD-2 on %r reset itself (banner before %r)", self.port, command)
            raise GalvoResetError(f"GD-2 on {self.port!r} reset itself (banner received before {command!r}); "
                                  "it is now disarmed with full-range limits")

    # transactions ----------------------------------------------------------------------------------
    def _await_reply(self, command: str, parse):
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            line = self._read_line(deadline, command)
            if line is None:
                _log.debug("GD-2 %s: no reply to %r within %g s", self.port, command, self.reply_timeout_s)
                return "timeout", None
            _log.debug("GD-2 %s <- %.*r", self.port, LOG_BYTES, line)
            if self._is_banner(line):
                _log.warning("GD-2 on %r reset itself while %r waited for its reply", self.port, command)
                raise GalvoResetError(f"GD-2 on {self.port!r} reset itself while {command!r} waited for its "
                                      "reply; it is now disarmed with full-range limits")
            try:
                body = proto.unframe(line)
            except proto.FrameError as err:
                self._discard(line)
                return "damaged", err
            flags = proto.parse_fault(body)
            if flags is not None:
                self._record_fault(flags)
                continue
            err_reply = proto.parse_err(body)
            if err_reply is not None:
                return "err", err_reply
            value = parse(body)
            if value is None:
                self._discard(line)  # a reply of the wrong form: stale, keep waiting for ours
                continue
            return "ok", value

    def _exchange(self, command: str, parse) -> tuple[bool, object, list[tuple[str, object]]]:
        """Send ``command``, resending on a damaged or missing reply or a retryable ERR, at most
        ``retries + 1`` times. Returns ``(True, value, failures)`` on a valid reply, else
        ``(False, None, failures)``; ``failures`` holds ``(kind, detail)`` of every failed attempt (kind
        "timeout", "damaged" or "err"). A final ERR (the board refused the command) is raised at once."""
        with self._io_lock:
            payload = proto.frame(command)
            failures: list[tuple[str, object]] = []
            for attempt in range(self.retries + 1):
                self._drain(0.0 if attempt == 0 else self.quiet_s, command)
                self._write(payload, command)
                kind, value = self._await_reply(command, parse)
                if kind == "ok":
                    return True, value, failures
                if kind == "err":
                    code, word = value
                    if code not in proto.RETRYABLE_ERRORS:
                        _log.debug("GD-2 on %r refused %r: ERR %s %s", self.port, command, code, word)
                        raise proto.error_for(command, code, word)
                failures.append((kind, value))
                _log.warning("GD-2 on %r: %s to %r (attempt %d of %d)%s", self.port, _FAILURE_WORDS[kind], command,
                             attempt + 1, self.retries + 1, "; resending" if attempt < self.retries else "")
            return False, None, failures

    def _transact(self, command: str, parse):
        """Send ``command`` and return its parsed reply, resending on damaged or missing replies."""
        ok, value, failures = self._exchange(command, parse)
        if ok:
            return value
        attempts = len(failures)
        kind, value = failures[-1]
        if kind == "timeout":
            raise DeviceTimeoutError(f"GD-2 on {self.port!r}: no reply to {command!r} after {attempts} "
                                     f"attempts of {self.reply_timeout_s} s")
        if kind == "damaged":
            raise DeviceProtocolError(f"GD-2 on {self.port!r}: damaged reply to {command!r} on all "
                                      f"{attempts} attempts; last: {value}") from value
        code, word = value
        raise proto.error_for(command, code, word)

    def _identify_running_board(self) -> tuple[str, str]:
        """No banner: the board may already be running. ``*IDN?`` is sent, and resent within the normal
        bounded retries when its reply is damaged or lost (a damaged reply proves something is there);
        the error says what happened: no answer at all, answers that are no GD-2 replies, or garbled ones."""
        discarded_before = self._discard_count
        ok, value, failures = self._exchange("*IDN?", proto.parse_idn)
        if ok:
            return value
        attempts = len(failures)
        damaged = [detail for kind, detail in failures if kind == "damaged"]
        busy = [detail for kind, detail in failures if kind == "err"]
        waited = (f"no {proto.BANNER!r} banner within {self.banner_timeout_s} s, then {attempts} "
                  f"'*IDN?' attempts of {self.reply_timeout_s} s each")
        if damaged:
            raise DeviceProtocolError(
                f"a device answers on {self.port!r} but its replies to '*IDN?' were damaged on {len(damaged)} of "
                f"{attempts} attempts ({waited}); check the cable and that the port runs at {proto.BAUDRATE} "
                f"baud; last: {damaged[-1]}") from damaged[-1]
        if busy:
            code, word = busy[-1]
            raise DeviceProtocolError(
                f"a GD-2 answers on {self.port!r} but refused '*IDN?' with ERR {code} {word} on {len(busy)} of "
                f"{attempts} attempts ({waited})")
        if self._discard_count > discarded_before:
            raise DeviceNotFoundError(
                f"no GD-2 answered on {self.port!r}: {waited}; something answered, but not as a GD-2 "
                f"(last line: {self.discarded_lines[-1][:40]!r})")
        raise DeviceNotFoundError(f"no GD-2 answered on {self.port!r}: {waited}, and nothing came back")

    def _handshake(self) -> Identity:
        """Banner handling as the manual says, then the identity."""
        deadline = time.monotonic() + self.banner_timeout_s
        self.banner_seen = False
        while not self.banner_seen:
            line = self._read_line(deadline, None)
            if line is None:
                break
            _log.debug("GD-2 %s <- %.*r (at open)", self.port, LOG_BYTES, line)
            if self._is_banner(line):
                self.banner_seen = True
                continue
            self._take_unsolicited(line)
        if not self.banner_seen:
            try:
                serial_no, firmware = self._identify_running_board()
            except GalvoResetError:
                # the banner came late (a slow boot): the board has just reset, so ask as after a banner
                self.banner_seen = True
        if self.banner_seen:
            serial_no, firmware = self._transact("*IDN?", proto.parse_idn)
        return Identity(model="GD2", serial=serial_no, firmware=firmware)

    # hooks -----------------------------------------------------------------------------------------
    def _do_open(self) -> Identity:
        self._open_port()
        try:
            return self._handshake()
        except BaseException:
            self._close_port()
            raise

    def _do_close(self) -> None:
        self._close_port()

    def _do_reconnect(self) -> Identity:
        _log.warning("GD-2 on %r: reconnecting", self.port)
        self._close_port()
        try:
            return self._do_open()
        except DeviceNotFoundError as err:
            raise DeviceDisconnectedError(f"GD-2 on {self.port!r} is still gone: {err}") from err

    def _do_arm(self) -> None:
        self._transact("ARM", proto.parse_ok)

    def _do_disarm(self) -> None:
        self._transact("DISARM", proto.parse_ok)

    def _do_reset(self) -> None:
        self._transact("RST", proto.parse_ok)

    def _do_move(self, x_code: int, y_code: int) -> float:
        return self._transact(f"MOVE {x_code} {y_code}", proto.parse_move)

    def _do_position(self) -> tuple[int, int]:
        return self._transact("POS?", proto.parse_pos)

    def _do_status(self) -> tuple[int, tuple[int, ...]]:
        flags = self._transact("STAT?", proto.parse_stat)
        events, self._fault_events = tuple(self._fault_events), []
        return flags, events

    def _do_set_limits(self, min_code: int, max_code: int) -> None:
        self._transact(f"LIM {min_code} {max_code}", proto.parse_ok)

    def _do_get_limits(self) -> tuple[int, int]:
        return self._transact("LIM?", proto.parse_lim)

    def _do_get_vpd(self) -> float:
        return self._transact("VPD?", proto.parse_vpd)
