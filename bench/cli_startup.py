"""Benchmark of the command line's start: ``nlos-lab --help`` and single commands' ``--help``, each a fresh process.

Prints a table and writes the "Command-line start" section of docs/benchmarks.md. Baseline, measured in the same
run: the interpreter starting and exiting (``python -c pass``), the floor any command pays. The top-level help
lists the commands from a static table and imports no command module; a command's ``--help`` imports that
command's module and what its options describe (``reconstruct`` the methods' table, with numba).

    python bench/cli_startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import machine_line, markdown_table, update_section  # noqa: E402

TARGET_S = 0.3
"""``nlos-lab --help`` should answer within this (wall clock, a fresh process)."""


def _entry() -> list[str]:
    """The installed ``nlos-lab`` script beside this interpreter, else ``python -m nlos_lab``."""
    script = Path(sys.executable).with_name("nlos-lab")
    found = script if script.exists() else shutil.which("nlos-lab")
    return [str(found)] if found else [sys.executable, "-m", "nlos_lab"]


def time_command(argv: list[str], repeats: int) -> tuple[float, list[float]]:
    """Median wall-clock seconds of running ``argv`` to its end, over ``repeats`` runs after one untimed run."""
    times = []
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        elapsed = time.perf_counter() - t0
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(argv)} exited {done.returncode}: {done.stderr.strip()[-300:]}")
        if k:
            times.append(elapsed)
    return statistics.median(times), times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per case (median reported)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    entry = _entry()
    cases = [("python -c pass (baseline: the interpreter alone)", [sys.executable, "-c", "pass"]),
             ("nlos-lab --help", entry + ["--help"]),
             ("nlos-lab bench --help", entry + ["bench", "--help"]),
             ("nlos-lab reconstruct --help", entry + ["reconstruct", "--help"])]
    rows = []
    for label, command in cases:
        med, times = time_command(command, args.repeats)
        rows.append([label, f"{med:.3f}", f"{min(times):.3f}–{max(times):.3f}"])
        print(f"{label}: median {med:.3f} s over {len(times)} runs", flush=True)
    table = markdown_table(["command", "median (s)", "range (s)"], rows)
    print(table)
    top = float(rows[1][1])
    print(f"nlos-lab --help: {top:.3f} s, target {TARGET_S} s: {'met' if top <= TARGET_S else 'NOT met'}")
    load = os.getloadavg()[0]
    body = (f"`python bench/cli_startup.py --repeats {args.repeats}` on {machine_line()}; load average "
            f"{load:.1f} when it finished (other work shared the cores). Entry point: `{' '.join(entry)}`.\n\n"
            f"{table}\n\n"
            "Each row is a fresh process run to its end (wall clock, after one untimed run that warms the file "
            "cache). The top-level help lists the commands from the static table of `nlos_lab/app/cli.py` and "
            "imports no command module, none of numba, scipy, h5py, matplotlib, the reconstruction, the "
            "simulators or the drivers (tests/test_cli_startup.py checks which modules it imports); a command's "
            "`--help` imports that command's module and what its options describe (`reconstruct` lists the "
            "methods, which loads numba). Before the table, building the parser imported every command and "
            f"`nlos-lab --help` took about 1.8–2.1 s here. Target: `nlos-lab --help` within {TARGET_S} s.")
    if not args.no_write:
        update_section("Command-line start (bench/cli_startup.py)", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
