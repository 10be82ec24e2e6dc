"""``nlos-lab convert IN OUT``: y-tal HDF5 capture ↔ nlos-lab scan file, the direction set by IN's format.

An nlos-lab scan file in gives a y-tal capture out; a y-tal capture in gives an nlos-lab scan file out; a
MATLAB capture of the field's public releases (Stanford LCT, Stanford f-k, phasor-field; MATLAB 5.0 or 7.3)
gives an nlos-lab scan file out, its direct reflection left out as ``--direct-cut`` says (the mapping,
field by field, is in docs/formats.md). A PicoQuant PTU raster scan (one T3 image PTU, or a folder of
per-point PTU files; told by content) gives an nlos-lab scan file out, with ``--pitch``, ``--time-origin``,
``--grid``, ``--channel``, ``--bins`` and ``--max-depth`` in place of what its header says or the direct
reflection shows; a confocal scan file to ``OUT.ptu`` writes a T3 image PTU. Bad input exits with status 2
and one line on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path

from nlos_lab.errors import InvalidParameterError, NlosLabError
from nlos_lab.io.capture import add_direct_cut_argument

EXIT_BAD_INPUT = 2
IMG_SET = "HPD-TA .img set"


def register(sub) -> None:
    p = sub.add_parser(
        "convert",
        description="Convert between the y-tal / Z-NLOS HDF5 capture layout (H, H_format, laser_grid_xyz, "
                    "sensor_grid_xyz, delta_t and t_start in metres of optical path, ...) and the nlos-lab scan "
                    "file. The direction follows IN: a scan file becomes a y-tal capture, a y-tal capture a scan "
                    "file (streak product layout, or the paired layout for confocal and other scanned captures). "
                    "Times are converted between metres of path and seconds (t = path / c). A MATLAB capture of "
                    "the Stanford LCT (rect_data, width), Stanford f-k (meas, tofgrid) or phasor-field (data, "
                    "cameraGridPositions, deltaT) releases, MATLAB 5.0 or 7.3, becomes a paired scan file; the "
                    "format is told by the file's content, not its name. A PicoQuant PTU raster scan (a T3 image "
                    "PTU, or a folder of per-point PTU files in name order) becomes a paired scan file; a confocal "
                    "scan file to OUT.ptu becomes a T3 image PTU.")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p) -> None:
    p.add_argument("input", metavar="IN", type=Path,
                   help="an nlos-lab scan file, a y-tal capture (HDF5), or a .toml manifest of HPD-TA .img streak "
                        "images (bench description + one laser spot in metres per image; see docs/devices_remoteex.md)")
    p.add_argument("output", metavar="OUT", type=Path,
                   help="the file to write, in the other format (refuses to overwrite without --overwrite); a scan "
                        "file to OUT.toml writes HPD-TA .img files (OUT_NNN.img, OUT_bench.toml) and that manifest")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    add_direct_cut_argument(p)
    ptu = p.add_argument_group("PTU input (a PicoQuant T3 image PTU or a folder of per-point PTU files)")
    ptu.add_argument("--pitch", dest="pitch_m", metavar="M", type=float, default=None,
                     help="distance between neighbouring scan points, m (default: the header's ImgHdr_PixResol)")
    ptu.add_argument("--time-origin", dest="time_origin", metavar="auto|S", type=_time_origin, default="auto",
                     help="delay time after the sync, s, at which the direct reflection off the wall arrives, for "
                          "every point; auto (default): each point's own, its histogram's first strong peak")
    ptu.add_argument("--grid", dest="grid", metavar="LINESxPOINTS", type=_grid, default=None,
                     help="the scan grid of a folder of per-point files, lines x points per line (default: the "
                          "files' ImgHdr_PixY x ImgHdr_PixX)")
    ptu.add_argument("--channel", dest="channel", metavar="N", type=int, default=None,
                     help="the detector's input channel, 0-based (default: the one channel holding photons)")
    ptu.add_argument("--bins", dest="n_bins", metavar="N", type=int, default=None,
                     help="delay bins to read from the sync on (default: through the last photon's bin)")
    ptu.add_argument("--max-depth", dest="max_depth_m", metavar="M", type=_max_depth, default="auto",
                     help="end the time window where light from this far behind the wall arrives, m; auto "
                          "(default): 0.25 m past the last return above the dark-count background; none: keep "
                          "the whole sync period")


PTU_OPTIONS = ("pitch_m", "grid", "channel", "n_bins", "max_depth_m")


def _max_depth(text):
    import argparse

    word = str(text).strip().lower()
    if word in ("auto", "none"):
        return None if word == "none" else word
    try:
        return float(word)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is neither auto, none nor a distance in metres") from None


def _time_origin(text):
    import argparse

    word = str(text).strip().lower()
    if word == "auto":
        return word
    try:
        return float(word)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is neither auto nor a delay time in seconds") from None


def _grid(text):
    import argparse

    parts = str(text).lower().replace("×", "x").split("x")
    try:
        lines, points = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is not LINESxPOINTS, e.g. 32x32") from None
    return lines, points


def _ptu_options(args) -> dict:
    return {name: getattr(args, name, None) for name in PTU_OPTIONS} | {
        "time_origin": getattr(args, "time_origin", "auto")}


def _refuse_ptu_options(args, src) -> None:
    defaults = {"max_depth_m": "auto"}
    given = [name for name in PTU_OPTIONS if getattr(args, name, None) not in (None, defaults.get(name))]
    if getattr(args, "time_origin", "auto") != "auto":
        given.append("time_origin")
    if given:
        flag = "--" + given[0].removesuffix("_m").replace("n_bins", "bins").replace("_", "-")
        raise NlosLabError(f"{flag} applies to PTU input only; {src} is not a PTU scan")


def _fail(message: str) -> int:
    print(f"nlos-lab convert: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _check_path(path: Path, what: str) -> None:
    text = str(path)
    bad = next((c for c in text if ord(c) < 32 or ord(c) == 127), None)
    if bad is not None:
        raise InvalidParameterError(f"{what} {text!r} holds the control character {bad!r}; file names may not")


def run(args) -> int:
    from nlos_lab.io.matcapture import read_mat_capture
    from nlos_lab.io.matfile import KINDS
    from nlos_lab.io.ptu import is_ptu, read_ptu_scan, write_ptu_scan
    from nlos_lab.io.scanfile import read_scan, write_scan
    from nlos_lab.io.ytal import capture_format, read_ytal, write_ytal

    src, dst = Path(args.input), Path(args.output)
    tmp = None
    try:
        _check_path(src, "IN")
        _check_path(dst, "OUT")
        if dst.exists() and src.exists() and dst.resolve() == src.resolve():
            raise NlosLabError(f"IN and OUT are the same file ({src}); pick another OUT")
        if dst.exists() and not args.overwrite:
            raise NlosLabError(f"{dst} already exists; refusing to overwrite it (remove it or add --overwrite)")
        if dst.is_dir():
            raise NlosLabError(f"OUT {dst} is a folder; give a file name")
        if src.is_dir() or is_ptu(src):
            fmt = "PTU folder" if src.is_dir() else "PTU"
        else:
            fmt = IMG_SET if src.suffix.lower() == ".toml" else capture_format(src)
            _refuse_ptu_options(args, src)
        # written beside OUT, read back with the same reader, and only then put in place: a converted file that
        # our own reader would refuse is never left behind (and an existing OUT is untouched until then)
        tmp = dst.with_name(f".{dst.name}.converting")
        tmp.unlink(missing_ok=True)
        if fmt.startswith("PTU"):   # a PicoQuant raster scan (nlos_lab.io.ptu)
            if dst.suffix.lower() in (".toml", ".ptu"):
                raise NlosLabError(f"{src} is a PTU scan; it converts to an nlos-lab scan file (.h5)")
            scan = read_ptu_scan(src, direct_cut=getattr(args, "direct_cut", "auto"), **_ptu_options(args))
            write_scan(tmp, scan)
            what, reread = "nlos-lab scan file", read_scan
        elif fmt == IMG_SET:          # a TOML manifest of HPD-TA .img streak images (nlos_lab.io.hpdta_img)
            from nlos_lab.io.hpdta_img import import_img_set

            scan = import_img_set(src)
            write_scan(tmp, scan)
            what, reread = "nlos-lab scan file", read_scan
        elif fmt == "y-tal":
            scan = read_ytal(src)
            write_scan(tmp, scan)
            what, reread = "nlos-lab scan file", read_scan
        elif fmt in KINDS:          # a capture of a public MATLAB release (nlos_lab.io.matcapture)
            if dst.suffix.lower() == ".toml":
                raise NlosLabError(f"{src} is {KINDS[fmt]}; it converts to an nlos-lab scan file (.h5), not to an "
                                   "HPD-TA .img set")
            scan = read_mat_capture(src, direct_cut=getattr(args, "direct_cut", "auto"))
            write_scan(tmp, scan)
            what, reread = "nlos-lab scan file", read_scan
        elif dst.suffix.lower() == ".toml":      # a scan file out as HPD-TA .img files plus their manifest
            from nlos_lab.io.hpdta_img import export_img_set, import_img_set

            scan = read_scan(src)
            if not scan.acquired.all():
                raise NlosLabError(f"{src} has {int(scan.acquired.sum())} of {scan.acquired.size} positions "
                                   "acquired; an .img set holds complete scans (finish it with scan --resume)")
            export_img_set(scan, tmp, stem=dst.stem, overwrite=args.overwrite)
            what, reread = IMG_SET, import_img_set
        elif dst.suffix.lower() == ".ptu":       # a confocal scan file out as a T3 image PTU
            scan = read_scan(src)
            write_ptu_scan(tmp, scan)
            what, reread = "T3 image PTU", read_ptu_scan
        else:
            scan = read_scan(src)
            write_ytal(tmp, scan)
            what, reread = "y-tal capture", read_ytal
        try:
            back = reread(tmp)
        except NlosLabError as err:
            raise NlosLabError(f"the converted {what} would not be readable, so nothing was written to {dst}: "
                               f"{err}") from err
        if back.images.shape != scan.images.shape or int(back.acquired.sum()) != int(scan.acquired.sum()):
            raise NlosLabError(f"the converted {what} reads back as {back.images.shape} with "
                               f"{int(back.acquired.sum())} acquired positions instead of {scan.images.shape} with "
                               f"{int(scan.acquired.sum())}; nothing was written to {dst}")
        tmp.replace(dst)
        tmp = None
    except (NlosLabError, OSError, ValueError) as err:
        return _fail(str(err))
    finally:
        if tmp is not None:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
    s = scan.setup
    shape = (f"{s.n_positions} paired measurements" if scan.is_paired
             else f"{s.n_positions} laser positions x {s.n_pixels} pixels")
    print(f"converted {src} ({fmt}) to {dst} ({what}): {shape}, {s.n_bins} bins of {s.time_bin_s * 1e12:.3f} ps "
          f"from {s.time_start_s * 1e9:.4f} ns; read back and checked")
    notes = [bytes(e["reason"]).decode("utf-8", "replace") for e in scan.events if e["kind"] == b"note"]
    if (fmt in KINDS or fmt.startswith("PTU")) and notes:
        print(notes[0])
    return 0
