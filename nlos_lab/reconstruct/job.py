"""The one way from a capture to the output files: :class:`ReconJob` and :func:`run_job`.

``nlos-lab reconstruct``, the sweep's tasks, the demo and the window's final reconstruction each describe
what they want as a :class:`ReconJob` and call :func:`run_job`, which writes the reconstruction file, the
surface points as ASCII PLY beside it (``recon.h5`` → ``recon.ply``) and, when asked, the figure of
``nlos-lab plot`` (``recon.png``), and records in the file how many positions the capture has
(``positions_total``) and whether it was partial (``partial_scan``).

Every check that does not need the capture is made before it is read: the parameters (:class:`ReconParams`
refuses bad ones itself), the box, the backprojection kernel, the output folder, outputs that exist
without ``overwrite``, a figure that would draw over the reconstruction file. The downsampling a caller
chose is checked against the capture as soon as it is read, before any reconstruction. Bad input raises
:class:`~nlos_lab.errors.InvalidParameterError`; anything else that stops the job raises another
:class:`~nlos_lab.errors.NlosLabError`.

The outputs are written under temporary names in their folder and moved into place together at the end,
so a job that fails or is cancelled leaves no output behind, and outputs that were there before it stay as
they were. Progress arrives as :class:`~nlos_lab.reconstruct.pipeline.ReconProgress` objects, stage by
stage (:data:`READING`, the pipeline's passes, :data:`WRITING`); ``cancel`` is asked before each of them,
so a cancel takes effect between stages and between chunks of laser positions.
"""

from __future__ import annotations

import math
import numbers
import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nlos_lab.errors import InvalidParameterError, NlosLabError, ReconstructionCancelled
from nlos_lab.reconstruct.params import ReconParams
from nlos_lab.reconstruct.pipeline import ReconProgress, Reconstruction, reconstruct

if TYPE_CHECKING:
    from nlos_lab.scan import Scan

READING = "reading"
WRITING = "writing"

#: kinds of :class:`JobWarning`
PARTIAL_SCAN = "partial scan"
SATURATION = "saturation"
UNRESOLVED = "unresolved wall sampling"

MIN_PIXEL_GROUPS = 8
MIN_TIME_BINS = 32
"""A downsampling must leave at least this many pixel groups (streak layout) and time bins: fewer cannot
place a surface (a 512-bin, 2 ps sweep summed by 16 still has 32 ps bins, about 1 cm of path)."""

_BOX_NAMES = ("X0", "X1", "Y0", "Y1", "Z0", "Z1")


def checked_box(box) -> tuple[float, ...] | None:
    """``box`` (x0, x1, y0, y1, z0, z1, metres, world frame) as six floats, None for None; an
    InvalidParameterError says which value is wrong: a box must hold a volume on the hidden side (z > 0)."""
    if box is None:
        return None
    box = tuple(box)
    if len(box) != 6:
        raise InvalidParameterError(f"box needs 6 values X0 X1 Y0 Y1 Z0 Z1 in metres (--box), got {len(box)}")
    values = []
    for value, name in zip(box, _BOX_NAMES, strict=True):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise InvalidParameterError(f"box {name} must be a finite number of metres (--box), got {value!r}")
        values.append(float(value))
    for k, axis in enumerate("XYZ"):
        lo, hi = values[2 * k], values[2 * k + 1]
        if hi <= lo:
            raise InvalidParameterError(
                f"box is empty along {axis} (--box): {axis}1 = {hi} m is not above {axis}0 = {lo} m")
    if values[4] <= 0:
        raise InvalidParameterError(
            f"box Z0 = {values[4]} m (--box) is at or behind the relay wall (z = 0); the hidden scene is at z > 0, "
            "so the box must start in front of the wall (Z0 > 0 m)")
    return tuple(values)


@dataclass(frozen=True)
class JobWarning:
    """Something the caller should tell its user about a finished job (one line, no "warning:" prefix)."""

    kind: str           # PARTIAL_SCAN, SATURATION or UNRESOLVED
    message: str


@dataclass(frozen=True, eq=False)
class ReconJob:
    """One reconstruction and the files it writes.

    ``capture``: the path of the capture (any format the loader reads; recorded as the file's source);
    ``scan``: the capture already read (then ``capture`` only names it). ``out``: the reconstruction file;
    ``ply_out`` / ``figure_out``: where the points and the figure go (None: beside ``out``, ``.ply`` /
    ``.png``); ``figure``: draw the figure; ``box``: (x0, x1, y0, y1, z0, z1) m in the world frame, or None
    to let the coarse pass find the object; ``direct_cut``: for MATLAB captures (see
    :func:`nlos_lab.io.capture.load_capture`).
    """

    out: str | os.PathLike
    capture: str | os.PathLike | None = None
    scan: Scan | None = None
    params: ReconParams = field(default_factory=ReconParams)
    box: tuple[float, ...] | None = None
    figure: bool = False
    overwrite: bool = False
    direct_cut: str | int = "auto"
    ply_out: str | os.PathLike | None = None
    figure_out: str | os.PathLike | None = None

    @property
    def out_path(self) -> Path:
        return Path(self.out)

    @property
    def ply_path(self) -> Path:
        return Path(self.ply_out) if self.ply_out is not None else Path(os.path.splitext(self.out)[0] + ".ply")

    @property
    def figure_path(self) -> Path | None:
        """Where the figure goes; None without ``figure``."""
        if not self.figure:
            return None
        if self.figure_out is not None:
            return Path(self.figure_out)
        from nlos_lab.reconstruct.figures import figure_path_for

        return figure_path_for(self.out)

    @property
    def name(self) -> str:
        """How messages name the capture: its path as given, or "the capture" for one given read."""
        return os.fspath(self.capture) if self.capture is not None else "the capture"

    @property
    def source_scan(self) -> str:
        return os.path.abspath(self.capture) if self.capture is not None else ""

    def check(self) -> None:
        """Every refusal that needs no capture (see the module docstring)."""
        from nlos_lab.reconstruct.kernels.selection import selected_kernel

        if not isinstance(self.params, ReconParams):
            raise InvalidParameterError(f"params must be a ReconParams, got {type(self.params).__name__}")
        if self.capture is None and self.scan is None:
            raise InvalidParameterError("a reconstruction job needs a capture: its path, or the scan already read")
        checked_box(self.box)
        selected_kernel()          # a bad NLOS_KERNEL is refused before any work
        out, ply, figure = self.out_path, self.ply_path, self.figure_path
        if ply.resolve() == out.resolve():
            raise InvalidParameterError(f"the points would be written over the reconstruction file {out}; give it "
                                        "an extension other than .ply (e.g. .h5)")
        if figure is not None:
            from nlos_lab.reconstruct.figures import figure_format

            figure_format(figure)
            if figure.resolve() in (out.resolve(), ply.resolve()):
                raise InvalidParameterError(
                    f"the figure would draw over the reconstruction file {out}; give the reconstruction file an "
                    "extension other than .png (e.g. .h5)")
        for path in (out, ply, *([figure] if figure is not None else [])):
            folder = path.parent
            if not folder.is_dir():
                raise InvalidParameterError(f"the folder of {path.name} ({folder}) does not exist; create it first")
            if not os.access(folder, os.W_OK):
                raise InvalidParameterError(f"cannot write into the folder of {path.name} ({folder}): "
                                            "permission denied")
            if not self.overwrite and path.exists():
                raise InvalidParameterError(f"{path} already exists; refusing to overwrite it (remove it, pick "
                                            "another output name or add --overwrite)")


@dataclass(frozen=True)
class JobResult:
    """What a finished job made: the reconstruction, the files written, and what to warn about."""

    recon: Reconstruction
    out: Path
    ply: Path
    figure: Path | None
    warnings: tuple[JobWarning, ...]

    @property
    def written(self) -> tuple[Path, ...]:
        return (self.out, self.ply) + ((self.figure,) if self.figure is not None else ())


class _Progress:
    """Forwards progress to the caller, asking ``cancel`` first each time."""

    def __init__(self, job: ReconJob, progress, cancel):
        self.job, self.progress, self.cancel = job, progress, cancel

    def stop_if_cancelled(self) -> None:
        if self.cancel is not None and self.cancel():
            raise ReconstructionCancelled(f"reconstruction of {Path(self.job.name).name} cancelled")

    def __call__(self, step: ReconProgress) -> None:
        self.stop_if_cancelled()
        if self.progress is not None:
            self.progress(step)

    def send(self, stage: str, done: int, total: int, message: str) -> None:
        self(ReconProgress(stage, done, total, message))


def run_job(job: ReconJob, *, progress: Callable[[ReconProgress], None] | None = None,
            cancel: Callable[[], bool] | None = None) -> JobResult:
    """Run ``job``: check it, read the capture, reconstruct, write the outputs (see the module docstring).

    ``progress`` receives a :class:`ReconProgress` per step; ``cancel`` is called before each, and once it
    returns True the job raises :class:`ReconstructionCancelled` and writes nothing.
    """
    job.check()
    report = _Progress(job, progress, cancel)
    report.stop_if_cancelled()
    scan = job.scan if job.scan is not None else _read(job, report)
    problem = downsample_problem(job.params, scan)
    if problem:
        raise InvalidParameterError(problem)
    acquired = np.asarray(scan.acquired, dtype=bool).reshape(-1)
    n_acquired, n_total = int(acquired.sum()), int(acquired.size)
    recon = reconstruct(scan, job.params, box=checked_box(job.box), progress=report, source_scan=job.source_scan)
    recon.parameters["positions_total"] = n_total
    recon.parameters["partial_scan"] = bool(n_acquired < n_total)
    warnings = _warnings(job, scan, recon, n_acquired, n_total)
    _write(job, recon, report)
    return JobResult(recon=recon, out=job.out_path, ply=job.ply_path, figure=job.figure_path, warnings=warnings)


def _read(job: ReconJob, report: _Progress):
    from nlos_lab.io.capture import load_capture

    report.send(READING, 0, 1, f"reading {job.name}")
    try:
        scan = load_capture(job.capture, direct_cut=job.direct_cut)
    except (NlosLabError, OSError) as err:
        raise InvalidParameterError(f"cannot read the scan {job.name!r}: {err}") from err
    setup = scan.setup
    report.send(READING, 1, 1, f"read {job.name}: {setup.n_positions} positions × {setup.n_pixels} pixels × "
                               f"{setup.n_bins} bins")
    return scan


def _warnings(job: ReconJob, scan, recon, n_acquired: int, n_total: int) -> tuple[JobWarning, ...]:
    from nlos_lab.reconstruct.surfaces import resolution_warning
    from nlos_lab.saturation import saturation_warning

    out = []
    if 0 < n_acquired < n_total:
        out.append(JobWarning(PARTIAL_SCAN, f"{job.name} is a partial scan: {n_acquired}/{n_total} positions "
                                            "acquired; the reconstruction uses those only (finish the scan with "
                                            "nlos-lab scan --resume)"))
    saturated = saturation_warning(recon.parameters.get("saturation"))
    if saturated:
        out.append(JobWarning(SATURATION, saturated.strip().removeprefix("warning:").strip()))
    unresolved = resolution_warning(scan.setup, recon.grid)
    if unresolved:
        out.append(JobWarning(UNRESOLVED, unresolved))
    return tuple(out)


def _temporary(path: Path, token: str) -> Path:
    """A hidden name beside ``path`` with the same extension (the figure's format follows it)."""
    return path.with_name(f".{path.name}.{token}{path.suffix}")


def _write(job: ReconJob, recon, report: _Progress) -> None:
    """Write every output under a temporary name, then move them all into place (nothing half-written)."""
    from nlos_lab.reconstruct.figures import write_figure
    from nlos_lab.reconstruct.ply import write_ply
    from nlos_lab.reconstruct.recfile import write_reconstruction

    targets = [job.out_path, job.ply_path] + ([job.figure_path] if job.figure_path is not None else [])
    token = f"job-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    temporary = [_temporary(path, token) for path in targets]
    steps = [lambda tmp: write_reconstruction(tmp, recon),
             lambda tmp: write_ply(tmp, recon.surface.points, recon.surface.confidence),
             lambda tmp: write_figure(recon, tmp, overwrite=True, recon_name=job.out_path.name)][:len(targets)]
    total = len(targets)
    try:
        for k, (target, tmp, step) in enumerate(zip(targets, temporary, steps, strict=True)):
            report.send(WRITING, k, total, f"writing {target}")
            step(tmp)
        report.stop_if_cancelled()          # the last chance: from here on the outputs are moved into place
        for target, tmp in zip(targets, temporary, strict=True):
            os.replace(tmp, target)
    except OSError as err:
        raise NlosLabError(f"cannot move the outputs into place ({', '.join(map(str, targets))}): {err}") from err
    finally:
        for tmp in temporary:
            if tmp.exists():
                tmp.unlink()
    if report.progress is not None:       # done: no cancel can undo it any more
        report.progress(ReconProgress(WRITING, total, total, f"wrote {', '.join(map(str, targets))}"))


def downsample_problem(params: ReconParams, scan) -> str | None:
    """Why the fine pass's downsampling leaves too few pixel groups or time bins of ``scan`` (None: it does
    not). Checked where the caller chose the factors; the presets' own factors are taken as they are."""
    from nlos_lab.reconstruct.params import PRESETS

    own = PRESETS.get(params.preset)
    pf, tf = int(params.pixel_factor), int(params.time_factor)
    if own is not None and (pf, tf) == (own.pixel_factor, own.time_factor):
        return None
    n_pixels, n_bins = int(scan.setup.n_pixels), int(scan.setup.n_bins)
    paired = getattr(scan, "is_paired", False) or n_pixels == 1
    allowed = max(1, n_bins // MIN_TIME_BINS)
    if not paired:
        allowed = min(allowed, max(1, n_pixels // MIN_PIXEL_GROUPS))
    if tf <= max(1, n_bins // MIN_TIME_BINS) and (paired or pf <= max(1, n_pixels // MIN_PIXEL_GROUPS)):
        return None
    factor = f"{pf}" if pf == tf else f"{pf} (pixels) and {tf} (time bins)"
    what = f"{n_bins // tf} time bins of {n_bins}" + ("" if paired else f" and {n_pixels // pf} pixel groups "
                                                                        f"of {n_pixels}")
    need = f"at least {MIN_TIME_BINS} time bins" + ("" if paired else f" and {MIN_PIXEL_GROUPS} pixel groups")
    return (f"downsampling by {factor} (--downsample) leaves {what}; a reconstruction needs {need}: at most "
            f"{allowed} for this scan")
