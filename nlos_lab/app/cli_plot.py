"""``nlos-lab plot RECON [--out FILE.png|.svg|.pdf] [--overwrite]``: the figure of a reconstruction file.

The figure (``nlos_lab.io.figures``) shows the depth map and maximum projections of the confidence volume in
world-frame millimetres, with colour bars and a title naming the scan, method, preset and voxel size.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.errors import FormatError, NlosLabError


def register(sub) -> None:
    p = sub.add_parser(
        "plot", help="draw a reconstruction file as a figure (PNG, SVG or PDF) in world-frame mm",
        description="Draw the depth map seen from the wall and the maximum projections of the confidence "
                    "volume along z, x and y, all in world-frame millimetres (x across, y up, z the distance "
                    "from the wall), with colour bars and a title naming the scan, method, preset and voxel "
                    "size. See docs/figures.md.")
    p.add_argument("recon", metavar="RECON", type=Path, help="reconstruction file (nlos-lab-reconstruction HDF5)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="figure to write; the extension picks the format: .png (2000 px wide, 200 dpi), .svg "
                        "or .pdf (vector); default RECON with .png")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists (refused otherwise)")
    p.set_defaults(func=run)


def run(args) -> int:
    from nlos_lab.io.figures import figure_format, figure_path_for, write_figure

    out = args.out if args.out is not None else figure_path_for(args.recon)
    figure_format(out)                       # a bad extension is refused before the file is read
    if not args.recon.exists():
        raise NlosLabError(f"no such reconstruction file: {args.recon}")
    if out.exists() and out.resolve() == args.recon.resolve():
        raise NlosLabError(f"--out is the reconstruction file itself ({out}); pick another FILE")
    try:
        path = write_figure(args.recon, out, overwrite=args.overwrite)
    except FormatError as err:
        raise FormatError(f"{err}; plot draws reconstruction files (nlos-lab reconstruct SCAN --out RECON "
                          f"writes one)") from err
    print(f"wrote {path}")
    return 0
