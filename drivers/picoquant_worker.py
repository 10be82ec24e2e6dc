"""The process that runs PicoQuant's snAPI for :mod:`nlos_lab.drivers.picoquant` (``python -m`` this module).

snAPI is run here, never in the scan's process: it allows one instance per process, replaces
``sys.excepthook`` on import, writes to stdout from C, can corrupt the heap when a device is closed right
after a measurement and can hang forever on a damaged file. A crash or hang here costs this process only;
the driver sees its pipe close (or a reply not come) and reports a disconnect.

Wire: requests and replies are pickles on stdin / the original stdout (fd 1 is re-pointed at stderr at start,
so whatever the C library prints never mixes with replies). A request is ``(op, kwargs)``; a reply is
``("ok", value)`` or ``("error", kind, message)``, ``kind`` one of :data:`ERROR_KINDS`.

What the worker does around snAPI's behaviour (docs/devices_picoquant.md):
- a quiet ini (no log files, no console log) in a private temporary folder;
- every measurement is started with ``waitFinished=False`` and polled with a deadline, then stopped;
- at least :data:`SETTLE_S` passes between the end of a measurement and ``closeDevice``;
- the process leaves with ``os._exit`` after ``exitAPI`` (the library's destructors have crashed at exit).
"""

from __future__ import annotations

import os
import pickle
import sys
import time

import numpy as np

SETTLE_S = 0.5
"""Wait between the end of a measurement and closeDevice (closing sooner corrupted memory at random)."""
POLL_S = 0.02
ERROR_KINDS = ("not_found", "refused", "timeout", "state", "protocol")
QUIET_INI = """[Paths]
Data = {data}
[Log]
File = false
Console = false
[LogLevel]
Api = false
Config = false
Device = false
DataFile = false
Manipulators = false
[Params]
BufferSize = 32
"""


class WorkerError(Exception):
    """A request failed; ``kind`` is one of :data:`ERROR_KINDS`."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class Worker:
    """The snAPI session of one driver: a unit or a file device, and the photons of the replayed file."""

    def __init__(self, ini_dir: str):
        from snAPI.Main import snAPI  # here only: the driver's process never imports the vendor library

        ini = os.path.join(ini_dir, "quiet.ini")
        with open(ini, "w") as fh:
            fh.write(QUIET_INI.format(data=os.path.join(ini_dir, "data")))
        self.sn = snAPI(systemIni=ini)
        self.device_open = False
        self.last_measure_end = 0.0
        self.photons: dict[str, np.ndarray] | None = None

    # ---------------------------------------------------------------------------------------------- helpers
    def _settle_and_close(self) -> None:
        if self.device_open:
            wait = SETTLE_S - (time.monotonic() - self.last_measure_end)
            if wait > 0:
                time.sleep(wait)
            self.sn.closeDevice()
            self.device_open = False

    def _run(self, meas, start, timeout_s: float, what: str) -> None:
        """Start a measurement (``start()``), poll ``meas.isFinished`` until ``timeout_s``, stop it if it ran over."""
        if not start():
            raise WorkerError("refused", f"snAPI refused to start {what}")
        deadline = time.monotonic() + timeout_s
        try:
            while not meas.isFinished():
                if time.monotonic() > deadline:
                    meas.stopMeasure()
                    stop_by = time.monotonic() + 5.0
                    while not meas.isFinished() and time.monotonic() < stop_by:
                        time.sleep(POLL_S)
                    raise WorkerError("timeout", f"{what} did not finish within {timeout_s:g} s (stopped)")
                time.sleep(POLL_S)
        finally:
            self.last_measure_end = time.monotonic()

    def _config(self) -> dict:
        self.sn.getDeviceConfig()
        c = self.sn.deviceConfig
        return {"model": c.get("Model", ""), "serial": c.get("ID", ""), "version": c.get("Version", ""),
                "base_resolution_s": float(c.get("BaseResolution", 0.0)) * 1e-12,
                "resolution_s": float(c.get("Resolution", 0.0)) * 1e-12, "n_channels": int(c.get("NumChans", 0)),
                "sync_divider": int(c.get("SyncDiv", 1)), "sync_level_v": float(c.get("SyncTrigLvl", 0)) * 1e-3,
                "sync_offset_s": float(c.get("SyncChannelOffset", 0)) * 1e-12,
                "input_level_v": [float(ch.get("TrigLvl", ch.get("DiscrLvl", 0))) * 1e-3 for ch in c["ChansCfg"]],
                "input_offset_s": [float(ch.get("ChanOffs", 0)) * 1e-12 for ch in c["ChansCfg"]]}

    # ---------------------------------------------------------------------------------------------- a unit
    def open_device(self, serial: str) -> dict:
        from snAPI.Constants import MeasMode

        self._settle_and_close()
        found = self.sn.getDevice(serial) if serial else self.sn.getDevice()
        if not found:
            self.sn.getDeviceIDs()
            seen = ", ".join(i for i in self.sn.deviceIDs if i) or "none"
            raise WorkerError("not_found", f"no PicoQuant unit {serial or '(any)'} found by snAPI; units seen: {seen}")
        self.device_open = True
        if not self.sn.initDevice(MeasMode.T3):
            raise WorkerError("refused", f"snAPI could not initialise unit {serial or '(first)'} in T3 mode")
        return self._config()

    def configure(self, changes: dict, discriminator: str, base_resolution_s: float) -> None:
        dev = self.sn.device
        ps = lambda s: int(round(s * 1e12))  # noqa: E731 - snAPI takes ps
        mv = lambda v: int(round(v * 1e3))  # noqa: E731 - and mV
        calls = []
        for name, value in changes.items():
            if name == "sync_divider":
                calls.append((name, lambda v=value: dev.setSyncDiv(int(v))))
            elif name == "bin_width_s":
                binning = int(round(np.log2(value / base_resolution_s)))
                calls.append((name, lambda b=binning: dev.setBinning(b)))
            elif name == "sync_level_v":
                calls.append((name, (lambda v=value: dev.setSyncCFD(mv(v), 20)) if discriminator == "cfd"
                              else (lambda v=value: dev.setSyncEdgeTrig(mv(v), 0))))
            elif name == "sync_offset_s":
                calls.append((name, lambda v=value: dev.setSyncChannelOffset(ps(v))))
            elif name == "input_level_v":
                for i, v in enumerate(value):
                    calls.append((f"{name}[channel {i + 1}]",
                                  (lambda i=i, v=v: dev.setInputCFD(i, mv(v), 20)) if discriminator == "cfd"
                                  else (lambda i=i, v=v: dev.setInputEdgeTrig(i, mv(v), 0))))
            elif name == "input_offset_s":
                for i, v in enumerate(value):
                    calls.append((f"{name}[channel {i + 1}]", lambda i=i, v=v: dev.setInputChannelOffset(i, ps(v))))
        for what, call in calls:
            if not call():
                raise WorkerError("refused", f"the unit refused {what} (snAPI returned False)")

    def count_rates(self) -> dict:
        rates = np.asarray(self.sn.device.getCountRates(), dtype=np.float64)
        return {"sync_rate_hz": float(rates[0]), "channel_rates_hz": [float(r) for r in rates[1:]]}

    def histogram(self, dwell_s: float, channel: int, n_bins: int, timeout_s: float) -> dict:
        hist = self.sn.histogram
        acq_ms = max(1, int(round(dwell_s * 1e3)))
        self._run(hist, lambda: hist.measure(acqTime=acq_ms, waitFinished=False, savePTU=False),
                  dwell_s + timeout_s, f"a {acq_ms} ms histogram")
        data, _bins = hist.getData()
        row = np.array(data[channel], dtype=np.int64)  # row 0 is the sync
        self.sn.getMeasDescription()
        desc = self.sn.measDescription
        rates = self.count_rates()
        return {"counts": row[:n_bins], "outside": int(row[n_bins:].sum()),
                "dwell_s": float(desc.get("AcqTime", acq_ms)) * 1e-3, "sync_rate_hz": rates["sync_rate_hz"],
                "count_rate_hz": rates["channel_rates_hz"][channel - 1],
                "stop_reason": str(desc.get("StopReason", "")), "warnings_flag": int(desc.get("WarningsFlag", 0))}

    # ---------------------------------------------------------------------------------------------- a file
    def replay_file(self, path: str, n_records: int, timeout_s: float, line_start_mask: int = 0,
                    line_stop_mask: int = 0, pixels_in_line: int = 0) -> dict:
        """Replay the whole file once through snAPI's file device (unfold) and keep its photons."""
        self._settle_and_close()
        self.photons = None
        if not self.sn.getFileDevice(path):
            raise WorkerError("refused", f"snAPI could not open {path} as a file device")
        self.device_open = True
        config = self._config()
        if self.sn.deviceConfig.get("DeviceType") != 1:
            raise WorkerError("refused", f"snAPI did not take {path} as a file device")
        unfold = self.sn.unfold
        self._run(unfold, lambda: unfold.measure(acqTime=1000, size=n_records + 64, waitFinished=False,
                                                 savePTU=False), timeout_s, f"the replay of {path}")
        times, channels = unfold.getData()
        times = np.array(times, dtype=np.uint64)  # copies: the library's buffers go with the device
        channels = np.array(channels, dtype=np.uint8)
        self.sn.getMeasDescription()
        sync_rate = float(self.sn.measDescription.get("AveSyncRate", 0.0))
        nsync = (times >> np.uint64(15)).astype(np.int64)
        dtime = (times & np.uint64(0x7FFF)).astype(np.int64)
        is_marker = ((channels & 0x80) != 0) & (channels != 255)
        is_photon = channels < 0x80
        photons = {"nsync": nsync[is_photon], "dtime": dtime[is_photon],
                   "channel": channels[is_photon].astype(np.int64)}
        info = {**config, "sync_rate_hz": sync_rate, "n_records": int(times.size), "n_photons": int(is_photon.sum()),
                "last_sync": int(nsync.max()) + 1 if nsync.size else 0}
        if pixels_in_line:
            bits = (channels[is_marker] & 0x7F).astype(np.int64)
            when = nsync[is_marker]
            starts = when[(bits & line_start_mask) != 0]
            stops = when[(bits & line_stop_mask) != 0]
            if starts.size == 0 or starts.size != stops.size or (stops < starts).any():
                raise WorkerError("protocol", f"{path}: {starts.size} line starts and {stops.size} line stops in "
                                              "the replayed stream do not pair up")
            photons["pixel"] = _pixel_of(photons["nsync"], starts, stops, pixels_in_line)
            info["n_pixels"] = int(starts.size * pixels_in_line)
            info["pixel_syncs"] = ((stops - starts) / pixels_in_line).tolist()
        self.photons = photons
        return info

    def bin_photons(self, channel: int, factor: int, n_bins: int, start: int, stop: int, by: str) -> dict:
        """The histogram of ``channel`` (1-based) over photons ``start <= key < stop``, key the sync number
        (``by="sync"``) or the pixel (``by="pixel"``), in bins of ``factor`` recorded bins."""
        if self.photons is None:
            raise WorkerError("state", "no file has been replayed")
        key = self.photons["nsync" if by == "sync" else "pixel"]
        lo, hi = np.searchsorted(key, [start, stop], side="left")
        sel = slice(int(lo), int(hi))
        mine = self.photons["channel"][sel] == channel
        binned = self.photons["dtime"][sel][mine] // factor
        inside = binned < n_bins
        return {"counts": np.bincount(binned[inside], minlength=n_bins).astype(np.int64),
                "outside": int((~inside).sum())}

    def channel_counts(self) -> list[int]:
        """Photons per input channel (1-based order) of the replayed file."""
        if self.photons is None:
            raise WorkerError("state", "no file has been replayed")
        n = int(self.sn.deviceConfig.get("NumChans", 0))
        return np.bincount(self.photons["channel"], minlength=n + 1)[1:n + 1].tolist()

    def close(self) -> None:
        self._settle_and_close()
        self.sn.exitAPI()


def _pixel_of(nsync: np.ndarray, starts: np.ndarray, stops: np.ndarray, pixels_in_line: int) -> np.ndarray:
    """A sorted key per photon: ``2 k`` for a photon of pixel ``k`` (line x pixels_in_line + column, the line
    cut into equal pixels from its start to its stop marker), odd numbers for photons between lines (``2 k - 1``
    before the line whose first pixel is ``k``), so pixel ``k`` is the key range ``[2 k, 2 k + 1)``."""
    line = np.searchsorted(starts, nsync, side="right") - 1
    before_first = line < 0
    line = np.maximum(line, 0)
    start, stop = starts[line], stops[line]
    inside = ~before_first & (nsync < stop)
    column = np.minimum(((nsync - start) * pixels_in_line) // np.maximum(stop - start, 1), pixels_in_line - 1)
    pixel_key = 2 * (line * pixels_in_line + column)
    between_key = np.where(before_first, -1, 2 * (line + 1) * pixels_in_line - 1)
    return np.where(inside, pixel_key, between_key)


def main() -> None:
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # the library's prints go to the log (stderr), never into the replies
    sys.stdout = sys.stderr
    proto_in = sys.stdin.buffer
    ini_dir = sys.argv[1]  # the driver's folder for the quiet ini and snAPI's data path; the driver removes it
    worker = None

    def reply(*msg) -> None:
        pickle.dump(msg, proto_out, protocol=pickle.HIGHEST_PROTOCOL)
        proto_out.flush()

    try:
        try:
            worker = Worker(ini_dir)
        except Exception as err:  # noqa: BLE001 - reported to the driver, which raises its own error
            reply("error", "not_found", f"snAPI could not start: {type(err).__name__}: {err}")
            return
        reply("ok", "ready")
        while True:
            try:
                op, kwargs = pickle.load(proto_in)
            except EOFError:
                break
            try:
                if op == "close":
                    worker.close()
                    reply("ok", None)
                    break
                reply("ok", getattr(worker, op)(**kwargs))
            except WorkerError as err:
                reply("error", err.kind, str(err))
            except Exception as err:  # noqa: BLE001 - the library's own exceptions, reported as protocol errors
                reply("error", "protocol", f"{op}: {type(err).__name__}: {err}")
    finally:
        proto_out.flush()
        os._exit(0)


if __name__ == "__main__":
    main()
