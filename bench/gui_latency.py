"""GUI event-loop latency of the bench window while a scan and the live reconstruction run.

A 5 ms precise QTimer in the GUI thread records how late each tick fires (lateness = time since the
previous tick − 5 ms). Measured first with the window idle (connected to the simulated rig, nothing
running: the baseline), then while a scan runs on the simulated rig (real drivers on simulated devices,
instant device timing, so the scan and the rendering of the simulated frames run flat out) with the live
reconstruction on, the window redrawing its views at its normal rate. Each condition is run ``--runs``
times; the table gives the median over runs of each statistic. Offscreen (QT_QPA_PLATFORM=offscreen).

    .venv/bin/python bench/gui_latency.py [--runs 3] [--protocol preview] [--no-write]

Writes the section "GUI latency (bench/gui_latency.py)" of docs/benchmarks.md. Target: worst case < 50 ms.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from PySide6 import QtCore, QtWidgets  # noqa: E402

from bench._report import machine_line, markdown_table, update_section  # noqa: E402

TICK_MS = 5
TARGET_MS = 50.0


class LatencyProbe(QtCore.QObject):
    """Records the lateness of a periodic precise timer in the thread it lives in (the GUI thread)."""

    def __init__(self, interval_ms: int = TICK_MS):
        super().__init__()
        self.interval_s = interval_ms / 1000
        self.timer = QtCore.QTimer(self)
        self.timer.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self.timer.setInterval(interval_ms)
        self.timer.timeout.connect(self._tick)
        self.lateness_s: list[float] = []
        self._last = 0.0

    def start(self) -> None:
        self.lateness_s = []
        self._last = time.perf_counter()
        self.timer.start()

    def _tick(self) -> None:
        now = time.perf_counter()
        self.lateness_s.append(max(0.0, now - self._last - self.interval_s))
        self._last = now

    def stop(self) -> np.ndarray:
        self.timer.stop()
        return np.array(self.lateness_s)


def spin_until(cond, timeout_s: float) -> bool:
    """Run the Qt event loop (not a busy loop) until ``cond()`` or the timeout."""
    loop = QtCore.QEventLoop()
    deadline = time.monotonic() + timeout_s
    check = QtCore.QTimer()
    check.setInterval(20)
    check.timeout.connect(lambda: loop.quit() if cond() or time.monotonic() > deadline else None)
    check.start()
    if not cond():
        loop.exec()
    check.stop()
    return bool(cond())


def stats_ms(lateness_s: np.ndarray) -> dict:
    ms = lateness_s * 1e3
    return {"ticks": len(ms), "median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "worst": float(ms.max())}


def measure(args) -> tuple[list[dict], list[dict], dict]:
    from nlos_lab.acquisition.protocols import load_protocol
    from nlos_lab.app.cli_gui import make_window

    QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    protocol = load_protocol(args.protocol)
    scene = protocol.scene or "patch"
    idle, busy, bare = [], [], []
    info = {}
    probe = LatencyProbe()
    for _ in range(args.runs):          # the machine's own floor: the same timer in an empty event loop
        probe.start()
        spin_until(lambda: False, args.idle_s)
        bare.append(stats_ms(probe.stop()))
    with tempfile.TemporaryDirectory() as tmp:
        win = make_window(output_dir=Path(tmp), refresh_ms=100)
        win.show()
        win.devices.scene.setCurrentText(scene)
        win.connect_sim(scene, 0, False)
        if not spin_until(lambda: win.session.is_connected and not win.session.device_busy, 60):
            raise SystemExit("the simulated rig did not connect")
        win.load_protocol(args.protocol)
        probe = LatencyProbe()
        for run in range(args.runs):
            probe.start()
            spin_until(lambda: False, args.idle_s)
            idle.append(stats_ms(probe.stop()))
            win.run_panel.out_path.setText(str(Path(tmp) / f"scan-{run}.h5"))
            t0 = time.perf_counter()
            probe.start()
            if not win.start_scan():
                raise SystemExit("the scan did not start: " + win.banner.plain_text())
            if not spin_until(lambda: win.last_outcome is not None and not win.session.scan_running, 300):
                raise SystemExit("the scan did not finish in 300 s")
            spin_until(lambda: False, 0.3)     # the last snapshot and redraws
            lat = probe.stop()
            wall = time.perf_counter() - t0
            outcome = win.last_outcome
            if outcome.state != "done":
                raise SystemExit(f"the scan ended {outcome.state}: {outcome.reason}")
            busy.append({**stats_ms(lat), "scan_s": wall, "positions": outcome.acquired,
                         "recon": win.recon.summary.text()})
            print(f"run {run + 1}: idle worst {idle[-1]['worst']:.1f} ms, during scan worst "
                  f"{busy[-1]['worst']:.1f} ms ({outcome.acquired} positions in {wall:.1f} s)", file=sys.stderr)
        info = {"bare": bare, "protocol": protocol.name, "positions": protocol.n_positions, "scene": scene,
                "grid": win.session.live_params, "recon": busy[-1]["recon"]}
        win.close()
    return idle, busy, info


def median_of(rows: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per condition (default 3)")
    ap.add_argument("--protocol", default="preview", help="protocol scanned (default preview, 12 positions)")
    ap.add_argument("--idle-s", type=float, default=2.0, help="seconds of idle measurement per run (default 2)")
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone")
    args = ap.parse_args(argv)
    load_before = os.getloadavg()[0]
    idle, busy, info = measure(args)
    load_after = os.getloadavg()[0]
    header = ["condition", "runs", "ticks per run", "median lateness (ms)", "p99 (ms)", "worst (ms)",
              "worst of all runs (ms)"]
    rows = []
    for name, data in (("empty event loop, no window (machine floor)", info["bare"]), ("idle window (baseline)", idle),
                       (f"scan + live reconstruction ({info['protocol']})", busy)):
        rows.append([name, len(data), f"{median_of(data, 'ticks'):.0f}", f"{median_of(data, 'median'):.2f}",
                     f"{median_of(data, 'p99'):.1f}", f"{median_of(data, 'worst'):.1f}",
                     f"{max(r['worst'] for r in data):.1f}"])
    table = markdown_table(header, rows)
    worst = median_of(busy, "worst")
    verdict = "meets" if worst < TARGET_MS else "misses"
    body = "\n".join([
        f"Command: `.venv/bin/python bench/gui_latency.py --runs {args.runs} --protocol {args.protocol}` "
        "(offscreen Qt).",
        f"Machine: {machine_line()}; 1-minute load average {load_before:.1f} before and {load_after:.1f} after "
        "the runs (other work shares the cores; the idle row shows what it costs the event loop alone).",
        "",
        f"Lateness of a {TICK_MS} ms precise QTimer in the GUI thread: the window idle on the simulated rig, "
        f"then while a {info['positions']}-position scan of the {info['scene']!r} scene runs on the simulated rig "
        f"(real drivers, instant device timing) with the live reconstruction on and the views redrawn every "
        f"100 ms. Each statistic is the median over the runs; a scan took "
        f"{median_of(busy, 'scan_s'):.1f} s.",
        "",
        table,
        "",
        f"Median worst-case lateness during the scan: {worst:.1f} ms, which {verdict} the target of "
        f"{TARGET_MS:.0f} ms; the same timer in an empty event loop on this machine already reaches "
        f"{median_of(info['bare'], 'worst'):.1f} ms (scheduling of the shared virtual machine). "
        f"Live view after the last run: {info['recon']}",
    ])
    print(table)
    print(f"\nworst-case lateness during the scan (median of runs): {worst:.1f} ms ({verdict} < {TARGET_MS:.0f} ms)")
    if not args.no_write:
        update_section("GUI latency (bench/gui_latency.py)", body)
        print("wrote the section 'GUI latency (bench/gui_latency.py)' of docs/benchmarks.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
