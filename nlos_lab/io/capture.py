"""Open any capture, whatever its format: the one loader the commands and scripts read captures with.

:func:`load_capture` picks the reader from the file itself (:func:`nlos_lab.io.ytal.capture_format`), never
from its name: an nlos-lab scan file (``format = "nlos-lab-scan"``, :func:`nlos_lab.io.scanfile.read_scan`),
a y-tal / Z-NLOS HDF5 capture (an ``H`` dataset, :func:`nlos_lab.io.ytal.read_ytal`), or a capture of the
field's public MATLAB releases — Stanford LCT, Stanford f-k, phasor-field — in a MATLAB 5.0 or 7.3 file
(:func:`nlos_lab.io.matcapture.read_mat_capture`), or a PicoQuant PTU raster scan — one T3 image PTU, or a
folder of per-point PTU files — told by the PTU magic (:func:`nlos_lab.io.ptu.read_ptu_scan`); anything else
is refused with one line saying what the file is not. A set of HPD-TA ``.img`` streak images is not a
capture file: it is described by a TOML manifest and converted to a scan file first (``nlos-lab convert``,
:func:`nlos_lab.io.hpdta_img.import_img_set`).

:func:`add_direct_cut_argument` defines the ``--direct-cut`` option once for every command that reads
MATLAB captures or PTU scans (``convert``, ``reconstruct``).
"""

from __future__ import annotations

from nlos_lab.io.matcapture import parse_direct_cut, read_mat_capture
from nlos_lab.io.matfile import KINDS
from nlos_lab.io.ptu import is_ptu, ptu_folder_files, read_ptu_scan
from nlos_lab.io.scanfile import read_scan
from nlos_lab.io.ytal import capture_format, read_ytal
from nlos_lab.scan import Scan

__all__ = ["load_capture"]


def load_capture(path, *, swmr: bool = False, direct_cut="auto") -> Scan:
    """Read a capture in any of the formats: an nlos-lab scan file, a y-tal HDF5 capture, a MATLAB
    capture of the LCT, f-k or phasor-field releases, or a PTU raster scan (a file or a folder of per-point
    files).

    ``swmr`` opens a scan file that is still being written (single writer, multiple readers); a y-tal or
    MATLAB capture is always read whole. ``direct_cut`` applies to MATLAB captures and PTU scans, whose first
    bins hold the direct reflection off the wall: ``"auto"`` (the rule of docs/formats.md), ``"none"``, or a
    whole number of leading bins to leave out (see :func:`nlos_lab.io.matcapture.read_mat_capture`). Scan
    files and y-tal captures are read as they are; a PTU scan with the defaults of
    :func:`nlos_lab.io.ptu.read_ptu_scan` (pitch from its header, time origins from the direct reflection).
    """
    rule = parse_direct_cut(direct_cut)
    if is_ptu(path) or (_is_dir(path) and ptu_folder_files(path)):
        return read_ptu_scan(path, direct_cut=rule)
    kind = capture_format(path)
    if kind == "y-tal":
        return read_ytal(path)
    if kind in KINDS:
        return read_mat_capture(path, direct_cut=rule)
    return read_scan(path, swmr=swmr)


def _is_dir(path) -> bool:
    from pathlib import Path

    try:
        return Path(path).is_dir()
    except (TypeError, ValueError, OSError):
        return False


def add_direct_cut_argument(parser) -> None:
    """Add ``--direct-cut auto|none|BINS`` to an argparse parser (the value arrives parsed: "auto", "none" or
    an int), for commands that read MATLAB captures."""
    import argparse

    def _value(text):
        try:
            return parse_direct_cut(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parser.add_argument(
        "--direct-cut", dest="direct_cut", metavar="auto|none|BINS", type=_value, default="auto",
        help="for MATLAB captures (Stanford LCT, f-k, phasor-field releases) and PTU scans: how the direct "
             "reflection off the wall is left out of the time window. auto (default): cut at the first minimum "
             "of the summed transient after its direct peak, before the next return; BINS: drop that many "
             "leading bins (the LCT release zeroes 600); none: keep every bin. The counts are never changed, "
             "the window starts after the cut. Ignored for scan files and y-tal captures")
