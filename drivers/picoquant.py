"""PicoQuant TCSPC units (MultiHarp, HydraHarp, PicoHarp) through PicoQuant's own library snAPI, and PTU
recordings replayed through snAPI's file device: :class:`PicoQuantTCSPC`, a
:class:`~nlos_lab.acquisition.devices.TimeResolvedDetector`.

snAPI runs in a worker process (:mod:`nlos_lab.drivers.picoquant_worker`) that this driver starts, talks to
over pipes and restarts on :meth:`reconnect`: the library crashes (heap corruption) or hangs in ways no
``try`` can catch, and must not take the scan's process with it. A worker that dies mid-call is a
:class:`~nlos_lab.errors.DeviceDisconnectedError`; one that does not answer in time is killed and reported as a
:class:`~nlos_lab.errors.DeviceTimeoutError`.

Addresses (:func:`parse_address`): ``picoquant:SERIAL`` (a unit by serial), ``picoquant:`` (the only one),
``ptu:PATH`` (a PTU file, or a folder of them replayed in name order).

File device: each file is checked with ``ptufile`` before the vendor library sees it (a truncated or damaged
file makes snAPI hang or crash); a bad one is refused in one line naming the file and what is wrong. Each
file is then replayed once, whole, through snAPI's file device (``unfold``) in the worker, and each
``histogram(dwell_s)`` returns the next window of the recorded photon stream binned at the configured bin
width: for a point recording (no line markers) the next ``dwell_s`` of syncs, for an image recording one
pixel (``dwell_s`` must then be the recording's pixel time), pixels in the recorded order (lines, then frames).
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_lab.acquisition.devices import (
    Identity,
    TcspcHistogram,
    TcspcRates,
    TcspcSettings,
    TcspcWarning,
    TimeResolvedDetector,
)
from nlos_lab.acquisition.limits import (
    MULTIHARP_150_LIMITS,
    PTU_REPLAY_LIMITS,
    TCSPC_LIMITS_BY_MODEL,
    binned_widths_s,
)
from nlos_lab.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceRefusedError,
    DeviceStateError,
    DeviceTimeoutError,
    InvalidParameterError,
    SyncLostError,
)

UNIT_SCHEME = "picoquant:"
FILE_SCHEME = "ptu:"
ADDRESS_FORMS = "picoquant:SERIAL, picoquant: (the only unit) or ptu:PATH (a PTU file or a folder of them)"
T3_DTIME_BINS = 1 << 15
"""A T3 record's time since the sync has 15 bits: the most recorded bins a histogram can hold."""
FILE_MAX_BINNING = 15
"""A replayed file is binned at its resolution x 2**k, k = 0 ... this."""
PIXEL_TIME_TOL = 0.01
"""An image recording's pixel is returned for a dwell within this fraction of its recorded pixel time."""
STDERR_TAIL = 300


def is_tcspc_address(address: str) -> bool:
    return str(address).lower().startswith((UNIT_SCHEME, FILE_SCHEME))


def parse_address(address: str) -> tuple[str, str]:
    """``"picoquant:SERIAL"`` -> ("unit", serial, "" for the only one); ``"ptu:PATH"`` -> ("file", path)."""
    text = str(address).strip()
    low = text.lower()
    if low.startswith(FILE_SCHEME) and text[len(FILE_SCHEME):].strip():
        return "file", text[len(FILE_SCHEME):].strip()
    if low.startswith(UNIT_SCHEME):
        serial = text[len(UNIT_SCHEME):].strip()
        if serial and not (serial.isalnum() and len(serial) <= 8):
            raise InvalidParameterError(f"a PicoQuant serial is up to 8 letters or digits, got {serial!r} in "
                                        f"{address!r}")
        return "unit", serial
    raise InvalidParameterError(f"TCSPC address must be {ADDRESS_FORMS}, got {address!r}")


# ------------------------------------------------------------------------------------------ PTU checks
@dataclass(frozen=True)
class PtuRecording:
    """What the driver needs of one checked PTU file."""

    path: Path
    n_records: int
    resolution_s: float
    sync_period_s: float
    is_image: bool
    pixels_in_line: int
    line_start_mask: int
    line_stop_mask: int
    pixel_time_s: float


def check_ptu(path: str | os.PathLike) -> PtuRecording:
    """Open and check a PTU file with ptufile; refuse it (:class:`DeviceNotFoundError`, one line naming the
    file and what is wrong) if it is missing, not a PTU, not T3, truncated or holds impossible records."""
    import ptufile

    path = Path(path)

    def bad(why: str) -> DeviceNotFoundError:
        return DeviceNotFoundError(" ".join(f"PTU file {path}: {why}".split()))

    if not path.is_file():
        raise bad("no such file")
    try:
        ptu = ptufile.PtuFile(path)
    except Exception as err:  # noqa: BLE001 - ptufile raises many kinds on a damaged header
        raise bad(f"not a readable PTU file ({type(err).__name__}: {err})") from err
    with ptu:
        try:
            if not ptu.is_t3:
                raise bad(f"a {ptu.measurement_mode.name} recording; only T3 (photon times since the sync) is replayed")
            bits = int(ptu.tags["TTResultFormat_BitsPerRecord"])
            header_records = int(ptu.tags["TTResult_NumberOfRecords"])
            held = (path.stat().st_size - ptu.record_offset) * 8 // bits
            if held < header_records:
                raise bad(f"truncated: the header announces {header_records} records, the file holds {held}")
            if held > header_records:
                raise bad(f"{held - header_records} records after the {header_records} its header announces")
            records = ptu.decode_records()
            inputs = int(ptu.tags.get("HW_InpChannels", 0))
            photons = records[records["channel"] >= 0]
            if inputs and photons.size and int(photons["channel"].max()) >= inputs:
                raise bad(f"damaged records: a photon on channel {int(photons['channel'].max()) + 1}, the header "
                          f"names {inputs} inputs")
            is_image = bool(ptu.is_image)
            if is_image:
                if ptu.tags.get("ImgHdr_BiDirect"):
                    raise bad("a bidirectional image; only unidirectional line scans are replayed")
                ptu.decode_image(frame=-1, channel=-1, dtime=-1)  # the markers must make an image
            return PtuRecording(
                path=path, n_records=header_records, resolution_s=float(ptu.tcspc_resolution),
                sync_period_s=float(ptu.global_resolution), is_image=is_image,
                pixels_in_line=int(ptu.pixels_in_line) if is_image else 0,
                line_start_mask=int(ptu.line_start_mask) if is_image else 0,
                line_stop_mask=int(ptu.line_stop_mask) if is_image else 0,
                pixel_time_s=float(ptu.pixel_time) if is_image else 0.0)
        except DeviceNotFoundError:
            raise
        except Exception as err:  # noqa: BLE001 - a damaged header or record ptufile could not decode
            raise bad(f"damaged ({type(err).__name__}: {err})") from err


def ptu_files(path: str | os.PathLike) -> list[PtuRecording]:
    """The recordings at ``path`` (a file, or a folder's ``*.ptu`` in name order), each checked; a folder's
    files must share resolution, sync period and kind (point or image)."""
    path = Path(path)
    if path.is_dir():
        names = sorted(p for p in path.iterdir() if p.suffix.lower() == ".ptu" and p.is_file())
        if not names:
            raise DeviceNotFoundError(f"PTU folder {path}: holds no .ptu file")
    else:
        names = [path]
    recs = [check_ptu(p) for p in names]
    first = recs[0]
    for rec in recs[1:]:
        for field in ("resolution_s", "sync_period_s", "is_image"):
            if getattr(rec, field) != getattr(first, field):
                raise DeviceNotFoundError(f"PTU file {rec.path}: {field} {getattr(rec, field)} differs from "
                                          f"{getattr(first, field)} of {first.path.name}, first in the folder")
    return recs


# ------------------------------------------------------------------------------------------ the worker
_ERRORS = {"not_found": DeviceNotFoundError, "refused": DeviceRefusedError, "timeout": DeviceTimeoutError,
           "state": DeviceStateError, "protocol": DeviceProtocolError}
_EOF = object()


class _WorkerProcess:
    """One worker process and the thread that reads its replies."""

    def __init__(self, python: str, start_timeout_s: float):
        self._log = tempfile.TemporaryFile()
        # the worker's ini and data folder; removed here, since a worker that is killed cannot remove it
        self._ini_dir = tempfile.mkdtemp(prefix="nlos-snapi-")
        try:
            self.proc = subprocess.Popen([python, "-m", "nlos_lab.drivers.picoquant_worker", self._ini_dir],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                         close_fds=True)
        except OSError as err:
            self._log.close()
            shutil.rmtree(self._ini_dir, ignore_errors=True)
            raise DeviceNotFoundError(f"cannot start the snAPI worker with {python}: {err}") from err
        self._replies: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, name=f"snapi-worker-{self.proc.pid}", daemon=True)
        self._reader.start()
        self.dead: str | None = None
        try:
            self._wait("start", start_timeout_s)
        except BaseException:
            self.kill()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        while True:
            try:
                self._replies.put(pickle.load(self.proc.stdout))
            except Exception:  # noqa: BLE001 - EOF, or a reply cut off by the worker's death
                self._replies.put(_EOF)
                return

    def _stderr_tail(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            self._log.seek(0)
            text = self._log.read().decode("utf-8", "replace")
            tail = " ".join(text.split())[-STDERR_TAIL:]
            return f"; it said: {tail}" if tail else ""
        return ""

    def _gone(self, during: str) -> DeviceDisconnectedError:
        try:
            rc = self.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.kill()
            rc = self.proc.returncode
        self.dead = f"the snAPI worker (pid {self.proc.pid}) died during {during}, exit status {rc}"
        return DeviceDisconnectedError(self.dead + self._stderr_tail())

    def _wait(self, during: str, timeout_s: float):
        try:
            reply = self._replies.get(timeout=timeout_s)
        except queue.Empty:
            self.kill()
            self.dead = f"the snAPI worker did not answer {during} within {timeout_s:g} s (killed)"
            raise DeviceTimeoutError(self.dead) from None
        if reply is _EOF:
            raise self._gone(during)
        if reply[0] == "ok":
            return reply[1]
        raise _ERRORS.get(reply[1], DeviceProtocolError)(reply[2])

    def request(self, op: str, wait_s: float, **kwargs):
        if self.dead:
            raise DeviceDisconnectedError(self.dead)
        try:
            pickle.dump((op, kwargs), self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            raise self._gone(op) from None
        return self._wait(op, wait_s)

    def close(self, timeout_s: float) -> None:
        if not self.dead and self.proc.poll() is None:
            with contextlib.suppress(DeviceDisconnectedError, DeviceTimeoutError, DeviceProtocolError):
                self.request("close", timeout_s)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self.kill()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=5.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(OSError):
                stream.close()
        with contextlib.suppress(OSError):
            self._log.close()
        shutil.rmtree(self._ini_dir, ignore_errors=True)
        self.dead = self.dead or "the snAPI worker was stopped"


# ------------------------------------------------------------------------------------------ the driver
class PicoQuantTCSPC(TimeResolvedDetector):
    """A PicoQuant TCSPC unit (or a PTU recording) behind snAPI, run in a worker process."""

    def __init__(self, address: str = "picoquant:", *, start_timeout_s: float = 30.0, reply_timeout_s: float = 10.0,
                 replay_timeout_s: float = 120.0, python: str = sys.executable) -> None:
        super().__init__(MULTIHARP_150_LIMITS)
        self.address = address
        self._kind, self._where = parse_address(address)
        self._start_timeout_s = start_timeout_s
        self._reply_timeout_s = reply_timeout_s
        self._replay_timeout_s = replay_timeout_s
        self._python = python
        self._worker: _WorkerProcess | None = None
        self._config: dict = {}
        self._recordings: list[PtuRecording] = []
        self._file_index = 0          # the file whose photons the worker holds
        self._cursor = 0              # the next window: a sync number (point) or a pixel (image)
        self._replay: dict = {}
        self._n_bins = 0
        self._file_pixels: dict[int, int] = {}   # pixels of each image file replayed so far, by file index

    @classmethod
    def from_address(cls, address: str, **kwargs) -> PicoQuantTCSPC:
        return cls(address, **kwargs)

    @property
    def worker_pid(self) -> int | None:
        """The worker process's id (None when none runs)."""
        return self._worker.pid if self._worker is not None and not self._worker.dead else None

    def rewind(self) -> None:
        """A recording only: start again at its first window (the first file is replayed again if needed)."""
        with self._lock:
            self._require_usable()
            if self._kind != "file":
                raise DeviceStateError(f"rewind() replays a recording; {self.address} is a unit")
            if self._file_index != 0:
                self._call(self._load, 0)
            self._cursor = 0

    @property
    def can_seek(self) -> bool:
        """A recording of images (one window per pixel) can go to any recorded pixel; a unit, or a point
        recording (windows cut by the dwell), cannot."""
        return self._kind == "file" and bool(self._recordings) and all(r.is_image for r in self._recordings)

    def _do_seek(self, point_index: int) -> None:
        # pixels run on through the files of a folder: file j holds the pixels after those of files 0 ... j-1
        start = 0
        for j in range(len(self._recordings)):
            n = self._pixels_of(j)
            if point_index < start + n:
                if self._file_index != j:
                    self._load(j)
                self._cursor = point_index - start
                return
            start += n
        raise InvalidParameterError(f"point_index {point_index} is beyond the recording at {self._where}: its "
                                    f"{len(self._recordings)} file(s) hold {start} pixels (0 ... {start - 1})")

    def _pixels_of(self, index: int) -> int:
        if index not in self._file_pixels:
            self._load(index)     # a file's pixel count is known once the worker has replayed it
        return self._file_pixels[index]

    # ---------------------------------------------------------------------------------------------- worker
    def _request(self, op: str, wait_s: float | None = None, **kwargs):
        if self._worker is None:
            raise DeviceDisconnectedError("the snAPI worker is not running; call reconnect()")
        return self._worker.request(op, self._reply_timeout_s if wait_s is None else wait_s, **kwargs)

    def _start(self) -> Identity:
        if self._kind == "file":
            self._recordings = ptu_files(self._where)  # checked before the vendor library sees a byte
        self._stop_worker()
        self._worker = _WorkerProcess(self._python, self._start_timeout_s)
        if self._kind == "file":
            self._load(self._file_index)
            return self._file_identity()
        self._config = self._request("open_device", serial=self._where)
        model = self._config["model"]
        table = next((t for prefix, t in TCSPC_LIMITS_BY_MODEL.items() if model.startswith(prefix)), None)
        if table is None:
            raise DeviceNotFoundError(f"PicoQuant unit {self._config['serial']} is a {model!r}; no limits table "
                                      f"for it (known: {', '.join(TCSPC_LIMITS_BY_MODEL)})")
        widths = binned_widths_s(self._config["base_resolution_s"], len(table["bin_width_s"].choices) - 1)
        self._set_limits(table.narrowed(
            f"{table.model} {self._config['serial']}",
            bin_width_s={"choices": widths, "source": "the unit's BaseResolution x 2**binning"},
            channel={"maximum": self._config["n_channels"], "source": "the unit's NumChans"}))
        return Identity(model, self._config["serial"], self._config["version"])

    def _load(self, index: int) -> None:
        rec = self._recordings[index]
        self._replay = self._request(
            "replay_file", self._replay_timeout_s + self._reply_timeout_s, path=str(rec.path),
            n_records=rec.n_records, timeout_s=self._replay_timeout_s, line_start_mask=rec.line_start_mask,
            line_stop_mask=rec.line_stop_mask, pixels_in_line=rec.pixels_in_line)
        self._file_index = index
        if rec.is_image:
            self._file_pixels[index] = int(self._replay["n_pixels"])
        if not self._config:
            self._config = self._replay
            widths = binned_widths_s(rec.resolution_s, FILE_MAX_BINNING)
            self._set_limits(PTU_REPLAY_LIMITS.narrowed(
                bin_width_s={"choices": widths, "source": f"{rec.path.name}: its resolution x 2**k"},
                sync_divider={"choices": (self._replay["sync_divider"],), "source": "as recorded"},
                channel={"maximum": self._replay["n_channels"], "source": "the recording's input channels"}))

    def _file_identity(self) -> Identity:
        first = self._recordings[0].path
        where = first.parent.name if len(self._recordings) > 1 else first.name
        model = self._config.get("model") or "PicoQuant unit"
        return Identity(f"{model} (PTU replay)", self._config.get("serial") or where, self._config.get("version", ""))

    def _stop_worker(self) -> None:
        if self._worker is not None:
            self._worker.close(self._reply_timeout_s)
            self._worker = None

    # ---------------------------------------------------------------------------------------------- hooks
    def _do_open(self) -> Identity:
        try:
            return self._start()
        except BaseException:
            self._stop_worker()
            raise

    def _do_close(self) -> None:
        self._stop_worker()

    def _do_reconnect(self, timeout_s: float) -> Identity:
        self._start_timeout_s = max(self._start_timeout_s, timeout_s)
        return self._do_open()

    def _do_channel_count(self) -> int:
        return int(self._config["n_channels"])

    def _do_read_settings(self) -> TcspcSettings:
        c = self._config
        widths = self.limits["bin_width_s"].choices
        width = min(widths, key=lambda w: abs(w - c["resolution_s"]))
        return TcspcSettings(bin_width_s=width, sync_divider=int(c["sync_divider"]), channel=1,
                             discriminator=self.limits["discriminator"].choices[0],
                             sync_level_v=c["sync_level_v"], sync_offset_s=c["sync_offset_s"],
                             input_level_v=tuple(c["input_level_v"]), input_offset_s=tuple(c["input_offset_s"]))

    def _do_configure(self, changes: dict) -> None:
        if self._kind == "file":
            return  # binning and the channel act when a window is binned; levels and offsets act on nothing
        sent = {k: v for k, v in changes.items() if k not in ("channel", "discriminator")}
        if sent:
            self._request("configure", changes=sent, discriminator=self.limits["discriminator"].choices[0],
                          base_resolution_s=self._config["base_resolution_s"])

    def _do_arm(self, settings: TcspcSettings) -> None:
        if self._kind == "file":
            rec = self._recordings[self._file_index]
            span = rec.sync_period_s * settings.sync_divider
            self._n_bins = max(1, math.ceil(round(span / settings.bin_width_s, 6)))
            return
        rates = self._request("count_rates")
        if rates["sync_rate_hz"] <= 0:
            raise SyncLostError(f"no sync on {self.identity.serial}: the sync input counts 0 Hz; check the laser's "
                                "reference cable and sync_level_v")
        span = settings.sync_divider / rates["sync_rate_hz"]
        self._n_bins = max(1, min(math.ceil(span / settings.bin_width_s), T3_DTIME_BINS))

    def _do_histogram(self, dwell_s: float, settings: TcspcSettings) -> TcspcHistogram:
        if self._kind == "file":
            return self._file_window(dwell_s, settings)
        r = self._request("histogram", dwell_s + self._reply_timeout_s, dwell_s=dwell_s, channel=settings.channel,
                          n_bins=self._n_bins, timeout_s=self._reply_timeout_s)
        warnings = []
        if r["sync_rate_hz"] <= 0:
            warnings.append(TcspcWarning.SYNC_LOST)
        if any(word in r["stop_reason"].lower() for word in ("overflow", "fifo", "overrun")):
            warnings.append(TcspcWarning.FIFO_OVERRUN)
        if r["outside"]:
            warnings.append(TcspcWarning.TIME_SPAN_TOO_SMALL)
        return TcspcHistogram(r["counts"], settings.bin_width_s, r["dwell_s"], r["sync_rate_hz"],
                              r["count_rate_hz"], settings.channel, tuple(warnings), r["outside"])

    def _file_window(self, dwell_s: float, settings: TcspcSettings) -> TcspcHistogram:
        rec = self._recordings[self._file_index]
        end = self._replay["n_pixels"] if rec.is_image else self._replay["last_sync"]
        while self._cursor >= end:
            if self._file_index + 1 >= len(self._recordings):
                raise DeviceStateError(f"the recording at {self._where} is exhausted: every window of its "
                                       f"{len(self._recordings)} file(s) has been returned")
            self._load(self._file_index + 1)
            self._cursor = 0
            rec = self._recordings[self._file_index]
            end = self._replay["n_pixels"] if rec.is_image else self._replay["last_sync"]
        sync_hz = self._replay["sync_rate_hz"] or 1.0 / rec.sync_period_s
        factor = int(round(settings.bin_width_s / rec.resolution_s))
        if rec.is_image:
            pixel = self._cursor
            pixel_s = self._replay["pixel_syncs"][pixel // rec.pixels_in_line] / sync_hz
            if abs(dwell_s - pixel_s) > PIXEL_TIME_TOL * pixel_s:
                raise InvalidParameterError(f"dwell_s {dwell_s:g} s does not match the pixel time {pixel_s:g} s "
                                            f"of {rec.path.name} (each window of an image recording is one pixel)")
            r = self._request("bin_photons", channel=settings.channel, factor=factor, n_bins=self._n_bins,
                              start=2 * pixel, stop=2 * pixel + 1, by="pixel")
            taken_s, self._cursor = pixel_s, pixel + 1
        else:
            n_syncs = max(1, round(dwell_s * sync_hz))
            start, stop = self._cursor, min(self._cursor + n_syncs, end)
            r = self._request("bin_photons", channel=settings.channel, factor=factor, n_bins=self._n_bins,
                              start=start, stop=stop, by="sync")
            taken_s, self._cursor = (stop - start) / sync_hz, stop
        counts = np.asarray(r["counts"], dtype=np.int64)
        warnings = (TcspcWarning.TIME_SPAN_TOO_SMALL,) if r["outside"] else ()
        return TcspcHistogram(counts, settings.bin_width_s, taken_s, sync_hz,
                              (int(counts.sum()) + r["outside"]) / taken_s, settings.channel, warnings, r["outside"])

    def _do_count_rates(self) -> TcspcRates:
        if self._kind == "file":
            # snAPI's rate meters read 0 on a file device: the recording's mean rates stand in for them
            duration = self._replay["last_sync"] / (self._replay["sync_rate_hz"] or 1.0) or 1.0
            rates = self._request("channel_counts")
            return TcspcRates(self._replay["sync_rate_hz"], tuple(n / duration for n in rates))
        r = self._request("count_rates")
        return TcspcRates(r["sync_rate_hz"], tuple(r["channel_rates_hz"]))
