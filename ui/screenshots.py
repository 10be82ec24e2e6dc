"""Render the bench window offscreen during and after a simulated scan into PNG screenshots.

    QT_QPA_PLATFORM=offscreen .venv/bin/python -m ui.screenshots [--out docs/screenshots] [--protocol paper-60]

Runs the protocol on the simulated rig (its [simulation] scene), injects one laser pointing shift so that
the calibration history shows a rejected frame and its retake, grabs the window when about half the
positions are in (``gui-mid-scan.png``) and once the scan is complete (``gui-after-scan.png``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def _spin(app, cond, timeout_s: float) -> bool:
    from PySide6 import QtCore

    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 20)
        time.sleep(0.005)
    return True


def main(argv=None) -> int:
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    ap = argparse.ArgumentParser(prog="python -m ui.screenshots", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshots"), help="folder for the PNG files")
    ap.add_argument("--protocol", default="paper-60", help="protocol to scan (default paper-60)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated rig (default 0)")
    ap.add_argument("--settle-ms", type=float, default=40.0,
                    help="settle time per position in ms, so that the mid-scan grab finds the scan running")
    args = ap.parse_args(argv)
    from PySide6 import QtWidgets

    from nlos_lab.protocols import load_protocol
    from ui.app import make_window

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    args.out.mkdir(parents=True, exist_ok=True)
    protocol = load_protocol(args.protocol)
    scene = protocol.scene or "patch"
    with tempfile.TemporaryDirectory() as tmp:
        win = make_window(output_dir=Path(tmp), refresh_ms=100)
        win.show()
        win.devices.scene.setCurrentText(scene)
        win.devices.seed.setValue(args.seed)
        win.connect_sim(scene, args.seed, False)
        if not _spin(app, lambda: win.session.is_connected and not win.session.device_busy, 60):
            print("the simulated rig did not connect: " + win.banner.plain_text(), file=sys.stderr)
            return 1
        win.protocol_panel.path.setText(args.protocol)
        win.load_protocol(args.protocol)
        win.run_panel.settle.setValue(args.settle_ms)
        win.run_panel.out_path.setText(str(Path(tmp) / f"{protocol.name}.h5"))
        # a pointing shift a few positions in: one frame rejected, a re-calibration and a retake
        win.session.bench.rig.shift_pointing((0.003, 0.0, 0.0), n_frames=1, after_frames=3 + 5)
        if not win.start_scan():
            print("the scan did not start: " + win.banner.plain_text(), file=sys.stderr)
            return 1
        half = protocol.n_positions // 2
        _spin(app, lambda: win._done >= half and win.recon.renders > 1, 600)
        _spin(app, lambda: False, 0.3)
        mid = args.out / "gui-mid-scan.png"
        win.grab().save(str(mid))
        _spin(app, lambda: win.last_outcome is not None and not win.session.scan_running, 600)
        _spin(app, lambda: False, 0.5)
        after = args.out / "gui-after-scan.png"
        win.grab().save(str(after))
        state = win.last_outcome.state if win.last_outcome is not None else "unknown"
        win.close()
    print(f"wrote {mid} and {after} (scan {state})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
