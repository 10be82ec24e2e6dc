"""Phasor fields against backprojection: time at ``balanced`` and the mannequin's Chamfer distance at ``fine``.

On scans simulated at the paper's size (60 positions × 672 pixels × 512 bins, noise, jitter, power drift,
calibration spot; the same files as bench/pipeline.py, seed 7):

* **time**: ``reconstruct`` end to end (coarse pass, fine pass, confidence, surfaces) on ``letters-iti`` and
  ``mannequin`` at ``balanced`` with ``--method bp`` and ``--method phasor``, in this process after one
  untimed warm-up run each (numba compiled), median of ``--repeats``; the ratio phasor / bp of the total
  and of the fine backprojection, measured in the same run;
* **accuracy**: the mannequin at ``fine`` with each method (bp: the preset's adaptive refinement; phasor:
  the full fine grid), Chamfer distance (nlos_lab.reconstruct.accuracy) to the true surface samples and
  the outlier share (> 1 cm), one run each (deterministic).

    python bench/phasor.py [--repeats 3] [--no-fine]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _report import machine_line, markdown_table, update_section  # noqa: E402
from pipeline import scan_file  # noqa: E402

SECTION = "Phasor fields against backprojection (bench/phasor.py)"


def timed(scan, params, repeats: int) -> tuple[dict, object]:
    from nlos_lab.reconstruct import reconstruct

    reconstruct(scan, params)                                   # warm-up: compiles, caches
    totals, bps, recon = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        recon = reconstruct(scan, params)
        totals.append(time.perf_counter() - t0)
        bps.append(recon.timings["backprojection_s"])
    return {"total_s": statistics.median(totals), "bp_s": statistics.median(bps), "runs": repeats}, recon


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-fine", action="store_true", help="skip the mannequin at the fine preset")
    args = ap.parse_args(argv)

    from nlos_lab.io.scanfile import read_scan
    from nlos_lab.reconstruct import preset
    from nlos_lab.reconstruct.accuracy import chamfer_distance, outlier_fraction
    from nlos_lab.scenes import make_scene

    rows = []
    for name in ("letters-iti", "mannequin"):
        scan = read_scan(scan_file(name))
        res = {}
        for method in ("bp", "phasor"):
            res[method], recon = timed(scan, preset("balanced").with_(method=method), args.repeats)
            print(f"{name} balanced {method}: total {res[method]['total_s']:.2f} s, fine backprojection "
                  f"{res[method]['bp_s']:.2f} s, grid {recon.grid.shape}", flush=True)
        rows.append([name, f"{res['bp']['total_s']:.2f}", f"{res['phasor']['total_s']:.2f}",
                     f"{res['phasor']['total_s'] / res['bp']['total_s']:.2f}", f"{res['bp']['bp_s']:.2f}",
                     f"{res['phasor']['bp_s']:.2f}", f"{res['phasor']['bp_s'] / res['bp']['bp_s']:.2f}",
                     args.repeats])
    body = [f"Machine: {machine_line()}; load average {os.getloadavg()[0]:.1f} when done (shared machine).",
            "",
            "`balanced` preset, 60 positions × 672 pixels × 512 bins, end to end in one process, median of "
            "the runs after one warm-up; phasor with its default pulse (λ = 4 voxels = 12 mm, 3 cycles). "
            "The target is phasor ≤ 2.5 × backprojection: phasor backprojects the real and the imaginary part "
            "of the filtered data with the same kernel (2 × the updates) plus one FFT filter per position; its fine "
            "backprojection also runs through `Backprojector` (numpy pixel grouping per position) where bp streams "
            "`PreparedScan` (numba grouping), which is why its backprojection ratio is above 2.",
            "",
            markdown_table(["scene", "bp total s", "phasor total s", "ratio", "bp fine backprojection s",
                            "phasor fine backprojection s", "ratio", "runs"], rows)]
    if not args.no_fine:
        scene = make_scene("mannequin")
        scan = read_scan(scan_file("mannequin"))
        fine_rows = []
        from nlos_lab.reconstruct import reconstruct
        for method, wavelength in (("bp", None), ("phasor", None), ("phasor", 0.016)):
            t0 = time.perf_counter()
            recon = reconstruct(scan, preset("fine").with_(method=method, wavelength_m=wavelength))
            label = method if wavelength is None else f"{method} --wavelength {wavelength}"
            dt = time.perf_counter() - t0
            ch = chamfer_distance(recon.points, scene.points) if len(recon.points) else float("nan")
            out = outlier_fraction(recon.points, scene.points) if len(recon.points) else float("nan")
            print(f"mannequin fine {label}: {dt:.1f} s, Chamfer {ch * 1e3:.2f} mm, outliers {out * 100:.1f} %, "
                  f"{len(recon.points)} points", flush=True)
            fine_rows.append([label, f"{dt:.1f}", f"{ch * 1e3:.2f}", f"{out * 100:.1f}", len(recon.points)])
        body += ["", "Mannequin at `fine` (1.7 mm voxels, full input; bp with the adaptive refinement, phasor "
                 "on the full fine grid; default pulse λ = 4 × 1.7 = 6.8 mm, 3 cycles, and λ = 16 mm), one run each. "
                 "Target: Chamfer ≤ 8 mm with the best method. The default wavelength at `fine` is short for the "
                 "camera: its 15 ps response (σ = 1.9 mm of path) keeps about exp(−(2π·1.9/6.8)²/2) ≈ 21 % of a "
                 "6.8 mm carrier against 76 % of a 16 mm one, so the default pulse sees mostly noise-limited "
                 "detail; the default stays tied to the voxel size (as documented), `--wavelength` chooses.", "",
                 markdown_table(["method", "total s", "Chamfer mm", "outliers %", "points"], fine_rows)]
    body += ["", "Command: `python bench/phasor.py" + (f" --repeats {args.repeats}" if args.repeats != 3 else "")
             + (" --no-fine" if args.no_fine else "") + "`"]
    update_section(SECTION, "\n".join(body))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
