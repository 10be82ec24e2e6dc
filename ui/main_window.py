"""The bench window: docked panels around the live streak image.

Left: devices, protocol, run control. Centre: the message banner and the live streak image. Right: the
reconstruction (world frame, seen from the wall) and, in a second tab, its surface points in 3D. Bottom:
the calibration history, the event log and the final reconstruction. File menu: open a finished scan or
reconstruction file into the same views, resume a partial scan, export a view as an image or the
reconstruction as a figure. Simulation menu: fault injection on the simulated rig.

Worker threads report through queued signals; the slots here only store data and mark views dirty,
and a timer redraws the dirty views at most ``refresh_ms`` apart, so a burst of frames costs one redraw.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pyqtgraph as pg
from nlos_lab.ui.errors import ErrorReport, describe_error
from nlos_lab.ui.faults import device_name, fault_sentence
from nlos_lab.ui.files import FileLoader, LoadedReconstruction, LoadedScan
from nlos_lab.ui.panels import Banner, DevicesPanel, EventLog, ProtocolPanel, RunPanel, unique_path
from nlos_lab.ui.postscan import FinalReconstruction, FinishedReconstruction, ReconstructPanel
from nlos_lab.ui.session import BenchSession, DeviceInfo, ScanInfo
from nlos_lab.ui.settings import LAYOUT_VERSION, bytes_value, text_value
from nlos_lab.ui.view3d import SurfaceView3D
from nlos_lab.ui.views import CalibrationView, ReconView, StreakView, keep_axes_in_view
from nlos_lab.ui.world_frame import column_points
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.acquisition.events import EventKind, PauseCause, ScanState
from nlos_lab.acquisition.protocols import Protocol, load_protocol
from nlos_lab.errors import NlosLabError
from nlos_lab.saturation import saturated_share

#: image formats the view export writes (by the file name's suffix)
EXPORT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")

Q = QtCore.Qt.ConnectionType.QueuedConnection
DOCK = QtCore.Qt.DockWidgetArea

#: the window's size where the screen has room for it (it is laid out for 1280 × 800 and up)
PREFERRED_SIZE = (1800, 1150)


class MainWindow(QtWidgets.QMainWindow):
    def __init__(self, *, refresh_ms: int = 100, output_dir: Path | None = None,
                 settings: QtCore.QSettings | None = None):
        """``settings``: where the layout and the last protocol and files are remembered (see nlos_lab.ui.settings);
        None remembers nothing."""
        super().__init__()
        self.settings = settings
        self.setWindowTitle("nlos-lab bench")
        self.output_dir = Path(output_dir) if output_dir is not None else Path.cwd()
        self.session = BenchSession(self)
        self.loader = FileLoader(self)
        self.final = FinalReconstruction(self)
        self.protocol: Protocol | None = None
        self.final_result: FinishedReconstruction | None = None
        self.shown_reconstruction = None          # (reconstruction, name) in the views, for the figure export
        self._pending_resume: Path | None = None      # resume this file once the right rig is connected
        self._rig_opened_for: Path | None = None      # the file whose recorded rig was opened last
        self._final_running = False               # a final reconstruction started and not yet reported
        self._after_disconnect = None             # what to connect once the devices have closed
        self._reconnecting = False                # closed, waiting for the devices to be idle to connect
        self.last_outcome = None
        self._scan_info: ScanInfo | None = None
        self._done = 0
        self._already = 0
        self._active_s = 0.0
        self._running_since: float | None = None
        self._fault_position = -1                 # where the last device fault of the scan happened
        self._failed_device = None                # the device a failed run gave up on (its failed event)
        # (file, device, position) of a scan whose run ended on a device: held as paused until Resume or Abort
        self.held_scan: tuple[Path, object, int] | None = None

        # views and panels
        self.banner = Banner()
        self.streak = StreakView()
        self.calibration = CalibrationView()
        self.recon = ReconView()
        self.surface3d = SurfaceView3D()
        self.post_panel = ReconstructPanel()
        self.log = EventLog()
        self.log.setMinimumWidth(240)             # room for a readable line, wrapped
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
                ("recon", "Reconstruction", self.recon, DOCK.RightDockWidgetArea),
                ("surface3d", "3D surface", self.surface3d, DOCK.RightDockWidgetArea),
                ("calibration", "Calibration history", self.calibration, DOCK.BottomDockWidgetArea),
                ("log", "Event log", self.log, DOCK.BottomDockWidgetArea),
                ("post", "Final reconstruction", self.post_panel, DOCK.BottomDockWidgetArea)):
            dock = QtWidgets.QDockWidget(title, self)
            dock.setObjectName(f"dock-{name}")
            if area == DOCK.LeftDockWidgetArea:    # forms scroll rather than push the window taller
                scroll = QtWidgets.QScrollArea()
                scroll.setObjectName(f"scroll-{name}")
                scroll.setWidgetResizable(True)
                scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
                scroll.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
                scroll.setWidget(widget)
                scroll.setMinimumWidth(widget.minimumSizeHint().width() + 16)
                scroll.setMinimumHeight(60)
                widget = scroll
            dock.setWidget(widget)
            dock.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable
                             | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetFloatable
                             | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetClosable)
            self.addDockWidget(area, dock)
            self.docks[name] = dock
        self.splitDockWidget(self.docks["calibration"], self.docks["log"], QtCore.Qt.Orientation.Horizontal)
        self.splitDockWidget(self.docks["log"], self.docks["post"], QtCore.Qt.Orientation.Horizontal)
        self.tabifyDockWidget(self.docks["recon"], self.docks["surface3d"])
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
        s.devices_back.connect(self._on_devices_back, Q)
        self.loader.loaded.connect(self._on_file_loaded, Q)
        self.loader.error.connect(self.show_error, Q)
        self.post_panel.reconstruct_requested.connect(self.start_final_reconstruction)
        self.post_panel.cancel_requested.connect(self.final.cancel)
        self.final.progress.connect(self.post_panel.set_progress, Q)
        self.final.finished.connect(self._on_final_done, Q)
        self.final.cancelled.connect(self._on_final_cancelled, Q)
        self.final.error.connect(self._on_final_error, Q)

        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(refresh_ms))
        self.timer.timeout.connect(self.refresh_views)
        self.timer.start()
        self.setMinimumSize(900, 600)
        self.resize(self.default_size())
        self._laid_out = False
        self.layout_settled = False               # the docks have their first sizes (saved or default)
        self._geometry_restored = self._restore_geometry()
        self._restore_remembered()
        self._update_controls()

    def default_size(self) -> QtCore.QSize:
        """The preferred size, shrunk to the screen's available area (its task bars and panels left out)."""
        screen = self.screen() or QtGui.QGuiApplication.primaryScreen()
        w, h = PREFERRED_SIZE
        if screen is not None:
            avail = screen.availableGeometry()
            frame_w, frame_h = 16, 40                # the window manager's frame and title bar
            w = min(w, max(self.minimumWidth(), avail.width() - frame_w))
            h = min(h, max(self.minimumHeight(), avail.height() - frame_h))
        return QtCore.QSize(w, h)

    # what the window remembers ------------------------------------------------------------------------
    def _restore_remembered(self) -> None:
        """The last protocol (in the protocol panel's field) and the folder of the last files."""
        last = text_value(self.settings, "files/protocol")
        if last and not self.protocol_panel.path.text():
            self.protocol_panel.path.setText(last)

    def _restore_layout(self) -> bool:
        """The window geometry and the docks (their places and splitter sizes) of the last run; False when
        there is none (or it was saved by a window with other docks)."""
        if self.settings is None or self.settings.value("layout/version") not in (LAYOUT_VERSION,
                                                                               str(LAYOUT_VERSION)):
            return False
        state = bytes_value(self.settings, "layout/state")
        return bool(self._geometry_restored and state is not None and self.restoreState(state, LAYOUT_VERSION))

    def _settle_layout(self, restored: bool) -> None:
        """Once the window is laid out at its size: the saved dock sizes again, or the default split."""
        if restored:
            self.restoreState(bytes_value(self.settings, "layout/state"), LAYOUT_VERSION)
        else:
            self._size_docks()
        self.layout_settled = True

    def _restore_geometry(self) -> bool:
        """The window's geometry of the last run (before it is shown; Qt moves it back onto the screen when the
        one it was saved on is gone or smaller)."""
        if self.settings is None or self.settings.value("layout/version") not in (LAYOUT_VERSION,
                                                                               str(LAYOUT_VERSION)):
            return False
        geometry = bytes_value(self.settings, "layout/geometry")
        return geometry is not None and self.restoreGeometry(geometry)

    def save_layout(self) -> None:
        if self.settings is None:
            return
        self.settings.setValue("layout/version", LAYOUT_VERSION)
        self.settings.setValue("layout/geometry", self.saveGeometry())
        self.settings.setValue("layout/state", self.saveState(LAYOUT_VERSION))
        self.settings.sync()

    def remember(self, key: str, value) -> None:
        """Remember the last ``key`` ("protocol", "scan", "reconstruction"): a path or a shipped name."""
        if self.settings is not None and value:
            self.settings.setValue(f"files/{key}", str(value))
            self.settings.sync()

    def remembered(self, key: str) -> str:
        return text_value(self.settings, f"files/{key}")

    def _dialog_folder(self, *keys: str) -> str:
        """Where a file dialog starts: the folder of the last of ``keys`` remembered that still exists."""
        for key in keys:
            last = self.remembered(key)
            if last and Path(last).parent.is_dir() and Path(last).suffix:
                return str(Path(last).parent)
        return str(self.output_dir)

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        if not self._laid_out:  # dock sizes apply once the window has its size (again once it is laid out)
            self._laid_out = True
            self.docks["recon"].raise_()
            self._fit_plot_minimums()
            restored = self._restore_layout()
            if not restored:
                self._size_docks()
            QtCore.QTimer.singleShot(0, lambda: self._settle_layout(restored))

    def _fit_plot_minimums(self) -> None:
        """Each plot's smallest size: room for its axes, labels and colour bar (known once it is laid out)."""
        for view in self.findChildren(pg.GraphicsView):
            if getattr(view, "centralWidget", None) is not None:
                keep_axes_in_view(view)

    def _size_docks(self) -> None:
        """The default split of the window between the docks, in proportion to its size."""
        d = self.docks
        w, h = self.width(), self.height()
        left = int(min(380, max(300, 0.2 * w)))
        right = int(0.38 * (w - left))
        bottom = int(min(320, max(230, 0.28 * h)))
        column = max(300, h - bottom - 60)
        self.resizeDocks([d["devices"], d["protocol"], d["run"]],
                         [int(column * 0.38), int(column * 0.34), int(column * 0.28)], QtCore.Qt.Orientation.Vertical)
        self.resizeDocks([d["devices"], d["recon"]], [left, right], QtCore.Qt.Orientation.Horizontal)
        self.resizeDocks([d["calibration"]], [bottom], QtCore.Qt.Orientation.Vertical)
        self.resizeDocks([d["calibration"], d["log"], d["post"]], [int(w * 0.52), int(w * 0.27), int(w * 0.21)],
                         QtCore.Qt.Orientation.Horizontal)

    # menus ------------------------------------------------------------------------------------------
    def _build_menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        self.open_scan_action = m.addAction("Open &scan file…", self._open_scan_dialog)
        self.open_scan_action.setShortcut(QtGui.QKeySequence.StandardKey.Open)
        self.open_recon_action = m.addAction("Open &reconstruction file…", self._open_recon_dialog)
        self.resume_action = m.addAction("Resume &partial scan…", self._resume_dialog)
        m.addSeparator()
        export = m.addMenu("&Export view as image")
        self.export_actions = {}
        for key, label in (("recon", "Reconstruction"), ("surface3d", "3D surface"), ("streak", "Streak image"),
                           ("calibration", "Calibration history"), ("window", "Whole window")):
            self.export_actions[key] = export.addAction(f"{label}…", lambda k=key: self._export_dialog(k))
        self.export_figure_action = m.addAction("Export reconstruction &figure…", self._export_figure_dialog)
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
        """Connect the simulated rig. The scene comes from where ``nlos-lab scan --sim`` takes it: the loaded
        protocol's [simulation] scene when it names one (else ``scene``, the Devices panel's choice)."""
        if self.protocol is not None and self.protocol.scene:
            scene = self.protocol.scene
        self.statusBar().showMessage(f"connecting to the simulated rig (scene {scene})…")
        self.session.connect_sim(scene, seed, realistic_timing)

    def _reconnect_sim(self, scene: str, seed: int, why: str) -> None:
        """Close the simulated rig and open it again on ``scene`` with ``seed`` (when it has closed)."""
        realistic = self.devices.realistic.isChecked()
        self.devices.seed.setValue(seed)
        self._reconnect(lambda: self.session.connect_sim(scene, seed, realistic), why)

    def _reconnect(self, connect, why: str, *, tries: int = 50) -> None:
        """Close the devices, then call ``connect`` (once they have closed). While a device operation (a status
        read) is still running, wait for it (up to ``tries`` × 0.2 s)."""
        if self.session.device_busy and tries > 0:
            QtCore.QTimer.singleShot(200, lambda: self._reconnect(connect, why, tries=tries - 1))
            return
        self._after_disconnect = connect
        self.log.add("note", why)
        self.banner.show_message("info", "Reconnecting the simulated rig", why)
        if not self.session.disconnect_bench():
            self._after_disconnect = None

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
        if self.banner.isVisible() and (self.banner.level == "error"
                                         or self.banner.title_is("Reconnecting the simulated rig")):
            self.banner.hide()
        self._update_controls()
        if self._pending_resume is not None and self._after_disconnect is None:
            QtCore.QTimer.singleShot(0, self._try_pending_resume)

    def _try_pending_resume(self, tries: int = 100) -> None:
        """Resume the file waiting for its rig, once the devices are idle (their status read done)."""
        if self._pending_resume is None:
            return
        if self.session.device_busy and tries > 0:
            QtCore.QTimer.singleShot(100, lambda: self._try_pending_resume(tries - 1))
            return
        path, self._pending_resume = self._pending_resume, None
        self.resume_scan(path)

    @QtCore.Slot()
    def _on_disconnected(self) -> None:
        self.devices.set_connected(None)
        self.log.add("disconnected", "devices closed")
        self.statusBar().showMessage("not connected")
        self._update_controls()
        connect, self._after_disconnect = self._after_disconnect, None
        if connect is not None:
            self._when_devices_idle(connect)

    def _when_devices_idle(self, fn, tries: int = 100) -> None:
        """Call ``fn`` once no device operation runs (the closing worker reports before it is idle)."""
        if self.session.device_busy and tries > 0:
            self._reconnecting = True
            QtCore.QTimer.singleShot(50, lambda: self._when_devices_idle(fn, tries - 1))
            return
        self._reconnecting = False
        fn()

    @QtCore.Slot(bool)
    def _on_busy(self, busy: bool) -> None:
        if not busy and self.statusBar().currentMessage().startswith("connecting"):
            self.statusBar().showMessage("connected" if self.session.is_connected else "not connected")
        self._update_controls()

    # protocol ---------------------------------------------------------------------------------------
    def _camera_limits(self):
        """The connected camera's limits table, which a protocol is checked against; the default (SC-1) table
        while no camera is connected."""
        return self.session.bench.camera.limits if self.session.is_connected else None

    @QtCore.Slot(str)
    def load_protocol(self, path_or_name: str) -> bool:
        """Load and validate a protocol (a path or a shipped name); errors go to the banner."""
        try:
            if not path_or_name:
                raise NlosLabError("no protocol file given: pick a shipped protocol or open a .toml file")
            protocol = load_protocol(path_or_name, camera_limits=self._camera_limits())
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.protocol = None
            self.protocol_panel.show_protocol(None)
            self.show_error(describe_error(err, "Protocol not loaded"))
            self._update_controls()
            return False
        self.protocol = protocol
        self.remember("protocol", path_or_name)
        self.protocol_panel.show_protocol(protocol)
        self.devices.lock_scene(protocol.scene)
        if not self.run_panel.out_path.text().strip() or not self.run_panel.out_path.isModified():
            self.run_panel.out_path.setText(str(unique_path(self.output_dir / Path(protocol.output).name)))
        if not self.session.scan_running:
            self.run_panel.set_progress(0, protocol.n_positions, None)
        self.log.add("protocol", f"loaded {protocol.name}: {protocol.n_positions} positions")
        if self.banner.isVisible() and self.banner.title_is("Protocol not loaded"):
            self.banner.hide()
        self._update_controls()
        info = self.session.info
        if (info is not None and info.mode == "sim" and protocol.scene and protocol.scene != info.scene
                and not self.session.scan_running):
            self._reconnect_sim(protocol.scene, self.session.seed,
                                f"the protocol {protocol.name} names the scene {protocol.scene}; the simulated rig "
                                f"showed {info.scene}: reconnecting it on {protocol.scene}")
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
            self.show_error(ErrorReport("Scan not started", f"the protocol names the scene {self.protocol.scene}, "
                                        f"the simulated rig shows {info.scene}",
                                        "Disconnect and connect the simulated rig again (it then takes the "
                                        "protocol's scene), or load the protocol again."))
            return False
        ok = self.session.start_scan(self.protocol, Path(out), settle_s=self.run_panel.settle.value() / 1000,
                                     live=self.run_panel.live.isChecked())
        if ok:
            self.remember("scan", Path(out).resolve())
            self._scan_began(self.protocol.n_positions, 0, f"{self.protocol.name} into {out}")
        return ok

    def _scan_began(self, n_positions: int, already: int, what: str, *, keep_views: bool = False) -> None:
        self.banner.hide()
        if not keep_views:          # a scan held after a device fault goes on in the views it drew
            self.streak.clear()
            self.calibration.clear()
            self.recon.clear()
            self.surface3d.clear()
        self._fault_position, self._failed_device = -1, None
        self.streak.follow.setChecked(True)
        self._done, self._already, self._active_s, self._running_since = already, already, 0.0, time.monotonic()
        self.last_outcome = None
        self.run_panel.set_progress(already, n_positions, None)
        self.run_panel.set_state("starting", can_start=False)
        self.log.add("start", what)
        self._update_controls()

    def resume_scan(self, path, *, keep_views: bool = False) -> bool:
        """Finish the partial scan file ``path`` as ``nlos-lab scan --resume`` does: with the protocol stored in
        it and, for a simulated scan, on the simulated rig it was started on (its recorded scene, seed and rig;
        the window connects, or reconnects, to that rig first). A real-bench file needs its real devices."""
        from nlos_lab.acquisition.sequencer import check_same_bench, read_resume_info

        title = "Scan not resumed"
        if self.session.scan_running:
            self.show_error(ErrorReport(title, "a scan is running", "Wait for it to end (or abort it) first."))
            return False
        try:
            plan = read_resume_info(path)
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.show_error(describe_error(err, title))
            return False
        if plan.acquired >= plan.positions:
            self.show_error(ErrorReport(title, f"{plan.path} is complete: all {plan.positions} positions are "
                                        "acquired", "Open it (File → Open scan file) or reconstruct it."))
            return False
        info, bench = self.session.info, self.session.bench
        if plan.simulated:
            if info is not None and info.mode != "sim":
                self.show_error(ErrorReport(title, f"{plan.path} was started on the {plan.describe()}; the window "
                                            "is connected to real devices",
                                            "Disconnect the real devices; resuming then connects the simulated "
                                            "rig the file was started on."))
                return False
            try:
                same = bench is not None and check_same_bench(plan, bench) is None
            except NlosLabError:
                # opened for this file already: the scan runner then says what still differs
                same = bench is not None and self._rig_opened_for == plan.path
            if not same:
                self._pending_resume = plan.path
                if self.session.device_busy or self._after_disconnect is not None or self._reconnecting:
                    QtCore.QTimer.singleShot(100, self._try_pending_resume)   # devices still settling
                    return True
                self._rig_opened_for = plan.path
                settings = plan.sim_settings()
                self.devices.seed.setValue(settings["seed"])
                why = f"{plan.path.name} was started on the {plan.describe()}: "
                if info is None:
                    self.log.add("note", why + "connecting that rig")
                    self.statusBar().showMessage(f"connecting to the simulated rig (scene {settings['scene']})…")
                    self.session.connect_sim_to_resume(plan.path)
                else:
                    self._reconnect(lambda: self.session.connect_sim_to_resume(plan.path),
                                    why + f"reconnecting the simulated rig (it showed the scene {info.scene}, "
                                          f"seed {self.session.seed})")
                return True
        elif info is None or info.mode != "real":
            self.show_error(ErrorReport(title, f"{plan.path} was recorded on a real bench",
                                        "Connect the real devices of that bench first, then resume."))
            return False
        if self.session.device_busy:
            self._pending_resume = plan.path
            QtCore.QTimer.singleShot(100, self._try_pending_resume)
            return True
        self._rig_opened_for = None
        ok = self.session.start_scan(None, plan.path, settle_s=self.run_panel.settle.value() / 1000,
                                     live=self.run_panel.live.isChecked(), resume=True)
        if ok:
            self.remember("scan", Path(plan.path).resolve())
            self._scan_began(plan.positions, plan.acquired,
                             f"resuming {plan.protocol.name} in {plan.path}: {plan.positions - plan.acquired} of "
                             f"{plan.positions} positions to acquire", keep_views=keep_views)
        return ok

    def _pause(self) -> None:
        self.session.pause()
        self.run_panel.set_state("pausing", can_start=False, detail="after the current position")

    def _resume(self) -> None:
        if self.held_scan is None:
            self.session.resume()
            return
        path, device, position = self.held_scan   # the run ended on the device: reconnect it, then resume the file
        roles = [device] if device is not None else ["galvo", "camera"]
        self.run_panel.set_state("pausing", can_start=False, detail=f"reconnecting the {device_name(device)}…")
        self.log.add("note", f"reconnecting the {device_name(device)} to resume {path.name}")
        if not self.session.reconnect_devices(roles):
            self._hold(path, device, position, still=True)

    @QtCore.Slot(object)
    def _on_devices_back(self, roles) -> None:
        held, self.held_scan = self.held_scan, None
        for role in roles:
            self.devices.device_fault(role, "reconnected", recovered=True)
        self.log.add("reconnected", ", ".join(device_name(r) for r in roles) + " answering again")
        if held is None:
            return
        path, device, position = held
        if not self.resume_scan(path, keep_views=True):
            self._hold(path, device, position, still=True)

    def _hold(self, path: Path, device, position: int, *, still: bool = False) -> None:
        """The run ended because ``device`` gave up at ``position``: show it as a pause of the scan (Resume
        reconnects the device and finishes the file, as ``nlos-lab scan --resume`` would; Abort leaves it)."""
        self.held_scan = (Path(path), device, position)
        sentence = fault_sentence(device, position, still=still)
        self.run_panel.set_state("paused", can_start=False, detail=sentence)
        self.run_panel.state_label.setToolTip(sentence)
        if device is not None:
            self.devices.device_fault(device, sentence)
        self.banner.show_message("error", "Scan paused", sentence,
                                 f"The device's own words are in the event log. Resume reconnects the "
                                 f"{device_name(device)} and retakes this position; Abort stops here. The "
                                 f"{self._done} positions recorded so far are safe in {path}.")
        self.statusBar().showMessage("scan paused: " + sentence)
        self._update_controls()

    def _abort(self) -> None:
        if self.held_scan is not None:
            path = self.held_scan[0]
            self.held_scan = None
            self.log.add("aborted", f"scan held after a device fault left as it is: {path}")
            self.run_panel.set_state("aborted", can_start=False, detail=f"{self._done} positions in {path}")
            self.banner.show_message("warning", "Scan aborted", f"{self._done} positions in {path}",
                                     f"Finish it later with: nlos-lab scan --resume {path}"
                                     + (" --sim" if self.session.info and self.session.info.mode == "sim" else ""))
            self._update_controls()
            return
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
        self.post_panel.set_running(self._final_running, can_run=False)

    @QtCore.Slot(object)
    def _on_scan_event(self, ev) -> None:
        # what to do is decided from the event's fields; its message is only shown
        kind = ev.kind
        if kind == EventKind.FRAME_ACQUIRED:
            where = f"position {ev.position}" if ev.position >= 0 else "calibration"
            self.streak.show_frame(ev.image, f"live: {where}, {ev.message}")
            return
        if kind != EventKind.CALIBRATION:
            self.log.add(kind, ev.message, ev.position, ev.time)
        if kind == EventKind.ACCEPTED:
            self._done += 1
            self.calibration.add("accepted", ev.position, ev.jitter_s, ev.power)
            if ev.image is not None:
                self.streak.add_accepted(ev.position, ev.image)
                self.calibration.set_saturation(ev.position, float(saturated_share(ev.image)))
        elif kind == EventKind.REJECTED:
            self.calibration.add("rejected", ev.position, ev.jitter_s, ev.power)
        elif kind in (EventKind.FAULT, EventKind.RECONNECTED):
            if ev.position >= 0:
                self._fault_position = ev.position
            if ev.device is not None:
                self.devices.device_fault(ev.device, ev.message, recovered=kind == EventKind.RECONNECTED)
        elif kind == EventKind.FAILED:
            self._failed_device = ev.device    # set when a device gave up: the window holds the scan
        elif kind == EventKind.PAUSED:
            self._stop_clock()
            self.run_panel.set_state("paused", can_start=False, detail=ev.message)
            self.run_panel.state_label.setToolTip(ev.message)
            by_operator = ev.cause == PauseCause.OPERATOR
            path = self._scan_info.out_path if self._scan_info is not None else "the scan file"
            if ev.cause == PauseCause.DEVICE:   # the device that kept failing, in a sentence
                sentence = fault_sentence(ev.device, ev.position)
                if ev.device is not None:
                    self.devices.device_fault(ev.device, sentence)
                self.banner.show_message(
                    "error", "Scan paused", sentence,
                    f"The device's own words are in the event log. Resume retakes position {ev.position}; Abort "
                    f"stops here. The {self._done} positions recorded so far are safe in {path}.")
                return
            if ev.device is not None:
                self.devices.device_fault(ev.device, ev.message)
            self.banner.show_message(
                "warning" if by_operator else "error", "Scan paused", ev.message,
                f"Press Resume to go on, or Abort to stop; the {self._done} positions recorded so far are safe "
                f"in {path}." if by_operator else
                f"Fix the cause (see the event log), then press Resume to retry this position, or Abort; the "
                f"{self._done} positions recorded so far are safe in {path}.")
        elif kind == EventKind.RESUMED:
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
            if outcome.state == ScanState.DONE:
                self.banner.show_message("info", "Scan complete", summary)
            elif (outcome.state == ScanState.FAILED and self._failed_device is not None and info is not None
                  and info.out_path.exists() and outcome.acquired < total):
                # a device gave up where the runner cannot pause (a re-calibration): hold the scan as paused
                self.log.add("paused", f"the {device_name(self._failed_device)} gave up; the scan is held: "
                                       "Resume reconnects it and finishes the file")
                self._hold(info.out_path, self._failed_device, self._fault_position)
                self._update_controls()
                self.session.refresh_status()
                return
            elif outcome.state == ScanState.ABORTED:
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
            if outcome is not None and outcome.acquired > 0:
                self._set_post_source(info.out_path, f"{outcome.acquired} of {outcome.positions} positions")
        self._update_controls()
        self.session.refresh_status()

    def _stop_clock(self) -> None:
        if self._running_since is not None:
            self._active_s += time.monotonic() - self._running_since
            self._running_since = None

    def seconds_left(self) -> float | None:
        info = self._scan_info
        here = self._done - self._already          # positions acquired by this run (a resumed one had some)
        if info is None or here <= 0:
            return None
        active = self._active_s + (time.monotonic() - self._running_since if self._running_since else 0.0)
        return active / here * (info.protocol.n_positions - self._done)

    @QtCore.Slot(object)
    def _on_snapshot(self, snap) -> None:
        self.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map,
                               f"live: {snap.positions} positions backprojected "
                               f"({snap.update_s * 1e3:.0f} ms for the last)")
        self.surface3d.show_points(column_points(snap.grid, snap.depth_map)[0],
                                   f"live: surface points after {snap.positions} positions (coarse grid)")

    # files ------------------------------------------------------------------------------------------
    def _open_scan_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open a scan file", self._dialog_folder("scan"),
                                                        "Scan files (*.h5 *.hdf5);;All files (*)")
        if path:
            self.open_file(path, "scan")

    def _open_recon_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open a reconstruction file",
                                                        self._dialog_folder("reconstruction", "scan"),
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
        self.remember("reconstruction" if kind == "reconstruction" else "scan", Path(path).resolve())
        return True

    @QtCore.Slot(object)
    def _on_file_loaded(self, result) -> None:
        if isinstance(result, LoadedScan):
            self._show_scan(result)
            if result.snapshot is not None:
                snap = result.snapshot
                self.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map,
                                       f"{result.path.name}: coarse reconstruction of {snap.positions} positions")
                self.surface3d.show_points(column_points(snap.grid, snap.depth_map)[0],
                                           f"{result.path.name}: surface points of the coarse reconstruction")
            else:
                self.recon.clear()
                self.surface3d.clear()
            if result.scan.acquired.any() and not getattr(result.scan, "is_paired", False):
                self._set_post_source(result.path, f"{int(result.scan.acquired.sum())} of "
                                                        f"{result.scan.setup.n_positions} positions")
            self.banner.show_message("info", "Scan file opened", f"{result.path}: {int(result.scan.acquired.sum())}"
                                     f" of {result.scan.setup.n_positions} positions acquired")
            self.statusBar().showMessage(f"showing {result.path}")
        elif isinstance(result, LoadedReconstruction):
            rec = result.recon
            self._show_reconstruction(rec, result.path.name)
            if result.scan is not None:
                self._show_scan(result.scan)
                self._set_post_source(result.scan.path, "the source scan of the reconstruction")
            else:
                self.streak.clear()
                self.calibration.clear()
            self.banner.show_message("info", "Reconstruction file opened", str(result.path),
                                     f"Streak images not shown: {result.scan_note}." if result.scan_note else "")
            self.statusBar().showMessage(f"showing {result.path}")

    def _show_reconstruction(self, rec, name: str) -> None:
        """A finished reconstruction (file or result) in the reconstruction and 3D views."""
        method = (rec.parameters or {}).get("method", "?")
        preset = (rec.parameters or {}).get("preset", "")
        what = f"{name}: reconstruction ({method}{', ' + preset if preset else ''}; {len(rec.points)} surface points)"
        self.recon.show_volume(rec.grid, rec.filtered, rec.confidence, rec.depth_map, what)
        self.surface3d.show_points(rec.points, f"{name}: surface points")
        self.shown_reconstruction = (rec, name)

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
            self.calibration.set_saturation(i, float(saturated_share(scan.images[i])))
        self.streak.follow.setChecked(False)
        if acquired:
            self.streak.position.setValue(acquired[-1])
        self.streak._pending = True
        kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in scan.events["kind"]]
        if EventKind.ACCEPTED in kinds:
            for ev, kind in zip(scan.events, kinds, strict=True):
                if kind in (EventKind.ACCEPTED, EventKind.REJECTED) and int(ev["position"]) >= 0:
                    self.calibration.add(kind, int(ev["position"]), float(ev["jitter_s"]), float(ev["power"]))
        else:  # a scan without an event record (e.g. simulated): its stored corrections
            for i in acquired:
                self.calibration.add("accepted", i, float(scan.jitter_s[i]), float(scan.power[i]))
        self.run_panel.set_progress(len(acquired), setup.n_positions, None)
        self.log.add("open", f"{loaded.path}: {len(acquired)} of {setup.n_positions} positions, "
                             f"{len(kinds)} calibration events")
        for ev, kind in zip(scan.events, kinds, strict=True):
            if kind in (EventKind.REJECTED, EventKind.FAULT, EventKind.PAUSED, EventKind.FAILED, EventKind.ABORTED):
                reason = (ev["reason"].decode(errors="replace") if isinstance(ev["reason"], bytes)
                          else str(ev["reason"]))
                self.log.add(kind, reason, int(ev["position"]), ev["time"].decode() if isinstance(
                    ev["time"], bytes) else str(ev["time"]))

    def _resume_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Resume a partial scan file",
                                                        self._dialog_folder("scan"),
                                                        "Scan files (*.h5 *.hdf5);;All files (*)")
        if path:
            self.resume_scan(path)

    # the final reconstruction -----------------------------------------------------------------------
    @QtCore.Slot(str, str)
    def start_final_reconstruction(self, preset: str = "balanced", method: str = "auto") -> bool:
        """Reconstruct the panel's scan file with ``preset`` and ``method`` on a worker thread."""
        path = self.post_panel.scan_path
        title = "Reconstruction not started"
        if path is None:
            self.show_error(ErrorReport(title, "no scan file to reconstruct",
                                        "Run a scan, or open a scan file (File → Open scan file)."))
            return False
        if self.session.scan_running:
            self.show_error(ErrorReport(title, "a scan is running", "Wait for it to end, then reconstruct."))
            return False
        if not self.final.start(path, preset, method):
            self.show_error(ErrorReport(title, "a reconstruction is already running", "Wait, or press Cancel."))
            return False
        self._final_running = True
        self.post_panel.set_running(True, can_run=False)
        self.post_panel.set_progress(0.0, f"reconstructing {path.name} (preset {preset}, method {method})…")
        self.log.add("note", f"final reconstruction of {path} started: preset {preset}, method {method}")
        self._update_controls()
        return True

    @QtCore.Slot(object)
    def _on_final_done(self, done: FinishedReconstruction) -> None:
        self._final_running = False
        self.final_result = done
        rec = done.recon
        self._show_reconstruction(rec, done.out_path.name)
        self.docks["recon"].raise_()
        t = rec.timings.get("total_s", float("nan"))
        msg = (f"{done.out_path}: preset {done.preset}, method {done.method}, {len(rec.points)} surface points, "
               f"{t:.1f} s")
        self.post_panel.set_progress(1.0, f"written {done.out_path.name} ({t:.1f} s)")
        self.post_panel.set_running(False, can_run=self._can_reconstruct())
        self.banner.show_message("info", "Reconstruction complete", msg)
        self.log.add("done", f"final reconstruction: {msg}")
        self._update_controls()

    @QtCore.Slot(str)
    def _on_final_cancelled(self, what: str) -> None:
        self._final_running = False
        self.post_panel.set_progress(0.0, f"{what}; nothing was written")
        self.post_panel.set_running(False, can_run=self._can_reconstruct())
        self.log.add("note", what)
        self._update_controls()

    @QtCore.Slot(object)
    def _on_final_error(self, report: ErrorReport) -> None:
        self._final_running = False
        self.post_panel.set_progress(0.0, "failed: see the banner")
        self.post_panel.set_running(False, can_run=self._can_reconstruct())
        self.show_error(report)

    def _set_post_source(self, path, note: str = "") -> None:
        """The scan file the final reconstruction panel works on."""
        self.post_panel.set_source(path, note)
        self._update_controls()

    def _can_reconstruct(self) -> bool:
        return self.post_panel.scan_path is not None and not self.session.scan_running and not self._final_running

    # export -----------------------------------------------------------------------------------------
    def _export_widget(self, which: str) -> QtWidgets.QWidget:
        return {"recon": self.recon, "surface3d": self.surface3d, "streak": self.streak,
                "calibration": self.calibration, "window": self}[which]

    def _export_dialog(self, which: str) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Export the view as an image",
                                                        str(self.output_dir / f"{which}.png"),
                                                        "Images (*.png *.jpg *.bmp)")
        if path:                                    # the dialog has asked before replacing a file
            self.export_view(path, which, overwrite=True)

    def export_view(self, path, which: str = "recon", *, overwrite: bool = False) -> bool:
        """Write what the view ``which`` shows now ("recon", "surface3d", "streak", "calibration", "window") as
        an image file; the format follows the suffix (.png, .jpg, .bmp). An existing file is refused unless
        ``overwrite``."""
        path = Path(path)
        title = "View not exported"
        try:
            if path.suffix.lower() not in EXPORT_SUFFIXES:
                raise NlosLabError(f"cannot write a {path.suffix or 'suffix-less'} image ({path.name}); "
                                   f"name the file with one of {', '.join(EXPORT_SUFFIXES)}")
            if path.exists() and not overwrite:
                raise NlosLabError(f"{path} already exists; refusing to overwrite it (pick another name)")
            if not path.parent.is_dir():
                raise NlosLabError(f"the folder {path.parent} does not exist")
            self.refresh_views()
            for view in (self.streak, self.calibration, self.recon, self.surface3d):
                view.render()                      # draw anything still pending before the grab
            if which in self.docks:                 # a view behind another tab: bring it up, laid out
                self.docks[which].show()
                self.docks[which].raise_()
                QtWidgets.QApplication.sendPostedEvents()
                QtWidgets.QApplication.processEvents()
            image = self._export_widget(which).grab()
            if not image.save(str(path)):
                raise NlosLabError(f"Qt could not write {path}")
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.show_error(describe_error(err, title))
            return False
        self.log.add("note", f"exported the {which} view to {path}")
        self.statusBar().showMessage(f"exported {path}")
        return True

    def _figure_function(self):
        """The figure writer of ``nlos_lab.reconstruct.figures``, when the installation has it."""
        try:
            from nlos_lab.reconstruct import figures
        except ImportError:
            return None
        return getattr(figures, "write_figure", None)

    def _export_figure_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Export the reconstruction as a figure",
                                                        str(self.output_dir / "reconstruction.png"),
                                                        "Figures (*.png *.svg *.pdf)")
        if path:                                    # the dialog has asked before replacing a file
            self.export_figure(path, overwrite=True)

    def export_figure(self, path, *, overwrite: bool = False) -> bool:
        """Write the shown reconstruction as the publication figure of ``nlos-lab plot`` (nlos_lab.reconstruct.figures:
        world-frame mm, scale and colour bars; .png, .svg or .pdf); without that module, the reconstruction
        view's image."""
        write_figure = self._figure_function()
        if write_figure is None:
            return self.export_view(path, "recon", overwrite=overwrite)
        if self.shown_reconstruction is None:
            self.show_error(ErrorReport("Figure not exported", "no reconstruction is shown",
                                        "Open a reconstruction file, or run the final reconstruction, first."))
            return False
        rec, name = self.shown_reconstruction
        try:
            write_figure(rec, path, overwrite=overwrite, recon_name=name)
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.show_error(describe_error(err, "Figure not exported"))
            return False
        self.log.add("note", f"exported the figure of {name} to {path}")
        return True

    # errors, controls, redraw -----------------------------------------------------------------------
    @QtCore.Slot(object)
    def show_error(self, report: ErrorReport) -> None:
        """Show an error in the banner and the event log (never a traceback)."""
        if report.title == "Reconnect failed" and self.held_scan is not None:
            self.log.add("fault", f"{report.title}: {report.message}")
            self._hold(*self.held_scan, still=True)     # still held: say so, Resume stays offered
            return
        if report.title in ("Connect failed", "Disconnect failed", "Disconnect refused"):
            self._pending_resume = None           # the resume waiting for that rig does not happen
            self._after_disconnect = None
        self.banner.show_report(report)
        self.log.add("error", f"{report.title}: {report.message} — {report.remedy}")
        self.statusBar().showMessage(report.title)
        self._update_controls()

    def _can_start(self) -> bool:
        s = self.session
        return (self.protocol is not None and s.is_connected and not s.scan_running and not s.device_busy
                and self.held_scan is None)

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
        self.resume_action.setEnabled(not s.scan_running)
        if not self._final_running:
            self.post_panel.set_running(False, can_run=self._can_reconstruct())

    @QtCore.Slot()
    def refresh_views(self) -> None:
        """Redraw what changed since the last tick (called by the timer in the GUI thread).

        At most one of the heavy views (streak image, calibration plots, reconstruction) is redrawn per tick,
        taking turns, so one event-loop pass never pays for all of them at once (offscreen, each redraw of
        those costs 20–40 ms of software rendering).
        """
        heavy = (self.streak, self.calibration, self.recon, self.surface3d)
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
        if self._laid_out:
            self.save_layout()
        self.timer.stop()
        self.final.cancel()
        self.session.shutdown()
        self.loader.wait()
        self.final.wait()
        super().closeEvent(event)
