"""``nlos-lab convert IN OUT``: y-tal HDF5 capture ↔ nlos-lab scan file, the direction set by IN's format.

An nlos-lab scan file in gives a y-tal capture out; a y-tal capture in gives an nlos-lab scan file out
(the mapping, field by field, is in docs/formats.md). Bad input exits with status 2 and one line on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path

from nlos_lab.errors import NlosLabError

EXIT_BAD_INPUT = 2


def register(sub) -> None:
    p = sub.add_parser(
        "convert", help="convert a y-tal HDF5 capture to an nlos-lab scan file, or a scan file to y-tal",
        description="Convert between the y-tal / Z-NLOS HDF5 capture layout (H, H_format, laser_grid_xyz, "
                    "sensor_grid_xyz, delta_t and t_start in metres of optical path, ...) and the nlos-lab scan "
                    "file. The direction follows IN: a scan file becomes a y-tal capture, a y-tal capture a scan "
                    "file (streak product layout, or the paired layout for confocal and other scanned captures). "
                    "Times are converted between metres of path and seconds (t = path / c).")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p) -> None:
    p.add_argument("input", metavar="IN", type=Path, help="an nlos-lab scan file or a y-tal capture (HDF5)")
    p.add_argument("output", metavar="OUT", type=Path,
                   help="the file to write, in the other format (refuses to overwrite without --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


def _fail(message: str) -> int:
    print(f"nlos-lab convert: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_BAD_INPUT


def run(args) -> int:
    from nlos_lab.scanfile import read_scan, write_scan
    from nlos_lab.ytal import capture_format, read_ytal, write_ytal

    src, dst = Path(args.input), Path(args.output)
    try:
        if dst.exists() and src.exists() and dst.resolve() == src.resolve():
            raise NlosLabError(f"IN and OUT are the same file ({src}); pick another OUT")
        if dst.exists() and not args.overwrite:
            raise NlosLabError(f"{dst} already exists; refusing to overwrite it (remove it or add --overwrite)")
        fmt = capture_format(src)
        if fmt == "y-tal":
            scan = read_ytal(src)
            write_scan(dst, scan, overwrite=args.overwrite)
            what = "nlos-lab scan file"
        else:
            scan = read_scan(src)
            write_ytal(dst, scan, overwrite=args.overwrite)
            what = "y-tal capture"
    except (NlosLabError, OSError) as err:
        return _fail(str(err))
    s = scan.setup
    shape = (f"{s.n_positions} paired measurements" if scan.is_paired
             else f"{s.n_positions} laser positions x {s.n_pixels} pixels")
    print(f"converted {src} ({fmt}) to {dst} ({what}): {shape}, {s.n_bins} bins of {s.time_bin_s * 1e12:.3f} ps "
          f"from {s.time_start_s * 1e9:.4f} ns")
    return 0
