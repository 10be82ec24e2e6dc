"""Hamamatsu streak systems run by HPD-TA, driven over its RemoteEx TCP server
(``shared/devices/hamamatsu-remoteex.md``).

Layers: :class:`RemoteExCamera` (the :class:`~nlos_lab.acquisition.devices.StreakCamera` hooks) ->
:mod:`nlos_lab.drivers.remoteex_protocol`
(message and value formats) -> two TCP sockets (:class:`_Link`): the command port and the data port next
to it. ``RemoteExCamera.from_address("remoteex://HOST[:PORT]")``; the port defaults to 1001.

What the driver does that the manual leaves to the host (see docs/devices_remoteex.md):
- One command in flight, under one lock; a reader thread takes every message off the command port (a
  message ends at a CR not followed by LF; at most ``MAX_MESSAGE_BYTES``) and routes replies by command
  name (case-insensitive), EC 4 notices to a bounded queue and EC 5 warnings to ``warnings``, so neither,
  arriving between a command and its reply, passes for the reply.
- Reply timeouts: ``reply_timeout_s`` (5 s) for ordinary commands, ``app_start_timeout_s`` (30 s) for
  ``AppStart``. After a timeout nothing is resent blindly: both sockets are reconnected and
  ``AsyncCommandStatus()`` is asked first. A read or a set is then sent again (it is idempotent); an
  ``AcqStart`` is only sent again when the application is idle *and* no end-of-acquisition notice came,
  i.e. when it never started; otherwise its acquisition is awaited and read.
- ``AcqStart`` answered EC 7 (something else is running): ``AcqStop``, poll ``AsyncCommandStatus()``
  until idle (at most ``stop_timeout_s``, 5 s), start again once.
- One frame is one ``AcqStart(Acquire)`` of ``NrExposures = frames_summed`` exposures, awaited by its
  ``EndAcq`` notice (``AcqAcqMonitor(All)`` is switched on at open) or, failing that, by polling
  ``AsyncCommandStatus()``, then read from the ring buffer (``ImgRingBufferGet(Data,<seq>)``, the seq of
  its ``Livemonitor`` notice) or else with ``ImgDataGet(current,Data)``; the announced size is checked
  against the readout before a byte is read. An image cut short (the
  connection closed mid-image, or fewer bytes than announced) is never returned: the sockets are
  reconnected and the frame acquired again, at most ``max_image_retries`` times.
- MCP gain safety: the gain is set to 0 before Focus mode (:meth:`RemoteExCamera.set_mode`), after
  :meth:`abort` and, by default, on close. A camera found in Focus is switched to Operate (the gain
  kept) before an acquisition.
- The allowed time ranges and the MCP gain range come from ``DevParamInfoEx``; settings outside them are
  refused before anything is sent.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import queue
import re
import select
import socket
import threading
import time
from dataclasses import replace

import numpy as np
from nlos_lab.drivers import remoteex_protocol as proto

from nlos_lab.acquisition.devices import (
    CameraSettings,
    CameraStatus,
    Frame,
    Identity,
    StreakCamera,
    TriggerMode,
)
from nlos_lab.acquisition.limits import REMOTEEX_LIMITS, REMOTEEX_MODEL_MARK, check_float
from nlos_lab.errors import (
    AcquisitionAbortedError,
    CameraBusyError,
    CameraValueRefusedError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceRefusedError,
    DeviceStateError,
    DeviceTimeoutError,
    FrameTransferError,
    InvalidParameterError,
    UnknownRequestError,
)

SCHEME = "remoteex://"
READOUT_S = 0.040           # allowance for the readout after the exposures, s
CRLF_GRACE_S = 0.05         # how long a trailing CR waits for an LF when the reply may hold CR LF inside
MAX_NOTICES = 256           # notices kept until read (older ones are dropped)
MAX_WARNINGS = 64           # EC 5 warnings kept in RemoteExCamera.warnings
MAX_DRAIN_BYTES = 64 << 20  # stale bytes thrown away on the data port before a transfer, at most
_log = logging.getLogger(__name__)
LOG_CHARS = 200
"""Log lines show at most this many characters of a message sent or received (images: their size only)."""
ACQ_MODES = ("Acquire", "AI", "PC")
_ADDRESS_RE = re.compile(r"^remoteex://(\[[^\]]+\]|[^:/\[\]]+)(?::(\d+))?/?$", re.IGNORECASE)
_TRIGGER = {TriggerMode.INTERNAL: "Internal", TriggerMode.EXTERNAL: "External"}
_REFUSALS = {
    proto.EC_SYNTAX: UnknownRequestError,
    proto.EC_UNKNOWN: UnknownRequestError,
    proto.EC_MISSING: UnknownRequestError,
    proto.EC_CANNOT_EXECUTE: CameraBusyError,
    proto.EC_OUT_OF_RANGE: CameraValueRefusedError,
}


def is_remoteex_address(address: str) -> bool:
    return str(address).lower().startswith(SCHEME)


def parse_address(address: str) -> tuple[str, int]:
    """``"remoteex://HOST[:PORT]"`` -> (host, command port); the port defaults to 1001."""
    m = _ADDRESS_RE.match(str(address).strip())
    if not m:
        raise InvalidParameterError(f"RemoteEx address must be remoteex://HOST[:PORT], got {address!r}")
    host = m.group(1).strip("[]")
    port = int(m.group(2)) if m.group(2) else proto.DEFAULT_PORT
    if not 1 <= port <= 65534:
        raise InvalidParameterError(f"the PORT of remoteex://HOST[:PORT] must be 1 ... 65534 (the data port is the "
                                    f"next one), got {port} in {address!r}")
    return host, port


def describe_readout(info: dict[str, str]) -> str:
    """``OrcaFlash 4.0 V3 C13440-20C serial 301730 firmware 4.20``: the readout's identity on one line."""
    parts = [info.get("model", "")]
    if info.get("product_number"):
        parts.append(info["product_number"])
    for key in ("serial", "firmware", "version"):
        if info.get(key):
            parts.append(f"{key} {info[key]}")
    return " ".join(p for p in parts if p)


class _Notices:
    """The notices not yet read, at most ``maxlen`` (the oldest gives way), with ``queue.Queue``'s reads."""

    def __init__(self, maxlen: int):
        self._items: collections.deque = collections.deque(maxlen=maxlen)
        self._cond = threading.Condition()

    def put_nowait(self, item) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify()

    def get_nowait(self):
        with self._cond:
            if not self._items:
                raise queue.Empty
            return self._items.popleft()

    def get(self, timeout: float):
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._items:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise queue.Empty
                self._cond.wait(left)
            return self._items.popleft()

    def qsize(self) -> int:
        with self._cond:
            return len(self._items)


class _LinkLost(Exception):
    """The reply did not come (timeout) or the connection closed while waiting for it."""


class _ImageLost(Exception):
    """The image (or scaling table) on the data port was cut short."""


class _Link:
    """The two sockets of one RemoteEx session and the command port's reader thread."""

    def __init__(self, host: str, port: int, data_port: int, timeout_s: float, notices: _Notices,
                 warnings: collections.deque):
        self.where = f"{host}:{port}"
        self.notices = notices
        self.warnings = warnings
        self.cmd = self._connect(host, port, proto.GREETING, timeout_s)
        try:
            self.data = self._connect(host, data_port, proto.DATA_GREETING, timeout_s)
        except BaseException:
            self.cmd.close()
            raise
        self._cond = threading.Condition()
        self._waiting_for: str | None = None
        self._reply: proto.Reply | None = None
        self._multiline = False
        self.dead: str | None = None
        self.protocol_error: str | None = None
        self.stale_replies: list[proto.Reply] = []
        self._reader = threading.Thread(target=self._read_loop, name=f"remoteex-reader {self.where}", daemon=True)
        self._reader.start()

    @staticmethod
    def _connect(host: str, port: int, greeting: str, timeout_s: float) -> socket.socket:
        try:
            sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as err:
            raise DeviceNotFoundError(f"no RemoteEx server answers at {host}:{port} ({err}); is HPD-TA running "
                                      "with RemoteEx enabled?") from err
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf = bytearray()
            deadline = time.monotonic() + timeout_s
            while proto.TERMINATOR not in buf:
                sock.settimeout(max(0.001, deadline - time.monotonic()))
                chunk = sock.recv(256)
                if not chunk:
                    raise DeviceProtocolError(f"{host}:{port} closed the connection before its greeting")
                buf += chunk
                if len(buf) > 256:
                    break
            lines = proto.split_lines(buf)
            if not lines or lines[0].strip() != greeting:
                raise DeviceProtocolError(f"{host}:{port} greeted {lines[:1] or bytes(buf)!r}, expected "
                                          f"{greeting!r}: not a RemoteEx server?")
            if buf:
                raise DeviceProtocolError(f"{host}:{port} sent {bytes(buf)!r} after its greeting")
        except TimeoutError as err:
            sock.close()
            raise DeviceTimeoutError(f"{host}:{port} sent no RemoteEx greeting within {timeout_s:g} s") from err
        except OSError as err:
            sock.close()
            raise DeviceDisconnectedError(f"{host}:{port} failed during the greeting: {err}") from err
        except BaseException:
            sock.close()
            raise
        return sock

    def _read_loop(self) -> None:
        splitter = proto.MessageSplitter()
        why = "closed by the server"
        while True:
            if splitter.ends_with_cr:
                # the CR may be followed by an LF still on its way (a reply holding CR LF, split there)
                with self._cond:
                    wait_more = self._multiline
                try:
                    more = wait_more and bool(select.select([self.cmd], [], [], CRLF_GRACE_S)[0])
                except (OSError, ValueError):
                    more = False
                if not more:
                    self._route_all(splitter.flush())
                    continue
            try:
                self.cmd.settimeout(None)
                chunk = self.cmd.recv(65536)
            except OSError as err:
                why = f"connection error: {err}"
                chunk = b""
            if chunk:
                try:
                    lines = splitter.feed(chunk)
                except proto.MessageTooLong as err:
                    with self._cond:
                        self.protocol_error = f"{err}, at {self.where}; the connection is closed"
                    why, chunk = "closed after a protocol error", b""
                    with contextlib.suppress(OSError):
                        self.cmd.shutdown(socket.SHUT_RDWR)
                else:
                    self._route_all(lines)
            if not chunk:
                with self._cond:
                    if self.dead is None:
                        self.dead = why
                    self._cond.notify_all()
                return

    def _route_all(self, lines: list[str]) -> None:
        for line in lines:
            if line.strip():
                self._route(line)

    def _route(self, line: str) -> None:
        _log.debug("RemoteEx %s <- %.*r", self.where, LOG_CHARS, line)
        try:
            reply = proto.parse_reply(line)
        except DeviceProtocolError:
            _log.debug("RemoteEx %s: the line above is no RemoteEx message; ignored", self.where)
            return   # not a RemoteEx message; nothing to route it to
        if reply.is_warning:
            self.warnings.append(reply.values[0])
            _log.warning("RemoteEx at %s warns: %s", self.where, reply.values[0])
            return
        if reply.is_notice:
            self.notices.put_nowait(reply)          # bounded: the oldest notice gives way
            return
        with self._cond:
            if self._waiting_for is not None and proto.same_command(reply.name, self._waiting_for):
                self._reply = reply
                self._waiting_for = None
                self._multiline = False
                self._cond.notify_all()
            else:
                _log.debug("RemoteEx %s: a late reply to %s, no command waits for it", self.where, reply.name)
                self.stale_replies.append(reply)   # a late reply to a command given up on
                del self.stale_replies[:-100]

    def _raise_if_broken(self) -> None:
        if self.protocol_error is not None:
            raise DeviceProtocolError(self.protocol_error)

    def exchange(self, name: str, message: bytes, timeout_s: float, multiline: bool = False) -> proto.Reply:
        """Send one command, wait for its reply. ``multiline``: the reply may hold CR LF inside, so a CR
        that arrives last waits a moment for an LF before it ends the message."""
        with self._cond:
            self._raise_if_broken()
            if self.dead is not None:
                raise _LinkLost(f"the command connection was {self.dead}")
            self._waiting_for, self._reply, self._multiline = name, None, multiline
        _log.debug("RemoteEx %s -> %.*r", self.where, LOG_CHARS, message)
        try:
            self.cmd.sendall(message)
        except OSError as err:
            raise _LinkLost(f"sending {message!r} failed: {err}") from err
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._reply is None:
                if self.dead is not None:
                    self._waiting_for = None
                    self._raise_if_broken()
                    raise _LinkLost(f"the command connection was {self.dead} before {name} was answered")
                left = deadline - time.monotonic()
                if left <= 0:
                    self._waiting_for = None
                    raise _LinkLost(f"no reply to {name} within {timeout_s:g} s")
                self._cond.wait(left)
            reply, self._reply = self._reply, None
        return reply

    def drain_data(self) -> None:
        """Throw away bytes left on the data port (from a transfer given up on), at most MAX_DRAIN_BYTES."""
        thrown = 0
        self.data.setblocking(False)
        try:
            while True:
                chunk = self.data.recv(65536)
                if not chunk:
                    break
                thrown += len(chunk)
                _log.debug("RemoteEx %s: %d stale bytes thrown away on the data port", self.where, len(chunk))
                if thrown > MAX_DRAIN_BYTES:
                    raise DeviceProtocolError(f"RemoteEx at {self.where} keeps sending on the data port unasked "
                                              f"(more than {MAX_DRAIN_BYTES >> 20} MiB thrown away)")
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass
        finally:
            self.data.setblocking(True)

    def read_data(self, n: int, timeout_s: float) -> bytes:
        chunks, got = [], 0
        deadline = time.monotonic() + timeout_s
        while got < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise _ImageLost(f"the data port delivered {got} of {n} bytes within {timeout_s:g} s")
            self.data.settimeout(left)
            try:
                chunk = self.data.recv(min(1 << 20, n - got))
            except TimeoutError:
                continue
            except OSError as err:
                raise _ImageLost(f"the data connection failed after {got} of {n} bytes: {err}") from err
            if not chunk:
                raise _ImageLost(f"the data connection closed after {got} of {n} bytes")
            chunks.append(chunk)
            got += len(chunk)
        _log.debug("RemoteEx %s: %d bytes received on the data port", self.where, n)
        return b"".join(chunks)

    def close(self) -> None:
        for s in (self.cmd, self.data):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()
        self._reader.join(timeout=2)


class RemoteExCamera(StreakCamera):
    """A Hamamatsu streak camera behind HPD-TA's RemoteEx server at ``host:port`` (data port ``port + 1``).

    ``serial``: if given, open refuses a streak unit that reports another serial number.
    ``time_range_ids_s``: for a synchroscan unit, which names its time ranges by integer ID (``1`` ... ``5``),
    the time each ID stands for, from the bench's setup (``{1: 0.2e-9, 2: 0.5e-9, ...}``); a unit listing
    IDs is refused at open without it.
    ``acquisition_mode``: ``Acquire`` (16-bit analog, default), ``AI`` (analog integration) or ``PC``
    (photon counting); the latter two deliver 32-bit pixels, clipped to 16 bits (and flagged saturated
    where clipped) because frames and scan files hold uint16 counts.

    Settings are checked against :data:`~nlos_lab.acquisition.limits.REMOTEEX_LIMITS` until the unit is
    open; from then on its time ranges and MCP gain range are the ones the unit reports (``DevParamInfoEx``).
    """

    refusal_codes = {CameraBusyError: proto.EC_CANNOT_EXECUTE}

    def __init__(self, host: str = "127.0.0.1", port: int = proto.DEFAULT_PORT, *, data_port: int | None = None,
                 serial: str | None = None, acquisition_mode: str = "Acquire", reply_timeout_s: float = 5.0,
                 app_start_timeout_s: float = 30.0, connect_timeout_s: float = 5.0, stop_timeout_s: float = 5.0,
                 max_image_retries: int = 2, poll_s: float = 0.2, zero_gain_on_close: bool = True,
                 time_range_ids_s: dict | None = None):
        super().__init__(limits=REMOTEEX_LIMITS)
        if acquisition_mode not in ACQ_MODES:
            raise InvalidParameterError(f"acquisition_mode must be one of {', '.join(ACQ_MODES)}, "
                                        f"got {acquisition_mode!r}")
        for name, value in (("reply_timeout_s", reply_timeout_s), ("app_start_timeout_s", app_start_timeout_s),
                            ("connect_timeout_s", connect_timeout_s), ("stop_timeout_s", stop_timeout_s),
                            ("poll_s", poll_s)):
            if not isinstance(value, int | float) or not 0 < value <= 3600:
                raise InvalidParameterError(f"{name} must be 0 ... 3600 s, got {value!r}")
        if int(max_image_retries) != max_image_retries or max_image_retries < 0:
            raise InvalidParameterError(f"max_image_retries must be an integer >= 0, got {max_image_retries!r}")
        self.host, self.port = str(host), int(port)
        self.data_port = int(data_port) if data_port is not None else self.port + 1
        self.serial = serial
        self.acquisition_mode = acquisition_mode
        self.reply_timeout_s = float(reply_timeout_s)
        self.app_start_timeout_s = float(app_start_timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.max_image_retries = int(max_image_retries)
        self.poll_s = float(poll_s)
        self.zero_gain_on_close = bool(zero_gain_on_close)
        self._range_ids = self._check_range_ids(time_range_ids_s)
        self._notices = _Notices(MAX_NOTICES)
        self.warnings: collections.deque[str] = collections.deque(maxlen=MAX_WARNINGS)   # EC 5 texts, newest last
        self._readout_info: dict[str, str] = {}
        self._ring_seq: int | None = None
        self._link: _Link | None = None
        self._cmd_lock = threading.RLock()
        self._time_ranges: dict[float, str] = {}
        self._time_range_text = "1 ns"
        self._mode = "Operate"
        self._readout = None
        self._frames_seen = 0
        self._t0 = time.monotonic()
        self.images_dropped = 0    # image transfers given up on (cut short) since open, for diagnostics
        self.reconnects = 0        # socket reconnections since open

    @staticmethod
    def _check_range_ids(ids) -> dict[str, float]:
        if ids is None:
            return {}
        out = {}
        for key, value in dict(ids).items():
            if isinstance(key, bool) or not proto.is_range_id(str(key)):
                raise InvalidParameterError(f"time_range_ids_s keys must be the unit's integer IDs, got {key!r}")
            out[str(int(str(key)))] = check_float(f"time_range_ids_s[{key}]", value, 1e-15, 1.0, "s")
        return out

    @classmethod
    def from_address(cls, address: str, **kwargs) -> RemoteExCamera:
        host, port = parse_address(address)
        return cls(host, port, **kwargs)

    @property
    def address(self) -> str:
        return f"{SCHEME}{self.host}:{self.port}"

    @property
    def mode(self) -> str:
        """``"Focus"`` or ``"Operate"``, as last read or set."""
        return self._mode

    @property
    def allowed_time_ranges_s(self) -> tuple[float, ...]:
        """The streak unit's time ranges, s, as ``DevParamInfoEx`` listed them."""
        return tuple(sorted(self._time_ranges))

    @property
    def readout_info(self) -> dict[str, str]:
        """The readout camera's identity from ``CamParamGet(Setup,CameraInfo)``: ``model`` (its first line),
        then its ``Key: value`` lines (``product_number``, ``serial``, ``firmware``, ``version``, ...); empty
        where the unit does not answer that request."""
        return dict(self._readout_info)

    @property
    def synchroscan(self) -> bool:
        """True when the unit names its time ranges by ID (a synchroscan unit)."""
        return bool(self._time_ranges) and all(proto.is_range_id(t) for t in self._time_ranges.values())

    @property
    def gain_range(self) -> tuple[int, int]:
        lim = self.limits["mcp_gain"]
        return int(lim.minimum), int(lim.maximum)

    # ------------------------------------------------------------------------------ link and commands
    def _connect_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self._link = _Link(self.host, self.port, self.data_port, self.connect_timeout_s, self._notices, self.warnings)

    def _relink(self) -> None:
        """Reconnect both sockets (after a lost reply or a broken transfer)."""
        _log.warning("RemoteEx at %s:%d: reconnecting both connections", self.host, self.port)
        self.reconnects += 1
        try:
            self._connect_link()
        except DeviceNotFoundError as err:
            raise DeviceDisconnectedError(f"RemoteEx at {self.host}:{self.port} went away and does not accept a "
                                          f"new connection ({err}); call reconnect() once it is back") from err

    def _exchange(self, name: str, args, timeout_s: float | None, multiline: bool = False) -> proto.Reply:
        if self._link is None:
            raise DeviceStateError(f"RemoteEx at {self.host}:{self.port} is not connected")
        return self._link.exchange(name, proto.format_command(name, *args), timeout_s or self.reply_timeout_s,
                                   multiline)

    def _command(self, name: str, *args, timeout_s: float | None = None, idempotent: bool = True,
                 check: bool = True, multiline: bool = False) -> proto.Reply:
        """Send one command and return its reply (EC 0, or any EC with ``check=False``).

        A lost reply (timeout or connection closed) is never simply resent: both sockets are reconnected
        and ``AsyncCommandStatus()`` asked; an idempotent command is then sent once more, a
        non-idempotent one raises :class:`_LinkLost` (after reconnecting) for its caller to decide.
        """
        with self._cmd_lock:
            try:
                reply = self._exchange(name, args, timeout_s, multiline)
            except _LinkLost as lost:
                _log.warning("RemoteEx at %s:%d: %s lost: %s", self.host, self.port, name, lost)
                self._relink()
                if not idempotent:
                    raise           # the caller asks AsyncCommandStatus() and decides
                self._async_status()
                try:
                    reply = self._exchange(name, args, timeout_s, multiline)
                except _LinkLost as again:
                    raise DeviceTimeoutError(f"RemoteEx at {self.host}:{self.port}: {again} (also after "
                                             f"reconnecting; first: {lost})") from again
        if check and reply.code != proto.EC_OK:
            raise self._refusal(reply, name, args)
        return reply

    def _async_status(self) -> proto.AsyncStatus:
        try:
            return proto.parse_async_status(self._exchange("AsyncCommandStatus", (), None))
        except _LinkLost as err:
            raise DeviceTimeoutError(f"RemoteEx at {self.host}:{self.port} does not answer AsyncCommandStatus() "
                                     f"after reconnecting: {err}") from err

    def _refusal(self, reply: proto.Reply, name: str, args) -> DeviceRefusedError:
        cls = _REFUSALS.get(reply.code, DeviceRefusedError)
        text = proto.format_command(name, *args).decode().strip()
        advice = {
            proto.EC_OUT_OF_RANGE: "; the streak unit's allowed values are listed by DevParamInfoEx",
            proto.EC_NOT_POSSIBLE: "; is the HPD-TA application started and the camera connected?",
            proto.EC_NO_TCP_DATA: "; the data port connection is missing",
        }.get(reply.code, "")
        return cls(f"RemoteEx refused {text}: EC {reply.code} ({reply.code_text}){advice}", code=reply.code)

    def _get(self, family: str, *args) -> str:
        reply = self._command(family, *args)
        if not reply.values:
            raise DeviceProtocolError(f"{family}({','.join(args)}) answered without a value")
        return ",".join(reply.values).strip()

    # ------------------------------------------------------------------------------ hooks: life cycle
    def _do_open(self) -> Identity:
        self._connect_link()
        try:
            return self._start_session()
        except BaseException:
            self._close_link()
            raise

    def _start_session(self) -> Identity:
        reply = self._command("AppInfo", "Version", check=False)
        if reply.code == proto.EC_NOT_POSSIBLE:          # the application is not running yet
            try:
                self._command("AppStart", timeout_s=self.app_start_timeout_s, idempotent=False)
            except _LinkLost as err:
                raise DeviceTimeoutError(f"HPD-TA at {self.host}:{self.port} did not finish AppStart() within "
                                         f"{self.app_start_timeout_s:g} s ({err})") from err
            reply = self._command("AppInfo", "Version", check=False)
        if reply.code != proto.EC_OK:
            raise self._refusal(reply, "AppInfo", ("Version",))
        version = ",".join(reply.values).strip()
        model = self._optional_get("DevParamGet", "TD", "Device") or "streak camera"
        serial = self._optional_get("DevParamGet", "TD", "Serial Number")
        if self.serial is not None and serial != self.serial:
            raise DeviceNotFoundError(f"the streak unit at {self.host}:{self.port} has serial {serial or '(none)'!r}, "
                                      f"not {self.serial!r}")
        self._readout_info = self._read_camera_info()
        self._read_limits()
        self._command("AcqAcqMonitor", "All")
        self._t0 = time.monotonic()
        firmware = f"HPD-TA {version}"
        if self._readout_info:
            firmware += f"; readout {describe_readout(self._readout_info)}"
        return Identity(model=f"Hamamatsu {model} {REMOTEEX_MODEL_MARK}", serial=serial or f"{self.host}:{self.port}",
                        firmware=firmware)

    def _read_camera_info(self) -> dict[str, str]:
        """``CamParamGet(Setup,CameraInfo)`` (CR LF inside the reply); {} where the unit refuses it."""
        reply = self._command("CamParamGet", "Setup", "CameraInfo", check=False, multiline=True)
        if reply.code != proto.EC_OK or not "".join(reply.values).strip():
            return {}
        return proto.parse_camera_info(",".join(reply.values))

    def _optional_get(self, family: str, *args) -> str:
        reply = self._command(family, *args, check=False)
        return ",".join(reply.values).strip() if reply.code == proto.EC_OK else ""

    def _range_seconds(self, entry: str) -> float:
        """A time range as the unit names it (``1 ns``, or a synchroscan ID ``3``) -> seconds."""
        if proto.is_range_id(entry):
            key = str(int(entry))
            if key not in self._range_ids:
                known = ", ".join(sorted(self._range_ids, key=int)) or "none"
                raise DeviceProtocolError(
                    f"the streak unit at {self.host}:{self.port} names time range ID {key} (a synchroscan unit): "
                    f"give time_range_ids_s with the time of each ID from the bench's setup (given: {known})")
            return self._range_ids[key]
        return proto.parse_time(entry)

    def _read_limits(self) -> None:
        info = proto.parse_dev_param_info_ex(self._command("DevParamInfoEx", "TD", "Time Range"))
        if info.kind != proto.PARAM_TYPE_LIST or not info.choices:
            raise DeviceProtocolError(f"DevParamInfoEx(TD,Time Range) lists no time ranges (type {info.kind})")
        self._time_ranges = {self._range_seconds(c): c for c in info.choices}
        gain = proto.parse_dev_param_info_ex(self._command("DevParamInfoEx", "TD", "MCP Gain"))
        if gain.minimum is None or gain.maximum is None:
            raise DeviceProtocolError("DevParamInfoEx(TD,MCP Gain) gives no numeric range")
        ranges = sorted(self._time_ranges)
        self._set_limits(REMOTEEX_LIMITS.narrowed(
            time_range_s={"choices": tuple(ranges), "labels": tuple(self._time_ranges[t] for t in ranges),
                          "source": "the unit's DevParamInfoEx(TD,Time Range)"},
            mcp_gain={"minimum": int(gain.minimum), "maximum": int(gain.maximum),
                      "source": "the unit's DevParamInfoEx(TD,MCP Gain)"}))

    def _close_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None

    def _do_close(self) -> None:
        try:
            if self.zero_gain_on_close and self._link is not None and self._link.dead is None:
                with contextlib.suppress(DeviceError, _LinkLost):
                    self._command("DevParamSet", "TD", "MCP Gain", "0", idempotent=False)
        finally:
            self._close_link()

    def _do_reconnect(self, timeout_s: float) -> Identity:
        _log.warning("RemoteEx at %s:%d: reconnecting (up to %g s)", self.host, self.port, timeout_s)
        self._close_link()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._connect_link()
                self.reconnects += 1
                identity = self._start_session()
                self._mode = self._get("DevParamGet", "TD", "Mode")   # a restarted HPD-TA may be in Focus
                return identity
            except (DeviceNotFoundError, DeviceDisconnectedError, DeviceTimeoutError) as err:
                self._close_link()
                if time.monotonic() >= deadline:
                    raise DeviceNotFoundError(f"RemoteEx at {self.host}:{self.port} did not come back within "
                                              f"{timeout_s:g} s: {err}") from err
                time.sleep(0.05)

    # ------------------------------------------------------------------------------ hooks: settings
    def _do_sensor_shape(self) -> tuple[int, int]:
        bh, bv = proto.parse_binning(self._get("CamParamGet", "Setup", "Binning"))
        width = int(self._get("CamParamGet", "Setup", "HWidth"))
        height = int(self._get("CamParamGet", "Setup", "VWidth"))
        self._readout = (bh, bv, width, height)
        return width // bh, height // bv

    def _do_read_settings(self) -> CameraSettings:
        tab = self.acquisition_mode
        self._time_range_text = self._get("DevParamGet", "TD", "Time Range")
        self._mode = self._get("DevParamGet", "TD", "Mode")
        trigger = self._get("DevParamGet", "Del", "Trig. Mode")
        shutter = self._get("DevParamGet", "TD", "Shutter")
        try:
            return CameraSettings(
                time_range_s=self._snap_range(self._range_seconds(self._time_range_text)),
                mcp_gain=int(self._get("DevParamGet", "TD", "MCP Gain")),
                exposure_s=proto.parse_time(self._get("CamParamGet", tab, "Exposure")),
                trigger_mode=TriggerMode.EXTERNAL if trigger.lower().startswith("ext") else TriggerMode.INTERNAL,
                frames_summed=int(self._get("CamParamGet", tab, "NrExposures")),
                trigger_delay_s=proto.parse_time(self._get("DevParamGet", "Del", "Delay A")),
                shutter_open=shutter.lower() == "open")
        except ValueError as err:
            raise DeviceProtocolError(f"RemoteEx reported a setting this driver cannot read: {err}") from err

    def _snap_range(self, t: float) -> float:
        for allowed in self._time_ranges:
            if abs(allowed - t) <= 1e-9 * allowed:
                return allowed
        return t

    def configure(self, **changes) -> CameraSettings:
        """As :meth:`StreakCamera.configure`, which checks every value against :attr:`limits` (from open on,
        the time ranges and MCP gain range the streak unit listed); a time range the unit does not list is
        refused naming the unit's own list, as HPD-TA spells it."""
        if "time_range_s" in changes:
            allowed = self.limits["time_range_s"]
            t = check_float("time_range_s", changes["time_range_s"], 0.0, 1.0, "s")
            if allowed.choice_for(t) is None:
                listed = ", ".join(allowed.labels) if allowed.labels else allowed.choices_text()
                raise InvalidParameterError(f"time_range_s = {t:g} s is not one of the streak unit's time ranges "
                                            f"({listed})")
        return super().configure(**changes)

    def _do_configure(self, changes: dict) -> None:
        tab = self.acquisition_mode
        order = ("time_range_s", "trigger_delay_s", "trigger_mode", "exposure_s", "frames_summed", "shutter_open",
                 "mcp_gain")
        for name in order:
            if name not in changes:
                continue
            value = changes[name]
            if name == "time_range_s":
                text = self._time_ranges.get(self._snap_range(value))
                if text is None:
                    raise InvalidParameterError(f"time_range_s = {value:g} s is not one of the streak unit's "
                                                "time ranges")
                self._command("DevParamSet", "TD", "Time Range", text)
                self._time_range_text = text
            elif name == "trigger_delay_s":
                self._command("DevParamSet", "Del", "Delay A", proto.format_time(value))
            elif name == "trigger_mode":
                self._command("DevParamSet", "Del", "Trig. Mode", _TRIGGER[TriggerMode(value)])
            elif name == "exposure_s":
                self._command("CamParamSet", tab, "Exposure", proto.format_time(value))
            elif name == "frames_summed":
                self._command("CamParamSet", tab, "NrExposures", proto.format_number(value))
            elif name == "shutter_open":
                self._command("DevParamSet", "TD", "Shutter", "Open" if value else "Closed")
            elif name == "mcp_gain":
                self._command("DevParamSet", "TD", "MCP Gain", proto.format_number(value))

    def set_mode(self, mode: str) -> None:
        """Switch the streak unit to ``"focus"`` (no sweep, for aligning) or ``"operate"`` (sweeping).

        Before Focus the MCP gain is set to 0 first (RemoteEx lowers it itself only on the Operate -> Focus
        transition, not when Focus is asked again); the gain stays 0 in the settings kept here.
        """
        wanted = {"focus": "Focus", "operate": "Operate"}.get(str(mode).lower())
        if wanted is None:
            raise InvalidParameterError(f"mode must be 'focus' or 'operate', got {mode!r}")
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise CameraBusyError("cannot change the streak mode during an acquisition; abort() first", code=7)
            if wanted == "Focus":
                self._call(self._command, "DevParamSet", "TD", "MCP Gain", "0")
                self._settings = replace(self._settings, mcp_gain=0)
            self._call(self._command, "DevParamSet", "TD", "Mode", wanted)
            self._mode = wanted

    def set_readout(self, *, binning: int = 1, h_offset: int = 0, h_width: int | None = None, v_offset: int = 0,
                    v_width: int | None = None) -> tuple[int, int]:
        """The readout camera's subarray (offsets and widths in sensor pixels; None: to the sensor's edge
        as now) and binning (same both ways). Returns the new (pixels P, time rows T)."""
        for name, value in (("binning", binning), ("h_offset", h_offset), ("v_offset", v_offset),
                            ("h_width", h_width), ("v_width", v_width)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                raise InvalidParameterError(f"{name} must be a non-negative integer, got {value!r}")
        if binning not in (1, 2, 4):
            raise InvalidParameterError(f"binning must be 1, 2 or 4, got {binning!r}")
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise CameraBusyError("cannot change the readout during an acquisition; abort() first", code=7)
            assert self._readout is not None
            _, _, width, height = self._readout
            # offset 0 first, so that no intermediate subarray runs past the sensor's edge
            for axis, offset, size in (("H", h_offset, h_width if h_width is not None else width),
                                       ("V", v_offset, v_width if v_width is not None else height)):
                self._call(self._command, "CamParamSet", "Setup", f"{axis}Offs", "0")
                self._call(self._command, "CamParamSet", "Setup", f"{axis}Width", str(size))
                if offset:
                    self._call(self._command, "CamParamSet", "Setup", f"{axis}Offs", str(offset))
            self._call(self._command, "CamParamSet", "Setup", "Binning", proto.format_binning(binning, binning))
            self._shape = self._call(self._do_sensor_shape)
            self._axis_cache = None
            return self._shape

    def save_image(self, path_on_camera_pc: str, *, overwrite: bool = True) -> None:
        """Have HPD-TA save its current image as an ITEX ``.img`` file (``ImgSave(current,IMG,path,overwrite)``);
        the path is on the camera PC. ``nlos-lab convert`` imports a set of such files."""
        path = str(path_on_camera_pc)
        if not path or any(ch in path for ch in ",()\r\n"):
            raise InvalidParameterError(f"ImgSave path must be non-empty without , ( ) or line breaks, got {path!r}")
        with self._lock:
            self._require_usable()
            self._call(self._command, "ImgSave", "current", "IMG", path, "1" if overwrite else "0")

    # ------------------------------------------------------------------------------ hooks: data
    def _do_time_axis(self) -> np.ndarray:
        unit = proto.scaling_unit_s(self._time_range_text)
        for attempt in range(2):
            with self._cmd_lock:
                assert self._link is not None
                self._link.drain_data()
                reply = self._command("ImgDataGet", "current", "ScalingTable", "Vertical")
                n = proto.parse_scaling_count(reply, expected=self.n_bins)
                try:
                    raw = self._link.read_data(4 * n, self.reply_timeout_s)
                except _ImageLost as err:
                    if attempt == 1:
                        raise DeviceProtocolError(f"the vertical scaling table did not arrive whole: {err}") from err
                    self._relink()
                    continue
            return proto.decode_scaling_table(raw, n, unit)
        raise AssertionError("unreachable")

    def _do_status(self) -> CameraStatus:
        busy = proto.parse_acq_status(self._command("AcqStatus")).busy
        return CameraStatus(state="exposing" if busy else "idle", last_error=0, last_error_text="none",
                            frames_remaining=0, temperature_c=float("nan"))

    def _do_abort(self) -> None:
        self._command("AcqStop", str(int(self.stop_timeout_s * 1000)))
        self._command("DevParamSet", "TD", "MCP Gain", "0")
        self._settings = replace(self._settings, mcp_gain=0)

    def _do_acquire(self, n_frames: int, settings: CameraSettings) -> list[Frame]:
        frames: list[Frame] = []
        failures: list[str] = []
        try:
            if self._mode != "Operate":
                self._command("DevParamSet", "TD", "Mode", "Operate")
                self._mode = "Operate"
            while len(frames) < n_frames:
                self._check_abort(frames)
                try:
                    frames.append(self._acquire_one(settings, frames))
                except _ImageLost as err:
                    self.images_dropped += 1
                    failures.append(str(err))
                    if len(failures) > self.max_image_retries:
                        raise FrameTransferError(
                            f"RemoteEx image transfer failed {len(failures)} times (last: {err}); "
                            f"{len(frames)} good frames are attached", frames) from None
                    self._relink()      # a fresh data port, then the frame is acquired again
        except AcquisitionAbortedError:
            # abort() may have reached the camera before our AcqStart did: make sure it has stopped
            with contextlib.suppress(DeviceError):
                self._command("AcqStop", str(int(self.stop_timeout_s * 1000)))
            raise
        except DeviceError as err:
            if not hasattr(err, "frames"):
                err.frames = list(frames)
            raise
        return frames

    def _check_abort(self, frames) -> None:
        if self._abort_requested:
            raise AcquisitionAbortedError(f"acquisition aborted after {len(frames)} frames", frames)

    def _drain_notices(self) -> None:
        while True:
            try:
                self._notices.get_nowait()
            except queue.Empty:
                return

    def _is_end(self, notice: proto.Reply) -> bool:
        """``4,Acqmonitor,EndAcq`` is the end of the acquisition; ``4,Livemonitor,RingBuffer,Seq`` names the
        ring-buffer image it left (kept in ``_ring_seq``); other notices are dropped."""
        v = notice.values
        if notice.name.lower() == "livemonitor" and len(v) >= 2 and v[0].strip().lower() == "ringbuffer":
            with contextlib.suppress(ValueError):
                self._ring_seq = int(v[1])
            return False
        return notice.name.lower() == "acqmonitor" and len(v) >= 1 and v[0].strip().lower() == "endacq"

    def _end_notice(self) -> proto.Reply | None:
        """The next end-of-acquisition notice already queued, if any."""
        while True:
            try:
                notice = self._notices.get_nowait()
            except queue.Empty:
                return None
            if self._is_end(notice):
                return notice

    def _start_acquisition(self) -> proto.Reply | None:
        """``AcqStart`` once; EC 7 handled; a lost reply resolved without starting twice.
        Returns the EndAcq notice if it is already known to have arrived."""
        mode = self.acquisition_mode
        try:
            reply = self._command("AcqStart", mode, idempotent=False, check=False)
        except _LinkLost:
            # reconnected, AsyncCommandStatus asked: did our acquisition start?
            st = self._async_status()
            notice = self._end_notice()
            if notice is not None:
                return notice               # it ran to its end already
            if not st.idle:
                return None                 # it is running: wait for it, do not start again
            reply = self._command("AcqStart", mode, idempotent=False, check=False)   # it never started
        if reply.code == proto.EC_CANNOT_EXECUTE:
            self._stop_running()
            reply = self._command("AcqStart", mode, idempotent=False, check=False)
            if reply.code == proto.EC_CANNOT_EXECUTE:
                raise CameraBusyError(f"RemoteEx still refuses AcqStart({mode}) with EC 7 after AcqStop; "
                                      "something on the camera PC keeps an acquisition running", code=7)
        if reply.code != proto.EC_OK:
            raise self._refusal(reply, "AcqStart", (mode,))
        return None

    def _stop_running(self) -> None:
        """AcqStop, then poll AsyncCommandStatus() until idle (give up after ``stop_timeout_s``)."""
        self._command("AcqStop", str(int(self.stop_timeout_s * 1000)))
        deadline = time.monotonic() + self.stop_timeout_s
        while True:
            with self._cmd_lock:
                st = self._async_status()
            if st.idle:
                return
            if time.monotonic() >= deadline:
                raise CameraBusyError(f"RemoteEx is still busy with {st.command or 'an acquisition'} "
                                      f"{self.stop_timeout_s:g} s after AcqStop", code=7)
            time.sleep(min(self.poll_s, 0.05))

    def _acquire_one(self, settings: CameraSettings, frames: list[Frame]) -> Frame:
        self._drain_notices()
        self._ring_seq = None
        notice = self._start_acquisition()
        frame_s = settings.exposure_s * settings.frames_summed + READOUT_S
        deadline = time.monotonic() + frame_s + self.reply_timeout_s
        while notice is None:
            self._check_abort(frames)
            try:
                got = self._notices.get(timeout=min(self.poll_s, max(0.001, deadline - time.monotonic())))
            except queue.Empty:
                got = None
            if got is not None:
                if self._is_end(got):
                    notice = got
                continue
            self._check_abort(frames)
            with self._cmd_lock:
                st = self._async_status()
            if st.idle:
                notice = self._end_notice()
                if notice is None:
                    notice = proto.Reply(proto.EC_NOTICE, "AcqMonitor", ("EndAcq",))
                break
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"RemoteEx acquisition did not end within {frame_s:.3f} s (exposure x "
                                         f"exposures + readout) plus {self.reply_timeout_s:g} s")
        self._check_abort(frames)
        self._end_notice()                  # a ring-buffer notice right behind EndAcq
        wire, header = self._read_image()
        index, timestamp_s = self._frame_index_and_time(header)
        top = np.iinfo(np.uint16).max
        saturated = bool(np.any(wire >= top))
        image = np.minimum(wire, top).astype(np.uint16).T.copy()      # rows of time -> (P, T)
        if image.shape != (self.n_pixels, self.n_bins):
            raise DeviceProtocolError(f"RemoteEx image is {image.shape[0]} x {image.shape[1]} (pixels x rows), "
                                      f"the readout is {self.n_pixels} x {self.n_bins}")
        image.setflags(write=False)
        return Frame(image=image, index=index, timestamp_s=timestamp_s, exposure_s=settings.exposure_s,
                     saturated=saturated, missed_trigger=False, frames_summed=settings.frames_summed)

    def _frame_index_and_time(self, header: proto.ImageHeader) -> tuple[int, float]:
        """The image's sequence number and time stamp from the ring buffer, where the image came from it;
        otherwise a count of the acquisitions since open and the host's clock since open."""
        if header.seq is not None and header.timestamp_ms is not None:
            index, stamp = header.seq, header.timestamp_ms * 1e-3
        else:
            index, stamp = self._frames_seen, time.monotonic() - self._t0
        self._frames_seen = index + 1
        return index, stamp

    def _read_image(self) -> tuple[np.ndarray, proto.ImageHeader]:
        """The acquired image: from the ring buffer by the sequence number its notice named (with the
        camera's own time stamp), else the current image (``ImgDataGet(current,Data)``). The size announced
        is checked against the readout before a byte of pixels is read."""
        shape = (self.n_pixels, self.n_bins)
        with self._cmd_lock:
            assert self._link is not None
            self._link.drain_data()
            header = None
            if self._ring_seq is not None:
                reply = self._command("ImgRingBufferGet", "Data", str(self._ring_seq), check=False)
                if reply.code == proto.EC_OK:
                    header = proto.parse_ring_buffer_header(reply, expected=shape)
            if header is None:
                header = proto.parse_image_header(self._command("ImgDataGet", "current", "Data"), expected=shape)
            raw = self._link.read_data(header.n_bytes, self.reply_timeout_s)
        return proto.decode_image(raw, header), header
