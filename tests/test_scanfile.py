"""The scan file contract (nlos-lab-scan v1): round trip, corrections on read, and clear rejections."""

import h5py
import numpy as np
import pytest

from nlos_lab.errors import FormatError, MalformedItemError, MissingItemError, NotHDF5Error, ScanFileError
from nlos_lab.geometry import default_setup
from nlos_lab.io.scanfile import ScanWriter, read_scan, write_scan
from nlos_lab.noise import NoiseModel
from nlos_lab.simulate import simulate_scan


@pytest.fixture(scope="module")
def small_scan():
    return simulate_scan("patch", setup=default_setup(n_positions=4, n_pixels=64), seed=11)


@pytest.fixture()
def scan_path(tmp_path, small_scan):
    return write_scan(tmp_path / "scan.h5", small_scan)


def test_layout_names_dtypes_and_units_follow_the_contract(scan_path):
    with h5py.File(scan_path, "r") as h5:
        assert h5.attrs["format"] == "nlos-lab-scan" and h5.attrs["format_version"] == 1
        for key in ("created", "software_version", "protocol"):
            assert isinstance(h5.attrs[key], str)
        expect = {
            "geometry/laser_origin": ("f8", (3,), "m"), "geometry/camera_origin": ("f8", (3,), "m"),
            "geometry/wall_pixels": ("f8", (64, 3), "m"), "geometry/laser_spots": ("f8", (4, 3), "m"),
            "geometry/wall_normal": ("f8", (3,), None), "streak/images": ("u2", (4, 64, 512), "counts"),
            "streak/time_start": ("f8", (), "s"), "streak/time_bin": ("f8", (), "s"),
            "streak/acquired": ("b1", (4,), None), "calibration/jitter": ("f8", (4,), "s"),
            "calibration/power": ("f8", (4,), None), "calibration/background": ("f4", (64, 512), "counts"),
            "ground_truth/points": ("f8", None, "m"), "ground_truth/normals": ("f8", None, "m"),
        }
        for path, (dtype, shape, units) in expect.items():
            ds = h5[path]
            assert ds.dtype == np.dtype(dtype), path
            if shape is not None:
                assert ds.shape == shape, path
            if units is not None:
                assert ds.attrs["units"] == units, path
        assert h5["streak/images"].chunks == (1, 64, 512)          # one position per chunk
        assert h5["calibration/events"].dtype.names is not None     # compound
        assert h5["ground_truth"].attrs["scene"] == "patch"


def test_round_trip_keeps_every_value(scan_path, small_scan):
    back = read_scan(scan_path)
    assert np.array_equal(back.images, small_scan.images)
    for name in ("laser_origin", "camera_origin", "wall_pixels", "laser_spots", "wall_normal"):
        assert np.array_equal(getattr(back.setup, name), getattr(small_scan.setup, name))
    assert back.setup.window == small_scan.setup.window
    assert np.array_equal(back.jitter_s, small_scan.jitter_s)
    assert np.array_equal(back.power, small_scan.power)
    assert back.calibration_spot == small_scan.calibration_spot
    assert len(back.events) == len(small_scan.events)
    assert np.array_equal(back.ground_truth.jitter_s, small_scan.ground_truth.jitter_s)


def test_same_seed_gives_identical_files(tmp_path):
    """Two simulations with one seed write identical datasets (only the creation time may differ)."""
    setup = default_setup(n_positions=3, n_pixels=32)
    paths = [write_scan(tmp_path / f"{k}.h5", simulate_scan("patch", setup=setup, seed=5)) for k in range(2)]
    other = write_scan(tmp_path / "other.h5", simulate_scan("patch", setup=setup, seed=6))
    contents = []
    for path in (*paths, other):
        with h5py.File(path, "r") as h5:
            items = {}
            h5.visititems(lambda name, obj, items=items: items.__setitem__(name, obj[()])
                          if isinstance(obj, h5py.Dataset) and name != "calibration/events" else None)
            with h5py.File(path, "r") as again:
                ev = again["calibration/events"][()]
                items["events"] = ev[["position", "kind", "reason", "jitter_s", "power"]]
            contents.append(items)
    assert contents[0].keys() == contents[1].keys()
    for key in contents[0]:
        np.testing.assert_array_equal(contents[0][key], contents[1][key], err_msg=key)
    assert not np.array_equal(contents[0]["streak/images"], contents[2]["streak/images"])


def test_corrections_apply_on_read_and_never_touch_raw_counts(scan_path):
    scan = read_scan(scan_path)
    raw = scan.images.copy()
    corrected = scan.corrected_images()
    i = 2
    expected = (raw[i].astype(np.float32) - scan.background) / np.float32(scan.power[i])
    np.testing.assert_allclose(corrected[i], expected, rtol=1e-6)
    assert np.array_equal(scan.images, raw)
    with h5py.File(scan_path, "r") as h5:
        assert np.array_equal(h5["streak/images"][()], raw)


def test_partial_scan_is_readable_while_writing(tmp_path):
    """A writer that stops after two of four positions leaves a valid file with acquired = [T, T, F, F]."""
    setup = default_setup(n_positions=4, n_pixels=16)
    path = tmp_path / "partial.h5"
    w = ScanWriter.create(path, setup, protocol="x = 1")
    img = np.arange(16 * 512, dtype=np.uint16).reshape(16, 512)
    w.write_position(0, img, jitter_s=1e-12, power=0.9)
    w.write_position(1, img + 1)
    scan = read_scan(path, swmr=True)                 # read while the writer still holds the file
    assert scan.acquired.tolist() == [True, True, False, False]
    assert np.array_equal(scan.images[1], img + 1) and not scan.images[2].any()
    w.close()
    assert read_scan(path).jitter_s[0] == 1e-12


def test_writer_refuses_to_overwrite_and_rejects_bad_images(tmp_path):
    setup = default_setup(n_positions=2, n_pixels=8)
    path = tmp_path / "a.h5"
    with ScanWriter.create(path, setup) as w:
        with pytest.raises(MalformedItemError, match=r"expected \(8, 512\)"):
            w.write_position(0, np.zeros((8, 10), np.uint16))
        with pytest.raises(ScanFileError, match="outside 0..1"):
            w.write_position(5, np.zeros((8, 512), np.uint16))
    with pytest.raises(ScanFileError, match="already exists"):
        ScanWriter.create(path, setup)


# --- rejections, each with its own message ------------------------------------------------------------------

def _edit(path, fn):
    with h5py.File(path, "r+") as h5:
        fn(h5)
    return path


def test_rejects_a_file_that_is_not_hdf5(tmp_path):
    p = tmp_path / "scan.h5"
    p.write_bytes(b"this is a text file, not a scan")
    with pytest.raises(NotHDF5Error, match="is not an HDF5 file"):
        read_scan(p)


def test_rejects_a_missing_file(tmp_path):
    with pytest.raises(ScanFileError, match="does not exist"):
        read_scan(tmp_path / "nope.h5")


def test_rejects_a_wrong_format(scan_path):
    _edit(scan_path, lambda h5: h5.attrs.__setitem__("format", "y-tal"))
    with pytest.raises(FormatError, match="format='y-tal', expected 'nlos-lab-scan'"):
        read_scan(scan_path)


def test_rejects_a_newer_format_version(scan_path):
    _edit(scan_path, lambda h5: h5.attrs.__setitem__("format_version", 2))
    with pytest.raises(FormatError, match="version 2, newer than this reader"):
        read_scan(scan_path)


@pytest.mark.parametrize("item", ["/geometry/laser_spots", "/streak/images", "/calibration/jitter",
                                  "/streak/acquired", "/geometry/wall_normal"])
def test_rejects_missing_datasets_naming_them(scan_path, item):
    _edit(scan_path, lambda h5: h5.__delitem__(item))
    with pytest.raises(MissingItemError, match=f"missing {item}"):
        read_scan(scan_path)


def test_rejects_laser_spots_that_do_not_match_the_images(scan_path):
    def fn(h5):
        del h5["geometry/laser_spots"]
        h5.create_dataset("geometry/laser_spots", data=np.zeros((5, 3))).attrs["units"] = "m"
    _edit(scan_path, fn)
    with pytest.raises(MalformedItemError, match="5 laser spots and 64 wall pixels"):
        read_scan(scan_path)


def test_rejects_non_finite_geometry(scan_path):
    def fn(h5):
        h5["geometry/wall_pixels"][3, 1] = np.nan
    _edit(scan_path, fn)
    with pytest.raises(MalformedItemError, match="/geometry/wall_pixels contains non-finite values"):
        read_scan(scan_path)


def test_rejects_missing_units(scan_path):
    _edit(scan_path, lambda h5: h5["streak/time_bin"].attrs.__delitem__("units"))
    with pytest.raises(MalformedItemError, match="/streak/time_bin has no 'units' attribute"):
        read_scan(scan_path)


def test_rejects_wrong_units(scan_path):
    _edit(scan_path, lambda h5: h5["streak/time_start"].attrs.__setitem__("units", "ps"))
    with pytest.raises(MalformedItemError, match="units='ps', expected 's'"):
        read_scan(scan_path)


def test_noise_free_simulation_records_the_expected_counts(tmp_path):
    """Without shot noise or drift the file holds the rounded expected counts plus the dark level."""
    setup = default_setup(n_positions=2, n_pixels=32)
    scan = simulate_scan("patch", setup=setup, seed=0,
                         noise=NoiseModel(jitter_rms_s=0, power_rms=0, shot_noise=False, calibration_counts=0))
    assert np.all(scan.jitter_s == 0) and np.all(scan.power == 1)
    assert scan.images.min() == 0  # 0.5 dark counts round to 0 (banker's rounding)
    assert scan.images.max() > 50


def test_a_scan_being_written_cannot_be_opened_by_a_second_writer(tmp_path):
    setup = default_setup(n_positions=2, n_pixels=8)
    path = tmp_path / "busy.h5"
    with ScanWriter.create(path, setup):
        with pytest.raises(ScanFileError, match="being written by another process"):
            ScanWriter.open_existing(path)
    with ScanWriter.open_existing(path) as w:           # free again once the first writer closed
        assert not w.acquired.any()
    assert not (tmp_path / "busy.h5.writer-lock").exists()
