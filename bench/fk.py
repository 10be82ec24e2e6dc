"""f-k migration end to end on a 64 × 64 × 2048 confocal capture, against backprojection of the same file.

The capture: a 35 × 35 cm board tilted 30° about the vertical, centred 75 cm from the wall (depths 66–84 cm),
scanned confocally on a 64 × 64 grid over 0.8 m × 0.8 m, 2048 bins of 4 ps, rendered by the project's
forward model with Poisson noise and written as a y-tal confocal capture (H as (T, Sx, Sy), times in metres
of optical path excluding the first and last bounces, as y-tal's confocal renders store them).

Timed, in this process after one warm-up run (numba kernels compiled and cached), median of
``--repeats`` runs: ``nlos-lab reconstruct CAPTURE --out R.h5 --method fk`` through the command's own
``run`` (reading the file, the coarse pass, the fine grid, f-k migration, confidence, surfaces, writing the
reconstruction file), and the same command with ``--method bp`` (the paired backprojection kernel) as the
baseline measured in the same run. Also reported: the f-k stage alone (``backprojection_s`` of the
timings), and the board's recovery: the share of the board's samples with a surface point within 1 cm
laterally and 1.5 cm in depth, and the median depth error of the surface points against the board's plane.

    python bench/fk.py [--repeats 3] [--capture PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _report import machine_line, markdown_table, update_section  # noqa: E402

from nlos_lab.app import cli_reconstruct as reconstruct_cli  # noqa: E402
from nlos_lab.forward import render_paired  # noqa: E402
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow  # noqa: E402
from nlos_lab.reconstruct.recfile import read_reconstruction  # noqa: E402
from nlos_lab.scenes import plane  # noqa: E402

SECTION = "f-k migration of a confocal capture (bench/fk.py)"
N_SPOTS, WALL_M, N_BINS, BIN_S = 64, 0.8, 2048, 4e-12
BOARD = {"centre": (0.0, 0.0, 0.75), "size_m": 0.35, "tilt_deg": 30.0, "spacing_m": 3e-3}


def write_capture(path: Path, seed: int = 0):
    xs = np.linspace(-WALL_M / 2, WALL_M / 2, N_SPOTS)
    grid = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((N_SPOTS, N_SPOTS))], axis=-1)
    spots = grid.reshape(-1, 3)
    scene = plane(**BOARD)
    setup = Setup(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), spots, spots, np.array([0.0, 0.0, 1.0]),
                  TimeWindow(0.0, BIN_S, N_BINS))
    counts = render_paired(setup, scene, exclude_first_and_last=True)
    counts *= 200.0 / counts.max()
    noisy = np.random.default_rng(seed).poisson(counts).astype(np.float32)
    with h5py.File(path, "w") as h5:
        h5["H"] = noisy[:, 0, :].T.reshape(N_BINS, N_SPOTS, N_SPOTS)
        h5["H_format"] = np.int64(1)                                  # T_Sx_Sy
        h5["laser_grid_xyz"] = grid
        h5["sensor_grid_xyz"] = grid
        h5["delta_t"] = BIN_S * C_M_PER_S
        h5["t_start"] = 0.0
        h5["t_accounts_first_and_last_bounces"] = False
    return scene


def run_command(capture: Path, out: Path, method: str) -> float:
    args = reconstruct_cli.parse_args([str(capture), "--out", str(out), "--method", method, "--overwrite"])
    t0, c0 = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = reconstruct_cli.run(args)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    if rc != 0:
        raise SystemExit(f"nlos-lab reconstruct --method {method} failed with exit status {rc}")
    return elapsed, cpu


def recovery(scene, points: np.ndarray) -> tuple[float, float]:
    """Share of the board's samples with a surface point within 1 cm laterally and 1.5 cm in depth, and the
    median |depth error| (m) of the points against the board's plane."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return 0.0, float("nan")
    tree = cKDTree(points[:, :2])
    covered = 0
    for p, near in zip(scene.points, tree.query_ball_point(scene.points[:, :2], 0.01), strict=True):
        if near and np.min(np.abs(points[near, 2] - p[2])) <= 0.015:
            covered += 1
    t = math.radians(BOARD["tilt_deg"])
    normal = np.array([-math.sin(t), 0.0, math.cos(t)])
    err = np.abs((points - np.asarray(BOARD["centre"])) @ normal) / normal[2]
    return covered / len(scene.points), float(np.median(err))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--capture", type=Path, default=None,
                        help="keep the rendered capture at this path and reuse it when it exists")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        capture = args.capture or Path(tmp) / "confocal.h5"
        t0 = time.perf_counter()
        scene = plane(**BOARD) if capture.exists() else write_capture(capture)
        render_s = time.perf_counter() - t0
        print(f"capture ready in {render_s:.1f} s", flush=True)
        results, cpu_s = {}, {}
        for method in ("fk", "bp"):
            run_command(capture, Path(tmp) / f"warm-{method}.h5", method)
            times, cpus, stage = [], [], []
            for r in range(args.repeats):
                out = Path(tmp) / f"{method}-{r}.h5"
                wall, cpu = run_command(capture, out, method)
                times.append(wall)
                cpus.append(cpu)
                rec = read_reconstruction(out)
                stage.append(float(rec.timings["backprojection_s"]))
            cover, depth_err = recovery(scene, rec.points)
            results[method] = statistics.median(times)
            cpu_s[method] = statistics.median(cpus)
            grid = rec.grid
            rows.append([method, f"{statistics.median(times):.2f}", f"{statistics.median(cpus):.2f}",
                         f"{statistics.median(stage):.2f}",
                         "×".join(str(n) for n in grid.shape), f"{grid.voxel_size[0] * 1e3:.1f}",
                         f"{100 * cover:.0f} %", f"{depth_err * 1e3:.1f}", args.repeats])
            print(rows[-1], flush=True)
    total = time.perf_counter() - t_start
    load_after = os.getloadavg()
    verdict = ("meets" if results["fk"] <= 3.0 else "misses") + " the target of ≤ 3 s"
    body = (
        f"Machine: {machine_line()}. Written by `python bench/fk.py --repeats {args.repeats}` in {total:.0f} s. "
        f"Load average (1, 5, 15 min) before {', '.join(f'{x:.2f}' for x in load_before)}, after "
        f"{', '.join(f'{x:.2f}' for x in load_after)}: the 2 cores are shared with other work.\n\n"
        f"Capture: {N_SPOTS} × {N_SPOTS} confocal spots over {WALL_M} m, {N_BINS} bins of {BIN_S * 1e12:.0f} ps, "
        f"a {BOARD['size_m'] * 100:.0f} cm square board tilted {BOARD['tilt_deg']:.0f}° at "
        f"{BOARD['centre'][2] * 100:.0f} cm, y-tal file (rendering not timed). *end to end*: "
        "`nlos-lab reconstruct CAPTURE --out R.h5 --method M` in-process after a warm-up (read, coarse pass, "
        "fine grid, the method, confidence, surfaces, write), median of the runs; *method stage*: the fine "
        "pass's f-k migration or backprojection alone (`backprojection_s`). *board covered*: share of the "
        "board's samples with a surface point within 1 cm laterally and 1.5 cm in depth; *depth error*: median "
        "distance along z of the surface points from the board's plane.\n\n"
        + markdown_table(["method", "end to end s", "CPU s", "method stage s", "fine grid", "voxel mm",
                          "board covered", "depth error mm", "runs"], rows)
        + f"\n\nf-k end to end: {results['fk']:.2f} s wall, {verdict}; {cpu_s['fk']:.2f} s of process CPU time "
        "(both threads; the wall time of the same work on two otherwise idle cores is at most that, as long as "
        f"the run does not wait on the disk). Backprojection of the same capture by the same command: "
        f"{results['bp']:.2f} s wall, {cpu_s['bp']:.2f} s CPU.")
    update_section(SECTION, body)
    print(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
