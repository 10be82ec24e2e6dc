"""End-to-end reconstruction speed, memory and accuracy: coarse pass, adaptive fine pass, live update.

On scans simulated at the paper's size (60 positions × 672 pixels × 512 bins, noise, jitter, power drift,
calibration spot) of ``mannequin`` and ``letters-iti``:

* the **coarse pass** alone (search volume, 8 mm, input pixels /8 and time /4, filter, confidence, object);
* the **fine preset** end to end (coarse pass + adaptive refinement + filter + confidence + surfaces), and
  the same with the full fine grid (``adaptive=False``), with the surfaces compared: per column of the
  depth map, |adaptive − full|, and on ``letters-iti`` each letter's depth error (mode of the depths on
  its footprint − truth) for both;
* the **peak memory** of each end-to-end run: ``ru_maxrss`` of a fresh child process that reads the scan
  file and reconstructs it (so it includes Python, numpy, numba's compiled kernels and the scan's data);
* the **incremental update** of the live view: one position added by ``Backprojector.add_position`` on
  the grid the ``balanced`` preset sets up for the scene (pixels /2), median over positions.

Times are medians of ``--repeats`` runs (each end-to-end run in its own child process, after one warm-up
child that compiles nothing new: numba's cache is on disk). The machine is shared: the load average is
printed with the results.

    python bench/pipeline.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _report import ROOT, machine_line, markdown_table, update_section  # noqa: E402

SECTION = "Pipeline: coarse pass, adaptive fine pass, memory, live update (bench/pipeline.py)"
CACHE = Path(os.environ.get("NLOS_BENCH_CACHE", "/tmp/nlos-bench-scans"))


def scan_file(name: str) -> Path:
    """The scene's simulated scan (60 × 672 × 512, seed 7), simulated once and kept in CACHE."""
    from nlos_lab.geometry import default_setup
    from nlos_lab.io.scanfile import write_scan
    from nlos_lab.scenes import make_scene
    from nlos_lab.simulate import simulate_scan

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{name}-60x672-seed7.h5"
    if not path.exists():
        t0 = time.perf_counter()
        scan = simulate_scan(make_scene(name), setup=default_setup(n_positions=60, n_pixels=672), seed=7)
        write_scan(path, scan)
        print(f"simulated {name} in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def child(path: str, adaptive: bool, out: str) -> int:
    """One end-to-end fine-preset reconstruction in this (fresh) process; writes timings and results."""
    from nlos_lab.io.scanfile import read_scan
    from nlos_lab.reconstruct import preset, reconstruct

    scan = read_scan(path)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    rec = reconstruct(scan, preset("fine").with_(adaptive=adaptive))
    wall = time.perf_counter() - t0
    np.savez(out, depth_map=rec.depth_map, points=rec.points)
    info = {"wall_s": wall, "timings": rec.timings, "shape": list(rec.grid.shape),
            "rss_peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "rss_after_read_bytes": rss_before, "scan_bytes": int(np.asarray(scan.images).nbytes)}
    Path(out + ".json").write_text(json.dumps(info))
    return 0


def run_child(path: Path, adaptive: bool, tag: str) -> tuple[dict, dict]:
    out = str(CACHE / f"out-{tag}")
    subprocess.run([sys.executable, __file__, "--child", str(path), "1" if adaptive else "0", out], check=True,
                   cwd=ROOT)
    info = json.loads(Path(out + ".json").read_text())
    arrays = dict(np.load(out + ".npz"))
    return info, arrays


def coarse_pass_times(scan, repeats: int) -> list[float]:
    """Wall time of the coarse pass alone (as reconstruct() runs it), ``repeats`` runs after a warm-up."""
    from nlos_lab.reconstruct import pipeline, preset
    from nlos_lab.reconstruct.coarse import fine_grid, object_voxels, search_grid

    params = preset("fine")
    positions = pipeline.check_scan_data(scan)

    def once():
        search = search_grid(scan.setup, params.coarse_voxel_m, jitter_s=scan.jitter_s[positions])
        vol = pipeline._volume(scan, search, params, pixel_factor=params.coarse_pixel_factor,
                               time_factor=params.coarse_time_factor, window=params.coarse_conf_window,
                               progress=None, label="coarse pass", chunk=None)
        pts, w = object_voxels(vol.confidence, search, params.coarse_threshold, heat=vol.heatmap,
                               min_heat=params.coarse_min_heat)
        return fine_grid(pts, w, search, scan.setup.wall_normal, params.voxel_size_m, params.margin_m,
                         params.orient)

    once()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        once()
        times.append(time.perf_counter() - t0)
    return times


def incremental_times(scan, n: int = 10) -> tuple[list[float], tuple]:
    """Seconds per Backprojector.add_position on the balanced preset's grid, for ``n`` positions."""
    from nlos_lab.reconstruct import Backprojector, preset, reconstruct

    params = preset("balanced")
    grid = reconstruct(scan, params).grid
    bp = Backprojector(scan.setup, grid, usable_pixels=scan.usable_pixels(), pixel_factor=params.pixel_factor)
    bp.add_position(0, scan.corrected_image(0), scan.jitter_s[0])          # warm-up
    times = []
    for i in range(1, n + 1):
        img = scan.corrected_image(i)
        t0 = time.perf_counter()
        bp.add_position(i, img, scan.jitter_s[i])
        times.append(time.perf_counter() - t0)
    return times, grid.shape


def letter_errors(points) -> list[float]:
    from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint
    from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene

    scene = make_scene("letters-iti")
    errs = []
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = on_footprint(points, scene.points[scene.part == k])
        errs.append(abs(dominant_depth(points[on, 2]) - depth) if on.sum() else float("nan"))
    return errs


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        return child(sys.argv[2], sys.argv[3] == "1", sys.argv[4])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per measurement (the median is reported)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    from nlos_lab.io.scanfile import read_scan

    t_start = time.perf_counter()
    load_before = os.getloadavg()
    rows, notes = [], []
    for name in ("mannequin", "letters-iti"):
        path = scan_file(name)
        scan = read_scan(path)
        ct = coarse_pass_times(scan, args.repeats)
        rows.append([name, "coarse pass (8 mm, /8 px, /4 t)", f"{statistics.median(ct):.2f}", "—", "—", "—", "—",
                     "—", f"{len(ct)}"])
        print(rows[-1], flush=True)
        results = {}
        for adaptive in (True, False):
            run_child(path, adaptive, f"{name}-warm")
            infos, arrays = [], None
            for r in range(args.repeats):
                info, arrays = run_child(path, adaptive, f"{name}-{int(adaptive)}-{r}")
                infos.append(info)
            results[adaptive] = (infos, arrays)
            tim = [i["timings"] for i in infos]
            total = statistics.median(i["wall_s"] for i in infos)
            bp = statistics.median(t["backprojection_s"] for t in tim)
            rss = max(i["rss_peak_bytes"] for i in infos)
            rows.append([name, "fine, adaptive" if adaptive else "fine, full grid", f"{total:.2f}", f"{bp:.2f}",
                         f"{tim[0]['updates'] / 1e9:.2f}", "×".join(map(str, infos[0]["shape"])), f"{rss / 1e9:.2f}",
                         "", f"{len(infos)}"])
            if adaptive:
                lv = tim[0]["adaptive_levels"]
                notes.append(f"{name}, adaptive levels: " + "; ".join(
                    f"{x['voxel_size_m'] * 1e3:.1f} mm: {x['active_blocks']}/{x['total_blocks']} blocks, "
                    f"{x['updates'] / 1e9:.2f} G updates" for x in lv))
            print(rows[-1], flush=True)
        a, f = results[True][1]["depth_map"], results[False][1]["depth_map"]
        both = np.isfinite(a) & np.isfinite(f)
        diff = float(np.max(np.abs(a[both] - f[both]))) if both.any() else float("nan")
        acc = (f"columns with a surface: adaptive {int(np.isfinite(a).sum())}, full {int(np.isfinite(f).sum())}, "
               f"both {int(both.sum())}; largest depth difference {diff * 1e3:.3f} mm")
        if name == "letters-iti":
            ea, ef = letter_errors(results[True][1]["points"]), letter_errors(results[False][1]["points"])
            acc += ("; letter depth errors (mm) adaptive " + ", ".join(f"{e * 1e3:.2f}" for e in ea)
                    + ", full " + ", ".join(f"{e * 1e3:.2f}" for e in ef))
        rows[-2][7] = acc
        rows[-1][7] = "reference"
        inc, shape = incremental_times(scan)
        rows.append([name, f"live: add_position, balanced grid {'×'.join(map(str, shape))}, px /2",
                     f"{statistics.median(inc):.3f}", "—", "—", "×".join(map(str, shape)), "—",
                     f"max {max(inc):.3f} s", f"{len(inc)} positions"])
        print(rows[-1], flush=True)
    load_after = os.getloadavg()
    total = time.perf_counter() - t_start
    header = ["scene", "run", "time s", "backproj. s", "G updates", "fine grid", "peak RSS GB", "accuracy", "runs"]
    table = markdown_table(header, rows)
    print(table)
    print("\n".join(notes))
    if args.no_write:
        return 0
    body = "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/pipeline.py --repeats {args.repeats}` in "
        f"{total:.0f} s. Load average (1, 5, 15 min) before {load_before[0]:.2f}, {load_before[1]:.2f}, "
        f"{load_before[2]:.2f}, after {load_after[0]:.2f}, {load_after[1]:.2f}, {load_after[2]:.2f}: the 2 cores "
        "are shared with other work, so times carry tens of percent of noise.",
        "",
        "Scans simulated at the paper's size (60 × 672 × 512). *coarse pass*: search volume, backprojection, "
        "filter, confidence, object voxels and fine grid, median of in-process runs. *fine* rows: the `fine` "
        "preset end to end (coarse pass + fine pass + filter + confidence + surfaces) in a fresh child process "
        "per run reading the scan file, median wall time; *peak RSS*: the largest `ru_maxrss` of those children "
        "(includes Python, the libraries, numba's kernels and the scan's 83 MB of data). *accuracy*: the adaptive "
        "run's surfaces against the full grid's. *live*: `Backprojector.add_position` of one position on the "
        "grid the `balanced` preset sets up for the scene, median (and max) over 10 positions; the bench "
        "acquires a position in 5–20 s.",
        "",
        table,
        "",
        *[f"* {n}" for n in notes],
    ])
    update_section(SECTION, body)
    print(f"wrote the section of docs/benchmarks.md in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
