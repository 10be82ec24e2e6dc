"""``nlos-lab gui [--sim]``: the bench window, wired to the benches this composition root opens.

The window (:mod:`nlos_lab.ui`) never imports ``nlos_lab.app``: it is handed a
:class:`nlos_lab.ui.session.BenchOpeners` made here from :func:`nlos_lab.app.bench.open_bench` and
:func:`nlos_lab.app.scripting.open_sim_bench_to_resume`. :func:`make_window` and :func:`main` build the window
wired that way (the tests and the screenshot script use them too). Qt is imported only when a window is made,
so registering the command keeps ``nlos-lab --help`` fast.

``python -m nlos_lab.app.cli_gui [--sim]`` starts the window without the nlos-lab command line.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from nlos_lab.cli_checks import add_scene_argument, add_seed_argument
from nlos_lab.errors import NlosLabError
from nlos_lab.geometry import DEFAULT_SCENE


def bench_openers():
    """How the window opens benches: the simulated rig, real devices, or a confocal bench (the simulated or real
    GD-2 and a time-resolved detector; all by :func:`nlos_lab.app.bench.open_bench` from a bench spec),
    the simulated rig a partial file was started on, and the note on a camera reached through the bridge of
    ``nlos-lab sim-devices``."""
    from nlos_lab.app.bench import open_bench
    from nlos_lab.app.scripting import open_sim_bench_to_resume
    from nlos_lab.ui.session import BenchOpeners

    return BenchOpeners(open_bench=open_bench, open_sim_bench_to_resume=open_sim_bench_to_resume,
                        camera_route=_camera_route)


def _camera_route() -> str:
    from nlos_lab.sim_devices.usb_bridge import ENV_VAR

    address = os.environ.get(ENV_VAR)
    return f"camera reached through {ENV_VAR}={address}" if address else ""


def make_window(**options):
    """The bench window wired to this root's benches (a QApplication must exist); ``options`` as
    :func:`nlos_lab.ui.app.make_window` takes them (sim, scene, seed, protocol, output_dir, refresh_ms, settings)."""
    from nlos_lab.ui.app import make_window as make_ui_window

    return make_ui_window(bench_openers(), **options)


def main(argv: list[str] | None = None, **options) -> int:
    """Run the wired bench window until it closes (:func:`nlos_lab.ui.app.main`)."""
    from nlos_lab.ui.app import main as run_window

    return run_window(bench_openers(), argv, **options)


def add_arguments(parser) -> None:
    parser.add_argument("--sim", action="store_true",
                        help="connect to the simulated rig at start (simulated GD-2 on a pseudo-terminal, simulated "
                             "SC-1 on a pyusb backend, both driven by the real drivers)")
    add_scene_argument(parser, default=None,
                       default_help="default: the protocol's [simulation] scene, as for `nlos-lab scan --sim`, else "
                                    f"{DEFAULT_SCENE}")
    add_seed_argument(parser)
    parser.add_argument("--protocol", help="protocol file or shipped name (e.g. preview) to load at start")
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="folder where new scan files are proposed (default: the current folder)")


def run(args) -> int:
    from nlos_lab.scenes import SCENES

    if args.scene is not None and args.scene not in SCENES:
        raise NlosLabError(f"--scene {args.scene!r} is not a scene of the simulated rig; choose one of "
                           f"{', '.join(SCENES)}")
    out_dir = args.out_dir
    if out_dir is not None and not out_dir.is_dir():
        raise NlosLabError(f"--out-dir {out_dir} is not a folder")
    if (sys.platform.startswith("linux") and not os.environ.get("QT_QPA_PLATFORM")
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")):
        raise NlosLabError("no display to open the window on (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                           "run it in a desktop session, or set QT_QPA_PLATFORM=offscreen to run without one")
    try:
        import nlos_lab.ui.app  # noqa: F401 - PySide6 and pyqtgraph load here
    except ImportError as err:
        raise NlosLabError(f"the bench window needs PySide6 and pyqtgraph ({err}); install nlos-lab's "
                           "dependencies: pip install -e .") from err
    return main(sim=args.sim, scene=args.scene, seed=args.seed, protocol=args.protocol, output_dir=out_dir)


def register(sub) -> None:
    p = sub.add_parser("gui", description="Open the bench window (PySide6 + pyqtgraph); with --sim it connects to the "
                                   "simulated rig at start. See docs/gui.md.")
    add_arguments(p)
    p.set_defaults(func=run)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m nlos_lab.app.cli_gui", description="nlos-lab bench window")
    add_arguments(parser)
    try:
        sys.exit(run(parser.parse_args()))
    except NlosLabError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
