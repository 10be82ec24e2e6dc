"""The scan file's paired layout: one sensor spot per laser spot, images (N, 1, T)."""

import h5py
import numpy as np
import pytest

from nlos_lab.errors import MalformedItemError, MissingItemError, ScanFileError
from nlos_lab.geometry import Setup, TimeWindow, default_setup
from nlos_lab.io.scanfile import ScanWriter, read_scan, write_scan
from nlos_lab.scan import Scan


def _paired_scan(n=5, t=32, dtype=np.uint16, background=False) -> Scan:
    rng = np.random.default_rng(n)
    spots = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    sensors = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    setup = Setup(np.array([0.1, 0.0, 0.5]), np.array([-0.1, 0.0, 0.5]), sensors, spots, np.array([0.0, 0.0, 1.0]),
                  TimeWindow(3.1e-9, 4e-12, t), fwhm_s=30e-12)
    images = rng.integers(0, 4000, (n, 1, t)).astype(dtype)
    acquired = np.ones(n, bool)
    acquired[1] = False
    images[1] = 0
    jitter, power = rng.normal(0, 1e-12, n), rng.uniform(0.9, 1.1, n)
    jitter[1], power[1] = 0.0, 1.0              # what the file holds for a position never acquired
    return Scan(setup=setup, images=images, acquired=acquired, jitter_s=jitter, power=power, layout="paired",
                background=rng.uniform(0, 5, (1, t)).astype(np.float32) if background else None)


def test_paired_scan_round_trips_through_the_scan_file(tmp_path):
    scan = _paired_scan(background=True)
    path = write_scan(tmp_path / "paired.h5", scan)
    with h5py.File(path, "r") as h5:
        assert h5.attrs["format_version"] == 1
        assert h5["/streak"].attrs["layout"] == "paired"
        assert h5["/geometry/sensor_spots"].shape == (5, 3) and h5["/geometry/sensor_spots"].attrs["units"] == "m"
        assert "/geometry/wall_pixels" not in h5
        assert h5["/streak/images"].shape == (5, 1, 32)
    back = read_scan(path)
    assert back.is_paired and back.layout == "paired"
    assert np.array_equal(back.images, scan.images) and back.images.dtype == np.uint16
    assert np.array_equal(back.setup.wall_pixels, scan.setup.wall_pixels)
    assert np.array_equal(back.setup.laser_spots, scan.setup.laser_spots)
    assert back.setup.window == scan.setup.window and back.setup.fwhm_s == scan.setup.fwhm_s
    for name in ("acquired", "jitter_s", "power", "background"):
        assert np.array_equal(getattr(back, name), getattr(scan, name)), name
    assert np.allclose(back.corrected_image(0), (scan.images[0] - scan.background) / np.float32(scan.power[0]))


def test_product_files_stay_version_1_without_a_layout_attribute(tmp_path):
    """Streak (product) scans are written exactly as before: no layout attribute, /geometry/wall_pixels."""
    setup = default_setup(n_positions=2, n_pixels=8, n_bins=16)
    scan = Scan(setup=setup, images=np.ones((2, 8, 16), np.uint16), acquired=np.ones(2, bool),
                jitter_s=np.zeros(2), power=np.ones(2))
    path = write_scan(tmp_path / "product.h5", scan)
    with h5py.File(path, "r") as h5:
        assert "layout" not in h5["/streak"].attrs and "/geometry/sensor_spots" not in h5
    assert read_scan(path).layout == "product"


def test_a_reader_ignoring_the_layout_refuses_a_paired_file(tmp_path):
    """A paired file has no /geometry/wall_pixels, so a version-1 reader that does not know the layout stops
    with a clear 'missing' error instead of misreading the transients as a streak product."""
    path = write_scan(tmp_path / "paired.h5", _paired_scan())
    with h5py.File(path, "r+") as h5:
        del h5["/streak"].attrs["layout"]
    with pytest.raises(MissingItemError, match="/geometry/wall_pixels"):
        read_scan(path)


def test_bad_paired_files_are_refused(tmp_path):
    path = write_scan(tmp_path / "a.h5", _paired_scan())
    with h5py.File(path, "r+") as h5:
        h5["/streak"].attrs["layout"] = "diagonal"
    with pytest.raises(MalformedItemError, match="layout='diagonal'"):
        read_scan(path)
    path = write_scan(tmp_path / "b.h5", _paired_scan())
    with h5py.File(path, "r+") as h5:
        spots = h5["/geometry/sensor_spots"][()]
        del h5["/geometry/sensor_spots"]
        h5["/geometry/sensor_spots"] = spots[:3]
        h5["/geometry/sensor_spots"].attrs["units"] = "m"
    with pytest.raises(MalformedItemError, match="one sensor spot per laser spot"):
        read_scan(path)


def test_paired_scan_objects_check_their_shapes(tmp_path):
    scan = _paired_scan()
    with pytest.raises(MalformedItemError, match="images have shape"):
        Scan(setup=scan.setup, images=np.zeros((5, 5, 32), np.uint16), acquired=scan.acquired,
             jitter_s=scan.jitter_s, power=scan.power, layout="paired")
    with pytest.raises(MalformedItemError, match="unknown"):
        Scan(setup=scan.setup, images=scan.images, acquired=scan.acquired, jitter_s=scan.jitter_s,
             power=scan.power, layout="grid")
    product = default_setup(n_positions=2, n_pixels=8, n_bins=16)
    with pytest.raises(ScanFileError, match="one sensor spot per laser spot"):
        ScanWriter.create(tmp_path / "c.h5", product, layout="paired")
    assert not (tmp_path / "c.h5").exists()
