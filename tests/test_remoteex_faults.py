"""RemoteEx faults, each checked for the outcome a lab user needs (the driver on the simulated RemoteEx server).

Short reply timeouts are passed to the driver so that no test waits the manual's 5 s.
"""

import threading

import numpy as np
import pytest
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.sc1 import FrameContext, ramp_pattern

from nlos_lab.acquisition.devices import (
    AcquisitionAbortedError,
    CameraValueRefusedError,
    FrameTransferError,
)
from nlos_lab.errors import DeviceDisconnectedError, DeviceNotFoundError, DeviceTimeoutError

W, H = 16, 12


def _expected(frame):
    return ramp_pattern(FrameContext({}, frame.index, 0, W, H, np.zeros(H))).astype(np.uint16)


@pytest.fixture
def sim():
    server = SimRemoteEx(width=W, height=H).start()
    yield server
    server.stop()


def _camera(sim, **kw):
    kw.setdefault("reply_timeout_s", 0.3)
    kw.setdefault("poll_s", 0.02)
    return RemoteExCamera("127.0.0.1", sim.port, **kw)


@pytest.fixture
def cam(sim):
    with _camera(sim) as camera:
        yield camera


# ------------------------------------------------------------------------------------ lost replies
@pytest.mark.slow
def test_lost_acqstart_reply_while_acquiring_is_not_resent_and_the_frame_arrives(sim, cam):
    """The reply to AcqStart is lost while the (real-time) acquisition runs: after the timeout the driver
    reconnects, AsyncCommandStatus() shows it active, and the driver waits for it instead of starting
    another: one AcqStart reaches the camera, one frame comes back."""
    sim.realistic_timing = True
    cam.configure(exposure_s=1.0)                # still running when the 0.3 s reply timeout has passed
    sim.faults.drop_reply_to = "AcqStart"
    starts = sim.acq_starts
    (frame,) = cam.acquire(1)
    assert sim.acq_starts - starts == 1
    assert cam.reconnects == 1
    assert [r for r in sim.requests if r.startswith("AcqStart")] == ["AcqStart(Acquire)"]
    assert sim.requests[sim.requests.index("AcqStart(Acquire)") + 1] == "AsyncCommandStatus()"
    assert np.array_equal(frame.image, _expected(frame))


@pytest.mark.slow
def test_lost_acqstart_reply_after_the_acquisition_ended_uses_its_notice(sim, cam):
    """Instant camera: the acquisition ends (its EndAcq notice arrives) but the reply is lost; the driver
    still does not start a second acquisition."""
    sim.faults.drop_reply_to = "AcqStart"
    starts = sim.acq_starts
    frames = cam.acquire(2)
    assert sim.acq_starts - starts == 2 and [f.index for f in frames] == [0, 1]


@pytest.mark.slow
def test_lost_reply_to_a_setting_is_sent_again_only_after_the_status(sim, cam):
    sim.faults.drop_reply_to = "DevParamSet"
    cam.configure(mcp_gain=12)
    assert sim.parameters()["mcp_gain"] == 12.0 and cam.settings.mcp_gain == 12
    sets = [i for i, r in enumerate(sim.requests) if r == "DevParamSet(TD,MCP Gain,12)"]
    assert len(sets) == 2 and sim.requests[sets[0] + 1] == "AsyncCommandStatus()"


@pytest.mark.slow
def test_slow_appstart_waits_for_the_long_timeout(sim):
    sim.app_running = False
    sim.faults.app_start_delay_s = 0.6           # longer than the ordinary reply timeout
    with _camera(sim, app_start_timeout_s=3.0) as cam:
        assert cam.identity.firmware.startswith("HPD-TA")
    assert sim.requests.count("AppStart()") == 1


@pytest.mark.slow
def test_appstart_that_never_finishes_is_a_clear_timeout(sim):
    sim.app_running = False
    sim.faults.app_start_delay_s = 1.0
    with pytest.raises(DeviceTimeoutError, match=r"AppStart\(\) within 0.4 s"):
        _camera(sim, app_start_timeout_s=0.4).open()
    assert sim.requests.count("AppStart()") == 1


# ------------------------------------------------------------------------------------ EC 7 on start
def test_ec7_on_start_stops_the_running_acquisition_and_starts_again(sim, cam):
    sim.faults.busy_on_start = 1                 # Live left running on the camera PC
    frames = cam.acquire(2)
    assert len(frames) == 2 and all(np.array_equal(f.image, _expected(f)) for f in frames)
    first = sim.requests.index("AcqStop(5000)")
    assert sim.requests[first - 1] == "AcqStart(Acquire)" and "AsyncCommandStatus()" in sim.requests[first:]
    assert sim.running is None


# ------------------------------------------------------------------------------------ broken images
def test_connection_closed_mid_image_reconnects_and_reacquires_no_partial_frame(sim, cam):
    sim.faults.close_mid_image = 1
    frames = cam.acquire(3)
    assert len(frames) == 3 and all(np.array_equal(f.image, _expected(f)) for f in frames)
    assert cam.reconnects == 1 and cam.images_dropped == 1
    assert sim.acq_starts == 4 and sim.images_sent == 3       # one frame taken again; the cut one never used
    assert cam.state == "idle"


@pytest.mark.slow
def test_short_transfer_is_dropped_and_the_frame_taken_again(sim, cam):
    sim.faults.short_transfer = 1
    frames = cam.acquire(2)
    assert all(np.array_equal(f.image, _expected(f)) for f in frames) and cam.images_dropped == 1


def test_transfers_that_keep_failing_end_with_the_good_frames_attached(sim):
    with _camera(sim, max_image_retries=2) as cam:
        cam.acquire(1)
        sim.faults.close_mid_image = 10
        with pytest.raises(FrameTransferError, match="failed 3 times") as info:
            cam.acquire(2)
        assert info.value.frames == []
        sim.faults.close_mid_image = 0
        assert len(cam.acquire(1)) == 1          # the camera is usable again


def test_server_gone_is_a_disconnect_and_reconnect_finds_it_again(sim, cam):
    port = sim.port
    cam.configure(mcp_gain=20, exposure_s=0.002)
    sim.stop()
    with pytest.raises(DeviceDisconnectedError, match="reconnect"):
        cam.acquire(1)
    assert cam.state == "disconnected"
    again = SimRemoteEx(width=W, height=H, port=port).start()
    try:
        cam.reconnect(timeout_s=2)
        assert again.parameters()["mcp_gain"] == 20.0 and again.parameters()["exposure_s"] == 0.002
        assert again.td["Mode"] == "Focus"          # the restarted application came up focusing
        assert len(cam.acquire(1)) == 1
        assert again.td["Mode"] == "Operate" and again.parameters()["mcp_gain"] == 20.0
    finally:
        cam.close()
        again.stop()


def test_no_server_is_not_found():
    with pytest.raises(DeviceNotFoundError, match="no RemoteEx server answers at 127.0.0.1:1"):
        RemoteExCamera("127.0.0.1", 1, connect_timeout_s=0.5).open()


# ------------------------------------------------------------------------------------ device limits
def test_value_the_device_refuses_is_reported_and_the_settings_stay_true(sim, cam):
    sim.gain_max = 30                            # the unit was swapped for one with a smaller range
    with pytest.raises(CameraValueRefusedError, match=r"MCP Gain,45.*EC 10"):
        cam.configure(mcp_gain=45)
    assert cam.settings.mcp_gain == 0 and sim.parameters()["mcp_gain"] == 0.0


def test_ranges_come_from_the_device():
    sim = SimRemoteEx(width=W, height=H, time_ranges=("1 ns", "2 ns"), gain_max=40).start()
    try:
        with _camera(sim) as cam:
            assert cam.allowed_time_ranges_s == (1e-9, 2e-9) and cam.gain_range == (0, 40)
            with pytest.raises(Exception, match="mcp_gain must be 0 ... 40"):
                cam.configure(mcp_gain=41)
            with pytest.raises(Exception, match="time ranges"):
                cam.configure(time_range_s=5e-9)
    finally:
        sim.stop()


# ------------------------------------------------------------------------------------ MCP gain safety
def test_gain_is_zero_after_an_abort(sim, cam):
    sim.realistic_timing = True
    cam.configure(mcp_gain=40, exposure_s=0.05, shutter_open=True)
    result = {}

    def run():
        try:
            cam.acquire(100)
        except AcquisitionAbortedError as err:
            result["err"] = err
    worker = threading.Thread(target=run)
    worker.start()
    while cam.state != "acquiring":
        threading.Event().wait(0.005)
    threading.Event().wait(0.15)
    cam.abort()
    worker.join(timeout=10)
    assert "err" in result
    assert sim.parameters()["mcp_gain"] == 0.0 and cam.settings.mcp_gain == 0
    assert sim.running is None
    cam.configure(mcp_gain=40)                   # the next scan sets it again
    assert sim.parameters()["mcp_gain"] == 40.0


def test_gain_is_zero_before_focus_even_when_focus_is_asked_again(sim, cam):
    """RemoteEx itself lowers the gain only on Operate -> Focus; the driver lowers it first every time."""
    assert cam.mode == "Focus"                   # the simulated unit powers up in Focus
    cam.configure(mcp_gain=30)                   # someone raised the gain while focusing
    cam.set_mode("focus")                        # Focus asked again: RemoteEx would keep gain 30
    assert sim.parameters()["mcp_gain"] == 0.0 and cam.settings.mcp_gain == 0
    assert sim.gain_log[-2:] == [("gain", 0), ("mode Focus", 0)]
    cam.set_mode("operate")
    cam.configure(mcp_gain=30)
    cam.set_mode("focus")
    assert sim.gain_log[-2:] == [("gain", 0), ("mode Focus", 0)]


def test_acquire_switches_a_focusing_unit_to_operate_with_the_gain_kept(sim, cam):
    cam.configure(mcp_gain=25)
    cam.acquire(1)
    assert cam.mode == "Operate" and sim.td["Mode"] == "Operate" and sim.parameters()["mcp_gain"] == 25.0


def test_close_sets_the_gain_to_zero(sim):
    with _camera(sim) as cam:
        cam.configure(mcp_gain=35)
    assert sim.parameters()["mcp_gain"] == 0.0
    with _camera(sim, zero_gain_on_close=False) as cam:
        cam.configure(mcp_gain=35)
    assert sim.parameters()["mcp_gain"] == 35.0


def test_readout_binning_and_subarray():
    sim = SimRemoteEx(width=W, height=H).start()
    try:
        with _camera(sim) as cam:
            assert cam.set_readout(binning=2, h_offset=4, h_width=8) == (4, 6)
            frame = cam.acquire(1)[0]
            full = _expected(frame).astype(np.int64)[4:12, :]
            binned = full.reshape(4, 2, 6, 2).sum(axis=(1, 3))
            assert np.array_equal(frame.image, np.minimum(binned, 65535))
            assert cam.time_axis_s().shape == (6,)
    finally:
        sim.stop()


def test_analog_integration_delivers_32_bit_pixels_read_as_the_same_counts(sim):
    with _camera(sim, acquisition_mode="AI") as cam:
        cam.configure(exposure_s=0.003, frames_summed=2)
        frame = cam.acquire(1)[0]
    assert sim.tabs["AI"]["NrExposures"] == "2" and sim.tabs["Acquire"]["NrExposures"] == "1"
    assert frame.image.dtype == np.uint16 and np.array_equal(frame.image, _expected(frame))
    assert "AcqStart(AI)" in sim.requests
