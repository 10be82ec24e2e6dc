"""The table of device-setting limits is the one source: the interface, protocol validation, the SC-1 and GD-2
simulators and the drivers accept exactly the table's values and refuse the first value outside, and a camera
model with its own table (Hamamatsu RemoteEx) is validated against that table, not the SC-1's."""

import pytest
from nlos_lab.drivers import sc1_protocol as sc1_proto
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.sc1 import SC1Firmware
from nlos_lab.sim_devices.serial_servers import TcpServer
from nlos_lab.sim_devices.usb_backend import SimUSBBackend

from nlos_lab.acquisition.devices import validate_camera_setting
from nlos_lab.acquisition.limits import (
    DEFAULT_CAMERA_LIMITS,
    GD2_LIMITS,
    REMOTEEX_LIMITS,
    SC1_LIMITS,
    check_setting,
)
from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.errors import (
    CameraValueRefusedError,
    InvalidParameterError,
    LimitError,
    ProtocolFileError,
)

SCAN = "[scan]\npositions = 4\n"
NUMERIC = [lim.name for lim in SC1_LIMITS.items if lim.minimum is not None and lim.name != "n_frames"]
SC1_PARAM = {"time_range_s": sc1_proto.PARAM_TIME_RANGE, "mcp_gain": sc1_proto.PARAM_MCP_GAIN,
             "exposure_s": sc1_proto.PARAM_EXPOSURE, "frames_summed": sc1_proto.PARAM_FRAMES_SUMMED,
             "trigger_delay_s": sc1_proto.PARAM_TRIGGER_DELAY}


def _outside(lim):
    """Values just outside a numeric limit: one integer step, or a part in a thousand, beyond each end."""
    if lim.integer:
        return [lim.minimum - 1, lim.maximum + 1]
    below = lim.minimum - max(abs(lim.minimum) * 1e-3, 1e-15)
    return [below, lim.maximum * (1 + 1e-3)]


@pytest.fixture
def sc1():
    fw = SC1Firmware("SC1-LIMITS", width=8, height=6)
    backend = SimUSBBackend(fw)
    cam = SC1Camera(serial="SC1-LIMITS", backend=backend)
    cam.open()
    yield cam, fw
    cam.close()
    backend.close()


def _set_on_the_wire(cam, name, value):
    """SET_PARAM sent to the camera directly, past the interface's checks, so the simulator's own rules decide."""
    cam._ctrl_out(sc1_proto.SET_PARAM, SC1_PARAM[name], sc1_proto.pack_param(float(value)), f"SET_PARAM {name}")


# ------------------------------------------------------------------------------------------ time ranges
def test_every_table_time_range_is_accepted_by_interface_protocol_and_simulator(sc1):
    """Each listed sweep is a valid setting everywhere: the interface returns it, a protocol keeps it, and
    the simulated SC-1 stores it when it arrives over USB."""
    cam, fw = sc1
    for t in SC1_LIMITS["time_range_s"].choices:
        assert validate_camera_setting("time_range_s", t) == t
        assert parse_protocol(SCAN + f"[camera]\ntime_range_s = {t!r}\n").camera.time_range_s == t
        _set_on_the_wire(cam, "time_range_s", t)
        assert fw.parameters()["time_range_s"] == t
        assert cam.configure(time_range_s=t).time_range_s == t


@pytest.mark.parametrize("t", [3e-9, 0.2e-9, 20e-9])
def test_a_time_range_outside_the_table_is_refused_everywhere_naming_value_and_choices(sc1, t):
    """A sweep the SC-1 does not have (between two listed ones, or beyond the list) is refused by the
    interface and the protocol with a message that names it and the allowed ones, and the simulator
    refuses it on the wire as out of range."""
    cam, fw = sc1
    listed = "5e-10, 1e-09, 2e-09, 5e-09, 1e-08"
    with pytest.raises(InvalidParameterError) as info:
        cam.configure(time_range_s=t)
    assert f"{t!r}" in str(info.value) and listed in str(info.value)
    with pytest.raises(ProtocolFileError) as info:
        parse_protocol(SCAN + f"[camera]\ntime_range_s = {t!r}\n")
    assert f"time_range_s = {t!r}: allowed values are {listed}" in str(info.value)
    before = fw.parameters()["time_range_s"]
    with pytest.raises(CameraValueRefusedError):
        _set_on_the_wire(cam, "time_range_s", t)
    assert fw.parameters()["time_range_s"] == before


# ------------------------------------------------------------------------------------------ ranges
@pytest.mark.parametrize("name", NUMERIC)
def test_numeric_settings_accept_the_table_ends_and_refuse_just_beyond(sc1, name):
    """Both ends of each range are allowed by the interface, the protocol and the simulated SC-1; a value
    one step beyond either end is refused by all three."""
    cam, fw = sc1
    lim = SC1_LIMITS[name]
    for v in (lim.minimum, lim.maximum):
        assert validate_camera_setting(name, v) == v
        assert getattr(parse_protocol(SCAN + f"[camera]\n{name} = {v!r}\n").camera, name) == v
        _set_on_the_wire(cam, name, v)
        assert fw.parameters()[name] == v
    for v in _outside(lim):
        with pytest.raises(InvalidParameterError, match=name):
            validate_camera_setting(name, v)
        with pytest.raises(ProtocolFileError, match=f"{name} = .* is out of range"):
            parse_protocol(SCAN + f"[camera]\n{name} = {v!r}\n")
        with pytest.raises(CameraValueRefusedError):
            _set_on_the_wire(cam, name, v)


def test_trigger_and_shutter_choices_come_from_the_table():
    """The protocol's trigger words are the table's trigger modes; anything else is refused with them listed."""
    for word in SC1_LIMITS["trigger_mode"].choices:
        assert parse_protocol(SCAN + f"[camera]\ntrigger = '{word}'\n").camera.trigger == word
        assert check_setting(SC1_LIMITS, "trigger_mode", word.upper()) == word
    with pytest.raises(ProtocolFileError, match="allowed values are 'internal', 'external'"):
        parse_protocol(SCAN + "[camera]\ntrigger = 'auto'\n")
    assert check_setting(SC1_LIMITS, "shutter_open", 1) is True
    with pytest.raises(InvalidParameterError, match="unknown camera setting 'n_frames'"):
        check_setting(SC1_LIMITS, "n_frames", 3)


def test_frames_per_acquisition_come_from_the_table(sc1):
    """acquire(n) allows 1 ... the table's maximum; the first count beyond is refused before anything is sent."""
    cam, fw = sc1
    top = int(SC1_LIMITS["n_frames"].maximum)
    fw.requests.clear()
    with pytest.raises(InvalidParameterError, match=f"n_frames must be 1 ... {top} frames, got {top + 1}"):
        cam.acquire(top + 1)
    assert fw.requests == []


# ------------------------------------------------------------------------------------------ galvo
def test_galvo_codes_come_from_the_table():
    """The interface refuses a code one beyond the DAC range the table gives, with the board's own ERR number
    for an out-of-limits move; the simulated board refuses the same code on the wire."""
    lim = GD2_LIMITS["code"]
    sim = SimGD2(serial="GD2-LIMITS")
    server = TcpServer(sim)
    try:
        with GD2Galvo(server.url, reply_timeout_s=0.5) as galvo:
            assert galvo.device_limits is GD2_LIMITS
            assert galvo.limits_codes == (lim.minimum, lim.maximum)
            with pytest.raises(LimitError, match="DAC range") as info:
                galvo.check_codes(int(lim.maximum) + 1, 0)
            assert info.value.code == 4
            galvo.set_limits(int(lim.minimum), int(lim.maximum))
        assert sim.firmware.execute(f"LIM {int(lim.minimum)} {int(lim.maximum)}").body == "OK"
        assert sim.firmware.execute(f"LIM {int(lim.minimum) - 1} 0").body.startswith("ERR 3")
        assert sim.firmware.execute(f"LIM 0 {int(lim.maximum) + 1}").body.startswith("ERR 3")
    finally:
        server.stop()


# ------------------------------------------------------------------------------------------ RemoteEx
def test_remoteex_has_its_own_table_and_the_driver_validates_against_it():
    """A Hamamatsu unit (through the RemoteEx driver over TCP to the simulated server) is set to a 200 ps
    sweep, which its table lists and the SC-1's does not: the camera then runs at 200 ps, while the same
    value is refused for the SC-1 (default) table. A protocol checked against the RemoteEx camera's limits
    accepts it too."""
    t = 0.2e-9
    assert t in REMOTEEX_LIMITS["time_range_s"].choices
    assert SC1_LIMITS["time_range_s"].choice_for(t) is None
    with pytest.raises(InvalidParameterError, match="time_range_s must be one of"):
        validate_camera_setting("time_range_s", t)
    sim = SimRemoteEx(width=8, height=6).start()
    try:
        with RemoteExCamera("127.0.0.1", sim.port, reply_timeout_s=2.0) as cam:
            assert cam.allowed_time_ranges_s == pytest.approx(REMOTEEX_LIMITS["time_range_s"].choices)
            assert cam.configure(time_range_s=t).time_range_s == pytest.approx(t)
            assert sim.parameters()["time_range_s"] == pytest.approx(t)
            assert "DevParamSet(TD,Time Range,200 ps)" in sim.requests
            protocol = parse_protocol(SCAN + f"[camera]\ntime_range_s = {t!r}\n", camera_limits=cam.limits)
            assert protocol.camera.time_range_s == t
    finally:
        sim.stop()
    with pytest.raises(ProtocolFileError, match="allowed values are 5e-10"):
        parse_protocol(SCAN + f"[camera]\ntime_range_s = {t!r}\n")


def test_remoteex_limits_before_open_are_its_named_table():
    """Before the unit reports its own lists the driver checks against the RemoteEx table, and the default
    camera table is the SC-1's."""
    cam = RemoteExCamera("127.0.0.1", 1)
    assert cam.limits is REMOTEEX_LIMITS
    assert DEFAULT_CAMERA_LIMITS is SC1_LIMITS
    assert cam.gain_range == (int(REMOTEEX_LIMITS["mcp_gain"].minimum), int(REMOTEEX_LIMITS["mcp_gain"].maximum))
