"""PTU raster scans: read (image PTU, folder of per-point files), write, and refuse damaged files in one line.

The scans are written with ptufile from counts drawn here, so every expected value is known exactly.
"""

import numpy as np
import ptufile
import pytest
from confocal_lattice import blank_scan

from nlos_lab.app.cli import main
from nlos_lab.errors import InvalidParameterError, NlosLabError, ScanFileError
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.capture import load_capture
from nlos_lab.io.ptu import read_ptu_scan, time_origins_s, write_ptu_scan

BIN_S = 16e-12
SYNC_S = 1 / 80e6


def direct_histograms(t0_s, n_bins, rng, peak=400.0, dark=0.2):
    """Poisson histograms holding a Gaussian direct peak (σ 20 ps) at each ``t0_s`` on a dark floor."""
    centres = (np.arange(n_bins) + 0.5) * BIN_S
    expected = peak * np.exp(-0.5 * ((centres[None, :] - np.asarray(t0_s)[:, None]) / 20e-12) ** 2) + dark
    return rng.poisson(expected).astype(np.uint16)


@pytest.fixture
def raster(tmp_path):
    """A 3 × 4 raster PTU (pitch 5 mm, HydraHarp T3 records) whose direct peaks move across the wall."""
    rng = np.random.default_rng(4)
    t0 = 2e-9 + 1e-10 * rng.random(12)
    counts = direct_histograms(t0, 400, rng).reshape(3, 4, 400)
    path = tmp_path / "raster.ptu"
    ptufile.imwrite(path, counts, global_resolution=SYNC_S, tcspc_resolution=BIN_S,
                    record_type=ptufile.PtuRecordType.HydraHarp2T3, pixel_resolution=5000.0,
                    tags={"HW_InpChannels": 1})
    return path, counts, t0


def test_image_ptu_gives_grid_pitch_counts_and_direct_reflection_times(raster):
    """The header's 3 lines × 4 points of 5 mm become a raster centred on the wall's origin (line by line, each
    along x); each point's time origin is its direct peak (within one bin); with no cut and no window end the
    counts are the file's, bin for bin."""
    path, counts, t0 = raster
    scan = read_ptu_scan(path, direct_cut="none", max_depth_m=None)
    assert scan.is_paired and scan.images.shape == (12, 1, 400)
    np.testing.assert_array_equal(scan.images[:, 0, :], counts.reshape(12, 400))
    spots = scan.setup.laser_spots
    np.testing.assert_allclose(spots[:, 0], np.tile((np.arange(4) - 1.5) * 5e-3, 3), atol=1e-12)
    np.testing.assert_allclose(spots[:, 1], np.repeat((np.arange(3) - 1.0) * 5e-3, 4), atol=1e-12)
    assert np.all(spots[:, 2] == 0) and np.array_equal(scan.setup.wall_pixels, spots)
    assert np.max(np.abs(time_origins_s(scan) - t0)) < BIN_S
    # the reconstruction's path of the direct peak, c·(t − jitter) − r1 − r4, is zero: light at the wall
    path_m = C_M_PER_S * (t0 - scan.jitter_s) - scan.setup.r1() - scan.setup.r4()
    assert np.max(np.abs(path_m)) < C_M_PER_S * BIN_S


def test_load_capture_tells_a_ptu_by_content(raster, tmp_path):
    """A PTU named .h5 is still read as a PTU (the magic decides, not the name)."""
    path, counts, _ = raster
    renamed = tmp_path / "looks_like.h5"
    renamed.write_bytes(path.read_bytes())
    scan = load_capture(renamed, direct_cut="none")
    np.testing.assert_array_equal(scan.images, read_ptu_scan(path, direct_cut="none").images)


def test_overrides_replace_pitch_and_time_origin(raster):
    path, _, _ = raster
    scan = read_ptu_scan(path, pitch_m=0.02, time_origin=1.5e-9, direct_cut="none")
    assert np.ptp(scan.setup.laser_spots[:, 0]) == pytest.approx(3 * 0.02)
    np.testing.assert_allclose(time_origins_s(scan), 1.5e-9, atol=1e-18)


def test_auto_cut_drops_the_direct_reflection(raster):
    """The auto rule ends the cut after the direct peak: every kept bin is later than the latest peak."""
    path, _, t0 = raster
    scan = read_ptu_scan(path)
    assert scan.setup.time_start_s > t0.max()
    assert scan.setup.n_bins + round(scan.setup.time_start_s / BIN_S) == 400


def test_folder_of_point_files_in_name_order(tmp_path):
    """Per-point files named p1 … p6 (numbers compared as numbers) fill a 2 × 3 grid given by the caller."""
    rng = np.random.default_rng(5)
    t0 = np.linspace(2.0e-9, 2.2e-9, 6)
    hist = direct_histograms(t0, 300, rng)
    folder = tmp_path / "points"
    folder.mkdir()
    for i in range(6):
        ptufile.imwrite(folder / f"p{i + 1}.ptu", hist[i].reshape(1, 1, 300), global_resolution=SYNC_S,
                        tcspc_resolution=BIN_S, record_type=ptufile.PtuRecordType.GenericT3,
                        pixel_resolution=8000.0, tags={"HW_InpChannels": 1})
    with pytest.raises(NlosLabError, match="give the grid"):
        read_ptu_scan(folder)
    scan = read_ptu_scan(folder, grid=(2, 3), n_bins=300, direct_cut="none", max_depth_m=None)
    np.testing.assert_array_equal(scan.images[:, 0, :], hist)
    assert np.ptp(scan.setup.laser_spots[:, 0]) == pytest.approx(2 * 8e-3)
    assert np.max(np.abs(time_origins_s(scan) - t0)) < BIN_S


def test_write_then_read_returns_the_same_scan(tmp_path):
    """A confocal scan on a 4 × 3 lattice (offsets and a partial acquisition) comes back with the same counts,
    lattice, time axis, offsets and origins."""
    rng = np.random.default_rng(6)
    xs, ys = np.meshgrid(np.linspace(-0.15, 0.15, 4), np.linspace(-0.1, 0.1, 3))
    spots = np.stack([xs.ravel() + 0.02, ys.ravel() - 0.01, np.zeros(12)], axis=1)   # raster order, off centre
    scan = blank_scan(spots, n_bins=64)
    scan.images[:] = rng.poisson(5.0, scan.images.shape)
    scan.jitter_s[:] = rng.normal(0, 2e-11, 12)
    scan.acquired[7] = False
    scan.images[7] = 0
    out = write_ptu_scan(tmp_path / "scan.ptu", scan)
    back = read_ptu_scan(out)
    np.testing.assert_array_equal(back.images, scan.images)
    np.testing.assert_allclose(back.setup.laser_spots, spots, atol=1e-12)
    assert back.setup.window == scan.setup.window
    np.testing.assert_array_equal(back.jitter_s, scan.jitter_s)
    np.testing.assert_array_equal(back.acquired, scan.acquired)
    np.testing.assert_array_equal(back.setup.laser_origin, scan.setup.laser_origin)
    np.testing.assert_array_equal(back.setup.camera_origin, scan.setup.camera_origin)
    with ptufile.PtuFile(out) as f:
        assert f.record_type == ptufile.PtuRecordType.GenericT3


def test_write_refuses_what_a_raster_ptu_cannot_hold(tmp_path):
    scan = blank_scan(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.013, 0.0]]))
    with pytest.raises(InvalidParameterError, match="lattice|pitch"):
        write_ptu_scan(tmp_path / "a.ptu", scan)
    ok = blank_scan(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]))
    ok.images[:] = 0.5
    with pytest.raises(InvalidParameterError, match="whole numbers"):
        write_ptu_scan(tmp_path / "b.ptu", ok)


def _damaged(tmp_path, raster_path):
    data = raster_path.read_bytes()
    with ptufile.PtuFile(raster_path) as f:
        offset = f.record_offset
    files = {"cut at 50 %": data[:len(data) // 2], "cut at 10 bytes": data[:10]}
    garbage = bytearray(data)
    middle = offset + (len(data) - offset) // 2
    garbage[middle:middle + 400] = np.random.default_rng(7).integers(0, 256, 400, dtype=np.uint8).tobytes()
    files["garbage records"] = bytes(garbage)
    out = {}
    for name, content in files.items():
        path = tmp_path / (name.replace(" ", "_").replace("%", "pc") + ".ptu")
        path.write_bytes(content)
        out[name] = path
    return out


def test_truncated_and_garbage_ptu_are_refused_in_one_line(tmp_path, raster, capsys):
    """Each damaged file is refused by the reader with an error naming the file, and by `nlos-lab convert`
    with exit status 2 and one line on stderr; nothing is written."""
    for name, path in _damaged(tmp_path, raster[0]).items():
        with pytest.raises(ScanFileError) as info:
            read_ptu_scan(path, time_origin=2e-9)
        assert str(path) in str(info.value) and "\n" not in str(info.value), name
        out = tmp_path / f"{path.stem}.h5"
        assert main(["convert", str(path), str(out), "--time-origin", "2e-9"]) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err, (name, err)
        assert not out.exists()


def test_convert_ptu_to_scan_file_and_back(tmp_path, raster, capsys):
    path, counts, _ = raster
    h5 = tmp_path / "scan.h5"
    assert main(["convert", str(path), str(h5), "--direct-cut", "none", "--max-depth", "none"]) == 0
    ptu = tmp_path / "again.ptu"
    assert main(["convert", str(h5), str(ptu)]) == 0
    back = read_ptu_scan(ptu)
    np.testing.assert_array_equal(back.images[:, 0, :], counts.reshape(12, 400))
    assert main(["convert", str(h5), str(tmp_path / "x.h5"), "--pitch", "0.01"]) == 2
    assert "PTU input only" in capsys.readouterr().err
