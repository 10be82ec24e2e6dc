"""The bench window's final reconstruction: the Final reconstruction panel ↔ the worker of
:mod:`nlos_lab.ui.postscan`, and its result in the reconstruction and 3D views.

One final reconstruction runs at a time and never while a scan runs (the scan owns the CPU and its file is
still being written).
"""

from __future__ import annotations

from nlos_lab.ui.errors import ErrorReport
from nlos_lab.ui.postscan import FinalReconstruction, FinishedReconstruction
from PySide6 import QtCore


class PostscanRoom(QtCore.QObject):
    """Final reconstruction panel ↔ :class:`FinalReconstruction`, for the window ``win``."""

    def __init__(self, win):
        super().__init__(win)
        self.win = win
        self.final = FinalReconstruction(self)
        self.final_result: FinishedReconstruction | None = None
        self.running = False                      # a final reconstruction started and not yet reported
        panel, q = win.post_panel, QtCore.Qt.ConnectionType.QueuedConnection
        panel.reconstruct_requested.connect(self.start)
        panel.cancel_requested.connect(self.final.cancel)
        self.final.progress.connect(panel.set_progress, q)
        self.final.finished.connect(self._on_done, q)
        self.final.cancelled.connect(self._on_cancelled, q)
        self.final.error.connect(self._on_error, q)

    @QtCore.Slot(str, str)
    def start(self, preset: str = "balanced", method: str = "auto") -> bool:
        """Reconstruct the panel's scan file with ``preset`` and ``method`` on a worker thread."""
        win, panel = self.win, self.win.post_panel
        path = panel.scan_path
        title = "Reconstruction not started"
        if path is None:
            win.show_error(ErrorReport(title, "no scan file to reconstruct",
                                       "Run a scan, or open a scan file (File → Open scan file)."))
            return False
        if win.session.scan_running:
            win.show_error(ErrorReport(title, "a scan is running", "Wait for it to end, then reconstruct."))
            return False
        if not self.final.start(path, preset, method):
            win.show_error(ErrorReport(title, "a reconstruction is already running", "Wait, or press Cancel."))
            return False
        self.running = True
        panel.set_running(True, can_run=False)
        panel.set_progress(0.0, f"reconstructing {path.name} (preset {preset}, method {method})…")
        win.log.add("note", f"final reconstruction of {path} started: preset {preset}, method {method}")
        win.update_controls()
        return True

    @QtCore.Slot(object)
    def _on_done(self, done: FinishedReconstruction) -> None:
        win, panel = self.win, self.win.post_panel
        self.running = False
        self.final_result = done
        rec = done.recon
        win.files.show_reconstruction(rec, done.out_path.name)
        win.docks["recon"].raise_()
        t = rec.timings.get("total_s", float("nan"))
        msg = (f"{done.out_path}: preset {done.preset}, method {done.method}, {len(rec.points)} surface points, "
               f"{t:.1f} s")
        panel.set_progress(1.0, f"written {done.out_path.name} ({t:.1f} s)")
        panel.set_running(False, can_run=self.can_reconstruct())
        win.banner.show_message("info", "Reconstruction complete", msg)
        win.log.add("done", f"final reconstruction: {msg}")
        for warning in done.warnings:       # a partial scan, saturated frames, a scene the wall cannot resolve
            win.log.add("warning", warning.message)
        win.update_controls()

    @QtCore.Slot(str)
    def _on_cancelled(self, what: str) -> None:
        self.running = False
        self.win.post_panel.set_progress(0.0, f"{what}; nothing was written")
        self.win.post_panel.set_running(False, can_run=self.can_reconstruct())
        self.win.log.add("note", what)
        self.win.update_controls()

    @QtCore.Slot(object)
    def _on_error(self, report: ErrorReport) -> None:
        self.running = False
        self.win.post_panel.set_progress(0.0, "failed: see the banner")
        self.win.post_panel.set_running(False, can_run=self.can_reconstruct())
        self.win.show_error(report)

    def set_source(self, path, note: str = "") -> None:
        """The scan file the final reconstruction panel works on."""
        self.win.post_panel.set_source(path, note)
        self.win.update_controls()

    def can_reconstruct(self) -> bool:
        return self.win.post_panel.scan_path is not None and not self.win.session.scan_running and not self.running

    def update_controls(self) -> None:
        if not self.running:
            self.win.post_panel.set_running(False, can_run=self.can_reconstruct())
