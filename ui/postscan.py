"""Post-scan work in the window: the final reconstruction of a scan file, off the GUI thread.

:class:`FinalReconstruction` runs the reconstruction job (:func:`nlos_lab.reconstruct.job.run_job`, the one the
command line runs) on a worker thread; each progress step's stage and done/total become a share of the
whole work, and the job's cancel is the operator's Cancel, which takes effect at the next stage or chunk of
laser positions and leaves no file behind. The result is written beside the scan (``NAME-recon.h5`` and
``NAME-recon.ply``, never over an existing file) and handed to the window by a queued signal.

:class:`ReconstructPanel` holds the controls: preset, method (the methods :class:`ReconParams` knows),
Reconstruct, Cancel and a progress bar.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from nlos_lab.ui.errors import describe_error
from nlos_lab.ui.session import background_priority
from PySide6 import QtCore, QtWidgets

from nlos_lab.errors import ReconstructionCancelled
from nlos_lab.reconstruct.job import READING, WRITING
from nlos_lab.reconstruct.pipeline import COARSE_PASS, FINE_PASS, ReconProgress

#: the part of the progress bar each stage of the job fills (a job without a coarse pass skips its part)
_STAGE_SHARE = {READING: (0.0, 0.05), COARSE_PASS: (0.05, 0.3), FINE_PASS: (0.3, 0.95), WRITING: (0.95, 1.0)}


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


def _share(step: ReconProgress) -> float:
    """The share (0 to 1) of the whole job done at ``step``; -1 for a stage the bar has no part for."""
    lo, hi = _STAGE_SHARE.get(step.stage, (-1.0, -1.0))
    return lo if lo < 0 else lo + (hi - lo) * step.fraction


def recon_path_for(scan_path: Path) -> Path:
    """``NAME-recon.h5`` beside the scan, or the next free ``NAME-recon-1.h5``…: one whose PLY
    (``NAME-recon.ply``) does not exist either."""
    for k in range(10_000):
        path = scan_path.with_name(f"{scan_path.stem}-recon{'' if k == 0 else f'-{k}'}.h5")
        if not path.exists() and not path.with_suffix(".ply").exists():
            return path
    raise FileExistsError(f"no free name for the reconstruction of {scan_path} (NAME-recon-N.h5)")


@dataclass
class FinishedReconstruction:
    scan_path: Path
    out_path: Path
    recon: object                 # nlos_lab.reconstruct.pipeline.Reconstruction
    preset: str
    method: str                   # the method that ran (for "auto": the one the table chose)
    ply_path: Path | None = None  # the surface points beside the reconstruction file
    warnings: tuple = ()          # nlos_lab.reconstruct.job.JobWarning: partial scan, saturation, sampling


class FinalReconstruction(QtCore.QObject):
    """One final reconstruction at a time on a worker thread; reports by signals (connect them queued)."""

    progress = QtCore.Signal(float, str)      # share of the job done (0 to 1; -1: unknown), the step's message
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

        def report(step: ReconProgress) -> None:
            self.progress.emit(_share(step), step.message)

        def work():
            background_priority()
            from nlos_lab.reconstruct.job import ReconJob, run_job
            from nlos_lab.reconstruct.params import from_settings

            try:
                job = ReconJob(capture=scan_path, out=recon_path_for(scan_path),
                               params=from_settings(preset, method=method))     # refuses a bad preset or method
                result = run_job(job, progress=report, cancel=self._cancel.is_set)
            except ReconstructionCancelled as err:
                self.cancelled.emit(str(err))
                return
            except BaseException as err:  # noqa: BLE001 - shown in the window
                self.error.emit(describe_error(err, title))
                return
            self.progress.emit(1.0, "done")
            recon = result.recon
            ran = recon.parameters.get("method", method)          # what auto chose, or the method asked for
            self.finished.emit(FinishedReconstruction(scan_path, result.out, recon, preset, ran, ply_path=result.ply,
                                                      warnings=result.warnings))

        self._thread = threading.Thread(target=work, name="ui-final-reconstruction", daemon=True)
        self._thread.start()
        return True

    def cancel(self) -> None:
        """Stop at the next stage or chunk of laser positions (nothing is written)."""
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
