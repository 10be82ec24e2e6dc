"""The reconstruction file (nlos-lab-reconstruction v1), PLY export and ``nlos-lab reconstruct``."""

import json

import h5py
import numpy as np
import pytest

from nlos_lab.app.cli_reconstruct import parse_args, run
from nlos_lab.errors import FormatError, MalformedItemError, MissingItemError, NotHDF5Error
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import write_scan
from nlos_lab.reconstruct import ReconParams, read_reconstruction, reconstruct, write_reconstruction
from nlos_lab.reconstruct.kernels.selection import selected_kernel
from nlos_lab.reconstruct.ply import read_ply, write_ply
from nlos_lab.reconstruct.testing.synthetic import point_scan

POINT = np.array([[0.005, -0.004, 0.25]])
BOX = ["-0.02", "0.02", "-0.02", "0.02", "0.23", "0.27"]


@pytest.fixture(scope="module")
def scan():
    """A point scatterer, 12 positions × 64 pixels (enough for a clean point; small for 2 cores)."""
    setup = default_setup(n_positions=12, n_pixels=64)
    setup, _ = fit_time_window(setup, POINT)
    return point_scan(setup, POINT, dtype=np.uint16)


@pytest.fixture(scope="module")
def scan_path(scan, tmp_path_factory):
    path = tmp_path_factory.mktemp("scan") / "point.h5"
    write_scan(path, scan)
    return path


@pytest.fixture(scope="module")
def recon(scan):
    return reconstruct(scan, ReconParams(voxel_size_m=0.004), box=[float(b) for b in BOX],
                       source_scan="point.h5")


def test_file_round_trip(recon, tmp_path):
    path = tmp_path / "r.h5"
    write_reconstruction(path, recon)
    back = read_reconstruction(path)
    np.testing.assert_allclose(back.heatmap, recon.heatmap.astype(np.float32))
    np.testing.assert_allclose(back.confidence, recon.confidence.astype(np.float32))
    np.testing.assert_array_equal(back.depth_map, recon.depth_map)
    np.testing.assert_array_equal(back.points, recon.points)
    np.testing.assert_allclose(back.grid.origin, recon.grid.origin)
    assert back.grid.shape == recon.grid.shape
    assert back.parameters["grid"]["shape"] == list(recon.grid.shape)
    assert back.timings["updates"] == recon.timings["updates"] > 0
    assert back.source_scan == "point.h5"
    with h5py.File(path) as f:
        assert f.attrs["format"] == "nlos-lab-reconstruction" and f.attrs["format_version"] == 1
        assert f["heatmap"].dtype == np.float32 and f["depth_map"].dtype == np.float64
        assert f["grid/voxel_size"].attrs["units"] == "m" and f["points"].attrs["units"] == "m"
        for key in ("backprojection_s", "total_s", "updates"):
            assert key in json.loads(f.attrs["timings"])


def test_reader_rejects_broken_files(recon, tmp_path):
    good = tmp_path / "good.h5"
    write_reconstruction(good, recon)
    not_h5 = tmp_path / "text.h5"
    not_h5.write_text("hello")
    with pytest.raises(NotHDF5Error):
        read_reconstruction(not_h5)
    cases = {
        "format": (lambda f: f.attrs.__setitem__("format", "nlos-lab-scan"), FormatError),
        "version": (lambda f: f.attrs.__setitem__("format_version", 2), FormatError),
        "missing": (lambda f: f.__delitem__("confidence"), MissingItemError),
        "units": (lambda f: f["points"].attrs.__setitem__("units", "mm"), MalformedItemError),
        "timings": (lambda f: f.attrs.__setitem__("timings", json.dumps({"total_s": 1.0})), MalformedItemError),
        "nan": (lambda f: f["heatmap"].__setitem__((0, 0, 0), np.nan), MalformedItemError),
        "shape": (lambda f: (f.__delitem__("depth_map"), f.create_dataset("depth_map", data=np.zeros((1, 1)))),
                  MalformedItemError),
    }
    for name, (damage, error) in cases.items():
        path = tmp_path / f"{name}.h5"
        path.write_bytes(good.read_bytes())
        with h5py.File(path, "r+") as f:
            damage(f)
            if name == "shape":
                f["depth_map"].attrs["units"] = "m"
        with pytest.raises(error):
            read_reconstruction(path)


def test_ply_round_trip(tmp_path):
    pts = np.array([[0.0, 0.1, 0.25], [-0.01, 0.02, 0.2612345]])
    write_ply(tmp_path / "p.ply", pts, [0.5, 1.0])
    back, conf = read_ply(tmp_path / "p.ply")
    np.testing.assert_allclose(back, pts, rtol=1e-6)
    np.testing.assert_allclose(conf, [0.5, 1.0])


def test_cli_reconstructs_a_point(scan_path, tmp_path, capsys):
    out = tmp_path / "recon.h5"
    code = run(parse_args([str(scan_path), "--out", str(out), "--voxel-size", "0.004", "--box", *BOX]))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "backprojection" in captured.out and "fine pass" in captured.err
    rec = read_reconstruction(out)
    assert rec.parameters["voxel_size_m"] == 0.004 and rec.parameters["box_m"] == [float(b) for b in BOX]
    # the file and the summary name the kernel that made the heatmap (machines differ: window or gather)
    assert rec.parameters["kernel"] == selected_kernel() and f"{selected_kernel()} kernel" in captured.out
    assert len(rec.points) > 0
    # the point's column: the surface point nearest the truth is within one voxel of it
    assert np.min(np.linalg.norm(rec.points - POINT, axis=1)) < 0.004 * np.sqrt(3)
    ply, _ = read_ply(tmp_path / "recon.ply")
    np.testing.assert_allclose(ply, rec.points, rtol=1e-6)


def test_cli_coarse_to_fine_without_box(scan_path, tmp_path, capsys):
    out = tmp_path / "auto.h5"
    assert run(parse_args([str(scan_path), "--out", str(out), "--preset", "fast"])) == 0
    rec = read_reconstruction(out)
    assert rec.parameters["coarse"]["object_voxels"] > 0 and "coarse_s" in rec.timings
    idx = rec.grid.world_to_voxel(POINT[0])
    assert np.all(idx >= 0) and np.all(idx <= np.array(rec.grid.shape) - 1)
    assert "coarse pass" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--preset", "ultra"], "unknown preset 'ultra'"),
    (["--voxel-size", "-0.002"], "voxel_size_m must be a positive number of metres (--voxel-size), got -0.002"),
    (["--voxel-size", "abc"], "--voxel-size must be a number"),
    (["--downsample", "0"], "pixel_factor must be a positive integer (--downsample), got 0"),
    (["--downsample", "1.5"], "pixel_factor must be a positive integer (--downsample), got 1.5"),
    (["--box", "-0.02", "0.02", "-0.02", "0.02", "1.5", "1.6"], "outside the time window's reach"),
    (["--box", "0.02", "-0.02", "-0.02", "0.02", "0.23", "0.27"], "box is empty along X (--box)"),
])
def test_cli_bad_input_one_line(scan_path, tmp_path, capsys, extra, message):
    code = run(parse_args([str(scan_path), "--out", str(tmp_path / "x.h5"), *extra]))
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("kind", ["missing", "not-hdf5"])
def test_cli_unreadable_scan(tmp_path, capsys, kind):
    path = tmp_path / "scan.h5"
    if kind == "not-hdf5":
        path.write_text("not a scan")
    code = run(parse_args([str(path), "--out", str(tmp_path / "x.h5")]))
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "cannot read the scan" in err[0], err


def test_cli_refuses_an_unknown_kernel_before_any_work(scan_path, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("NLOS_KERNEL", "fastest")
    out = tmp_path / "recon.h5"
    code = run(parse_args([str(scan_path), "--out", str(out), "--voxel-size", "0.004", "--box", *BOX]))
    err = capsys.readouterr().err
    assert code == 2 and "unknown backprojection kernel 'fastest'" in err and "Traceback" not in err
    assert not out.exists()
