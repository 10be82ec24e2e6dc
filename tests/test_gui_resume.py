"""The window takes the simulated scene from where `nlos-lab scan --sim` takes it (the protocol), and
File → Resume partial scan finishes a partial file with the scene and seed it was started with
(offscreen, pytest-qt; real drivers on the simulated rig)."""

import pytest
from protocol_texts import protocol_text

from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.io.scanfile import read_scan

pytest.importorskip("pytestqt")
WAIT_MS = 60_000


def scene_protocol(scene: str) -> str:
    """A 6-position protocol whose [simulation] table names ``scene``."""
    return protocol_text(f"tiny-{scene}", positions=6, scene=scene, camera={"time_range_s": 1e-9},
                         output={"path": "tiny.h5"})


def connected(win):
    return win.session.is_connected and not win.session.device_busy


def partial_scan(path, scene: str, seed: int, stop_after: int):
    """A scan of ``scene`` with ``seed`` killed (aborted) after ``stop_after`` accepted positions."""
    from nlos_lab.app.bench import open_sim_bench

    protocol = parse_protocol(scene_protocol(scene), origin="test")
    with open_sim_bench(scene, seed=seed) as bench:
        runner = ScanRunner(protocol, bench, path, file_attrs={"simulation_seed": seed})
        accepted = []

        def on_event(ev):
            if ev.kind == "accepted":
                accepted.append(ev.position)
                if len(accepted) == stop_after:
                    runner.abort()

        runner.on_event = on_event
        outcome = runner.run()
    assert outcome.state == "aborted" and outcome.acquired == stop_after


@pytest.mark.slow
def test_loading_a_protocol_that_names_another_scene_reconnects_the_simulated_rig(qtbot, window, tmp_path):
    window.devices.connect_btn.click()                       # the Devices panel's scene: patch
    qtbot.waitUntil(lambda: connected(window), timeout=WAIT_MS)
    assert window.session.info.scene == "patch"
    proto = tmp_path / "letters.toml"
    proto.write_text(scene_protocol("letters-iti"))
    assert window.load_protocol(str(proto))
    qtbot.waitUntil(lambda: connected(window) and window.session.info.scene == "letters-iti", timeout=WAIT_MS)
    assert window.devices.scene.currentText() == "letters-iti" and not window.devices.scene.isEnabled()
    qtbot.waitUntil(lambda: "reconnecting it on letters-iti" in window.log.toPlainText(), timeout=WAIT_MS)
    qtbot.waitUntil(window.run_panel.start_btn.isEnabled, timeout=WAIT_MS)


@pytest.mark.slow
def test_resume_from_the_window_completes_a_partial_file_with_its_own_scene_and_seed(qtbot, window, tmp_path):
    path = tmp_path / "partial.h5"
    partial_scan(path, "patch", seed=7, stop_after=2)
    window.devices.scene.setCurrentText("point")
    window.devices.connect_btn.click()                       # the window's rig: another scene, seed 0
    qtbot.waitUntil(lambda: connected(window), timeout=WAIT_MS)
    assert window.resume_action.isEnabled()
    assert window.resume_scan(path)
    qtbot.waitUntil(lambda: window.last_outcome is not None, timeout=WAIT_MS)
    out = window.last_outcome
    assert out.state == "done" and out.acquired == 6
    assert window.session.info.scene == "patch" and window.session.seed == 7
    scan = read_scan(path)
    assert scan.acquired.all() and scan.ground_truth.scene == "patch"
    assert window.run_panel.progress.value() == 6 and window.run_panel.progress.maximum() == 6
    assert window.post_panel.scan_path == path              # ready for the final reconstruction
    # a complete file is refused with the reason
    assert not window.resume_scan(path)
    assert "is complete" in window.banner.plain_text()
