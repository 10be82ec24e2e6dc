"""The bench window, offscreen (pytest-qt): a device that stops answering mid-scan pauses the scan with a
sentence saying which device, where and what to do; Resume, once the device is back, finishes the file with
every position acquired once. The event log keeps whole lines (wrapped, each with its tooltip)."""

import collections
import re

import numpy as np
import pytest
from protocol_texts import tiny_protocol
from PySide6 import QtCore

from nlos_lab.acquisition.events import EventKind
from nlos_lab.io.scanfile import read_scan

pytest.importorskip("pytestqt")


WAIT_MS = 60_000
UNPLUG, REPLUG = 3, 4             # the Simulation menu's actions


def ready(qtbot, win, tmp_path, *, n=6, every=0, settle_ms=60):
    path = tmp_path / "faulty.toml"
    path.write_text(tiny_protocol(n, name="faulty", reference_every=every))
    win.devices.seed.setValue(3)
    win.devices.connect_btn.click()
    qtbot.waitUntil(lambda: win.session.is_connected and not win.session.device_busy, timeout=WAIT_MS)
    assert win.load_protocol(str(path))
    win.run_panel.settle.setValue(settle_ms)
    qtbot.waitUntil(win.run_panel.start_btn.isEnabled, timeout=WAIT_MS)


def accepted_once_each(path, n):
    """The file holds every position, and its event record accepts each exactly once."""
    scan = read_scan(path)
    assert scan.acquired.tolist() == [True] * n
    kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in scan.events["kind"]]
    accepted = [int(p) for p, k in zip(scan.events["position"], kinds, strict=True) if k == EventKind.ACCEPTED]
    assert collections.Counter(accepted) == collections.Counter(range(n))


def unplug_on(win, kind, position):
    """Unplug the simulated camera from the scan thread as soon as the event ``kind`` of ``position`` comes."""
    done = []

    def on_event(ev):
        if not done and ev.kind == kind and ev.position == position:
            done.append(True)
            win.session.bench.rig.camera.unplug()

    win.session.scan_event.connect(on_event, QtCore.Qt.ConnectionType.DirectConnection)
    return done


@pytest.mark.slow
def test_unplugging_the_camera_mid_scan_pauses_with_a_sentence_and_resume_finishes(qtbot, window, tmp_path):
    ready(qtbot, window, tmp_path, n=6)
    rp = window.run_panel
    unplug_on(window, EventKind.ACCEPTED, 2)                  # gone before the frame of position 3
    rp.start_btn.click()
    sentence = "The camera stopped answering at position 3. Reconnect it, then press Resume."
    qtbot.waitUntil(lambda: rp.state == "paused" and sentence in window.banner.plain_text(), timeout=WAIT_MS)
    assert window.banner.level == "error" and window.banner.title_is("Scan paused")
    assert rp.resume_btn.isEnabled() and rp.abort_btn.isEnabled() and not rp.start_btn.isEnabled()
    assert "Traceback" not in window.banner.plain_text() and "Error" not in window.banner.plain_text()
    assert window.devices.camera_light.state == "fault"
    # the driver's own words are in the event log, whole
    qtbot.waitUntil(lambda: "[paused]" in window.log.toPlainText(), timeout=WAIT_MS)
    assert "dropped off the USB bus" in window.log.toPlainText()
    window.sim_actions[REPLUG].trigger()
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    assert window.last_outcome.state == "done" and window.last_outcome.acquired == 6
    assert window.banner.title_is("Scan complete")
    accepted_once_each(tmp_path / "faulty.h5", 6)
    qtbot.waitUntil(lambda: "[resumed]" in window.log.toPlainText()
                    and "[reconnected]" in window.log.toPlainText(), timeout=WAIT_MS)
    for k in range(6):
        assert len(re.findall(rf"\[accepted\] position {k} written", window.log.toPlainText())) == 1


@pytest.mark.slow
def test_a_camera_gone_during_a_scheduled_recalibration_holds_the_scan_and_resume_finishes(qtbot, window,
                                                                                           tmp_path):
    """The runner cannot pause inside a scheduled re-calibration and ends on the camera; the window holds the
    scan as paused with the same sentence, and Resume (camera back) reconnects it and finishes the file."""
    ready(qtbot, window, tmp_path, n=5, every=2)
    rp = window.run_panel
    unplug_on(window, EventKind.ACCEPTED, 1)                  # the re-calibration before position 2 fails
    rp.start_btn.click()
    sentence = "The camera stopped answering at position 2. Reconnect it, then press Resume."
    qtbot.waitUntil(lambda: rp.state == "paused" and sentence in window.banner.plain_text(), timeout=WAIT_MS)
    assert "Scan failed" not in window.banner.plain_text() and rp.resume_btn.isEnabled()
    assert not rp.start_btn.isEnabled()
    # Resume while the camera is still away: held again, saying so
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: rp.state == "paused" and "The camera is still not answering at position 2"
                    in window.banner.plain_text(), timeout=WAIT_MS)
    window.sim_actions[REPLUG].trigger()
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None and window.last_outcome.state == "done",
                    timeout=WAIT_MS)
    assert window.last_outcome.acquired == 5 and window.held_scan is None
    accepted_once_each(tmp_path / "faulty.h5", 5)


def test_the_event_log_wraps_long_lines_and_shows_each_whole_as_its_tooltip(qtbot, window):
    log = window.log
    long_line = "streak camera: " + " ".join(f"word{k}" for k in range(80))
    log.add("fault", long_line, 4)
    qtbot.waitUntil(lambda: long_line in log.toPlainText(), timeout=5000)
    block = log.document().lastBlock()
    qtbot.waitUntil(lambda: block.layout().lineCount() > 1, timeout=5000)     # wrapped, not cut
    assert log.horizontalScrollBar().maximum() == 0
    rect = log.blockBoundingGeometry(block).translated(log.contentOffset())
    assert long_line in log.line_at(QtCore.QPoint(10, int(rect.center().y())))
    assert np.isfinite(rect.height()) and rect.height() > log.fontMetrics().height()
