"""The bench window's scan: start, pause, resume, abort, resume a partial file, hold a scan whose run ended on a
device, and show its progress and its live views.

What to do is decided from each event's fields (kind, cause, device, position); its message is only shown. A
run that a device ended where the runner cannot pause (inside a re-calibration) is held as paused: Resume
reconnects the device and finishes the file as ``nlos-lab scan --resume`` does, Abort leaves it.

A confocal scan (a time-resolved detector's bench) runs with the same controls and events; its live views are
the histogram in the streak image's place and the reconstruction of its completed rows.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from nlos_lab.ui.errors import ErrorReport, describe_error
from nlos_lab.ui.faults import device_name, fault_sentence
from nlos_lab.ui.panels import unique_path
from nlos_lab.ui.session import ScanInfo
from PySide6 import QtCore

from nlos_lab.acquisition.events import EventKind, PauseCause, ScanState
from nlos_lab.errors import NlosLabError
from nlos_lab.reconstruct.world_views import column_points
from nlos_lab.saturation import saturated_share


class ScanRoom(QtCore.QObject):
    """Run panel ↔ the scan of the bench session, for the window ``win``."""

    def __init__(self, win):
        super().__init__(win)
        self.win = win
        self.last_outcome = None
        self.scan_info: ScanInfo | None = None
        self.done = 0                              # positions acquired in the scan file
        self.already = 0                           # of those, acquired before this run (a resumed file)
        self.active_s = 0.0                        # time running (pauses left out) before running_since
        self.running_since: float | None = None
        self.fault_position = -1                   # where the last device fault of the scan happened
        self.failed_device = None                  # the device a failed run gave up on (its failed event)
        # (file, device, position) of a scan whose run ended on a device: held as paused until Resume or Abort
        self.held_scan: tuple[Path, object, int] | None = None
        rp, s, q = win.run_panel, win.session, QtCore.Qt.ConnectionType.QueuedConnection
        rp.start_requested.connect(self.start_scan)
        rp.pause_requested.connect(self._pause)
        rp.resume_requested.connect(self._resume)
        rp.abort_requested.connect(self._abort)
        s.scan_started.connect(self._on_scan_started, q)
        s.scan_event.connect(self._on_scan_event, q)
        s.scan_finished.connect(self._on_scan_finished, q)
        s.snapshot.connect(self._on_snapshot, q)
        s.rates.connect(self._on_rates, q)
        s.devices_back.connect(self._on_devices_back, q)

    def _resume_hint(self, path) -> str:
        sim = self.win.session.info is not None and self.win.session.info.mode == "sim"
        return f"Finish it later with: nlos-lab scan --resume {path}" + (" --sim" if sim else "")

    @QtCore.Slot()
    def start_scan(self) -> bool:
        win, protocol = self.win, self.win.protocol
        if protocol is None:
            win.show_error(ErrorReport("Scan not started", "no protocol is loaded", "Load a protocol first."))
            return False
        out = win.run_panel.out_path.text().strip()
        if not out:
            out = str(unique_path(win.output_dir / Path(protocol.output).name))
            win.run_panel.out_path.setText(out)
        info = win.session.info
        confocal = getattr(protocol, "is_confocal", False)
        if info is not None and confocal != info.confocal:
            win.show_error(ErrorReport(
                "Scan not started", f"{protocol.name} is a {'confocal raster' if confocal else 'streak scan'}; the "
                f"connected bench has a {info.sensor}",
                "Disconnect, then connect a time-resolved detector (Devices → detector) for a confocal protocol, or "
                "the camera (detector field empty) for a streak protocol; then load the protocol again."))
            return False
        if (info is not None and info.mode == "sim" and not info.confocal and protocol.scene
                and protocol.scene != info.scene):
            win.show_error(ErrorReport("Scan not started", f"the protocol names the scene {protocol.scene}, "
                                       f"the simulated rig shows {info.scene}",
                                       "Disconnect and connect the simulated rig again (it then takes the "
                                       "protocol's scene), or load the protocol again."))
            return False
        ok = win.session.start_scan(protocol, Path(out), settle_s=win.run_panel.settle.value() / 1000,
                                    live=win.run_panel.live.isChecked())
        if ok:
            win.files.remember("scan", Path(out).resolve())
            self._scan_began(protocol.n_positions, 0, f"{protocol.name} into {out}")
        return ok

    def _scan_began(self, n_positions: int, already: int, what: str, *, keep_views: bool = False) -> None:
        win = self.win
        win.banner.hide()
        if not keep_views:          # a scan held after a device fault goes on in the views it drew
            for view in (win.streak, win.histogram, win.calibration, win.recon, win.surface3d):
                view.clear()
        self.fault_position, self.failed_device = -1, None
        win.streak.follow.setChecked(True)
        self.done, self.already, self.active_s, self.running_since = already, already, 0.0, time.monotonic()
        self.last_outcome = None
        win.run_panel.set_progress(already, n_positions, None)
        win.run_panel.set_state("starting", can_start=False)
        win.log.add("start", what)
        win.update_controls()

    def resume_scan(self, path, *, keep_views: bool = False) -> bool:
        """Finish the partial scan file ``path`` as ``nlos-lab scan --resume`` does: with the protocol stored in
        it and, for a simulated scan, on the simulated rig it was started on (its recorded scene, seed and rig;
        the window connects, or reconnects, to that rig first). A real-bench file needs its real devices."""
        from nlos_lab.acquisition.sequencer import check_same_bench, read_resume_info

        win, title = self.win, "Scan not resumed"
        session, connection = win.session, win.connection
        if session.scan_running:
            win.show_error(ErrorReport(title, "a scan is running", "Wait for it to end (or abort it) first."))
            return False
        try:
            plan = read_resume_info(path)
        except Exception as err:  # noqa: BLE001 - shown in the window
            win.show_error(describe_error(err, title))
            return False
        if plan.acquired >= plan.positions:
            win.show_error(ErrorReport(title, f"{plan.path} is complete: all {plan.positions} positions are "
                                       "acquired", "Open it (File → Open scan file) or reconstruct it."))
            return False
        info, bench = session.info, session.bench
        if plan.protocol.is_confocal:
            if info is None or not info.confocal:
                win.show_error(ErrorReport(title, f"{plan.path} is a confocal scan; the window is not connected to "
                                           "a time-resolved detector",
                                           "Connect the bench it was started on (Devices → detector), then resume; "
                                           f"or run: nlos-lab scan --resume {plan.path}"
                                           + (" --sim" if plan.simulated else "")))
                return False
            try:
                check_same_bench(plan, bench)
            except NlosLabError as err:
                win.show_error(describe_error(err, title))
                return False
        elif info is not None and info.confocal:
            win.show_error(ErrorReport(title, f"{plan.path} is a streak scan; the connected bench has a detector",
                                       "Disconnect the confocal bench, then resume (the window connects the rig "
                                       "the file was started on)."))
            return False
        elif plan.simulated:
            if info is not None and info.mode != "sim":
                win.show_error(ErrorReport(title, f"{plan.path} was started on the {plan.describe()}; the window "
                                           "is connected to real devices",
                                           "Disconnect the real devices; resuming then connects the simulated "
                                           "rig the file was started on."))
                return False
            try:
                same = bench is not None and check_same_bench(plan, bench) is None
            except NlosLabError:
                # opened for this file already: the scan runner then says what still differs
                same = bench is not None and connection.rig_opened_for == plan.path
            if not same:
                return connection.open_rig_to_resume(plan)
        elif info is None or info.mode != "real":
            win.show_error(ErrorReport(title, f"{plan.path} was recorded on a real bench",
                                       "Connect the real devices of that bench first, then resume."))
            return False
        if session.device_busy:
            connection.resume_when_idle(plan.path)
            return True
        connection.rig_opened_for = None
        ok = session.start_scan(None, plan.path, settle_s=win.run_panel.settle.value() / 1000,
                                live=win.run_panel.live.isChecked(), resume=True)
        if ok:
            win.files.remember("scan", Path(plan.path).resolve())
            self._scan_began(plan.positions, plan.acquired,
                             f"resuming {plan.protocol.name} in {plan.path}: {plan.positions - plan.acquired} of "
                             f"{plan.positions} positions to acquire", keep_views=keep_views)
        return ok

    def _pause(self) -> None:
        self.win.session.pause()
        self.win.run_panel.set_state("pausing", can_start=False, detail="after the current position")

    def _resume(self) -> None:
        win = self.win
        if self.held_scan is None:
            win.session.resume()
            return
        path, device, position = self.held_scan   # the run ended on the device: reconnect it, then resume the file
        sensor = "detector" if win.session.is_confocal else "camera"
        roles = [device] if device is not None else ["galvo", sensor]
        win.run_panel.set_state("pausing", can_start=False, detail=f"reconnecting the {device_name(device)}…")
        win.log.add("note", f"reconnecting the {device_name(device)} to resume {path.name}")
        if not win.session.reconnect_devices(roles):
            self.hold(path, device, position, still=True)

    @QtCore.Slot(object)
    def _on_devices_back(self, roles) -> None:
        held, self.held_scan = self.held_scan, None
        for role in roles:
            self.win.devices.device_fault(role, "reconnected", recovered=True)
        self.win.log.add("reconnected", ", ".join(device_name(r) for r in roles) + " answering again")
        if held is None:
            return
        path, device, position = held
        if not self.resume_scan(path, keep_views=True):
            self.hold(path, device, position, still=True)

    def hold(self, path: Path, device, position: int, *, still: bool = False) -> None:
        """The run ended because ``device`` gave up at ``position``: show it as a pause of the scan (Resume
        reconnects the device and finishes the file, as ``nlos-lab scan --resume`` would; Abort leaves it)."""
        win = self.win
        self.held_scan = (Path(path), device, position)
        sentence = fault_sentence(device, position, still=still)
        win.run_panel.set_state("paused", can_start=False, detail=sentence)
        win.run_panel.state_label.setToolTip(sentence)
        if device is not None:
            win.devices.device_fault(device, sentence)
        win.banner.show_message("error", "Scan paused", sentence,
                                f"The device's own words are in the event log. Resume reconnects the "
                                f"{device_name(device)} and retakes this position; Abort stops here. The "
                                f"{self.done} positions recorded so far are safe in {path}.")
        win.statusBar().showMessage("scan paused: " + sentence)
        win.update_controls()

    def _abort(self) -> None:
        win = self.win
        if self.held_scan is not None:
            path = self.held_scan[0]
            self.held_scan = None
            win.log.add("aborted", f"scan held after a device fault left as it is: {path}")
            win.run_panel.set_state("aborted", can_start=False, detail=f"{self.done} positions in {path}")
            win.banner.show_message("warning", "Scan aborted", f"{self.done} positions in {path}",
                                    self._resume_hint(path))
            win.update_controls()
            return
        win.session.abort()
        win.run_panel.set_state("pausing", can_start=False, detail="aborting after the current position")

    @QtCore.Slot(object)
    def _on_scan_started(self, info: ScanInfo) -> None:
        win = self.win
        self.scan_info = info
        setup = info.setup
        if info.protocol.is_confocal:
            from nlos_lab.acquisition.confocal import window_start_bin

            win.histogram.set_geometry(setup.time_bin_s, window_start_bin(win.session.bench, info.protocol))
            win.show_centre(True)
            cal = info.protocol.reference
        else:
            win.streak.set_geometry(setup.time_start_s, setup.time_bin_s, info.protocol.n_positions,
                                    info.calibration_spot)
            win.show_centre(False)
            cal = info.protocol.calibration
        win.calibration.set_tolerances(cal.jitter_tolerance_s, cal.power_tolerance)
        win.devices.set_scanning()
        win.run_panel.set_state("running", can_start=False, detail=f"{info.protocol.name} → {info.out_path.name}")
        win.post_panel.set_running(win.postscan.running, can_run=False)

    @QtCore.Slot(object)
    def _on_scan_event(self, ev) -> None:
        win = self.win
        kind = ev.kind
        confocal = self.scan_info is not None and self.scan_info.protocol.is_confocal
        if kind == EventKind.FRAME_ACQUIRED:
            if confocal:
                win.histogram.show_histogram(ev.image, f"live: point {ev.position}")
            else:
                where = f"position {ev.position}" if ev.position >= 0 else "calibration"
                win.streak.show_frame(ev.image, f"live: {where}, {ev.message}")
            return
        if kind != EventKind.CALIBRATION:
            win.log.add(kind, ev.message, ev.position, ev.time)
        if kind == EventKind.ACCEPTED:
            self.done += 1
            win.calibration.add("accepted", ev.position, ev.jitter_s, ev.power)
            if ev.image is not None and confocal:
                win.histogram.show_kept(ev.position, ev.image)
            elif ev.image is not None:
                win.streak.add_accepted(ev.position, ev.image)
                win.calibration.set_saturation(ev.position, float(saturated_share(ev.image)))
        elif kind == EventKind.REJECTED:
            win.calibration.add("rejected", ev.position, ev.jitter_s, ev.power)
        elif kind in (EventKind.FAULT, EventKind.RECONNECTED):
            if ev.position >= 0:
                self.fault_position = ev.position
            if ev.device is not None:
                win.devices.device_fault(ev.device, ev.message, recovered=kind == EventKind.RECONNECTED)
        elif kind == EventKind.FAILED:
            self.failed_device = ev.device    # set when a device gave up: the window holds the scan
        elif kind == EventKind.PAUSED:
            self._on_paused(ev)
        elif kind == EventKind.RESUMED:
            self.running_since = time.monotonic()
            win.run_panel.set_state("running", can_start=False)
            if win.banner.isVisible() and win.banner.title_is("Scan paused"):
                win.banner.hide()

    def _on_paused(self, ev) -> None:
        win = self.win
        self._stop_clock()
        win.run_panel.set_state("paused", can_start=False, detail=ev.message)
        win.run_panel.state_label.setToolTip(ev.message)
        by_operator = ev.cause == PauseCause.OPERATOR
        path = self.scan_info.out_path if self.scan_info is not None else "the scan file"
        if ev.cause == PauseCause.DEVICE:   # the device that kept failing, in a sentence
            sentence = fault_sentence(ev.device, ev.position)
            if ev.device is not None:
                win.devices.device_fault(ev.device, sentence)
            win.banner.show_message(
                "error", "Scan paused", sentence,
                f"The device's own words are in the event log. Resume retakes position {ev.position}; Abort "
                f"stops here. The {self.done} positions recorded so far are safe in {path}.")
            return
        if ev.device is not None:
            win.devices.device_fault(ev.device, ev.message)
        win.banner.show_message(
            "warning" if by_operator else "error", "Scan paused", ev.message,
            f"Press Resume to go on, or Abort to stop; the {self.done} positions recorded so far are safe "
            f"in {path}." if by_operator else
            f"Fix the cause (see the event log), then press Resume to retry this position, or Abort; the "
            f"{self.done} positions recorded so far are safe in {path}.")

    @QtCore.Slot(object)
    def _on_scan_finished(self, outcome) -> None:
        win = self.win
        self._stop_clock()
        self.last_outcome = outcome
        info = self.scan_info
        path = info.out_path if info is not None else "the scan file"
        if outcome is None:
            win.run_panel.set_state("failed", can_start=win.can_start())
        else:
            total = outcome.positions
            summary = f"{outcome.acquired} of {total} positions in {path}"
            win.run_panel.set_progress(outcome.acquired, total, None)
            win.run_panel.set_state(outcome.state, can_start=win.can_start(), detail=summary)
            if outcome.state == ScanState.DONE:
                win.banner.show_message("info", "Scan complete", summary)
            elif (outcome.state == ScanState.FAILED and self.failed_device is not None and info is not None
                  and info.out_path.exists() and outcome.acquired < total):
                # a device gave up where the runner cannot pause (a re-calibration): hold the scan as paused
                win.log.add("paused", f"the {device_name(self.failed_device)} gave up; the scan is held: "
                                      "Resume reconnects it and finishes the file")
                self.hold(info.out_path, self.failed_device, self.fault_position)
                win.update_controls()
                win.session.refresh_status()
                return
            elif outcome.state == ScanState.ABORTED:
                win.banner.show_message("warning", "Scan aborted", summary, self._resume_hint(path))
            else:
                win.show_error(describe_error(NlosLabError(outcome.reason or outcome.state), "Scan failed",
                                              data_note=f"The {outcome.acquired} positions recorded are safe "
                                                        f"in {path}."))
        if info is not None and info.out_path.exists():  # the next scan goes to a new file
            win.run_panel.out_path.setText(str(unique_path(info.out_path)))
            if outcome is not None and outcome.acquired > 0:
                win.postscan.set_source(info.out_path, f"{outcome.acquired} of {outcome.positions} positions")
        win.update_controls()
        win.session.refresh_status()

    def _stop_clock(self) -> None:
        if self.running_since is not None:
            self.active_s += time.monotonic() - self.running_since
            self.running_since = None

    def seconds_left(self) -> float | None:
        info = self.scan_info
        here = self.done - self.already          # positions acquired by this run (a resumed one had some)
        if info is None or here <= 0:
            return None
        active = self.active_s + (time.monotonic() - self.running_since if self.running_since else 0.0)
        return active / here * (info.protocol.n_positions - self.done)

    def show_progress(self) -> None:
        """Positions done and the time left of the running scan (from its pace so far, pauses left out)."""
        info = self.scan_info
        if info is not None and self.win.session.scan_running:
            left = self.seconds_left()
            self.win.run_panel.set_progress(self.done, info.protocol.n_positions,
                                            left if left is not None and math.isfinite(left) else None)

    @QtCore.Slot(object)
    def _on_rates(self, rates) -> None:
        self.win.histogram.show_rates(rates.sync_rate_hz, rates.channel_rates_hz)

    @QtCore.Slot(object)
    def _on_snapshot(self, snap) -> None:
        rows = getattr(snap, "rows", None)      # a confocal scan's: the reconstruction of its completed rows
        if rows is not None:
            caption = (f"live: {snap.method} of {rows} of {snap.n_rows} rows ({snap.positions} points, "
                       f"{snap.update_s:.2f} s)")
            where = f"live: surface points after {rows} rows"
        else:
            caption = (f"live: {snap.positions} positions backprojected "
                       f"({snap.update_s * 1e3:.0f} ms for the last)")
            where = f"live: surface points after {snap.positions} positions (coarse grid)"
        self.win.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map, caption)
        self.win.surface3d.show_points(column_points(snap.depth_map, snap.grid)[0], where)
