"""Captures of the field's public MATLAB releases (Stanford LCT, Stanford f-k, phasor-field) read as paired scans.

The synthetic files are written the way the releases store them (MATLAB 5.0 through scipy.io.savemat;
MATLAB 7.3 as HDF5 behind MATLAB's 512-byte user block, arrays with their axes reversed and a MATLAB_class
attribute), with one point scatterer whose light is put in the bin of its round trip. The physics checked:
after the import, each measurement's peak, corrected by its time offset (t − jitter), is the full path
laser origin → wall spot → scatterer → wall spot → sensor origin, for the file's own time convention
(pre-rectified LCT times, the f-k release's raw times plus its per-point time of flight, the phasor-field
layout's full-path times in metres). The shared captures are read from ../shared/data/ and must be there.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from nlos_lab.app.cli import main
from nlos_lab.errors import (
    FormatError,
    InvalidParameterError,
    MalformedItemError,
    MissingItemError,
    NotHDF5Error,
    ScanFileError,
)
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.capture import add_direct_cut_argument, load_capture
from nlos_lab.io.matcapture import parse_direct_cut, read_mat_capture
from nlos_lab.io.scanfile import read_scan
from nlos_lab.io.ytal import capture_format

SHARED = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data").resolve()
CAPTURES = ("data_dot_chart_40cm.mat", "data_resolution_chart_40cm.mat")


# --- writing synthetic files in the releases' containers -----------------------------------------------------

def write_v5(path, variables: dict):
    scipy.io.savemat(path, variables, do_compression=True)
    return path


def write_v73(path, variables: dict):
    """A MATLAB 7.3 MAT-file: HDF5 with a 512-byte user block holding MATLAB's header text; each array stored
    with its axes reversed (MATLAB is column-major) and its MATLAB_class."""
    with h5py.File(path, "w", userblock_size=512) as h5:
        for name, value in variables.items():
            arr = np.atleast_2d(np.asarray(value))
            ds = h5.create_dataset(name, data=arr.T)
            ds.attrs["MATLAB_class"] = np.bytes_({"f": "double", "u": "uint16", "i": "int32"}[arr.dtype.kind])
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(header.ljust(116) + b"\0" * 8 + b"\x00\x02IM")
    return path


WRITERS = {"v5": write_v5, "v7.3": write_v73}


def _paths_m(scan, scatterer) -> tuple[np.ndarray, np.ndarray]:
    """Per measurement: the path (m) the scan's time axis puts at each transient's peak (t − jitter), and the
    full path of the scatterer's light through the scan's own geometry."""
    s = scan.setup
    peak = np.argmax(scan.images[:, 0, :], axis=1)
    seen = (s.time_start_s + (peak + 0.5) * s.time_bin_s - scan.jitter_s) * C_M_PER_S
    d = np.linalg.norm(s.laser_spots - scatterer, axis=1) + np.linalg.norm(s.wall_pixels - scatterer, axis=1)
    truth = np.linalg.norm(s.laser_spots - s.laser_origin, axis=1) + d + \
        np.linalg.norm(s.wall_pixels - s.camera_origin, axis=1)
    return seen, truth


# --- Stanford LCT -------------------------------------------------------------------------------------------------

LCT_BIN = 4e-12
SCATTERER = np.array([0.03, -0.05, 0.15])


def lct_lattice(width, nx, ny):
    """The documented mapping: rect_data(i, j) sits at x = +w … −w along i, y = +w … −w along j, z = 0."""
    x = np.linspace(width, -width, nx)
    y = np.linspace(width, -width, ny)
    return x, y


def lct_rect(nx=5, ny=4, t=800, width=0.2, direct=0.0, bin_s=LCT_BIN, dtype=np.uint16):
    """Pre-rectified confocal transients: light of the scatterer in the bin of 2·|spot − scatterer| / c, and
    (``direct`` > 0) a direct reflection decaying from bin 0."""
    x, y = lct_lattice(width, nx, ny)
    rect = np.zeros((nx, ny, t))
    if direct:
        rect += np.round(direct * np.exp(-np.arange(t) / 12.0))
    for i in range(nx):
        for j in range(ny):
            d = np.linalg.norm(np.array([x[i], y[j], 0.0]) - SCATTERER)
            rect[i, j, int(2 * d / C_M_PER_S / bin_s)] += 500
    return rect.astype(dtype)


@pytest.mark.parametrize("version", sorted(WRITERS))
def test_lct_capture_gives_the_release_lattice_and_round_trip_times(tmp_path, version):
    """Each spot of rect_data(i, j) is the lattice point of the documented mapping, sensor spot = laser spot
    (confocal), the bin is 4 ps, and each peak lands at the scatterer's full path (the file's times exclude
    r1 + r4, the jitter puts them back)."""
    rect = lct_rect()
    path = WRITERS[version](tmp_path / "lct.mat", {"rect_data": rect, "width": 0.2})
    assert capture_format(path) == "stanford-lct"
    scan = load_capture(path, direct_cut="none")
    assert scan.is_paired and scan.images.shape == (20, 1, 800)
    assert scan.images.dtype == np.uint16 and np.array_equal(scan.images[:, 0, :], rect.reshape(20, 800))
    x, y = lct_lattice(0.2, 5, 4)
    for i in range(5):
        for j in range(4):
            assert np.allclose(scan.setup.laser_spots[i * 4 + j], (x[i], y[j], 0.0))
    assert np.array_equal(scan.setup.laser_spots, scan.setup.wall_pixels)
    assert scan.setup.time_bin_s == pytest.approx(LCT_BIN) and scan.setup.time_start_s == 0.0
    seen, truth = _paths_m(scan, SCATTERER)
    assert np.all(np.abs(seen - truth) <= LCT_BIN * C_M_PER_S)


def test_lct_bin_width_from_the_file_when_it_holds_one(tmp_path):
    rect = lct_rect(bin_s=8e-12)
    scan = load_capture(write_v5(tmp_path / "b.mat", {"rect_data": rect, "width": 0.2, "bin_resolution": 8e-12}),
                        direct_cut="none")
    assert scan.setup.time_bin_s == pytest.approx(8e-12)
    seen, truth = _paths_m(scan, SCATTERER)
    assert np.all(np.abs(seen - truth) <= 8e-12 * C_M_PER_S)


def test_direct_reflection_is_dropped_by_the_auto_rule_and_the_return_kept(tmp_path):
    """The auto rule cuts between the direct decay and the scatterer's return: the window starts at the cut
    (time_start = cut · bin), the kept counts are the file's own, every return peak is kept."""
    rect = lct_rect(direct=2000.0)
    path = write_v5(tmp_path / "d.mat", {"rect_data": rect, "width": 0.2})
    scan = load_capture(path)
    cut = round(scan.setup.time_start_s / LCT_BIN)
    first_return = min(int(2 * np.linalg.norm(np.array([*p[:2], 0.0]) - SCATTERER) / C_M_PER_S / LCT_BIN)
                       for p in scan.setup.laser_spots)
    assert 12 * 3 < cut <= first_return          # past three decay lengths, not past the first return bin
    assert np.array_equal(scan.images[:, 0, :], rect.reshape(20, -1)[:, cut:])
    seen, truth = _paths_m(scan, SCATTERER)
    assert np.all(np.abs(seen - truth) <= LCT_BIN * C_M_PER_S)
    note = scan.events[scan.events["kind"] == b"note"]["reason"][0].decode()
    assert f"first {cut} of 800 bins" in note and "auto" in note
    fixed = load_capture(path, direct_cut=30)
    assert round(fixed.setup.time_start_s / LCT_BIN) == 30 and fixed.images.shape[2] == 770
    whole = load_capture(path, direct_cut="none")
    assert whole.setup.time_start_s == 0.0 and whole.images.shape[2] == 800
    with pytest.raises(InvalidParameterError, match="every one of the 800 time bins"):
        load_capture(path, direct_cut=800)


def test_direct_cut_text_and_argument():
    assert parse_direct_cut("auto") == "auto" and parse_direct_cut(" None ") == "none"
    assert parse_direct_cut("600") == 600 and parse_direct_cut(0) == 0
    for bad in ("-3", "6e2", "sometimes", "", True):
        with pytest.raises(InvalidParameterError) as err:
            parse_direct_cut(bad)
        assert "\n" not in str(err.value)
    import argparse

    parser = argparse.ArgumentParser()
    add_direct_cut_argument(parser)
    assert parser.parse_args([]).direct_cut == "auto"
    assert parser.parse_args(["--direct-cut", "600"]).direct_cut == 600
    with pytest.raises(SystemExit):
        parser.parse_args(["--direct-cut", "lots"])


# --- Stanford f-k -------------------------------------------------------------------------------------------------

FK_BIN = 32e-12


def fk_meas(ny=4, nx=5, t=512, width=1.0, direct=0.0):
    """Raw f-k transients: bin of tofgrid_i + 2·|spot − scatterer| / c, spots on the documented lattice
    (meas(i, j): y = +w … −w along i, x = −w … +w along j), tofgrid (ps) different for every point."""
    y = np.linspace(width, -width, ny)
    x = np.linspace(-width, width, nx)
    tof_ps = 1500.0 + 37.0 * np.arange(ny * nx).reshape(ny, nx)
    meas = np.zeros((ny, nx, t))
    scatterer = np.array([0.2, 0.1, 0.8])
    for i in range(ny):
        for j in range(nx):
            d = np.linalg.norm(np.array([x[j], y[i], 0.0]) - scatterer)
            meas[i, j, int((tof_ps[i, j] * 1e-12 + 2 * d / C_M_PER_S) / FK_BIN)] = 50.0
            if direct:       # the wall's own reflection, from the bin in which this point's light reaches it
                k0 = int(tof_ps[i, j] * 1e-12 / FK_BIN)
                meas[i, j, k0:] += np.round(direct * np.exp(-np.arange(t - k0) / 6.0))
    return meas, tof_ps, (x, y), scatterer


@pytest.mark.parametrize("version", sorted(WRITERS))
def test_fk_capture_reads_its_time_of_flight_from_tof_mat_beside_it(tmp_path, version):
    """meas in one file, tofgrid in tof.mat beside it (the release's layout): the raw times minus each point's
    time of flight are the rectified ones, exactly (no whole-bin rounding)."""
    meas, tof_ps, (x, y), scatterer = fk_meas()
    path = WRITERS[version](tmp_path / "meas_10min.mat", {"meas": meas})
    with pytest.raises(MissingItemError, match="no tof.mat beside it"):
        load_capture(path)
    WRITERS[version](tmp_path / "tof.mat", {"tofgrid": tof_ps})
    assert capture_format(path) == "stanford-fk"
    scan = load_capture(path, direct_cut="none")
    assert scan.images.shape == (20, 1, 512) and scan.setup.time_bin_s == pytest.approx(FK_BIN)
    for i in range(4):
        for j in range(5):
            assert np.allclose(scan.setup.laser_spots[i * 5 + j], (x[j], y[i], 0.0))
    seen, truth = _paths_m(scan, scatterer)
    assert np.all(np.abs(seen - truth) <= FK_BIN * C_M_PER_S)
    with pytest.raises(FormatError, match="calibration file"):
        load_capture(tmp_path / "tof.mat")


def test_auto_cut_follows_each_points_own_wall_arrival(tmp_path):
    """With a different time of flight per point the direct reflections arrive in different file bins: the
    auto rule sums them aligned on their wall arrival and cuts one common bin that drops the earliest
    point's direct decay and keeps every point's return."""
    meas, tof_ps, (x, y), scatterer = fk_meas(direct=3000.0)
    scan = load_capture(write_v5(tmp_path / "fk.mat", {"meas": meas, "tofgrid": tof_ps}))
    cut = round(scan.setup.time_start_s / FK_BIN)
    first_wall = int(tof_ps.min() * 1e-12 / FK_BIN)
    returns = [int((tof_ps[i, j] * 1e-12 + 2 * np.linalg.norm(np.array([x[j], y[i], 0.0]) - scatterer) / C_M_PER_S)
                   / FK_BIN) for i in range(len(y)) for j in range(len(x))]
    assert first_wall + 3 * 6 < cut <= min(returns)
    assert np.array_equal(scan.images[:, 0, :], meas.reshape(len(returns), -1)[:, cut:])


def test_fk_non_planar_wall_points_keep_their_distances_and_the_hardware(tmp_path):
    """pos (relative to the scanning hardware) becomes wall points of the world frame by a rigid motion: the
    points keep their mutual distances and their distance to the hardware, which is the origin of the paths."""
    meas, tof_ps, _, _ = fk_meas(ny=3, nx=3)
    gy, gx = np.meshgrid(np.linspace(0.3, -0.3, 3), np.linspace(-0.3, 0.3, 3), indexing="ij")
    pos = np.stack([gx, gy, 1.2 + 0.1 * gx + 0.02 * gx * gy], axis=-1)       # a tilted, slightly bent screen
    path = write_v5(tmp_path / "np.mat", {"meas": meas, "tofgrid": tof_ps, "pos": pos})
    scan = load_capture(path, direct_cut="none")
    spots = scan.setup.laser_spots
    flat = pos.reshape(-1, 3)
    assert np.allclose(np.linalg.norm(spots[:, None] - spots[None], axis=2),
                       np.linalg.norm(flat[:, None] - flat[None], axis=2))
    assert np.allclose(np.linalg.norm(spots - scan.setup.laser_origin, axis=1), np.linalg.norm(flat, axis=1))
    assert abs(spots[:, 2]).max() < 0.05 and scan.setup.laser_origin[2] > 1.0     # wall near z = 0, hardware +z
    r = np.linalg.norm(flat, axis=1)
    assert np.allclose(scan.jitter_s, tof_ps.reshape(-1) * 1e-12 - 2 * r / C_M_PER_S)


# --- phasor-field / Z-NLOS layout ---------------------------------------------------------------------------------

def phasor_file(writer, path, *, five_d: bool, grid_first: bool):
    sx, sy, t, delta = 4, 3, 1024, 0.004
    gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, sx), np.linspace(-0.4, 0.4, sy), indexing="ij")
    grid = np.stack([gx, gy, np.zeros_like(gx)], axis=-1)         # (sx, sy, 3)
    laser_pos, camera_pos = np.array([-0.3, 0.2, 1.0]), np.array([0.4, -0.1, 1.2])
    scatterer = np.array([0.1, 0.05, 0.5])
    t0 = 2.0
    data = np.zeros((sx, sy, t))
    for a in range(sx):
        for b in range(sy):
            w = grid[a, b]
            full = np.linalg.norm(w - laser_pos) + 2 * np.linalg.norm(w - scatterer) + np.linalg.norm(w - camera_pos)
            data[a, b, int((full - t0) / delta)] = 7.0
    if five_d:        # (sx, sy, bounces, t, colours): the light split over two bounce orders and one colour
        data = np.stack([0.5 * data, 0.5 * data], axis=2)[..., None]
    stored = np.transpose(grid, (2, 1, 0)) if grid_first else grid
    writer(path, {"data": data, "cameraGridPositions": stored, "laserGridPositions": stored,
                  "cameraPosition": camera_pos, "laserPosition": laser_pos, "deltaT": delta, "t0": t0,
                  "isConfocal": 1.0})
    return path, grid.reshape(-1, 3), scatterer, delta / C_M_PER_S


@pytest.mark.parametrize("version,five_d,grid_first", [("v5", False, False), ("v7.3", True, True)])
def test_phasor_layout_times_include_the_whole_path(tmp_path, version, five_d, grid_first):
    """deltaT and t0 are metres of path from the laser's and camera's origins: no offset is added (jitter 0),
    the grids give the spots in the data's order, bounces and colours add up."""
    path, spots, scatterer, bin_s = phasor_file(WRITERS[version], tmp_path / "p.mat", five_d=five_d,
                                                grid_first=grid_first)
    assert capture_format(path) == "phasor-field"
    scan = load_capture(path, direct_cut="none")
    assert np.allclose(scan.setup.wall_pixels, spots) and np.allclose(scan.setup.laser_spots, spots)
    assert np.all(scan.jitter_s == 0) and scan.setup.time_bin_s == pytest.approx(bin_s)
    assert scan.setup.time_start_s == pytest.approx(2.0 / C_M_PER_S)
    seen, truth = _paths_m(scan, scatterer)
    assert np.all(np.abs(seen - truth) <= bin_s * C_M_PER_S)


# --- refusals -------------------------------------------------------------------------------------------------------

def _refused(error, match, path, **kw):
    with pytest.raises(error, match=match) as err:
        load_capture(path, **kw)
    assert "\n" not in str(err.value)
    return str(err.value)


def test_malformed_mat_files_are_refused_in_one_line(tmp_path):
    rect = lct_rect()
    _refused(MissingItemError, "no width", write_v5(tmp_path / "a.mat", {"rect_data": rect}))
    _refused(MalformedItemError, "rect_data .*expected 3 dimensions",
             write_v5(tmp_path / "b.mat", {"rect_data": rect[:, :, 0], "width": 0.2}))
    _refused(MalformedItemError, r"width \(m\) = -0.2",
             write_v5(tmp_path / "c.mat", {"rect_data": rect, "width": -0.2}))
    nan = rect.astype(float)
    nan[1, 2, 3] = np.nan
    _refused(MalformedItemError, r"non-finite .* rect_data\(2,3,4\)",
             write_v5(tmp_path / "d.mat", {"rect_data": nan, "width": 0.2}))
    _refused(MalformedItemError, r"non-finite .* rect_data\(2,3,4\)",
             write_v73(tmp_path / "d73.mat", {"rect_data": nan, "width": 0.2}))
    _refused(MalformedItemError, "width .*text",
             write_v5(tmp_path / "e.mat", {"rect_data": rect, "width": "0.2 m"}))
    _refused(FormatError, "none of the captures nlos-lab reads",
             write_v5(tmp_path / "f.mat", {"image": np.ones((3, 3)), "notes": "hello"}))
    _refused(FormatError, "none of the captures nlos-lab reads",
             write_v73(tmp_path / "f73.mat", {"image": np.ones((3, 3))}))
    whole = write_v5(tmp_path / "g.mat", {"rect_data": lct_rect(nx=16, ny=16, t=2000), "width": 0.2})
    data = whole.read_bytes()
    for size in (len(data) // 2, 100):       # cut inside the data, and inside the 128-byte header
        (tmp_path / "h.mat").write_bytes(data[:size])
        _refused(ScanFileError, "damaged or truncated", tmp_path / "h.mat")
    _refused(FormatError, "save one frame", write_v5(tmp_path / "video.mat", {"meas": np.zeros((2, 3, 3, 8))}))
    path, *_ = phasor_file(write_v5, tmp_path / "p.mat", five_d=False, grid_first=False)
    variables = {k: v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__") and k != "deltaT"}
    _refused(MissingItemError, "deltaT is missing", write_v5(tmp_path / "p2.mat", variables))
    (tmp_path / "notes.mat").write_text("rect_data = zeros(64, 64, 2048); width = 0.2\n")
    _refused(NotHDF5Error, "not an HDF5 file nor a MATLAB 5.0 MAT-file", tmp_path / "notes.mat")


# --- the shared captures --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=CAPTURES)
def shared(request):
    path = SHARED / request.param
    assert path.is_file(), f"the shared capture {path} is missing (see /work/shared/data/README.md)"
    return path, load_capture(path), load_capture(path, direct_cut="none")


@pytest.mark.slow
def test_shared_captures_load_on_the_release_lattice_with_the_direct_reflection_cut(shared):
    """64 × 64 confocal spots over ±0.2 m on the wall z = 0, 4 ps bins; the auto cut lies between the
    direct decay and the chart's return, and the return's peak is 0.40–0.44 m from the wall (half the
    round trip of the light from the wall to the chart and back)."""
    path, scan, whole = shared
    s = scan.setup
    assert scan.is_paired and s.n_positions == 4096
    for axis in (0, 1):
        values = np.unique(np.round(s.laser_spots[:, axis], 9))
        assert len(values) == 64 and values[0] == pytest.approx(-0.2) and values[-1] == pytest.approx(0.2)
        assert np.allclose(np.diff(values), 0.4 / 63)
    assert np.all(s.laser_spots[:, 2] == 0) and np.array_equal(s.laser_spots, s.wall_pixels)
    assert s.time_bin_s == pytest.approx(4e-12)
    cut = round(s.time_start_s / s.time_bin_s)
    assert 600 <= cut <= 680
    assert np.array_equal(scan.images, whole.images[:, :, cut:])           # dropped, not altered
    summed = scan.images[:, 0, :].sum(axis=0, dtype=np.float64)
    k = int(np.argmax(summed))
    wall = scan.jitter_s + (np.linalg.norm(s.laser_spots - s.laser_origin, axis=1)
                            + np.linalg.norm(s.wall_pixels - s.camera_origin, axis=1)) / C_M_PER_S
    half_trip = (s.time_start_s + (k + 0.5) * s.time_bin_s - wall.mean()) * C_M_PER_S / 2
    assert 0.40 <= half_trip <= 0.44
    # the whole rise of the return is kept: before the cut the sum sits at the floor the decay reached
    full = whole.images[:, 0, :].sum(axis=0, dtype=np.float64)
    floor = full[cut:cut + k].min()
    assert full[cut - 8:cut].mean() < floor + 0.1 * (summed[k] - floor)
    rise = cut + int(np.argmax(full[cut:] > floor + 0.1 * (summed[k] - floor)))
    assert rise > cut + 2


@pytest.mark.slow
def test_convert_writes_a_shared_capture_as_a_scan_file_that_reads_back_equal(tmp_path, capsys):
    src = SHARED / CAPTURES[0]
    assert src.is_file(), f"the shared capture {src} is missing"
    out = tmp_path / "out.h5"
    assert main(["convert", str(src), str(out), "--direct-cut", "620"]) == 0
    assert "stanford-lct" in capsys.readouterr().out
    back, scan = read_scan(out), read_mat_capture(src, direct_cut=620)
    assert back.is_paired and np.array_equal(back.images, scan.images) and back.images.dtype == np.uint16
    assert np.allclose(back.setup.laser_spots, scan.setup.laser_spots)
    assert np.allclose(back.setup.wall_pixels, scan.setup.wall_pixels)
    assert np.allclose(back.jitter_s, scan.jitter_s, rtol=0, atol=1e-18)
    assert back.setup.time_start_s == pytest.approx(620 * 4e-12) and back.setup.n_bins == 2048 - 620
    assert b"first 620 of 2048 bins" in back.events["reason"][0]
    with pytest.raises(SystemExit) as bad:
        main(["convert", str(src), str(tmp_path / "other.h5"), "--direct-cut", "sideways"])
    assert bad.value.code == 2 and "--direct-cut" in capsys.readouterr().err
    assert not (tmp_path / "other.h5").exists()
