"""``nlos-lab reconstruct SCAN --out recon.h5 [--preset] [--voxel-size M] [--downsample N] [--box …]``.

``nlos_lab/app/cli.py`` adds the sub-command with :func:`register` and calls :func:`run`. The command
turns its text into numbers, describes the work as a :class:`~nlos_lab.reconstruct.job.ReconJob` and runs it
with :func:`~nlos_lab.reconstruct.job.run_job`, which checks every value and writes the reconstruction file,
the surface points as ASCII PLY next to it (``recon.h5`` → ``recon.ply``) and, with ``--figure``, the figure
of ``nlos-lab plot`` (``recon.png``). Progress goes to stderr, the summary to stdout; bad input exits with
status 2 and one line on stderr, a failed reconstruction with status 1.
"""

from __future__ import annotations

import argparse
import sys
import time

from nlos_lab.errors import InvalidParameterError, NlosLabError
from nlos_lab.reconstruct.methods.base import parse_number

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan", metavar="SCAN",
                        help="the capture to reconstruct: a scan file (nlos-lab-scan HDF5), a y-tal HDF5 capture, or "
                             "a MATLAB capture of the Stanford LCT, f-k or phasor-field releases (docs/formats.md)")
    parser.add_argument("--out", required=True, metavar="RECON",
                        help="reconstruction file to write (HDF5); the points also go to the same name .ply")
    parser.add_argument("--preset", default="balanced", metavar="NAME",
                        help="fast (5 mm voxels, input /4 pixels /2 time), balanced (3 mm, /2 pixels) or "
                             "fine (1.7 mm, full input, the paper's grid); default balanced")
    parser.add_argument("--voxel-size", metavar="M", default=None,
                        help="fine-pass voxel size in metres (overrides the preset), e.g. 0.002")
    parser.add_argument("--downsample", metavar="N", default=None,
                        help="fine-pass input downsampling: sum groups of N pixels and N time bins "
                             "(integer >= 1; overrides the preset)")
    from nlos_lab.reconstruct import methods

    parser.add_argument("--method", default=methods.AUTO, metavar="NAME",
                        help="auto (default: the method the measured trade-off shows best for the capture's kind: "
                             + ", ".join(f"{m.name} for {kind} captures" for kind in (methods.STREAK, methods.CONFOCAL)
                                         for m in methods.ranked(kind)[:1])
                             + "), or one of: " + "; ".join(f"{m.name} ({m.summary})" for m in methods.all_methods()))
    seen = set()
    for method in methods.all_methods():
        for opt in method.options:
            if opt.flag in seen:
                continue
            seen.add(opt.flag)
            parser.add_argument(opt.flag, dest=_dest(opt), metavar=opt.metavar, default=None, help=opt.help)
    parser.add_argument("--box", nargs=6, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"), default=None,
                        help="reconstruct this world-frame box (metres; z is the distance from the wall, so "
                             "Z0 > 0: the hidden side) and skip the coarse pass that otherwise finds the object")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing reconstruction file (and its .ply and figure); without it an "
                             "existing output is refused before any work")
    parser.add_argument("--figure", action="store_true",
                        help="also draw the reconstruction's figure beside it (recon.h5 -> recon.png, 2000 px "
                             "wide): depth map and confidence projections in world-frame mm, as nlos-lab plot")
    from nlos_lab.io.capture import add_direct_cut_argument

    add_direct_cut_argument(parser)


def register(sub) -> None:
    p = sub.add_parser("reconstruct",
                       description="Reconstruct the hidden scene of a capture (a scan file, a y-tal capture or a "
                                   "MATLAB capture of the field's public releases) with the method --method names, "
                                   "by default the best one for the capture's kind, and write an "
                                   "nlos-lab-reconstruction v1 file and a PLY point cloud beside it.")
    add_arguments(p)
    p.set_defaults(func=run)


def parse_args(argv) -> argparse.Namespace:
    """Parse a ``reconstruct`` command line on its own (tests, scripts)."""
    parser = argparse.ArgumentParser(prog="nlos-lab reconstruct")
    add_arguments(parser)
    return parser.parse_args(argv)


def _dest(opt) -> str:
    return "method_option_" + opt.key


def job_from_args(args):
    """The :class:`ReconJob` of parsed ``args``: the text turned into numbers; the parameters and the job
    refuse what is not allowed (InvalidParameterError)."""
    from nlos_lab.reconstruct import methods
    from nlos_lab.reconstruct.job import ReconJob
    from nlos_lab.reconstruct.params import from_settings

    options = {}
    for method in methods.all_methods():
        for opt in method.options:
            text = getattr(args, _dest(opt), None)
            if text is not None:
                options[opt.key] = opt.parse(str(text))      # the method's own reading of its option
    params = from_settings(
        args.preset, method=args.method,
        voxel_size_m=None if args.voxel_size is None else parse_number(args.voxel_size, "--voxel-size"),
        downsample=None if args.downsample is None else parse_number(args.downsample, "--downsample"),
        options=options)
    box = None
    if args.box is not None:
        box = tuple(parse_number(v, f"--box {name}") for v, name in zip(args.box, ("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
                                                                        strict=True))
    return ReconJob(capture=args.scan, out=args.out, params=params, box=box, figure=bool(args.figure),
                    overwrite=bool(args.overwrite), direct_cut=getattr(args, "direct_cut", "auto"))


def _fail(message: str, code: int) -> int:
    print(f"nlos-lab reconstruct: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def run(args) -> int:
    """The command on parsed ``args``."""
    from nlos_lab.reconstruct.job import READING, WRITING, run_job

    clock = [time.perf_counter()]

    def progress(step) -> None:
        # the passes' lines, timed from the capture read; reading and writing print nothing, so that input
        # refused once the capture is read is still one line on stderr
        if step.stage == READING:
            clock[0] = time.perf_counter()
        elif step.stage != WRITING:
            print(f"[{time.perf_counter() - clock[0]:6.1f} s] {step.message}", file=sys.stderr, flush=True)

    try:
        job = job_from_args(args)
        result = run_job(job, progress=progress)
    except InvalidParameterError as err:
        return _fail(str(err), EXIT_BAD_INPUT)
    except NlosLabError as err:
        return _fail(str(err), EXIT_FAILED)
    _summary(args.scan, job, result)
    return 0


def _summary(name: str, job, result) -> None:
    from nlos_lab.reconstruct import methods
    from nlos_lab.reconstruct.job import SATURATION

    recon, params = result.recon, job.params
    t = recon.timings
    depth = recon.depth_map
    n_cols = int((depth == depth).sum())
    rate = t["updates"] / t["backprojection_s"] / 1e9 if t["backprojection_s"] > 0 else float("nan")
    ran = methods.get(recon.parameters["method"])
    chosen = " (auto)" if recon.parameters.get("method_requested") == methods.AUTO else ""
    grid_text = ("the capture's own lattice" if recon.parameters.get("own_grid") else "grid")
    print(f"reconstructed {name} with preset {params.preset}, method {ran.name}{chosen} ({ran.title}): "
          f"{grid_text} {recon.grid.shape} of {' × '.join(f'{v * 1e3:.2f}' for v in recon.grid.voxel_size)} mm")
    if not ran.counts_updates:      # a Fourier-domain method: no voxel x measurement updates to count
        print(f"  {ran.title} {t['backprojection_s']:.2f} s (fine pass), total {t['total_s']:.2f} s")
    else:
        print(f"  backprojection {t['backprojection_s']:.2f} s ({t['updates'] / 1e9:.2f} G updates, {rate:.2f} G/s, "
              f"{recon.parameters.get('kernel', '?')} kernel), total {t['total_s']:.2f} s")
    if n_cols:
        print(f"  surface: {len(recon.points)} points, {n_cols} columns, depth "
              f"{float(depth[depth == depth].min()) * 100:.1f}–{float(depth[depth == depth].max()) * 100:.1f} cm "
              f"from the wall")
    else:
        print("  surface: no point above the confidence threshold")
    for warning in result.warnings:
        if warning.kind == SATURATION:          # part of the summary: how far to trust the surface
            print(f"  warning: {warning.message}")
        else:
            print(f"warning: {warning.message}", file=sys.stderr, flush=True)
    print(f"  wrote {job.out} and {result.ply}")
    if result.figure is not None:
        print(f"  wrote {result.figure}")
