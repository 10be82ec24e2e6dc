"""Render the bench window during and after a simulated scan into PNG screenshots.

    Xvfb :99 -screen 0 1920x1200x24 &
    DISPLAY=:99 .venv/bin/python -m nlos_lab.app.gui_screenshots [--out docs/screenshots] [--protocol letters-depth]

:func:`main` takes the window factory (``make_window``) from the composition root, which wires the window to
the benches it opens (:func:`nlos_lab.app.cli_gui.make_window`), as ``nlos-lab gui`` does.

Runs the protocol on the simulated rig (its [simulation] scene), injects one laser pointing shift so that
the calibration history shows a rejected frame and its retake, grabs the window when about half the
positions are in (``gui-mid-scan.png``), then runs the final reconstruction from the window and grabs it
with its result (``gui-after-scan.png``) and with the 3D surface view raised (``gui-3d.png``). Under a real
X server (Xvfb with Mesa) the 3D view is OpenGL; without a display the script runs offscreen and the 3D
view is its 2D fallback.

With ``--sizes 1366x768,1920x1080`` it writes instead the window after the scan and the final reconstruction at
each of those sizes (``gui-1366x768.png``, ``gui-1920x1080.png``), to check the layout on common screens.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from nlos_lab.cli_checks import add_seed_argument
from nlos_lab.geometry import DEFAULT_SCENE


def _spin(app, cond, timeout_s: float) -> bool:
    from PySide6 import QtCore

    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 20)
        time.sleep(0.005)
    return True


def main(make_window, argv=None) -> int:
    """Write the screenshots; ``make_window(output_dir=, refresh_ms=)`` builds the wired window."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    ap = argparse.ArgumentParser(prog="python -m nlos_lab.app.gui_screenshots", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshots"), help="folder for the PNG files")
    ap.add_argument("--protocol", default="letters-depth",
                    help="protocol to scan (default letters-depth: the letters I, T, I, 60 positions)")
    ap.add_argument("--preset", default="balanced", help="preset of the final reconstruction (default balanced)")
    add_seed_argument(ap)
    ap.add_argument("--settle-ms", type=float, default=40.0,
                    help="settle time per position in ms, so that the mid-scan grab finds the scan running")
    ap.add_argument("--sizes", default="",
                    help="comma-separated WIDTHxHEIGHT window sizes: write gui-WIDTHxHEIGHT.png after the scan "
                         "for each, instead of the three usual screenshots")
    args = ap.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in item.lower().split("x")) for item in args.sizes.split(",") if item.strip()]
        if any(len(size) != 2 or min(size) <= 0 for size in sizes):
            raise ValueError
    except ValueError:
        ap.error(f"--sizes takes WIDTHxHEIGHT,…, got {args.sizes!r}")
    from PySide6 import QtWidgets

    from nlos_lab.acquisition.protocols import load_protocol

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    args.out.mkdir(parents=True, exist_ok=True)
    protocol = load_protocol(args.protocol)
    scene = protocol.scene or DEFAULT_SCENE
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
        _spin(app, lambda: win.scan.done >= half and win.recon.renders > 1, 600)
        _spin(app, lambda: False, 0.3)
        mid = args.out / "gui-mid-scan.png"
        if not sizes:
            win.grab().save(str(mid))
        _spin(app, lambda: win.last_outcome is not None and not win.session.scan_running, 600)
        _spin(app, lambda: False, 0.5)
        state = win.last_outcome.state if win.last_outcome is not None else "unknown"
        # the final reconstruction, from the window's own panel
        win.post_panel.preset.setCurrentText(args.preset)
        win.post_panel.run_btn.click()
        _spin(app, lambda: not win.postscan.running, 600)
        if win.final_result is None:
            print("the final reconstruction did not finish: " + win.banner.plain_text(), file=sys.stderr)
            return 1
        _spin(app, lambda: win.recon.renders > 0 and win.final_result is not None
              and win.final_result.out_path.name in win.recon.summary.text(), 60)
        _spin(app, lambda: False, 0.5)
        if sizes:
            written = []
            for width, height in sizes:
                win.resize(width, height)
                _spin(app, lambda w=width, h=height: (win.width(), win.height()) == (w, h), 10)
                win.size_docks()                 # the default split of a window opened at that size
                _spin(app, lambda: False, 1.0)
                path = args.out / f"gui-{width}x{height}.png"
                win.grab().save(str(path))
                written.append(str(path))
            win.close()
            print(f"wrote {', '.join(written)} (scan {state}, platform {app.platformName()})")
            return 0
        after = args.out / "gui-after-scan.png"
        win.grab().save(str(after))
        win.docks["surface3d"].raise_()
        _spin(app, lambda: win.surface3d.renders > 0, 30)
        _spin(app, lambda: False, 1.0)
        view3d = args.out / "gui-3d.png"
        win.grab().save(str(view3d))
        mode = win.surface3d.mode
        win.close()
    print(f"wrote {mid}, {after} and {view3d} (scan {state}, 3D view: {mode}, platform {app.platformName()})")
    return 0
