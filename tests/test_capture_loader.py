"""The one capture loader: it reads a scan file or a y-tal capture, picking the reader from the file's content.

The format is told by what is inside the HDF5 file (the scan file's ``format`` attribute, y-tal's ``H``
dataset), never by the file name, and whatever the file holds, the loader returns what that format's own
reader returns.
"""

import h5py
import numpy as np
import pytest

from nlos_lab.errors import FormatError, NotHDF5Error, ScanFileError
from nlos_lab.geometry import default_setup
from nlos_lab.io.capture import load_capture
from nlos_lab.io.scanfile import ScanWriter, read_scan, write_scan
from nlos_lab.io.ytal import read_ytal, write_ytal
from nlos_lab.simulate import simulate_scan


@pytest.fixture(scope="module")
def scan():
    setup = default_setup(n_positions=3, n_pixels=24, n_bins=64)
    return simulate_scan("patch", setup=setup, seed=3)


@pytest.mark.slow
def test_each_format_is_read_by_its_own_reader_whatever_the_file_is_called(tmp_path, scan):
    """A scan file named like a y-tal capture and a y-tal capture named like a scan file: each loads as its
    own reader reads it (same images, geometry and times)."""
    scan_file = write_scan(tmp_path / "capture_ytal.hdf5", scan)
    ytal_file = write_ytal(tmp_path / "scan.h5", scan)
    for path, reader in ((scan_file, read_scan), (ytal_file, read_ytal)):
        got, want = load_capture(path), reader(path)
        assert np.array_equal(got.images, want.images)
        assert np.array_equal(got.setup.laser_spots, want.setup.laser_spots)
        assert np.array_equal(got.setup.wall_pixels, want.setup.wall_pixels)
        assert (got.setup.time_start_s, got.setup.time_bin_s) == (want.setup.time_start_s, want.setup.time_bin_s)
    with h5py.File(ytal_file, "r") as h5:
        assert "H" in h5 and "streak" not in h5          # the y-tal file really is one


def test_a_scan_file_still_being_written_is_read(tmp_path):
    """Two of three positions written and the writer still open: the scan-file reader reads the partial scan
    (asked with ``swmr=True``, as a reader following a running scan does)."""
    setup = default_setup(n_positions=3, n_pixels=16)
    path = tmp_path / "partial.h5"
    writer = ScanWriter.create(path, setup, protocol="x = 1")
    img = np.arange(16 * setup.n_bins, dtype=np.uint16).reshape(16, setup.n_bins)
    writer.write_position(0, img)
    writer.write_position(1, img + 1)
    try:
        partial = load_capture(path, swmr=True)
    finally:
        writer.close()
    assert partial.acquired.tolist() == [True, True, False]
    assert np.array_equal(partial.images[1], img + 1)


def test_files_of_no_capture_format_are_refused_with_one_line(tmp_path):
    """Not HDF5, HDF5 of neither format, and a missing file: specific errors of the project's classes."""
    text = tmp_path / "notes.h5"
    text.write_text("not a capture\n")
    with pytest.raises(NotHDF5Error, match="is not an HDF5 file"):
        load_capture(text)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as h5:
        h5["x"] = np.zeros(3)
    with pytest.raises(FormatError, match="neither an nlos-lab scan .* nor a y-tal capture") as err:
        load_capture(other)
    assert "\n" not in str(err.value)
    with pytest.raises(ScanFileError, match="does not exist"):
        load_capture(tmp_path / "missing.h5")
