"""One contract for every StreakCamera implementation: the SC-1 driver on the simulated camera through
the in-process pyusb backend and through the TCP bridge that ``nlos-lab sim-devices`` serves, and the
RemoteEx driver (Hamamatsu streak systems run by HPD-TA) on the simulated RemoteEx server.

Hardware: with ``--hardware`` and ``NLOS_SC1_DEVICE=VID:PID[:SERIAL]`` the same contract runs against a
real camera (the checks that need the simulator's knobs are skipped there).
"""

import os
import threading

import numpy as np
import pytest
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.sc1 import READOUT_S, FrameContext, SC1Firmware, ramp_pattern, sweep_time_axis_s
from nlos_lab.sim_devices.usb_backend import SimUSBBackend
from nlos_lab.sim_devices.usb_bridge import DeviceServer, backend_for

from nlos_lab.acquisition.devices import (
    AcquisitionAbortedError,
    CameraBusyError,
    CameraSettings,
    Frame,
    StreakCamera,
    TriggerMode,
)
from nlos_lab.errors import DeviceNotFoundError, DeviceStateError, InvalidParameterError

W, H = 12, 10
SERIAL = "SC1-CONTRACT"


class Bench:
    """A camera under test and, for simulated ones, its firmware (None on hardware)."""

    def __init__(self, camera: StreakCamera, firmware: SC1Firmware | SimRemoteEx | None, make_camera,
                 model: str = "SC-1"):
        self.camera, self.firmware, self.make_camera, self.model = camera, firmware, make_camera, model

    def need_sim(self):
        if self.firmware is None:
            pytest.skip("needs the simulated camera's knobs")
        return self.firmware


def _hardware_address():
    return os.environ.get("NLOS_SC1_DEVICE")


@pytest.fixture(params=["usb-backend", "socket-bridge", "remoteex",
                        pytest.param("hardware", marks=pytest.mark.hardware)])
def bench(request):
    servers = []
    backend = None
    model = "SC-1"
    if request.param == "remoteex":
        fw = SimRemoteEx(serial=SERIAL, width=W, height=H).start()
        servers.append(fw)
        model = "Hamamatsu C5680 (HPD-TA RemoteEx)"

        def make(**kw):
            return RemoteExCamera("127.0.0.1", fw.port, serial=kw.pop("serial", SERIAL), reply_timeout_s=2.0,
                                  **kw)
    elif request.param == "hardware":
        if not _hardware_address():
            pytest.skip("set NLOS_SC1_DEVICE=VID:PID[:SERIAL] to test a real SC-1")
        fw = None

        def make(**kw):
            kw.pop("serial", None)
            return SC1Camera.from_address(_hardware_address(), **kw)
    else:
        fw = SC1Firmware(SERIAL, width=W, height=H)
        if request.param == "usb-backend":
            backend = SimUSBBackend(fw)
        else:
            server = DeviceServer(fw).start()
            servers.append(server)
            backend = backend_for(server.address)

        def make(**kw):
            return SC1Camera(serial=kw.pop("serial", SERIAL), backend=backend, **kw)
    camera = make()
    camera.open()
    if fw is not None:
        fw.requests.clear()
    yield Bench(camera, fw, make, model)
    camera.close()
    if backend is not None:
        backend.close()
    for server in servers:
        server.stop()


def test_open_gives_identity_shape_and_settings(bench):
    cam = bench.camera
    assert cam.is_open and cam.state == "idle"
    assert cam.identity.model == bench.model and cam.identity.serial
    assert cam.n_pixels >= 1 and cam.n_bins >= 1
    assert isinstance(cam.settings, CameraSettings)
    if bench.firmware is not None:
        assert cam.identity.serial == SERIAL and (cam.n_pixels, cam.n_bins) == (W, H)
        assert cam.settings == CameraSettings()  # the SC-1's power-up values


def test_close_is_idempotent_and_closed_camera_refuses_work(bench):
    cam = bench.camera
    cam.close()
    cam.close()
    assert cam.state == "closed"
    with pytest.raises(DeviceStateError, match="not open"):
        cam.acquire(1)
    fresh = bench.make_camera()
    with fresh:
        assert fresh.is_open
    assert not fresh.is_open
    fresh.close()


@pytest.mark.parametrize("name, value", [
    ("time_range_s", 3e-9), ("time_range_s", "1ns"), ("mcp_gain", 64), ("mcp_gain", 2.5), ("mcp_gain", -1),
    ("exposure_s", 0.5e-3), ("exposure_s", 11.0), ("exposure_s", float("nan")), ("trigger_mode", 2),
    ("trigger_mode", "laser"), ("frames_summed", 0), ("frames_summed", 1001), ("frames_summed", 1.5),
    ("trigger_delay_s", -1e-12), ("trigger_delay_s", 21e-9), ("shutter_open", 2), ("no_such", 1),
])
@pytest.mark.slow
def test_invalid_settings_are_refused_before_anything_is_sent(bench, name, value):
    cam = bench.camera
    before = cam.settings
    with pytest.raises(InvalidParameterError) as info:
        cam.configure(**{name: value})
    assert name in str(info.value)
    assert cam.settings == before
    if bench.firmware is not None:
        assert bench.firmware.requests == []


def test_one_bad_value_stops_the_whole_configure(bench):
    before = bench.camera.settings
    with pytest.raises(InvalidParameterError, match="mcp_gain"):
        bench.camera.configure(exposure_s=0.02, mcp_gain=99)
    assert bench.camera.settings == before
    if bench.firmware is not None:
        assert bench.firmware.requests == []


def test_configure_round_trips_through_the_camera(bench):
    cam = bench.camera
    new = cam.configure(time_range_s=2e-9, mcp_gain=33, exposure_s=0.002, trigger_mode="external",
                        frames_summed=4, trigger_delay_s=3.5e-9, shutter_open=True)
    assert new == CameraSettings(2e-9, 33, 0.002, TriggerMode.EXTERNAL, 4, 3.5e-9, True)
    reread = cam._do_read_settings()  # what the camera itself now reports
    assert reread == new
    if bench.firmware is not None:
        assert bench.firmware.parameters()["frames_summed"] == 4.0


def test_nearly_equal_time_range_is_snapped_to_the_allowed_value(bench):
    assert bench.camera.configure(time_range_s=5e-9 * (1 + 1e-12)).time_range_s == 5e-9


def test_acquire_returns_n_good_frames_in_pixel_time_order(bench):
    cam = bench.camera
    cam.configure(exposure_s=0.002, frames_summed=3)
    frames = cam.acquire(4)
    assert len(frames) == 4 and all(isinstance(f, Frame) for f in frames)
    for f in frames:
        assert f.image.shape == (cam.n_pixels, cam.n_bins) and f.image.dtype == np.uint16
        assert not f.image.flags.writeable
        assert f.exposure_s == pytest.approx(0.002) and f.frames_summed == 3
    indices = [f.index for f in frames]
    assert indices == list(range(indices[0], indices[0] + 4))
    assert np.all(np.diff([f.timestamp_s for f in frames]) > 0)
    if bench.firmware is not None:
        for f in frames:
            ctx = FrameContext({}, f.index, 0, W, H, sweep_time_axis_s(1e-9, H))
            assert np.array_equal(f.image, ramp_pattern(ctx).astype(np.uint16))


def test_timestamps_mark_the_end_of_each_exposure(bench):
    """Frames follow each other by exposure x frames summed + 40 ms readout (the manual's timing)."""
    bench.need_sim()
    cam = bench.camera
    cam.configure(exposure_s=0.005, frames_summed=2)
    frames = cam.acquire(3)
    period = 0.005 * 2 + READOUT_S
    assert np.allclose(np.diff([f.timestamp_s for f in frames]), period, atol=1e-9)


def test_n_frames_is_validated(bench):
    for bad in (0, 65536, 1.5, "3"):
        with pytest.raises(InvalidParameterError, match="n_frames"):
            bench.camera.acquire(bad)


def test_time_axis_is_calibrated_increasing_and_slightly_non_linear(bench):
    cam = bench.camera
    cam.configure(time_range_s=1e-9)
    axis = cam.time_axis_s()
    assert axis.shape == (cam.n_bins,) and np.all(np.diff(axis) > 0)
    assert 0 < axis[0] and axis[-1] < 1e-9
    linear = (np.arange(cam.n_bins) + 0.5) * 1e-9 / cam.n_bins
    deviation = np.max(np.abs(axis - linear))
    assert 0 < deviation < 0.05e-9  # not linear, but close
    cam.configure(time_range_s=2e-9)
    assert cam.time_axis_s()[-1] > 1e-9  # re-read for the new range


def test_status_and_abort_when_idle(bench):
    cam = bench.camera
    st = cam.status()
    assert st.state == "idle" and st.last_error == 0 and st.frames_remaining == 0
    cam.abort()
    assert len(cam.acquire(1)) == 1


def test_saturation_flag_is_surfaced(bench):
    fw = bench.need_sim()

    def bright(ctx):
        img = ramp_pattern(ctx)
        img[1, 2] = 70000.0
        return img
    fw.image_source = bright
    frame = bench.camera.acquire(1)[0]
    assert frame.saturated and frame.image[1, 2] == 65535
    fw.image_source = ramp_pattern
    assert not bench.camera.acquire(1)[0].saturated


def test_settings_cannot_change_while_acquiring_and_abort_stops_it(bench):
    """During a (real-time) acquisition configure is refused as busy; abort() from another thread ends
    acquire() with AcquisitionAbortedError holding the frames that did arrive."""
    fw = bench.need_sim()
    fw.realistic_timing = True
    cam = bench.camera
    cam.configure(exposure_s=1e-3)
    result = {}

    def run():
        try:
            result["frames"] = cam.acquire(1000)
        except AcquisitionAbortedError as err:
            result["aborted"] = err

    worker = threading.Thread(target=run)
    worker.start()
    try:
        while cam.state != "acquiring" and worker.is_alive():
            threading.Event().wait(0.001)
        with pytest.raises(CameraBusyError):
            cam.configure(mcp_gain=5)
        with pytest.raises(CameraBusyError):
            cam.acquire(1)
        cam.abort()
    finally:
        worker.join(timeout=30)
    assert "aborted" in result, result
    assert len(result["aborted"].frames) < 1000
    assert cam.state == "idle"
    fw.realistic_timing = False
    assert cam.status().state == "idle"
    assert len(cam.acquire(2)) == 2


def test_unknown_serial_is_not_found(bench):
    bench.need_sim()
    with pytest.raises(DeviceNotFoundError, match="NOPE"):
        bench.make_camera(serial="NOPE").open()


@pytest.mark.slow
def test_sim_devices_process_serves_the_camera_and_galvo_to_another_process(tmp_path):
    """``nlos-lab sim-devices`` as its own process: this process finds the camera through
    NLOS_SC1_SIM, points the galvo over the printed pty, and the frame shows the lit scene."""
    import re
    import signal
    import subprocess
    import sys

    from nlos_lab.drivers.gd2 import GD2Galvo
    from nlos_lab.drivers.probe_camera import probe_camera
    from nlos_lab.sim_devices.usb_bridge import backend_from_env

    proc = subprocess.Popen(
        [sys.executable, "-m", "nlos_lab.sim_devices.run_rig", "--pixels", "24", "--bins", "128", "--scene", "patch",
         "--duration-s", "120", "--link-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("running"):
                break
        text = "".join(lines)
        camera = re.search(r"TCP bridge (127\.0\.0\.1:\d+)", text)
        pty = re.search(r"pty (\S+)", text)
        assert camera and pty, text
        os.environ["NLOS_SC1_SIM"] = camera.group(1)
        try:
            backend = backend_from_env()
        finally:
            del os.environ["NLOS_SC1_SIM"]
        assert "SC1SIM0001" in probe_camera("1209:5c01:SC1SIM0001", backend=backend)[0]
        with GD2Galvo(pty.group(1)) as galvo, SC1Camera(backend=backend) as cam:
            cam.configure(shutter_open=True, trigger_mode="external", mcp_gain=40)
            dark = cam.acquire(1)[0].image
            galvo.arm()
            galvo.point_at((0.0, 0.1, 0.0))
            lit = cam.acquire(1)[0].image
        assert dark.max() < 50 < lit.max()  # no beam before arming; the scene and calibration spot after
        backend.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        proc.stdout.close()


def test_an_implementation_missing_a_hook_cannot_be_made():
    """The hooks are abstract: a camera class that leaves one out fails when built, not at its first use."""
    class NoAbort(StreakCamera):
        def _do_open(self): ...
        def _do_close(self): ...
        def _do_sensor_shape(self): ...
        def _do_read_settings(self): ...
        def _do_configure(self, changes): ...
        def _do_acquire(self, n_frames, settings): ...
        def _do_time_axis(self): ...
        def _do_status(self): ...
        def _do_reconnect(self, timeout_s): ...

    with pytest.raises(TypeError, match="_do_abort"):
        NoAbort()
