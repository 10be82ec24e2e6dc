"""Command-line values that used to end in a traceback, a stray file or a silently wrong result are refused
up front with one line naming the option, the value and what is allowed (or, for a partial scan, reported)."""

import os

import numpy as np
import pytest

from nlos_lab.app.cli import main
from nlos_lab.app.cli_reconstruct import parse_args, run
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.reconstruct import read_reconstruction
from nlos_lab.reconstruct.testing.synthetic import point_scan

POINT = np.array([[0.005, -0.004, 0.25]])
BOX = ["-0.02", "0.02", "-0.02", "0.02", "0.23", "0.27"]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


# --- seeds -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", ["-1", str(2**64), "1e3"])
@pytest.mark.parametrize("command", ["simulate", "scan", "demo", "sim-devices"])
def test_a_seed_out_of_range_is_refused_before_anything_is_created(tmp_path, capsys, command, seed):
    """Seeds are non-negative and recorded as 64-bit integers: anything else is refused by the parser,
    before a scan file, demo folder or device server exists."""
    out = tmp_path / "x.h5"
    argv = {"simulate": ["simulate", "--scene", "point", "--out", str(out)],
            "scan": ["scan", "--protocol", "preview", "--sim", "--out", str(out)],
            "demo": ["demo", "--out", str(tmp_path / "demo"), "--protocol", "preview"],
            "sim-devices": ["sim-devices", "--duration-s", "0"]}[command]
    with pytest.raises(SystemExit) as info:
        main([*argv, "--seed", seed])
    assert info.value.code == 2
    line = _one_error_line(capsys)
    assert "argument --seed: must be an integer from 0 to 9223372036854775807" in line and repr(seed) in line
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
def test_the_largest_seed_is_accepted_and_recorded(tmp_path):
    out = tmp_path / "s.h5"
    assert main(["simulate", "--scene", "point", "--positions", "1", "--out", str(out), "--seed", str(2**63 - 1)]) == 0
    assert f"seed = {2**63 - 1}" in read_scan(out).protocol


# --- simulate's memory ---------------------------------------------------------------------------------------
def test_simulate_refuses_positions_whose_images_exceed_the_memory(tmp_path, capsys, monkeypatch):
    """100 000 positions of 672 x 512 16-bit counts are 68.8 GB: with 8 GB available, refused with the
    estimate and the number that fits, before rendering."""
    import nlos_lab.io.system_memory as system_memory

    monkeypatch.setattr(system_memory, "available_bytes", lambda: 8_000_000_000)
    out = tmp_path / "big.h5"
    assert main(["simulate", "--scene", "point", "--positions", "100000", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "--positions 100000 needs about 69.13 GB of memory" in line and "8.00 GB available" in line
    assert "at most 11168 positions fit here" in line          # (8e9 - 300 MiB) // (2 * 672 * 512)
    assert not out.exists()


def test_simulate_refuses_an_absurd_number_of_positions_on_this_machine(tmp_path, capsys):
    out = tmp_path / "big.h5"
    assert main(["simulate", "--scene", "point", "--positions", str(10**9), "--out", str(out)]) == 2
    assert "of memory" in _one_error_line(capsys) and not out.exists()


# --- reconstruct ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def point_scan_path(tmp_path_factory):
    """A point scatterer, 12 positions x 64 pixels x 512 bins."""
    setup, _ = fit_time_window(default_setup(n_positions=12, n_pixels=64), POINT)
    path = tmp_path_factory.mktemp("point") / "point.h5"
    write_scan(path, point_scan(setup, POINT, dtype=np.uint16))
    return path


@pytest.mark.parametrize("extra, message", [
    (["--downsample", "1000"], "downsampling by 1000 (--downsample) leaves 0 time bins of 512 and 0 pixel groups "
                               "of 64; a reconstruction needs at least 32 time bins and 8 pixel groups: at most 8 for "
                               "this scan"),
    (["--downsample", "9"], "at most 8 for this scan"),
    (["--box", "-0.02", "0.02", "-0.02", "0.02", "-0.1", "0.05"],
     "box Z0 = -0.1 m (--box) is at or behind the relay wall"),
    (["--box", "-0.02", "0.02", "-0.02", "0.02", "0", "0.05"], "box Z0 = 0.0 m (--box) is at or behind the relay wall"),
])
def test_reconstruct_refuses_settings_that_cannot_give_a_true_surface(point_scan_path, tmp_path, capsys, extra,
                                                                      message):
    out = tmp_path / "r.h5"
    assert run(parse_args([str(point_scan_path), "--out", str(out), *extra])) == 2
    assert message in _one_error_line(capsys)
    assert not out.exists()


def test_reconstruct_checks_the_output_folder_before_reading_the_scan(point_scan_path, tmp_path, capsys):
    out = tmp_path / "missing" / "r.h5"
    assert run(parse_args([str(point_scan_path), "--out", str(out), "--box", *BOX])) == 2
    assert f"the folder of r.h5 ({tmp_path / 'missing'}) does not exist" in _one_error_line(capsys)


def test_reconstruct_refuses_to_overwrite_unless_asked(point_scan_path, tmp_path, capsys):
    out = tmp_path / "r.h5"
    argv = [str(point_scan_path), "--out", str(out), "--voxel-size", "0.004", "--box", *BOX]
    assert run(parse_args(argv)) == 0
    first = out.stat().st_mtime_ns
    capsys.readouterr()
    assert run(parse_args(argv)) == 2
    assert f"{out} already exists; refusing to overwrite it" in _one_error_line(capsys)
    assert out.stat().st_mtime_ns == first
    assert run(parse_args([*argv, "--overwrite"])) == 0
    assert out.stat().st_mtime_ns != first and len(read_reconstruction(out).points) > 0


def test_a_partial_scan_is_reconstructed_with_a_warning_and_recorded_as_partial(tmp_path, capsys):
    """Half the positions acquired: the summary warns with acquired/total, the file's parameters say so, and
    only the acquired positions were backprojected."""
    setup, _ = fit_time_window(default_setup(n_positions=12, n_pixels=64), POINT)
    scan = point_scan(setup, POINT, dtype=np.uint16)
    scan.acquired[6:] = False
    scan.images[6:] = 0
    path = tmp_path / "partial.h5"
    write_scan(path, scan)
    out = tmp_path / "r.h5"
    assert run(parse_args([str(path), "--out", str(out), "--voxel-size", "0.004", "--box", *BOX])) == 0
    err = capsys.readouterr().err
    assert f"warning: {path} is a partial scan: 6/12 positions acquired" in err
    params = read_reconstruction(out).parameters
    assert params["partial_scan"] is True and params["positions_total"] == 12 and params["positions_used"] == 6


# --- the camera bridge from the environment ------------------------------------------------------------------
@pytest.mark.slow
def test_scan_reaches_the_simulated_camera_named_by_the_environment(tmp_path, monkeypatch):
    """`scan` on a bench description honours $NLOS_SC1_SIM as `devices probe` does (without it, the SC-1
    would be looked for on the USB bus and not found)."""
    from nlos_lab.sim_devices.run_rig import start_rig
    from nlos_lab.sim_devices.usb_bridge import ENV_VAR

    from nlos_lab.io.benchfile import write_bench_description

    running = start_rig("patch", n_pixels=64)
    try:
        r = running.rig
        write_bench_description(tmp_path / "bench.toml", r.setup, r.time_origin_s, r.calibration_spot,
                                r.noise.dark_counts_per_bin)
        (tmp_path / "p.toml").write_text('name = "env"\n[scan]\npattern = "lines"\npositions = 4\nlines = 2\n')
        monkeypatch.setenv(ENV_VAR, running.camera_address)
        out = tmp_path / "env.h5"
        assert main(["scan", "--protocol", str(tmp_path / "p.toml"), "--galvo", running.galvo_pty,
                     "--camera", running.camera_usb_id, "--bench", str(tmp_path / "bench.toml"),
                     "--out", str(out)]) == 0
    finally:
        running.stop()
    scan = read_scan(out)
    assert scan.acquired.all() and scan.images.max() > 100
