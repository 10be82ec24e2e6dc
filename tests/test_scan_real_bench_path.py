"""`nlos-lab scan` on a "real" bench: the drivers reach devices in another process (`nlos-lab sim-devices`:
the GD-2 on a pseudo-terminal, the SC-1 behind its TCP bridge) and the bench geometry comes from a bench
description file, as on the lab's hardware."""

import re
import subprocess
import sys

import pytest
from protocol_texts import protocol_text
from sim_devices_process import running_sim_devices

from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("remote", positions=4)


@pytest.fixture()
def sim_devices(tmp_path):
    bench = tmp_path / "bench.toml"
    with running_sim_devices(tmp_path / "sim.log", "--scene", "patch", "--write-bench", bench, "--duration-s", 120,
                             "--link-dir", tmp_path) as text:
        pty = re.search(r"pty (\S+)", text).group(1)
        bridge = re.search(r"TCP bridge (\S+)", text).group(1)
        camera = re.search(r"camera SC-1 (\S+):", text).group(1)
        yield pty, camera, bridge, bench


@pytest.mark.slow
def test_scan_with_galvo_camera_and_bench_file(tmp_path, sim_devices):
    pty, camera, bridge, bench = sim_devices
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "remote.h5"
    res = subprocess.run([sys.executable, "-m", "nlos_lab", "scan", "--protocol", str(tmp_path / "p.toml"),
                          "--galvo", pty, "--camera", camera, "--camera-sim", bridge, "--bench", str(bench),
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    scan = read_scan(out)
    assert scan.acquired.all() and scan.images.max() > 100


@pytest.mark.slow
def test_a_real_bench_needs_its_devices_and_description(tmp_path):
    res = subprocess.run([sys.executable, "-m", "nlos_lab", "scan", "--protocol", "preview",
                          "--galvo", "/dev/null", "--out", str(tmp_path / "x.h5")], capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip().endswith("--camera, --bench missing")
