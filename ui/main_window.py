"""The bench window: docked panels around the live streak image.

Left: devices, protocol, run control. Centre: the message banner and the live streak image (on a confocal
bench with a time-resolved detector: the live histogram and the detector's rates). Right: the
reconstruction (world frame, seen from the wall) and, in a second tab, its surface points in 3D. Bottom:
the calibration history, the event log and the final reconstruction. File menu: open a finished scan or
reconstruction file into the same views, resume a partial scan, export a view as an image or the
reconstruction as a figure. Simulation menu: fault injection on the simulated rig.

The window builds the panels and composes the rooms that work with them, one concern each: devices
(:mod:`~nlos_lab.ui.window_connection`), the protocol (:mod:`~nlos_lab.ui.window_protocol`), the scan
(:mod:`~nlos_lab.ui.window_run`), files and exports (:mod:`~nlos_lab.ui.window_files`), the final reconstruction
(:mod:`~nlos_lab.ui.window_postscan`) and the layout (:mod:`~nlos_lab.ui.window_layout`). What is shared stays
here: errors in the banner, which controls are enabled, the redraw.

Worker threads report through queued signals; the slots only store data and mark views dirty, and a timer
redraws the dirty views at most ``refresh_ms`` apart, so a burst of frames costs one redraw.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.ui.errors import ErrorReport
from nlos_lab.ui.histogram_view import HistogramView
from nlos_lab.ui.panels import Banner, DevicesPanel, EventLog, ProtocolPanel, RunPanel
from nlos_lab.ui.postscan import ReconstructPanel
from nlos_lab.ui.session import BenchOpeners, BenchSession
from nlos_lab.ui.view3d import SurfaceView3D
from nlos_lab.ui.views import CalibrationView, ReconView, StreakView
from nlos_lab.ui.window_connection import ConnectionRoom
from nlos_lab.ui.window_files import FilesRoom
from nlos_lab.ui.window_layout import DOCK, WindowLayout, add_docks, default_size, size_docks
from nlos_lab.ui.window_postscan import PostscanRoom
from nlos_lab.ui.window_protocol import ProtocolRoom
from nlos_lab.ui.window_run import ScanRoom
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED


class MainWindow(QtWidgets.QMainWindow):
    def __init__(self, openers: BenchOpeners, *, refresh_ms: int = 100, output_dir: Path | None = None,
                 settings: QtCore.QSettings | None = None):
        """``openers``: how benches are opened (given by the composition root, ``nlos_lab.app``). ``settings``:
        where the layout and the last protocol and files are remembered (see nlos_lab.ui.settings); None
        remembers nothing."""
        super().__init__()
        self.settings = settings
        self.setWindowTitle("nlos-lab bench")
        self.output_dir = Path(output_dir) if output_dir is not None else Path.cwd()
        self.session = BenchSession(openers, self)

        # views and panels
        self.banner = Banner()
        self.streak = StreakView()
        self.histogram = HistogramView()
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
        self.centre = QtWidgets.QStackedWidget()      # the streak image, or a confocal scan's histogram
        self.centre.addWidget(self.streak)
        self.centre.addWidget(self.histogram)
        lay.addWidget(self.centre, 1)
        self.setCentralWidget(central)
        self.docks = add_docks(self, (
            ("devices", "Devices", self.devices, DOCK.LeftDockWidgetArea),
            ("protocol", "Protocol", self.protocol_panel, DOCK.LeftDockWidgetArea),
            ("run", "Run control", self.run_panel, DOCK.LeftDockWidgetArea),
            ("recon", "Reconstruction", self.recon, DOCK.RightDockWidgetArea),
            ("surface3d", "3D surface", self.surface3d, DOCK.RightDockWidgetArea),
            ("calibration", "Calibration history", self.calibration, DOCK.BottomDockWidgetArea),
            ("log", "Event log", self.log, DOCK.BottomDockWidgetArea),
            ("post", "Final reconstruction", self.post_panel, DOCK.BottomDockWidgetArea)))

        # the rooms: each wires its panels to the session (worker threads report to them queued)
        self.session.error.connect(self.show_error, QtCore.Qt.ConnectionType.QueuedConnection)
        self.connection = ConnectionRoom(self)
        self.protocols = ProtocolRoom(self)
        self.scan = ScanRoom(self)
        self.files = FilesRoom(self)
        self.postscan = PostscanRoom(self)
        self.layout_state = WindowLayout(self)
        self.files.add_file_menu(self.menuBar())
        view_menu = self.menuBar().addMenu("&View")
        for dock in self.docks.values():
            view_menu.addAction(dock.toggleViewAction())
        self.connection.add_simulation_menu(self.menuBar())
        self.statusBar().showMessage("not connected")

        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(refresh_ms))
        self.timer.timeout.connect(self.refresh_views)
        self.timer.start()
        self.setMinimumSize(900, 600)
        self.resize(self.default_size())
        self.layout_state.restore_geometry()
        self.files.restore_remembered()
        self.update_controls()

    # what the tests, the screenshot script and the bench scripts drive ---------------------------------
    @property
    def protocol(self):
        """The loaded protocol (None until one loads)."""
        return self.protocols.protocol

    @property
    def last_outcome(self):
        """The ScanOutcome of the last scan run (None while one runs, or before the first)."""
        return self.scan.last_outcome

    @property
    def held_scan(self):
        """(file, device, position) of a scan held as paused after its run ended on a device, else None."""
        return self.scan.held_scan

    @property
    def final(self):
        """The final reconstruction's worker (:class:`nlos_lab.ui.postscan.FinalReconstruction`)."""
        return self.postscan.final

    @property
    def final_result(self):
        """The last finished final reconstruction (FinishedReconstruction), else None."""
        return self.postscan.final_result

    @property
    def sim_actions(self) -> list[QtGui.QAction]:
        """The Simulation menu's fault injections, in menu order."""
        return self.connection.sim_actions

    @property
    def resume_action(self) -> QtGui.QAction:
        return self.files.resume_action

    @property
    def layout_settled(self) -> bool:
        """The docks have their first sizes (saved or default)."""
        return self.layout_state.settled

    def connect_sim(self, scene: str = DEFAULT_SCENE, seed: int = DEFAULT_SEED, realistic_timing: bool = False) -> None:
        self.connection.connect_sim(scene, seed, realistic_timing)

    def connect_real(self, galvo: str, camera: str, geometry: str = "") -> None:
        self.connection.connect_real(galvo, camera, geometry)

    def connect_confocal(self, detector: str, galvo: str = "", geometry: str = "") -> None:
        """A confocal bench: the detector at ``detector`` and the simulated GD-2 (``galvo`` empty), or the real
        GD-2 at ``galvo`` with the bench geometry from ``geometry``."""
        self.connection.connect_confocal(detector, not galvo.strip(), galvo, geometry)

    def show_centre(self, confocal: bool) -> None:
        """The centre shows the live histogram (a confocal bench) or the live streak image."""
        self.centre.setCurrentWidget(self.histogram if confocal else self.streak)

    def load_protocol(self, path_or_name: str) -> bool:
        return self.protocols.load_protocol(path_or_name)

    def start_scan(self) -> bool:
        return self.scan.start_scan()

    def resume_scan(self, path, *, keep_views: bool = False) -> bool:
        return self.scan.resume_scan(path, keep_views=keep_views)

    def open_file(self, path, kind: str) -> bool:
        return self.files.open_file(path, kind)

    def export_view(self, path, which: str = "recon", *, overwrite: bool = False) -> bool:
        return self.files.export_view(path, which, overwrite=overwrite)

    def export_figure(self, path, *, overwrite: bool = False) -> bool:
        return self.files.export_figure(path, overwrite=overwrite)

    def start_final_reconstruction(self, preset: str = "balanced", method: str = "auto") -> bool:
        return self.postscan.start(preset, method)

    def remember(self, key: str, value) -> None:
        self.files.remember(key, value)

    def default_size(self) -> QtCore.QSize:
        return default_size(self)

    def size_docks(self) -> None:
        """The default split of the window between the docks (as a window opened at its size gets)."""
        size_docks(self)

    # shared: errors, controls, redraw --------------------------------------------------------------------
    @QtCore.Slot(object)
    def show_error(self, report: ErrorReport) -> None:
        """Show an error in the banner and the event log (never a traceback)."""
        if report.title == "Reconnect failed" and self.scan.held_scan is not None:
            self.log.add("fault", f"{report.title}: {report.message}")
            self.scan.hold(*self.scan.held_scan, still=True)     # still held: say so, Resume stays offered
            return
        if report.title in ("Connect failed", "Disconnect failed", "Disconnect refused"):
            self.connection.forget_pending()
        self.banner.show_report(report)
        self.log.add("error", f"{report.title}: {report.message} — {report.remedy}")
        self.statusBar().showMessage(report.title)
        self.update_controls()

    def can_start(self) -> bool:
        s = self.session
        return (self.protocol is not None and s.is_connected and not s.scan_running and not s.device_busy
                and self.scan.held_scan is None)

    def update_controls(self) -> None:
        s = self.session
        busy = s.device_busy
        self.devices.set_busy(busy or s.scan_running, s.is_connected)
        self.protocol_panel.dry_btn.setEnabled(self.protocol is not None and s.is_connected and not busy
                                               and not s.scan_running)
        if not s.scan_running:
            self.run_panel.start_btn.setEnabled(self.can_start())
        for action in self.connection.sim_actions:
            action.setEnabled(self.connection.simulated)
        self.files.set_enabled(not s.scan_running)
        self.postscan.update_controls()

    @QtCore.Slot()
    def refresh_views(self) -> None:
        """Redraw what changed since the last tick (called by the timer in the GUI thread).

        At most one of the heavy views (streak image, calibration plots, reconstruction) is redrawn per tick,
        taking turns, so one event-loop pass never pays for all of them at once (offscreen, each redraw of
        those costs 20–40 ms of software rendering).
        """
        heavy = (self.streak, self.histogram, self.calibration, self.recon, self.surface3d)
        start = getattr(self, "_next_view", 0)
        for k in range(len(heavy)):
            if heavy[(start + k) % len(heavy)].render():
                self._next_view = (start + k + 1) % len(heavy)
                break
        self.log.render()
        self.scan.show_progress()

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        self.layout_state.first_show()

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        self.layout_state.save()
        self.timer.stop()
        self.final.cancel()
        self.session.shutdown()
        self.files.loader.wait()
        self.final.wait()
        super().closeEvent(event)
