"""The GUI's real-device panel takes ``remoteex://HOST:PORT`` beside ``VID:PID``: typed into the panel, it
connects the GD-2 (simulated, on a pty) and a Hamamatsu streak system (simulated RemoteEx server) and shows
the camera's identity and readout."""

import pytest
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.serve import start_galvo_servers


@pytest.mark.slow
def test_real_device_panel_connects_a_remoteex_camera(qtbot, window, tmp_path):
    from nlos_lab.geometry import default_setup
    from nlos_lab.io.benchfile import write_bench_description
    from nlos_lab.simulate import default_calibration_spot

    setup = default_setup(n_pixels=32, n_bins=64)
    bench_file = write_bench_description(tmp_path / "bench.toml", setup, setup.time_start_s,
                                         default_calibration_spot(setup, counts=1.0))
    pty, _tcp, stop_galvo = start_galvo_servers(SimGD2())
    sim = SimRemoteEx(width=32, height=64).start()
    try:
        panel = window.devices
        panel.real_radio.setChecked(True)
        panel.galvo_port.setText(pty)
        panel.camera_addr.setText(sim.address)
        panel.geometry_file.setText(str(bench_file))
        errors = []
        window.session.error.connect(errors.append)
        with qtbot.waitSignal(window.session.connected, timeout=20000, raising=False) as blocker:
            panel.connect_btn.click()
        assert blocker.signal_triggered, errors
        info = blocker.args[0]
        assert "HPD-TA RemoteEx" in info.camera_identity and info.camera_address == sim.address
        assert (info.n_pixels, info.n_bins) == (32, 64)
        assert "AcqAcqMonitor(All)" in sim.requests
        qtbot.waitUntil(lambda: not window.session.device_busy, timeout=20000)
        # a protocol is checked against the connected camera: 200 ps is on this unit's list, not the SC-1's
        fast = tmp_path / "fast.toml"
        fast.write_text('name = "fast"\n[scan]\npositions = 4\n[camera]\ntime_range_s = 0.2e-9\n')
        assert window.load_protocol(str(fast)), window.banner.plain_text()
        assert window.protocol.camera.time_range_s == 0.2e-9
        with qtbot.waitSignal(window.session.disconnected, timeout=20000):
            assert window.session.disconnect_bench()
        assert sim.parameters()["mcp_gain"] == 0.0           # closing leaves the tube's gain at 0
        assert not window.load_protocol(str(fast))           # no camera connected: the SC-1's list applies
        assert "time_range_s" in window.banner.plain_text()
    finally:
        sim.stop()
        stop_galvo()
