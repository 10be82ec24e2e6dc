"""The bench window's devices: connect, disconnect and reconnect the simulated rig or the real devices, show
what answered, inject faults into the simulated rig.

A reconnect closes the devices first and connects again once they are idle (the closing worker reports before
it is). A partial scan that waits for the rig it was recorded on is resumed once that rig has connected.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.ui.errors import ErrorReport
from nlos_lab.ui.session import DeviceInfo
from PySide6 import QtCore

from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED


class ConnectionRoom(QtCore.QObject):
    """Devices panel ↔ bench session, for the window ``win``."""

    def __init__(self, win):
        super().__init__(win)
        self.win = win
        self.pending_resume: Path | None = None    # resume this file once the right rig is connected
        self.rig_opened_for: Path | None = None    # the file whose recorded rig was opened last
        self.after_disconnect = None               # what to connect once the devices have closed
        self.reconnecting = False                  # closed, waiting for the devices to be idle to connect
        self.sim_actions = []
        devices, session = win.devices, win.session
        devices.connect_sim.connect(self.connect_sim)
        devices.connect_real.connect(self.connect_real)
        devices.connect_confocal.connect(self.connect_confocal)
        devices.disconnect_requested.connect(session.disconnect_bench)
        devices.refresh_requested.connect(session.refresh_status)
        q = QtCore.Qt.ConnectionType.QueuedConnection
        session.connected.connect(self._on_connected, q)
        session.disconnected.connect(self._on_disconnected, q)
        session.status_read.connect(devices.set_status, q)
        session.busy_changed.connect(self._on_busy, q)

    def add_simulation_menu(self, menu_bar) -> None:
        """The Simulation menu: faults injected into the simulated rig (enabled while it is connected)."""
        sim = menu_bar.addMenu("&Simulation")
        self.sim_actions = [
            sim.addAction("Laser pointing shift on the next frame (3 mm)",
                          lambda: self.inject(lambda b: b.rig.shift_pointing((0.003, 0.0, 0.0), n_frames=1),
                                              "pointing shift of 3 mm on the next frame")),
            sim.addAction("Stick the galvo's x servo",
                          lambda: self.inject(lambda b: b.sim_galvo.stick_servo("x"), "galvo x servo stuck")),
            sim.addAction("Free the galvo's servos",
                          lambda: self.inject(lambda b: b.sim_galvo.stick_servo(None), "galvo servos free")),
            sim.addAction("Unplug the camera", lambda: self.inject(lambda b: b.rig.camera.unplug(),
                                                                   "camera unplugged")),
            sim.addAction("Plug the camera back in", lambda: self.inject(lambda b: b.rig.camera.replug(),
                                                                         "camera plugged back in")),
        ]

    @property
    def simulated(self) -> bool:
        """The connected bench is the simulated rig (it takes injected faults)."""
        bench = self.win.session.bench
        return bench is not None and getattr(bench, "rig", None) is not None

    def inject(self, fn, what: str) -> None:
        if not self.simulated:
            self.win.show_error(ErrorReport("Fault injection", "only the simulated rig takes injected faults",
                                            "Connect the simulated rig first."))
            return
        fn(self.win.session.bench)
        self.win.log.add("note", f"injected: {what}")

    def forget_pending(self) -> None:
        """A connect or disconnect failed: the resume or reconnect waiting for it does not happen."""
        self.pending_resume = None
        self.after_disconnect = None

    @QtCore.Slot(str, int, bool)
    def connect_sim(self, scene: str = DEFAULT_SCENE, seed: int = DEFAULT_SEED, realistic_timing: bool = False) -> None:
        """Connect the simulated rig. The scene comes from where ``nlos-lab scan --sim`` takes it: the loaded
        protocol's [simulation] scene when it names one (else ``scene``, the Devices panel's choice)."""
        protocol = self.win.protocol
        if protocol is not None and protocol.scene:
            scene = protocol.scene
        self.win.statusBar().showMessage(f"connecting to the simulated rig (scene {scene})…")
        self.win.session.connect_sim(scene, seed, realistic_timing)

    def reconnect_sim(self, scene: str, seed: int, why: str) -> None:
        """Close the simulated rig and open it again on ``scene`` with ``seed`` (when it has closed)."""
        realistic = self.win.devices.realistic.isChecked()
        self.win.devices.seed.setValue(seed)
        self.reconnect(lambda: self.win.session.connect_sim(scene, seed, realistic), why)

    def reconnect(self, connect, why: str, *, tries: int = 50) -> None:
        """Close the devices, then call ``connect`` (once they have closed). While a device operation (a status
        read) is still running, wait for it (up to ``tries`` × 0.2 s)."""
        session = self.win.session
        if session.device_busy and tries > 0:
            QtCore.QTimer.singleShot(200, lambda: self.reconnect(connect, why, tries=tries - 1))
            return
        self.after_disconnect = connect
        self.win.log.add("note", why)
        self.win.banner.show_message("info", "Reconnecting the simulated rig", why)
        if not session.disconnect_bench():
            self.after_disconnect = None

    def open_rig_to_resume(self, plan) -> bool:
        """Connect (or reconnect) the simulated rig the partial scan ``plan`` (a ResumeInfo) was started on, and
        resume it once that rig is connected."""
        win, session = self.win, self.win.session
        self.pending_resume = plan.path
        if session.device_busy or self.after_disconnect is not None or self.reconnecting:
            QtCore.QTimer.singleShot(100, self.try_pending_resume)   # devices still settling
            return True
        self.rig_opened_for = plan.path
        settings = plan.sim_settings()
        win.devices.seed.setValue(settings["seed"])
        why = f"{plan.path.name} was started on the {plan.describe()}: "
        info = session.info
        if info is None:
            win.log.add("note", why + "connecting that rig")
            win.statusBar().showMessage(f"connecting to the simulated rig (scene {settings['scene']})…")
            session.connect_sim_to_resume(plan.path)
        else:
            self.reconnect(lambda: session.connect_sim_to_resume(plan.path),
                           why + f"reconnecting the simulated rig (it showed the scene {info.scene}, "
                                 f"seed {session.seed})")
        return True

    def resume_when_idle(self, path: Path) -> None:
        """Resume ``path`` on the connected bench once its device operation (a status read) is done."""
        self.pending_resume = path
        QtCore.QTimer.singleShot(100, self.try_pending_resume)

    @QtCore.Slot(str, str, str)
    def connect_real(self, galvo: str, camera: str, geometry: str = "") -> None:
        self.win.statusBar().showMessage(f"connecting to the galvo on {galvo} and the camera {camera}…")
        self.win.session.connect_real(galvo, camera, geometry)

    @QtCore.Slot(str, bool, str, str)
    def connect_confocal(self, detector: str, sim: bool = True, galvo: str = "", geometry: str = "") -> None:
        """A confocal bench: the time-resolved detector at ``detector`` behind the simulated GD-2 (``sim``) or
        the real one at ``galvo`` (with the bench geometry ``geometry``). The scene recorded for a simulated one
        is the loaded protocol's [simulation] scene, if it names one."""
        protocol = self.win.protocol
        scene = protocol.scene if sim and protocol is not None and protocol.scene else ""
        where = "the simulated GD-2" if sim else f"the galvo on {galvo}"
        self.win.statusBar().showMessage(f"connecting to {where} and the detector {detector}…")
        self.win.session.connect_confocal(detector, sim=sim, galvo_port=galvo, geometry_source=geometry, scene=scene)

    @QtCore.Slot(object)
    def _on_connected(self, info: DeviceInfo) -> None:
        win = self.win
        win.devices.set_connected(info)
        win.show_centre(info.confocal)
        win.log.add("connected", f"galvo {info.galvo_identity}; {info.sensor} {info.camera_identity}")
        for note in info.notes:
            win.log.add("note", note)
        win.statusBar().showMessage(f"connected ({'simulated rig' if info.mode == 'sim' else 'real devices'})")
        if win.banner.isVisible() and (win.banner.level == "error"
                                        or win.banner.title_is("Reconnecting the simulated rig")):
            win.banner.hide()
        win.update_controls()
        if self.pending_resume is not None and self.after_disconnect is None:
            QtCore.QTimer.singleShot(0, self.try_pending_resume)

    def try_pending_resume(self, tries: int = 100) -> None:
        """Resume the file waiting for its rig, once the devices are idle (their status read done)."""
        if self.pending_resume is None:
            return
        if self.win.session.device_busy and tries > 0:
            QtCore.QTimer.singleShot(100, lambda: self.try_pending_resume(tries - 1))
            return
        path, self.pending_resume = self.pending_resume, None
        self.win.resume_scan(path)

    @QtCore.Slot()
    def _on_disconnected(self) -> None:
        win = self.win
        win.devices.set_connected(None)
        win.log.add("disconnected", "devices closed")
        win.statusBar().showMessage("not connected")
        win.update_controls()
        connect, self.after_disconnect = self.after_disconnect, None
        # the closing worker reports before it is idle, and its last "not busy" may already have been handled:
        # settle the controls (or connect again) once it is idle, so Connect is never left disabled
        self._when_devices_idle(connect if connect is not None else win.update_controls)

    def _when_devices_idle(self, fn, tries: int = 100) -> None:
        """Call ``fn`` once no device operation runs (the closing worker reports before it is idle)."""
        if self.win.session.device_busy and tries > 0:
            self.reconnecting = True
            QtCore.QTimer.singleShot(50, lambda: self._when_devices_idle(fn, tries - 1))
            return
        self.reconnecting = False
        fn()

    @QtCore.Slot(bool)
    def _on_busy(self, busy: bool) -> None:
        status = self.win.statusBar()
        if not busy and status.currentMessage().startswith("connecting"):
            status.showMessage("connected" if self.win.session.is_connected else "not connected")
        self.win.update_controls()
