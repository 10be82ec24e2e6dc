"""Post-scan work in the window: the final reconstruction of a scan file, off the GUI thread.

:class:`FinalReconstruction` runs :func:`nlos_lab.reconstruct.pipeline.reconstruct` on a worker thread with a
progress callback; the callback reports each pass's backprojected positions as a share of the work and
raises :class:`ReconstructionCancelled` once the operator pressed Cancel, so a cancel takes effect at the
next chunk of laser positions. The result is written beside the scan (``NAME-recon.h5``, never over an
existing file) and handed to the window by a queued signal.

:class:`ReconstructPanel` holds the controls: preset, method (the methods :class:`ReconParams` knows),
Reconstruct, Cancel and a progress bar.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from pathlib import Path

from nlos_lab.ui.errors import describe_error
from nlos_lab.ui.session import background_priority
from PySide6 import QtCore, QtWidgets

from nlos_lab.errors import NlosLabError

_PASS_SHARE = {"coarse pass": (0.0, 0.3), "fine pass": (0.3, 0.95)}
_PROGRESS = re.compile(r"^(coarse pass|fine pass)\b.*?backprojected (\d+)/(\d+)")


class ReconstructionCancelled(NlosLabError):
    """The operator cancelled a reconstruction (nothing was written)."""


def available_methods() -> tuple[str, ...]:
    """The reconstruction methods of the table (``auto`` first), as ``reconstruct --method`` takes them."""
    from nlos_lab.reconstruct import methods

    return methods.choices()


def method_tooltip() -> str:
    from nlos_lab.reconstruct import methods

    return "\n".join(["auto: the best method for the capture's kind"]
                     + [f"{m.name}: {m.summary}" for m in methods.all_methods()])


def available_presets() -> tuple[str, ...]:
    from nlos_lab.reconstruct.params import PRESETS

    return tuple(PRESETS)


def progress_share(message: str) -> float | None:
    """The share (0 to 1) of the work done that a pipeline progress message reports, if it reports one."""
    m = _PROGRESS.match(message)
    if not m:
        return None
    lo, hi = _PASS_SHARE[m.group(1)]
    done, total = int(m.group(2)), max(1, int(m.group(3)))
    return lo + (hi - lo) * min(1.0, done / total)


def recon_path_for(scan_path: Path) -> Path:
    """``NAME-recon.h5`` beside the scan, or the next free ``NAME-recon-1.h5``…"""
    from nlos_lab.ui.panels import unique_path

    return unique_path(scan_path.with_name(f"{scan_path.stem}-recon.h5"))


@dataclass
class FinishedReconstruction:
    scan_path: Path
    out_path: Path
    recon: object                 # nlos_lab.reconstruct.pipeline.Reconstruction
    preset: str
    method: str                   # the method that ran (for "auto": the one the table chose)


class FinalReconstruction(QtCore.QObject):
    """One final reconstruction at a time on a worker thread; reports by signals (connect them queued)."""

    progress = QtCore.Signal(float, str)      # share done (0 to 1), the pipeline's message
    finished = QtCore.Signal(object)          # FinishedReconstruction
    cancelled = QtCore.Signal(str)            # what was cancelled
    error = QtCore.Signal(object)             # ErrorReport

    def __init__(self, parent=None):
        super().__init__(parent)
        self._thread: threading.Thread | None = None
        self._cancel = threading.Event()

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, scan_path, preset: str = "balanced", method: str = "auto") -> bool:
        """Reconstruct the scan file ``scan_path``; False if one is already running."""
        if self.busy:
            return False
        scan_path = Path(scan_path)
        self._cancel.clear()
        title = f"Reconstruction of {scan_path.name} failed"

        def report(message: str) -> None:
            if self._cancel.is_set():
                raise ReconstructionCancelled(f"reconstruction of {scan_path.name} cancelled")
            share = progress_share(message)
            self.progress.emit(-1.0 if share is None else share, message)

        def work():
            background_priority()
            from nlos_lab.io.scanfile import read_scan
            from nlos_lab.reconstruct import preset as preset_params
            from nlos_lab.reconstruct import reconstruct, write_reconstruction

            try:
                params = preset_params(preset)
                if method not in available_methods():
                    raise NlosLabError(f"unknown reconstruction method {method!r}; choose one of "
                                       f"{', '.join(available_methods())}")
                params = params.with_(method=method)
                report(f"reading {scan_path.name}")
                scan = read_scan(scan_path)
                recon = reconstruct(scan, params, progress=report, source_scan=str(scan_path.resolve()))
                report("writing the reconstruction file")
                out = recon_path_for(scan_path)
                write_reconstruction(out, recon)
            except ReconstructionCancelled as err:
                self.cancelled.emit(str(err))
                return
            except BaseException as err:  # noqa: BLE001 - shown in the window
                self.error.emit(describe_error(err, title))
                return
            self.progress.emit(1.0, "done")
            ran = recon.parameters.get("method", method)          # what auto chose, or the method asked for
            self.finished.emit(FinishedReconstruction(scan_path, out, recon, preset, ran))

        self._thread = threading.Thread(target=work, name="ui-final-reconstruction", daemon=True)
        self._thread.start()
        return True

    def cancel(self) -> None:
        """Stop at the next chunk of laser positions (nothing is written)."""
        self._cancel.set()

    def wait(self, timeout_s: float = 60.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)


class ReconstructPanel(QtWidgets.QWidget):
    """Final reconstruction controls: which scan, preset, method, Reconstruct / Cancel, progress."""

    reconstruct_requested = QtCore.Signal(str, str)     # preset, method
    cancel_requested = QtCore.Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        self.source = QtWidgets.QLabel("no scan file yet: run a scan or open a scan file")
        self.source.setWordWrap(True)
        self.preset = QtWidgets.QComboBox()
        self.preset.addItems(available_presets())
        self.preset.setCurrentText("balanced")
        self.preset.setToolTip("fast: 5 mm voxels; balanced: 3 mm; fine: 1.7 mm (the paper's), adaptive")
        self.method = QtWidgets.QComboBox()
        self.method.addItems(available_methods())
        self.method.setToolTip(method_tooltip())
        form = QtWidgets.QFormLayout()
        form.addRow("scan", self.source)
        form.addRow("preset", self.preset)
        form.addRow("method", self.method)
        self.run_btn = QtWidgets.QPushButton("Reconstruct")
        self.cancel_btn = QtWidgets.QPushButton("Cancel")
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.run_btn)
        buttons.addWidget(self.cancel_btn)
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.setValue(0)
        self.progress.setFormat("%p %")
        self.status = QtWidgets.QLabel("")
        self.status.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addStretch(1)
        self.run_btn.clicked.connect(
            lambda: self.reconstruct_requested.emit(self.preset.currentText(), self.method.currentText()))
        self.cancel_btn.clicked.connect(self.cancel_requested)
        self.scan_path: Path | None = None
        self.set_running(False, can_run=False)

    def set_source(self, path: Path | None, note: str = "") -> None:
        self.scan_path = Path(path) if path is not None else None
        self.source.setText(self.scan_path.name + (f" ({note})" if note else "") if path is not None
                            else "no scan file yet: run a scan or open a scan file")
        self.source.setToolTip(str(path) if path is not None else "")

    def set_running(self, running: bool, *, can_run: bool) -> None:
        self.run_btn.setEnabled(can_run and not running and self.scan_path is not None)
        self.cancel_btn.setEnabled(running)
        self.preset.setEnabled(not running)
        self.method.setEnabled(not running)

    def set_progress(self, share: float, message: str) -> None:
        if share >= 0:
            self.progress.setValue(int(round(100 * share)))
        self.status.setText(message)
