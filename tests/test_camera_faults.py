"""SC-1 faults, each checked for the outcome a lab user needs (the driver on the simulated camera)."""

import errno

import numpy as np
import pytest
import usb.core
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.sim_devices.sc1 import FrameContext, SC1Firmware, ramp_pattern, sweep_time_axis_s
from nlos_lab.sim_devices.usb_backend import SimUSBBackend
from nlos_lab.sim_devices.usb_bridge import DeviceServer, backend_for

from nlos_lab.acquisition.devices import (
    CameraBusyError,
    CameraDisconnectedError,
    CameraValueRefusedError,
    FrameTransferError,
    NoTriggerError,
    TubeProtectionError,
    UnknownRequestError,
)
from nlos_lab.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceRefusedError,
    DeviceStateError,
    DeviceTimeoutError,
    InvalidParameterError,
)

W, H = 16, 12


def _expected(frame):
    ctx = FrameContext({}, frame.index, 0, W, H, sweep_time_axis_s(1e-9, H))
    return ramp_pattern(ctx).astype(np.uint16)


@pytest.fixture
def fw():
    return SC1Firmware("SC1-FAULTS", width=W, height=H)


@pytest.fixture
def cam(fw):
    with SC1Camera(serial="SC1-FAULTS", backend=SimUSBBackend(fw), max_frame_retries=3) as camera:
        yield camera


# ------------------------------------------------------------------------------------ disconnect
def test_disconnect_mid_frame_raises_a_clear_disconnected_error_and_keeps_good_frames(cam, fw):
    fw.faults.disconnect_mid_frame = 2          # the third frame is cut halfway
    with pytest.raises(CameraDisconnectedError, match="dropped off the USB bus") as info:
        cam.acquire(5)
    err = info.value
    assert isinstance(err, DeviceDisconnectedError)
    assert [f.index for f in err.frames] == [0, 1]
    assert all(np.array_equal(f.image, _expected(f)) for f in err.frames)
    cause = err.__cause__
    while cause is not None and not isinstance(cause, usb.core.USBError):
        cause = cause.__cause__
    assert cause is not None and cause.errno == errno.ENODEV
    assert cam.state == "disconnected"
    requests_before = len(fw.requests)
    with pytest.raises(DeviceDisconnectedError, match="reconnect"):
        cam.acquire(1)
    with pytest.raises(DeviceDisconnectedError):
        cam.configure(mcp_gain=3)
    assert len(fw.requests) == requests_before   # refused without touching the bus


def test_disconnect_after_part_of_a_large_frame_was_received_drops_the_partial_frame():
    """A frame bigger than one 64 KiB read: the first read succeeds, the camera leaves during the second."""
    fw = SC1Firmware("SC1-BIG", width=64, height=1024)   # 131 136 bytes per transfer
    fw.faults.disconnect_mid_frame = 1
    with SC1Camera(backend=SimUSBBackend(fw)) as cam:
        with pytest.raises(CameraDisconnectedError) as info:
            cam.acquire(3)
        assert fw.bytes_before_disconnect == 65536            # the driver held half a frame
        assert [f.index for f in info.value.frames] == [0]    # ... and returned none of it
        fw.replug()
        cam.reconnect(timeout_s=1.0)
        frames = cam.acquire(2)
    assert [f.index for f in frames] == [0, 1]
    for f in frames:
        ctx = FrameContext({}, f.index, 0, 64, 1024, sweep_time_axis_s(1e-9, 1024))
        assert np.array_equal(f.image, ramp_pattern(ctx).astype(np.uint16))


def test_after_replug_reconnect_finds_the_camera_at_its_new_address(cam, fw):
    cam.configure(mcp_gain=21, exposure_s=0.003, shutter_open=True)
    cam.acquire(3)
    old_address = fw.address
    fw.faults.disconnect_mid_frame = 0
    with pytest.raises(DeviceDisconnectedError):
        cam.acquire(1)
    fw.replug()
    assert fw.address != old_address
    cam.reconnect(timeout_s=1.0)
    assert cam.state == "idle"
    # the camera came back at power-up values; the driver restored what the user had set
    params = fw.parameters()
    assert (params["mcp_gain"], params["exposure_s"], params["shutter_open"]) == (21.0, 0.003, 1.0)
    frames = cam.acquire(2)
    assert [f.index for f in frames] == [0, 1]    # frame index reset by the power cycle
    assert all(np.array_equal(f.image, _expected(f)) for f in frames)


def test_reconnect_gives_up_with_not_found_when_the_camera_stays_away(cam, fw):
    fw.unplug()
    with pytest.raises(DeviceDisconnectedError):
        cam.status()
    with pytest.raises(DeviceNotFoundError, match="did not come back"):
        cam.reconnect(timeout_s=0.1)
    fw.replug()
    cam.reconnect(timeout_s=1.0)
    assert cam.status().state == "idle"


def test_unplugged_camera_is_not_found_on_open(fw):
    fw.unplug()
    with pytest.raises(DeviceNotFoundError, match="1209:5c01"):
        SC1Camera(backend=SimUSBBackend(fw)).open()


def test_bridge_server_going_away_is_a_disconnect(fw):
    server = DeviceServer(fw).start()
    backend = backend_for(server.address)
    cam = SC1Camera(backend=backend).open()
    try:
        assert len(cam.acquire(1)) == 1
        server.stop()
        with pytest.raises(DeviceDisconnectedError):
            cam.acquire(1)
    finally:
        cam.close()
        backend.close()


# ------------------------------------------------------------------------------------ damaged frames
def test_a_crc_error_never_yields_a_frame_with_bad_data(cam, fw):
    fw.faults.crc_errors = 1
    frames = cam.acquire(3)
    assert len(frames) == 3
    assert cam.damaged_frames == 1
    assert [f.index for f in frames] == [1, 2, 3]     # frame 0 was dropped, a replacement taken
    for f in frames:
        assert np.array_equal(f.image, _expected(f))
    starts = [r for r in fw.requests if r[1] == 0x20]
    assert [r[2] for r in starts] == [3, 1]            # START 3, then START 1 for the damaged one


def test_header_damage_is_dropped_and_retaken(cam, fw):
    fw.faults.header_errors = 2
    frames = cam.acquire(2)
    assert [f.index for f in frames] == [2, 3]
    assert all(np.array_equal(f.image, _expected(f)) for f in frames)


def test_persistent_crc_errors_end_in_a_clear_error_after_bounded_retries(cam, fw):
    fw.faults.crc_errors = 1000
    with pytest.raises(FrameTransferError, match="3 re-acquisitions") as info:
        cam.acquire(2)
    assert isinstance(info.value, DeviceProtocolError)
    assert info.value.frames == []
    assert len([r for r in fw.requests if r[1] == 0x20]) == 1 + 3


# ------------------------------------------------------------------------------------ STALLs
@pytest.mark.parametrize("code, error", [
    (1, CameraValueRefusedError), (2, CameraBusyError), (3, NoTriggerError), (4, TubeProtectionError),
    (5, UnknownRequestError),
])
def test_a_stall_becomes_the_error_that_get_status_names(cam, fw, code, error):
    fw.faults.stall_next = code
    with pytest.raises(error) as info:
        cam.configure(mcp_gain=9)
    assert info.value.code == code
    assert isinstance(info.value, DeviceRefusedError)
    assert isinstance(info.value.__cause__, usb.core.USBError) and info.value.__cause__.errno == errno.EPIPE
    assert cam.settings.mcp_gain == 0  # not applied: the kept state matches the camera


def test_value_refused_is_also_an_invalid_parameter_and_busy_is_a_state_error():
    assert issubclass(CameraValueRefusedError, InvalidParameterError)
    assert issubclass(CameraBusyError, DeviceStateError)


def test_an_out_of_range_value_reaching_the_camera_is_refused_by_it(cam, fw):
    """The firmware's own range check (the driver's hook called directly, bypassing validation)."""
    with pytest.raises(CameraValueRefusedError, match="value out of range"):
        cam._do_configure({"mcp_gain": 99})
    assert fw.parameters()["mcp_gain"] == 0.0


def test_another_program_acquiring_makes_configure_busy(cam, fw):
    other = usb.core.find(idVendor=0x1209, idProduct=0x5C01, backend=SimUSBBackend(fw))
    other.ctrl_transfer(0x40, 0x20, 5, 0, None)         # someone else's START
    with pytest.raises(CameraBusyError, match="busy"):
        cam.configure(exposure_s=0.5)
    other.ctrl_transfer(0x40, 0x21, 0, 0, None)         # their ABORT
    assert cam.configure(exposure_s=0.5).exposure_s == 0.5


def test_stall_on_start_raises_before_any_frame(cam, fw):
    fw.faults.stall_next = 2
    with pytest.raises(CameraBusyError, match="START"):
        cam.acquire(2)
    assert cam.state == "idle" and len(cam.acquire(1)) == 1


def test_a_camera_that_never_sends_its_frame_times_out_with_a_clear_error(fw):
    fw.faults.stuck = True
    with SC1Camera(backend=SimUSBBackend(fw), control_timeout_ms=50, poll_s=0.01) as cam:
        cam.configure(exposure_s=1e-3)
        with pytest.raises(DeviceTimeoutError, match="no frame from the SC-1") as info:
            cam.acquire(2)
        assert info.value.frames == []
        assert cam.status().state == "exposing"
        cam.abort()
        fw.faults.stuck = False
        assert len(cam.acquire(1)) == 1


# ------------------------------------------------------------------------------------ triggers, tube
def test_missed_triggers_are_flagged_on_the_frames_they_hit(cam, fw):
    cam.configure(trigger_mode="external")
    fw.faults.missed_triggers = 2
    frames = cam.acquire(3)
    assert [f.missed_trigger for f in frames] == [True, True, False]
    assert all(np.array_equal(f.image, _expected(f)) for f in frames)


def test_no_laser_sync_in_external_mode_raises_no_trigger(cam, fw):
    cam.configure(trigger_mode="external")
    fw.faults.laser_sync = False
    with pytest.raises(NoTriggerError, match="laser sync"):
        cam.acquire(2)
    assert cam.status().last_error == 3
    fw.faults.laser_sync = True
    assert len(cam.acquire(1)) == 1


def test_tube_protection_stops_the_acquisition_and_the_kept_settings_follow_the_camera(cam, fw):
    cam.configure(mcp_gain=50, shutter_open=True)
    fw.faults.tube_protection_at_frame = 1
    with pytest.raises(TubeProtectionError, match="shutter") as info:
        cam.acquire(4)
    assert len(info.value.frames) == 1
    assert cam.settings.mcp_gain == 0 and cam.settings.shutter_open is False
    st = cam.status()
    assert st.state == "error" and st.last_error == 4


def test_overexposure_trips_tube_protection_by_itself(cam, fw):
    """More than 5 % of the pixels at 65535 with the shutter open: the camera protects the tube."""
    fw.image_source = lambda ctx: np.full((ctx.width, ctx.height), 1e6)
    cam.configure(mcp_gain=63, shutter_open=True)
    with pytest.raises(TubeProtectionError):
        cam.acquire(1)
    assert cam.settings.shutter_open is False and cam.settings.mcp_gain == 0
    assert cam.status().last_error == 4
    fw.image_source = ramp_pattern
    cam.configure(shutter_open=True, mcp_gain=10)        # the user recovers by re-opening the shutter
    assert len(cam.acquire(1)) == 1
