"""The command line reaches a Hamamatsu streak system by ``remoteex://HOST[:PORT]``: ``nlos-lab sim-devices``
serves a simulated one beside the SC-1 (same rig), ``nlos-lab devices probe --camera remoteex://...``
describes it, and ``nlos-lab scan --camera remoteex://...`` records a scan with the camera's non-linear
time axis, all from other processes."""

import re
import subprocess
import sys

import numpy as np
import pytest
from protocol_texts import protocol_text
from sim_devices_process import running_sim_devices

from nlos_lab.acquisition.sequencer import read_resume_info
from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("remoteex-cli", positions=4)


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "nlos_lab", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture()
def sim_devices(tmp_path):
    bench = tmp_path / "bench.toml"
    with running_sim_devices(tmp_path / "sim.log", "--scene", "patch", "--pixels", 48, "--bins", 256,
                             "--write-bench", bench, "--duration-s", 120, "--link-dir", tmp_path) as text:
        pty = re.search(r"pty (\S+)", text).group(1)
        remoteex = re.search(r"RemoteEx, same rig\): (remoteex://\S+)", text).group(1)
        yield pty, remoteex, bench


@pytest.mark.slow
def test_probe_and_scan_through_remoteex(tmp_path, sim_devices):
    pty, remoteex, bench = sim_devices
    res = _cli("devices", "probe", "--camera", remoteex)
    assert res.returncode == 0, res.stderr
    assert "HPD-TA RemoteEx" in res.stdout and "48 pixels x 256 time rows" in res.stdout
    assert "MCP gain 0 ... 63" in res.stdout and "off linear" in res.stdout
    assert "readout: OrcaFlash 4.0 V3 C13440-20C serial SIM-301730" in res.stdout

    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "remoteex.h5"
    res = _cli("scan", "--protocol", tmp_path / "p.toml", "--galvo", pty, "--camera", remoteex, "--bench", bench,
               "--out", out)
    assert res.returncode == 0, res.stderr
    scan = read_scan(out)
    assert scan.acquired.all() and scan.images.max() > 100
    assert scan.time_axis_s is not None
    assert np.max(np.abs(scan.time_axis_s - scan.setup.window.bin_centres_s())) > 10e-12   # the camera's own axis

    # 200 ps is a sweep the Hamamatsu unit offers and the SC-1 does not: the protocol is checked against the
    # camera the scan runs on, and the file it writes can still be resumed (its stored protocol is checked
    # against the camera that recorded it)
    (tmp_path / "fast.toml").write_text(protocol_text("remoteex-cli", positions=4, camera={"time_range_s": 0.2e-9}))
    fast = tmp_path / "fast.h5"
    res = _cli("scan", "--protocol", tmp_path / "fast.toml", "--galvo", pty, "--camera", remoteex, "--bench", bench,
               "--out", fast)
    assert res.returncode == 0, res.stderr
    sweep_s = read_scan(fast).time_axis_s
    assert 0.1e-9 < sweep_s[-1] - sweep_s[0] < 0.25e-9          # the camera swept 200 ps, not its 1 ns default
    info = read_resume_info(fast)
    assert info.acquired == info.positions and info.protocol.camera.time_range_s == pytest.approx(0.2e-9)
    res = _cli("scan", "--protocol", tmp_path / "fast.toml", "--sim", "--out", tmp_path / "sc1.h5")
    assert res.returncode != 0 and not (tmp_path / "sc1.h5").exists()
    assert "time_range_s = 2e-10" in res.stderr and "5e-10, 1e-09" in res.stderr, res.stderr  # the SC-1 list


@pytest.mark.slow
def test_a_bad_remoteex_address_is_one_line(tmp_path):
    res = _cli("devices", "probe", "--camera", "remoteex://camera-pc:70000")
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert "remoteex://HOST[:PORT]" in res.stderr and "70000" in res.stderr
    res = _cli("devices", "probe", "--camera", "remoteex://127.0.0.1:9")
    assert res.returncode == 2 and "no RemoteEx server answers at 127.0.0.1:9" in res.stderr
