"""How fast a live picture of a confocal raster scan can be refreshed as its rows complete.

A confocal scan with a SPAD and a TCSPC unit measures one wall point per dwell: a row of N points at 10 ms
takes N × 10 ms, and a live view that redraws after each completed row has that long to do it. This script
times the redraw the window would need: a reconstruction of the rows measured so far, on the capture's own
lattice, by the light-cone transform (``lct``) and by f-k migration (``fk``), for 32 × 32 and 64 × 64 scans of
the simulated letters I, T, I at 22, 24 and 26 cm (bench/_confocal_captures.py: the project's forward model,
8 ps bins, 384 bins, Poisson noise). The rows not yet measured are unacquired positions of the same scan.

Each row of the table is the median of ``--repeats`` runs (after one warm-up run that also loads numba's
cached kernels) of ``reconstruct(scan with the first k rows acquired, preset balanced, method)``, for k = 1,
N/2 and N, whole pipeline (filter, confidence, surfaces) included; "keeps up" compares the slowest of the
three with the row time at 10 ms dwell.

    python bench/confocal_live.py [--repeats 5] [--sizes 32,64]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _confocal_captures import confocal_capture  # noqa: E402
from _report import machine_line, markdown_table, median_time, update_section  # noqa: E402

from nlos_lab.reconstruct.params import preset  # noqa: E402
from nlos_lab.reconstruct.pipeline import reconstruct  # noqa: E402

DWELL_S = 10e-3
METHODS = ("lct", "fk")


def rows_so_far(scan, n: int, rows: int):
    """``scan`` with only its first ``rows`` rows of ``n`` points acquired (the raster order of the capture)."""
    acquired = np.zeros(n * n, dtype=bool)
    acquired[:rows * n] = True
    return dataclasses.replace(scan, acquired=acquired)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", default="32,64", help="scan sizes N (N × N points), comma separated")
    args = ap.parse_args(argv)
    sizes = [int(v) for v in args.sizes.split(",")]
    table = []
    for n in sizes:
        scan, _ = confocal_capture("letters-confocal", n_spots=n)
        row_budget_s = n * DWELL_S
        for method in METHODS:
            params = preset("balanced").with_(method=method)
            times = {}
            for rows in (1, n // 2, n):
                partial = rows_so_far(scan, n, rows)
                times[rows], _ = median_time(lambda partial=partial, params=params: reconstruct(partial, params),
                                             repeats=args.repeats)
            slowest = max(times.values())
            table.append([f"{n} × {n}", method, *(f"{times[k]:.3f}" for k in (1, n // 2, n)),
                          f"{row_budget_s:.2f}", "yes" if slowest < row_budget_s else "no"])
            print(table[-1], flush=True)
    body = (f"`python bench/confocal_live.py --repeats {args.repeats}` on {machine_line()}.\n\n"
            + markdown_table(["scan", "method", "refresh after row 1 (s)", "after row N/2 (s)",
                              "after row N (s)", "row time at 10 ms dwell (s)", "keeps up"], table)
            + "\n\nEach time is the median reconstruction of the rows measured so far (the others unacquired) on the "
              "capture's own lattice, preset balanced, the whole pipeline included; a live view that redraws "
              "once per completed row keeps up when that time is below the row's measuring time (N points × "
              "10 ms). Capture: the simulated letters at 22, 24 and 26 cm behind an N × N grid over 0.4 m, 8 ps "
              "bins, 384 bins (bench/_confocal_captures.py).")
    update_section("Live refresh of a confocal raster, per completed row (bench/confocal_live.py)", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
