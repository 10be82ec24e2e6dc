"""The speed–accuracy trade of the reconstruction, measured on simulated scenes with ground truth.

For each preset (end to end: coarse pass, fine grid, filter, confidence, surfaces) on ``patch``,
``letters-iti`` and ``mannequin``, and for sweeps of the fine voxel size, the input downsampling and the
number of laser positions (on ``letters-iti``, fine pass only, on the box the balanced coarse pass found),
it measures the reconstruction time (median of ``--repeats`` runs) and the accuracy:

* depth error on planar targets: |dominant depth − true depth| of the surface points on each flat
  target's footprint (the patch; each letter), the largest over the scene's targets;
* Chamfer distance between the surface points and the true surface samples;
* outlier fraction: surface points more than 1 cm from the true surface.

Every reconstruction runs through the batch path of ``nlos-lab sweep`` (``nlos_lab.reconstruct.sweep``: the task list,
each task the job ``nlos-lab reconstruct`` runs with that setting, the summary rows), so the published table comes
from the same code as a user's sweep: one after another in this process by default (undisturbed
times), or on a Dask cluster with ``--scheduler ADDRESS`` / ``--local-cluster``. ``--methods bp,phasor``
adds the methods as an axis (rows of other methods name it after the setting).

Writes the table to docs/benchmarks.md (section "Speed–accuracy trade-off (bench/tradeoff.py)") and a
plot to docs/tradeoff.png. The scans are simulated once at the paper's size (60 positions × 672 pixels
× 512 bins, noise, jitter and power drift) and written to scan files; fewer positions are taken as evenly
spread subsets. ``--smoke`` runs the same grid on tiny scans and prints the table without writing docs.

    python bench/tradeoff.py [--repeats 3] [--fine-repeats 1] [--methods bp] [--scheduler ADDR | --local-cluster]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import ROOT, machine_line, markdown_table, update_section  # noqa: E402

from nlos_lab.geometry import default_setup  # noqa: E402
from nlos_lab.io.scanfile import write_scan  # noqa: E402
from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint  # noqa: E402
from nlos_lab.reconstruct.recfile import read_reconstruction  # noqa: E402
from nlos_lab.reconstruct.sweep import make_tasks, run_sequential  # noqa: E402
from nlos_lab.reconstruct.tradeoff import draw_tradeoff  # noqa: E402
from nlos_lab.scan import Scan  # noqa: E402
from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene  # noqa: E402
from nlos_lab.simulate import simulate_scan  # noqa: E402

SECTION = "Speed–accuracy trade-off (bench/tradeoff.py)"
PNG = ROOT / "docs" / "tradeoff.png"


def subset_positions(scan: Scan, n: int) -> Scan:
    """The scan restricted to ``n`` laser positions spread evenly over the acquired ones."""
    idx = np.unique(np.linspace(0, scan.setup.n_positions - 1, n).round().astype(int))
    truth = scan.ground_truth
    if truth is not None:       # the injected jitter and power are per position too
        truth = replace(truth, jitter_s=None if truth.jitter_s is None else truth.jitter_s[idx],
                        power=None if truth.power is None else truth.power[idx])
    return replace(scan, setup=scan.setup.subset(positions=idx), images=scan.images[idx],
                   acquired=scan.acquired[idx], jitter_s=scan.jitter_s[idx], power=scan.power[idx],
                   ground_truth=truth)


def planar_targets(scene) -> list[tuple[np.ndarray, float]]:
    if scene.name == "patch":
        return [(scene.points, float(scene.points[:, 2].mean()))]
    if scene.name == "letters-iti":
        return [(scene.points[scene.part == k], LETTERS_DEPTH_M[k]) for k in range(3)]
    return []


def depth_error_mm(points: np.ndarray, scene) -> float | None:
    """The largest |dominant depth − true depth| over the scene's planar targets, mm (None: it has none)."""
    errors = []
    for footprint, depth in planar_targets(scene):
        on = on_footprint(points, footprint)
        errors.append(abs(dominant_depth(points[on, 2]) - depth) if on.sum() >= 3 else float("nan"))
    return max(errors) * 1e3 if errors else None


def summarise(runs: list[dict], scene) -> dict:
    """One table entry from the sweep rows of the same task in each round: median times, the accuracy of
    the first run's file (every run gives the same reconstruction)."""
    first = runs[0]
    points = read_reconstruction(first["out"]).points
    return {"total_s": statistics.median(r["total_s"] for r in runs),
            "bp_s": statistics.median(r["backprojection_s"] for r in runs), "runs": len(runs),
            "updates": first["updates"], "grid": first["grid"].split("x"), "depth_mm": depth_error_mm(points, scene),
            "chamfer_mm": None if first["chamfer_m"] is None else first["chamfer_m"] * 1e3,
            "outliers": first["outlier_fraction"] if first["outlier_fraction"] is not None else float("nan"),
            "points": first["points"], "out": first["out"]}


def fmt(v, spec=".2f") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "—"
    return format(v, spec)


def row(kind, scene_name, setting, m) -> list:
    rate = m["updates"] / m["bp_s"] / 1e9 if m["bp_s"] > 0 else float("nan")
    return [kind, scene_name, setting, "×".join(map(str, m["grid"])), fmt(m["total_s"]), fmt(m["bp_s"]),
            fmt(m["updates"] / 1e9), fmt(rate), m["runs"], fmt(m["depth_mm"]), fmt(m["chamfer_mm"]),
            fmt(100 * m["outliers"], ".1f"), m["points"]]


HEADER = ["run", "scene", "setting", "fine grid", "total s", "backproj. s", "G updates", "G upd/s", "runs",
          "depth err mm", "Chamfer mm", "outliers %", "points"]


def plot(series: dict, path: Path) -> None:
    """Time (log) against Chamfer distance for each sweep, one joined curve per sweep (the sweep's own
    trade-off plot function, nlos_lab.reconstruct.tradeoff)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if draw_tradeoff(series, path, lines=True, x_label="reconstruction time, s (median, log scale)",
                     y_label="Chamfer distance to the truth, mm",
                     title="nlos-lab reconstruction, letters-iti (60 × 672 × 512): speed vs accuracy, "
                           "2-core machine") is None:
        raise SystemExit("no setting has a Chamfer distance to plot")


METHOD_SEP = ", method "          # "fast, method phasor": a row of a method other than bp
SERIES = (("voxel size", "voxel size (5 → 1.7 mm)"), ("downsampling", "downsampling (pixels = time)"),
          ("positions", "laser positions"))


def series_from_rows(rows) -> dict:
    """The plot's curves (time, Chamfer, label) from table rows: the presets on letters-iti and each sweep."""
    t_col, c_col = HEADER.index("total s"), HEADER.index("Chamfer mm")
    series = {"presets, end to end": []}
    for _, label in SERIES:
        series[label] = []
    for r in rows:
        kind, scene_name, setting = str(r[0]), str(r[1]), str(r[2])
        setting, _, method = setting.partition(METHOD_SEP)
        tag = f" ({method})" if method else ""
        point = (float(r[t_col]), float(r[c_col]) if r[c_col] != "—" else float("nan"))
        if kind == "preset" and scene_name == "letters-iti":
            series.setdefault("presets, end to end" + tag, []).append((*point, setting))
        for prefix, label in SERIES:
            if kind == "sweep" and setting.startswith(prefix):
                series.setdefault(label + tag, []).append((*point, setting[len(prefix):].strip()))
    return {k: v for k, v in series.items() if v}


def rows_from_markdown() -> list[list[str]]:
    """The table rows of this script's section of docs/benchmarks.md (for --plot-only)."""
    from _report import BENCHMARKS_MD

    text = BENCHMARKS_MD.read_text()
    start = text.index(f"## {SECTION}")
    end = text.find("\n## ", start + 1)
    lines = text[start:end if end > 0 else None].splitlines()
    cells = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines if ln.startswith("| ")]
    return [c for c in cells[1:] if c and c[0] in ("preset", "sweep")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per setting (the median time is reported)")
    ap.add_argument("--fine-repeats", type=int, default=1,
                    help="runs for settings whose first run takes over 8 s (default 1, to bound the total)")
    ap.add_argument("--methods", default="bp", help="reconstruction methods to run every setting with, "
                                                    "comma-separated (as nlos-lab sweep --method; default bp)")
    ap.add_argument("--scheduler", default=None, help="run the grid on this Dask scheduler (default: in this process)")
    ap.add_argument("--local-cluster", action="store_true", help="run the grid on nlos-lab sweep's local cluster")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny scans (8 positions × 96 pixels), one run each; print the table, write nothing")
    ap.add_argument("--confocal", action="store_true",
                    help="instead of the streak scenes, the confocal captures (letters, a large tilted board): every "
                         "preset with bp, phasor and fk; written to its own section")
    ap.add_argument("--plot-only", action="store_true",
                    help="redraw docs/tradeoff.png from the table already in docs/benchmarks.md, measure nothing")
    args = ap.parse_args(argv)
    if args.plot_only:
        plot(series_from_rows(rows_from_markdown()), PNG)
        print(f"redrew {PNG} from docs/benchmarks.md")
        return 0
    if args.smoke:
        args.repeats = args.fine_repeats = 1
    n_pos, n_pix = (8, 96) if args.smoke else (60, 672)
    t_start = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="nlos-tradeoff-"))
    log = open(work / "progress.log", "w")  # the sweep's progress lines
    client = cluster = None
    if args.scheduler or args.local_cluster:
        from nlos_lab.app.cli_sweep import open_client, run_on_client

        client, cluster, where = open_client(args.scheduler, 64)
        print(f"running on {where}", flush=True)

        def execute(tasks):
            return run_on_client(client, tasks, stream=log)
    else:
        def execute(tasks):
            return run_sequential(tasks, stream=log)
    try:
        if args.confocal:
            rows = measure_confocal(args, work, execute, 16 if args.smoke else None)
        else:
            rows = measure_grid(args, work, execute, n_pos, n_pix)
    finally:
        log.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - t_start
    if args.smoke:
        print(markdown_table(HEADER, rows))
        return 0
    if args.confocal:
        update_section(CONFOCAL_SECTION, confocal_body(args, rows, total))
        print(f"wrote docs/benchmarks.md section {CONFOCAL_SECTION!r} in {total:.0f} s")
        return 0
    plot(series_from_rows(rows), PNG)
    methods = "" if args.methods == "bp" else f" --methods {args.methods}"
    body = "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/tradeoff.py --repeats {args.repeats} "
        f"--fine-repeats {args.fine_repeats}{methods}` in {total:.0f} s (including simulating the three scans).",
        "",
        "Scans simulated at the paper's size (60 positions × 672 pixels × 512 bins of 2 ps, noise, jitter, "
        "power drift, calibration spot) and written to scan files; every row is a task of the `nlos-lab "
        "sweep` path (`nlos_lab.reconstruct.sweep`: the job `nlos-lab reconstruct` runs with that setting), "
        "run one after another in one process. *preset* rows run the whole pipeline (coarse pass → fine grid → "
        "filter → confidence → surfaces); *sweep* rows run the fine pass alone (`--box`) on the world-aligned "
        "box around the grid the balanced preset's coarse pass set up for `letters-iti` (larger than that "
        "tilted grid), changing one setting of `balanced` (3 mm voxels, pixels /2). "
        "Times are the reconstruction file's `total_s` and `backprojection_s`, medians of `runs` runs (settings "
        "whose first run took over 8 s are run `--fine-repeats` times to keep the total near 5 minutes on 2 "
        "shared cores). Depth error: the largest, over the scene's "
        "planar targets (the patch; each letter), of |mode of the surface depths on the target's footprint − "
        "true depth|. Chamfer: mean of the two mean nearest-neighbour distances between the surface points "
        "and the true surface samples. Outliers: surface points more than 1 cm from the true surface. "
        "`mannequin` has no planar target. The machine is shared with other work, so times carry tens of "
        "percent of noise.",
        "",
        markdown_table(HEADER, rows),
        "",
        "![speed vs accuracy](tradeoff.png)",
    ])
    update_section(SECTION, body)
    print(f"wrote docs/benchmarks.md section and {PNG} in {total:.0f} s")
    return 0


def measure_grid(args, work: Path, execute, n_pos: int, n_pix: int) -> list[list]:
    """Simulate the scans, run the grid's tasks through the sweep path, return the table rows."""
    scenes = {name: make_scene(name) for name in ("patch", "letters-iti", "mannequin")}
    scan_paths, scans = {}, {}
    for name, scene in scenes.items():
        t0 = time.perf_counter()
        scans[name] = simulate_scan(scene, setup=default_setup(n_positions=n_pos, n_pixels=n_pix), seed=7)
        scan_paths[name] = write_scan(work / f"{name}.h5", scans[name])
        print(f"simulated {name} ({n_pos} × {n_pix} × 512) in {time.perf_counter() - t0:.1f} s", flush=True)
    methods = args.methods
    execute(make_tasks([scan_paths["patch"]], work / "warm", presets="fast"))   # load the numba kernels
    rounds = [0]

    def run(scan_list, **axes) -> list[tuple[dict, list[dict]]]:
        """Each task's summary rows over its runs: ``repeats`` runs, ``fine_repeats`` for slow ones."""
        def round_tasks():
            rounds[0] += 1
            out = work / f"round{rounds[0]}"
            out.mkdir()
            return make_tasks(scan_list, out, methods=methods, **axes)

        first = execute(round_tasks())
        runs = [[r] for r in first]
        n_max = max(args.repeats, args.fine_repeats)
        for k in range(1, n_max):
            want = [i for i, r in enumerate(first) if r["status"] == "done"
                    and k < (args.fine_repeats if r["total_s"] > 8.0 else args.repeats)]
            if not want:
                break
            tasks = round_tasks()
            for i, row in zip(want, execute([tasks[i] for i in want]), strict=True):
                runs[i].append(row)
        return list(zip(first, runs, strict=True))

    def label(setting: str, row: dict) -> str:
        m = row["method"]
        return setting if m in (None, "bp") else f"{setting}{METHOD_SEP}{m}"

    def add(kind, scene_name, setting, first, runs, table):
        if first["status"] != "done":
            print(f"{kind} {scene_name} {setting}: {first['status']}: {first['reason']}", flush=True)
            return None
        m = summarise(runs, scenes[scene_name])
        table.append(row(kind, scene_name, label(setting, first), m))
        print(" | ".join(map(str, table[-1])), flush=True)
        return m

    table: list[list] = []
    letters_box = None
    names = {str(p): n for n, p in scan_paths.items()}
    for first, runs in run(list(scan_paths.values()), presets="fast,balanced,fine"):
        scene_name = names[first["scan"]]
        m = add("preset", scene_name, first["preset"], first, runs, table)
        if m is not None and scene_name == "letters-iti" and first["preset"] == "balanced" and letters_box is None:
            corners = read_reconstruction(m["out"]).grid.corners()
            # rounded to the µm, as the table prints it
            letters_box = [round(float(v), 6) for k in range(3) for v in (corners[:, k].min(), corners[:, k].max())]
    if letters_box is None:
        raise SystemExit("the balanced preset found no grid on letters-iti; the sweeps need its box")
    letters = scan_paths["letters-iti"]
    for first, runs in run([letters], presets="balanced", voxel_sizes="0.005,0.004,0.003,0.002,0.0017",
                           box=letters_box):
        add("sweep", "letters-iti", f"voxel size {float(first['voxel_size']) * 1e3:g} mm", first, runs, table)
    for first, runs in run([letters], presets="balanced", downsamples="1,2,4,8", box=letters_box):
        add("sweep", "letters-iti", f"downsampling /{first['downsample']}", first, runs, table)
    subsets = []
    for n in (60, 30, 15, 8):
        n = min(n, n_pos)
        path = work / f"letters-iti-{n}-positions.h5"
        if not path.exists():
            write_scan(path, subset_positions(scans["letters-iti"], n))
            subsets.append((path, n))
    counts = {str(p): n for p, n in subsets}
    for first, runs in run([p for p, _ in subsets], presets="balanced", box=letters_box):
        add("sweep", "letters-iti", f"positions {counts[first['scan']]}", first, runs, table)
    return table


CONFOCAL_SECTION = "Speed–accuracy trade-off on confocal captures (bench/tradeoff.py --confocal)"


def measure_confocal(args, work: Path, execute, n_spots: int | None) -> list[list]:
    """The confocal captures of ``_confocal_captures`` through the sweep path: every preset × bp, phasor, fk."""
    from _confocal_captures import CAPTURES, N_SPOTS, confocal_capture

    scenes, paths = {}, {}
    for name in CAPTURES:
        t0 = time.perf_counter()
        scan, scene = confocal_capture(name, n_spots=n_spots or N_SPOTS)
        scenes[name], paths[name] = scene, write_scan(work / f"{name}.h5", scan)
        print(f"simulated {name} ({scan.setup.n_positions} spots × {scan.setup.n_bins} bins) in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    names = {str(p): n for n, p in paths.items()}
    execute(make_tasks([paths["letters-confocal"]], work / "warm", presets="fast", methods="bp,phasor,fk"))
    rounds = []
    for k in range(max(args.repeats, 1)):
        out = work / f"confocal-round{k}"
        out.mkdir()
        tasks = make_tasks(list(paths.values()), out, presets="fast,balanced,fine", methods="bp,phasor,fk")
        if rounds:      # later rounds only for the tasks that are quick enough to repeat
            keep = [i for i, r in enumerate(rounds[0]) if r["status"] == "done"
                    and k < (args.fine_repeats if r["total_s"] > 8.0 else args.repeats)]
            done = execute([tasks[i] for i in keep])
            rows_k = [None] * len(tasks)
            for i, r in zip(keep, done, strict=True):
                rows_k[i] = r
            rounds.append(rows_k)
        else:
            rounds.append(execute(tasks))
    table = []
    for i, first in enumerate(rounds[0]):
        scene_name = names[first["scan"]]
        setting = f"{first['preset']}, method {first['method'] or 'bp'}"
        if first["status"] != "done":
            print(f"preset {scene_name} {setting}: {first['status']}: {first['reason']}", flush=True)
            continue
        runs = [r[i] for r in rounds if r[i] is not None]
        table.append(row("preset", scene_name, setting, summarise(runs, scenes[scene_name])))
        print(" | ".join(map(str, table[-1])), flush=True)
    return table


def confocal_body(args, rows, total: float) -> str:
    return "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/tradeoff.py --confocal --repeats {args.repeats} "
        f"--fine-repeats {args.fine_repeats}` in {total:.0f} s (including simulating the two captures).",
        "",
        "Confocal captures (laser and sensor on the same wall spot, a regular 64 × 64 grid; "
        "`bench/_confocal_captures.py`): `letters-confocal`, the letters I, T, I at 22, 24, 26 cm behind a "
        "0.4 m grid, 8 ps bins; `board-confocal`, a 35 × 35 cm board tilted 30° at 66–84 cm behind a 0.8 m "
        "grid, 16 ps bins; forward model, 500 counts peak, Poisson noise. Every row is a task of the "
        "`nlos-lab sweep` path run end to end (coarse pass → fine grid → method → confidence → surfaces), one "
        "after another in one process; times are medians of `runs` runs. f-k migration has no voxel × "
        "measurement updates (its G updates column is 0). Depth error, Chamfer and outliers as in the streak "
        "table; the tilted board has no single depth, so only Chamfer and outliers. The machine is shared "
        "with other work, so times carry tens of percent of noise.",
        "",
        markdown_table(HEADER, rows),
    ])


if __name__ == "__main__":
    sys.exit(main())
