"""The confocal scan runner: a galvo and a SPAD + TCSPC unit scan an N × N raster of wall points into a
crash-safe paired scan file.

A confocal scanner lights and looks at the same wall point. For every point of the protocol's grid the runner
moves the galvo there (laser and sensing spot together), integrates one histogram over the dwell
(:class:`~nlos_lab.acquisition.devices.TimeResolvedDetector`), and checks the wall's **direct reflection**, the
first strong peak of the histogram, against the reference measured at point 0 when the scan starts:

- its time: the delay since the sync minus the time the path scanner → point → scanner takes (the point's
  time offset, recorded as its ``jitter_s``, so the reconstruction places every bin from the point's own
  direct reflection); a change from the reference's offset beyond ``jitter_tolerance_s`` → retake;
- its height: the photons of the peak, divided by the spot's Lambertian fall-off cos θ / r² as seen from
  the scanner, relative to the reference's (recorded as ``power``); beyond ``power_tolerance`` → retake;
- no direct reflection → retake; a count rate above the protocol's ``max_count_rate_hz``, or the unit's own
  :class:`~nlos_lab.errors.CountRateTooHighError` / :class:`~nlos_lab.errors.FifoOverrunError` → retake;
- :class:`~nlos_lab.errors.SyncLostError` and other device errors → reconnect the device and retake;
- more than ``max_retakes`` retakes → pause with the reason (a count rate names the detector).

Accepted points keep ``bins`` bins of the histogram, from ``direct_gap_s`` after the latest direct reflection of
the grid (the wall's own light stays out of the kept window), in the paired layout of
:mod:`nlos_lab.io.scanfile`, flushed before the next move; events, pause, resume, abort and the outcome are the
streak runner's (:class:`~nlos_lab.acquisition.sequencer.RunControl`).

A detector that replays a recording (``can_seek``) is sent to the recorded point the runner measures, on every
take, retake and resume, so a replayed scan stays aligned with its grid.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import nlos_lab
from nlos_lab.acquisition.devices import GalvoScanner, TcspcHistogram, TimeResolvedDetector
from nlos_lab.acquisition.events import DeviceRole, EventKind, PauseCause, RejectReason, now_iso
from nlos_lab.acquisition.protocols import ConfocalProtocol
from nlos_lab.acquisition.sequencer import (
    ClosesItsDevices,
    RunControl,
    _DeviceFault,
    _PauseNeeded,
    _Reject,
)
from nlos_lab.errors import (
    CountRateTooHighError,
    DeviceError,
    InvalidParameterError,
    LimitError,
    ProtocolFileError,
    SequencerError,
)
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.io.ptu import direct_reflection_times
from nlos_lab.io.scanfile import ScanWriter, open_scan_file
from nlos_lab.scan import GroundTruth

log = logging.getLogger(__name__)

REFERENCE_HISTOGRAMS = 3
"""Histograms at point 0 averaged into the reference (time offset and height of the direct reflection)."""
PEAK_HALF_WIDTH_FWHM = 2.0
"""The direct reflection's photons are counted within this many time-response FWHM of its peak."""


@dataclass
class ConfocalBench(ClosesItsDevices):
    """What a confocal scan runs on.

    scanner_m: (3,) m, where the beam leaves the galvo and the sensor looks from (one origin: confocal).
    time_origin_s: the path time (since the pulse left the scanner) at the sync's delay 0; a direct
        reflection over the path 2r arrives at delay ``2r / c - time_origin_s``.
    fwhm_s: the detector's time response (FWHM), recorded in the scan file for the reconstruction.
    """

    galvo: GalvoScanner
    detector: TimeResolvedDetector
    scanner_m: np.ndarray
    time_origin_s: float = 0.0
    fwhm_s: float = 30e-12
    wall_normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    ground_truth: GroundTruth | None = None
    close_hooks: list[Callable[[], None]] = field(default_factory=list)
    provenance: dict = field(default_factory=dict)
    """As :attr:`nlos_lab.acquisition.sequencer.Bench.provenance`: what made the data (for the simulated galvo
    with a recording, ``simulation_scene``, ``simulation_tcspc`` and ``simulation_rig``), compared on resume."""

    def __post_init__(self):
        self.scanner_m = np.asarray(self.scanner_m, dtype=np.float64)
        if self.scanner_m.shape != (3,) or not np.all(np.isfinite(self.scanner_m)) or self.scanner_m[2] <= 0:
            raise InvalidParameterError(f"scanner_m must be a finite point in front of the wall (z > 0), got "
                                        f"{self.scanner_m.tolist()}")

    def devices(self) -> tuple:
        return self.galvo, self.detector


@dataclass(frozen=True)
class DirectReflection:
    """The wall's direct reflection in one histogram: found, its delay since the sync (s) and its photons
    (background removed)."""

    found: bool
    delay_s: float = math.nan
    photons: float = math.nan


def measure_direct(counts: np.ndarray, bin_width_s: float, fwhm_s: float) -> DirectReflection:
    """The direct reflection of one histogram: the first strong peak
    (:func:`nlos_lab.io.ptu.direct_reflection_times`), and its photons within ``PEAK_HALF_WIDTH_FWHM`` FWHM
    of it above the histogram's median."""
    counts = np.asarray(counts, dtype=np.float64)
    times, found = direct_reflection_times(counts[None, :], bin_width_s)
    if not found[0]:
        return DirectReflection(False)
    t = float(times[0])
    half = max(PEAK_HALF_WIDTH_FWHM * fwhm_s, 2 * bin_width_s)
    lo, hi = max(0, math.floor((t - half) / bin_width_s)), min(counts.size, math.ceil((t + half) / bin_width_s))
    photons = float(counts[lo:hi].sum() - np.median(counts) * (hi - lo))
    return DirectReflection(True, t, photons)


def direct_path_s(bench: ConfocalBench, spots_m: np.ndarray) -> np.ndarray:
    """(N,) s: the time of the path scanner → wall point → scanner."""
    return 2 * np.linalg.norm(np.asarray(spots_m) - bench.scanner_m, axis=1) / C_M_PER_S


def falloff(bench: ConfocalBench, spots_m: np.ndarray) -> np.ndarray:
    """(N,) the direct reflection's relative strength at each wall point: a Lambertian spot lit by the beam
    and seen from the same origin collects cos θ / r²."""
    d = bench.scanner_m - np.asarray(spots_m)
    r = np.linalg.norm(d, axis=1)
    return np.abs(d @ bench.wall_normal) / r / r**2


def window_start_bin(bench: ConfocalBench, protocol: ConfocalProtocol) -> int:
    """The first histogram bin the scan file keeps: ``direct_gap_s`` after the grid's latest direct reflection."""
    tc = protocol.tcspc
    delay = float(direct_path_s(bench, protocol.spots_m).max()) + tc.direct_gap_s - bench.time_origin_s
    return max(0, math.ceil(delay / tc.bin_width_s - 1e-9))


def confocal_setup(bench: ConfocalBench, protocol: ConfocalProtocol) -> Setup:
    """The scan's paired Setup: laser and sensor at the scanner, one sensor spot on each grid point, and the
    kept window's time axis (path time since the pulse left the scanner)."""
    tc = protocol.tcspc
    start = window_start_bin(bench, protocol) * tc.bin_width_s + bench.time_origin_s
    span = protocol.side_m + protocol.pitch_m
    size = (span + 2 * abs(protocol.centre_m[0]), span + 2 * abs(protocol.centre_m[1]))
    return Setup(bench.scanner_m, bench.scanner_m, protocol.spots_m, protocol.spots_m, bench.wall_normal,
                 TimeWindow(start, tc.bin_width_s, tc.n_bins), fwhm_s=bench.fwhm_s, wall_size_m=size)


def _identities(bench: ConfocalBench) -> dict[str, str]:
    out = {}
    for kind, device in (("detector", bench.detector), ("galvo", bench.galvo)):
        ident = device.identity
        out.update({f"{kind}_model": str(ident.model), f"{kind}_serial": str(ident.serial),
                    f"{kind}_firmware": str(ident.firmware)})
    return out


def _check_same_window(path, setup: Setup) -> None:
    """A resumed confocal scan must keep exactly the grid, origins and time window its file was started with."""
    with open_scan_file(path) as h5:
        geo = h5["geometry"]
        theirs = {"laser origin": geo["laser_origin"][()], "sensor origin": geo["camera_origin"][()],
                  "scan points": geo["laser_spots"][()]}
        bins, start, width = int(h5["streak/images"].shape[2]), float(h5["streak/time_start"][()]), \
            float(h5["streak/time_bin"][()])
    problems = [f"another {name}" for name, ours in (("laser origin", setup.laser_origin),
                                                     ("sensor origin", setup.camera_origin),
                                                     ("scan points", setup.laser_spots))
                if np.shape(theirs[name]) != np.shape(ours) or not np.allclose(theirs[name], ours, rtol=0, atol=1e-9)]
    if (bins, round(start / width)) != (setup.n_bins, round(setup.time_start_s / setup.time_bin_s)) \
            or not math.isclose(width, setup.time_bin_s, rel_tol=1e-9):
        problems.append(f"a window of {setup.n_bins} bins of {setup.time_bin_s:g} s from {setup.time_start_s:.6g} s "
                        f"instead of {bins} of {width:g} s from {start:.6g} s")
    if problems:
        raise SequencerError(f"this bench does not record what {path} was started with ({'; '.join(problems)}); "
                             "resume on the bench the file was started on")


class ConfocalRunner(RunControl):
    """Runs the confocal ``protocol`` on ``bench`` into ``out_path`` (or completes it with ``resume=True``)."""

    def __init__(self, protocol: ConfocalProtocol | None, bench: ConfocalBench, out_path, *, resume: bool = False,
                 on_event=None, stop_when_paused: bool = True, settle_s: float = 0.0, file_attrs: dict | None = None):
        super().__init__(out_path, bench, resume=resume, on_event=on_event, stop_when_paused=stop_when_paused,
                         settle_s=settle_s, file_attrs=file_attrs)
        protocol = self._protocol_to_run(protocol)
        if not protocol.is_confocal:
            raise SequencerError(f"protocol {protocol.name!r} is a streak scan; a confocal bench runs a protocol "
                                 "with [scan] pattern = 'confocal'")
        self.protocol = protocol
        self.setup: Setup | None = None
        self._first_bin = 0
        self._expected_s = direct_path_s(bench, protocol.spots_m) - bench.time_origin_s
        self._falloff = falloff(bench, protocol.spots_m)
        self._ref_offset_s = 0.0
        self._ref_photons = math.nan

    # preparation ----------------------------------------------------------------------------------------
    def _prepare(self) -> None:
        bench, p = self.bench, self.protocol
        log.info("%s %s: confocal protocol %r, %d points", "resuming" if self.resume_mode else "writing",
                 self.out_path, p.name, p.n_positions)
        bench.galvo.open()
        bench.detector.open()
        problems = []
        for i, spot in enumerate(p.spots_m):
            try:
                bench.galvo.codes_for(spot)
            except (LimitError, InvalidParameterError) as err:
                problems.append(f"point {i} at ({spot[0]:.4f}, {spot[1]:.4f}) m: {err}")
        if problems:
            raise ProtocolFileError(f"protocol {p.name!r} fails the dry run: " + "; ".join(problems[:3])
                                    + (f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""))
        bench.detector.configure(bin_width_s=p.tcspc.bin_width_s, channel=p.tcspc.channel)
        bench.detector.arm()
        self.setup = confocal_setup(bench, p)
        self._first_bin = window_start_bin(bench, p)
        if not bench.galvo.is_armed:
            bench.galvo.arm()
        if self.resume_mode:
            _check_same_window(self.out_path, self.setup)
            self._writer = ScanWriter.open_existing(self.out_path)
        else:
            self._writer = ScanWriter.create(
                self.out_path, self.setup, protocol=p.source, created=now_iso(),
                software_version=nlos_lab.__version__, ground_truth=bench.ground_truth, layout="paired",
                attrs={**bench.provenance, **_identities(bench), **self.file_attrs})

    def _shutdown(self) -> None:
        try:
            if self.bench.galvo.is_open and self.bench.galvo.is_armed:
                self.bench.galvo.disarm()
        except DeviceError:
            pass
        if self._writer is not None:
            self._writer.close()

    # one histogram --------------------------------------------------------------------------------------
    def _histogram(self, i: int) -> TcspcHistogram:
        """Move to point ``i`` and integrate its histogram (a replay: the recorded point ``i``)."""
        bench, tc = self.bench, self.protocol.tcspc
        spot = self.protocol.spots_m[i]
        try:
            bench.galvo.point_at(spot)
        except (LimitError, InvalidParameterError):
            raise
        except DeviceError as err:
            raise _DeviceFault(bench.galvo, DeviceRole.GALVO, err) from err
        if self.settle_s > 0:
            time.sleep(self.settle_s)
        det = bench.detector
        try:
            if det.can_seek:
                det.seek(i)
            hist = det.histogram(tc.dwell_s)
        except CountRateTooHighError as err:      # pile-up or dropped photons: the same point, measured again
            raise _Reject(f"{det.kind}: {err}", RejectReason.COUNT_RATE) from err
        except (LimitError, InvalidParameterError):
            raise
        except DeviceError as err:                # SyncLostError included: the device fault path
            raise _DeviceFault(det, DeviceRole.DETECTOR, err) from err
        self._emit(EventKind.FRAME_ACQUIRED, i, f"histogram of {int(hist.counts.sum())} counts over "
                   f"{hist.dwell_s:g} s, {hist.count_rate_hz:.4g} counts/s", image=hist.counts)
        if hist.count_rate_hz > tc.max_count_rate_hz:
            raise _Reject(f"{det.kind} counted {hist.count_rate_hz:.4g} counts/s, above the protocol's "
                          f"max_count_rate_hz {tc.max_count_rate_hz:.4g} (pile-up distorts the histogram)",
                          RejectReason.COUNT_RATE)
        if hist.counts.size < self._first_bin + tc.n_bins:
            raise SequencerError(
                f"the {det.kind}'s histograms hold {hist.counts.size} bins of {tc.bin_width_s:g} s (one sync period); "
                f"the kept window needs bins {self._first_bin} ... {self._first_bin + tc.n_bins - 1}: lower [tcspc] "
                "bins or direct_gap_s")
        return hist

    def _histogram_with_recovery(self, i: int) -> TcspcHistogram:
        """A histogram at point ``i``; device faults are recovered (reconnect) and count-rate rejects retaken,
        up to ``max_retakes`` times."""
        retries = self.protocol.reference.max_retakes
        for attempt in range(retries + 1):
            try:
                return self._histogram(i)
            except _DeviceFault as fault:
                if attempt == retries:
                    raise fault from None
                self._recover(i, fault)
            except _Reject as rej:
                if attempt == retries:
                    raise _PauseNeeded(f"point {i}: still after {retries} retakes: {rej}", rej.check) from None
                self._emit(EventKind.RETAKE, i, f"retake: {rej}", record=True, reason=rej.check)
        raise AssertionError("unreachable")

    # the reference --------------------------------------------------------------------------------------
    def _measure(self, hist: TcspcHistogram) -> DirectReflection:
        return measure_direct(hist.counts, hist.bin_width_s, self.bench.fwhm_s)

    def _measure_reference(self, why: str) -> None:
        """The direct reflection at point 0 (its time offset and corrected height) from REFERENCE_HISTOGRAMS
        histograms; always point 0, so a resumed scan measures the very reference its first run did."""
        for attempt in range(self.protocol.reference.max_retakes + 1):
            ms = [self._measure(self._histogram_with_recovery(0)) for _ in range(REFERENCE_HISTOGRAMS)]
            if all(m.found and m.photons > 0 for m in ms):
                self._ref_offset_s = float(np.mean([m.delay_s for m in ms])) - float(self._expected_s[0])
                self._ref_photons = float(np.mean([m.photons for m in ms])) / float(self._falloff[0])
                self._emit(EventKind.REFERENCE, 0, f"{why}: direct reflection at point 0, "
                           f"{self._ref_photons * self._falloff[0]:.0f} photons, time offset "
                           f"{self._ref_offset_s * 1e12:.2f} ps", jitter_s=self._ref_offset_s, power=1.0, record=True)
                return
            self._emit(EventKind.REJECTED, 0, f"reference {attempt + 1}: no direct reflection off the wall at point 0",
                       record=True, reason=RejectReason.DIRECT_NOT_FOUND)
        raise _PauseNeeded("no direct reflection off the wall at point 0 (see the last reference events): check "
                           "the laser, the detector's alignment and its input level, then resume",
                           RejectReason.DIRECT_NOT_FOUND)

    def _start_reference(self, first: int) -> bool:
        while True:
            try:
                self._measure_reference(why="reference at the start of the scan")
                return True
            except _PauseNeeded as need:
                self._pause_for(need)
                if not self._gate(first):
                    return False
            except (_DeviceFault, DeviceError) as caught:
                self._pause_for_device(-1, caught)
                if not self._gate(first):
                    return False

    def _pause_for(self, need: _PauseNeeded) -> None:
        if need.check is RejectReason.COUNT_RATE:     # the detector's light level, not a calibration check
            self._request_pause(str(need), PauseCause.DEVICE, device=DeviceRole.DETECTOR, check=need.check)
        else:
            self._request_pause(str(need), PauseCause.CALIBRATION, check=need.check)

    def _pause_for_device(self, i: int, caught: Exception) -> None:
        role, err = (caught.role, caught.error) if isinstance(caught, _DeviceFault) else (None, caught)
        where = f"point {i}" if i >= 0 else "reference"
        self._request_pause(f"{where}: {type(err).__name__}: {err}", PauseCause.DEVICE, device=role)

    # one point ------------------------------------------------------------------------------------------
    def _acquire_position(self, i: int) -> bool:
        """Acquire point ``i`` until its direct reflection passes the reference checks. False: the run stops."""
        pol, tc = self.protocol.reference, self.protocol.tcspc
        self._emit(EventKind.POSITION_STARTED, i, f"point {i + 1}/{self.protocol.n_positions}")
        retakes = 0
        while True:
            try:
                hist = self._histogram_with_recovery(i)
                m = self._measure(hist)
                verdict, check, jitter, power = None, None, math.nan, math.nan
                if not m.found:
                    verdict = "no direct reflection off the wall (no strong first peak) in the histogram"
                    check = RejectReason.DIRECT_NOT_FOUND
                else:
                    jitter = m.delay_s - float(self._expected_s[i])
                    power = m.photons / float(self._falloff[i]) / self._ref_photons
                    drift = jitter - self._ref_offset_s
                    self._emit(EventKind.CALIBRATION, i, f"time offset {jitter * 1e12:+.2f} ps ({drift * 1e12:+.2f} ps "
                               f"from the reference), power {power:.3f}", jitter_s=jitter, power=power)
                    if abs(drift) > pol.jitter_tolerance_s:
                        verdict = (f"direct reflection {drift * 1e12:+.2f} ps from the reference, beyond the tolerance "
                                   f"{pol.jitter_tolerance_s * 1e12:g} ps")
                        check = RejectReason.JITTER
                    elif not abs(power - 1) <= pol.power_tolerance:
                        verdict = f"power {power:.3f} outside 1 ± {pol.power_tolerance:g}"
                        check = RejectReason.POWER
                if verdict is None:
                    image = hist.counts[self._first_bin:self._first_bin + tc.n_bins][None, :]
                    self._writer.write_position(i, image, jitter_s=jitter, power=power)
                    self._written += 1
                    self._emit(EventKind.ACCEPTED, i, f"point {i} written", jitter_s=jitter, power=power, image=image,
                               record=True)
                    return True
                self._emit(EventKind.REJECTED, i, verdict, jitter_s=jitter, power=power, record=True, reason=check)
                retakes += 1
                if retakes > pol.max_retakes:
                    raise _PauseNeeded(f"point {i}: {retakes - 1} retakes did not pass the reference checks "
                                       f"(last: {verdict})", check)
                self._emit(EventKind.RETAKE, i, f"retake {retakes} of point {i}", record=True, reason=check)
            except _PauseNeeded as need:
                self._pause_for(need)
                if not self._gate(i):
                    return False
                retakes = 0
            except (_DeviceFault, DeviceError) as caught:
                self._pause_for_device(i, caught)
                if not self._gate(i):
                    return False
                retakes = 0
