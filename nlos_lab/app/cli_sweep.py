"""``nlos-lab sweep SCAN... --out DIR``: batch reconstructions and parameter sweeps on a Dask cluster.

The composition-root side of :mod:`nlos_lab.reconstruct.sweep`: it parses the command line into the task list
(every scan × every setting, each setting's parameters made and checked as reconstruct makes them, before
any work starts), opens the Dask
client — on a :class:`distributed.LocalCluster` of worker processes on this machine (workers × numba
threads = the cores), or on an existing scheduler given by ``--scheduler tcp://HOST:PORT`` — submits one
Dask task per (scan, setting), prints progress on stderr (done / total, running, failed) as the workers
report, and writes ``summary.csv``, ``summary.json`` and ``tradeoff.png`` into DIR. A failing task is a row
of the summary with its one-line reason; the others go on. Exit status 0 when every task is done or
skipped, 1 when one failed or was refused, 2 on bad input (nothing run). docs/sweep.md has the details.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import uuid
from pathlib import Path

from nlos_lab.errors import InvalidParameterError, NlosLabError
from nlos_lab.reconstruct.methods.base import parse_number
from nlos_lab.reconstruct.sweep import (
    Progress,
    SweepTask,
    make_tasks,
    one_line,
    plot_tradeoff,
    run_task,
    write_summary,
)

EXIT_BAD_INPUT = 2
EXIT_SOME_FAILED = 1
TOPIC = "nlos-lab-sweep"          # the Dask event topic on which workers say a task started
CONNECT_TIMEOUT_S = 20
WORKER_WAIT_S = 60


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        description="Reconstruct every SCAN with every combination of the listed settings, one Dask task per "
                    "(scan, setting), each running the reconstruction `nlos-lab reconstruct` runs with those "
                    "options. Writes "
                    "one reconstruction file and PLY per task into DIR (named SCAN__SETTING.h5), summary.csv, "
                    "summary.json and the trade-off plot tradeoff.png. Re-running the same command skips outputs "
                    "that exist and validate. Without --scheduler it starts a local cluster of worker processes "
                    "(workers x numba threads = the cores). See docs/sweep.md.")
    p.add_argument("scans", nargs="+", metavar="SCAN",
                   help="scan files (nlos-lab-scan or y-tal HDF5); on a cluster, paths the workers can read "
                        "(a shared filesystem mounted at the same path)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the reconstructions and the summary (made if missing; its parent must exist)")
    p.add_argument("--preset", default="balanced", metavar="P[,P...]",
                   help="presets to sweep, comma-separated: fast, balanced, fine (default balanced)")
    p.add_argument("--method", default=None, metavar="M[,M...]",
                   help="reconstruction methods to sweep, comma-separated (as reconstruct --method); default: "
                        "reconstruct's default")
    p.add_argument("--voxel-size", default=None, metavar="V[,V...]",
                   help="fine-pass voxel sizes to sweep, metres, comma-separated, e.g. 0.005,0.003")
    p.add_argument("--wavelength", default=None, metavar="W[,W...]",
                   help="phasor virtual wavelengths to sweep, metres, comma-separated (as reconstruct "
                        "--wavelength)")
    p.add_argument("--downsample", default=None, metavar="N[,N...]",
                   help="fine-pass input downsampling factors to sweep (integers >= 1, comma-separated)")
    p.add_argument("--box", nargs=6, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"), default=None,
                   help="world-frame box in metres for every task (as reconstruct --box; skips the coarse pass)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: start a local "
                        "cluster on this machine)")
    p.add_argument("--workers", default=None, metavar="N",
                   help="local cluster: worker processes (default: the cores, at most one per task)")
    p.add_argument("--threads", default=None, metavar="N",
                   help="local cluster: numba threads per worker (default: cores / workers, at least 1)")
    p.add_argument("--memory-limit", default=None, metavar="BYTES",
                   help="local cluster: memory limit per worker, e.g. 4GB (default: the machine's memory / "
                        "workers); a task whose estimate exceeds its worker's limit is refused")
    p.set_defaults(func=run)


def _fail(message: str) -> int:
    print(f"nlos-lab sweep: error: {one_line(message)}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _positive_int(text, option: str) -> int | None:
    if text is None:
        return None
    s = str(text).strip()
    if not s.isdigit() or int(s) < 1:
        raise InvalidParameterError(f"{option} must be an integer >= 1, got {text!r}")
    return int(s)


def cluster_shape(n_tasks: int, workers: int | None, threads: int | None, cores: int | None = None):
    """(workers, numba threads per worker) of the local cluster: workers × threads = the cores by default."""
    cores = cores or os.cpu_count() or 1
    if workers is None:
        workers = max(1, min(cores // (threads or 1), n_tasks))
    if threads is None:
        threads = max(1, cores // workers)
    return workers, threads


def run(args) -> int:
    try:
        box = None if args.box is None else [parse_number(v, f"--box {name}") for v, name in
                                             zip(args.box, ("X0", "X1", "Y0", "Y1", "Z0", "Z1"), strict=True)]
        tasks = make_tasks(args.scans, args.out, presets=args.preset, methods=args.method,
                           voxel_sizes=args.voxel_size, wavelengths=args.wavelength, downsamples=args.downsample,
                           box=box)
        workers = _positive_int(args.workers, "--workers")
        threads = _positive_int(args.threads, "--threads")
        memory_limit = _memory_limit(args.memory_limit)
        if args.scheduler is not None and (workers or threads or memory_limit):
            raise InvalidParameterError(
                "--workers, --threads and --memory-limit shape the local cluster; with --scheduler the cluster's "
                "workers are set where they are started (dask worker --nworkers/--nthreads/--memory-limit)")
        out_dir = Path(tasks[0].out).parent
        if not out_dir.parent.is_dir():
            raise InvalidParameterError(f"the folder above --out ({out_dir.parent}) does not exist")
        if out_dir.exists() and not out_dir.is_dir():
            raise InvalidParameterError(f"--out {out_dir} exists and is not a folder")
    except InvalidParameterError as err:
        return _fail(str(err))
    t0 = time.perf_counter()
    try:
        client, cluster, where = open_client(args.scheduler, len(tasks), workers, threads, memory_limit)
    except NlosLabError as err:
        return _fail(str(err))
    try:
        out_dir.mkdir(exist_ok=True)
    except OSError as err:
        client.close()
        if cluster is not None:
            cluster.close()
        return _fail(f"cannot make the folder --out {out_dir}: {err}")
    print(f"sweep: {len(tasks)} tasks ({len({t.scan for t in tasks})} scans × "
          f"{len({t.setting for t in tasks})} settings) on {where}", file=sys.stderr, flush=True)
    try:
        rows = run_on_client(client, tasks, summary_dir=out_dir)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return finish(rows, out_dir, time.perf_counter() - t0, {"cluster": where})


def finish(rows: list[dict], out_dir: Path, elapsed_s: float, info: dict) -> int:
    """Write the summary and the plot, print the totals; the command's exit status."""
    csv_path, json_path = write_summary(rows, out_dir, {**info, "elapsed_s": elapsed_s})
    try:
        png = plot_tradeoff(rows, out_dir / "tradeoff.png")
    except (OSError, ValueError, ImportError) as err:
        png = None
        print(f"nlos-lab sweep: could not draw the trade-off plot: {one_line(err)}", file=sys.stderr)
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("done", "skipped", "failed", "refused")}
    print(f"sweep of {len(rows)} tasks in {elapsed_s:.1f} s: {counts['done']} done, {counts['skipped']} skipped, "
          f"{counts['failed']} failed, {counts['refused']} refused")
    for r in rows:
        if r["status"] in ("failed", "refused"):
            print(f"  {r['status']}: {Path(r['out']).name}: {r['reason']}")
    print(f"  wrote {csv_path}, {json_path.name}" + (f", {png.name}" if png else ""))
    return 0 if counts["failed"] + counts["refused"] == 0 else EXIT_SOME_FAILED


def _memory_limit(text):
    if text is None:
        return None
    from dask.utils import parse_bytes

    try:
        value = parse_bytes(str(text))
    except (ValueError, TypeError):
        raise InvalidParameterError(f"--memory-limit must be a size such as 4GB or 500MB, got {text!r}") from None
    if value <= 0:
        raise InvalidParameterError(f"--memory-limit must be positive, got {text!r}")
    return int(value)


# --- the cluster ----------------------------------------------------------------------------------------------

def start_local_cluster(workers: int, threads: int, memory_limit: int | None = None):
    """A LocalCluster of ``workers`` processes, one Dask thread each (one task at a time), each running
    numba with ``threads`` threads (NUMBA_NUM_THREADS in the worker's environment)."""
    import distributed

    return distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
        memory_limit=memory_limit if memory_limit is not None else "auto", silence_logs=logging.ERROR,
        env={"NUMBA_NUM_THREADS": str(threads)})


def open_client(scheduler, n_tasks: int, workers=None, threads=None, memory_limit=None):
    """``(client, cluster or None, description)``; NlosLabError with a one-line reason when it cannot."""
    import distributed

    cluster = None
    if scheduler is None:
        workers, threads = cluster_shape(n_tasks, workers, threads)
        try:
            cluster = start_local_cluster(workers, threads, memory_limit)
            client = distributed.Client(cluster)
        except Exception as err:
            if cluster is not None:
                cluster.close()
            raise NlosLabError(f"cannot start the local Dask cluster: {type(err).__name__}: {err}") from err
        where = f"a local cluster of {workers} workers × {threads} numba thread{'s' if threads > 1 else ''}"
    else:
        try:
            client = distributed.Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except Exception as err:
            raise NlosLabError(f"cannot connect to the Dask scheduler at {scheduler!r}: "
                               f"{type(err).__name__}: {err}") from err
        where = f"the Dask scheduler at {scheduler}"
    try:
        if not client.scheduler_info().get("workers"):
            print(f"sweep: waiting up to {WORKER_WAIT_S} s for a worker to join {where}", file=sys.stderr)
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        info = client.run(worker_info)
    except Exception as err:
        client.close()
        if cluster is not None:
            cluster.close()
        if isinstance(err, TimeoutError | distributed.TimeoutError):
            raise NlosLabError(f"no Dask worker joined {where} within {WORKER_WAIT_S} s") from err
        raise NlosLabError(f"a worker of {where} cannot run nlos-lab ({type(err).__name__}: {one_line(err)}); "
                           f"every worker needs nlos-lab installed (docs/sweep.md)") from err
    from nlos_lab import __version__

    others = sorted({i["version"] for i in info.values()} - {__version__})
    if others:
        print(f"sweep: warning: workers run nlos-lab {', '.join(others)}, this client {__version__}",
              file=sys.stderr)
    if scheduler is not None:
        where += f" ({len(info)} workers)"
    return client, cluster, where


def worker_info() -> dict:
    """What a worker runs (checked before the tasks are sent)."""
    from nlos_lab import __version__

    return {"version": __version__, "pid": os.getpid(), "numba_threads": os.environ.get("NUMBA_NUM_THREADS")}


def worker_budget(worker) -> tuple[int | None, str]:
    """The bytes a task may use on ``worker``: its memory limit times the fraction at which the nanny
    terminates it, less what the worker process already holds; None where the worker has no limit."""
    import dask
    import psutil

    from nlos_lab.reconstruct.memory import gb

    limit = getattr(getattr(worker, "memory_manager", None), "memory_limit", None)
    if not limit:
        return None, ""
    frac = dask.config.get("distributed.worker.memory.terminate", 0.95) or 1.0
    held = psutil.Process().memory_info().rss
    return (int(limit * frac - held),
            f"worker {worker.address}'s memory limit {gb(limit)} × {frac:g} (where it is stopped) less the "
            f"{gb(held)} it holds")


def task_on_worker(task: SweepTask, key: str) -> dict:
    """One sweep task, run on a Dask worker: says it started (the client's progress), then
    :func:`nlos_lab.reconstruct.sweep.run_task` within the worker's memory budget."""
    from distributed import get_worker

    worker = get_worker()
    worker.log_event(TOPIC, {"key": key, "event": "started", "worker": worker.address, "pid": os.getpid(),
                             "name": task.name})
    budget, source = worker_budget(worker)
    return run_task(task, budget_bytes=budget, budget_source=source, where=f"worker {worker.address}")


def _lost_row(task: SweepTask, err: BaseException) -> dict:
    from distributed import KilledWorker

    row = task.base_row()
    if isinstance(err, KilledWorker):
        reason = ("the workers running it died each time (Dask gave up after its allowed failures): killed from "
                  "outside or by the out-of-memory killer; see docs/sweep.md")
    else:
        reason = f"{type(err).__name__}: {one_line(err)}"
    row.update(status="failed", reason=reason)
    return row


def run_on_client(client, tasks: list[SweepTask], *, summary_dir=None, stream=None, on_event=None) -> list[dict]:
    """Run ``tasks`` on ``client``'s cluster; the summary rows in the order of ``tasks``.

    Progress goes to ``stream`` (stderr); ``summary_dir``: rewrite the summary there after every finished
    task (an interrupted sweep leaves what it finished on record); ``on_event(msg)``: called with each
    worker's "started" message (a dict with key, worker, pid, name).
    """
    from distributed import as_completed

    run_id = uuid.uuid4().hex[:8]
    keys = [f"nlos-sweep-{run_id}-{i}-{t.name}" for i, t in enumerate(tasks)]
    index = {k: i for i, k in enumerate(keys)}
    progress = Progress(total=len(tasks), stream=stream, slots=sum(client.nthreads().values()) or None)
    lock = threading.Lock()
    rows = [t.base_row() for t in tasks]

    def handler(event):
        msg = event[1] if isinstance(event, tuple | list) and len(event) == 2 else event
        if not isinstance(msg, dict) or msg.get("key") not in index:
            return
        with lock:
            progress.task_started(msg["key"])
        if on_event is not None:
            on_event(msg)

    client.subscribe_topic(TOPIC, handler)
    futures = [client.submit(task_on_worker, t, k, key=k, pure=False) for t, k in zip(tasks, keys, strict=True)]
    try:
        for fut in as_completed(futures):
            i = index[fut.key]
            try:
                rows[i] = fut.result()
            except Exception as err:        # the task itself never raises; this is a lost worker or a bug
                rows[i] = _lost_row(tasks[i], err)
            with lock:
                progress.task_finished(fut.key, rows[i])
            if summary_dir is not None:
                write_summary(rows, summary_dir, {"running": True})
    except BaseException:               # interrupted: what finished stays on record, the rest is "not run"
        client.cancel(futures)
        if summary_dir is not None:
            write_summary(rows, summary_dir, {"interrupted": True})
        raise
    finally:
        client.unsubscribe_topic(TOPIC)
    return rows
