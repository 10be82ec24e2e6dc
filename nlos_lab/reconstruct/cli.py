"""``nlos-lab reconstruct SCAN --out recon.h5 [--preset] [--voxel-size M] [--downsample N] [--box …]``.

The lead's ``nlos_lab/cli.py`` adds the sub-command with :func:`add_arguments` and calls :func:`run`.
Besides the reconstruction file, the surface points are written as ASCII PLY next to it
(``recon.h5`` → ``recon.ply``). Progress goes to stderr, the summary to stdout; bad input exits with
status 2 and one line on stderr, a failed reconstruction with status 1.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from nlos_lab.errors import InvalidParameterError, NlosLabError

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan", metavar="SCAN",
                        help="scan file (nlos-lab-scan HDF5) or y-tal HDF5 capture to reconstruct")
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
    parser.add_argument("--box", nargs=6, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"), default=None,
                        help="reconstruct this world-frame box (metres; z is the distance from the wall) and "
                             "skip the coarse pass that otherwise finds the object")


def parse_args(argv) -> argparse.Namespace:
    """Parse a ``reconstruct`` command line on its own (tests, scripts)."""
    parser = argparse.ArgumentParser(prog="nlos-lab reconstruct")
    add_arguments(parser)
    return parser.parse_args(argv)


def _number(text, what: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise InvalidParameterError(f"{what} must be finite, got {text!r}")
    return value


def _params(args):
    from nlos_lab.reconstruct.params import preset

    params = preset(args.preset)
    if args.voxel_size is not None:
        size = _number(args.voxel_size, "--voxel-size")
        if size <= 0:
            raise InvalidParameterError(f"--voxel-size must be a positive length in metres, got {args.voxel_size}")
        params = params.with_(voxel_size_m=size)
    if args.downsample is not None:
        text = str(args.downsample)
        if not text.isdigit() or int(text) < 1:
            raise InvalidParameterError(f"--downsample must be an integer >= 1, got {args.downsample!r}")
        params = params.with_(pixel_factor=int(text), time_factor=int(text))
    box = None
    if args.box is not None:
        box = [_number(v, f"--box {name}") for v, name in zip(args.box, ("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
                                                              strict=True)]
        for k, axis in enumerate("XYZ"):
            if box[2 * k + 1] <= box[2 * k]:
                raise InvalidParameterError(
                    f"--box is empty along {axis}: {axis}1 = {box[2 * k + 1]} m is not above {axis}0 = {box[2 * k]} m")
    return params, box


def _fail(message: str, code: int) -> int:
    print(f"nlos-lab reconstruct: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def run(args) -> int:
    from nlos_lab.reconstruct.kernel import selected_kernel
    from nlos_lab.reconstruct.pipeline import reconstruct
    from nlos_lab.reconstruct.ply import write_ply
    from nlos_lab.reconstruct.recfile import write_reconstruction

    try:
        params, box = _params(args)
        selected_kernel()          # a bad NLOS_KERNEL is refused before any work
    except InvalidParameterError as err:
        return _fail(str(err), EXIT_BAD_INPUT)
    try:
        from nlos_lab.ytal import load_capture
        scan = load_capture(args.scan)
    except (NlosLabError, OSError) as err:
        return _fail(f"cannot read the scan {args.scan!r}: {err}", EXIT_BAD_INPUT)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    try:
        recon = reconstruct(scan, params, box=box, progress=progress, source_scan=os.path.abspath(args.scan))
    except InvalidParameterError as err:
        return _fail(str(err), EXIT_BAD_INPUT)
    except NlosLabError as err:
        return _fail(str(err), EXIT_FAILED)
    ply_path = os.path.splitext(args.out)[0] + ".ply"
    try:
        write_reconstruction(args.out, recon)
        write_ply(ply_path, recon.surface.points, recon.surface.confidence)
    except NlosLabError as err:
        return _fail(str(err), EXIT_FAILED)
    t = recon.timings
    depth = recon.depth_map
    n_cols = int((depth == depth).sum())
    rate = t["updates"] / t["backprojection_s"] / 1e9 if t["backprojection_s"] > 0 else float("nan")
    print(f"reconstructed {args.scan} with preset {params.preset}: grid {recon.grid.shape} of "
          f"{params.voxel_size_m * 1e3:.2f} mm voxels")
    print(f"  backprojection {t['backprojection_s']:.2f} s ({t['updates'] / 1e9:.2f} G updates, {rate:.2f} G/s, "
          f"{recon.parameters.get('kernel', '?')} kernel), total {t['total_s']:.2f} s")
    if n_cols:
        print(f"  surface: {len(recon.points)} points, {n_cols} columns, depth "
              f"{float(depth[depth == depth].min()) * 100:.1f}–{float(depth[depth == depth].max()) * 100:.1f} cm "
              f"from the wall")
    else:
        print("  surface: no point above the confidence threshold")
    print(f"  wrote {args.out} and {ply_path}")
    return 0
