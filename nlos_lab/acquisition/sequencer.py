"""The scan sequencer: runs a protocol on a bench (galvo + streak camera) into a crash-safe scan file.

For every laser position: move, settle, acquire, then check the calibration spot against the
reference (the paper's Methods):

- spot not found or moved on the wall (pointing shift) → discard the frame, re-calibrate, retake;
- jitter and power within tolerance → accept, record both for correction on read;
- jitter or power beyond tolerance → discard, retake; a second failure in a row re-calibrates first;
- a device error → reconnect the device and retake;
- more than ``max_retakes`` retakes of one position → pause with the reason (resume retries it).

Each accepted position is written and flushed before the next move, so a reader can follow live
(SWMR) and a killed process leaves a valid partial file that ``resume`` completes. Every reference,
rejection, retake and fault goes to ``/calibration/events`` with its reason, and to ``on_event`` as a
:class:`~nlos_lab.acquisition.events.ScanEvent` whose fields (kind, device, failed check, pause cause) say
what a listener needs; its message is the reason's text, for a person.

Pause, resume and abort act between positions and may be called from any thread. The core names
no concrete device: ``Bench`` holds device interfaces from :mod:`nlos_lab.acquisition.devices`.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import nlos_lab
from nlos_lab.acquisition.calibration import SpotMeasurement, measure_spot
from nlos_lab.acquisition.devices import GalvoScanner, StreakCamera
from nlos_lab.acquisition.events import (  # noqa: F401 - ScanEvent and the enums are imported from here too
    DeviceRole,
    EventKind,
    PauseCause,
    RejectReason,
    ScanEvent,
    ScanState,
    now_iso,
)
from nlos_lab.acquisition.limits import camera_limits_for_model
from nlos_lab.acquisition.protocols import Protocol, parse_protocol
from nlos_lab.errors import (
    DeviceError,
    InvalidParameterError,
    LimitError,
    ProtocolFileError,
    SequencerError,
)
from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED, Setup, TimeWindow
from nlos_lab.io.scanfile import ScanWriter
from nlos_lab.scan import EVENT_DTYPE, CalibrationSpot, FrameCorrection, GroundTruth

log = logging.getLogger(__name__)

_LOG_LEVELS = {EventKind.FRAME_ACQUIRED: logging.DEBUG, EventKind.CALIBRATION: logging.DEBUG}
"""The level each event is logged at; the others, faults and failures included, at INFO: every event also goes
to ``on_event``, and the face that started the scan shows the ones that matter (a WARNING would show them
twice on the command line's stderr)."""

REFERENCE_FRAMES = 3
MIN_SPOT_TO_CAMERA_LINE_M = 0.01


class ClosesItsDevices:
    """A bench's life cycle: closing it closes each device (a device that fails to close is already gone), then
    runs its ``close_hooks`` (a list field of the bench) in reverse order: the simulators and transports behind
    the devices."""

    def devices(self) -> tuple:
        raise NotImplementedError

    def close(self) -> None:
        for dev in self.devices():
            try:
                dev.close()
            except DeviceError:
                pass
        for hook in reversed(self.close_hooks):
            hook()
        self.close_hooks.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class Bench(ClosesItsDevices):
    """What a scan runs on.

    geometry: the visible geometry (origins, wall pixels, wall normal); its laser spots and time window
        are replaced by the protocol's spots and the camera's sweep.
    time_origin_s: arrival time (since the pulse left the laser origin) at which the sweep opens with
        zero trigger delay (cable and trigger delays of the bench, measured once).
    calibration_spot: where the calibration spot lands (pixel, half width) and its nominal arrival time;
        the reference measured at the start of a scan supplies the intensity.
    """

    galvo: GalvoScanner
    camera: StreakCamera
    geometry: Setup
    time_origin_s: float
    calibration_spot: CalibrationSpot
    dark_counts_per_bin: float | None = None
    ground_truth: GroundTruth | None = None
    close_hooks: list[Callable[[], None]] = field(default_factory=list)
    provenance: dict = field(default_factory=dict)
    """What made this bench's data, recorded as top-level attributes of every scan file it starts and
    compared when it resumes one (a file is finished only on the bench it was started on): for the
    simulated rig ``simulation_scene`` (the scene name or mesh path), ``simulation_seed`` and
    ``simulation_rig`` (JSON: pixels, time rows, noise model); empty for a real bench."""

    def devices(self) -> tuple:
        return self.galvo, self.camera


@dataclass(frozen=True)
class DryRunReport:
    positions: int
    codes: list[tuple[int, int]]
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class ScanOutcome:
    path: Path
    state: ScanState              # DONE | PAUSED | ABORTED | FAILED
    acquired: int
    positions: int
    events: list[ScanEvent]
    reason: str = ""
    error: Exception | None = None      # what failed a FAILED scan (the device's own error for a fault)


PROVENANCE_KEYS = ("simulation_scene", "simulation_seed", "simulation_rig", "simulation_tcspc")
SIMULATE_PROTOCOL_MARK = "# simulated scan"
"""How the protocol text that ``nlos-lab simulate`` stores begins (it renders whole scans, never resumed)."""


@dataclass(frozen=True)
class ResumeInfo:
    """What a partial scan file says about how it was started (see :func:`read_resume_info`)."""

    path: Path
    protocol: Protocol
    acquired: int
    positions: int
    provenance: dict
    """The recorded :attr:`Bench.provenance` keys (files written before they were recorded may lack some)."""
    ground_truth_scene: str | None
    """The ``/ground_truth`` scene name: only simulated scans carry one."""
    geometry: dict

    @property
    def simulated(self) -> bool:
        return self.ground_truth_scene is not None or "simulation_scene" in self.provenance

    def sim_settings(self) -> dict:
        """How to rebuild the simulated rig this file was started on: ``scene``, ``seed`` and the rig's
        ``n_pixels``, ``n_bins``, ``noise`` (a dict of NoiseModel fields, or None: the default). Files that
        predate the recorded provenance fall back to the ground truth's scene, the stored seed (else 0) and
        the rig's defaults; the geometry check of the resume still refuses a rig that differs."""
        rec = self.provenance
        scene = rec.get("simulation_scene") or self.ground_truth_scene or self.protocol.scene or DEFAULT_SCENE
        rig = rec.get("simulation_rig", {})
        return {"scene": scene, "seed": int(rec.get("simulation_seed", DEFAULT_SEED)),
                "n_pixels": int(rig.get("n_pixels", self.geometry["n_pixels"])),
                "n_bins": int(rig.get("n_bins", self.geometry["n_bins"])), "noise": rig.get("noise")}

    def describe(self) -> str:
        if not self.simulated:
            return "recorded on a real bench"
        st = self.sim_settings()
        return f"simulated rig, scene {st['scene']!r}, seed {st['seed']}"


def _text_attr(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _provenance_value(key: str, value):
    if key == "simulation_seed":
        return int(value)
    if key == "simulation_rig":
        return json.loads(_text_attr(value))
    return _text_attr(value)


def read_resume_info(path) -> ResumeInfo:
    """Read what is needed to finish the partial scan file ``path``; refuses, with the reason, files that
    cannot be resumed (written by ``nlos-lab simulate``, converted or scripted files without a scan protocol,
    a stored protocol that does not match the file)."""
    from nlos_lab.io.scanfile import open_scan_file

    path = Path(path)
    with open_scan_file(path) as h5:
        text = _text_attr(h5.attrs.get("protocol", ""))
        camera_model = _text_attr(h5.attrs.get("camera_model", ""))
        if text.startswith(SIMULATE_PROTOCOL_MARK):
            raise SequencerError(f"{path} was written by `nlos-lab simulate`, not by a scan, and cannot be resumed "
                                 "(simulate renders every position at once; run it again for another scan)")
        if not text.strip():
            raise SequencerError(f"{path} records no scan protocol (it was converted or written by a script, not by "
                                 "`nlos-lab scan`), so it cannot be resumed")
        try:
            acquired = np.asarray(h5["streak/acquired"][()], dtype=bool).reshape(-1)
            geo = h5["geometry"]
            geometry = {"n_pixels": int(h5["streak/images"].shape[1]), "n_bins": int(h5["streak/images"].shape[2]),
                        "time_start_s": float(h5["streak/time_start"][()]),
                        "time_bin_s": float(h5["streak/time_bin"][()]),
                        "laser_origin": np.asarray(geo["laser_origin"][()], dtype=np.float64),
                        "camera_origin": np.asarray(geo["camera_origin"][()], dtype=np.float64),
                        "wall_pixels": (np.asarray(geo["wall_pixels"][()], dtype=np.float64)
                                        if "wall_pixels" in geo else None)}
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise SequencerError(f"{path} lacks what a resume needs (acquired flags, geometry, time axis): "
                                 f"{err}") from err
        provenance = {}
        for key in PROVENANCE_KEYS:
            if key in h5.attrs:
                try:
                    provenance[key] = _provenance_value(key, h5.attrs[key])
                except (TypeError, ValueError) as err:
                    raise SequencerError(f"{path} has a malformed {key} attribute ({err}); it cannot be resumed "
                                         "on the rig it was started on") from err
        gt_scene = _text_attr(h5["ground_truth"].attrs.get("scene", "")) if "ground_truth" in h5 else None
    # checked against the table of the camera that recorded the file, which accepted these settings
    protocol = parse_protocol(text, origin=f"{path} (stored protocol)",
                              camera_limits=camera_limits_for_model(camera_model))
    if protocol.n_positions != len(acquired):
        raise SequencerError(f"{path} holds {len(acquired)} positions but its stored protocol names "
                             f"{protocol.n_positions}; it cannot be resumed")
    return ResumeInfo(path, protocol, int(acquired.sum()), len(acquired), provenance, gt_scene, geometry)


def _device_identities(bench) -> dict[str, str]:
    """``camera_model``, ``camera_serial``, ``camera_firmware`` and the same for the galvo: which instruments
    recorded the scan, as they named themselves when opened."""
    out = {}
    for kind, device in (("camera", bench.camera), ("galvo", bench.galvo)):
        ident = device.identity
        out.update({f"{kind}_model": str(ident.model), f"{kind}_serial": str(ident.serial),
                    f"{kind}_firmware": str(ident.firmware)})
    return out


def _describe_provenance(key: str, value) -> str:
    if key == "simulation_scene":
        return f"scene {value!r}"
    if key == "simulation_seed":
        return f"seed {value}"
    if key == "simulation_tcspc":
        return f"the detector {value}"
    return f"rig {json.dumps(value, sort_keys=True)}"


def check_same_bench(info: ResumeInfo, bench: Bench) -> None:
    """Refuse, with a one-line reason, to finish ``info``'s file on a bench other than the one it was
    started on (real versus simulated; another scene, seed or rig)."""
    bench_simulated = bench.ground_truth is not None or "simulation_scene" in bench.provenance
    if info.simulated and not bench_simulated:
        raise SequencerError(f"{info.path} was started on the {info.describe()}; finish it on the simulated rig "
                             "(--sim), not on a real bench")
    if not info.simulated and bench_simulated:
        raise SequencerError(f"{info.path} was recorded on a real bench; finishing it on the simulated rig would mix "
                             "simulated and measured positions in one file")
    for key in PROVENANCE_KEYS:
        if key in info.provenance and key in bench.provenance:
            recorded, given = info.provenance[key], _provenance_value(key, bench.provenance[key])
            if recorded != given:
                raise SequencerError(f"{info.path} was started with {_describe_provenance(key, recorded)}; this bench "
                                     f"has {_describe_provenance(key, given)}: resume on the bench the file was "
                                     "started on")
    if (info.ground_truth_scene is not None and bench.ground_truth is not None
            and info.ground_truth_scene != bench.ground_truth.scene):
        raise SequencerError(f"{info.path} holds the scene {info.ground_truth_scene!r}; this bench renders "
                             f"{bench.ground_truth.scene!r}: resume on the scene the file was started with")


def _check_same_setup(info: ResumeInfo, setup: Setup) -> None:
    """The resumed bench must record exactly the geometry and time axis the file was started with."""
    g = info.geometry
    problems = []
    if (setup.n_pixels, setup.n_bins) != (g["n_pixels"], g["n_bins"]):
        problems.append(f"{setup.n_pixels} pixels x {setup.n_bins} bins instead of {g['n_pixels']} x {g['n_bins']}")
    else:
        for name, ours, theirs in (("time start", setup.time_start_s, g["time_start_s"]),
                                   ("time bin", setup.time_bin_s, g["time_bin_s"])):
            if not math.isclose(ours, theirs, rel_tol=1e-9, abs_tol=1e-18):
                problems.append(f"{name} {ours:.6g} s instead of {theirs:.6g} s")
        for name, ours, theirs in (("laser origin", setup.laser_origin, g["laser_origin"]),
                                   ("camera origin", setup.camera_origin, g["camera_origin"]),
                                   ("wall pixels", setup.wall_pixels, g["wall_pixels"])):
            if theirs is not None and not np.allclose(ours, theirs, rtol=0, atol=1e-9):
                problems.append(f"another {name}")
    if problems:
        raise SequencerError(f"this bench does not record what {info.path} was started with ("
                             + "; ".join(problems) + "); resume on the bench the file was started on")


def scan_setup(bench: Bench, protocol: Protocol) -> Setup:
    """The scan's Setup: bench geometry, the protocol's spots and the camera's (linear) time window."""
    t = bench.camera.n_bins
    start = bench.time_origin_s + protocol.camera.trigger_delay_s
    return replace(bench.geometry, laser_spots=protocol.spots_m,
                   window=TimeWindow(start, protocol.camera.time_range_s / t, t))


def dry_run(protocol: Protocol, bench: Bench) -> DryRunReport:
    """Check every position against the galvo's limits and the bench geometry; nothing moves."""
    problems, codes = [], []
    geo = bench.geometry
    half_w, half_h = geo.wall_size_m[0] / 2, geo.wall_size_m[1] / 2
    for i, spot in enumerate(protocol.spots_m):
        where = f"position {i} at ({spot[0]:.4f}, {spot[1]:.4f}) m"
        if abs(spot[0]) > half_w or abs(spot[1]) > half_h:
            problems.append(f"{where} is off the {2 * half_w:.2f} m x {2 * half_h:.2f} m wall")
        d = float(np.min(np.linalg.norm(geo.wall_pixels - spot, axis=1)))
        if d < MIN_SPOT_TO_CAMERA_LINE_M:
            problems.append(f"{where} is {d * 1000:.1f} mm from the camera line: single-bounce light would "
                            f"enter the camera (keep >= {MIN_SPOT_TO_CAMERA_LINE_M * 1000:.0f} mm)")
        try:
            codes.append(bench.galvo.codes_for(spot))
        except LimitError as err:
            problems.append(f"{where} is out of the galvo's reach: {err}")
        except InvalidParameterError as err:
            problems.append(f"{where}: {err}")
    if bench.camera.n_pixels != geo.n_pixels:
        problems.append(f"the camera has {bench.camera.n_pixels} pixels but the bench geometry names "
                        f"{geo.n_pixels} wall pixels")
    return DryRunReport(len(protocol.spots_m), codes, problems)


class RunControl:
    """What every scan runner shares: pause, resume and abort from any thread, the events (to ``on_event``
    and the scan file's record), the run over the positions not yet acquired, and its outcome.

    A runner says how to prepare (open its devices, create or re-open its :class:`ScanWriter` as
    ``self._writer``), measure the reference, acquire one position and shut down; ``self.protocol`` names
    ``n_positions`` and ``name``, ``self.bench.galvo`` is the galvo a reconnect re-arms.
    """

    def __init__(self, out_path, bench, *, resume: bool, on_event: Callable[[ScanEvent], None] | None,
                 stop_when_paused: bool, settle_s: float, file_attrs: dict | None):
        self.file_attrs = dict(file_attrs or {})
        self.out_path = Path(out_path)
        self.bench = bench
        self.settle_s = float(settle_s)
        self.resume_mode = resume
        self.on_event = on_event
        self.stop_when_paused = stop_when_paused
        self.resume_info: ResumeInfo | None = None
        self.events: list[ScanEvent] = []
        self._state = ScanState.IDLE
        self._cond = threading.Condition()
        self._pause_requested = False
        self._abort_requested = False
        self._pause_reason = ""
        self._pause_why: tuple[PauseCause, DeviceRole | None, RejectReason | None] = (PauseCause.OPERATOR, None, None)
        self._writer: ScanWriter | None = None
        self._written = 0

    def _protocol_to_run(self, protocol):
        """The protocol this run follows: ``protocol``, or on resume the file's own, after checking ``protocol``
        (when given) and the bench against what the file records."""
        if self.resume_mode:
            info = read_resume_info(self.out_path)
            if protocol is not None:
                check_same_protocol(protocol, info)
            check_same_bench(info, self.bench)
            self.resume_info = info
            protocol = info.protocol
        if protocol is None:
            raise SequencerError("a protocol is needed to start a scan")
        return protocol

    @property
    def file_broken(self) -> bool:
        """A write to the scan file was refused (disk full): see ScanWriter.broken."""
        return self._writer is not None and self._writer.broken

    # control, from any thread ---------------------------------------------------------------------------
    @property
    def state(self) -> ScanState:
        return self._state

    def pause(self, reason: str = "paused by the operator") -> None:
        self._request_pause(reason, PauseCause.OPERATOR)

    def _request_pause(self, reason: str, cause: PauseCause, device: DeviceRole | None = None,
                       check: RejectReason | None = None) -> None:
        with self._cond:
            self._pause_requested = True
            self._pause_reason = reason
            self._pause_why = (cause, device, check)
            self._cond.notify_all()

    def resume(self) -> None:
        with self._cond:
            self._pause_requested = False
            self._cond.notify_all()

    def abort(self) -> None:
        with self._cond:
            self._abort_requested = True
            self._cond.notify_all()

    # events ---------------------------------------------------------------------------------------------
    def _emit(self, kind: EventKind, position: int, message: str, *, jitter_s=math.nan, power=math.nan,
              image=None, record: bool = False, device: DeviceRole | None = None,
              reason: RejectReason | None = None, cause: PauseCause | None = None) -> None:
        ev = ScanEvent(kind, position, message, jitter_s=float(jitter_s), power=float(power), image=image,
                       device=device, reason=reason, cause=cause)
        log.log(_LOG_LEVELS.get(kind, logging.INFO), "[%s] position %d: %s", kind, position, message)
        self.events.append(ev)
        if record and self._writer is not None:
            self._writer.add_events(np.array([(_record_text(ev.time, 32), position, _record_text(ev.kind, 16),
                                               _record_text(message, 128), ev.jitter_s, ev.power)],
                                             dtype=EVENT_DTYPE))
        if self.on_event is not None:
            self.on_event(ev)

    # the run --------------------------------------------------------------------------------------------
    def run(self) -> ScanOutcome:
        """Run (or resume) the scan in this thread; returns when done, paused (if ``stop_when_paused``),
        aborted or failed. The file is valid and resumable in every case."""
        self._state = ScanState.RUNNING
        try:
            self._prepare()
            todo = [i for i in range(self.protocol.n_positions) if not self._writer.acquired[i]]
            self._emit(EventKind.STARTED, -1, f"{'resuming' if self.resume_mode else 'starting'} "
                       f"{self.protocol.name}: {len(todo)} of {self.protocol.n_positions} positions to acquire")
            if not self._start_reference(todo[0] if todo else -1):
                return self._finish()
            for count, i in enumerate(todo):
                if not self._gate(i):
                    return self._finish()
                self._before_position(count, i)
                if not self._acquire_position(i):
                    return self._finish()
            self._state = ScanState.DONE
            self._emit(EventKind.DONE, -1, f"scan complete: {self.protocol.n_positions} positions", record=True)
            return self._finish()
        except Exception as caught:
            self._state = ScanState.FAILED
            device, err = (caught.role, caught.error) if isinstance(caught, _DeviceFault) else (None, caught)
            reason = f"{type(err).__name__}: {err}"
            try:
                self._emit(EventKind.FAILED, -1, reason, record=True, device=device)
            except Exception:  # noqa: BLE001 - the file may be what failed; the first error matters
                pass
            if isinstance(err, nlos_lab.NlosLabError):
                return self._finish(reason, error=err)
            raise
        finally:
            self._shutdown()

    def _finish(self, reason: str = "", error: Exception | None = None) -> ScanOutcome:
        if self._writer is not None and not self._writer.broken:
            acquired = int(self._writer.acquired.sum())
        else:       # never (re)opened, or a write was refused: what it held plus what was written since
            acquired = (self.resume_info.acquired if self.resume_info is not None else 0) + self._written
        return ScanOutcome(self.out_path, self._state, acquired, self.protocol.n_positions, self.events,
                           reason or self._pause_reason if self._state == ScanState.PAUSED else reason, error)

    def _gate(self, position: int) -> bool:
        """Between positions: honour pause and abort. False: stop the run here."""
        with self._cond:
            if self._abort_requested:
                self._state = ScanState.ABORTED
                self._emit(EventKind.ABORTED, position, "aborted by the operator before this position", record=True)
                return False
            if self._pause_requested:
                self._state = ScanState.PAUSED
                cause, device, check = self._pause_why
                self._emit(EventKind.PAUSED, position, self._pause_reason, record=True, cause=cause, device=device,
                           reason=check)
                if self.stop_when_paused:
                    return False
                while self._pause_requested and not self._abort_requested:
                    self._cond.wait(0.1)
                if self._abort_requested:
                    self._state = ScanState.ABORTED
                    self._emit(EventKind.ABORTED, position, "aborted while paused", record=True)
                    return False
                self._state = ScanState.RUNNING
                self._emit(EventKind.RESUMED, position, "resumed", record=True)
        return True

    def _recover(self, position: int, fault: _DeviceFault) -> None:
        """Reconnect the device that failed, re-arm the galvo, and go on (the frame is retaken)."""
        dev, role, err = fault.device, fault.role, fault.error
        self._emit(EventKind.FAULT, position, f"{dev.kind}: {type(err).__name__}: {err}", record=True, device=role)
        try:
            dev.reconnect()
        except DeviceError as again:
            self._emit(EventKind.FAULT, position, f"reconnect of the {dev.kind} failed: {again}", record=True,
                       device=role)
            return
        if not self.bench.galvo.is_armed:
            try:
                self.bench.galvo.arm()
            except DeviceError as err_arm:
                raise _DeviceFault(self.bench.galvo, DeviceRole.GALVO, err_arm) from err_arm
        self._emit(EventKind.RECONNECTED, position, f"{dev.kind} reconnected; retaking", record=True, device=role)

    def _before_position(self, count: int, position: int) -> None:
        """Called before the ``count``-th position of this run (``position``): a scheduled re-calibration."""


class ScanRunner(RunControl):
    """Runs ``protocol`` on ``bench`` into ``out_path`` (or completes it with ``resume=True``)."""

    def __init__(self, protocol: Protocol | None, bench: Bench, out_path, *, resume: bool = False,
                 on_event: Callable[[ScanEvent], None] | None = None, stop_when_paused: bool = True,
                 settle_s: float = 0.0, file_attrs: dict | None = None):
        super().__init__(out_path, bench, resume=resume, on_event=on_event, stop_when_paused=stop_when_paused,
                         settle_s=settle_s, file_attrs=file_attrs)
        protocol = self._protocol_to_run(protocol)
        if protocol.is_confocal:
            raise SequencerError(f"protocol {protocol.name!r} is a confocal raster; it runs on a bench with a "
                                 "time-resolved detector (ConfocalRunner), not on a streak camera")
        self.protocol = protocol
        self._reference: SpotMeasurement | None = None
        self.setup: Setup | None = None
        self.time_axis_s: np.ndarray | None = None
        self.frame_correction: FrameCorrection | None = None
        """The scan file's correction of its frames (set when the file is created or re-opened)."""

    def corrected_frame(self, image: np.ndarray, power: float) -> np.ndarray:
        """A recorded frame corrected exactly as the scan file's reader corrects it
        (:meth:`nlos_lab.scan.Scan.corrected_image`: background, flat field, power, time axis), with the
        calibration of the file being written (on a resume, the one it was started with)."""
        if self.frame_correction is None:
            raise SequencerError("frames are corrected once the scan has started (its file holds the calibration)")
        return self.frame_correction.apply(image, power)

    def _before_position(self, count: int, position: int) -> None:
        every = self.protocol.calibration.reference_every
        if every and count and count % every == 0:
            self._measure_reference(position, why=f"scheduled re-calibration (every {every} positions)")

    def _prepare(self) -> None:
        bench, p = self.bench, self.protocol
        log.info("%s %s: protocol %r, %d positions", "resuming" if self.resume_mode else "writing", self.out_path,
                 p.name, p.n_positions)
        bench.galvo.open()
        bench.camera.open()
        report = dry_run(p, bench)
        if not report.ok:
            raise ProtocolFileError(f"protocol {p.name!r} fails the dry run: " + "; ".join(report.problems[:3])
                                    + (f" (and {len(report.problems) - 3} more)" if len(report.problems) > 3 else ""))
        bench.camera.configure(**p.camera.as_changes(), shutter_open=True)
        self.setup = scan_setup(bench, p)
        self.time_axis_s = self.setup.time_start_s + np.asarray(bench.camera.time_axis_s(), dtype=np.float64)
        if not bench.galvo.is_armed:
            bench.galvo.arm()
        if self.resume_mode:
            _check_same_setup(self.resume_info, self.setup)
            self._writer = ScanWriter.open_existing(self.out_path)
        else:
            self._writer = ScanWriter.create(
                self.out_path, self.setup, protocol=p.source, created=now_iso(),
                software_version=nlos_lab.__version__, calibration_spot=bench.calibration_spot,
                background=None if bench.dark_counts_per_bin is None else np.full(
                    (self.setup.n_pixels, self.setup.n_bins), bench.dark_counts_per_bin, np.float32),
                time_axis_s=self.time_axis_s, ground_truth=bench.ground_truth,
                attrs={**bench.provenance, **_device_identities(bench), **self.file_attrs})
        self.frame_correction = self._writer.frame_correction()

    def _shutdown(self) -> None:
        try:
            if self.bench.galvo.is_open and self.bench.galvo.is_armed:
                self.bench.galvo.disarm()
        except DeviceError:
            pass
        if self._writer is not None:
            self._writer.close()

    # acquisition ----------------------------------------------------------------------------------------
    def _frame(self, position: int) -> np.ndarray:
        spot = self.protocol.spots_m[position]
        log.debug("position %d: galvo to (%.4f, %.4f) m on the wall", position, spot[0], spot[1])
        try:
            self.bench.galvo.point_at(spot)
        except (LimitError, InvalidParameterError):
            raise
        except DeviceError as err:
            raise _DeviceFault(self.bench.galvo, DeviceRole.GALVO, err) from err
        if self.settle_s > 0:
            time.sleep(self.settle_s)
        try:
            frame = self.bench.camera.acquire(1)[0]
        except (LimitError, InvalidParameterError):
            raise
        except DeviceError as err:
            raise _DeviceFault(self.bench.camera, DeviceRole.CAMERA, err) from err
        self._emit(EventKind.FRAME_ACQUIRED, position, f"frame {frame.index}"
                   + (" (saturated pixels)" if frame.saturated else ""), image=frame.image)
        if frame.missed_trigger:
            raise _Reject("the camera missed a laser trigger during the exposure", RejectReason.MISSED_TRIGGER)
        return np.asarray(frame.image)

    def _measure(self, image: np.ndarray) -> SpotMeasurement:
        return measure_spot(image, self.setup, self.bench.calibration_spot,
                            dark_counts_per_bin=self.bench.dark_counts_per_bin, time_centres_s=self.time_axis_s)

    def _measure_reference(self, position: int, why: str) -> None:
        """Re-calibrate: the spot's pixel and intensity from REFERENCE_FRAMES frames.

        The time reference stays the bench's nominal spot time, so every position's jitter is measured
        against the same origin. A spot that is still off the bench's nominal pixel means the laser
        pointing moved for good: the scan pauses (realign, then resume).
        """
        spot = self.bench.calibration_spot
        tol = self.protocol.calibration.spot_shift_tolerance_px
        for attempt in range(self.protocol.calibration.max_retakes + 1):
            ms = [self._measure(self._frame_with_recovery(position)) for _ in range(REFERENCE_FRAMES)]
            if all(m.found for m in ms):
                pixel = float(np.mean([m.pixel for m in ms]))
                if abs(pixel - spot.pixel) <= tol:
                    self._reference = SpotMeasurement(spot.time_s, float(np.mean([m.counts for m in ms])),
                                                      pixel, True)
                    jit = float(np.mean([m.time_s for m in ms])) - spot.time_s
                    self._emit(EventKind.REFERENCE, position, f"{why}: spot at pixel {pixel:.2f}, "
                               f"{self._reference.counts:.0f} counts, mean offset {jit * 1e12:.2f} ps",
                               jitter_s=jit, power=1.0, record=True)
                    return
                msg = (f"re-calibration {attempt + 1}: calibration spot at pixel {pixel:.2f}, "
                       f"{pixel - spot.pixel:+.2f} px from the bench's pixel {spot.pixel}")
                check = RejectReason.POINTING_SHIFT
            else:
                msg = f"re-calibration {attempt + 1}: calibration spot not found"
                check = RejectReason.SPOT_NOT_FOUND
            self._emit(EventKind.REJECTED, position, msg, record=True, reason=check)
        raise _PauseNeeded("laser pointing or calibration spot is off (see the last re-calibration events); "
                           "realign the calibration spot, then resume", check)

    def _start_reference(self, first: int) -> bool:
        """The reference at the start of the scan. A spot that stays off pauses before position ``first`` (the
        operator realigns, then resumes: the reference is measured again). False: the run stops (paused)."""
        while True:
            try:
                # always at position 0's spot: a resumed scan then measures the very reference the first run did
                self._measure_reference(0, why="reference at the start of the scan")
                return True
            except _PauseNeeded as need:
                self._request_pause(str(need), PauseCause.CALIBRATION, check=need.check)
                if not self._gate(first):
                    return False

    def _frame_with_recovery(self, position: int) -> np.ndarray:
        """A frame at ``position``; device faults are recovered (reconnect) and retaken, bounded."""
        retries = self.protocol.calibration.max_retakes
        for attempt in range(retries + 1):
            try:
                return self._frame(position)
            except _DeviceFault as fault:
                if attempt == retries:
                    raise fault from None      # the device gave up: the caller pauses (or fails) naming it
                self._recover(position, fault)
            except _Reject as rej:
                if attempt == retries:
                    raise _PauseNeeded(str(rej), rej.check) from None
                self._emit(EventKind.RETAKE, position, f"retake: {rej}", record=True, reason=rej.check)
        raise AssertionError("unreachable")

    def _acquire_position(self, i: int) -> bool:
        """Acquire position i until it passes the calibration checks. False: the run stops (paused)."""
        pol = self.protocol.calibration
        self._emit(EventKind.POSITION_STARTED, i, f"position {i + 1}/{self.protocol.n_positions}")
        retakes = 0
        failed_in_row = 0
        while True:
            try:
                image = self._frame_with_recovery(i)
                m = self._measure(image)
                ref = self._reference
                verdict, check, recal = None, None, False
                if not m.found:
                    verdict, check, recal = "calibration spot not found", RejectReason.SPOT_NOT_FOUND, True
                elif abs(m.pixel - ref.pixel) > pol.spot_shift_tolerance_px:
                    verdict = (f"pointing shift: calibration spot moved {m.pixel - ref.pixel:+.2f} px "
                               f"(tolerance {pol.spot_shift_tolerance_px:g} px); frame discarded")
                    check, recal = RejectReason.POINTING_SHIFT, True
                else:
                    jitter, power = m.time_s - ref.time_s, m.counts / ref.counts
                    self._emit(EventKind.CALIBRATION, i, f"jitter {jitter * 1e12:+.2f} ps, power {power:.3f}",
                               jitter_s=jitter, power=power)
                    if abs(jitter) > pol.jitter_tolerance_s:
                        verdict = (f"jitter {jitter * 1e12:+.2f} ps beyond the tolerance "
                                   f"{pol.jitter_tolerance_s * 1e12:g} ps")
                        check = RejectReason.JITTER
                    elif abs(power - 1) > pol.power_tolerance:
                        verdict = f"power {power:.3f} outside 1 ± {pol.power_tolerance:g}"
                        check = RejectReason.POWER
                    if verdict is not None:
                        failed_in_row += 1
                        recal = failed_in_row >= 2
                if verdict is None:
                    self._writer.write_position(i, image, jitter_s=jitter, power=power)
                    self._written += 1
                    self._emit(EventKind.ACCEPTED, i, f"position {i} written", jitter_s=jitter, power=power,
                               image=image, record=True)
                    return True
                self._emit(EventKind.REJECTED, i, verdict, jitter_s=m.time_s - ref.time_s if m.found else math.nan,
                           power=m.counts / ref.counts if m.found else math.nan, record=True, reason=check)
                retakes += 1
                if retakes > pol.max_retakes:
                    raise _PauseNeeded(f"position {i}: {retakes - 1} retakes did not pass the calibration "
                                       f"checks (last: {verdict})", check)
                if recal:
                    self._measure_reference(i, why=f"re-calibration after: {verdict}")
                self._emit(EventKind.RETAKE, i, f"retake {retakes} of position {i}", record=True, reason=check)
            except _PauseNeeded as need:
                self._request_pause(str(need), PauseCause.CALIBRATION, check=need.check)
                if not self._gate(i):
                    return False
                retakes = failed_in_row = 0
            except (_DeviceFault, DeviceError) as caught:
                role, err = (caught.role, caught.error) if isinstance(caught, _DeviceFault) else (None, caught)
                self._request_pause(f"position {i}: {type(err).__name__}: {err}", PauseCause.DEVICE, device=role)
                if not self._gate(i):
                    return False
                retakes = failed_in_row = 0


def _record_text(text: str, n_bytes: int) -> bytes:
    """``text`` for a fixed-size field of the event record: UTF-8, cut to ``n_bytes`` at a character boundary
    (ASCII text is stored exactly as it reads; a sign such as ± would not fit numpy's ASCII conversion)."""
    return str(text).encode()[:n_bytes].decode(errors="ignore").encode()


class _Reject(Exception):
    """A frame that cannot be used (e.g. a missed trigger): retake it. ``check``: which check it failed."""

    def __init__(self, message: str, check: RejectReason):
        super().__init__(message)
        self.check = check


class _PauseNeeded(Exception):
    """The scan cannot go on without the operator: pause with this reason (``check``: the failed check)."""

    def __init__(self, message: str, check: RejectReason | None = None):
        super().__init__(message)
        self.check = check


class _DeviceFault(Exception):
    """A device operation failed: which device (its interface and its role on the bench) and the error."""

    def __init__(self, device, role: DeviceRole, error: DeviceError):
        super().__init__(str(error))
        self.device = device
        self.role = role
        self.error = error


def check_same_protocol(given: Protocol, info: ResumeInfo) -> None:
    """A protocol given with a resume must be the stored one (same spots, camera, calibration and simulated
    scene; its name and output path may differ); otherwise refuse, saying what differs."""
    stored = info.protocol
    same_spots = given.spots_m.shape == stored.spots_m.shape and np.array_equal(given.spots_m, stored.spots_m)
    if given.is_confocal != stored.is_confocal:
        checks = (("kind of scan (confocal or streak)", False),)
    elif given.is_confocal:
        checks = (("scan points", same_spots), ("TCSPC settings", given.tcspc == stored.tcspc),
                  ("reference checks", given.reference == stored.reference),
                  ("simulated scene", given.scene == stored.scene))
    else:
        checks = (("laser spots", same_spots), ("camera settings", given.camera == stored.camera),
                  ("calibration checks", given.calibration == stored.calibration),
                  ("simulated scene", given.scene == stored.scene))
    differs = [what for what, same in checks if not same]
    if differs:
        raise SequencerError(f"the protocol given ({given.name}) conflicts with the one stored in {info.path} "
                             f"({stored.name}): other {', '.join(differs)}; resume with the stored one (leave out "
                             "--protocol)")
