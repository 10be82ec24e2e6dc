"""The bench window: docked panels around the live streak image.

Left: devices, protocol, run control. Centre: the message banner and the live streak image. Right: the
live reconstruction. Bottom: the calibration history and the event log. File menu: open a finished
scan or reconstruction file into the same views. Simulation menu: fault injection on the simulated rig.

Worker threads report through queued signals; the slots here only store data and mark views dirty,
and a timer redraws the dirty views at most ``refresh_ms`` apart, so a burst of frames costs one redraw.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.errors import NlosLabError
from nlos_lab.protocols import Protocol, load_protocol
from ui.errors import ErrorReport, describe_error
from ui.files import FileLoader, LoadedReconstruction, LoadedScan
from ui.panels import Banner, DevicesPanel, EventLog, ProtocolPanel, RunPanel, unique_path
from ui.session import BenchSession, DeviceInfo, ScanInfo
from ui.views import CalibrationView, ReconView, StreakView

Q = QtCore.Qt.ConnectionType.QueuedConnection
DOCK = QtCore.Qt.DockWidgetArea


class MainWindow(QtWidgets.QMainWindow):
    def __init__(self, *, refresh_ms: int = 100, output_dir: Path | None = None):
        super().__init__()
        self.setWindowTitle("nlos-lab bench")
        self.output_dir = Path(output_dir) if output_dir is not None else Path.cwd()
        self.session = BenchSession(self)
        self.loader = FileLoader(self)
        self.protocol: Protocol | None = None
        self.last_outcome = None
        self._scan_info: ScanInfo | None = None
        self._done = 0
        self._active_s = 0.0
        self._running_since: float | None = None

        # views and panels
        self.banner = Banner()
        self.streak = StreakView()
        self.calibration = CalibrationView()
        self.recon = ReconView()
        self.log = EventLog()
        self.devices = DevicesPanel()
        self.protocol_panel = ProtocolPanel()
        self.run_panel = RunPanel()
        central = QtWidgets.QWidget()
        lay = QtWidgets.QVBoxLayout(central)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addWidget(self.banner)
        lay.addWidget(self.streak, 1)
        self.setCentralWidget(central)
        self.docks = {}
        for name, title, widget, area in (
                ("devices", "Devices", self.devices, DOCK.LeftDockWidgetArea),
                ("protocol", "Protocol", self.protocol_panel, DOCK.LeftDockWidgetArea),
                ("run", "Run control", self.run_panel, DOCK.LeftDockWidgetArea),
                ("recon", "Live reconstruction", self.recon, DOCK.RightDockWidgetArea),
                ("calibration", "Calibration history", self.calibration, DOCK.BottomDockWidgetArea),
                ("log", "Event log", self.log, DOCK.BottomDockWidgetArea)):
            dock = QtWidgets.QDockWidget(title, self)
            dock.setObjectName(f"dock-{name}")
            dock.setWidget(widget)
            dock.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable
                             | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetFloatable
                             | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetClosable)
            self.addDockWidget(area, dock)
            self.docks[name] = dock
        self.splitDockWidget(self.docks["calibration"], self.docks["log"], QtCore.Qt.Orientation.Horizontal)
        self._build_menus()
        self.statusBar().showMessage("not connected")

        # wiring: panels -> window, session/loader (worker threads) -> window, always queued
        self.devices.connect_sim.connect(self.connect_sim)
        self.devices.connect_real.connect(self.connect_real)
        self.devices.disconnect_requested.connect(self.session.disconnect_bench)
        self.devices.refresh_requested.connect(self.session.refresh_status)
        self.protocol_panel.load_requested.connect(self.load_protocol)
        self.protocol_panel.dry_run_requested.connect(self._dry_run)
        self.run_panel.start_requested.connect(self.start_scan)
        self.run_panel.pause_requested.connect(self._pause)
        self.run_panel.resume_requested.connect(self._resume)
        self.run_panel.abort_requested.connect(self._abort)
        s = self.session
        s.connected.connect(self._on_connected, Q)
        s.disconnected.connect(self._on_disconnected, Q)
        s.status_read.connect(self.devices.set_status, Q)
        s.error.connect(self.show_error, Q)
        s.dry_run_done.connect(self.protocol_panel.show_dry_run, Q)
        s.busy_changed.connect(self._on_busy, Q)
        s.scan_started.connect(self._on_scan_started, Q)
        s.scan_event.connect(self._on_scan_event, Q)
        s.scan_finished.connect(self._on_scan_finished, Q)
        s.snapshot.connect(self._on_snapshot, Q)
        self.loader.loaded.connect(self._on_file_loaded, Q)
        self.loader.error.connect(self.show_error, Q)

        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(refresh_ms))
        self.timer.timeout.connect(self.refresh_views)
        self.timer.start()
        self.resize(1800, 1150)
        self._laid_out = False
        self._update_controls()

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        if not self._laid_out:  # dock sizes apply once the window has its size
            self._laid_out = True
            d = self.docks
            self.resizeDocks([d["devices"], d["protocol"], d["run"]], [330, 330, 200], QtCore.Qt.Orientation.Vertical)
            self.resizeDocks([d["devices"], d["recon"]], [340, 760], QtCore.Qt.Orientation.Horizontal)
            self.resizeDocks([d["calibration"]], [300], QtCore.Qt.Orientation.Vertical)
            self.resizeDocks([d["calibration"], d["log"]], [900, 700], QtCore.Qt.Orientation.Horizontal)

    # menus ------------------------------------------------------------------------------------------
    def _build_menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        self.open_scan_action = m.addAction("Open &scan file…", self._open_scan_dialog)
        self.open_scan_action.setShortcut(QtGui.QKeySequence.StandardKey.Open)
        self.open_recon_action = m.addAction("Open &reconstruction file…", self._open_recon_dialog)
        m.addSeparator()
        m.addAction("&Quit", self.close).setShortcut(QtGui.QKeySequence.StandardKey.Quit)
        v = self.menuBar().addMenu("&View")
        for dock in self.docks.values():
            v.addAction(dock.toggleViewAction())
        sim = self.menuBar().addMenu("&Simulation")
        self.sim_actions = [
            sim.addAction("Laser pointing shift on the next frame (3 mm)",
                          lambda: self._inject(lambda b: b.rig.shift_pointing((0.003, 0.0, 0.0), n_frames=1),
                                               "pointing shift of 3 mm on the next frame")),
            sim.addAction("Stick the galvo's x servo",
                          lambda: self._inject(lambda b: b.sim_galvo.stick_servo("x"), "galvo x servo stuck")),
            sim.addAction("Free the galvo's servos",
                          lambda: self._inject(lambda b: b.sim_galvo.stick_servo(None), "galvo servos free")),
            sim.addAction("Unplug the camera", lambda: self._inject(lambda b: b.rig.camera.unplug(),
                                                                    "camera unplugged")),
            sim.addAction("Plug the camera back in", lambda: self._inject(lambda b: b.rig.camera.replug(),
                                                                          "camera plugged back in")),
        ]

    def _inject(self, fn, what: str) -> None:
        bench = self.session.bench
        if bench is None or getattr(bench, "rig", None) is None:
            self.show_error(ErrorReport("Fault injection", "only the simulated rig takes injected faults",
                                        "Connect the simulated rig first."))
            return
        fn(bench)
        self.log.add("note", f"injected: {what}")

    # devices ----------------------------------------------------------------------------------------
    @QtCore.Slot(str, int, bool)
    def connect_sim(self, scene: str = "patch", seed: int = 0, realistic_timing: bool = False) -> None:
        self.statusBar().showMessage(f"connecting to the simulated rig (scene {scene})…")
        self.session.connect_sim(scene, seed, realistic_timing)

    @QtCore.Slot(str, str, str)
    def connect_real(self, galvo: str, camera: str, geometry: str = "") -> None:
        self.statusBar().showMessage(f"connecting to the galvo on {galvo} and the camera {camera}…")
        self.session.connect_real(galvo, camera, geometry)

    @QtCore.Slot(object)
    def _on_connected(self, info: DeviceInfo) -> None:
        self.devices.set_connected(info)
        self.log.add("connected", f"galvo {info.galvo_identity}; camera {info.camera_identity}")
        for note in info.notes:
            self.log.add("note", note)
        self.statusBar().showMessage(f"connected ({'simulated rig' if info.mode == 'sim' else 'real devices'})")
        if self.banner.isVisible() and self.banner.level == "error":
            self.banner.hide()
        self._update_controls()

    @QtCore.Slot()
    def _on_disconnected(self) -> None:
        self.devices.set_connected(None)
        self.log.add("disconnected", "devices closed")
        self.statusBar().showMessage("not connected")
        self._update_controls()

    @QtCore.Slot(bool)
    def _on_busy(self, busy: bool) -> None:
        if not busy and self.statusBar().currentMessage().startswith("connecting"):
            self.statusBar().showMessage("connected" if self.session.is_connected else "not connected")
        self._update_controls()

    # protocol ---------------------------------------------------------------------------------------
    @QtCore.Slot(str)
    def load_protocol(self, path_or_name: str) -> bool:
        """Load and validate a protocol (a path or a shipped name); errors go to the banner."""
        try:
            if not path_or_name:
                raise NlosLabError("no protocol file given: pick a shipped protocol or open a .toml file")
            protocol = load_protocol(path_or_name)
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.protocol = None
            self.protocol_panel.show_protocol(None)
            self.show_error(describe_error(err, "Protocol not loaded"))
            self._update_controls()
            return False
        self.protocol = protocol
        self.protocol_panel.show_protocol(protocol)
        if not self.run_panel.out_path.text().strip() or not self.run_panel.out_path.isModified():
            self.run_panel.out_path.setText(str(unique_path(self.output_dir / Path(protocol.output).name)))
        self.log.add("protocol", f"loaded {protocol.name}: {protocol.n_positions} positions")
        if self.banner.isVisible() and self.banner.title_is("Protocol not loaded"):
            self.banner.hide()
        self._update_controls()
        return True

    def _dry_run(self) -> None:
        if self.protocol is not None:
            self.session.dry_run(self.protocol)

    # the scan ---------------------------------------------------------------------------------------
    @QtCore.Slot()
    def start_scan(self) -> bool:
        if self.protocol is None:
            self.show_error(ErrorReport("Scan not started", "no protocol is loaded", "Load a protocol first."))
            return False
        out = self.run_panel.out_path.text().strip()
        if not out:
            out = str(unique_path(self.output_dir / Path(self.protocol.output).name))
            self.run_panel.out_path.setText(out)
        info = self.session.info
        if info is not None and info.mode == "sim" and self.protocol.scene and self.protocol.scene != info.scene:
            self.log.add("note", f"the protocol names scene {self.protocol.scene!r}; the connected rig shows "
                                 f"{info.scene!r}")
        ok = self.session.start_scan(self.protocol, Path(out), settle_s=self.run_panel.settle.value() / 1000,
                                     live=self.run_panel.live.isChecked())
        if ok:
            self.banner.hide()
            self.streak.clear()
            self.calibration.clear()
            self.recon.clear()
            self.streak.follow.setChecked(True)
            self._done, self._active_s, self._running_since = 0, 0.0, time.monotonic()
            self.last_outcome = None
            self.run_panel.set_progress(0, self.protocol.n_positions, None)
            self.run_panel.set_state("starting", can_start=False)
            self.log.add("start", f"{self.protocol.name} into {out}")
            self._update_controls()
        return ok

    def _pause(self) -> None:
        self.session.pause()
        self.run_panel.set_state("pausing", can_start=False, detail="after the current position")

    def _resume(self) -> None:
        self.session.resume()

    def _abort(self) -> None:
        self.session.abort()
        self.run_panel.set_state("pausing", can_start=False, detail="aborting after the current position")

    @QtCore.Slot(object)
    def _on_scan_started(self, info: ScanInfo) -> None:
        self._scan_info = info
        setup = info.setup
        self.streak.set_geometry(setup.time_start_s, setup.time_bin_s, info.protocol.n_positions,
                                 info.calibration_spot)
        cal = info.protocol.calibration
        self.calibration.set_tolerances(cal.jitter_tolerance_s, cal.power_tolerance)
        self.devices.set_scanning()
        self.run_panel.set_state("running", can_start=False, detail=f"{info.protocol.name} → {info.out_path.name}")

    @QtCore.Slot(object)
    def _on_scan_event(self, ev) -> None:
        kind = ev.kind
        if kind == "frame_acquired":
            where = f"position {ev.position}" if ev.position >= 0 else "calibration"
            self.streak.show_frame(ev.image, f"live: {where}, {ev.message}")
            return
        if kind != "calibration":
            self.log.add(kind, ev.message, ev.position, ev.time)
        if kind == "accepted":
            self._done += 1
            self.calibration.add("accepted", ev.position, ev.jitter_s, ev.power)
            if ev.image is not None:
                self.streak.add_accepted(ev.position, ev.image)
        elif kind == "rejected":
            self.calibration.add("rejected", ev.position, ev.jitter_s, ev.power)
        elif kind == "fault":
            dev, _, text = ev.message.partition(": ")
            self.devices.device_fault("galvo" if dev == "galvo" else "camera", text)
        elif kind == "reconnected":
            self.devices.device_fault("galvo" if ev.message.startswith("galvo") else "camera", ev.message,
                                      recovered=True)
        elif kind == "paused":
            self._stop_clock()
            self.run_panel.set_state("paused", can_start=False, detail=ev.message)
            by_operator = ev.message == "paused by the operator"
            path = self._scan_info.out_path if self._scan_info is not None else "the scan file"
            self.banner.show_message(
                "warning" if by_operator else "error", "Scan paused", ev.message,
                f"Press Resume to go on, or Abort to stop; the {self._done} positions recorded so far are safe "
                f"in {path}." if by_operator else
                f"Fix the cause (see the event log), then press Resume to retry this position, or Abort; the "
                f"{self._done} positions recorded so far are safe in {path}.")
        elif kind == "resumed":
            self._running_since = time.monotonic()
            self.run_panel.set_state("running", can_start=False)
            if self.banner.isVisible() and self.banner.title_is("Scan paused"):
                self.banner.hide()

    @QtCore.Slot(object)
    def _on_scan_finished(self, outcome) -> None:
        self._stop_clock()
        self.last_outcome = outcome
        info = self._scan_info
        path = info.out_path if info is not None else "the scan file"
        if outcome is None:
            self.run_panel.set_state("failed", can_start=self._can_start())
        else:
            total = outcome.positions
            summary = f"{outcome.acquired} of {total} positions in {path}"
            self.run_panel.set_progress(outcome.acquired, total, None)
            self.run_panel.set_state(outcome.state, can_start=self._can_start(), detail=summary)
            if outcome.state == "done":
                self.banner.show_message("info", "Scan complete", summary)
            elif outcome.state == "aborted":
                self.banner.show_message("warning", "Scan aborted", summary,
                                         f"Finish it later with: nlos-lab scan --resume {path}"
                                         + (" --sim" if self.session.info and self.session.info.mode == "sim"
                                            else ""))
            else:
                self.show_error(describe_error(NlosLabError(outcome.reason or outcome.state), "Scan failed",
                                               data_note=f"The {outcome.acquired} positions recorded are safe "
                                                         f"in {path}."))
        if info is not None and info.out_path.exists():  # the next scan goes to a new file
            self.run_panel.out_path.setText(str(unique_path(info.out_path)))
        self._update_controls()
        self.session.refresh_status()

    def _stop_clock(self) -> None:
        if self._running_since is not None:
            self._active_s += time.monotonic() - self._running_since
            self._running_since = None

    def seconds_left(self) -> float | None:
        info = self._scan_info
        if info is None or self._done == 0:
            return None
        active = self._active_s + (time.monotonic() - self._running_since if self._running_since else 0.0)
        return active / self._done * (info.protocol.n_positions - self._done)

    @QtCore.Slot(object)
    def _on_snapshot(self, snap) -> None:
        self.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map,
                               f"live: {snap.positions} positions backprojected "
                               f"({snap.update_s * 1e3:.0f} ms for the last)")

    # files ------------------------------------------------------------------------------------------
    def _open_scan_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open a scan file", str(self.output_dir),
                                                        "Scan files (*.h5 *.hdf5);;All files (*)")
        if path:
            self.open_file(path, "scan")

    def _open_recon_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open a reconstruction file", str(self.output_dir),
                                                        "Reconstruction files (*.h5 *.hdf5);;All files (*)")
        if path:
            self.open_file(path, "reconstruction")

    def open_file(self, path, kind: str) -> bool:
        """Open a finished ``kind`` ("scan" or "reconstruction") file into the views (off the GUI thread)."""
        if self.session.scan_running:
            self.show_error(ErrorReport("File not opened", "a scan is running and its views are live",
                                        "Wait for the scan to end (or abort it), then open the file."))
            return False
        if not self.loader.open(path, kind):
            self.show_error(ErrorReport("File not opened", "another file is still loading", "Wait a moment."))
            return False
        self.statusBar().showMessage(f"opening {path}…")
        return True

    @QtCore.Slot(object)
    def _on_file_loaded(self, result) -> None:
        if isinstance(result, LoadedScan):
            self._show_scan(result)
            if result.snapshot is not None:
                snap = result.snapshot
                self.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map,
                                       f"{result.path.name}: coarse reconstruction of {snap.positions} positions")
            else:
                self.recon.clear()
            self.banner.show_message("info", "Scan file opened", f"{result.path}: {int(result.scan.acquired.sum())}"
                                     f" of {result.scan.setup.n_positions} positions acquired")
            self.statusBar().showMessage(f"showing {result.path}")
        elif isinstance(result, LoadedReconstruction):
            rec = result.recon
            self.recon.show_volume(rec.grid, rec.filtered, rec.confidence, rec.depth_map,
                                   f"{result.path.name}: reconstruction ({len(rec.points)} surface points)")
            if result.scan is not None:
                self._show_scan(result.scan)
            else:
                self.streak.clear()
                self.calibration.clear()
            self.banner.show_message("info", "Reconstruction file opened", str(result.path),
                                     f"Streak images not shown: {result.scan_note}." if result.scan_note else "")
            self.statusBar().showMessage(f"showing {result.path}")

    def _show_scan(self, loaded: LoadedScan) -> None:
        scan = loaded.scan
        setup = scan.setup
        self._scan_info = None
        self.streak.clear()
        self.calibration.clear()
        self.streak.set_geometry(setup.time_start_s, setup.time_bin_s, setup.n_positions, scan.calibration_spot)
        acquired = [int(i) for i in np.flatnonzero(scan.acquired)]
        for i in acquired:
            self.streak.add_accepted(i, scan.images[i])
        self.streak.follow.setChecked(False)
        if acquired:
            self.streak.position.setValue(acquired[-1])
        self.streak._pending = True
        kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in scan.events["kind"]]
        if "accepted" in kinds:
            for ev, kind in zip(scan.events, kinds, strict=True):
                if kind in ("accepted", "rejected") and int(ev["position"]) >= 0:
                    self.calibration.add(kind, int(ev["position"]), float(ev["jitter_s"]), float(ev["power"]))
        else:  # a scan without an event record (e.g. simulated): its stored corrections
            for i in acquired:
                self.calibration.add("accepted", i, float(scan.jitter_s[i]), float(scan.power[i]))
        self.run_panel.set_progress(len(acquired), setup.n_positions, None)
        self.log.add("open", f"{loaded.path}: {len(acquired)} of {setup.n_positions} positions, "
                             f"{len(kinds)} calibration events")
        for ev, kind in zip(scan.events, kinds, strict=True):
            if kind in ("rejected", "fault", "paused", "failed", "aborted"):
                reason = ev["reason"].decode() if isinstance(ev["reason"], bytes) else str(ev["reason"])
                self.log.add(kind, reason, int(ev["position"]), ev["time"].decode() if isinstance(
                    ev["time"], bytes) else str(ev["time"]))

    # errors, controls, redraw -----------------------------------------------------------------------
    @QtCore.Slot(object)
    def show_error(self, report: ErrorReport) -> None:
        """Show an error in the banner and the event log (never a traceback)."""
        self.banner.show_report(report)
        self.log.add("error", f"{report.title}: {report.message} — {report.remedy}")
        self.statusBar().showMessage(report.title)
        self._update_controls()

    def _can_start(self) -> bool:
        s = self.session
        return self.protocol is not None and s.is_connected and not s.scan_running and not s.device_busy

    def _update_controls(self) -> None:
        s = self.session
        busy = s.device_busy
        self.devices.set_busy(busy or s.scan_running, s.is_connected)
        self.protocol_panel.dry_btn.setEnabled(self.protocol is not None and s.is_connected and not busy
                                               and not s.scan_running)
        if not s.scan_running:
            self.run_panel.start_btn.setEnabled(self._can_start())
        sim = s.bench is not None and getattr(s.bench, "rig", None) is not None
        for a in self.sim_actions:
            a.setEnabled(sim)
        self.open_scan_action.setEnabled(not s.scan_running)
        self.open_recon_action.setEnabled(not s.scan_running)

    @QtCore.Slot()
    def refresh_views(self) -> None:
        """Redraw what changed since the last tick (called by the timer in the GUI thread).

        At most one of the heavy views (streak image, calibration plots, reconstruction) is redrawn per tick,
        taking turns, so one event-loop pass never pays for all of them at once (offscreen, each redraw of
        those costs 20–40 ms of software rendering).
        """
        heavy = (self.streak, self.calibration, self.recon)
        start = getattr(self, "_next_view", 0)
        for k in range(len(heavy)):
            if heavy[(start + k) % len(heavy)].render():
                self._next_view = (start + k + 1) % len(heavy)
                break
        self.log.render()
        info = self._scan_info
        if info is not None and self.session.scan_running:
            left = self.seconds_left()
            self.run_panel.set_progress(self._done, info.protocol.n_positions,
                                        left if left is not None and math.isfinite(left) else None)

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        self.timer.stop()
        self.session.shutdown()
        self.loader.wait()
        super().closeEvent(event)
