"""A scan whose file can no longer grow (the OS refuses the write, as on a full disk) stops with one clear
line, and the positions written before stay readable in the file."""

import resource
import signal
import subprocess
import sys

import numpy as np
import pytest
from protocol_texts import protocol_text

from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("full", positions=12)
LIMIT_BYTES = 3 * 2**20      # room for the file's header and ~3 positions of 672 × 512 × 2 bytes


def _limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)       # a refused write then fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))


@pytest.mark.slow
def test_a_refused_write_stops_the_scan_and_keeps_what_was_written(tmp_path):
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "full.h5"
    res = subprocess.run([sys.executable, "-m", "nlos_lab", "scan", "--protocol", str(tmp_path / "p.toml"),
                          "--sim", "--out", str(out)], capture_output=True, text=True, preexec_fn=_limit_file_size,
                         timeout=120)
    assert res.returncode == 2, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert "cannot write position" in last and "free disk space, then resume" in last
    assert "Traceback" not in res.stderr
    scan = read_scan(out)
    done = np.flatnonzero(scan.acquired)
    assert 1 <= len(done) < 12 and np.array_equal(done, np.arange(len(done)))
    assert all(scan.images[i].max() > 0 for i in done)
