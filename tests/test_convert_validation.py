"""``nlos-lab convert`` writes only what our own reader accepts, and y-tal transients are never altered silently.

A y-tal capture whose ``H`` holds NaN or complex values, or whose nlos-lab attributes hold a NaN jitter or a
zero power, is refused with one line and leaves no output behind (and an existing OUT untouched).
"""

import h5py
import numpy as np
import pytest

from nlos_lab.app.cli import main
from nlos_lab.errors import MalformedItemError
from nlos_lab.io.scanfile import read_scan
from nlos_lab.io.ytal import read_ytal

H_ENUM = {"UNKNOWN": 0, "T_Sx_Sy": 1, "T_Lx_Ly_Sx_Sy": 2, "T_Si": 3, "T_Li_Si": 4}


def _capture(path, h=None, **attrs):
    """A small confocal y-tal capture (T_Sx_Sy, 3 × 2 spots, 16 bins of 3 mm of path)."""
    xs, ys = np.meshgrid([-0.1, 0.0, 0.1], [-0.05, 0.05], indexing="ij")
    grid = np.stack([xs, ys, np.zeros_like(xs)], axis=-1)
    if h is None:
        h = np.arange(16 * 6, dtype=np.float32).reshape(16, 3, 2)
    with h5py.File(path, "w") as h5:
        h5["H"] = h
        ds = h5.create_dataset("H_format", (1,), dtype=h5py.enum_dtype(H_ENUM, basetype="i"))
        ds[0] = H_ENUM["T_Sx_Sy"]
        h5["laser_grid_xyz"] = grid
        h5["sensor_grid_xyz"] = grid
        h5["laser_xyz"] = np.array([0.3, 0.0, 1.0])
        h5["sensor_xyz"] = np.array([-0.3, 0.0, 1.0])
        h5["delta_t"] = 0.003
        h5["t_start"] = 1.5
        h5["t_accounts_first_and_last_bounces"] = True
        for key, value in attrs.items():
            h5.attrs["nlos_lab_" + key] = value
    return path


def _convert(tmp_path, src, capsys, *extra):
    code = main(["convert", str(src), str(tmp_path / "out.h5"), *extra])
    captured = capsys.readouterr()
    return code, captured


def test_a_good_capture_converts_and_is_checked_by_reading_it_back(tmp_path, capsys):
    src = _capture(tmp_path / "cap.h5")
    code, out = _convert(tmp_path, src, capsys)
    assert code == 0 and "read back and checked" in out.out
    scan = read_scan(tmp_path / "out.h5")
    assert scan.images.shape == (6, 1, 16)
    assert np.array_equal(scan.images[:, 0, :], np.arange(96, dtype=np.float32).reshape(16, 6).T)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("h, match", [
    (np.where(np.arange(96).reshape(16, 3, 2) == 7, np.nan, 1.0).astype(np.float32), "non-finite"),
    ((np.ones((16, 3, 2)) + 1j).astype(np.complex64), "complex"),
    (np.full((16, 3, 2), b"x"), "expected numbers"),
])
def test_transients_that_are_not_finite_real_counts_are_refused(tmp_path, capsys, h, match):
    """NaN used to become 0 and a complex H lost its imaginary part, both without a word."""
    src = _capture(tmp_path / "cap.h5", h)
    with pytest.raises(MalformedItemError, match=match):
        read_ytal(src)
    code, out = _convert(tmp_path, src, capsys)
    assert code == 2 and match in out.err and out.err.count("\n") == 1
    assert not (tmp_path / "out.h5").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap.h5"]


@pytest.mark.parametrize("attrs, match", [
    ({"jitter_s": np.array([0.0, np.nan, 0, 0, 0, 0])}, "nlos_lab_jitter_s contains non-finite"),
    ({"raw_restorable": True, "layout": "paired", "power": np.zeros(6)}, "nlos_lab_power must hold"),
    ({"fwhm_s": "15ps"}, "nlos_lab_fwhm_s = '15ps' is text"),
    ({"spot_pixel": 40, "spot_half_width_px": 1, "spot_time_s": 1e-9, "spot_counts": 1.0,
      "spot_wall_point": np.zeros(3)}, "spot_pixel = 40 is not a pixel"),
])
def test_what_the_scan_reader_would_refuse_is_refused_before_writing(tmp_path, capsys, attrs, match):
    """Captures that used to convert into scan files our own reader then refused (NaN jitter, zero power)."""
    src = _capture(tmp_path / "cap.h5", **attrs)
    (tmp_path / "out.h5").write_bytes(b"keep me")
    code, out = _convert(tmp_path, src, capsys, "--overwrite")
    assert code == 2 and match in out.err
    assert (tmp_path / "out.h5").read_bytes() == b"keep me"          # the existing OUT is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap.h5", "out.h5"]


def test_an_output_name_with_a_nul_byte_is_one_line(tmp_path, capsys):
    src = _capture(tmp_path / "cap.h5")
    code = main(["convert", str(src), str(tmp_path / "o\x00ut.h5")])
    err = capsys.readouterr().err
    assert code == 2 and "control character" in err and err.count("\n") == 1
