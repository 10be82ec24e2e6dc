"""A scan process killed with SIGKILL leaves a valid file that --resume completes, identical to an
uninterrupted scan with the same seed; a SWMR reader follows the positions as they are written."""

import subprocess
import sys

import numpy as np
import pytest
from protocol_texts import protocol_text
from scan_kill import kill_when_acquired

from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("crash", positions=10, camera={"time_range_s": 1e-9, "exposure_s": 0.15})


def nlos(*args, **kw):
    return subprocess.run([sys.executable, "-m", "nlos_lab", *args], capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    (d / "p.toml").write_text(PROTOCOL)
    res = nlos("scan", "--protocol", str(d / "p.toml"), "--sim", "--seed", "7", "--out", str(d / "ref.h5"))
    assert res.returncode == 0, res.stderr
    return read_scan(d / "ref.h5")


@pytest.mark.slow
def test_killed_scan_keeps_its_positions_and_resume_completes_it(tmp_path, uninterrupted):
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "scan.h5"
    with (tmp_path / "stderr.txt").open("w") as err_file:
        proc = subprocess.Popen([sys.executable, "-m", "nlos_lab", "scan", "--protocol",
                                 str(tmp_path / "p.toml"), "--sim", "--seed", "7", "--out", str(out),
                                 "--realistic-timing"], stdout=subprocess.DEVNULL, stderr=err_file)
    seen = kill_when_acquired(proc, out, 4, timeout_s=120, stderr_path=tmp_path / "stderr.txt")
    assert len(set(seen)) >= 3 and seen == sorted(seen)           # positions appeared one by one

    partial = read_scan(out)                                         # a valid, readable file
    done = np.flatnonzero(partial.acquired)
    assert 4 <= len(done) < 10 and np.array_equal(done, np.arange(len(done)))
    for i in done:                                                  # bit for bit what an uninterrupted scan records
        assert np.array_equal(partial.images[i], uninterrupted.images[i])
    assert not partial.images[done[-1] + 1:].any()

    res = nlos("scan", "--resume", str(out), "--sim")
    assert res.returncode == 0, res.stderr
    final = read_scan(out)
    assert final.acquired.all()
    assert np.array_equal(final.images, uninterrupted.images)
    assert np.array_equal(final.jitter_s, uninterrupted.jitter_s)
    assert np.array_equal(final.power, uninterrupted.power)


@pytest.mark.slow
def test_resume_refuses_a_different_protocol(tmp_path, uninterrupted):
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "s.h5"
    assert nlos("scan", "--protocol", str(tmp_path / "p.toml"), "--sim", "--out", str(out)).returncode == 0
    res = nlos("scan", "--protocol", "preview", "--resume", str(out), "--sim")
    assert res.returncode == 2 and "conflicts with the one stored in" in res.stderr
    assert "laser spots" in res.stderr and len(res.stderr.strip().splitlines()) == 1
