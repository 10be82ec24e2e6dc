"""``nlos-lab plot RECON [--out FILE.png|.svg|.pdf] [--overwrite]``: the figure of a reconstruction file.

RECON may also be a capture (a scan file, a y-tal capture, a MATLAB capture of the public releases): it is
then reconstructed with the defaults of ``nlos-lab reconstruct`` (preset balanced, method auto) in memory,
nothing but the figure is written, and the figure's title says so.

The figure (``nlos_lab.reconstruct.figures``) shows the depth map and maximum projections of the confidence volume in
world-frame millimetres, with colour bars and a title naming the scan, method, preset and voxel size.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.errors import FormatError, NlosLabError


def register(sub) -> None:
    p = sub.add_parser(
        "plot",
        description="Draw the depth map seen from the wall and the maximum projections of the confidence "
                    "volume along z, x and y, all in world-frame millimetres (x across, y up, z the distance "
                    "from the wall), with colour bars and a title naming the scan, method, preset and voxel "
                    "size. See docs/figures.md.")
    p.add_argument("recon", metavar="RECON", type=Path,
                   help="reconstruction file (nlos-lab-reconstruction HDF5), or a capture (scan file, y-tal or MATLAB "
                        "capture) to reconstruct with reconstruct's defaults first (in memory; only the figure is "
                        "written)")
    from nlos_lab.io.capture import add_direct_cut_argument

    add_direct_cut_argument(p)
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="figure to write; the extension picks the format: .png (2000 px wide, 200 dpi), .svg "
                        "or .pdf (vector); default RECON with .png")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists (refused otherwise)")
    p.set_defaults(func=run)


def run(args) -> int:
    from nlos_lab.reconstruct.figures import figure_format, figure_path_for, write_figure

    out = args.out if args.out is not None else figure_path_for(args.recon)
    figure_format(out)                       # a bad extension is refused before the file is read
    if not args.recon.exists():
        raise NlosLabError(f"no such reconstruction file: {args.recon}")
    if out.exists() and out.resolve() == args.recon.resolve():
        raise NlosLabError(f"--out is the reconstruction file itself ({out}); pick another FILE")
    source = args.recon
    if not _is_reconstruction(args.recon):
        if out.exists() and not args.overwrite:
            raise NlosLabError(f"{out} already exists; refusing to overwrite the figure (remove it or add "
                               "--overwrite)")
        source = _reconstruct_capture(args)
    try:
        path = write_figure(source, out, overwrite=args.overwrite)
    except FormatError as err:
        raise FormatError(f"{err}; plot draws reconstruction files (nlos-lab reconstruct SCAN --out RECON "
                          f"writes one)") from err
    print(f"wrote {path}")
    return 0


def _is_reconstruction(path: Path) -> bool:
    import h5py

    from nlos_lab.io.h5items import attr_text

    if not h5py.is_hdf5(path):
        return False
    with h5py.File(path, "r") as h5:
        return attr_text(h5.attrs, "format") == "nlos-lab-reconstruction"


def _reconstruct_capture(args):
    """The capture ``args.recon`` reconstructed in memory with reconstruct's defaults, progress on stderr."""
    import os
    import sys
    import time

    from nlos_lab.io.capture import load_capture
    from nlos_lab.reconstruct import preset, reconstruct

    try:
        scan = load_capture(args.recon, direct_cut=getattr(args, "direct_cut", "auto"))
    except NlosLabError as err:
        raise type(err)(f"{args.recon} is not a reconstruction file, and cannot be read as a capture either: "
                        f"{err}") from err
    t0 = time.perf_counter()
    print(f"{args.recon} is a capture: reconstructing it with the defaults (preset balanced, method auto) "
          "for the figure", file=sys.stderr, flush=True)
    return reconstruct(scan, preset("balanced"), source_scan=os.path.abspath(args.recon),
                       progress=lambda msg: print(f"[{time.perf_counter() - t0:6.1f} s] {msg.message}", file=sys.stderr,
                                                  flush=True))
