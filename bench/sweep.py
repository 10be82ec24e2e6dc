"""A 12-task sweep through the Dask LocalCluster against the same tasks one after another in one process.

Two small simulated scans (``patch`` and ``letters-iti``, 12 laser positions × 672 pixels × 512 bins) ×
presets fast, balanced × voxel sizes 4, 5, 6 mm = 12 tasks, each the whole ``nlos-lab reconstruct``
(coarse pass, fine pass, filter, confidence, surfaces, files) as ``nlos-lab sweep`` runs it:

* *one process*: :func:`nlos_lab.reconstruct.sweep.run_sequential` (numba on all cores, one task after another);
* *LocalCluster*: ``nlos-lab sweep``'s own cluster (workers × numba threads = the cores) and
  :func:`nlos_lab.app.cli_sweep.run_on_client`.

Both after one untimed warm-up round (numba kernels loaded in every process); each timed round writes into
a fresh folder so nothing is skipped. Reports the median wall time of ``--repeats`` rounds, the ratio, the
cluster's start-up, and where the time goes (the reconstructions themselves, the task's own overhead
around them — reading the scan, the memory check, reading the result back, the accuracy —, and Dask's
dispatch); checks the two give identical reconstructions. Writes the section "Batch sweep on Dask
(bench/sweep.py)" of docs/benchmarks.md.

    python bench/sweep.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import machine_line, markdown_table, update_section  # noqa: E402

from nlos_lab.geometry import default_setup  # noqa: E402
from nlos_lab.io.scanfile import write_scan  # noqa: E402
from nlos_lab.reconstruct.sweep import make_tasks, run_sequential  # noqa: E402
from nlos_lab.scenes import make_scene  # noqa: E402
from nlos_lab.simulate import simulate_scan  # noqa: E402

SECTION = "Batch sweep on Dask (bench/sweep.py)"
DATASETS = ("heatmap", "filtered", "confidence", "depth_map", "points")


def identical(a: str, b: str) -> bool:
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        return all(np.array_equal(fa[k][()], fb[k][()], equal_nan=True) for k in DATASETS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed rounds of each way (median reported)")
    args = ap.parse_args(argv)
    import distributed

    from nlos_lab.app.cli_sweep import cluster_shape, run_on_client, start_local_cluster

    work = Path(tempfile.mkdtemp(prefix="nlos-sweep-bench-"))
    scans = []
    for name in ("patch", "letters-iti"):
        path = work / f"{name}.h5"
        write_scan(path, simulate_scan(make_scene(name), setup=default_setup(n_positions=12, n_pixels=672), seed=3))
        scans.append(path)

    def tasks(tag: str):
        return make_tasks(scans, work / tag, presets="fast,balanced", voxel_sizes="0.004,0.005,0.006")

    n_tasks = len(tasks("x"))
    quiet = open(work / "progress.log", "w")  # the progress lines of every round

    def sequential(tag):
        ts = tasks(tag)
        Path(ts[0].out).parent.mkdir()
        t0 = time.perf_counter()
        rows = run_sequential(ts, stream=quiet)
        return time.perf_counter() - t0, rows

    workers, threads = cluster_shape(n_tasks, None, None)
    t0 = time.perf_counter()
    cluster = start_local_cluster(workers, threads)
    client = distributed.Client(cluster)
    client.wait_for_workers(workers)
    startup_s = time.perf_counter() - t0

    def on_cluster(tag):
        ts = tasks(tag)
        Path(ts[0].out).parent.mkdir()
        t0 = time.perf_counter()
        rows = run_on_client(client, ts, stream=quiet)
        return time.perf_counter() - t0, rows

    load = [os.getloadavg()[0]]
    seq, par = [], []
    try:
        sequential("seq-warm")
        on_cluster("dask-warm")
        for k in range(args.repeats):          # alternate, so both ways see the same load of the machine
            seq.append(sequential(f"seq-{k}"))
            par.append(on_cluster(f"dask-{k}"))
            load.append(os.getloadavg()[0])
    finally:
        client.close()
        cluster.close()
    quiet.close()

    for _, rows in seq + par:
        bad = [r for r in rows if r["status"] != "done"]
        if bad:
            raise SystemExit(f"a task did not finish: {bad[0]['out']}: {bad[0]['reason']}")
    same = all(identical(a["out"], b["out"]) for a, b in zip(seq[-1][1], par[-1][1], strict=True))

    def med(runs, fn):
        return statistics.median(fn(rows, wall) for wall, rows in runs)

    def parts(runs):
        return {
            "wall": med(runs, lambda rows, wall: wall),
            "recon": med(runs, lambda rows, wall: sum(r["total_s"] for r in rows)),
            "bp": med(runs, lambda rows, wall: sum(r["backprojection_s"] for r in rows)),
            "task": med(runs, lambda rows, wall: sum(r["task_s"] for r in rows)),
            "cpu": med(runs, lambda rows, wall: sum(r["cpu_s"] for r in rows)),
        }

    s, p = parts(seq), parts(par)
    ratio = s["wall"] / p["wall"]
    slots = workers
    header = ["way", "wall s (median)", "Σ reconstruction s", "of it backprojection s", "Σ task s",
              "task overhead s", "dispatch s", "Σ task CPU s", "cores used (CPU / wall)"]
    table = [
        ["one process, one after another", f"{s['wall']:.2f}", f"{s['recon']:.2f}", f"{s['bp']:.2f}",
         f"{s['task']:.2f}", f"{s['task'] - s['recon']:.2f}", f"{s['wall'] - s['task']:.2f}", f"{s['cpu']:.2f}",
         f"{s['cpu'] / s['wall']:.2f}"],
        [f"LocalCluster {workers} workers × {threads} numba thread(s)", f"{p['wall']:.2f}", f"{p['recon']:.2f}",
         f"{p['bp']:.2f}", f"{p['task']:.2f}", f"{p['task'] - p['recon']:.2f}",
         f"{p['wall'] - p['task'] / slots:.2f}", f"{p['cpu']:.2f}", f"{p['cpu'] / p['wall']:.2f}"],
    ]
    cores = os.cpu_count() or 1
    busy = max(load) > cores
    most_cores = max(s["cpu"] / s["wall"], p["cpu"] / p["wall"])
    if ratio >= 1:
        verdict = (f"The cluster wins by running whole tasks side by side: the parts of a reconstruction that "
                   f"run on one thread (filter, confidence, surfaces, file I/O) and numba's parallel loops over "
                   f"small grids leave cores idle in one process, while {workers} single-threaded workers keep "
                   f"them busy.")
    else:
        verdict = (f"Here the cluster loses: per task its reconstruction takes {p['recon'] / n_tasks:.2f} s "
                   f"instead of {s['recon'] / n_tasks:.2f} s (one numba thread instead of {threads * workers}, "
                   f"and {workers} tasks sharing the memory bandwidth and the cores with everything else "
                   f"running), which side-by-side tasks do not make up for; Dask adds its dispatch on top.")
    body = "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/sweep.py --repeats {args.repeats}`.",
        "",
        f"{n_tasks} tasks: scans `patch` and `letters-iti` simulated with 12 laser positions × 672 pixels × 512 "
        "bins, × presets fast, balanced × `--voxel-size` 0.004, 0.005, 0.006 — each the whole `nlos-lab "
        "reconstruct` (coarse pass, fine pass, filter, confidence, surfaces, reconstruction file and PLY) "
        "as `nlos-lab sweep` runs it. One untimed warm-up round of each way (numba kernels loaded in every "
        "process), then timed rounds alternating between the two ways; wall times are medians; every round "
        f"writes a fresh folder. 1-minute load average during the rounds: {min(load):.1f}–{max(load):.1f} on "
        f"{cores} cores" + (" — the machine was shared with other work, so these times carry a lot of noise."
                            if busy else "."),
        "",
        markdown_table(header, table),
        "",
        f"**Ratio: one process / LocalCluster = {ratio:.2f}** ({s['wall']:.2f} s → {p['wall']:.2f} s), not "
        f"counting the cluster's start-up of {startup_s:.1f} s (once per `nlos-lab sweep` command: {workers} "
        f"worker processes importing numpy, numba, h5py, nlos-lab). Reconstructions identical between the two "
        f"ways: {'yes' if same else 'NO'}.",
        "",
        "Where the time goes. *Σ reconstruction*: the pipeline's own `total_s` summed over the tasks; "
        "*task overhead*: the rest of each task (reading the scan once, for the memory check and the "
        "reconstruction, writing and reading back the result, the accuracy), summed; *dispatch*: wall time not "
        f"covered by tasks (for the cluster: wall − Σ task / {slots} workers: sending tasks, the scheduler, "
        "collecting results, a worker idle at the end); *Σ task CPU*: processor time of the task's process "
        "(all its threads; on the cluster it includes the worker's own Dask threads: event loop, heartbeats, "
        f"memory monitor) — the cluster's tasks used {p['cpu'] / s['cpu']:.2f}× the processor time of the one "
        "process; *cores used*: Σ task CPU / wall, "
        f"out of {cores}: the parallelism each way got. {verdict}" + (
            f" With the machine this loaded, neither way got more than {most_cores:.1f} "
            f"of the {cores} cores, so the ratio says more about sharing the cores with other work than about "
            "Dask; rerun on an idle machine for the bench PC's figure." if busy else "") +
        " Small tasks make the fixed costs visible: dispatch and the reading and checking around each "
        "reconstruction do not grow with the grid.",
    ])
    update_section(SECTION, body)
    print(body)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
