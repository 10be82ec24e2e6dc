"""The bench session: devices, the scan and the live reconstruction, all off the GUI thread.

:class:`BenchSession` is a QObject that lives in the GUI thread. Every operation that talks to a device,
runs the scan or reconstructs runs on a worker thread (``threading``); results come back as Qt signals,
which the window connects with ``Qt.QueuedConnection`` so that its slots run in the GUI thread. The GUI
thread therefore never waits on acquisition or reconstruction.

* device operations (connect, disconnect, status, dry run) run one at a time on a short-lived thread;
* the scan runs :class:`nlos_lab.acquisition.sequencer.ScanRunner` on its own thread (``stop_when_paused=False``:
  a paused scan waits in its thread for :meth:`resume` or :meth:`abort`);
* :class:`nlos_lab.reconstruct.live.LiveReconstruction` owns the reconstruction worker thread; its snapshots are
  re-emitted as :attr:`BenchSession.snapshot`.

A confocal bench (the GD-2 and a time-resolved detector, :class:`nlos_lab.acquisition.confocal.ConfocalBench`)
runs confocal protocols with :class:`nlos_lab.acquisition.confocal.ConfocalRunner` on the same scan thread; its
live picture is :class:`nlos_lab.ui.confocal_live.RowReconstruction` (redone as rows complete), whose snapshots
are :attr:`BenchSession.snapshot` too, and each histogram's rate meters are :attr:`BenchSession.rates`.

What opens a bench (simulated rig, real devices) is handed in as :class:`BenchOpeners` by the composition root
(``nlos_lab.app``): the window knows benches only through :class:`nlos_lab.acquisition.sequencer.Bench`.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from nlos_lab.ui.errors import ErrorReport, describe_error
from PySide6.QtCore import QObject, Signal

from nlos_lab.acquisition.events import DeviceRole, EventKind, ScanEvent
from nlos_lab.acquisition.protocols import Protocol
from nlos_lab.acquisition.sequencer import Bench, ScanOutcome, ScanRunner, dry_run
from nlos_lab.errors import DeviceError, InvalidParameterError, NlosLabError, ScanFileError, SequencerError
from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED
from nlos_lab.scenes import SCENES as _SCENE_FACTORIES

SCENES = tuple(_SCENE_FACTORIES)
BACKGROUND_NICE = 10


def background_priority() -> None:
    """Lower the calling worker thread's CPU priority (Linux: per-thread nice +10), so that the GUI thread
    wins the CPU when both want it. Threads it starts (the live reconstruction, numba's OpenMP team, the
    simulated devices' servers) inherit the lower priority. Elsewhere (where nice is per process) a no-op."""
    if not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + BACKGROUND_NICE))
    except OSError:
        pass


def _no_camera_route() -> str:
    return ""


@dataclass(frozen=True)
class BenchOpeners:
    """How the window opens benches; the composition root (``nlos_lab.app``) builds it.

    * ``open_bench(spec)``: the bench a spec of :mod:`nlos_lab.acquisition.bench_spec` describes, devices not
      yet opened: a ``SimRigSpec`` (the simulated rig), a ``RealBenchSpec`` (real devices: a camera, or with
      ``tcspc`` a time-resolved detector), a ``SimConfocalSpec`` (the simulated GD-2 and a detector by address);
    * ``open_sim_bench_to_resume(scan_path)``: the simulated rig a partial scan file was started on;
    * ``camera_route()``: a note on how a real bench's camera is reached when not directly by its address
      (e.g. through the bridge of a simulated rig served on its own), or "".
    """

    open_bench: Callable[..., Bench]
    open_sim_bench_to_resume: Callable[[Path], Bench]
    camera_route: Callable[[], str] = _no_camera_route


@dataclass(frozen=True)
class DeviceInfo:
    """What the devices panel shows about a connected bench."""

    mode: str                  # "sim" | "real"
    galvo_address: str
    galvo_identity: str
    camera_address: str        # a confocal bench: the detector's address
    camera_identity: str       # a confocal bench: the detector's identity
    n_pixels: int              # a confocal bench: 0
    n_bins: int                # a confocal bench: 0
    scene: str = ""            # simulated rig only
    notes: tuple[str, ...] = ()
    confocal: bool = False     # a time-resolved detector instead of the camera: runs confocal protocols
    n_channels: int = 0        # a confocal bench: the detector's input channels

    @property
    def sensor(self) -> str:
        """What looks at the wall: "detector" on a confocal bench, else "camera"."""
        return "detector" if self.confocal else "camera"


@dataclass(frozen=True)
class DeviceStatus:
    galvo_ok: bool
    galvo_text: str
    camera_ok: bool
    camera_text: str


@dataclass
class ScanInfo:
    """A scan that has started: what the views need to place images and spots."""

    runner: ScanRunner
    protocol: Protocol
    out_path: Path
    setup: object = None                 # the scan's Setup, once the runner has prepared it
    calibration_spot: object = None
    extra: dict = field(default_factory=dict)


def _identity_text(dev) -> str:
    ident = dev.identity
    return f"{ident.model}, serial {ident.serial}, firmware {ident.firmware}"


class BenchSession(QObject):
    """Owns the bench, the scan thread and the live reconstruction; talks to the window by signals."""

    connected = Signal(object)           # DeviceInfo
    disconnected = Signal()
    status_read = Signal(object)         # DeviceStatus
    error = Signal(object)               # ErrorReport
    dry_run_done = Signal(object)        # nlos_lab.acquisition.sequencer.DryRunReport
    busy_changed = Signal(bool)          # a device operation is running
    scan_started = Signal(object)        # ScanInfo (setup filled in)
    scan_event = Signal(object)          # ScanEvent
    scan_finished = Signal(object)       # ScanOutcome, or None when the run crashed (error emitted first)
    snapshot = Signal(object)            # nlos_lab.reconstruct.live.LiveSnapshot, or a confocal RowSnapshot
    rates = Signal(object)               # TcspcRates read after each histogram of a confocal scan
    devices_back = Signal(object)        # tuple of DeviceRole: reconnect_devices found them all again

    def __init__(self, openers: BenchOpeners, parent=None):
        super().__init__(parent)
        self.openers = openers
        self.bench: Bench | None = None
        self.info: DeviceInfo | None = None
        self.seed = 0
        self.scan: ScanInfo | None = None
        self.live = None
        self.live_params = None
        self.live_min_interval_s = 0.5
        self._device_thread: threading.Thread | None = None
        self._scan_thread: threading.Thread | None = None
        # set in the GUI thread when work starts, cleared by the worker just before its last signal, so
        # the slots of that signal already see the session idle
        self._device_active = False
        self._scan_active = False

    # state ----------------------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self.bench is not None

    @property
    def is_confocal(self) -> bool:
        """The connected bench has a time-resolved detector (it runs confocal protocols)."""
        return self.info is not None and self.info.confocal

    @property
    def device_busy(self) -> bool:
        return self._device_active

    @property
    def scan_running(self) -> bool:
        return self._scan_active

    def _device_task(self, title: str, fn) -> bool:
        """Run ``fn`` on a device thread; its exceptions become :attr:`error` reports. False if busy."""
        if self.device_busy:
            self.error.emit(ErrorReport(title, "another device operation is still running",
                                        "Wait for it to finish, then try again."))
            return False

        def work():
            background_priority()
            try:
                fn()
            except BaseException as err:  # noqa: BLE001 - shown in the window, never raised into Qt
                self.error.emit(describe_error(err, title))
            finally:
                self._device_active = False
                self.busy_changed.emit(False)

        self._device_active = True
        self.busy_changed.emit(True)
        self._device_thread = threading.Thread(target=work, name=f"ui-{title}", daemon=True)
        self._device_thread.start()
        return True

    def wait_idle(self, timeout_s: float = 30.0) -> None:
        """Join the worker threads (used when the window closes)."""
        for t in (self._device_thread, self._scan_thread):
            if t is not None and t is not threading.current_thread():
                t.join(timeout_s)

    # devices --------------------------------------------------------------------------------------------
    def connect_sim(self, scene: str = DEFAULT_SCENE, seed: int = DEFAULT_SEED, realistic_timing: bool = False) -> bool:
        """Start the simulated rig and open the real drivers on it."""
        if scene not in SCENES and not scene.lower().endswith((".obj", ".ply")):   # a protocol may name a mesh
            self.error.emit(describe_error(InvalidParameterError(
                f"unknown scene {scene!r}; choose one of {', '.join(SCENES)} (or an .obj/.ply mesh)"),
                "Connect failed"))
            return False

        def work():
            from nlos_lab.acquisition.bench_spec import SimRigSpec

            bench = self.openers.open_bench(SimRigSpec(scene, seed=seed, realistic_timing=realistic_timing))
            self._open_sim(bench, scene, seed)

        return self._device_task("Connect failed", work)

    def connect_sim_to_resume(self, scan_path) -> bool:
        """Start the simulated rig a partial scan file was started on (its recorded scene, seed and rig, as
        ``nlos-lab scan --resume FILE --sim`` does) and open the real drivers on it."""

        def work():
            from nlos_lab.acquisition.sequencer import read_resume_info

            settings = read_resume_info(scan_path).sim_settings()
            bench = self.openers.open_sim_bench_to_resume(scan_path)
            self._open_sim(bench, settings["scene"], settings["seed"])

        return self._device_task("Connect failed", work)

    def _open_sim(self, bench, scene: str, seed: int) -> None:
        try:
            bench.galvo.open()
            bench.camera.open()
            info = DeviceInfo("sim", f"{bench.galvo_pty} (simulated GD-2)", _identity_text(bench.galvo),
                              "pyusb backend (simulated SC-1)", _identity_text(bench.camera),
                              bench.camera.n_pixels, bench.camera.n_bins, scene=scene)
        except BaseException:
            bench.close()
            raise
        self._set_bench(bench, info, seed)

    def connect_real(self, galvo_port: str, camera_address: str, geometry_source: str = "") -> bool:
        """Open the GD-2 on ``galvo_port`` and the SC-1 at ``camera_address`` ("VID:PID[:SERIAL]").

        The bench geometry (origins, wall pixels, calibration spot, time origin) comes from
        ``geometry_source``: a bench description (``.toml``, as ``nlos-lab scan --bench`` takes) or an
        earlier scan file of this bench. Without one the connection is refused: the devices cannot tell
        where the wall pixels are, and the paper's nominal bench would put a real scene in the wrong place.
        With ``$NLOS_SC1_SIM=HOST:PORT`` set, the camera is the one served by ``nlos-lab sim-devices`` (as
        for the other commands).
        """
        galvo_port, camera_address = galvo_port.strip(), camera_address.strip()
        geometry_source = geometry_source.strip()
        missing = [n for n, v in (("the galvo port", galvo_port), ("the camera VID:PID", camera_address),
                                  ("a bench geometry file (a bench description .toml or an earlier scan file of "
                                   "this bench; the paper's nominal geometry is not assumed for real devices)",
                                   geometry_source)) if not v]
        if missing:
            self.error.emit(describe_error(InvalidParameterError(f"a real bench needs {' and '.join(missing)}"),
                                           "Connect failed"))
            return False

        def work():
            as_toml = geometry_source.lower().endswith(".toml")
            from nlos_lab.acquisition.bench_spec import RealBenchSpec

            bench = self.openers.open_bench(RealBenchSpec(galvo=galvo_port, camera=camera_address,
                                                          bench_file=geometry_source if as_toml else None,
                                                          geometry_scan=None if as_toml else geometry_source))
            notes = [f"bench geometry from {geometry_source}"]
            route = self.openers.camera_route()
            if route:
                notes.insert(0, route)
            try:
                bench.galvo.open()
                bench.camera.open()
                camera = bench.camera
                info = DeviceInfo("real", galvo_port, _identity_text(bench.galvo), camera_address,
                                  _identity_text(camera), camera.n_pixels, camera.n_bins, notes=tuple(notes))
            except BaseException:
                bench.close()
                raise
            self._set_bench(bench, info, 0)

        return self._device_task("Connect failed", work)

    def connect_confocal(self, detector: str, *, sim: bool = True, galvo_port: str = "", geometry_source: str = "",
                         scene: str = "") -> bool:
        """Open a confocal bench: the time-resolved detector at ``detector`` (``picoquant:SERIAL`` or
        ``ptu:PATH``, a recording replayed through snAPI's file device) and, with ``sim``, the simulated GD-2 as
        its scanner (``scene``: the scene the recording shows, recorded in the scan file); else the real GD-2 at
        ``galvo_port`` and the bench geometry (the scanner, the time origin) from ``geometry_source`` (a bench
        description ``.toml`` or an earlier scan file of this bench)."""
        from nlos_lab.acquisition.bench_spec import RealBenchSpec, SimConfocalSpec, check_tcspc_address

        detector, galvo_port, geometry_source = detector.strip(), galvo_port.strip(), geometry_source.strip()
        try:
            check_tcspc_address(detector, "the detector address")
            missing = [n for n, v in (("the galvo port", galvo_port),
                                      ("a bench geometry file (a bench description .toml or an earlier scan file of "
                                       "this bench; the scanner's place and the time origin are not assumed for real "
                                       "devices)", geometry_source)) if not v]
            if not sim and missing:
                raise InvalidParameterError(f"a real confocal bench needs {' and '.join(missing)}")
        except InvalidParameterError as err:
            self.error.emit(describe_error(err, "Connect failed"))
            return False

        def work():
            if sim:
                bench = self.openers.open_bench(SimConfocalSpec(detector, scene=scene))
                galvo_address, notes = f"{bench.galvo.port} (simulated GD-2)", ()
            else:
                as_toml = geometry_source.lower().endswith(".toml")
                bench = self.openers.open_bench(RealBenchSpec(
                    galvo=galvo_port, tcspc=detector, bench_file=geometry_source if as_toml else None,
                    geometry_scan=None if as_toml else geometry_source))
                galvo_address, notes = galvo_port, (f"bench geometry from {geometry_source}",)
            try:
                bench.galvo.open()
                bench.detector.open()
                info = DeviceInfo("sim" if sim else "real", galvo_address, _identity_text(bench.galvo), detector,
                                  _identity_text(bench.detector), 0, 0, scene=scene, notes=notes, confocal=True,
                                  n_channels=bench.detector.n_channels)
            except BaseException:
                bench.close()
                raise
            self._set_bench(bench, info, 0)

        return self._device_task("Connect failed", work)

    def _set_bench(self, bench: Bench, info: DeviceInfo, seed: int) -> None:
        self.bench, self.info, self.seed = bench, info, seed
        self.connected.emit(info)
        self._read_status(bench)

    def disconnect_bench(self) -> bool:
        if self.scan_running:
            self.error.emit(ErrorReport("Disconnect refused", "a scan is running",
                                        "Abort the scan (recorded positions stay in the file), then disconnect."))
            return False
        bench = self.bench
        if bench is None:
            return False

        def work():
            self.bench, self.info = None, None
            try:
                bench.close()
            finally:
                self.disconnected.emit()

        return self._device_task("Disconnect failed", work)

    def refresh_status(self) -> bool:
        if self.bench is None or self.scan_running:
            return False
        bench = self.bench
        return self._device_task("Status read failed", lambda: self._read_status(bench))

    def _read_status(self, bench: Bench) -> None:
        try:
            g = bench.galvo.status()
            galvo_ok = g.ok
            galvo_text = ("armed" if g.armed else "disarmed") + (
                f"; faults: {', '.join(g.faults)}" if g.faults else "; no faults")
        except DeviceError as err:
            galvo_ok, galvo_text = False, f"{type(err).__name__}: {err}"
        try:
            if hasattr(bench, "detector"):          # a confocal bench: the time-resolved detector
                d = bench.detector.status()
                camera_ok = d.state not in ("closed", "disconnected") and not d.last_warnings
                camera_text = f"{d.state}, {d.histograms_taken} histograms" + (
                    f"; warnings: {', '.join(w.value for w in d.last_warnings)}" if d.last_warnings
                    else "; no warnings")
            else:
                c = bench.camera.status()
                camera_ok = c.state != "error" and c.last_error == 0
                camera_text = f"{c.state}, {c.temperature_c:.1f} °C" + (
                    f"; last error: {c.last_error_text}" if c.last_error else "; no errors")
        except DeviceError as err:
            camera_ok, camera_text = False, f"{type(err).__name__}: {err}"
        self.status_read.emit(DeviceStatus(galvo_ok, galvo_text, camera_ok, camera_text))

    def reconnect_devices(self, roles) -> bool:
        """Reconnect the devices ``roles`` (DeviceRole values) on a device thread; :attr:`devices_back` when all
        answer again, an ``error`` titled "Reconnect failed" when one does not."""
        bench = self.bench
        if bench is None or self.scan_running:
            return False
        roles = tuple(DeviceRole(r) for r in roles)

        def work():
            for role in roles:
                if role == DeviceRole.GALVO:
                    bench.galvo.reconnect()
                else:
                    (bench.detector if role == DeviceRole.DETECTOR else bench.camera).reconnect()
            self.devices_back.emit(roles)

        return self._device_task("Reconnect failed", work)

    def dry_run(self, protocol: Protocol) -> bool:
        if self.bench is None:
            self.error.emit(ErrorReport("Dry run needs devices", "no bench is connected",
                                        "Connect the simulated rig or the real devices first."))
            return False
        bench = self.bench
        return self._device_task("Dry run failed", lambda: self.dry_run_done.emit(dry_run(protocol, bench)))

    # the scan -------------------------------------------------------------------------------------------
    def start_scan(self, protocol: Protocol | None, out_path, *, settle_s: float = 0.0, live: bool = True,
                   resume: bool = False) -> bool:
        """Start ``protocol`` into the new file ``out_path`` on the scan thread; with ``resume``, finish the
        partial scan file ``out_path`` with the protocol stored in it (``protocol`` None), as
        ``nlos-lab scan --resume`` does."""
        out_path = Path(out_path)
        title = "Scan not resumed" if resume else "Scan not started"
        try:
            if self.bench is None:
                raise SequencerError("no bench is connected: connect the simulated rig or the real devices first")
            if self.scan_running:
                raise SequencerError("a scan is already running")
            if self.device_busy:
                raise SequencerError("a device operation is still running; wait for it to finish")
            if resume and not out_path.is_file():
                raise ScanFileError(f"{out_path} does not exist; pick the partial scan file to finish")
            if not resume and out_path.exists():
                raise ScanFileError(f"{out_path} already exists; the GUI never overwrites a scan (pick another "
                                    "output file, or finish a partial scan with File → Resume partial scan)")
            if not out_path.parent.is_dir():
                raise ScanFileError(f"the output folder {out_path.parent} does not exist")
            if not settle_s >= 0:
                raise InvalidParameterError(f"settle time must be >= 0 s, got {settle_s!r}")
            if self.is_confocal:
                from nlos_lab.acquisition.confocal import ConfocalRunner

                runner = ConfocalRunner(protocol, self.bench, out_path, resume=resume, on_event=None,
                                        stop_when_paused=False, settle_s=settle_s)
            else:
                attrs = {"simulation_seed": self.seed} if self.info is not None and self.info.mode == "sim" else {}
                runner = ScanRunner(protocol, self.bench, out_path, resume=resume, on_event=None,
                                    stop_when_paused=False, settle_s=settle_s, file_attrs=attrs)
        except BaseException as err:  # noqa: BLE001 - shown in the window
            self.error.emit(describe_error(err, title))
            return False
        info = ScanInfo(runner, runner.protocol, out_path,
                        calibration_spot=getattr(self.bench, "calibration_spot", None))
        info.extra["resume"] = resume
        if resume and self.is_confocal and live:
            try:    # read before the runner opens the file to write: the live picture starts from its rows
                from nlos_lab.io.scanfile import read_scan

                info.extra["done"] = read_scan(out_path)
            except NlosLabError:
                pass                              # the runner refuses the file with its own words
        runner.on_event = lambda ev: self._on_scan_event(info, ev, live)
        self.scan = info
        self._scan_active = True
        self._scan_thread = threading.Thread(target=self._run_scan, args=(info,), name="ui-scan", daemon=True)
        self._scan_thread.start()
        return True

    def _run_scan(self, info: ScanInfo) -> None:
        """The scan thread: run, then finish the live reconstruction, then report."""
        outcome: ScanOutcome | None = None
        background_priority()
        try:
            outcome = info.runner.run()
        except BaseException as err:  # noqa: BLE001 - a bug in the run; the file is closed by the runner
            self.error.emit(describe_error(err, "Scan stopped", data_note=(
                f"Positions recorded so far are safe in {info.out_path}.")))
        finally:
            live, self.live = self.live, None
            if live is not None:
                live.close()
                if live.error is not None:
                    self.error.emit(describe_error(live.error, "Live reconstruction failed",
                                                   data_note="The scan file is not affected."))
            self._scan_active = False
            self.scan_finished.emit(outcome)

    def _on_scan_event(self, info: ScanInfo, ev: ScanEvent, live: bool) -> None:
        """Called on the scan thread for every event of the runner."""
        if ev.kind == EventKind.STARTED:
            info.setup = info.runner.setup
            if live:
                self._start_live(info)
            self.scan_started.emit(info)
        elif ev.kind == EventKind.FRAME_ACQUIRED and self.is_confocal:
            self._read_rates()
        elif ev.kind == EventKind.ACCEPTED and self.live is not None:
            try:
                if self.is_confocal:
                    self.live.add(ev.position, ev.image, ev.jitter_s, ev.power)
                else:
                    self.live.submit(ev.position, info.runner.corrected_frame(ev.image, ev.power), ev.jitter_s)
            except BaseException as err:  # noqa: BLE001 - the scan goes on without the live view
                self.error.emit(describe_error(err, "Live reconstruction stopped",
                                               data_note="The scan goes on; its file is not affected."))
                self.live = None
        self.scan_event.emit(ev)

    def _read_rates(self) -> None:
        """The detector's rate meters after a histogram (on the scan thread, between two dwells)."""
        try:
            self.rates.emit(self.bench.detector.count_rates())
        except DeviceError:
            pass        # the runner meets the same fault on its next histogram, and reports it

    def _start_live(self, info: ScanInfo) -> None:
        from nlos_lab.reconstruct.live import LiveReconstruction

        setup = info.setup
        if self.is_confocal:
            from nlos_lab.ui.confocal_live import RowReconstruction

            def failed(err):
                self.error.emit(describe_error(err, "Live reconstruction stopped",
                                               data_note="The scan goes on; its file is not affected."))

            self.live = RowReconstruction(setup, info.protocol.points, on_snapshot=self.snapshot.emit,
                                          on_error=failed, thread_setup=background_priority)
            done = info.extra.get("done")         # the points a resumed file held already
            if done is not None:
                for i in map(int, done.acquired.nonzero()[0]):
                    self.live.images[i] = done.images[i]
                    self.live.acquired[i] = True
                    self.live.jitter_s[i], self.live.power[i] = done.jitter_s[i], done.power[i]
            return
        try:
            self.live = LiveReconstruction(setup, usable_pixels=info.calibration_spot.pixel_mask(setup.n_pixels),
                                           params=self.live_params, on_snapshot=self.snapshot.emit,
                                           min_interval_s=self.live_min_interval_s)
        except BaseException as err:  # noqa: BLE001 - the scan goes on without the live view
            self.live = None
            self.error.emit(describe_error(err, "Live reconstruction unavailable",
                                           data_note="The scan goes on; its file is not affected."))

    def pause(self) -> None:
        if self.scan is not None and self.scan_running:
            self.scan.runner.pause("paused by the operator")

    def resume(self) -> None:
        if self.scan is not None and self.scan_running:
            self.scan.runner.resume()

    def abort(self) -> None:
        if self.scan is not None and self.scan_running:
            self.scan.runner.abort()

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Abort a running scan, wait for the threads and close the bench (the window is closing)."""
        self.abort()
        self.wait_idle(timeout_s)
        if self.bench is not None:
            bench, self.bench = self.bench, None
            bench.close()
