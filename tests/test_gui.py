"""The bench window, offscreen (pytest-qt): scans started from the GUI on the simulated rig (real drivers on
simulated devices), pause/resume/abort, faults and errors shown in the window, the scan file afterwards."""

import numpy as np
import pytest
from protocol_texts import tiny_protocol

from nlos_lab.app.cli_gui import make_window
from nlos_lab.io.scanfile import read_scan

pytest.importorskip("pytestqt")


WAIT_MS = 30_000



def protocol_file(tmp_path, n=6, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(tiny_protocol(n))
    return path


def connect_sim(qtbot, win, seed=3):
    win.devices.seed.setValue(seed)
    win.devices.connect_btn.click()
    qtbot.waitUntil(lambda: win.session.is_connected and not win.session.device_busy, timeout=WAIT_MS)
    qtbot.waitUntil(lambda: win.devices.galvo_light.state == "ok" and "no faults" in win.devices.galvo_text.text(),
                    timeout=WAIT_MS)


def ready(qtbot, win, tmp_path, n=6, settle_ms=0):
    connect_sim(qtbot, win)
    assert win.load_protocol(str(protocol_file(tmp_path, n)))
    win.run_panel.settle.setValue(settle_ms)
    qtbot.waitUntil(win.run_panel.start_btn.isEnabled, timeout=WAIT_MS)


def no_traceback(win):
    text = win.banner.plain_text() + win.log.toPlainText()
    assert "Traceback" not in text and 'File "' not in text


@pytest.mark.slow
def test_a_scan_started_from_the_window_completes_and_every_view_updates(qtbot, window, tmp_path):
    ready(qtbot, window, tmp_path, n=6)
    assert "GD2" in window.devices.galvo_text.text() and "SC-1" in window.devices.camera_text.text()
    window.run_panel.start_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    out = window.last_outcome
    assert out.state == "done" and out.acquired == 6
    # the views: streak image drawn (P, T), one calibration point per accepted position, the live reconstruction
    qtbot.waitUntil(lambda: window.recon.renders > 0 and "6 positions" in window.recon.summary.text(),
                    timeout=WAIT_MS)
    qtbot.waitUntil(lambda: window.calibration.count("accepted") == 6, timeout=WAIT_MS)
    assert window.streak.renders > 0 and window.streak.image_item.image.shape == (672, 512)
    assert window.streak.spot_marker.isVisible()
    for name in ("filtered", "confidence", "depth"):
        assert window.recon.items[name].image is not None
    assert window.run_panel.progress.value() == 6 and window.run_panel.progress.maximum() == 6
    assert window.banner.isVisible() and window.banner.title_is("Scan complete")
    qtbot.waitUntil(lambda: "scan complete" in window.log.toPlainText(), timeout=WAIT_MS)
    # the file is a valid, complete scan whose calibration matches what the window plotted
    scan = read_scan(tmp_path / "tiny.h5")
    assert scan.acquired.all() and scan.images.shape == (6, 672, 512)
    plotted = sorted(window.calibration.points["accepted"])
    np.testing.assert_allclose([p[1] for p in plotted], scan.jitter_s * 1e12, atol=1e-9)
    np.testing.assert_allclose([p[2] for p in plotted], scan.power, atol=1e-12)
    # a second scan never overwrites the first: the window proposes a new file name
    assert window.run_panel.out_path.text() == str(tmp_path / "tiny-1.h5")


@pytest.mark.slow
def test_pause_resume_and_abort_from_the_window_keep_every_recorded_position(qtbot, window, tmp_path):
    ready(qtbot, window, tmp_path, n=16, settle_ms=80)   # ≥ 1 s of scan left after each pause
    rp = window.run_panel
    rp.start_btn.click()
    qtbot.waitUntil(lambda: rp.state == "running", timeout=WAIT_MS)
    rp.pause_btn.click()
    qtbot.waitUntil(lambda: rp.state == "paused", timeout=WAIT_MS)
    assert rp.resume_btn.isEnabled() and not rp.pause_btn.isEnabled() and rp.abort_btn.isEnabled()
    assert window.banner.title_is("Scan paused")
    at_pause = window.calibration.count("accepted")
    qtbot.wait(300)                       # paused: nothing is acquired meanwhile
    assert window.calibration.count("accepted") == at_pause < 16
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: window.scan.done >= at_pause + 2, timeout=WAIT_MS)
    rp.pause_btn.click()
    qtbot.waitUntil(lambda: rp.state == "paused", timeout=WAIT_MS)
    rp.abort_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    out = window.last_outcome
    assert out.state == "aborted" and at_pause + 2 <= out.acquired < 16
    assert window.banner.title_is("Scan aborted") and "--resume" in window.banner.plain_text()
    assert not rp.abort_btn.isEnabled() and not rp.pause_btn.isEnabled()
    qtbot.waitUntil(rp.start_btn.isEnabled, timeout=WAIT_MS)   # once the status read after the scan is done
    scan = read_scan(tmp_path / "tiny.h5")
    assert scan.acquired.tolist() == [True] * out.acquired + [False] * (16 - out.acquired)
    qtbot.waitUntil(lambda: window.calibration.count("accepted") == out.acquired, timeout=WAIT_MS)
    kinds = "\n".join(window.log.toPlainText().splitlines())
    assert "[paused]" in kinds and "[resumed]" in kinds and "[aborted]" in kinds


@pytest.mark.slow
def test_a_device_fault_mid_scan_pauses_with_the_reason_and_resume_finishes(qtbot, window, tmp_path):
    """The galvo's x servo sticks while the scan is paused: the retakes fail, the scan pauses itself and the
    window says why and what to do; with the servo free again, Resume finishes a complete file."""
    ready(qtbot, window, tmp_path, n=6, settle_ms=30)
    rp = window.run_panel
    rp.start_btn.click()
    qtbot.waitUntil(lambda: rp.state == "running", timeout=WAIT_MS)
    rp.pause_btn.click()
    qtbot.waitUntil(lambda: rp.state == "paused", timeout=WAIT_MS)
    window.sim_actions[1].trigger()       # stick the x servo
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: rp.state == "paused" and "ServoFaultError" in rp.state_label.text(), timeout=WAIT_MS)
    assert window.banner.level == "error" and "Fix the cause" in window.banner.plain_text()
    assert window.devices.galvo_light.state in ("fault", "warn")
    qtbot.waitUntil(lambda: "[fault]" in window.log.toPlainText(), timeout=WAIT_MS)
    no_traceback(window)
    window.sim_actions[2].trigger()       # free the servos
    rp.resume_btn.click()
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    assert window.last_outcome.state == "done"
    assert read_scan(tmp_path / "tiny.h5").acquired.all()


def test_an_invalid_protocol_file_is_shown_in_the_window_without_a_traceback(qtbot, window, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(tiny_protocol(4).replace("time_range_s = 1e-9", "time_range_s = 1e-9\ncolour = 'red'"))
    assert not window.load_protocol(str(bad))
    assert window.banner.isVisible() and window.banner.level == "error"
    text = window.banner.plain_text()
    assert "unknown key 'colour'" in text and "What to do" in text and "docs/protocols.md" in text
    assert window.protocol is None and not window.run_panel.start_btn.isEnabled()
    assert not window.load_protocol(str(tmp_path / "missing.toml"))
    assert "does not exist" in window.banner.plain_text()
    no_traceback(window)


def test_a_shipped_confocal_protocol_is_refused_by_the_window_with_the_command_that_runs_it(qtbot, window):
    """Without a time-resolved detector connected (a streak bench, or none), picking a confocal raster (a SPAD
    and a TCSPC unit) from the shipped list says so in the banner and names the command line that runs it,
    instead of failing on the streak settings it does not have."""
    assert not window.load_protocol("confocal-32")
    assert window.banner.isVisible() and window.banner.level == "error"
    text = window.banner.plain_text()
    assert "confocal raster" in text and "nlos-lab scan --protocol confocal-32 --sim --tcspc" in text
    assert window.protocol is None and not window.run_panel.start_btn.isEnabled()
    no_traceback(window)


def nominal_bench_file(path, n_pixels=672, n_bins=512):
    """A bench description of the paper's nominal bench (what a real session must now be given explicitly)."""
    from nlos_lab.geometry import default_setup
    from nlos_lab.io.benchfile import write_bench_description
    from nlos_lab.simulate import default_calibration_spot

    setup = default_setup(n_pixels=n_pixels, n_bins=n_bins)
    return write_bench_description(path, setup, setup.time_start_s, default_calibration_spot(setup, counts=1.0))


@pytest.mark.slow
def test_a_real_bench_without_a_geometry_source_is_refused(qtbot, window, tmp_path):
    """Real devices cannot tell where their wall pixels are: connecting them without a bench description or
    scan file is refused up front (nothing is opened) instead of assuming the paper's nominal bench."""
    d = window.devices
    d.real_radio.setChecked(True)
    d.galvo_port.setText(str(tmp_path / "no-such-port"))
    d.camera_addr.setText("1209:5c01")
    d.connect_btn.click()
    qtbot.waitUntil(window.banner.isVisible, timeout=WAIT_MS)
    text = window.banner.plain_text()
    assert "Connect failed" in text and "bench geometry file" in text and "nominal geometry is not assumed" in text
    assert "no-such-port" not in text            # refused before any device was tried
    assert not window.session.is_connected and d.connect_btn.isEnabled()
    no_traceback(window)


def test_a_missing_device_is_shown_in_the_window(qtbot, window, tmp_path):
    d = window.devices
    d.real_radio.setChecked(True)
    d.galvo_port.setText(str(tmp_path / "no-such-port"))
    d.camera_addr.setText("1209:5c01")
    d.geometry_file.setText(str(nominal_bench_file(tmp_path / "bench.toml")))
    d.connect_btn.click()
    # the panel's buttons follow the session's state on the next turn of the event loop: wait for both
    qtbot.waitUntil(lambda: window.banner.isVisible() and not window.session.device_busy
                    and d.connect_btn.isEnabled(), timeout=WAIT_MS)
    text = window.banner.plain_text()
    assert "Connect failed" in text and "no-such-port" in text and "plugged in" in text
    assert not window.session.is_connected and d.connect_btn.isEnabled() and d.galvo_light.state == "off"
    no_traceback(window)


def test_dry_run_from_the_protocol_panel(qtbot, window, tmp_path):
    ready(qtbot, window, tmp_path, n=4)
    window.protocol_panel.dry_btn.click()
    qtbot.waitUntil(lambda: "dry run passed" in window.protocol_panel.dry_result.text(), timeout=WAIT_MS)
    far = tmp_path / "far.toml"
    far.write_text('name = "far"\n[scan]\npattern = "explicit"\nspots_m = [[0.0, 0.05], [0.124, 0.199]]\n')
    assert window.load_protocol(str(far))
    window.session.bench.galvo.set_limits(-6000, 6000)
    qtbot.waitUntil(lambda: window.protocol_panel.dry_btn.isEnabled(), timeout=WAIT_MS)
    window.protocol_panel.dry_btn.click()
    qtbot.waitUntil(lambda: "problems" in window.protocol_panel.dry_result.text(), timeout=WAIT_MS)
    assert "position 1" in window.protocol_panel.dry_result.text()


@pytest.mark.slow
def test_closing_the_window_mid_scan_keeps_the_recorded_positions(qtbot, tmp_path):
    win = make_window(output_dir=tmp_path, refresh_ms=40)
    win.show()
    ready(qtbot, win, tmp_path, n=8, settle_ms=60)
    win.run_panel.start_btn.click()
    qtbot.waitUntil(lambda: win.scan.done >= 1, timeout=WAIT_MS)
    win.close()                           # aborts between positions, waits for the scan thread, closes devices
    assert not win.session.scan_running and win.session.bench is None
    scan = read_scan(tmp_path / "tiny.h5")
    n = int(scan.acquired.sum())
    assert 1 <= n and scan.acquired.tolist() == [True] * n + [False] * (8 - n)


@pytest.mark.slow
def test_an_output_folder_that_does_not_exist_is_refused_before_anything_moves(qtbot, window, tmp_path):
    ready(qtbot, window, tmp_path, n=4)
    moves = window.session.bench.sim_galvo.moves
    window.run_panel.out_path.setText(str(tmp_path / "no-such-folder" / "scan.h5"))
    window.run_panel.start_btn.click()
    qtbot.waitUntil(lambda: window.banner.level == "error", timeout=WAIT_MS)
    assert "does not exist" in window.banner.plain_text()
    assert not window.session.scan_running and window.session.bench.sim_galvo.moves == moves
    no_traceback(window)


@pytest.mark.slow
def test_command_line_options_start_the_window_on_the_simulated_rig(qtbot, tmp_path):
    """`nlos-lab gui --sim --protocol letters-depth`: the rig images the protocol's scene (letters-iti), as
    `nlos-lab scan --sim` would; a --scene that contradicts the protocol's is refused before any window."""
    import argparse

    from nlos_lab.app.cli_gui import add_arguments
    from nlos_lab.errors import NlosLabError

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--sim", "--seed", "4", "--protocol", "letters-depth"])
    assert args.sim and args.scene is None and args.seed == 4
    win = make_window(sim=args.sim, scene=args.scene, seed=args.seed, protocol=args.protocol, output_dir=tmp_path)
    qtbot.addWidget(win)
    qtbot.waitUntil(lambda: win.session.is_connected and not win.session.device_busy, timeout=WAIT_MS)
    assert win.session.info.scene == "letters-iti" and "letters-iti" in win.devices.notes.text()
    assert win.protocol.name == "letters-depth" and win.session.seed == 4
    qtbot.waitUntil(win.run_panel.start_btn.isEnabled, timeout=WAIT_MS)
    win.close()
    bad = parser.parse_args(["--sim", "--scene", "mannequin", "--protocol", "letters-depth"])
    with pytest.raises(NlosLabError, match="contradicts the protocol letters-depth, which names the scene letters-iti"):
        make_window(sim=bad.sim, scene=bad.scene, seed=bad.seed, protocol=bad.protocol, output_dir=tmp_path)


@pytest.mark.slow
def test_main_runs_the_event_loop_until_the_window_closes(tmp_path):
    """``nlos_lab.app.cli_gui.main`` (the wired ``nlos_lab.ui.app.main``) in its own process (its own
    QApplication): on the simulated rig, closed after 1.5 s."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = ("import sys\n"
            "from PySide6 import QtCore, QtWidgets\n"
            "from nlos_lab.app.cli_gui import main\n"
            "app = QtWidgets.QApplication([])\n"
            "QtCore.QTimer.singleShot(1500, lambda: [w.close() for w in app.topLevelWidgets()])\n"
            "sys.exit(main(sim=True))\n")
    settings = tmp_path / "bench.ini"             # never the user's own settings
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "PYTHONPATH": str(root),
           "NLOS_LAB_GUI_SETTINGS": str(settings)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert "layout" in settings.read_text()       # the window it ran remembered its layout there


@pytest.mark.slow
def test_real_devices_panel_connects_to_a_rig_served_by_sim_devices(qtbot, window, tmp_path, monkeypatch):
    """The "real devices" path: the GD-2 driver on the rig's pseudo-terminal, the SC-1 driver through the
    camera bridge named by $NLOS_SC1_SIM (as `nlos-lab sim-devices` serves them), the bench geometry from a
    scan file of the same bench; then a dry run of a protocol on it."""
    from nlos_lab.sim_devices.run_rig import start_rig
    from nlos_lab.sim_devices.usb_bridge import ENV_VAR

    from nlos_lab.io.scanfile import write_scan
    from nlos_lab.scenes import make_scene
    from nlos_lab.simulate import simulate_scan

    geometry = tmp_path / "bench.h5"
    write_scan(geometry, simulate_scan(make_scene("patch"), n_positions=2, seed=0))
    rig = start_rig("patch")
    try:
        monkeypatch.setenv(ENV_VAR, rig.camera_address)
        d = window.devices
        d.real_radio.setChecked(True)
        d.galvo_port.setText(rig.galvo_pty)
        d.camera_addr.setText(rig.camera_usb_id)
        d.geometry_file.setText(str(geometry))
        d.connect_btn.click()
        qtbot.waitUntil(lambda: window.session.is_connected and not window.session.device_busy, timeout=WAIT_MS)
        assert window.session.info.mode == "real" and "bench geometry from" in d.notes.text()
        assert "SC-1" in d.camera_text.text() and "GD2" in d.galvo_text.text()
        assert window.load_protocol(str(protocol_file(tmp_path, n=4)))
        qtbot.waitUntil(window.protocol_panel.dry_btn.isEnabled, timeout=WAIT_MS)
        window.protocol_panel.dry_btn.click()
        qtbot.waitUntil(lambda: "dry run passed" in window.protocol_panel.dry_result.text(), timeout=WAIT_MS)
        d.disconnect_btn.click()
        # the worker's "disconnected" signal reaches the window through the event queue, after the session
        # already reads as disconnected: wait for the window to show it
        def shown_disconnected():
            state = {"connected": window.session.is_connected, "busy": window.session.device_busy,
                     "galvo light": d.galvo_light.state, "connect enabled": d.connect_btn.isEnabled()}
            assert state == {"connected": False, "busy": False, "galvo light": "off", "connect enabled": True}, state

        qtbot.waitUntil(shown_disconnected, timeout=WAIT_MS)
    finally:
        rig.stop()


def test_the_gui_command_without_a_display_says_what_to_do(monkeypatch):
    import argparse
    import sys

    from nlos_lab.app.cli_gui import add_arguments, run
    from nlos_lab.errors import NlosLabError

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is for Linux")
    for name in ("QT_QPA_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(NlosLabError, match="QT_QPA_PLATFORM=offscreen"):
        run(parser.parse_args(["--sim"]))
