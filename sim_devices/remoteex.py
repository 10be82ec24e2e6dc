"""Simulated Hamamatsu streak system behind HPD-TA's RemoteEx server: ``shared/devices/hamamatsu-remoteex.md``.

A TCP server on 127.0.0.1 with the manual's two sockets: the command port (greeting ``RemoteEx Ready``)
and the data port, the next port number (greeting ``RemoteEx Data Ready``). Commands ``Name(args)\\r``
are answered ``EC,Name[,values]\\r`` in the layouts of the manual's "Reply layouts (as real systems send
them)", awkward parts included: every reply goes out in two TCP segments, ``CamParamGet(Setup,CameraInfo)``
holds CR LF inside (split right between a CR and its LF), opening the shutter sends an EC 5 warning (free
text) before the reply. When an acquisition ends, ``AcqAcqMonitor(All)`` gives ``4,Livemonitor,RingBuffer,
<seq>`` then ``4,Acqmonitor,EndAcq`` (``EndAcq``: the latter only). Pixels and the vertical scaling table
travel on the data port as raw little-endian values; ``ImgRingBufferGet(Data,<seq>)`` serves the last
images with their sequence numbers and time stamps (ms, on the simulator's clock). One client per port: a
new connection takes the port over from the previous one.

A synchroscan unit (``synchroscan_ranges_s={1: 0.2e-9, ...}``) names its time ranges by those IDs and
gives its scaling table in ps.

The streak unit (``TD``), delay box (``Del``) and readout camera (``CamParam`` tabs) keep the values a
scan uses. ``DevParamInfoEx`` reports the allowed time ranges and the MCP gain range; ``DevParamSet``
refuses anything else with EC 10. The MCP gain drops to 0 on the Operate -> Focus transition only.
The sweep is non-linear: row u in (0, 1) is at ``range * (u + a sin(pi u))``, a = 2.5 %
(:func:`scaling_table_s`), a shape of its own, not the SC-1's.

Image content comes from ``image_source(ctx) -> (P, T)`` float counts, the same
:class:`nlos_lab.sim_devices.sc1.FrameContext` the SC-1 simulator uses, so the rig (:mod:`nlos_lab.sim_devices.rig`)
renders the hidden scene lit where the simulated galvo points; :meth:`SimRemoteEx.from_rig` wires it.
The full sensor frame is rendered, then cut to the readout's subarray and binned (``Binning``,
``HOffs``/``HWidth``, ``VOffs``/``VWidth`` in sensor pixels), and rounded to 16-bit (``Acquire``) or
32-bit (``AI``/``PC``) counts.

Instant by default (time runs on a virtual clock: each acquisition lasts exposure x exposures + 40 ms
readout); ``realistic_timing=True`` makes acquisitions take that long in real time. Fault knobs are in
:class:`RemoteExFaults`. The byte formats here are written from the manual, independently of the
driver's code, so a formatting mistake on either side shows up in the tests.
"""

from __future__ import annotations

import contextlib
import re
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from nlos_lab.sim_devices.sc1 import FrameContext, ramp_pattern

from nlos_lab.acquisition.limits import REMOTEEX_LIMITS
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS

READOUT_S = 0.040
SWEEP_NONLINEARITY = 0.025
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "ps": 1e-12}
MAX_COMMAND_BYTES = 4096            # a command longer than this without its CR ends the connection
RING_IMAGES = 8                     # images kept for ImgRingBufferGet
SHUTTER_WARNING = "Shutter opened, protect the photocathode from bright light"
LOCATIONS = {"td": "TD", "streak": "TD", "streakcamera": "TD", "del": "Del", "delay": "Del", "delaybox": "Del",
             "del1": "Del"}
_COMMAND_RE = re.compile(r"^([A-Za-z][A-Za-z0-9]*)\((.*)\)$")
ACQ_MODES = ("Live", "SingleLive", "Acquire", "AI", "PC")


def parse_time_s(text: str) -> float | None:
    m = re.match(r"^\s*(\d+(?:\.\d*)?)\s*(s|ms|us|µs|ns|ps)\s*$", text)
    return None if m is None else float(m.group(1)) * _UNITS[m.group(2)]


def write_time(seconds: float) -> str:
    """The manual's time format: ``<integer> <unit>`` in the largest unit that keeps it an integer."""
    if seconds == 0:
        return "0 ns"
    for unit in ("s", "ms", "us", "ns", "ps"):
        n = seconds / _UNITS[unit]
        if n >= 1 and abs(n - round(n)) <= 1e-6 * n:
            return f"{int(round(n))} {unit}"
    return f"{int(round(seconds / 1e-15))} fs"


TIME_RANGES = tuple(write_time(t) for t in REMOTEEX_LIMITS["time_range_s"].choices)
"""What the simulated unit lists in ``DevParamInfoEx(TD,Time Range)`` unless told otherwise."""


def scaling_table_s(time_range_s: float, rows: int, nonlinearity: float = SWEEP_NONLINEARITY) -> np.ndarray:
    """Calibrated centre time of each sensor row, (rows,) s since the sweep start."""
    u = (np.arange(rows) + 0.5) / rows
    return time_range_s * (u + nonlinearity * np.sin(np.pi * u))


@dataclass
class RemoteExFaults:
    """Fault knobs; counters count down as they are used."""

    drop_reply_to: str | None = None   # the next command of this name runs, but its reply is never sent
    app_start_delay_s: float = 0.0     # AppStart takes this long before it answers
    busy_on_start: int = 0             # the next k AcqStart find a Live acquisition running (EC 7)
    close_mid_image: int = 0           # the next k image transfers stop halfway and both connections close
    short_transfer: int = 0            # the next k image transfers lose their last bytes (connection stays)
    chunk_bytes: int = 65536           # the data port sends images in pieces of this size
    split_replies: bool = True         # every reply in two TCP segments (CR LF replies split between CR and LF)


class SimRemoteEx:
    """HPD-TA with a streak camera, served over RemoteEx; ``start()`` binds the two ports."""

    def __init__(self, *, width: int = DEFAULT_PIXELS, height: int = DEFAULT_BINS, serial: str = "C5680-SIM01",
                 model: str = "C5680",
                 version: str = "9.5.0 pf3 (sim)", image_source: Callable[[FrameContext], np.ndarray] | None = None,
                 realistic_timing: bool = False, app_running: bool = True, time_ranges=TIME_RANGES,
                 gain_max: int = int(REMOTEEX_LIMITS["mcp_gain"].maximum), host: str = "127.0.0.1", port: int = 0,
                 synchroscan_ranges_s: dict | None = None, readout: tuple[str, ...] = (
                     "OrcaFlash 4.0 V3", "Product number: C13440-20C", "Serial number: SIM-301730",
                     "Firmware: 4.20.B (sim)", "Version: 4.20.B03-A19-B02-4.02 (sim)")):
        self.width, self.height = int(width), int(height)
        self.readout = tuple(readout)
        self.synchroscan_ranges_s = ({str(int(k)): float(v) for k, v in synchroscan_ranges_s.items()}
                                     if synchroscan_ranges_s else None)
        if self.synchroscan_ranges_s:
            time_ranges = sorted(self.synchroscan_ranges_s, key=int)
        self.serial, self.model, self.version = serial, model, version
        self.image_source = image_source or ramp_pattern
        self.realistic_timing = realistic_timing
        self.app_running = app_running
        self.time_ranges = list(time_ranges)
        self.gain_max = int(gain_max)
        self.faults = RemoteExFaults()
        self.requests: list[str] = []       # every command line received, in order (for tests)
        self.acq_starts = 0                 # acquisitions actually started (EC 0 on AcqStart)
        self.images_sent = 0                # complete image transfers on the data port
        self.gain_log: list[tuple[str, int]] = []   # (event, gain) whenever the mode or the gain changed
        self._host, self._want_port = host, int(port)
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._listeners: list[socket.socket] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.port = self.data_port = 0
        self._power_up()

    # ------------------------------------------------------------------------------------- state
    def _power_up(self) -> None:
        first_range = "1 ns"
        if self.synchroscan_ranges_s:
            first_range = min(self.synchroscan_ranges_s, key=lambda k: abs(self.synchroscan_ranges_s[k] - 1e-9))
        self.td = {"Time Range": first_range, "MCP Gain": "0", "Mode": "Focus", "Shutter": "Closed",
                   "Trig. Mode": "Cont", "Trig. level": "0.5", "Trig. status": "Ready",
                   "Device": self.model, "Serial Number": self.serial}
        self.dly = {"Delay A": "0 ns", "Trig. Mode": "Internal", "Repetition Rate": "80 MHz"}
        self.setup = {"TimingMode": "Internal timing", "TriggerMode": "Edge trigger", "TriggerSource": "BNC",
                      "TriggerPolarity": "neg.", "ScanMode": "Normal", "Binning": "1 x 1",
                      "HWidth": str(self.width), "VWidth": str(self.height), "HOffs": "0", "VOffs": "0"}
        self.tabs = {mode: {"Exposure": "10 ms", "NrTrigger": "1", "NrExposures": "1"} for mode in ACQ_MODES}
        self.monitor = "Off"
        self._running: str | None = None     # acquisition mode running, or None
        self._run_token = 0
        self._seq = -1
        self._virtual_ns = 0
        self._image: np.ndarray | None = None    # current image, wire layout (rows of time, pixels)
        self._image_bpp = 2
        self._ring: list[tuple[int, float, np.ndarray]] = []     # (seq, time stamp ms, image)

    def range_s(self, text: str) -> float | None:
        """A time range as this unit names it (``1 ns``, or a synchroscan ID) -> seconds."""
        if self.synchroscan_ranges_s:
            return self.synchroscan_ranges_s.get(text.strip())
        return parse_time_s(text)

    def parameters(self) -> dict:
        """The current settings by the SC-1's names (floats), as the rig reads them."""
        with self._lock:
            tab = self.tabs["Acquire"]
            return {
                "time_range_s": self.range_s(self.td["Time Range"]),
                "mcp_gain": float(self.td["MCP Gain"]),
                "exposure_s": parse_time_s(tab["Exposure"]),
                "trigger_mode": 1.0 if self.dly["Trig. Mode"] == "External" else 0.0,
                "frames_summed": float(tab["NrExposures"]),
                "trigger_delay_s": parse_time_s(self.dly["Delay A"]),
                "shutter_open": 1.0 if self.td["Shutter"] == "Open" else 0.0,
            }

    @property
    def running(self) -> str | None:
        return self._running

    @property
    def address(self) -> str:
        return f"remoteex://{self._host}:{self.port}"

    @classmethod
    def from_rig(cls, rig, **kwargs) -> SimRemoteEx:
        """A RemoteEx system whose images are the rig's (the scene lit where the rig's galvo points)."""
        return cls(width=rig.setup.n_pixels, height=rig.setup.n_bins, image_source=rig.render_frame, **kwargs)

    # ------------------------------------------------------------------------------------- serving
    def start(self) -> SimRemoteEx:
        """Bind the command port (``port``, 0: a free one) and the data port next to it."""
        for _attempt in range(50):
            cmd = socket.create_server((self._host, self._want_port))
            port = cmd.getsockname()[1]
            try:
                data = socket.create_server((self._host, port + 1))
            except OSError:
                cmd.close()
                if self._want_port:
                    raise
                continue
            break
        else:
            raise OSError("no two neighbouring free TCP ports for the RemoteEx simulator")
        self._listeners = [cmd, data]
        self.port, self.data_port = port, port + 1
        thread = threading.Thread(target=self._accept_loop, name=f"remoteex-sim {port}", daemon=True)
        thread.start()
        self._threads.append(thread)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            self._run_token += 1
        for s in [self._cmd, self._data, *self._listeners]:
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        for t in self._threads:
            t.join(timeout=5)
        self._threads.clear()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def drop_connections(self) -> None:
        """Close both client connections (the network or the camera PC went away for a moment)."""
        with self._send_lock:
            for s in (self._cmd, self._data):
                if s is not None:
                    with contextlib.suppress(OSError):
                        s.shutdown(socket.SHUT_RDWR)
                    s.close()
            self._cmd = self._data = None

    def _accept_loop(self) -> None:
        cmd_l, data_l = self._listeners
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([cmd_l, data_l], [], [], 0.05)
            except (OSError, ValueError):
                return
            for lst in readable:
                try:
                    conn, _ = lst.accept()
                except OSError:
                    continue
                is_cmd = lst is cmd_l
                try:
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    conn.sendall(b"RemoteEx Ready\r" if is_cmd else b"RemoteEx Data Ready\r")
                except OSError:      # the host went away at once
                    conn.close()
                    continue
                with self._send_lock:
                    if is_cmd:
                        old, self._cmd = self._cmd, conn
                    else:
                        old, self._data = self._data, conn
                if old is not None:
                    with contextlib.suppress(OSError):
                        old.close()
                if is_cmd:
                    t = threading.Thread(target=self._serve_commands, args=(conn,), daemon=True)
                    t.start()
                    self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _serve_commands(self, conn: socket.socket) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([conn], [], [], 0.05)
                if not readable:
                    continue
                chunk = conn.recv(4096)
            except (OSError, ValueError):
                return
            if not chunk:
                return
            buf += chunk
            while b"\r" in buf:
                end = buf.index(b"\r")
                line = bytes(buf[:end]).decode("latin-1").strip("\n")
                del buf[:end + 1]
                self._handle(conn, line)
            if len(buf) > MAX_COMMAND_BYTES:       # not a RemoteEx client: hang up
                with contextlib.suppress(OSError):
                    conn.close()
                return

    def _send_cmd(self, conn: socket.socket | None, text: str) -> None:
        """One message, CR-terminated (Latin-1, so a ``µs`` range goes out as a Windows PC sends it). With
        ``faults.split_replies`` in two TCP segments: right after the first CR of a CR LF inside, else in
        the middle."""
        payload = text.encode("latin-1") + b"\r"
        cut = payload.find(b"\r\n") + 1 or len(payload) // 2
        parts = [payload[:cut], payload[cut:]] if self.faults.split_replies and len(payload) > 1 else [payload]
        with self._send_lock:
            target = conn if conn is not None else self._cmd
            if target is None:
                return
            with contextlib.suppress(OSError):
                for i, part in enumerate(parts):
                    if i and b"\r\n" in payload:
                        time.sleep(0.002)      # a separate segment, right between CR and LF
                    target.sendall(part)

    def _send_data(self, payload: bytes, image: bool = False) -> bool:
        """Send bytes on the data port with the fault knobs; False if the transfer did not complete.
        ``image``: count it in ``images_sent`` when it is sent whole."""
        with self._send_lock:
            conn = self._data
        if conn is None:
            return False
        cut = None
        close = False
        if image and self.faults.close_mid_image > 0:
            self.faults.close_mid_image -= 1
            cut, close = len(payload) // 2, True
        elif image and self.faults.short_transfer > 0:
            self.faults.short_transfer -= 1
            cut = len(payload) - max(1, len(payload) // 10)
        data = payload if cut is None else payload[:cut]
        if image and cut is None:
            self.images_sent += 1
        step = max(1, int(self.faults.chunk_bytes))
        try:
            for i in range(0, len(data), step):
                conn.sendall(data[i:i + step])
        except OSError:
            return False
        if close:
            self.drop_connections()
        return cut is None

    # ------------------------------------------------------------------------------------- commands
    def _handle(self, conn: socket.socket, line: str) -> None:
        with self._lock:
            self.requests.append(line)
            m = _COMMAND_RE.match(line.strip())
            if not m:
                name = line.split("(", 1)[0].strip() or line
                reply, after = f"1,{name}", None
            else:
                name = m.group(1)
                args = [a.strip() for a in m.group(2).split(",")] if m.group(2).strip() else []
                reply, after, *before = self._dispatch(name, args)
                for text in before:
                    self._send_cmd(conn, text)
            drop = self.faults.drop_reply_to is not None and self.faults.drop_reply_to.lower() == name.lower()
            if drop:
                self.faults.drop_reply_to = None
        if not drop and reply is not None:
            self._send_cmd(conn, reply)
        if after is not None:
            after()

    def _dispatch(self, name: str, args: list[str]):
        handler = getattr(self, f"_cmd_{name.lower()}", None)
        if handler is None:
            return f"2,{name}", None
        if not self.app_running and name.lower() not in ("appstart", "appinfo", "asynccommandstatus"):
            return f"3,{name}", None
        return handler(name, args)

    def _cmd_appinfo(self, name, args):
        if not self.app_running:
            return f"3,{name}", None
        if args[:1] == ["Version"]:
            return f"0,{name},{self.version}", None
        return (f"6,{name}", None) if not args else (f"2,{name}", None)

    def _cmd_appstart(self, name, args):
        if self.faults.app_start_delay_s > 0:
            time.sleep(self.faults.app_start_delay_s)
        self.app_running = True
        return f"0,{name}", None

    def _cmd_append(self, name, args):
        self.app_running = False
        self._running = None
        return f"0,{name}", None

    def _cmd_stop(self, name, args):
        self._running = None
        self._run_token += 1
        return f"0,{name}", None

    def _cmd_asynccommandstatus(self, name, args):
        active = 1 if self._running else 0
        return (f"0,{name},0,0,1,AcqStart" if active else f"0,{name},0,0,0"), None

    def _cmd_acqacqmonitor(self, name, args):
        if len(args) != 1:
            return f"6,{name}", None
        if args[0] not in ("Off", "EndAcq", "All"):
            return f"2,{name}", None
        self.monitor = args[0]
        return f"0,{name}", None

    def _cmd_acqstatus(self, name, args):
        return f"0,{name},{'busy' if self._running else 'idle'},{self._running or 'Acquire'}", None

    def _cmd_acqstop(self, name, args):
        if len(args) > 1:
            return f"1,{name}", None
        self._running = None
        self._run_token += 1
        return f"0,{name}", None

    def _cmd_acqstart(self, name, args):
        if len(args) != 1:
            return f"6,{name}" if not args else f"1,{name}", None
        mode = args[0]
        if mode not in ACQ_MODES:
            return f"2,{name}", None
        if self.faults.busy_on_start > 0:
            self.faults.busy_on_start -= 1
            self._running = "Live"       # someone left Live running on the camera PC
        if self._running:
            return f"7,{name}", None
        self.acq_starts += 1
        self._running = mode
        self._run_token += 1
        token = self._run_token
        if mode in ("Live", "SingleLive"):
            return f"0,{name}", None
        tab = self.tabs[mode]
        period_s = parse_time_s(tab["Exposure"]) * int(tab["NrExposures"]) + READOUT_S
        if self.realistic_timing:
            timer = threading.Timer(period_s, self._finish, args=(token, mode, period_s))
            timer.daemon = True
            timer.start()
            return f"0,{name}", None
        return f"0,{name}", lambda: self._finish(token, mode, period_s)

    def _finish(self, token: int, mode: str, period_s: float) -> None:
        with self._lock:
            if token != self._run_token or self._running != mode:
                return          # stopped (AcqStop, Stop) before it ended
            tab = self.tabs[mode]
            exposure_s = parse_time_s(tab["Exposure"])
            n_exp = int(tab["NrExposures"])
            self._seq += 1
            end_ns = self._virtual_ns + int(round((exposure_s * n_exp) * 1e9))
            self._virtual_ns += int(round(period_s * 1e9))
            settings = self.parameters()
            settings["exposure_s"], settings["frames_summed"] = exposure_s, float(n_exp)
            if self.td["Mode"] != "Operate":
                settings["trigger_mode"] = 0.0      # no sweep in Focus: the light is not time-resolved
            ctx = FrameContext(settings=settings, frame_index=self._seq, acquisition_frame=0, width=self.width,
                               height=self.height,
                               time_axis_s=scaling_table_s(settings["time_range_s"], self.height))
            counts = np.asarray(self.image_source(ctx), dtype=np.float64)
            if counts.shape != (self.width, self.height):
                raise RuntimeError(f"image source returned {counts.shape}, expected ({self.width}, {self.height})")
            self._image_bpp = 4 if mode in ("AI", "PC") else 2
            top = 65535 if self._image_bpp == 2 else 2**32 - 1
            wire = np.clip(np.rint(np.nan_to_num(counts, nan=0.0)), 0, top).T   # rows of time
            binned = np.clip(self._readout(wire), 0, top)
            self._image = binned.astype("<u2" if self._image_bpp == 2 else "<u4")
            self._ring = (self._ring + [(self._seq, end_ns / 1e6, self._image)])[-RING_IMAGES:]
            self._running = None
            notices = ([f"4,Livemonitor,RingBuffer,{self._seq}"] if self.monitor == "All" else []) + (
                ["4,Acqmonitor,EndAcq"] if self.monitor in ("EndAcq", "All") else [])
        for notice in notices:
            self._send_cmd(None, notice)

    def _readout(self, wire: np.ndarray) -> np.ndarray:
        """Cut the subarray and bin (sums), rows of time first."""
        bh, bv = (int(x) for x in self.setup["Binning"].split("x"))
        h0, hw = int(self.setup["HOffs"]), int(self.setup["HWidth"])
        v0, vw = int(self.setup["VOffs"]), int(self.setup["VWidth"])
        sub = wire[v0:v0 + vw, h0:h0 + hw]
        rows, cols = vw // bv, hw // bh
        sub = sub[:rows * bv, :cols * bh].reshape(rows, bv, cols, bh).sum(axis=(1, 3))
        return sub

    def table_unit_s(self) -> float:
        """The scaling table's unit: the time range's own prefix; ps on a synchroscan unit."""
        if self.synchroscan_ranges_s:
            return 1e-12
        return _UNITS[self.td["Time Range"].split()[1]]

    def _axis_rows(self) -> np.ndarray:
        """The vertical scaling table of the current readout, in the time range's unit (float32)."""
        axis = scaling_table_s(self.range_s(self.td["Time Range"]), self.height)
        bv = int(self.setup["Binning"].split("x")[1])
        v0, vw = int(self.setup["VOffs"]), int(self.setup["VWidth"])
        rows = vw // bv
        axis = axis[v0:v0 + rows * bv].reshape(rows, bv).mean(axis=1)
        return (axis / self.table_unit_s()).astype("<f4")

    def _cmd_imgdataget(self, name, args):
        if len(args) < 2:
            return f"6,{name}", None
        if args[0].lower() != "current":
            return f"2,{name}", None
        if self._data is None:
            return f"9,{name}", None
        if args[1] == "Data":
            if self._image is None:
                return f"8,{name}", None
            img, bpp = self._image, self._image_bpp
            payload = img.tobytes()
            h, w = img.shape
            kind = "16bit" if bpp == 2 else "32bit"
            return f"0,{name},{w},{h},{bpp},{kind}", lambda: self._send_data(payload, image=True)
        if args[1] == "ScalingTable":
            if args[2:3] != ["Vertical"]:
                return f"2,{name}", None
            table = self._axis_rows()
            return f"0,{name},{len(table)},float32", lambda: self._send_data(table.tobytes())
        return f"2,{name}", None

    def _cmd_imgringbufferget(self, name, args):
        if len(args) != 2:
            return f"6,{name}", None
        if args[0] != "Data" or not re.fullmatch(r"\d+", args[1]):
            return f"2,{name}", None
        if self._data is None:
            return f"9,{name}", None
        for seq, stamp_ms, img in self._ring:
            if seq == int(args[1]):
                h, w = img.shape
                bpp = img.dtype.itemsize
                payload = img.tobytes()
                return (f"0,{name},{w},{h},{bpp},{'16bit' if bpp == 2 else '32bit'},{seq},{stamp_ms!r}",
                        lambda payload=payload: self._send_data(payload, image=True))
        return f"8,{name}", None

    # --- parameters
    def _cmd_devparamget(self, name, args):
        if len(args) != 2:
            return f"6,{name}", None
        table = self._location(args[0])
        if table is None or args[1] not in table:
            return f"2,{name}", None
        return f"0,{name},{table[args[1]]}", None

    def _location(self, loc: str):
        """The table behind a location, under any of the manual's aliases (TD, Streak, Streakcamera; Del,
        Delay, Delaybox, Del1)."""
        return {"TD": self.td, "Del": self.dly}.get(LOCATIONS.get(loc.strip().lower(), ""))

    def _dev_info(self, name, args):
        """(type, current, what follows Type) of a streak unit or delay box parameter, or an error reply."""
        if len(args) != 2:
            return f"6,{name}"
        loc, param = LOCATIONS.get(args[0].strip().lower(), ""), args[1]
        table = self._location(loc)
        if table is None or param not in table:
            return f"2,{name}"
        cur = table[param]
        choices = self._choices(loc, param)
        if choices is not None:
            return 2, cur, [str(len(choices)), *choices]
        if (loc, param) == ("TD", "MCP Gain"):
            return 1, cur, ["0", str(self.gain_max)]
        if (loc, param) == ("Del", "Delay A"):
            return 3, cur, []           # a time written as text
        return 5, cur, []

    def _cmd_devparaminfoex(self, name, args):
        """``ControlAvailable,StatusAvailable,Label,Current,Type[,...]``."""
        info = self._dev_info(name, args)
        if isinstance(info, str):
            return info, None
        kind, cur, rest = info
        control = 0 if kind == 5 else 1
        return ",".join([f"0,{name},{control},1,{args[1]},{cur},{kind}", *rest]), None

    def _cmd_devparaminfo(self, name, args):
        """``Label,Current,Type[,Min,Max]``."""
        info = self._dev_info(name, args)
        if isinstance(info, str):
            return info, None
        kind, cur, rest = info
        return ",".join([f"0,{name},{args[1]},{cur},{kind}", *(rest if kind == 1 else [])]), None

    def _cam_info(self, name, args):
        if len(args) != 2:
            return f"6,{name}"
        tab, param = args
        table = self.setup if tab == "Setup" else self.tabs.get(tab)
        if table is None or param not in table:
            return f"2,{name}"
        cur = table[param]
        if param == "Binning":
            return 2, cur, ["3", "1 x 1", "2 x 2", "4 x 4"]
        if param == "Exposure":
            times = ["1 ms", "2 ms", "5 ms", "10 ms", "20 ms", "50 ms", "100 ms", "200 ms", "500 ms", "1 s"]
            return 4, cur, [str(len(times)), *times]
        if param in ("HWidth", "HOffs"):
            return 1, cur, ["0" if param == "HOffs" else "1", str(self.width)]
        if param in ("VWidth", "VOffs"):
            return 1, cur, ["0" if param == "VOffs" else "1", str(self.height)]
        if param in ("NrExposures", "NrTrigger"):
            return 1, cur, ["1", "100000"]
        return 3, cur, []

    def _cmd_camparaminfoex(self, name, args):
        """``Label,Current,Type[,...]``: a list or an exposure time continues ``Count,Entry1,...``."""
        info = self._cam_info(name, args)
        if isinstance(info, str):
            return info, None
        kind, cur, rest = info
        return ",".join([f"0,{name},{args[1]},{cur},{kind}", *rest]), None

    def _cmd_camparaminfo(self, name, args):
        """``Label,Current,Type[,Min,Max]``."""
        info = self._cam_info(name, args)
        if isinstance(info, str):
            return info, None
        kind, cur, rest = info
        return ",".join([f"0,{name},{args[1]},{cur},{kind}", *(rest if kind == 1 else [])]), None

    def _choices(self, loc: str, param: str):
        return {("TD", "Time Range"): self.time_ranges, ("TD", "Mode"): ["Focus", "Operate"],
                ("TD", "Shutter"): ["Open", "Closed"], ("TD", "Trig. Mode"): ["Cont", "Single"],
                ("Del", "Trig. Mode"): ["Internal", "External"]}.get((loc, param))

    def _cmd_devparamset(self, name, args):
        if len(args) != 3:
            return f"6,{name}", None
        loc, param, value = args
        loc = LOCATIONS.get(loc.strip().lower(), "")
        table = self._location(loc)
        if table is None or param not in table:
            return f"2,{name}", None
        choices = self._choices(loc, param)
        if choices is not None:
            if value not in choices:
                return f"10,{name}", None
        elif (loc, param) == ("TD", "MCP Gain"):
            if not re.fullmatch(r"\d+", value) or int(value) > self.gain_max:
                return f"10,{name}", None
        elif (loc, param) == ("Del", "Delay A"):
            t = parse_time_s(value)
            if t is None or not REMOTEEX_LIMITS["trigger_delay_s"].allows(t / (1 + 1e-12)):
                return f"10,{name}", None
        else:
            return f"3,{name}", None     # read-only
        if (loc, param) == ("TD", "Mode"):
            if table["Mode"] == "Operate" and value == "Focus":
                self.td["MCP Gain"] = "0"     # RemoteEx protects the tube on this transition only
            self.gain_log.append((f"mode {value}", int(self.td["MCP Gain"])))
        opened = (loc, param) == ("TD", "Shutter") and value == "Open" and table[param] != "Open"
        table[param] = value
        if (loc, param) == ("TD", "MCP Gain"):
            self.gain_log.append(("gain", int(value)))
        if opened:   # the warning comes before the reply, as a notice may
            return f"0,{name}", None, f"5,{SHUTTER_WARNING}"
        return f"0,{name}", None

    def _cmd_camparamget(self, name, args):
        if len(args) != 2:
            return f"6,{name}", None
        if args == ["Setup", "CameraInfo"]:
            return f"0,{name}," + "\r\n".join(self.readout), None
        table = self.setup if args[0] == "Setup" else self.tabs.get(args[0])
        if table is None or args[1] not in table:
            return f"2,{name}", None
        return f"0,{name},{table[args[1]]}", None

    def _cmd_camparamset(self, name, args):
        if len(args) != 3:
            return f"6,{name}", None
        tab, param, value = args
        table = self.setup if tab == "Setup" else self.tabs.get(tab)
        if table is None or param not in table:
            return f"2,{name}", None
        if self._running:
            return f"7,{name}", None
        if param == "Exposure":
            t = parse_time_s(value)
            if t is None or not 1e-6 <= t <= 3600:
                return f"10,{name}", None
        elif param in ("NrExposures", "NrTrigger"):
            if not re.fullmatch(r"\d+", value) or not 1 <= int(value) <= 100000:
                return f"10,{name}", None
        elif param == "Binning":
            if value not in ("1 x 1", "2 x 2", "4 x 4"):
                return f"10,{name}", None
        elif param in ("HWidth", "VWidth", "HOffs", "VOffs"):
            if not re.fullmatch(r"\d+", value):
                return f"10,{name}", None
            trial = dict(self.setup, **{param: value})
            if (int(trial["HOffs"]) + int(trial["HWidth"]) > self.width or int(trial["HWidth"]) < 1
                    or int(trial["VOffs"]) + int(trial["VWidth"]) > self.height or int(trial["VWidth"]) < 1):
                return f"10,{name}", None
        table[param] = value
        return f"0,{name}", None

    def _cmd_imgsave(self, name, args):
        if len(args) < 3:
            return f"6,{name}", None
        if self._image is None:
            return f"8,{name}", None
        if args[1] != "IMG":
            return f"2,{name}", None
        from nlos_lab.io.hpdta_img import ImgFile, write_img

        overwrite = len(args) > 3 and args[3].lower() in ("1", "true", "yes", "overwrite")
        p = self.parameters()
        unit = self.table_unit_s()
        img = ImgFile(pixels=self._image.copy(), time_axis_s=self._axis_rows().astype(np.float64) * unit,
                      time_range_s=p["time_range_s"], mcp_gain=int(p["mcp_gain"]), mode=self.td["Mode"],
                      exposure_s=p["exposure_s"], n_exposures=int(p["frames_summed"]),
                      trigger_delay_s=p["trigger_delay_s"], software_version=self.version)
        try:
            write_img(args[2], img, overwrite=overwrite)
        except Exception:  # noqa: BLE001 - any failure to write is the manual's "error during execution"
            return f"8,{name}", None
        return f"0,{name}", None
