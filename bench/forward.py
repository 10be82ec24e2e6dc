"""Benchmark of the forward model: rendering the default 60 × 672 × 512 scan.

Prints a table and writes the "Forward model" section of docs/benchmarks.md.
Baseline, measured in the same run: a plain numpy renderer of the same physics (per sample and
position, erf-integrated time response accumulated with np.add.at), timed on a few positions and
scaled linearly to 60 (its cost is linear in the positions).

    python bench/forward.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.special import erf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import machine_line, markdown_table, median_time, update_section  # noqa: E402

from nlos_lab.forward import DEFAULT_GAIN, render_expected  # noqa: E402
from nlos_lab.geometry import C_M_PER_S, default_setup, fit_time_window  # noqa: E402
from nlos_lab.scenes import load_mesh, make_scene  # noqa: E402


def bumpy_mesh_obj(path: Path, nx: int = 100, ny: int = 50) -> Path:
    """A 10 cm × 10 cm height field at ~25 cm with 2·nx·ny triangles of ≤ 1 mm² (one sample each)."""
    x = np.linspace(-0.05, 0.05, nx + 1)
    y = np.linspace(-0.05, 0.05, ny + 1)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    zz = 0.25 + 0.01 * np.sin(40 * xx) * np.cos(30 * yy)
    verts = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in verts]
    for i in range(nx):
        for j in range(ny):
            a, b, c, d = idx[i, j] + 1, idx[i + 1, j] + 1, idx[i + 1, j + 1] + 1, idx[i, j + 1] + 1
            lines += [f"f {a} {c} {b}", f"f {a} {d} {c}"]     # wound so the normals face the wall
    path.write_text("\n".join(lines) + "\n")
    return path


def numpy_baseline(setup, scene, positions: int) -> float:
    """Seconds per position of a plain numpy renderer (same physics) over ``positions`` positions."""
    sig = setup.sigma_s
    edges = setup.time_start_s + np.arange(setup.n_bins + 1) * setup.time_bin_s
    out = np.zeros((setup.n_pixels, setup.n_bins))
    t0 = time.perf_counter()
    for i in range(positions):
        L = setup.laser_spots[i]
        r1 = np.linalg.norm(L - setup.laser_origin)
        for m in range(scene.n_samples):
            s, n = scene.points[m], scene.normals[m]
            d2 = s - L
            r2 = np.linalg.norm(d2)
            d3 = s - setup.wall_pixels
            r3 = np.linalg.norm(d3, axis=1)
            g = (max(d2[2] / r2, 0) * max(-(d2 @ n) / r2, 0) * np.clip(-(d3 @ n) / r3, 0, None)
                 * np.clip(d3[:, 2] / r3, 0, None) / (r2**2 * r3**2)) * scene.areas[m] * DEFAULT_GAIN / math.pi**3
            t = (r1 + r2 + r3 + setup.r4()) / C_M_PER_S
            cdf = 0.5 * (1 + erf((edges[None, :] - t[:, None]) / (sig * math.sqrt(2))))
            out += g[:, None] * np.diff(cdf, axis=1)
    return (time.perf_counter() - t0) / positions


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median reported)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        # 10 000 triangles of ~1 mm², one sample each at 1.5 mm spacing
        mesh = load_mesh(bumpy_mesh_obj(Path(tmp) / "bumpy.obj"), spacing_m=1.5e-3, name="bumpy-mesh")
    cases = [("mannequin (capsules, with self-occlusion)", make_scene("mannequin")),
             ("patch", make_scene("patch")),
             (f"bumpy mesh, {mesh.n_samples} samples", mesh)]
    rows = []
    for label, scene in cases:
        setup, _ = fit_time_window(default_setup(), scene.points)
        def cold(setup=setup, scene=scene):
            scene.__dict__.pop("_camera_side_cache", None)     # time the whole render, camera side included
            render_expected(setup, scene)

        med, times = median_time(cold, repeats=args.repeats)
        base_pos = 1 if scene.n_samples > 2000 else 2
        per_pos = numpy_baseline(setup, scene.subset(np.arange(min(scene.n_samples, 500))), base_pos)
        base_total = per_pos * setup.n_positions * scene.n_samples / min(scene.n_samples, 500)
        rows.append([label, scene.n_samples, f"{setup.n_positions}×{setup.n_pixels}×{setup.n_bins}",
                     f"{med:.2f}", f"{min(times):.2f}–{max(times):.2f}", f"{base_total:.0f}",
                     f"{base_total / med:.0f}×"])
        print(f"{label}: median {med:.2f} s over {len(times)} runs", flush=True)
    table = markdown_table(["scene", "samples", "N×P×T", "render median (s)", "range (s)",
                            "numpy baseline (s, extrapolated)", "speed-up"], rows)
    print(table)
    load = os.getloadavg()[0]
    body = (f"`python bench/forward.py --repeats {args.repeats}` on {machine_line()}; load average "
            f"{load:.1f} when it finished (other work shared the 2 cores).\n\n{table}\n\n"
            "Render = `nlos_lab.forward.render_expected`, noise-free expected counts, after one untimed "
            "warm-up run (numba compilation excluded), the scene's cached camera-side terms dropped before "
            "each run (a rig rendering one spot at a time reuses them: ~0.1 s per mannequin spot). "
            "Baseline: the same physics in plain numpy (loop over "
            "positions and samples, erf-integrated response), timed on ≤ 500 samples and 1–2 positions and "
            "scaled linearly. Target: the 10 000-sample mesh renders 60 positions in under 10 s.")
    if not args.no_write:
        update_section("Forward model (bench/forward.py)", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
