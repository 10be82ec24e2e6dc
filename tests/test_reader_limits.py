"""Readers refuse what no instrument produces; kernels refuse offsets they cannot represent; saturation is told.

Each test builds a valid file, breaks one thing a colleague's file might have wrong, and checks the reader's
answer is one line of the project's own error type naming the item (never a traceback, never a crash).
"""

import os
import subprocess
import sys
import textwrap
import tracemalloc

import h5py
import numpy as np
import pytest

from nlos_lab.errors import InvalidParameterError, MalformedItemError, NlosLabError, ReconstructionError
from nlos_lab.geometry import TimeWindow, default_setup
from nlos_lab.io.benchfile import load_bench_description, write_bench_description
from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
from nlos_lab.saturation import REFUSE_SHARE, WARN_SHARE, saturated_share, saturation_report, saturation_warning
from nlos_lab.scan import CalibrationSpot
from nlos_lab.simulate import simulate_scan

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def scan():
    return simulate_scan("patch", setup=default_setup(n_positions=4, n_pixels=32, n_bins=128), seed=3)


@pytest.fixture()
def path(tmp_path, scan):
    return write_scan(tmp_path / "scan.h5", scan)


def _replace(path, item, value, attrs=None):
    with h5py.File(path, "r+") as h5:
        units = h5[item].attrs.get("units") if item in h5 else None
        if item in h5:
            del h5[item]
        h5[item] = value
        if units is not None:
            h5[item].attrs["units"] = units
        for k, v in (attrs or {}).items():
            h5[item].attrs[k] = v


def _one_line(err) -> str:
    text = str(err.value)
    assert "\n" not in text and text
    return text


# --- item 1: the crash, and the ranges ------------------------------------------------------------------------

def test_a_time_bin_no_instrument_has_is_refused_by_the_reader(path):
    """1e-22 s bins (the file that crashed the window kernel) are 10⁷ times finer than any camera's."""
    _replace(path, "/streak/time_bin", 1e-22)
    with pytest.raises(MalformedItemError) as err:
        read_scan(path)
    assert "/streak/time_bin" in _one_line(err) and "1e-15" in str(err.value)


@pytest.mark.parametrize("item, value, match", [
    ("/streak/time_bin", 2e-6, "/streak/time_bin"),
    ("/streak/time_start", 1.0, "/streak/time_start"),
    ("/geometry/camera_origin", np.array([0.0, 0.0, 1e9]), "/geometry/camera_origin"),
    ("/geometry/laser_origin", np.array([0.0, np.nan, 0.5]), "/geometry/laser_origin"),
    ("/geometry/laser_spots", np.full((4, 3), 500.0), "/geometry/laser_spots"),
    ("/calibration/jitter", np.array([0.0, 1.0, 0.0, 0.0]), r"/calibration/jitter\[1\]"),
])
def test_values_beyond_any_bench_are_refused_naming_the_item(path, item, value, match):
    _replace(path, item, value)
    with pytest.raises(MalformedItemError, match=match) as err:
        read_scan(path)
    _one_line(err)


def test_positions_must_match_the_data_actually_stored(path):
    """Laser spots declared for 6 positions while the images hold 4: refused, not silently misaligned."""
    _replace(path, "/geometry/laser_spots", np.zeros((6, 3)))
    with pytest.raises(MalformedItemError, match="expected \\(6, 32, T\\)"):
        read_scan(path)


def test_a_declared_size_with_no_data_is_refused_without_allocating_it(path):
    """A chunked dataset declaring 2·10⁸ laser spots but holding none must not be read (4.8 GB of fill)."""
    with h5py.File(path, "r+") as h5:
        del h5["geometry/laser_spots"]
        ds = h5["geometry"].create_dataset("laser_spots", shape=(4, 3), maxshape=(None, 3), chunks=(1024, 3),
                                                 dtype="f8")
        ds.attrs["units"] = "m"
        ds.resize((200_000_000, 3))
    tracemalloc.start()
    try:
        with pytest.raises(MalformedItemError) as err:
            read_scan(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "laser_spots" in _one_line(err)
    assert peak < 50e6


def test_acquired_positions_whose_images_were_never_stored_are_refused(tmp_path, scan):
    """A file marking positions acquired whose image chunks do not exist would read back as zeros."""
    from nlos_lab.io.scanfile import ScanWriter

    with ScanWriter.create(tmp_path / "s.h5", scan.setup, swmr=False) as w:
        w.write_position(0, scan.images[0])
    with h5py.File(tmp_path / "s.h5", "r+") as h5:
        h5["streak/acquired"][...] = True
    with pytest.raises(MalformedItemError, match="holds data for at most 1 positions"):
        read_scan(tmp_path / "s.h5")


def test_the_writer_refuses_a_setup_its_reader_would_refuse(tmp_path, scan):
    """A scan recorded into a file the reader then refuses would be lost: refused before the file exists."""
    from nlos_lab.errors import ScanFileError
    from nlos_lab.io.scanfile import ScanWriter

    setup = scan.setup.with_window(TimeWindow(scan.setup.time_start_s, 1e-22, scan.setup.n_bins))
    with pytest.raises(ScanFileError, match="time_bin_s = 1e-22") as err:
        ScanWriter.create(tmp_path / "never.h5", setup)
    _one_line(err)
    assert list(tmp_path.iterdir()) == []


def test_the_kernels_refuse_offsets_float32_cannot_hold(scan, each_kernel):
    """Bin offsets ~ path/(c·dt): with 1e-22 s bins they overflow float32 to Inf, whose floor is no index.
    The check before the kernel refuses them with one line (the streak kernels here, the paired one below)."""
    from nlos_lab.reconstruct.backprojection import Backprojector

    setup = scan.setup.with_window(TimeWindow(scan.setup.time_start_s, 1e-22, scan.setup.n_bins))
    grid = VoxelGrid.from_world_box([-0.02, -0.02, 0.2], [0.02, 0.02, 0.24], 0.01, axes=wall_frame(setup.wall_normal))
    bp = Backprojector(setup, grid)
    with pytest.raises(ReconstructionError, match="time bins") as err:
        bp.add_position(0, scan.corrected_image(0), 0.0)
    _one_line(err)
    assert not bp.heatmap.any()


def test_the_paired_kernel_refuses_offsets_float32_cannot_hold():
    from nlos_lab.geometry import Setup
    from nlos_lab.reconstruct.paired import PairedBackprojector

    spots = np.array([[0.0, 0.05, 0.0], [0.05, 0.0, 0.0]])
    setup = Setup(np.array([0.1, 0, 0.5]), np.array([-0.1, 0, 0.5]), spots, spots, np.array([0, 0, 1.0]),
                  TimeWindow(0.0, 1e-21, 64))
    grid = VoxelGrid.from_world_box([-0.02, -0.02, 0.2], [0.02, 0.02, 0.24], 0.01, axes=wall_frame(setup.wall_normal))
    bp = PairedBackprojector(setup, grid)
    with pytest.raises(ReconstructionError, match="time bins"):
        bp.add_positions([0, 1], [np.ones((1, 64), np.float32)] * 2, [0.0, 0.0])


@pytest.mark.slow
def test_the_crashing_file_no_longer_kills_the_process(tmp_path, scan):
    """The file that crashed the process with SIGSEGV, end to end in a child process: the reader refuses it
    (exit status 2, one line); a signal would show as a negative return code."""
    path = write_scan(tmp_path / "tiny.h5", scan)
    _replace(path, "/streak/time_bin", 1e-22)
    proc = subprocess.run([sys.executable, "-m", "nlos_lab", "reconstruct", str(path), "--out",
                           str(tmp_path / "r.h5"), "--preset", "fast", "--box", "-0.02", "0.02", "-0.02", "0.02",
                           "0.2", "0.24"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "/streak/time_bin" in proc.stderr


# --- item 3: wrongly typed or shaped items --------------------------------------------------------------------

@pytest.mark.parametrize("mutate, match", [
    (lambda h5: h5["streak"].attrs.__setitem__("fwhm_s", "15ps"), "fwhm_s = '15ps' is text"),
    (lambda h5: h5["streak"].attrs.__setitem__("fwhm_s", np.ones(3)), "fwhm_s has shape"),
    (lambda h5: h5.attrs.__setitem__("format_version", "abc"), "format_version"),
    (lambda h5: h5["calibration"].attrs.__setitem__("spot_pixel", "ten"), "spot_pixel = 'ten' is text"),
    (lambda h5: h5["calibration"].attrs.__delitem__("spot_counts"), "spot_counts is missing"),
])
def test_wrongly_typed_attributes_give_one_line(path, mutate, match):
    with h5py.File(path, "r+") as h5:
        mutate(h5)
    with pytest.raises(NlosLabError, match=match) as err:
        read_scan(path)
    _one_line(err)


@pytest.mark.parametrize("item, value, match", [
    ("/streak/time_bin", "2 ps", "holds text"),
    ("/streak/time_bin", np.array([2e-12, 2e-12]), "expected one number"),
    ("/streak/time_start", np.complex128(1e-9), "holds complex"),
    ("/streak/acquired", np.array([b"yes"] * 4), "expected booleans"),
    ("/calibration/power", np.array([1.0, 2.0]), "shape"),
    ("/geometry/wall_normal", np.zeros((3, 3)), "shape"),
])
@pytest.mark.slow
def test_wrongly_typed_datasets_give_one_line(path, item, value, match):
    _replace(path, item, value)
    with pytest.raises(MalformedItemError, match=match) as err:
        read_scan(path)
    _one_line(err)


# --- item 2: calibration spot out of range ---------------------------------------------------------------------

def test_a_calibration_spot_outside_the_pixel_line_is_refused(path):
    """A spot pixel past the last pixel cannot be masked: the spot's light would be backprojected."""
    with h5py.File(path, "r+") as h5:
        h5["calibration"].attrs["spot_pixel"] = 100000
    with pytest.raises(MalformedItemError, match="spot_pixel = 100000 is not a pixel"):
        read_scan(path)


# --- item 2: saturation ----------------------------------------------------------------------------------------

def test_saturated_share_counts_full_scale_bins_per_position():
    images = np.zeros((3, 4, 10), np.uint16)
    images[1, :, :5] = 65535              # half of position 1
    images[2, 0, 0] = 65535               # one bin of 40
    assert np.allclose(saturated_share(images), [0.0, 0.5, 1 / 40])
    assert float(saturated_share(images[1])) == 0.5


def test_a_fully_saturated_scan_is_refused(scan):
    """Every count at 65535: only lower bounds, a backprojection would still show a confident surface."""
    bright = simulate_scan("patch", setup=scan.setup, seed=3)
    bright.images[:] = 65535
    from nlos_lab.reconstruct.pipeline import reconstruct

    with pytest.raises(ReconstructionError, match="saturated") as err:
        reconstruct(bright, box=(-0.02, 0.02, -0.02, 0.02, 0.2, 0.24))
    _one_line(err)


def test_partly_saturated_scans_are_reported_in_summary_and_file(tmp_path, scan, capsys):
    """A saturated block of 8 bins is counted in its position only; then a third of one position's used
    pixels at full scale (8 % of all used bins): above the 1 % warning share, below refusal, so the CLI
    summary warns naming the position and the reconstruction file records the share overall and per position."""
    from nlos_lab.app.cli import main
    from nlos_lab.reconstruct.recfile import read_reconstruction

    part = simulate_scan("patch", setup=scan.setup, seed=3)
    usable = part.usable_pixels()
    cols = np.flatnonzero(usable)[:2]
    part.images[2][np.ix_(cols, np.arange(100, 104))] = 65535
    expect = 8 / (usable.sum() * part.setup.n_bins)
    report = saturation_report(part)
    assert report["per_position"][2] == pytest.approx(expect, abs=1e-6) and report["per_position"][0] == 0.0
    part.images[2][np.flatnonzero(usable)[:10], :] = 65535          # 10 of 30 usable pixels: a third
    write_scan(tmp_path / "sat.h5", part)
    code = main(["reconstruct", str(tmp_path / "sat.h5"), "--out", str(tmp_path / "r.h5"), "--preset", "fast",
                 "--box", "-0.02", "0.02", "-0.02", "0.02", "0.2", "0.24"])
    out = capsys.readouterr().out
    assert code == 0
    assert "warning:" in out and "saturated" in out and ": 2 " in out + " "
    sat = read_reconstruction(tmp_path / "r.h5").parameters["saturation"]
    share_2 = 10 / usable.sum()
    assert sat["per_position"][2] == pytest.approx(share_2, abs=1e-6)
    assert sat["share"] == pytest.approx(share_2 / 4, rel=1e-5)
    assert sat["positions_above_warning"] == [2]
    assert WARN_SHARE < sat["share"] < REFUSE_SHARE


def test_no_warning_for_an_unsaturated_scan(scan):
    report = saturation_report(scan)
    assert report["share"] == 0.0 and saturation_warning(report) is None


# --- bench descriptions ----------------------------------------------------------------------------------------

@pytest.fixture()
def bench_text(tmp_path):
    setup = default_setup(n_positions=1, n_pixels=8)
    path = write_bench_description(tmp_path / "bench.toml", setup, 5.5e-9,
                                   CalibrationSpot(2, 1, 3e-9, 100.0, (0.0, 0.1, 0.0)), 0.5)
    return path.read_text()


def test_a_written_bench_description_reads_back(tmp_path, bench_text):
    (tmp_path / "b.toml").write_text(bench_text)
    bench = load_bench_description(tmp_path / "b.toml")
    assert bench.calibration_spot.pixel == 2 and bench.time_origin_s == 5.5e-9 and bench.dark_counts_per_bin == 0.5


@pytest.mark.parametrize("old, new, match", [
    ("pixel = 2", "pixel = 100000", "pixel = 100000.0 is outside"),
    ("counts = 100.0", "counts = nan", "counts = nan"),
    ("time_origin_s = 5.5e-09", "time_origin_s = true", "time_origin_s = True must be a number"),
    ("fwhm_s = 1.5e-11", 'fwhm_s = "15ps"', "fwhm_s = '15ps' must be a number"),
    ("pixel = 2", "pixel = 2.5", "must be an integer"),
    ("laser_origin_m = [", 'laser_origin_m = ["0", ', "expected numbers"),
    ("time_origin_s = 5.5e-09", "time_origin_s = 1.0", "time_origin_s = 1.0 is outside"),
])
def test_bench_values_are_type_and_range_checked(tmp_path, bench_text, old, new, match):
    assert old in bench_text
    (tmp_path / "b.toml").write_text(bench_text.replace(old, new, 1))
    with pytest.raises(InvalidParameterError, match=match) as err:
        load_bench_description(tmp_path / "b.toml")
    _one_line(err)


def test_bench_path_with_a_nul_byte_is_one_line():
    with pytest.raises(InvalidParameterError, match="bench description"):
        load_bench_description("bench\x00.toml")


# --- the check in a child process, as CI runs it --------------------------------------------------------------

@pytest.mark.slow
def test_kernel_guard_in_a_child_process_survives_every_kernel(tmp_path):
    """The same refusal in a fresh interpreter for every kernel this CPU has: no signal, one line each."""
    code = textwrap.dedent("""
        import os
        from nlos_lab.geometry import TimeWindow, default_setup
        from nlos_lab.reconstruct.backprojection import Backprojector
        from nlos_lab.reconstruct.grid import VoxelGrid, wall_frame
        from nlos_lab.reconstruct.kernels.simd import avx512_available
        from nlos_lab.errors import ReconstructionError
        import numpy as np
        s = default_setup(n_positions=2, n_pixels=16, n_bins=64)
        for tb in (1e-22, 1e-30):
            s2 = s.with_window(TimeWindow(s.time_start_s, tb, 64))
            g = VoxelGrid.from_world_box([-0.02, -0.02, 0.2], [0.02, 0.02, 0.24], 0.01, axes=wall_frame(s.wall_normal))
            for k in (["gather", "window"] if avx512_available() else ["gather"]):
                os.environ["NLOS_KERNEL"] = k
                try:
                    Backprojector(s2, g).add_position(0, np.ones((16, 64), np.float32), 0.0)
                    print("accepted", k)
                except ReconstructionError as e:
                    print("refused", k)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "accepted" not in proc.stdout and proc.stdout.count("refused") >= 2


def test_writer_refuses_ground_truth_whose_per_position_values_do_not_match_the_positions(tmp_path):
    """A scan cut to fewer positions but keeping the simulation's 60 injected jitter values would be written
    and then refused by its own reader; the writer refuses it first and leaves no file."""
    from dataclasses import replace

    from nlos_lab.errors import ScanFileError
    from nlos_lab.scenes import make_scene

    scan = simulate_scan(make_scene("point"), setup=default_setup(n_positions=4, n_pixels=16), seed=1)
    assert scan.ground_truth is not None and scan.ground_truth.jitter_s is not None
    cut = replace(scan, setup=scan.setup.subset(positions=[0, 1]), images=scan.images[:2],
                  acquired=scan.acquired[:2], jitter_s=scan.jitter_s[:2], power=scan.power[:2])
    out = tmp_path / "cut.h5"
    with pytest.raises(ScanFileError, match=r"ground truth's jitter has shape \(4,\)"):
        write_scan(out, cut)
    assert not out.exists()
