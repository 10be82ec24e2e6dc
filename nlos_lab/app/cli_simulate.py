"""``nlos-lab simulate --scene NAME --out scan.h5 [--positions N] [--seed S]``: a simulated scan, rendered whole.

The scene is rendered on the paper's bench (:func:`nlos_lab.simulate.simulate_scan`) and recorded with shot noise,
dark counts, jitter and power drift; the calibration spot is measured in every frame and the result written as an
nlos-lab-scan v1 file. A simulation whose images would not fit in the available memory is refused up front.
"""

from __future__ import annotations

import sys
from pathlib import Path

from nlos_lab.cli_checks import add_scene_argument, add_seed_argument
from nlos_lab.errors import NlosLabError
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS, DEFAULT_POSITIONS

SIMULATE_OVERHEAD_BYTES = 300 << 20
"""Beyond the images: the scene, one render batch of float64 expected images, numba and numpy themselves."""


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        description=f"Render a hidden scene on the paper's bench (25 cm x 40 cm wall, {DEFAULT_PIXELS}-pixel camera "
                    f"line, {DEFAULT_BINS} bins of 2 ps, 15 ps FWHM response), record it with shot noise, dark "
                    "counts, jitter and power drift, measure the calibration spot, and write an nlos-lab-scan v1 "
                    "file.")
    add_scene_argument(p, default=None, default_help="required unless --list")
    p.add_argument("--out", type=Path, help="scan file to write (HDF5); refuses to overwrite")
    p.add_argument("--positions", type=int, default=DEFAULT_POSITIONS,
                   help=f"number of laser positions on the wall (default {DEFAULT_POSITIONS}, as in the paper); "
                        "refused up front when their images would not fit in the available memory")
    add_seed_argument(p)
    p.add_argument("--jitter-rms", type=float, default=2.0, metavar="PS",
                   help="rms timing jitter per acquisition, in picoseconds (default 2)")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")
    p.set_defaults(func=run)


def run(args) -> int:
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
    check_simulation_fits(args.positions)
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


def check_simulation_fits(n_positions: int) -> None:
    """Refuse, before rendering anything, a simulation whose 16-bit images alone exceed the available memory."""
    from nlos_lab.io import system_memory
    from nlos_lab.reconstruct.memory import gb

    per_position = 2 * DEFAULT_PIXELS * DEFAULT_BINS
    need = n_positions * per_position + SIMULATE_OVERHEAD_BYTES
    have = system_memory.available_bytes()
    if have is not None and need > have:
        fit = max(0, (have - SIMULATE_OVERHEAD_BYTES) // per_position)
        raise NlosLabError(f"--positions {n_positions} needs about {gb(need)} of memory ({n_positions} images of "
                           f"{DEFAULT_PIXELS} pixels x {DEFAULT_BINS} bins of 16-bit counts), more than the "
                           f"{gb(have)} available; at most {fit} positions fit here")
