"""The bench window's files: open a finished scan or reconstruction into the views (off the GUI thread), the
File menu, export a view as an image or the shown reconstruction as the figure of ``nlos-lab plot``, and the
last protocol and files remembered in the window's settings.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from nlos_lab.ui.errors import ErrorReport, describe_error
from nlos_lab.ui.files import FileLoader, LoadedReconstruction, LoadedScan
from nlos_lab.ui.settings import text_value
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.acquisition.events import EventKind
from nlos_lab.errors import NlosLabError
from nlos_lab.reconstruct.world_views import column_points
from nlos_lab.saturation import saturated_share

#: image formats the view export writes (by the file name's suffix)
EXPORT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
SCAN_FILES = "Scan files (*.h5 *.hdf5);;All files (*)"


class FilesRoom(QtCore.QObject):
    """File menu ↔ the file loader and the views, for the window ``win``."""

    def __init__(self, win):
        super().__init__(win)
        self.win = win
        self.loader = FileLoader(self)
        self.shown_reconstruction = None          # (reconstruction, name) in the views, for the figure export
        self.loader.loaded.connect(self._on_file_loaded, QtCore.Qt.ConnectionType.QueuedConnection)
        self.loader.error.connect(win.show_error, QtCore.Qt.ConnectionType.QueuedConnection)

    def add_file_menu(self, menu_bar) -> None:
        win = self.win
        m = menu_bar.addMenu("&File")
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
        m.addAction("&Quit", win.close).setShortcut(QtGui.QKeySequence.StandardKey.Quit)

    def set_enabled(self, enabled: bool) -> None:
        """Opening and resuming files is offered while no scan runs (its views are live)."""
        for action in (self.open_scan_action, self.open_recon_action, self.resume_action):
            action.setEnabled(enabled)

    # what the window remembers --------------------------------------------------------------------------
    def remember(self, key: str, value) -> None:
        """Remember the last ``key`` ("protocol", "scan", "reconstruction"): a path or a shipped name."""
        settings = self.win.settings
        if settings is not None and value:
            settings.setValue(f"files/{key}", str(value))
            settings.sync()

    def remembered(self, key: str) -> str:
        return text_value(self.win.settings, f"files/{key}")

    def restore_remembered(self) -> None:
        """The last protocol, in the protocol panel's field (not loaded)."""
        last = self.remembered("protocol")
        if last and not self.win.protocol_panel.path.text():
            self.win.protocol_panel.path.setText(last)

    def dialog_folder(self, *keys: str) -> str:
        """Where a file dialog starts: the folder of the last of ``keys`` remembered that still exists."""
        for key in keys:
            last = self.remembered(key)
            if last and Path(last).parent.is_dir() and Path(last).suffix:
                return str(Path(last).parent)
        return str(self.win.output_dir)

    # opening files --------------------------------------------------------------------------------------
    def _open_scan_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self.win, "Open a scan file", self.dialog_folder("scan"),
                                                        SCAN_FILES)
        if path:
            self.open_file(path, "scan")

    def _open_recon_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self.win, "Open a reconstruction file",
                                                        self.dialog_folder("reconstruction", "scan"),
                                                        "Reconstruction files (*.h5 *.hdf5);;All files (*)")
        if path:
            self.open_file(path, "reconstruction")

    def _resume_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self.win, "Resume a partial scan file",
                                                        self.dialog_folder("scan"), SCAN_FILES)
        if path:
            self.win.resume_scan(path)

    def open_file(self, path, kind: str) -> bool:
        """Open a finished ``kind`` ("scan" or "reconstruction") file into the views (off the GUI thread)."""
        win = self.win
        if win.session.scan_running:
            win.show_error(ErrorReport("File not opened", "a scan is running and its views are live",
                                       "Wait for the scan to end (or abort it), then open the file."))
            return False
        if not self.loader.open(path, kind):
            win.show_error(ErrorReport("File not opened", "another file is still loading", "Wait a moment."))
            return False
        win.statusBar().showMessage(f"opening {path}…")
        self.remember("reconstruction" if kind == "reconstruction" else "scan", Path(path).resolve())
        return True

    @QtCore.Slot(object)
    def _on_file_loaded(self, result) -> None:
        win = self.win
        if isinstance(result, LoadedScan):
            scan = result.scan
            self._show_scan(result)
            if result.snapshot is not None:
                snap = result.snapshot
                win.recon.show_volume(snap.grid, snap.filtered, snap.confidence, snap.depth_map,
                                      f"{result.path.name}: coarse reconstruction of {snap.positions} positions")
                win.surface3d.show_points(column_points(snap.depth_map, snap.grid)[0],
                                          f"{result.path.name}: surface points of the coarse reconstruction")
            else:
                win.recon.clear()
                win.surface3d.clear()
            acquired = f"{int(scan.acquired.sum())} of {scan.setup.n_positions} positions"
            if scan.acquired.any() and not getattr(scan, "is_paired", False):
                win.postscan.set_source(result.path, acquired)
            win.banner.show_message("info", "Scan file opened", f"{result.path}: {acquired} acquired")
            win.statusBar().showMessage(f"showing {result.path}")
        elif isinstance(result, LoadedReconstruction):
            self.show_reconstruction(result.recon, result.path.name)
            if result.scan is not None:
                self._show_scan(result.scan)
                win.postscan.set_source(result.scan.path, "the source scan of the reconstruction")
            else:
                win.streak.clear()
                win.calibration.clear()
            win.banner.show_message("info", "Reconstruction file opened", str(result.path),
                                    f"Streak images not shown: {result.scan_note}." if result.scan_note else "")
            win.statusBar().showMessage(f"showing {result.path}")

    def show_reconstruction(self, rec, name: str) -> None:
        """A finished reconstruction (file or result) in the reconstruction and 3D views."""
        method = (rec.parameters or {}).get("method", "?")
        preset = (rec.parameters or {}).get("preset", "")
        what = f"{name}: reconstruction ({method}{', ' + preset if preset else ''}; {len(rec.points)} surface points)"
        self.win.recon.show_volume(rec.grid, rec.filtered, rec.confidence, rec.depth_map, what)
        self.win.surface3d.show_points(rec.points, f"{name}: surface points")
        self.shown_reconstruction = (rec, name)

    def _show_scan(self, loaded: LoadedScan) -> None:
        win = self.win
        scan = loaded.scan
        setup = scan.setup
        win.scan.scan_info = None
        win.streak.clear()
        win.calibration.clear()
        win.streak.set_geometry(setup.time_start_s, setup.time_bin_s, setup.n_positions, scan.calibration_spot)
        acquired = [int(i) for i in np.flatnonzero(scan.acquired)]
        for i in acquired:
            win.streak.add_accepted(i, scan.images[i])
            win.calibration.set_saturation(i, float(saturated_share(scan.images[i])))
        win.streak.follow.setChecked(False)
        if acquired:
            win.streak.position.setValue(acquired[-1])
        win.streak._pending = True
        kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in scan.events["kind"]]
        if EventKind.ACCEPTED in kinds:
            for ev, kind in zip(scan.events, kinds, strict=True):
                if kind in (EventKind.ACCEPTED, EventKind.REJECTED) and int(ev["position"]) >= 0:
                    win.calibration.add(kind, int(ev["position"]), float(ev["jitter_s"]), float(ev["power"]))
        else:  # a scan without an event record (e.g. simulated): its stored corrections
            for i in acquired:
                win.calibration.add("accepted", i, float(scan.jitter_s[i]), float(scan.power[i]))
        win.run_panel.set_progress(len(acquired), setup.n_positions, None)
        win.log.add("open", f"{loaded.path}: {len(acquired)} of {setup.n_positions} positions, "
                            f"{len(kinds)} calibration events")
        for ev, kind in zip(scan.events, kinds, strict=True):
            if kind in (EventKind.REJECTED, EventKind.FAULT, EventKind.PAUSED, EventKind.FAILED, EventKind.ABORTED):
                reason = (ev["reason"].decode(errors="replace") if isinstance(ev["reason"], bytes)
                          else str(ev["reason"]))
                win.log.add(kind, reason, int(ev["position"]), ev["time"].decode() if isinstance(
                    ev["time"], bytes) else str(ev["time"]))

    # export ---------------------------------------------------------------------------------------------
    def _export_dialog(self, which: str) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self.win, "Export the view as an image",
                                                        str(self.win.output_dir / f"{which}.png"),
                                                        "Images (*.png *.jpg *.bmp)")
        if path:                                    # the dialog has asked before replacing a file
            self.export_view(path, which, overwrite=True)

    def export_view(self, path, which: str = "recon", *, overwrite: bool = False) -> bool:
        """Write what the view ``which`` shows now ("recon", "surface3d", "streak", "calibration", "window") as
        an image file; the format follows the suffix (.png, .jpg, .bmp). An existing file is refused unless
        ``overwrite``."""
        win = self.win
        path = Path(path)
        try:
            if path.suffix.lower() not in EXPORT_SUFFIXES:
                raise NlosLabError(f"cannot write a {path.suffix or 'suffix-less'} image ({path.name}); "
                                   f"name the file with one of {', '.join(EXPORT_SUFFIXES)}")
            if path.exists() and not overwrite:
                raise NlosLabError(f"{path} already exists; refusing to overwrite it (pick another name)")
            if not path.parent.is_dir():
                raise NlosLabError(f"the folder {path.parent} does not exist")
            widget = {"recon": win.recon, "surface3d": win.surface3d, "streak": win.streak,
                      "calibration": win.calibration, "window": win}[which]
            win.refresh_views()
            for view in (win.streak, win.calibration, win.recon, win.surface3d):
                view.render()                      # draw anything still pending before the grab
            if which in win.docks:                  # a view behind another tab: bring it up, laid out
                win.docks[which].show()
                win.docks[which].raise_()
                QtWidgets.QApplication.sendPostedEvents()
                QtWidgets.QApplication.processEvents()
            if not widget.grab().save(str(path)):
                raise NlosLabError(f"Qt could not write {path}")
        except Exception as err:  # noqa: BLE001 - shown in the window
            win.show_error(describe_error(err, "View not exported"))
            return False
        win.log.add("note", f"exported the {which} view to {path}")
        win.statusBar().showMessage(f"exported {path}")
        return True

    def _export_figure_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self.win, "Export the reconstruction as a figure",
                                                        str(self.win.output_dir / "reconstruction.png"),
                                                        "Figures (*.png *.svg *.pdf)")
        if path:                                    # the dialog has asked before replacing a file
            self.export_figure(path, overwrite=True)

    def export_figure(self, path, *, overwrite: bool = False) -> bool:
        """Write the shown reconstruction as the publication figure of ``nlos-lab plot``
        (nlos_lab.reconstruct.figures: world-frame mm, scale and colour bars; .png, .svg or .pdf)."""
        from nlos_lab.reconstruct.figures import write_figure

        win = self.win
        if self.shown_reconstruction is None:
            win.show_error(ErrorReport("Figure not exported", "no reconstruction is shown",
                                       "Open a reconstruction file, or run the final reconstruction, first."))
            return False
        rec, name = self.shown_reconstruction
        try:
            write_figure(rec, path, overwrite=overwrite, recon_name=name)
        except Exception as err:  # noqa: BLE001 - shown in the window
            win.show_error(describe_error(err, "Figure not exported"))
            return False
        win.log.add("note", f"exported the figure of {name} to {path}")
        return True
