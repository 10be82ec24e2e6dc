"""``nlos-lab reconstruct SCAN --out recon.h5 [--preset] [--voxel-size M] [--downsample N] [--box …]``.

The lead's ``nlos_lab/cli.py`` adds the sub-command with :func:`add_arguments` and calls :func:`run`.
Besides the reconstruction file, the surface points are written as ASCII PLY next to it
(``recon.h5`` → ``recon.ply``), and with ``--figure`` the figure of ``nlos-lab plot`` (``recon.png``,
``nlos_lab.reconstruct.figures``). Progress goes to stderr, the summary to stdout; bad input exits with
status 2 and one line on stderr, a failed reconstruction with status 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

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


def parse_args(argv) -> argparse.Namespace:
    """Parse a ``reconstruct`` command line on its own (tests, scripts)."""
    parser = argparse.ArgumentParser(prog="nlos-lab reconstruct")
    add_arguments(parser)
    return parser.parse_args(argv)


def _params(args):
    from nlos_lab.reconstruct.params import preset

    params = preset(args.preset)
    if args.voxel_size is not None:
        size = parse_number(args.voxel_size, "--voxel-size")
        if size <= 0:
            raise InvalidParameterError(f"--voxel-size must be a positive length in metres, got {args.voxel_size}")
        params = params.with_(voxel_size_m=size)
    if args.downsample is not None:
        text = str(args.downsample)
        if not text.isdigit() or int(text) < 1:
            raise InvalidParameterError(f"--downsample must be an integer >= 1, got {args.downsample!r}")
        params = params.with_(pixel_factor=int(text), time_factor=int(text))
    method = getattr(args, "method", None)
    if method is not None:
        from nlos_lab.reconstruct import methods
        if method not in methods.choices():
            raise InvalidParameterError(f"--method must be one of {', '.join(methods.choices())}, got {method!r}")
        params = params.with_(method=method)
    params = _method_options(args, params)
    box = None
    if args.box is not None:
        box = [parse_number(v, f"--box {name}") for v, name in zip(args.box, ("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
                                                              strict=True)]
        for k, axis in enumerate("XYZ"):
            if box[2 * k + 1] <= box[2 * k]:
                raise InvalidParameterError(
                    f"--box is empty along {axis}: {axis}1 = {box[2 * k + 1]} m is not above {axis}0 = {box[2 * k]} m")
        if box[4] <= 0:
            raise InvalidParameterError(
                f"--box Z0 = {box[4]} m is at or behind the relay wall (z = 0); the hidden scene is at z > 0, so the "
                "box must start in front of the wall (Z0 > 0 m)")
    return params, box


def _dest(opt) -> str:
    return "method_option_" + opt.key


def _method_options(args, params):
    """The registered methods' own options given on the command line, each parsed and checked by its method."""
    from nlos_lab.reconstruct import methods

    fields = type(params).__dataclass_fields__
    for method in methods.all_methods():
        for opt in method.options:
            text = getattr(args, _dest(opt), None)
            if text is None:
                continue
            value = opt.parse(str(text))
            params = params.with_(**{opt.key: value}) if opt.key in fields else params.with_option(opt.key, value)
    return params


def params_from_args(args):
    """``(ReconParams, box or None)`` exactly as :func:`run` derives them from parsed ``args``; raises
    InvalidParameterError on a bad value. ``nlos-lab sweep`` checks and describes its tasks with it."""
    return _params(args)


def _fail(message: str, code: int) -> int:
    print(f"nlos-lab reconstruct: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def run(args, *, scan=None) -> int:
    """The command on parsed ``args``; ``scan``: the capture ``args.scan`` names, when the caller has read it
    already (a sweep task reads it for its memory check), so it is not read twice."""
    from nlos_lab.reconstruct.kernels.selection import selected_kernel
    from nlos_lab.reconstruct.pipeline import reconstruct
    from nlos_lab.reconstruct.ply import write_ply
    from nlos_lab.reconstruct.recfile import write_reconstruction

    try:
        params, box = _params(args)
        selected_kernel()          # a bad NLOS_KERNEL is refused before any work
    except InvalidParameterError as err:
        return _fail(str(err), EXIT_BAD_INPUT)
    figure_path = _figure_path(args)
    # the figure follows the reconstruction file: replaced where the command replaces it, else refused up front
    replace_figure = getattr(args, "overwrite", True)
    if figure_path is not None and figure_path.resolve() == Path(args.out).resolve():
        return _fail(f"--figure would draw over the reconstruction file {args.out}; give --out an extension "
                     f"other than .png (e.g. .h5)", EXIT_BAD_INPUT)
    if figure_path is not None and figure_path.exists() and not replace_figure:
        return _fail(f"{figure_path} already exists; refusing to overwrite the figure (remove it or add "
                     f"--overwrite)", EXIT_BAD_INPUT)
    problem = _output_problem(args)
    if problem:
        return _fail(problem, EXIT_BAD_INPUT)
    if scan is None:
        try:
            from nlos_lab.io.capture import load_capture
            scan = load_capture(args.scan, direct_cut=getattr(args, "direct_cut", "auto"))
        except (NlosLabError, OSError) as err:
            return _fail(f"cannot read the scan {args.scan!r}: {err}", EXIT_BAD_INPUT)
    problem = _downsample_problem(args, scan)
    if problem:
        return _fail(problem, EXIT_BAD_INPUT)
    n_acquired, n_total = _acquired_of(scan)
    if 0 < n_acquired < n_total:
        print(f"warning: {args.scan} is a partial scan: {n_acquired}/{n_total} positions acquired; the reconstruction "
              "uses those only (finish the scan with nlos-lab scan --resume)", file=sys.stderr, flush=True)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    try:
        recon = reconstruct(scan, params, box=box, progress=progress, source_scan=os.path.abspath(args.scan))
    except InvalidParameterError as err:
        return _fail(str(err), EXIT_BAD_INPUT)
    except NlosLabError as err:
        return _fail(str(err), EXIT_FAILED)
    recon.parameters["positions_total"] = n_total
    recon.parameters["partial_scan"] = bool(n_acquired < n_total)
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
    from nlos_lab.reconstruct import methods

    ran = methods.get(recon.parameters["method"])
    chosen = " (auto)" if recon.parameters.get("method_requested") == methods.AUTO else ""
    grid_text = ("the capture's own lattice" if recon.parameters.get("own_grid") else "grid")
    print(f"reconstructed {args.scan} with preset {params.preset}, method {ran.name}{chosen} ({ran.title}): "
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
    from nlos_lab.saturation import saturation_warning
    warning = saturation_warning(recon.parameters.get("saturation"))
    if warning:
        print(warning)
    from nlos_lab.reconstruct.surfaces import resolution_warning
    unresolved = resolution_warning(scan.setup, recon.grid)
    if unresolved:
        print(f"warning: {unresolved}", file=sys.stderr, flush=True)
    print(f"  wrote {args.out} and {ply_path}")
    if figure_path is not None:
        from nlos_lab.reconstruct.figures import write_figure
        try:
            write_figure(recon, figure_path, overwrite=True, recon_name=os.path.basename(args.out))
        except NlosLabError as err:
            return _fail(f"the reconstruction is written, but its figure is not: {err}", EXIT_FAILED)
        print(f"  wrote {figure_path}")
    return 0


MIN_PIXEL_GROUPS = 8
MIN_TIME_BINS = 32
"""``--downsample N`` must leave at least this many pixel groups (streak layout) and time bins: fewer cannot
place a surface (a 512-bin, 2 ps sweep summed by 16 still has 32 ps bins, about 1 cm of path)."""


def _output_problem(args) -> str | None:
    """Why the outputs cannot be written, checked before any work: a missing folder, or a file already there
    without ``--overwrite``."""
    out = Path(args.out)
    folder = out.parent
    if not folder.is_dir():
        return f"the folder of --out ({folder}) does not exist; create it first"
    if not os.access(folder, os.W_OK):
        return f"cannot write into the folder of --out ({folder}): permission denied"
    if not getattr(args, "overwrite", False):
        for path in (out, Path(os.path.splitext(args.out)[0] + ".ply")):
            if path.exists():
                return (f"{path} already exists; refusing to overwrite it (remove it, pick another --out or add "
                        "--overwrite)")
    return None


def _downsample_problem(args, scan) -> str | None:
    """A ``--downsample`` factor that leaves too few pixel groups or time bins of this scan to reconstruct."""
    if args.downsample is None:
        return None
    factor = int(str(args.downsample))
    n_pixels, n_bins = int(scan.setup.n_pixels), int(scan.setup.n_bins)
    paired = getattr(scan, "is_paired", False) or n_pixels == 1
    limits = [n_bins // MIN_TIME_BINS] + ([] if paired else [n_pixels // MIN_PIXEL_GROUPS])
    allowed = max(1, min(limits))
    if factor <= allowed:
        return None
    what = f"{n_bins // factor} time bins of {n_bins}" + ("" if paired else f" and {n_pixels // factor} pixel groups "
                                                                          f"of {n_pixels}")
    need = f"at least {MIN_TIME_BINS} time bins" + ("" if paired else f" and {MIN_PIXEL_GROUPS} pixel groups")
    return f"--downsample {factor} leaves {what}; a reconstruction needs {need}: at most {allowed} for this scan"


def _acquired_of(scan) -> tuple[int, int]:
    import numpy as np

    acquired = np.asarray(scan.acquired, dtype=bool).reshape(-1)
    return int(acquired.sum()), int(acquired.size)


def _figure_path(args):
    """Where ``--figure`` draws: beside the reconstruction file, with .png; None without ``--figure``."""
    if not getattr(args, "figure", False):
        return None
    from nlos_lab.reconstruct.figures import figure_path_for
    return figure_path_for(args.out)
