"""No leftovers: SIGTERM stops `nlos-lab sim-devices` and a simulated scan like Ctrl-C (servers stopped,
the pty link's temporary `nlos-gd2-*` folder removed, the scan's resume command printed), and a folder left
by a process that could not clean up (SIGKILL) is removed by the next start, while folders of running
processes are kept."""

import os
import signal
import subprocess
import sys
import time

import h5py
import pytest
from nlos_lab.sim_devices.serve import LINK_DIR_PREFIX, OWNER_FILE, UNOWNED_GRACE_S, remove_stale_link_folders
from protocol_texts import protocol_text
from sim_devices_process import start_sim_devices

from nlos_lab.app.cli import main
from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("leftovers", positions=6, camera={"exposure_s": 0.15})


def _folders(tmp):
    return sorted(p for p in os.listdir(tmp) if p.startswith(LINK_DIR_PREFIX))


def _start_sim_devices(tmp, log_path):
    proc, log, _text = start_sim_devices(log_path, "--pixels", 64, env={**os.environ, "TMPDIR": str(tmp)})
    return proc, log


@pytest.fixture
def tmp(tmp_path):
    d = tmp_path / "tmp"
    d.mkdir()
    return d


@pytest.mark.slow
def test_sigterm_stops_sim_devices_cleanly_and_a_killed_ones_folder_goes_at_the_next_start(tmp, tmp_path):
    proc, log = _start_sim_devices(tmp, tmp_path / "a.log")
    try:
        [folder] = _folders(tmp)
        assert os.path.islink(tmp / folder / "gd2") and (tmp / folder / OWNER_FILE).read_text().split()[0] == \
            str(proc.pid)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    assert _folders(tmp) == []                      # SIGTERM: stopped like Ctrl-C, folder removed

    proc, log = _start_sim_devices(tmp, tmp_path / "b.log")
    proc.kill()
    proc.wait(10)
    log.close()
    [stale] = _folders(tmp)                         # SIGKILL: the folder stays, its link now dangling
    assert not os.path.exists(tmp / stale / "gd2")

    proc, log = _start_sim_devices(tmp, tmp_path / "c.log")
    try:
        assert stale not in _folders(tmp) and len(_folders(tmp)) == 1   # the next start removed it
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
        log.close()
    assert _folders(tmp) == []


def test_only_folders_whose_owner_is_gone_are_removed(tmp):
    def folder(name, owner=None, age_s=0.0, link_to=None):
        path = tmp / f"{LINK_DIR_PREFIX}{name}"
        path.mkdir()
        if owner is not None:
            (path / OWNER_FILE).write_text(owner)
        if link_to is not None:
            os.symlink(link_to, path / "gd2")
        stamp = time.time() - age_s
        os.utime(path, (stamp, stamp))
        return path

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = folder("dead", owner=f"{int(gone.stdout)} 1\n", link_to="/dev/pts/nonexistent")
    alive = folder("alive", owner=f"{os.getpid()}\n", link_to="/dev/pts/nonexistent")
    old_unowned = folder("old", age_s=UNOWNED_GRACE_S + 60, link_to="/dev/pts/nonexistent")
    new_unowned = folder("new", link_to="/dev/pts/nonexistent")      # maybe just being made: wait
    other = tmp / "unrelated"
    other.mkdir()
    removed = remove_stale_link_folders(str(tmp))
    assert sorted(removed) == sorted([str(dead), str(old_unowned)])
    assert alive.exists() and new_unowned.exists() and other.exists()


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_a_scan_keeps_the_file_prints_the_resume_command_and_leaves_no_folder(tmp, tmp_path, signum):
    """SIGTERM and Ctrl-C alike: the scan stops after the position being written, says how many positions
    the file holds and how to finish it, and the file resumes to completion."""
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "scan.h5"
    proc = subprocess.Popen([sys.executable, "-m", "nlos_lab", "scan", "--protocol", str(tmp_path / "p.toml"),
                             "--sim", "--realistic-timing", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp)})
    deadline = time.monotonic() + 120
    try:
        while True:
            assert proc.poll() is None and time.monotonic() < deadline
            try:
                with h5py.File(out, "r", swmr=True) as h5:
                    if h5["streak/acquired"][()].sum() >= 1:
                        break
            except (OSError, KeyError):
                pass
            time.sleep(0.02)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    line = [ln for ln in err.splitlines() if ln.startswith("scan interrupted:")]
    assert len(line) == 1 and "/6 positions are safe in" in line[0]
    assert f"finish it with: nlos-lab scan --resume {out} --sim" in line[0]
    assert _folders(tmp) == []
    partial = read_scan(out)
    assert 1 <= partial.acquired.sum() < 6
    assert main(["scan", "--resume", str(out), "--sim"]) == 0
    assert read_scan(out).acquired.all()
