"""The bench window runs a confocal raster (offscreen, pytest-qt): the simulated GD-2 as the scanner and a T3
image PTU written here (the letters I, T, I behind an 8 × 8 raster) replayed through snAPI's file device as the
time-resolved detector, connected from the devices panel's detector field.

The scan runs from the Run panel to its end with every point accepted; the centre shows the detector's last
histogram, the kept window of the last accepted point (exactly what the file holds for it) and the detector's
rate meters; the reconstruction view is redrawn from reconstructions of the completed rows, each computed off
the GUI thread by the method the confocal default picks.
"""

import importlib.util
import threading

import numpy as np
import pytest
from nlos_lab.sim_devices.confocal_photons import write_confocal_photons
from protocol_texts import tiny_protocol

from nlos_lab.io.scanfile import read_scan
from nlos_lab.reconstruct import methods

pytest.importorskip("pytestqt")
from PySide6 import QtCore  # noqa: E402 - after the skip: Qt tests need pytest-qt

needs_snapi = pytest.mark.skipif(importlib.util.find_spec("snAPI") is None, reason="snAPI is not installed")

WAIT_MS = 60_000
N = 8
SIDE_M = 0.4
DWELL_S = 1e-3

PROTOCOL = f"""
name = "confocal-8"
description = "confocal raster, {N} x {N} points over {SIDE_M} m"
[scan]
pattern = "confocal"
points = {N}
side_m = {SIDE_M}
[tcspc]
dwell_s = {DWELL_S}
bin_width_s = 8e-12
bins = 512
direct_gap_s = 0.2e-9
max_count_rate_hz = 2e6
[reference]
max_retakes = 3
"""


@pytest.fixture()
def rig(tmp_path):
    return write_confocal_photons(tmp_path / "letters.ptu", scene="letters-iti", n_points=N, side_m=SIDE_M,
                                  dwell_s=DWELL_S)


def connect_detector(qtbot, win, address):
    win.devices.sim_radio.setChecked(True)
    win.devices.detector_addr.setText(address)
    win.devices.connect_btn.click()
    qtbot.waitUntil(lambda: win.session.is_connected and not win.session.device_busy, timeout=WAIT_MS)
    qtbot.waitUntil(lambda: win.devices.camera_light.state == "ok" and "no warnings" in win.devices.camera_text.text(),
                    timeout=WAIT_MS)


@pytest.mark.slow
@needs_snapi
def test_a_confocal_raster_runs_from_the_window_with_its_histogram_rates_and_growing_reconstruction(
        qtbot, window, tmp_path, rig):
    protocol = tmp_path / "confocal-8.toml"
    protocol.write_text(PROTOCOL)
    # without a detector the confocal protocol is refused, as before
    assert not window.load_protocol(str(protocol))
    assert "no time-resolved detector is connected" in window.banner.plain_text()

    connect_detector(qtbot, window, f"ptu:{rig.path}")
    assert window.session.is_confocal and "detector:" in window.devices.camera_text.text()
    assert window.centre.currentWidget() is window.histogram
    assert window.load_protocol(str(protocol)), window.banner.plain_text()
    qtbot.waitUntil(window.run_panel.start_btn.isEnabled, timeout=WAIT_MS)

    snapshots, threads = [], []

    def seen(snap):                       # called in the thread that emits the snapshot
        snapshots.append(snap)
        threads.append(threading.current_thread())

    window.session.snapshot.connect(seen, type=QtCore.Qt.ConnectionType.DirectConnection)
    window.run_panel.start_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    out = window.last_outcome
    assert out.state == "done" and out.acquired == N * N, window.log.toPlainText()

    scan = read_scan(out.path)
    assert scan.acquired.all()
    qtbot.waitUntil(lambda: window.histogram.kept_position == N * N - 1, timeout=WAIT_MS)
    # the view's kept window is the last point's image in the file; the last histogram (one sync period) holds
    # that window at the bins the scan keeps, after the wall's direct reflection
    np.testing.assert_array_equal(window.histogram.kept, scan.images[-1, 0])
    first = window.histogram.kept_first_bin
    full = window.histogram.histogram
    np.testing.assert_array_equal(full[first:first + scan.setup.n_bins], scan.images[-1, 0])
    assert np.argmax(full) < first                       # the direct reflection is the strongest peak, before it
    # the rate meters: the recording's sync (its period is the histogram's span) and its channel's mean rate
    assert window.histogram.sync_rate_hz == pytest.approx(rig.sync_hz, rel=1e-6)
    assert window.histogram.count_rates_hz[0] > 0 and "MHz" in window.histogram.rates.text()
    # the reconstruction grew with the rows: more than one, rows increasing to all of them, none on the GUI thread,
    # each by the method the confocal default picks for this scan
    assert len(snapshots) >= 2 and [s.rows for s in snapshots] == sorted({s.rows for s in snapshots})
    assert snapshots[-1].rows == N and snapshots[-1].positions == N * N
    assert all(t is not threading.main_thread() for t in threads)
    assert {s.method for s in snapshots} == {methods.choose("auto", scan).name}
    qtbot.waitUntil(lambda: window.recon.renders >= 1 and f"{N} of {N} rows" in window.recon.summary.text(),
                    timeout=WAIT_MS)
    assert window.recon.images is not None
    # a streak protocol needs the camera: Start refuses it on this bench, naming both
    streak = tmp_path / "tiny.toml"
    streak.write_text(tiny_protocol(4))
    assert window.load_protocol(str(streak))
    assert not window.start_scan()
    text = window.banner.plain_text()
    assert "streak scan" in text and "detector" in text and window.last_outcome is out
    assert "Traceback" not in window.banner.plain_text() + window.log.toPlainText()


@pytest.mark.parametrize("missing", ["galvo", "geometry"])
def test_a_real_confocal_bench_needs_its_galvo_port_and_geometry(qtbot, window, tmp_path, missing):
    """Real devices with a detector: without the galvo port, or without the bench geometry (the scanner's place
    and the time origin), the connection is refused up front with what is missing; nothing is opened."""
    window.devices.real_radio.setChecked(True)
    window.devices.galvo_port.setText("" if missing == "galvo" else "/dev/ttyUSB0")
    window.devices.geometry_file.setText("" if missing == "geometry" else str(tmp_path / "bench.toml"))
    window.devices.detector_addr.setText("picoquant:1234")
    window.devices.connect_btn.click()
    qtbot.waitUntil(lambda: window.banner.isVisible(), timeout=WAIT_MS)
    text = window.banner.plain_text()
    assert "Connect failed" in text and ("galvo port" if missing == "galvo" else "bench geometry") in text
    assert not window.session.is_connected
