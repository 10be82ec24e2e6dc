"""``nlos-lab sweep``: batch reconstructions on real Dask clusters (a LocalCluster of 2 worker processes, and
separately started ``dask scheduler`` / ``dask worker`` processes), compared with ``nlos-lab reconstruct``.

The scans are tiny (6 simulated positions of the patch scene; a synthetic point scatterer on 12 × 64), the
voxels coarse, so the file runs in about a minute on 2 cores.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from nlos_lab.app.cli import main
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import write_scan
from nlos_lab.reconstruct.params import preset
from nlos_lab.reconstruct.sweep import make_tasks, read_rows, scan_names, split_values
from nlos_lab.reconstruct.testing.synthetic import point_scan

pytestmark = [
    # every test runs a Dask cluster (worker processes) or a sweep through one
    pytest.mark.slow,
    # distributed's own shutdown chatter (sockets and subprocess pipes it closes late) is not ours to fix
    pytest.mark.filterwarnings("ignore::ResourceWarning:distributed.*"),
    pytest.mark.filterwarnings("ignore::ResourceWarning:tornado.*"),
    pytest.mark.filterwarnings("ignore:.*unclosed.*:ResourceWarning"),
]

DATASETS = ("heatmap", "filtered", "confidence", "depth_map", "points", "grid/origin", "grid/axes", "grid/voxel_size")
POINT = np.array([[0.005, -0.004, 0.25]])
POINT_BOX = ["-0.02", "0.02", "-0.02", "0.02", "0.23", "0.27"]


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """patch.h5 (simulated, with ground truth), point.h5 (synthetic, none) and corrupt.h5 (a truncated copy)."""
    d = tmp_path_factory.mktemp("scans")
    assert main(["simulate", "--scene", "patch", "--positions", "6", "--out", str(d / "patch.h5")]) == 0
    setup, _ = fit_time_window(default_setup(n_positions=12, n_pixels=64), POINT)
    write_scan(d / "point.h5", point_scan(setup, POINT, dtype=np.uint16))
    (d / "corrupt.h5").write_bytes((d / "point.h5").read_bytes()[:3000])
    # compile (or load) the reconstruction kernels here first, so the workers load them from numba's cache
    # instead of compiling them side by side
    reference(d / "point.h5", d / "warm.h5", "--preset", "fast")
    return d


def reference(scan: Path, out: Path, *options) -> Path:
    """``nlos-lab reconstruct`` in this process (the sweep must reproduce it bit for bit)."""
    assert main(["reconstruct", str(scan), "--out", str(out), *options]) == 0
    return out


def assert_same(a: Path, b: Path) -> None:
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        for name in DATASETS:
            x, y = fa[name][()], fb[name][()]
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=True), f"{name} differs between {a.name} and {b.name}"
        assert json.loads(fa.attrs["parameters"]) == json.loads(fb.attrs["parameters"])
        assert fa.attrs["source_scan"] == fb.attrs["source_scan"]


@pytest.fixture(scope="module")
def cluster():
    """A real LocalCluster of 2 worker processes (1 numba thread each), 1 GB of memory per worker."""
    import distributed

    from nlos_lab.app.cli_sweep import start_local_cluster

    cl = start_local_cluster(2, 1, memory_limit=10**9)
    client = distributed.Client(cl)
    yield cl, client
    client.close()
    cl.close()


# --- the task list --------------------------------------------------------------------------------------------

def test_task_list_is_every_scan_with_every_setting(tmp_path):
    """One task per (scan, setting); each writes its own file, named from the scan and the setting."""
    tasks = make_tasks(["a/x.h5", "b/y.h5"], tmp_path, presets="fast,balanced", voxel_sizes="0.004,0.006",
                       methods="bp")
    assert len(tasks) == 2 * 2 * 2
    assert len({t.out for t in tasks}) == len(tasks)
    assert {Path(t.out).name for t in tasks if t.scan.endswith("x.h5")} == {
        "x__fast_mbp_v0.004.h5", "x__fast_mbp_v0.006.h5", "x__balanced_mbp_v0.004.h5", "x__balanced_mbp_v0.006.h5"}
    t = tasks[0]
    # the parameters reconstruct makes from the same options: the preset with the swept values in it
    assert t.scan == os.path.abspath("a/x.h5") and t.box is None
    assert t.params == preset("fast").with_(method="bp", voxel_size_m=0.004)
    assert t.setting.label() == "preset=fast method=bp voxel=0.004"
    assert make_tasks(["a/x.h5"], tmp_path, downsamples="2")[0].params.pixel_factor == 2
    # two scans of the same name in different folders never share an output
    names = scan_names(["/d1/scan.h5", "/d2/scan.h5", "/d3/other.h5"])
    assert names["/d3/other.h5"] == "other" and len(set(names.values())) == 3
    with pytest.raises(InvalidParameterError, match="empty"):
        split_values("0.004,,0.006", "--voxel-size")
    with pytest.raises(InvalidParameterError, match="twice"):
        split_values("fast,fast", "--preset")
    # a setting or box reconstruct would refuse is refused while the list is made, naming the setting
    with pytest.raises(InvalidParameterError, match=r"setting 'preset=balanced downsample=0': pixel_factor"):
        make_tasks(["a/x.h5"], tmp_path, downsamples="2,0")
    with pytest.raises(InvalidParameterError, match="box Z0 = -0.1 m"):
        make_tasks(["a/x.h5"], tmp_path, box=[-0.02, 0.02, -0.02, 0.02, -0.1, 0.05])


def test_bad_setting_is_refused_before_anything_runs(scans, tmp_path, capsys):
    """A value reconstruct refuses stops the sweep at once with that one line (no cluster, no file)."""
    out = tmp_path / "out"
    assert main(["sweep", str(scans / "point.h5"), "--out", str(out), "--voxel-size", "0.004,abc"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--voxel-size must be a number" in err and "abc" in err
    assert main(["sweep", str(scans / "point.h5"), "--out", str(out), "--preset", "fast,huge"]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err
    assert main(["sweep", str(scans / "point.h5"), "--out", str(out), "--workers", "0"]) == 2
    assert "--workers must be an integer >= 1" in capsys.readouterr().err
    assert not out.exists()


# --- the embedded LocalCluster: same results as reconstruct, resumable ------------------------------------------

SWEEP_OPTIONS = ["--preset", "fast", "--voxel-size", "0.004,0.006", "--workers", "2"]


@pytest.fixture(scope="module")
def first_sweep(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    argv = ["sweep", str(scans / "patch.h5"), str(scans / "point.h5"), "--out", str(out), *SWEEP_OPTIONS]
    code = main(argv)
    return code, out, argv


def test_local_cluster_results_are_bit_identical_to_reconstruct(first_sweep, scans, tmp_path):
    """Each task runs exactly `nlos-lab reconstruct` (coarse pass, fine pass, filter, confidence, surfaces):
    on 2 worker processes with 1 numba thread each the datasets equal those of the command run here."""
    code, out, _ = first_sweep
    assert code == 0
    for scan in ("patch", "point"):
        for v in ("0.004", "0.006"):
            ref = reference(scans / f"{scan}.h5", tmp_path / f"{scan}-{v}.h5", "--preset", "fast", "--voxel-size", v)
            got = out / f"{scan}__fast_v{v}.h5"
            assert_same(ref, got)
            assert got.with_suffix(".ply").read_text() == ref.with_suffix(".ply").read_text()


def test_summary_has_every_task_with_accuracy_where_there_is_ground_truth(first_sweep, scans):
    """summary.csv / summary.json: a row per task with status, times, grid and points; the Chamfer distance
    and outlier fraction only for the simulated scan, which carries its true surface; and the plot."""
    _, out, _ = first_sweep
    rows = read_rows(out)
    with open(out / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(rows) == len(table) == 4
    for row, line in zip(rows, table, strict=True):
        assert row["status"] == line["status"] == "done"
        with h5py.File(row["out"], "r") as f:
            assert row["grid"] == "x".join(map(str, f["heatmap"].shape)) == line["grid"]
            assert row["points"] == len(f["points"]) == int(line["points"])
            assert row["total_s"] == json.loads(f.attrs["timings"])["total_s"] > 0
        assert row["voxel_size_m"] == pytest.approx(float(row["voxel_size"]))
        assert row["worker"].startswith("worker tcp://127.0.0.1:")
        if Path(row["scan"]).name == "patch.h5":
            assert 0 < row["chamfer_m"] < 0.2 and 0 <= row["outlier_fraction"] <= 1
            assert float(line["chamfer_m"]) == row["chamfer_m"]
        else:
            assert row["chamfer_m"] is None and line["chamfer_m"] == ""
    assert (out / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rerun_skips_finished_outputs_and_remakes_an_invalid_one(first_sweep, capsys):
    """Re-running the same command keeps every output that reads back and matches its task (files untouched)
    and makes again the one that does not (here truncated, as an interrupted write would leave it)."""
    _, out, argv = first_sweep
    broken = out / "point__fast_v0.006.h5"
    good = {}
    for path in out.glob("*.h5"):
        if path != broken:
            good[path] = path.stat().st_mtime_ns
    with h5py.File(broken, "r") as f:
        heat = f["heatmap"][()]
    broken.write_bytes(broken.read_bytes()[:4000])
    capsys.readouterr()
    assert main(argv) == 0
    rows = {Path(r["out"]).name: r for r in read_rows(out)}
    assert rows[broken.name]["status"] == "done" and "made again" in rows[broken.name]["reason"]
    assert sorted(r["status"] for n, r in rows.items() if n != broken.name) == ["skipped"] * 3
    for path, mtime in good.items():
        assert path.stat().st_mtime_ns == mtime
    with h5py.File(broken, "r") as f:
        assert np.array_equal(f["heatmap"][()], heat)
    assert "1 done, 3 skipped, 0 failed" in capsys.readouterr().out


# --- failures in the batch -----------------------------------------------------------------------------------------

def test_corrupt_scan_is_reported_and_the_rest_complete(cluster, scans, tmp_path, capsys):
    """A truncated scan in the batch fails with its one-line reason; the other scans are reconstructed."""
    _, client = cluster
    out = tmp_path / "out"
    argv = ["sweep", str(scans / "point.h5"), str(scans / "corrupt.h5"), str(scans / "patch.h5"), "--out",
            str(out), "--preset", "fast", "--scheduler", client.scheduler.address]
    assert main(argv) == 1
    captured = capsys.readouterr()
    rows = {Path(r["scan"]).name: r for r in read_rows(out)}
    assert rows["corrupt.h5"]["status"] == "failed"
    reason = rows["corrupt.h5"]["reason"]
    assert reason.startswith(f"cannot read the scan '{scans / 'corrupt.h5'}'") and "\n" not in reason
    assert not os.path.exists(rows["corrupt.h5"]["out"])
    for name in ("point.h5", "patch.h5"):
        assert rows[name]["status"] == "done" and os.path.exists(rows[name]["out"])
    assert "2 done, 0 skipped, 1 failed" in captured.out
    assert "3/3 done, 0 running, 1 failed" in captured.err


def test_killed_worker_task_is_rescheduled_with_identical_result(cluster, scans, tmp_path):
    """SIGKILL of the worker process running a task mid-way: Dask runs it again on a live worker and the
    reconstruction still equals the one `nlos-lab reconstruct` makes."""
    from nlos_lab.app.cli_sweep import run_on_client

    _, client = cluster
    tasks = make_tasks([scans / "patch.h5"], tmp_path / "out", presets="balanced", voxel_sizes="0.0025")
    (tmp_path / "out").mkdir()
    starts = []
    lock = threading.Lock()

    def on_event(msg):
        with lock:
            starts.append(msg)
            if len(starts) == 1:
                os.kill(msg["pid"], signal.SIGKILL)

    rows = run_on_client(client, tasks, on_event=on_event)
    assert rows[0]["status"] == "done", rows[0]["reason"]
    assert len(starts) == 2 and starts[0]["pid"] != starts[1]["pid"]
    ref = reference(scans / "patch.h5", tmp_path / "ref.h5", "--preset", "balanced", "--voxel-size", "0.0025")
    assert_same(ref, Path(tasks[0].out))


def test_task_that_cannot_fit_its_worker_is_refused_with_the_estimate(cluster, scans, tmp_path):
    """A fine grid over a large box needs more than the worker's 1 GB: the pipeline's own memory estimate
    refuses it before it runs (nothing written), instead of the worker being killed for memory."""
    _, client = cluster
    out = tmp_path / "out"
    box = ["-0.3", "0.3", "-0.3", "0.3", "0.05", "0.6"]        # 12.7 M voxels of 2.5 mm: about 0.9 GB
    argv = ["sweep", str(scans / "patch.h5"), "--out", str(out), "--voxel-size", "0.0025", "--box", *box,
            "--scheduler", client.scheduler.address]
    assert main(argv) == 1
    (row,) = read_rows(out)
    assert row["status"] == "refused"
    assert "would need about" in row["reason"] and "memory limit 1.00 GB" in row["reason"]
    assert "--voxel-size" in row["reason"]
    # the grid stages alone: 64 bytes for each of the 240 × 240 × 220 voxels of 2.5 mm in the box
    assert row["memory_estimate_bytes"] >= 64 * 240 * 240 * 220
    assert not os.path.exists(row["out"])


# --- a separately started scheduler and worker ------------------------------------------------------------------------

@pytest.fixture()
def external_cluster(tmp_path):
    """`dask scheduler` and `dask worker` as their own processes on 127.0.0.1 (as on a real cluster)."""
    dask_cli = Path(sys.executable).with_name("dask")
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    procs = [subprocess.Popen([str(dask_cli), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], env=env, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([str(dask_cli), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard", "--host", "127.0.0.1", "--memory-limit", "2GB"],
                                      env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield address
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_sweep_through_a_separately_started_scheduler_and_worker(external_cluster, scans, tmp_path, capsys):
    """--scheduler tcp://127.0.0.1:PORT: the tasks run on the external worker, with the same result as
    reconstruct; a scan the worker cannot open is refused with the reason (the shared filesystem)."""
    out = tmp_path / "out"
    missing = "/nonexistent-share/scans/day1.h5"
    argv = ["sweep", str(scans / "point.h5"), missing, "--out", str(out), "--preset", "fast", "--box", *POINT_BOX,
            "--scheduler", external_cluster]
    assert main(argv) == 1
    assert f"on the Dask scheduler at {external_cluster} (1 workers)" in capsys.readouterr().err
    rows = {Path(r["scan"]).name: r for r in read_rows(out)}
    assert rows["point.h5"]["status"] == "done"
    refused = rows["day1.h5"]
    assert refused["status"] == "refused"
    assert refused["reason"].startswith(f"{refused['worker']} cannot open the scan '{missing}'")
    assert "shared filesystem" in refused["reason"] and refused["worker"].startswith("worker tcp://127.0.0.1:")
    ref = reference(scans / "point.h5", tmp_path / "ref.h5", "--preset", "fast", "--box", *POINT_BOX)
    assert_same(ref, Path(rows["point.h5"]["out"]))


def test_unreachable_scheduler_is_one_clear_line(scans, tmp_path, monkeypatch, capsys):
    """--scheduler at an address where nothing listens: exit status 2 and one line naming the address."""
    from nlos_lab.app import cli_sweep

    monkeypatch.setattr(cli_sweep, "CONNECT_TIMEOUT_S", 2)
    argv = ["sweep", str(scans / "point.h5"), "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("nlos-lab sweep: error: cannot connect to the Dask scheduler at 'tcp://127.0.0.1:9'")
    assert not (tmp_path / "out").exists()
