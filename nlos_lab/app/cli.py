"""The ``nlos-lab`` command line (contract in ARCHITECTURE.md).

Every command prints progress on long work to stderr, exits non-zero with a one-line reason on bad
input, explains each option with its unit in ``--help``, and takes ``--verbose`` and ``--log FILE`` before
or after its name (:mod:`nlos_lab.app.logs`, docs/logging.md). Commands that need concrete devices or Qt
import them when they run, so ``nlos-lab --help`` and the file commands start quickly.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nlos_lab.cli_checks import seed_arg
from nlos_lab.errors import NlosLabError

PROG = "nlos-lab"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")


# --- simulate ----------------------------------------------------------------------------------------------

def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate", help="render a simulated streak-camera scan of a hidden scene to a scan file",
        description="Render a hidden scene on the paper's bench (25 cm x 40 cm wall, 672-pixel camera line, "
                    "512 bins of 2 ps, 15 ps FWHM response), record it with shot noise, dark counts, jitter "
                    "and power drift, measure the calibration spot, and write an nlos-lab-scan v1 file.")
    p.add_argument("--scene", help="scene name (see --list) or the path of an .obj/.ply mesh in metres, "
                                   "world frame (wall z = 0, hidden side z > 0)")
    p.add_argument("--out", type=Path, help="scan file to write (HDF5); refuses to overwrite")
    p.add_argument("--positions", type=int, default=60,
                   help="number of laser positions on the wall (default 60, as in the paper); refused up front "
                        "when their images would not fit in the available memory")
    p.add_argument("--seed", type=seed_arg, default=0,
                   help="random seed for noise, jitter and power drift, an integer 0 ... 2**63-1 (default 0)")
    p.add_argument("--jitter-rms", type=float, default=2.0, metavar="PS",
                   help="rms timing jitter per acquisition, in picoseconds (default 2)")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args) -> int:
    from nlos_lab.io.scanfile import write_scan
    from nlos_lab.noise import NoiseModel
    from nlos_lab.progress import ProgressBar
    from nlos_lab.scenes import describe_scenes, make_scene
    from nlos_lab.simulate import simulate_scan

    if args.list:
        for name, doc in describe_scenes():
            print(f"{name:12s} {doc}")
        return 0
    if not args.scene or not args.out:
        raise NlosLabError("simulate needs --scene NAME and --out FILE (or --list)")
    if args.positions < 1:
        raise NlosLabError(f"--positions must be at least 1, got {args.positions}")
    _check_simulation_fits(args.positions)
    if args.out.exists():
        raise NlosLabError(f"{args.out} already exists; refusing to overwrite a scan (remove it or pick --out)")
    if not args.out.parent.exists():
        raise NlosLabError(f"the folder of --out ({args.out.parent}) does not exist")
    if not (args.jitter_rms >= 0):
        raise NlosLabError(f"--jitter-rms must be >= 0 ps, got {args.jitter_rms}")
    scene = make_scene(args.scene)
    print(f"scene {scene.name}: {scene.n_samples} surface samples, {scene.total_area_m2 * 1e4:.1f} cm^2",
          file=sys.stderr)
    bar = ProgressBar("rendering", args.positions, unit="positions")
    scan = simulate_scan(scene, n_positions=args.positions, seed=args.seed,
                         noise=NoiseModel(jitter_rms_s=args.jitter_rms * 1e-12), progress=bar)
    path = write_scan(args.out, scan)
    s = scan.setup
    print(f"wrote {path} ({s.n_positions} positions x {s.n_pixels} pixels x {s.n_bins} bins, "
          f"max {int(scan.images.max())} counts, window {s.time_start_s * 1e9:.3f}-"
          f"{s.window.time_end_s * 1e9:.3f} ns)")
    return 0


SIMULATE_OVERHEAD_BYTES = 300 << 20
"""Beyond the images: the scene, one render batch of float64 expected images, numba and numpy themselves."""


def _check_simulation_fits(n_positions: int) -> None:
    """Refuse, before rendering anything, a simulation whose 16-bit images alone exceed the available memory."""
    from nlos_lab.geometry import default_setup
    from nlos_lab.reconstruct.memory import available_bytes, gb

    s = default_setup(n_positions=1)
    per_position = 2 * s.n_pixels * s.n_bins
    need = n_positions * per_position + SIMULATE_OVERHEAD_BYTES
    have = available_bytes()
    if have is not None and need > have:
        fit = max(0, (have - SIMULATE_OVERHEAD_BYTES) // per_position)
        raise NlosLabError(f"--positions {n_positions} needs about {gb(need)} of memory ({n_positions} images of "
                           f"{s.n_pixels} pixels x {s.n_bins} bins of 16-bit counts), more than the {gb(have)} "
                           f"available; at most {fit} positions fit here")


# --- gui (Qt is loaded only when the command runs) -------------------------------------------------------

def _add_gui(sub) -> None:
    from nlos_lab.ui.cli import add_arguments

    p = sub.add_parser("gui", help="the bench window: devices, protocol, live streak image and reconstruction",
                       description="Open the bench window (PySide6 + pyqtgraph); with --sim it connects to the "
                                   "simulated rig at start. See docs/gui.md.")
    add_arguments(p)
    p.set_defaults(func=_run_gui)


def _run_gui(args) -> int:
    from nlos_lab.ui.cli import run

    return run(args)


# --- wiring ------------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Bench software for non-line-of-sight imaging (Velten et al. 2012).")
    from nlos_lab import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_simulate(sub)
    from nlos_lab.app import cli_bench, cli_convert, cli_demo, cli_devices, cli_scan
    from nlos_lab.reconstruct import cli as cli_reconstruct

    rec = sub.add_parser("reconstruct", help="reconstruct a capture: volume, filter, confidence, surfaces",
                         description="Reconstruct the hidden scene of a capture (a scan file, a y-tal capture or a "
                                     "MATLAB capture of the field's public releases) with the method --method "
                                     "names, by default the best one for the capture's kind, and write an "
                                     "nlos-lab-reconstruction v1 file and a PLY point cloud beside it.")
    cli_reconstruct.add_arguments(rec)
    rec.set_defaults(func=cli_reconstruct.run)
    cli_scan.register(sub)
    _add_gui(sub)
    cli_demo.register(sub)
    cli_devices.register(sub)
    cli_convert.register(sub)
    cli_bench.register(sub)
    from nlos_lab.app import cli_plot

    cli_plot.register(sub)
    from nlos_lab.app import cli_sweep

    cli_sweep.register(sub)
    from nlos_lab.app import logs

    logs.add_log_arguments(parser)     # on every command, before or after its name
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from nlos_lab.app import logs

    verbose, log_file = logs.options(args)
    try:
        with logs.configured(verbose, log_file):
            return int(args.func(args) or 0)
    except NlosLabError as err:
        print(f"{PROG} {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
