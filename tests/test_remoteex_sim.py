"""The simulated HPD-TA answers in the real reply layouts, awkward parts included, and the driver reads
them: the readout's identity from a CameraInfo reply holding CR LF (sent split between a CR and its LF),
EC 5 warnings when the shutter opens, ring-buffer images with the camera's time stamps, synchroscan units
whose time ranges are IDs, µs ranges whose scaling table is in µs, and the manual's location aliases."""

import socket

import numpy as np
import pytest
from nlos_lab.drivers.probe_camera import probe_camera
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.sim_devices.remoteex import SimRemoteEx, scaling_table_s

from nlos_lab.errors import DeviceProtocolError

W, H = 8, 6


@pytest.fixture
def sim():
    server = SimRemoteEx(width=W, height=H).start()
    yield server
    server.stop()


def _camera(sim, **kw):
    return RemoteExCamera("127.0.0.1", sim.port, reply_timeout_s=2.0, poll_s=0.02, **kw)


def _ends(got: bytes) -> int:
    """Messages ended in ``got``: CRs not followed by LF (the last byte counts when it is a CR)."""
    return got.count(b"\r") - got.count(b"\r\n")


def _raw(sim, *commands):
    """Send commands one by one on a bare socket; the greeting and replies exactly as the simulator sends them."""
    with socket.create_connection(("127.0.0.1", sim.port), timeout=2) as conn, \
            socket.create_connection(("127.0.0.1", sim.data_port), timeout=2):
        got = b""
        for done, cmd in enumerate(commands, start=2):      # the greeting, then one reply per command
            conn.sendall(cmd.encode("latin-1") + b"\r")
            while not (got.endswith(b"\r") and _ends(got) >= done):
                got += conn.recv(4096)
    return got.decode("latin-1")


def test_readout_identity_warnings_and_ring_buffer_through_the_driver(sim):
    with _camera(sim) as cam:
        assert cam.readout_info == {"model": "OrcaFlash 4.0 V3", "product_number": "C13440-20C",
                                    "serial": "SIM-301730", "firmware": "4.20.B (sim)",
                                    "version": "4.20.B03-A19-B02-4.02 (sim)"}
        assert "readout OrcaFlash 4.0 V3 C13440-20C serial SIM-301730" in cam.identity.firmware
        assert not cam.warnings
        cam.configure(shutter_open=True)
        assert list(cam.warnings) == ["Shutter opened, protect the photocathode from bright light"]
        assert cam.settings.shutter_open
        cam.configure(exposure_s=0.005, frames_summed=2)
        frames = cam.acquire(2)
    assert [f.index for f in frames] == [0, 1]
    assert np.diff([f.timestamp_s for f in frames]) == pytest.approx(0.005 * 2 + 0.040, abs=1e-9)
    assert "ImgRingBufferGet(Data,0)" in sim.requests and "ImgDataGet(current,Data)" not in sim.requests


def test_the_simulator_frames_replies_in_the_real_layouts(sim):
    got = _raw(sim, "CamParamGet(Setup,CameraInfo)", "DevParamInfoEx(Streakcamera,MCP Gain)",
               "DevParamInfoEx(Delaybox,Trig. Mode)", "CamParamInfoEx(Setup,Binning)", "DevParamInfo(TD,MCP Gain)",
               "AsyncCommandStatus()")
    assert got.startswith("RemoteEx Ready\r0,CamParamGet,OrcaFlash 4.0 V3\r\nProduct number: C13440-20C\r\n")
    assert "\r0,DevParamInfoEx,1,1,MCP Gain,0,1,0,63\r" in got
    assert "\r0,DevParamInfoEx,1,1,Trig. Mode,Internal,2,2,Internal,External\r" in got
    assert "\r0,CamParamInfoEx,Binning,1 x 1,2,3,1 x 1,2 x 2,4 x 4\r" in got
    assert "\r0,DevParamInfo,MCP Gain,0,1,0,63\r" in got
    assert got.endswith("\r0,AsyncCommandStatus,0,0,0\r")


def test_synchroscan_unit_needs_the_benchs_ids_and_gives_its_table_in_ps():
    ids = {1: 0.2e-9, 2: 0.5e-9, 3: 1e-9, 4: 2e-9, 5: 5e-9}
    sim = SimRemoteEx(width=W, height=H, synchroscan_ranges_s=ids).start()
    try:
        with pytest.raises(DeviceProtocolError, match="time range ID .* synchroscan.*time_range_ids_s"):
            _camera(sim).open()
        with _camera(sim, time_range_ids_s=ids) as cam:
            assert cam.synchroscan and cam.allowed_time_ranges_s == pytest.approx(sorted(ids.values()))
            assert cam.settings.time_range_s == pytest.approx(1e-9)
            cam.configure(time_range_s=2e-9)
            assert sim.td["Time Range"] == "4" and "DevParamSet(TD,Time Range,4)" in sim.requests
            axis = cam.time_axis_s()
        assert np.allclose(axis, scaling_table_s(2e-9, H), rtol=1e-6, atol=0)
    finally:
        sim.stop()


def test_a_microsecond_range_is_set_by_its_own_name_and_its_table_read_in_microseconds():
    sim = SimRemoteEx(width=W, height=H, time_ranges=("500 ns", "1 µs")).start()
    try:
        with _camera(sim) as cam:
            cam.configure(time_range_s=1e-6)
            assert sim.td["Time Range"] == "1 µs"
            axis = cam.time_axis_s()
        assert np.allclose(axis, scaling_table_s(1e-6, H), rtol=1e-6, atol=0)
    finally:
        sim.stop()


def test_probe_prints_the_readout(sim):
    lines = probe_camera(sim.address)
    assert any(line.startswith("  readout: OrcaFlash 4.0 V3 C13440-20C serial SIM-301730") for line in lines)
