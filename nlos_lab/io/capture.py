"""Open any capture, whatever its format: the one loader the commands and scripts read captures with.

:func:`load_capture` picks the reader from the file itself (:func:`nlos_lab.io.ytal.capture_format`): an
nlos-lab scan file (``format = "nlos-lab-scan"``, :func:`nlos_lab.io.scanfile.read_scan`) or a y-tal /
Z-NLOS HDF5 capture (an ``H`` dataset, :func:`nlos_lab.io.ytal.read_ytal`); anything else is refused with
one line saying what the file is not. A set of HPD-TA ``.img`` streak images is not a capture file: it is
described by a TOML manifest and converted to a scan file first (``nlos-lab convert``,
:func:`nlos_lab.io.hpdta_img.import_img_set`).
"""

from __future__ import annotations

from nlos_lab.io.scanfile import read_scan
from nlos_lab.io.ytal import capture_format, read_ytal
from nlos_lab.scan import Scan

__all__ = ["load_capture"]


def load_capture(path, *, swmr: bool = False) -> Scan:
    """Read a capture in either format: an nlos-lab scan file or a y-tal HDF5 capture.

    ``swmr`` opens a scan file that is still being written (single writer, multiple readers); a y-tal
    capture is always read whole.
    """
    if capture_format(path) == "y-tal":
        return read_ytal(path)
    return read_scan(path, swmr=swmr)
