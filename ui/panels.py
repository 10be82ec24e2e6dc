"""The control panels: devices, protocol, run control, the event log and the message banner.

Panels hold widgets and emit what the operator asked for; the main window wires them to the
:class:`~nlos_lab.ui.session.BenchSession`. None of them talks to a device.
"""

from __future__ import annotations

import datetime as _dt
import html
import math
import re
from pathlib import Path

from nlos_lab.ui.errors import ErrorReport
from nlos_lab.ui.session import SCENES, DeviceInfo, DeviceStatus
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.acquisition.events import DeviceRole
from nlos_lab.acquisition.protocols import PROTOCOLS_DIR, Protocol

LIGHT_COLOURS = {"off": "#9e9e9e", "ok": "#2e9d32", "warn": "#f0a000", "fault": "#d32f2f"}


class StatusLight(QtWidgets.QLabel):
    """A round coloured light: off (grey), ok (green), warn (amber), fault (red)."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setFixedSize(16, 16)
        self.set_state("off")

    def set_state(self, state: str) -> None:
        self.state = state
        self.setStyleSheet(f"background-color: {LIGHT_COLOURS[state]}; border-radius: 8px; border: 1px solid #555;")
        self.setToolTip(state)


class DevicesPanel(QtWidgets.QWidget):
    connect_sim = QtCore.Signal(str, int, bool)     # scene, seed, realistic timing
    connect_real = QtCore.Signal(str, str, str)     # galvo port, camera VID:PID[:SERIAL], geometry file
    connect_confocal = QtCore.Signal(str, bool, str, str)  # detector address, simulated GD-2, galvo port, geometry
    disconnect_requested = QtCore.Signal()
    refresh_requested = QtCore.Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        self.sim_radio = QtWidgets.QRadioButton("Simulated rig")
        self.real_radio = QtWidgets.QRadioButton("Real devices")
        self.sim_radio.setChecked(True)
        self.scene = QtWidgets.QComboBox()
        self.scene.addItems(SCENES)
        self.seed = QtWidgets.QSpinBox()
        self.seed.setRange(0, 2**31 - 1)
        self.realistic = QtWidgets.QCheckBox("real device timing")
        self.realistic.setToolTip("take the devices' real time: galvo settle, exposure, ~40 ms read-out")
        self.galvo_port = QtWidgets.QLineEdit()
        self.galvo_port.setPlaceholderText("/dev/ttyUSB0 or socket://host:port")
        self.camera_addr = QtWidgets.QLineEdit()
        self.camera_addr.setPlaceholderText("VID:PID[:SERIAL] (1209:5c01) or remoteex://HOST[:PORT]")
        self.geometry_file = QtWidgets.QLineEdit()
        self.geometry_file.setPlaceholderText("bench description (.toml) or a scan file of this bench")
        self.geometry_file.setToolTip("bench geometry (origins, wall pixels, calibration spot, time origin) from a "
                                      "bench description (nlos-lab sim-devices --write-bench writes one) or an "
                                      "earlier scan file of this bench; required for real devices")
        self.detector_addr = QtWidgets.QLineEdit()
        self.detector_addr.setPlaceholderText("ptu:RECORDING.ptu (simulated) or picoquant:SERIAL")
        self.detector_addr.setToolTip("a time-resolved detector for confocal scans instead of the camera: with the "
                                      "simulated rig, a PTU recording replayed behind the simulated GD-2 "
                                      "(ptu:PATH); with real devices, a PicoQuant unit (picoquant:SERIAL) or a "
                                      "recording (ptu:PATH). Empty: the streak camera.")
        self.detector_browse = QtWidgets.QPushButton("…")
        self.detector_browse.setToolTip("pick a PTU recording to replay")
        self.detector_browse.clicked.connect(self._browse_recording)
        detector_row = QtWidgets.QHBoxLayout()
        detector_row.addWidget(self.detector_addr, 1)
        detector_row.addWidget(self.detector_browse)
        form = QtWidgets.QFormLayout()
        form.addRow(self.sim_radio)
        form.addRow("scene", self.scene)
        form.addRow("seed", self.seed)
        form.addRow("", self.realistic)
        form.addRow(self.real_radio)
        form.addRow("galvo port", self.galvo_port)
        form.addRow("camera", self.camera_addr)
        form.addRow("geometry", self.geometry_file)
        form.addRow("detector", detector_row)
        self.connect_btn = QtWidgets.QPushButton("Connect")
        self.disconnect_btn = QtWidgets.QPushButton("Disconnect")
        self.refresh_btn = QtWidgets.QPushButton("Status")
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.connect_btn, self.disconnect_btn, self.refresh_btn):
            buttons.addWidget(b)
        self.galvo_light, self.camera_light = StatusLight(), StatusLight()
        self.galvo_text = QtWidgets.QLabel("galvo: not connected")
        self.camera_text = QtWidgets.QLabel("camera: not connected")
        self.notes = QtWidgets.QLabel("")
        for lab in (self.galvo_text, self.camera_text, self.notes):
            lab.setWordWrap(True)
            lab.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        grid = QtWidgets.QGridLayout()
        grid.addWidget(self.galvo_light, 0, 0, QtCore.Qt.AlignmentFlag.AlignTop)
        grid.addWidget(self.galvo_text, 0, 1)
        grid.addWidget(self.camera_light, 1, 0, QtCore.Qt.AlignmentFlag.AlignTop)
        grid.addWidget(self.camera_text, 1, 1)
        grid.setColumnStretch(1, 1)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addLayout(buttons)
        lay.addLayout(grid)
        lay.addWidget(self.notes)
        lay.addStretch(1)
        self.sim_radio.toggled.connect(self._mode_changed)
        self.connect_btn.clicked.connect(self._connect)
        self.disconnect_btn.clicked.connect(self.disconnect_requested)
        self.refresh_btn.clicked.connect(self.refresh_requested)
        self._identity = {"galvo": "", "camera": ""}
        self._mode_changed()
        self.set_connected(None)

    def lock_scene(self, scene: str | None) -> None:
        """The loaded protocol names the simulated scene (None: it names none, the operator picks one)."""
        self._scene_locked = scene
        if scene:
            if self.scene.findText(scene) < 0:
                self.scene.addItem(scene)          # a mesh file named by the protocol
            self.scene.setCurrentText(scene)
            self.scene.setToolTip(f"the loaded protocol names the scene {scene}")
        else:
            self.scene.setToolTip("hidden scene of the simulated rig (a protocol's [simulation] scene "
                                  "takes its place when it names one)")
        if not getattr(self, "_connected", False):
            self._mode_changed()

    def _mode_changed(self) -> None:
        sim = self.sim_radio.isChecked()
        for w in (self.scene, self.seed, self.realistic):
            w.setEnabled(sim)
        if getattr(self, "_scene_locked", None):
            self.scene.setEnabled(False)
        for w in (self.galvo_port, self.camera_addr, self.geometry_file):
            w.setEnabled(not sim)
        for w in (self.detector_addr, self.detector_browse):
            w.setEnabled(True)

    def _browse_recording(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "A PTU recording to replay", "",
                                                        "PTU recordings (*.ptu);;All files (*)")
        if path:
            self.detector_addr.setText(f"ptu:{path}")

    def _connect(self) -> None:
        detector = self.detector_addr.text().strip()
        if detector:        # a confocal bench: the detector instead of the camera
            sim = self.sim_radio.isChecked()
            self.connect_confocal.emit(detector, sim, "" if sim else self.galvo_port.text().strip(),
                                       "" if sim else self.geometry_file.text().strip())
        elif self.sim_radio.isChecked():
            self.connect_sim.emit(self.scene.currentText(), self.seed.value(), self.realistic.isChecked())
        else:
            self.connect_real.emit(self.galvo_port.text(), self.camera_addr.text(), self.geometry_file.text().strip())

    def set_connected(self, info: DeviceInfo | None) -> None:
        connected = info is not None
        self._connected = connected
        self.connect_btn.setEnabled(not connected)
        self.disconnect_btn.setEnabled(connected)
        self.refresh_btn.setEnabled(connected)
        for w in (self.sim_radio, self.real_radio):
            w.setEnabled(not connected)
        for w in (self.scene, self.seed, self.realistic, self.galvo_port, self.camera_addr, self.geometry_file,
                  self.detector_addr, self.detector_browse):
            w.setEnabled(False)
        if connected:
            self._sensor = info.sensor
            size = (f"{info.n_channels} input channel{'s' if info.n_channels != 1 else ''}" if info.confocal
                    else f"{info.n_pixels} px × {info.n_bins} bins")
            self._identity = {"galvo": f"{info.galvo_identity}\n{info.galvo_address}",
                              "camera": f"{info.camera_identity}\n{info.camera_address}, {size}"}
            self.notes.setText("\n".join(info.notes) + (f"\nsimulated scene: {info.scene}" if info.scene else ""))
            self.galvo_text.setText(f"galvo: {self._identity['galvo']}")
            self.camera_text.setText(f"{self._sensor}: {self._identity['camera']}")
            self.galvo_light.set_state("ok")
            self.camera_light.set_state("ok")
        else:
            self._identity = {"galvo": "", "camera": ""}
            self._sensor = "camera"
            self.galvo_text.setText("galvo: not connected")
            self.camera_text.setText("camera: not connected")
            self.notes.setText("")
            self.galvo_light.set_state("off")
            self.camera_light.set_state("off")
            self._mode_changed()

    def set_busy(self, busy: bool, connected: bool) -> None:
        self.connect_btn.setEnabled(not busy and not connected)
        self.disconnect_btn.setEnabled(not busy and connected)
        self.refresh_btn.setEnabled(not busy and connected)

    def set_status(self, st: DeviceStatus) -> None:
        if not getattr(self, "_connected", False):
            return          # a status read that finished after the devices were disconnected: stale
        self.galvo_light.set_state("ok" if st.galvo_ok else "fault")
        self.camera_light.set_state("ok" if st.camera_ok else "fault")
        self.galvo_text.setText(f"galvo: {self._identity['galvo']}\n{st.galvo_text}")
        self.camera_text.setText(f"{self._sensor}: {self._identity['camera']}\n{st.camera_text}")

    def set_scanning(self) -> None:
        """The devices are in use by a scan: their last status read is stale until it ends."""
        for name, label in (("galvo", self.galvo_text), ("camera", self.camera_text)):
            shown = self._sensor if name == "camera" else name
            label.setText(f"{shown}: {self._identity[name]}\nin use by the scan")

    def device_fault(self, device: DeviceRole, text: str, recovered: bool = False) -> None:
        """A fault (or, ``recovered``, its reconnect) of ``device`` seen during the scan; ``text`` is shown."""
        device = DeviceRole(device)
        light = self.galvo_light if device == DeviceRole.GALVO else self.camera_light
        label = self.galvo_text if device == DeviceRole.GALVO else self.camera_text
        name = "galvo" if device == DeviceRole.GALVO else "camera"
        shown = "galvo" if device == DeviceRole.GALVO else "detector" if device == DeviceRole.DETECTOR else "camera"
        light.set_state("warn" if recovered else "fault")
        label.setText(f"{shown}: {self._identity[name]}\n{'recovered: ' if recovered else 'fault: '}{text}")


class ProtocolPanel(QtWidgets.QWidget):
    load_requested = QtCore.Signal(str)      # path or shipped name
    dry_run_requested = QtCore.Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        self.shipped = QtWidgets.QComboBox()
        self.shipped.addItem("(shipped protocols)")
        if PROTOCOLS_DIR.is_dir():
            self.shipped.addItems(sorted(p.stem for p in PROTOCOLS_DIR.glob("*.toml")))
        self.path = QtWidgets.QLineEdit()
        self.path.setPlaceholderText("protocol .toml file")
        self.browse = QtWidgets.QPushButton("Open…")
        self.load_btn = QtWidgets.QPushButton("Load")
        self.dry_btn = QtWidgets.QPushButton("Dry run")
        self.dry_btn.setEnabled(False)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.path, 1)
        row.addWidget(self.browse)
        row.addWidget(self.load_btn)
        self.settings = QtWidgets.QTreeWidget()
        self.settings.setHeaderLabels(["setting", "value"])
        self.settings.setRootIsDecorated(True)
        self.settings.setMinimumHeight(120)
        self.dry_result = QtWidgets.QLabel("")
        self.dry_result.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addWidget(self.shipped)
        lay.addLayout(row)
        lay.addWidget(self.settings, 1)
        lay.addWidget(self.dry_btn)
        lay.addWidget(self.dry_result)
        self.shipped.activated.connect(self._pick_shipped)
        self.browse.clicked.connect(self._browse)
        self.load_btn.clicked.connect(lambda: self.load_requested.emit(self.path.text().strip()))
        self.path.returnPressed.connect(lambda: self.load_requested.emit(self.path.text().strip()))
        self.dry_btn.clicked.connect(self.dry_run_requested)

    def _pick_shipped(self, index: int) -> None:
        if index > 0:
            name = self.shipped.itemText(index)
            self.path.setText(str(PROTOCOLS_DIR / f"{name}.toml"))
            self.load_requested.emit(name)

    def _browse(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open a scan protocol", str(PROTOCOLS_DIR),
                                                        "Scan protocols (*.toml);;All files (*)")
        if path:
            self.path.setText(path)
            self.load_requested.emit(path)

    def show_protocol(self, protocol: Protocol | None) -> None:
        self.settings.clear()
        self.dry_result.setText("")
        if protocol is None:
            return
        if getattr(protocol, "is_confocal", False):
            self._show_sections(confocal_sections(protocol))
            return
        cam, cal = protocol.camera, protocol.calibration
        sections = [
            ("protocol", [("name", protocol.name), ("description", protocol.description),
                          ("positions", str(protocol.n_positions)), ("output", protocol.output),
                          ("simulated scene", protocol.scene or "—")]),
            ("camera", [("time range", f"{cam.time_range_s * 1e9:g} ns"), ("MCP gain", str(cam.mcp_gain)),
                        ("exposure", f"{cam.exposure_s * 1e3:g} ms"), ("frames summed", str(cam.frames_summed)),
                        ("trigger", cam.trigger), ("trigger delay", f"{cam.trigger_delay_s * 1e9:g} ns")]),
            ("calibration", [("jitter tolerance", f"{cal.jitter_tolerance_s * 1e12:g} ps"),
                             ("power tolerance", f"± {cal.power_tolerance:g}"),
                             ("spot shift tolerance", f"{cal.spot_shift_tolerance_px:g} px"),
                             ("max retakes", str(cal.max_retakes)),
                             ("re-calibrate every", f"{cal.reference_every} positions" if cal.reference_every
                              else "only when needed")]),
        ]
        spots = protocol.spots_m
        sections[0][1].append(("wall spots", f"x {spots[:, 0].min() * 1e3:.0f}…{spots[:, 0].max() * 1e3:.0f} mm, "
                                             f"y {spots[:, 1].min() * 1e3:.0f}…{spots[:, 1].max() * 1e3:.0f} mm"))
        self._show_sections(sections)

    def _show_sections(self, sections) -> None:
        for title, rows in sections:
            top = QtWidgets.QTreeWidgetItem([title, ""])
            for k, v in rows:
                top.addChild(QtWidgets.QTreeWidgetItem([k, v]))
            self.settings.addTopLevelItem(top)
            top.setExpanded(True)
        self.settings.resizeColumnToContents(0)

    def show_dry_run(self, report) -> None:
        if report.ok:
            self.dry_result.setStyleSheet("color: #2e7d32;")
            self.dry_result.setText(f"dry run passed: all {report.positions} positions within the galvo's limits "
                                    "and on the wall")
        else:
            self.dry_result.setStyleSheet("color: #c62828;")
            more = f"\n(and {len(report.problems) - 5} more)" if len(report.problems) > 5 else ""
            self.dry_result.setText("dry run found problems:\n" + "\n".join(report.problems[:5]) + more)


def confocal_sections(protocol) -> list[tuple[str, list[tuple[str, str]]]]:
    """The settings a confocal protocol shows: its raster, its detector settings, its reference checks."""
    tc, ref = protocol.tcspc, protocol.reference
    return [
        ("protocol", [("name", protocol.name), ("description", protocol.description),
                      ("raster", f"{protocol.points} × {protocol.points} points over {protocol.side_m * 1e3:g} mm "
                                 f"(pitch {protocol.pitch_m * 1e3:.3g} mm), centre "
                                 f"({protocol.centre_m[0] * 1e3:g}, {protocol.centre_m[1] * 1e3:g}) mm"),
                      ("positions", str(protocol.n_positions)), ("output", protocol.output),
                      ("simulated scene", protocol.scene or "—")]),
        ("detector", [("dwell", f"{tc.dwell_s * 1e3:g} ms per point"),
                      ("bin width", f"{tc.bin_width_s * 1e12:g} ps"), ("bins kept", str(tc.n_bins)),
                      ("gap after the direct reflection", f"{tc.direct_gap_s * 1e9:g} ns"),
                      ("max count rate", f"{tc.max_count_rate_hz:.4g} counts/s"), ("channel", str(tc.channel))]),
        ("reference", [("jitter tolerance", f"{ref.jitter_tolerance_s * 1e12:g} ps"),
                       ("power tolerance", f"± {ref.power_tolerance:g}"), ("max retakes", str(ref.max_retakes))]),
    ]


class RunPanel(QtWidgets.QWidget):
    start_requested = QtCore.Signal()
    pause_requested = QtCore.Signal()
    resume_requested = QtCore.Signal()
    abort_requested = QtCore.Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        self.out_path = QtWidgets.QLineEdit()
        self.out_path.setPlaceholderText("scan file to write (.h5)")
        self.out_browse = QtWidgets.QPushButton("…")
        self.settle = QtWidgets.QDoubleSpinBox()
        self.settle.setRange(0.0, 10_000.0)
        self.settle.setDecimals(0)
        self.settle.setSuffix(" ms")
        self.settle.setToolTip("extra wait after each galvo move, before the exposure")
        self.live = QtWidgets.QCheckBox("live reconstruction")
        self.live.setChecked(True)
        out_row = QtWidgets.QHBoxLayout()
        out_row.addWidget(self.out_path, 1)
        out_row.addWidget(self.out_browse)
        form = QtWidgets.QFormLayout()
        form.addRow("output", out_row)
        form.addRow("settle", self.settle)
        form.addRow("", self.live)
        self.start_btn = QtWidgets.QPushButton("Start")
        self.pause_btn = QtWidgets.QPushButton("Pause")
        self.resume_btn = QtWidgets.QPushButton("Resume")
        self.abort_btn = QtWidgets.QPushButton("Abort")
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.start_btn, self.pause_btn, self.resume_btn, self.abort_btn):
            buttons.addWidget(b)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.progress.setFormat("%v / %m positions")
        self.state_label = QtWidgets.QLabel("idle")
        self.state_label.setWordWrap(True)           # a pause names its cause in a sentence
        self.time_left = QtWidgets.QLabel("")
        info = QtWidgets.QHBoxLayout()
        info.addWidget(self.state_label, 1)
        info.addWidget(self.time_left)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addLayout(info)
        lay.addStretch(1)
        self.start_btn.clicked.connect(self.start_requested)
        self.pause_btn.clicked.connect(self.pause_requested)
        self.resume_btn.clicked.connect(self.resume_requested)
        self.abort_btn.clicked.connect(self.abort_requested)
        self.out_browse.clicked.connect(self._browse)
        self.set_state("idle", can_start=False)

    def _browse(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Scan file to write", self.out_path.text(),
                                                        "Scan files (*.h5)")
        if path:
            self.out_path.setText(path)

    def set_state(self, state: str, *, can_start: bool, detail: str = "") -> None:
        """state: idle | running | pausing | paused | done | aborted | failed."""
        self.state = state
        running = state in ("starting", "running", "pausing", "paused")
        self.start_btn.setEnabled(can_start and not running)
        self.pause_btn.setEnabled(state == "running")
        self.resume_btn.setEnabled(state == "paused")
        self.abort_btn.setEnabled(running)
        for w in (self.out_path, self.out_browse, self.settle, self.live):
            w.setEnabled(not running)
        self.state_label.setText(state + (f": {detail}" if detail else ""))

    def set_progress(self, done: int, total: int, seconds_left: float | None) -> None:
        self.progress.setRange(0, max(1, total))
        self.progress.setValue(done)
        if seconds_left is None or not math.isfinite(seconds_left):
            self.time_left.setText("")
        else:
            m, s = divmod(int(round(seconds_left)), 60)
            self.time_left.setText(f"about {m} min {s:02d} s left" if m else f"about {s} s left")


class EventLog(QtWidgets.QPlainTextEdit):
    """Every scan event and message, newest last; faults and errors in colour."""

    COLOURS = {"rejected": "#c62828", "fault": "#c62828", "failed": "#c62828", "error": "#c62828",
               "retake": "#ef6c00", "paused": "#ef6c00", "recalibrate": "#ef6c00", "aborted": "#ef6c00",
               "reconnected": "#2e7d32", "done": "#2e7d32", "accepted": "#1565c0", "reference": "#6a1b9a"}

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setReadOnly(True)
        self.setMaximumBlockCount(10_000)
        # whole lines: long ones wrap at the panel's width (at any character when a word is longer than it)
        self.setLineWrapMode(QtWidgets.QPlainTextEdit.LineWrapMode.WidgetWidth)
        self.setWordWrapMode(QtGui.QTextOption.WrapMode.WrapAtWordBoundaryOrAnywhere)
        self._pending: list[str] = []

    def line_at(self, pos: QtCore.QPoint) -> str:
        """The whole event line (its text) under ``pos``, in the viewport's coordinates."""
        return self.cursorForPosition(pos).block().text()

    def viewportEvent(self, event: QtCore.QEvent) -> bool:  # noqa: N802 - Qt's name
        if event.type() == QtCore.QEvent.Type.ToolTip:  # the hovered line, whole, as its tooltip
            text = self.line_at(event.pos())
            if text:
                QtWidgets.QToolTip.showText(event.globalPos(), text, self.viewport())
            else:
                QtWidgets.QToolTip.hideText()
            return True
        return super().viewportEvent(event)

    def add(self, kind: str, message: str, position: int = -1, when: str = "") -> None:
        """Queue a line (drawn by :meth:`render`)."""
        when = when[11:19] if len(when) >= 19 else _dt.datetime.now().strftime("%H:%M:%S")
        where = f"position {position}: " if position >= 0 and "position" not in message else ""
        colour = self.COLOURS.get(kind, "#222222")
        self._pending.append(f'<span style="color:#777">{when}</span> <b style="color:{colour}">[{html.escape(kind)}]'
                             f'</b> <span style="color:{colour if colour != "#1565c0" else "#222"}">'
                             f'{html.escape(where + message)}</span>')

    def render(self) -> bool:
        if not self._pending:
            return False
        lines, self._pending = self._pending, []
        bar = self.verticalScrollBar()
        follow = bar.value() >= bar.maximum() - 4
        for line in lines:
            self.appendHtml(line)
        if follow:
            bar.setValue(bar.maximum())
        return True


class Banner(QtWidgets.QFrame):
    """A message strip at the top of the window: what happened and what to do (never a traceback)."""

    STYLES = {"error": ("#fdecea", "#b71c1c"), "warning": ("#fff4e5", "#8a5300"), "info": ("#e8f5e9", "#1b5e20")}

    def __init__(self, parent=None):
        super().__init__(parent)
        self.label = QtWidgets.QLabel()
        self.label.setWordWrap(True)
        self.label.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.dismiss = QtWidgets.QPushButton("Dismiss")
        self.dismiss.clicked.connect(self.hide)
        lay = QtWidgets.QHBoxLayout(self)
        lay.setContentsMargins(8, 4, 8, 4)
        lay.addWidget(self.label, 1)
        lay.addWidget(self.dismiss, 0, QtCore.Qt.AlignmentFlag.AlignTop)
        self.level = ""
        self.title = ""
        self.hide()

    def show_message(self, level: str, title: str, message: str, remedy: str = "") -> None:
        bg, fg = self.STYLES[level]
        self.level, self.title = level, title
        self.setStyleSheet(f"Banner {{ background: {bg}; border: 1px solid {fg}; border-radius: 4px; }}"
                           f"QLabel {{ color: {fg}; }}")
        text = f"<b>{html.escape(title)}</b>: {html.escape(message)}"
        if remedy:
            text += f"<br><i>What to do:</i> {html.escape(remedy)}"
        self.label.setText(text)
        self.show()

    def show_report(self, report: ErrorReport) -> None:
        self.show_message("error", report.title, report.message, report.remedy)

    def title_is(self, title: str) -> bool:
        return self.title == title

    def plain_text(self) -> str:
        """The banner's text without markup."""
        return html.unescape(re.sub(r"<[^>]+>", " ", self.label.text()))


def unique_path(path: Path) -> Path:
    """``path``, or ``name-1.h5``, ``name-2.h5``… if it exists (a new scan never overwrites one).

    A ``path`` that is itself such a numbered name (``paper-60-1.h5`` while ``paper-60.h5`` exists) counts
    on from its base name, so suffixes never pile up (``paper-60-2.h5``, not ``paper-60-1-1.h5``)."""
    path = Path(path)
    if not path.exists():
        return path
    stem = path.stem
    numbered = re.fullmatch(r"(.+)-(\d+)", stem)
    if numbered and path.with_name(numbered.group(1) + path.suffix).exists():
        stem = numbered.group(1)
    for k in range(1, 10_000):
        cand = path.with_name(f"{stem}-{k}{path.suffix}")
        if not cand.exists():
            return cand
    return path
