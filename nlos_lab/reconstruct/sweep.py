"""Batch reconstructions and parameter sweeps: the task list, output names, one task's run, the summary.

A sweep is every combination of a list of scans with the settings spanned by the axes ``preset``,
``method``, ``voxel size``, ``wavelength`` and ``downsample`` (one value each, or several), with one
optional box for all. Each combination is one :class:`SweepTask`: the scan, the :class:`Setting` as typed
(it names the output and the summary's columns), the :class:`ReconParams` made from it the way
``nlos-lab reconstruct`` makes them (:func:`~nlos_lab.reconstruct.params.from_settings`, which refuses what
reconstruct refuses), the box, and the reconstruction file it writes.

:func:`run_task` runs one task in the calling process as a :class:`~nlos_lab.reconstruct.job.ReconJob`
through :func:`~nlos_lab.reconstruct.job.run_job`, the function ``nlos-lab reconstruct`` runs, so the files
are those the command writes; before it, three checks make a batch robust:

* an output that already exists and validates (read back with the reconstruction-file reader, written
  from the same scan with the same parameters) is kept and the task reports ``skipped``; an output that
  does not validate is removed and made again — so re-running an interrupted sweep resumes it;
* a scan this process cannot open is refused with a message about the shared filesystem (a cluster's
  workers must see the scans at the same path as the client);
* the passes whose grids are known before the run (the coarse search pass; the fine pass when a box is
  given) are checked with the pipeline's own memory estimate against ``budget_bytes`` (a Dask worker's
  memory limit), and a task that would not fit is refused with the estimate instead of being killed.

A task never raises: it returns its summary row (status ``done``, ``skipped``, ``failed`` or ``refused``
with a one-line reason: the message of the error that stopped it), so one bad scan never stops the batch.
Where the scan holds ground truth the row carries the accuracy (Chamfer distance, outlier fraction;
``reconstruct/accuracy.py``).

Nothing here knows about Dask: ``nlos_lab/app/cli_sweep.py`` (the composition root) runs the tasks on a
cluster; :func:`run_sequential` runs them one after another in this process (benchmarks, the baseline).
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from nlos_lab.errors import InvalidParameterError, MemoryBudgetError, NlosLabError
from nlos_lab.reconstruct.job import ReconJob, checked_box, run_job
from nlos_lab.reconstruct.methods.base import parse_number
from nlos_lab.reconstruct.params import ReconParams, from_settings

#: the sweep's axes: (field of :class:`Setting`, reconstruct option, short tag in file names, label)
AXES = (
    ("preset", "--preset", "", "preset"),
    ("method", "--method", "m", "method"),
    ("voxel_size", "--voxel-size", "v", "voxel"),
    ("wavelength", "--wavelength", "w", "wavelength"),
    ("downsample", "--downsample", "d", "downsample"),
)

STATUSES = ("done", "skipped", "failed", "refused", "not run")

#: columns of summary.csv, in order (SI units; the names say which)
COLUMNS = ["scan", "setting", "status", "reason", "out", "worker", "task_s", "cpu_s", "total_s", "backprojection_s",
           "coarse_s", "updates", "grid", "voxel_size_m", "points", "chamfer_m", "outlier_fraction",
           "memory_estimate_bytes", "preset", "method", "voxel_size", "wavelength", "downsample", "box"]

SUMMARY_CSV = "summary.csv"
SUMMARY_JSON = "summary.json"
TRADEOFF_PNG = "tradeoff.png"
OUTLIER_M = 0.01      # the outlier distance of the accuracy figures (as bench/tradeoff.py)


@dataclass(frozen=True)
class Setting:
    """One point of the sweep's parameter space as the user typed it (None: reconstruct's default); the
    text names the output file and fills the summary's columns."""

    preset: str = "balanced"
    method: str | None = None
    voxel_size: str | None = None
    wavelength: str | None = None
    downsample: str | None = None

    def params(self) -> ReconParams:
        """The parameters of this setting, made and checked as ``nlos-lab reconstruct`` makes them from
        the same options (InvalidParameterError for a value it refuses)."""
        def number(text, option):
            return None if text is None else parse_number(text, option)

        wavelength = number(self.wavelength, "--wavelength")
        return from_settings(self.preset, method=self.method, voxel_size_m=number(self.voxel_size, "--voxel-size"),
                             downsample=number(self.downsample, "--downsample"),
                             options=None if wavelength is None else {"wavelength_m": wavelength})

    def label(self) -> str:
        """``preset=fast voxel=0.003`` (the summary's ``setting`` column)."""
        return " ".join(f"{lab}={getattr(self, name)}" for name, _, _, lab in AXES if getattr(self, name) is not None)

    def slug(self) -> str:
        """The setting's part of the output name: ``fast_v0.003_d2``."""
        parts = [f"{tag}{_safe(getattr(self, name))}" for name, _, tag, _ in AXES if getattr(self, name) is not None]
        return "_".join(parts)


@dataclass(frozen=True)
class SweepTask:
    """One (scan, setting) combination, its parameters, and the reconstruction file it writes."""

    scan: str                       # the scan's path as the workers see it
    setting: Setting
    params: ReconParams             # the setting's parameters
    out: str                        # the reconstruction file (its PLY goes beside it)
    box: tuple[float, ...] | None = None    # metres, world frame (checked by the job's rules)

    @property
    def name(self) -> str:
        return Path(self.out).stem

    @property
    def ply(self) -> str:
        return os.path.splitext(self.out)[0] + ".ply"

    def job(self, scan=None) -> ReconJob:
        """The task as a reconstruction job (``scan``: the capture, when it is read already)."""
        return ReconJob(capture=self.scan, scan=scan, out=self.out, params=self.params, box=self.box)

    def base_row(self) -> dict:
        row = dict.fromkeys(COLUMNS)
        row.update(scan=self.scan, setting=self.setting.label(), status="not run", reason="", out=self.out,
                   box=None if self.box is None else " ".join(repr(b) for b in self.box), **asdict(self.setting))
        return row


def _safe(text) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", str(text)).strip("-") or "x"


def split_values(text: str | None, option: str) -> list[str | None]:
    """``"a,b"`` → ``["a", "b"]``; None → ``[None]`` (the axis is not swept: reconstruct's default)."""
    if text is None:
        return [None]
    values = [v.strip() for v in str(text).split(",")]
    if not values or any(v == "" for v in values):
        raise InvalidParameterError(f"{option} takes a comma-separated list of values without empty items, "
                                    f"got {text!r}")
    if len(set(values)) != len(values):
        raise InvalidParameterError(f"{option} lists a value twice: {text!r}")
    return values


def scan_names(scans: list[str]) -> dict[str, str]:
    """A file-name stem per scan path: the scan's own stem, plus a short hash of its path where two scans
    share a stem (so their outputs never collide, and the same path always gets the same name)."""
    stems = {s: _safe(Path(s).stem) for s in scans}
    counts: dict[str, int] = {}
    for stem in stems.values():
        counts[stem] = counts.get(stem, 0) + 1
    return {s: stem if counts[stem] == 1 else f"{stem}-{hashlib.sha1(s.encode()).hexdigest()[:6]}"
            for s, stem in stems.items()}


def make_tasks(scans, out_dir, *, presets=None, methods=None, voxel_sizes=None, wavelengths=None,
               downsamples=None, box=None) -> list[SweepTask]:
    """Every (scan, setting) combination, scans outermost, then the axes in the order of :data:`AXES`.

    Each axis is a comma-separated string (as on the command line), a list, or None (not swept); ``box``:
    six numbers (metres) or None. A setting or box that reconstruct would refuse is refused here, before
    any task runs (InvalidParameterError naming the setting). Scan paths and ``out_dir`` are made absolute
    against this process's working directory: on a cluster the workers must see them at the same place (a
    shared filesystem). A scan listed twice is one scan.
    """
    def values(v, option):
        if v is None or isinstance(v, str):
            return split_values(v, option)
        return [None if x is None else str(x) for x in v]

    axes = [values(presets if presets is not None else "balanced", "--preset"), values(methods, "--method"),
            values(voxel_sizes, "--voxel-size"), values(wavelengths, "--wavelength"),
            values(downsamples, "--downsample")]
    paths = list(dict.fromkeys(os.path.abspath(os.fspath(s)) for s in scans))
    if not paths:
        raise InvalidParameterError("a sweep needs at least one scan")
    names = scan_names(paths)
    out_dir = os.path.abspath(os.fspath(out_dir))
    box_m = checked_box(box)
    settings = {}
    for combo in itertools.product(*axes):
        setting = Setting(*combo)
        try:
            settings[setting] = setting.params()
        except InvalidParameterError as err:
            raise InvalidParameterError(f"setting {setting.label()!r}: {err}") from None
    return [SweepTask(scan=scan, setting=setting, params=params, box=box_m,
                      out=os.path.join(out_dir, f"{names[scan]}__{setting.slug()}.h5"))
            for scan in paths for setting, params in settings.items()]


# --- one task -----------------------------------------------------------------------------------------------------

def one_line(text) -> str:
    return " ".join(str(text).split())


def _matches(task: SweepTask, rec) -> str | None:
    """Why an existing reconstruction file is not this task's output (None: it is)."""
    if os.path.abspath(rec.source_scan) != os.path.abspath(task.scan):
        return f"it was made from {rec.source_scan!r}"
    params, box = task.params, task.box
    for key, value in params.to_dict().items():
        if value is None:
            continue                # "the default": the file may hold the value the method chose
        value = json.loads(json.dumps(value, default=_json_default))      # as the file stores it
        if key == "method":         # the file records the method that ran and the one asked for (auto)
            stored = rec.parameters.get("method_requested", rec.parameters.get("method"))
            if stored != value:
                return f"its method is {stored!r}, not {value!r}"
            continue
        if key not in rec.parameters:
            return f"it lacks the parameter {key!r}"
        if rec.parameters[key] != value:
            return f"its {key} is {rec.parameters[key]!r}, not {value!r}"
    want_box = None if box is None else [float(b) for b in box]
    if rec.parameters.get("box_m") != want_box:
        return f"its box is {rec.parameters.get('box_m')!r}, not {want_box!r}"
    if not os.path.exists(task.ply):
        return "its PLY file is missing"
    return None


def existing_output(task: SweepTask):
    """``(ReconstructionFile or None, why not)`` for the task's output file as it is on disk."""
    from nlos_lab.reconstruct.recfile import read_reconstruction

    if not os.path.exists(task.out):
        return None, None
    try:
        rec = read_reconstruction(task.out)
    except (NlosLabError, OSError) as err:
        return None, f"it does not validate: {one_line(err)}"
    why = _matches(task, rec)
    return (rec, None) if why is None else (None, why)


def _fill_from_file(row: dict, rec, truth) -> None:
    t = rec.timings
    row.update(total_s=t.get("total_s"), backprojection_s=t.get("backprojection_s"), coarse_s=t.get("coarse_s"),
               updates=t.get("updates"), grid="x".join(str(int(n)) for n in rec.grid.shape),
               voxel_size_m=float(max(rec.grid.voxel_size)), points=int(len(rec.points)))
    if truth is not None and len(truth.points):
        from nlos_lab.reconstruct.accuracy import chamfer_distance, outlier_fraction

        chamfer = chamfer_distance(rec.points, truth.points)
        row["chamfer_m"] = chamfer if math.isfinite(chamfer) else None
        outliers = outlier_fraction(rec.points, truth.points, OUTLIER_M)
        row["outlier_fraction"] = outliers if math.isfinite(outliers) else None


def known_pass_estimates(scan, params, box):
    """The passes whose grid is known before the reconstruction runs, as keyword arguments of the
    pipeline's own memory check: the coarse search pass (no box), or the fine pass over the box."""
    import numpy as np

    from nlos_lab.reconstruct import methods
    from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
    from nlos_lab.reconstruct.pipeline import check_scan_data

    setup = scan.setup
    positions = check_scan_data(scan)
    method = methods.choose(params.method, scan)
    if box is None and method.own_grid:
        return []           # the capture's own lattice: the method checks its memory itself before it starts
    if box is None:
        from nlos_lab.reconstruct.coarse import coarse_search_extent, search_grid

        size_m, coarse_voxel_m = coarse_search_extent(setup, params.coarse_voxel_m)
        grid = search_grid(setup, coarse_voxel_m, jitter_s=scan.jitter_s[positions], size_m=size_m)
        return [dict(grid=grid, label="coarse pass", pixel_factor=params.coarse_pixel_factor,
                     time_factor=params.coarse_time_factor, chunk=None)]
    lo = np.array(box[0::2], dtype=np.float64)
    hi = np.array(box[1::2], dtype=np.float64)
    grid = VoxelGrid.from_world_box(lo, hi, params.voxel_size_m, axes=wall_frame(setup.wall_normal))
    if grid.n_voxels > params.max_voxels:
        return []           # the pipeline refuses it by its voxel limit at once, before allocating
    adaptive = method.adaptive(scan, params)
    label = "fine pass (adaptive)" if adaptive else "fine pass"
    # as the pipeline: phasor fields keep a second accumulator (the imaginary part) of the grid's size
    return [dict(grid=grid, label=label, pixel_factor=params.pixel_factor, time_factor=params.time_factor,
                 chunk=None if adaptive else params.chunk_positions, adaptive=adaptive,
                 kept_voxels=method.extra_voxels(grid))]


def check_memory_before(scan, params, box, budget_bytes: int, budget_source: str) -> int:
    """The largest estimate (bytes) of the passes known before the run (0 if none is); raises
    MemoryBudgetError, with the estimate and what to change, if one exceeds ``budget_bytes``."""
    import numpy as np

    from nlos_lab.reconstruct.memory import gb, pass_estimate
    from nlos_lab.reconstruct.pipeline import check_memory

    if getattr(scan, "is_paired", False):
        return 0                    # paired captures have their own layout; the pipeline checks their voxels
    limited = params.with_(memory_budget_bytes=max(1, int(budget_bytes)))
    peak = 0
    for kw in known_pass_estimates(scan, params, box):
        grid, label = kw.pop("grid"), kw.pop("label")
        est = pass_estimate(grid.n_voxels, n_positions=int(np.count_nonzero(scan.acquired)),
                            n_pixels=int(np.count_nonzero(scan.usable_pixels())), n_bins=scan.setup.n_bins, **kw)
        peak = max(peak, est.peak_bytes)
        try:
            check_memory(scan, grid, limited, label, **kw)      # the pipeline's own estimate and refusal
        except MemoryBudgetError as err:
            text = one_line(err).replace("the configured memory budget", "the task's budget")
            refusal = MemoryBudgetError(f"refused before running: {text} (the budget is {budget_source}, "
                                        f"{gb(budget_bytes)})")
            refusal.estimate_bytes = peak
            raise refusal from None
    return peak


def run_task(task: SweepTask, *, budget_bytes: int | None = None, budget_source: str = "",
             where: str = "this process") -> dict:
    """Run one task here; returns its summary row and never raises (see the module docstring).

    ``budget_bytes``: the memory the task may use (a Dask worker's limit less what the worker holds);
    None: the system's available memory, as ``nlos-lab reconstruct`` itself checks.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    row = task.base_row()
    row["worker"] = where
    try:
        _run_task(task, row, budget_bytes, budget_source, where)
    except Exception as err:        # a bug in one task must not stop the batch: report it on its row
        row.update(status="failed", reason=f"{type(err).__name__}: {one_line(err)}")
    row["task_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0     # all threads of this process (one task at a time per worker)
    return row


def _run_task(task: SweepTask, row: dict, budget_bytes, budget_source, where) -> None:
    from nlos_lab.io.capture import load_capture
    from nlos_lab.reconstruct.memory import available_bytes
    from nlos_lab.reconstruct.recfile import read_reconstruction

    rec, why = existing_output(task)
    try:
        with open(task.scan, "rb"):
            pass
    except OSError as err:
        if rec is not None:        # the finished output is kept; only its accuracy needs the scan
            _fill_from_file(row, rec, None)
            row.update(status="skipped", reason=f"output exists and validates (scan not readable here: "
                                                f"{err.strerror or err})")
            return
        row.update(status="refused", reason=(
            f"{where} cannot open the scan {task.scan!r}: {err.strerror or one_line(err)}; every worker needs the "
            f"scans at the same path as the client (a shared filesystem, see docs/sweep.md)"))
        return
    try:
        scan = load_capture(task.scan)
    except (NlosLabError, OSError) as err:
        row.update(status="failed", reason=f"cannot read the scan {task.scan!r}: {one_line(err)}")
        return
    if rec is not None:
        _fill_from_file(row, rec, getattr(scan, "ground_truth", None))
        row.update(status="skipped", reason="output exists and validates")
        return
    if why is not None:             # ours, but not valid: make it again
        for path in (task.out, task.ply):
            if os.path.exists(path):
                os.remove(path)
    if budget_bytes is None:
        budget_bytes, budget_source = available_bytes(), "the memory available (MemAvailable)"
    if budget_bytes is not None:
        try:
            row["memory_estimate_bytes"] = check_memory_before(scan, task.params, task.box, budget_bytes,
                                                               budget_source)
        except MemoryBudgetError as err:
            row.update(status="refused", reason=one_line(err),
                       memory_estimate_bytes=getattr(err, "estimate_bytes", None))
            return
        except NlosLabError:
            pass                    # the job reports a bad box or scan in its own words below
    truth = getattr(scan, "ground_truth", None)
    try:
        run_job(task.job(scan))
    except NlosLabError as err:
        row.update(status="failed", reason=one_line(err))
        return
    finally:
        del scan                    # the images are not needed any more; free them before reading the result back
    try:
        rec = read_reconstruction(task.out)
    except (NlosLabError, OSError) as err:
        row.update(status="failed", reason=f"the reconstruction written to {task.out!r} does not read back: "
                                           f"{one_line(err)}")
        return
    _fill_from_file(row, rec, truth)
    row.update(status="done", reason="" if why is None else f"made again: the earlier output {why}")


def run_sequential(tasks: list[SweepTask], stream=None) -> list[dict]:
    """Run ``tasks`` one after another in this process (the baseline a cluster is measured against), with
    the same progress lines as a cluster run (on ``stream``, default stderr)."""
    progress = Progress(total=len(tasks), stream=stream, slots=1)
    rows = []
    for i, task in enumerate(tasks):
        progress.task_started(i)
        rows.append(run_task(task))
        progress.task_finished(i, rows[-1])
    return rows


# --- progress -----------------------------------------------------------------------------------------------------

@dataclass
class Progress:
    """Counts of a running sweep and the progress line printed on stderr."""

    total: int
    stream: object = None
    slots: int | None = None        # tasks that can run at once (the cluster's threads): caps "running",
                                    # since a worker's "started" message may overtake the previous result
    started: set = field(default_factory=set)
    finished: dict = field(default_factory=dict)
    t0: float = field(default_factory=time.perf_counter)

    def line(self) -> str:
        counts = {s: 0 for s in STATUSES}
        for status in self.finished.values():
            counts[status] = counts.get(status, 0) + 1
        ended = len(self.finished)
        running = len(self.started - set(self.finished))
        if self.slots:
            running = min(running, self.slots)
        extra = f" ({counts['skipped']} skipped)" if counts["skipped"] else ""
        bad = counts["failed"] + counts["refused"]
        return (f"sweep: {ended}/{self.total} done{extra}, {running} running, {bad} failed"
                f" [{time.perf_counter() - self.t0:6.1f} s]")

    def _print(self, text: str) -> None:
        stream = self.stream if self.stream is not None else sys.stderr
        print(text, file=stream, flush=True)

    def task_started(self, key) -> None:
        if key not in self.started and key not in self.finished:
            self.started.add(key)
            self._print(self.line())

    def task_finished(self, key, row: dict) -> None:
        self.finished[key] = row["status"]
        note = f": {row['reason']}" if row["status"] in ("failed", "refused") else ""
        self._print(f"{self.line()} — {row['status']} {Path(row['out']).name}{note}")


# --- summary ------------------------------------------------------------------------------------------------------

def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def write_summary(rows: list[dict], out_dir, info: dict | None = None) -> tuple[Path, Path]:
    """``summary.csv`` and ``summary.json`` in ``out_dir`` (each written under a temporary name and moved
    into place, so an interrupted write never leaves half a table)."""
    out_dir = Path(out_dir)
    csv_path, json_path = out_dir / SUMMARY_CSV, out_dir / SUMMARY_JSON
    tmp = csv_path.with_suffix(".csv.partial")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _csv_value(row.get(k)) for k in COLUMNS})
    os.replace(tmp, csv_path)
    counts = {s: sum(1 for r in rows if r.get("status") == s) for s in STATUSES}
    doc = {"format": "nlos-lab-sweep-summary", "format_version": 1, "tasks": len(rows), "counts": counts,
           **(info or {}), "rows": [{k: row.get(k) for k in COLUMNS} for row in rows]}
    tmp = json_path.with_suffix(".json.partial")
    tmp.write_text(json.dumps(doc, indent=1, default=_json_default, allow_nan=False))
    os.replace(tmp, json_path)
    return csv_path, json_path


def read_rows(out_dir) -> list[dict]:
    """The rows of ``summary.json`` in ``out_dir``."""
    return json.loads((Path(out_dir) / SUMMARY_JSON).read_text())["rows"]


def _json_default(obj):
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"cannot store {type(obj).__name__} in JSON")


def plot_tradeoff(rows: list[dict], path) -> Path | None:
    """The trade-off plot: reconstruction time (log) against the Chamfer distance to the ground truth,
    one series per scan, each point labelled with its setting; where no scan holds ground truth, against
    the number of surface points. None when no task has a result to plot."""
    from nlos_lab.reconstruct.tradeoff import draw_tradeoff

    good = [r for r in rows if r.get("status") in ("done", "skipped") and r.get("total_s")]
    accuracy = any(r.get("chamfer_m") is not None for r in good)
    scans = list(dict.fromkeys(r["scan"] for r in good))
    short = {Path(scan).name for scan in scans}
    legend = {scan: Path(scan).name if len(short) == len(scans) else scan for scan in scans}
    series: dict[str, list] = {}
    for r in good:
        value = (None if r.get("chamfer_m") is None else r["chamfer_m"] * 1e3) if accuracy else r["points"]
        series.setdefault(legend[r["scan"]], []).append((r["total_s"], value, r["setting"].replace("preset=", "")))
    return draw_tradeoff(series, path, title="nlos-lab sweep: speed vs " + ("accuracy" if accuracy else
                                                                             "surface points"),
                         y_label="Chamfer distance to the ground truth, mm" if accuracy else "surface points")
