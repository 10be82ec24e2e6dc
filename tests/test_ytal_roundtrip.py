"""Export to the y-tal layout, and our scan → y-tal → our scan round trips (API and ``nlos-lab convert``)."""

import argparse

import h5py
import numpy as np
import pytest

from nlos_lab.app import cli_convert
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow, default_setup
from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.io.ytal import read_ytal, write_ytal
from nlos_lab.reconstruct.testing.synthetic import point_scan
from nlos_lab.scan import Scan
from nlos_lab.scenes import make_scene
from nlos_lab.simulate import simulate_scan

# the fields of y-tal's capture data: a y-tal reader refuses any other top-level item
YTAL_FIELDS = {"H", "H_format", "sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals", "sensor_grid_format",
               "laser_xyz", "laser_grid_xyz", "laser_grid_normals", "laser_grid_format", "volume_format", "delta_t",
               "t_start", "t_accounts_first_and_last_bounces", "scene_info"}


@pytest.fixture(scope="module")
def simulated() -> Scan:
    """A small simulated scan: 16-bit counts, dark frame, jitter, power drift, calibration spot, events,
    ground truth, and one position never acquired."""
    scan = simulate_scan(make_scene("patch"), setup=default_setup(n_positions=6, n_pixels=96, n_bins=256),
                         n_positions=6, seed=1)
    scan.acquired[2] = False
    scan.images[2] = 0
    scan.jitter_s[2], scan.power[2] = 0.0, 1.0
    return scan


def assert_same_scan(a: Scan, b: Scan):
    assert a.layout == b.layout
    assert a.images.dtype == b.images.dtype and np.array_equal(a.images, b.images)
    for name in ("laser_origin", "camera_origin", "wall_pixels", "laser_spots", "wall_normal"):
        assert np.array_equal(getattr(a.setup, name), getattr(b.setup, name)), name
    assert a.setup.window == b.setup.window and a.setup.fwhm_s == b.setup.fwhm_s
    assert tuple(a.setup.wall_size_m) == tuple(b.setup.wall_size_m)
    for name in ("acquired", "jitter_s", "power", "background", "flat_field", "time_axis_s", "events"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.calibration_spot == b.calibration_spot
    assert (a.ground_truth is None) == (b.ground_truth is None)
    if a.ground_truth is not None:
        assert a.ground_truth.scene == b.ground_truth.scene
        for name in ("points", "normals", "jitter_s", "power"):
            assert np.array_equal(getattr(a.ground_truth, name), getattr(b.ground_truth, name)), name
    assert (a.protocol, a.created, a.software_version) == (b.protocol, b.created, b.software_version)


def test_round_trip_returns_the_same_scan(tmp_path, simulated):
    back = read_ytal(write_ytal(tmp_path / "y.h5", simulated))
    assert_same_scan(back, simulated)
    assert np.array_equal(back.corrected_images(), simulated.corrected_images())


def test_exported_file_is_a_ytal_capture(tmp_path, simulated):
    """What y-tal reads: only its own fields at the top level; H (T, Li, Si) holding the corrected
    transients (dark frame and power removed); the time axis in metres of optical path (x c); paths that
    include the first and last bounces; the laser and sensor origins and wall points in metres."""
    path = write_ytal(tmp_path / "y.h5", simulated)
    s = simulated.setup
    with h5py.File(path, "r") as h5:
        assert set(h5.keys()) <= YTAL_FIELDS
        names = {v: k for k, v in h5py.check_enum_dtype(h5["H_format"].dtype).items()}
        assert names[int(h5["H_format"][0])] == "T_Li_Si"
        names = {v: k for k, v in h5py.check_enum_dtype(h5["sensor_grid_format"].dtype).items()}
        assert names[int(h5["sensor_grid_format"][0])] == "N_3"
        assert h5["H"].shape == (s.n_bins, s.n_positions, s.n_pixels)
        assert np.array_equal(h5["H"][()], np.moveaxis(simulated.corrected_images(), 2, 0))
        assert h5["H"][:, 2, :].max() == 0                       # never acquired
        assert float(h5["delta_t"][()]) == pytest.approx(s.time_bin_s * C_M_PER_S, rel=1e-15)
        assert float(h5["t_start"][()]) == pytest.approx(s.time_start_s * C_M_PER_S, rel=1e-15)
        assert bool(h5["t_accounts_first_and_last_bounces"][()]) is True
        assert np.array_equal(h5["laser_xyz"][()], s.laser_origin)
        assert np.array_equal(h5["sensor_xyz"][()], s.camera_origin)
        assert np.array_equal(h5["laser_grid_xyz"][()], s.laser_spots)
        assert np.array_equal(h5["sensor_grid_xyz"][()], s.wall_pixels)
        assert np.allclose(h5["sensor_grid_normals"][()], s.wall_normal)


def _convert(*argv) -> int:
    parser = argparse.ArgumentParser(prog="nlos-lab")
    cli_convert.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["convert", *argv])
    return args.func(args)


def test_round_trip_through_nlos_lab_convert(tmp_path, simulated, capsys):
    scan_path = write_scan(tmp_path / "scan.h5", simulated)
    assert _convert(str(scan_path), str(tmp_path / "y.h5")) == 0
    assert "(nlos-lab-scan)" in capsys.readouterr().out
    assert _convert(str(tmp_path / "y.h5"), str(tmp_path / "back.h5")) == 0
    assert "(y-tal)" in capsys.readouterr().out
    assert_same_scan(read_scan(tmp_path / "back.h5"), read_scan(scan_path))


def test_paired_and_float_scans_round_trip(tmp_path):
    """A paired scan goes out as T_Si (H (T, N), laser and sensor grids of the same length); a float scan
    without corrections goes out with its counts as they are."""
    rng = np.random.default_rng(4)
    n, t = 7, 40
    spots = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    setup = Setup(np.array([0.1, 0.0, 0.5]), np.array([-0.1, 0.0, 0.5]), spots + [0.01, 0.0, 0.0], spots,
                  np.array([0.0, 0.0, 1.0]), TimeWindow(3e-9, 4e-12, t))
    paired = Scan(setup=setup, images=rng.uniform(0, 9, (n, 1, t)).astype(np.float32), acquired=np.ones(n, bool),
                  jitter_s=rng.normal(0, 1e-12, n), power=np.ones(n), layout="paired")
    path = write_ytal(tmp_path / "p.h5", paired)
    with h5py.File(path, "r") as h5:
        assert h5["H"].shape == (t, n) and np.array_equal(h5["H"][()], paired.images[:, 0, :].T)
        assert h5["laser_grid_xyz"].shape == h5["sensor_grid_xyz"].shape == (n, 3)
    assert_same_scan(read_ytal(path), paired)
    streak = point_scan(default_setup(n_positions=3, n_pixels=16, n_bins=64), [[0.0, 0.0, 0.25]])
    assert_same_scan(read_ytal(write_ytal(tmp_path / "f.h5", streak)), streak)


def test_capture_excluding_bounces_is_exported_the_same_way(tmp_path):
    """A capture imported with t_start excluding the first and last bounces (its offsets −(r1 + r4)/c kept as
    jitter) is exported with the flag false and the same H, t_start and delta_t."""
    grid = np.c_[np.linspace(-0.1, 0.1, 5), np.zeros(5), np.zeros(5)]
    h = np.arange(5 * 30, dtype=np.float32).reshape(30, 5)
    src = tmp_path / "src.h5"
    with h5py.File(src, "w") as h5:
        h5["H"], h5["H_format"] = h, np.int64(3)
        h5["laser_grid_xyz"], h5["sensor_grid_xyz"] = grid, grid
        h5["delta_t"], h5["t_start"] = 0.002, 0.3
        h5["t_accounts_first_and_last_bounces"] = False
    scan = read_ytal(src)
    out = write_ytal(tmp_path / "out.h5", scan)
    with h5py.File(out, "r") as h5:
        assert bool(h5["t_accounts_first_and_last_bounces"][()]) is False
        assert np.array_equal(h5["H"][()], h)
        assert float(h5["t_start"][()]) == pytest.approx(0.3, rel=1e-15)
        assert float(h5["delta_t"][()]) == pytest.approx(0.002, rel=1e-15)
    assert_same_scan(read_ytal(out), scan)


def test_convert_refuses_bad_requests_in_one_line(tmp_path, capsys, simulated):
    scan_path = write_scan(tmp_path / "scan.h5", simulated)
    (tmp_path / "taken.h5").write_bytes(b"x")
    assert _convert(str(scan_path), str(tmp_path / "taken.h5")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err and "--overwrite" in err
    assert _convert(str(tmp_path / "missing.h5"), str(tmp_path / "o.h5")) == 2
    assert "does not exist" in capsys.readouterr().err
    assert _convert(str(scan_path), str(scan_path), "--overwrite") == 2
    assert "same file" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()


def test_float_scan_with_corrections_comes_back_as_corrected_counts(tmp_path):
    """Float counts cannot be rebuilt exactly from corrected ones: they come back corrected (power 1, no dark
    frame), which is the data the reconstruction used, and the geometry and time axis are unchanged."""
    scan = point_scan(default_setup(n_positions=3, n_pixels=16, n_bins=64), [[0.0, 0.0, 0.25]])
    scan.background = np.full((16, 64), 0.25, np.float32)
    scan.power = np.array([1.0, 0.9, 1.2])
    back = read_ytal(write_ytal(tmp_path / "f.h5", scan))
    assert back.background is None and np.all(back.power == 1)
    assert np.array_equal(back.images, scan.corrected_images())
    assert np.array_equal(back.corrected_images(), scan.corrected_images())
    assert back.setup.window == scan.setup.window
    assert np.array_equal(back.setup.wall_pixels, scan.setup.wall_pixels)


def test_convert_reports_an_unusable_ytal_capture_in_one_line(tmp_path, capsys):
    src = tmp_path / "bad.h5"
    with h5py.File(src, "w") as h5:
        h5["H"] = np.zeros((8, 3), np.float32)
        h5["H_format"] = np.int64(9)
    assert _convert(str(src), str(tmp_path / "out.h5")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "H_format = '9' is not a format nlos-lab can read" in err
    with h5py.File(src, "r+") as h5:
        h5["H_format"][...] = 3
    assert _convert(str(src), str(tmp_path / "out.h5")) == 2
    assert "no laser_grid_xyz" in capsys.readouterr().err
    assert not (tmp_path / "out.h5").exists()
