"""``nlos-lab gui [--sim]``: the command-line entry of the bench window (wired into nlos_lab/app/cli.py)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from nlos_lab.scenes import SCENES as _SCENE_FACTORIES

SCENES = tuple(_SCENE_FACTORIES)


def add_arguments(parser) -> None:
    parser.add_argument("--sim", action="store_true",
                        help="connect to the simulated rig at start (simulated GD-2 on a pseudo-terminal, simulated "
                             "SC-1 on a pyusb backend, both driven by the real drivers)")
    parser.add_argument("--scene", default=None, choices=SCENES,
                        help="hidden scene of the simulated rig (default: the protocol's [simulation] scene, as "
                             "for `nlos-lab scan --sim`, else patch)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated rig's noise (default 0)")
    parser.add_argument("--protocol", help="protocol file or shipped name (e.g. preview) to load at start")
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="folder where new scan files are proposed (default: the current folder)")


def run(args) -> int:
    from nlos_lab.errors import NlosLabError

    out_dir = args.out_dir
    if out_dir is not None and not out_dir.is_dir():
        raise NlosLabError(f"--out-dir {out_dir} is not a folder")
    if (sys.platform.startswith("linux") and not os.environ.get("QT_QPA_PLATFORM")
            and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")):
        raise NlosLabError("no display to open the window on (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                           "run it in a desktop session, or set QT_QPA_PLATFORM=offscreen to run without one")
    try:
        from nlos_lab.ui.app import main
    except ImportError as err:
        raise NlosLabError(f"the bench window needs PySide6 and pyqtgraph ({err}); install nlos-lab's "
                           "dependencies: pip install -e .") from err
    return main(sim=args.sim, scene=args.scene, seed=args.seed, protocol=args.protocol, output_dir=out_dir)
