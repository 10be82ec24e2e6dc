"""Open finished files off the GUI thread: a scan file (its streak images, calibration history and a
quick reconstruction of it) or a reconstruction file (its stages, and its source scan if it is there).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from nlos_lab.ui.errors import describe_error
from nlos_lab.ui.session import background_priority
from PySide6.QtCore import QObject, Signal


@dataclass
class LoadedScan:
    path: Path
    scan: object                 # nlos_lab.scan.Scan
    snapshot: object = None      # nlos_lab.reconstruct.live.LiveSnapshot of the acquired positions (coarse grid)


@dataclass
class LoadedReconstruction:
    path: Path
    recon: object                # nlos_lab.reconstruct.recfile.ReconstructionFile
    scan: LoadedScan | None = None
    scan_note: str = ""          # why the source scan is not shown, if it is not


def load_scan(path, *, reconstruct: bool = True, params=None) -> LoadedScan:
    """Read a scan file; with ``reconstruct``, backproject its acquired positions on the coarse grid."""
    from nlos_lab.io.scanfile import read_scan

    path = Path(path)
    scan = read_scan(path)
    snap = None
    if reconstruct and scan.acquired.any():
        from nlos_lab.reconstruct.live import LiveReconstruction

        live = LiveReconstruction(scan.setup, usable_pixels=scan.usable_pixels(), params=params,
                                  min_interval_s=1e9)
        for i in map(int, scan.acquired.nonzero()[0]):
            live.submit(i, scan.corrected_image(i), float(scan.jitter_s[i]))
        snap = live.close()
        if live.error is not None:
            raise live.error
    return LoadedScan(path, scan, snap)


def load_reconstruction(path) -> LoadedReconstruction:
    from nlos_lab.reconstruct import read_reconstruction

    path = Path(path)
    recon = read_reconstruction(path)
    out = LoadedReconstruction(path, recon)
    source = Path(recon.source_scan) if recon.source_scan else None
    if source is not None and not source.is_absolute():
        source = path.parent / source
    if source is None:
        out.scan_note = "the file names no source scan"
    elif not source.is_file():
        out.scan_note = f"its source scan {source} is not there"
    else:
        try:
            out.scan = load_scan(source, reconstruct=False)
        except Exception as err:  # noqa: BLE001 - the reconstruction is still worth showing
            out.scan_note = f"its source scan {source} could not be read: {err}"
    return out


class FileLoader(QObject):
    """Loads one file at a time on a worker thread; reports by signals (connect them queued)."""

    loaded = Signal(object)      # LoadedScan | LoadedReconstruction
    error = Signal(object)       # ErrorReport

    def __init__(self, parent=None):
        super().__init__(parent)
        self._thread: threading.Thread | None = None
        self.params = None

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def open(self, path, kind: str) -> bool:
        """Start loading ``path``; ``kind`` "scan" or "reconstruction"."""
        if self.busy:
            return False
        title = f"Cannot open the {kind} file"

        def work():
            background_priority()
            try:
                result = load_scan(path, params=self.params) if kind == "scan" else load_reconstruction(path)
            except BaseException as err:  # noqa: BLE001 - shown in the window
                self.error.emit(describe_error(err, title))
                return
            self.loaded.emit(result)

        self._thread = threading.Thread(target=work, name=f"ui-open-{kind}", daemon=True)
        self._thread.start()
        return True

    def wait(self, timeout_s: float = 30.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
