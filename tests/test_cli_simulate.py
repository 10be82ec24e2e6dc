"""`nlos-lab simulate` as a user runs it: a valid scan file, progress, and one-line errors."""

import subprocess
import sys

import pytest

from nlos_lab.app.cli import main
from nlos_lab.io.scanfile import read_scan


def test_simulate_writes_a_readable_scan_and_reports_where(tmp_path, capsys):
    out = tmp_path / "patch.h5"
    assert main(["simulate", "--scene", "patch", "--out", str(out), "--positions", "3", "--seed", "4"]) == 0
    captured = capsys.readouterr()
    assert f"wrote {out}" in captured.out
    assert "rendering" in captured.err and "3/3" in captured.err      # progress shown
    scan = read_scan(out)
    assert scan.images.shape == (3, 672, 512) and scan.acquired.all()
    assert scan.ground_truth.scene == "patch"


def test_list_names_every_scene(capsys):
    assert main(["simulate", "--list"]) == 0
    text = capsys.readouterr().out
    for name in ("patch", "letters-iti", "mannequin", "plane"):
        assert name in text


@pytest.mark.parametrize("argv, message", [
    (["--scene", "teapot"], "unknown scene 'teapot'"),
    (["--scene", "patch", "--positions", "0"], "--positions must be at least 1"),
    (["--scene", "patch", "--jitter-rms", "-1"], "--jitter-rms must be >= 0 ps"),
])
def test_bad_input_exits_non_zero_with_one_line(tmp_path, capsys, argv, message):
    rc = main(["simulate", "--out", str(tmp_path / "x.h5"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "x.h5").exists()


def test_existing_output_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "keep.h5"
    out.write_bytes(b"precious data")
    assert main(["simulate", "--scene", "patch", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == b"precious data"


def test_help_names_units():
    text = subprocess.run([sys.executable, "-m", "nlos_lab", "simulate", "--help"],
                          capture_output=True, text=True, check=True).stdout
    assert "picoseconds" in text and "metres" in text
