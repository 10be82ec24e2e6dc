"""RemoteEx wire protocol, byte for byte: every command the driver sends and how it reads what comes back.

A scripted server (two TCP ports, as the manual's command and data ports) plays recorded exchanges: it
checks each command's exact bytes and answers with bytes written out here in the layouts of the manual's
section "Reply layouts (as real systems send them)" (shared/devices/hamamatsu-remoteex.md), not taken from
the code under test. The scripts include notices and EC 5 warnings arriving between a command and its
reply, replies split across TCP segments (one right between the CR and the LF inside the CameraInfo reply),
and images and scaling tables delivered on the data port in several pieces.
"""

import socket
import struct
import threading
import time

import numpy as np
import pytest
from nlos_lab.drivers import remoteex_protocol as proto
from nlos_lab.drivers.remoteex import RemoteExCamera, parse_address

from nlos_lab.acquisition.devices import (
    CameraBusyError,
    CameraSettings,
    CameraValueRefusedError,
    TriggerMode,
    UnknownRequestError,
)
from nlos_lab.errors import DeviceProtocolError, InvalidParameterError

P, T = 8, 6          # pixels (a row on the wire), time rows


class ScriptedServer:
    """Plays ``script``: ("expect", bytes) on the command port, ("send", bytes | [segments]) to it,
    ("data", bytes | [segments]) to the data port, ("wait_reconnect",) for the host's next connection
    pair, ("silence", s). Records every command byte received."""

    def __init__(self, script):
        self.script = list(script)
        self.received = bytearray()
        self.errors: list[str] = []
        self._cmd_l = self._data_l = None
        for _ in range(50):
            cmd = socket.create_server(("127.0.0.1", 0))
            try:
                data = socket.create_server(("127.0.0.1", cmd.getsockname()[1] + 1))
            except OSError:
                cmd.close()
                continue
            self._cmd_l, self._data_l = cmd, data
            break
        self.port = self._cmd_l.getsockname()[1]
        self.connections = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _accept(self):
        self._cmd_l.settimeout(10)
        self._data_l.settimeout(10)
        cmd, _ = self._cmd_l.accept()
        cmd.sendall(b"RemoteEx Ready\r")
        data, _ = self._data_l.accept()
        data.sendall(b"RemoteEx Data Ready\r")
        cmd.settimeout(10)
        self.connections += 1
        return cmd, data

    @staticmethod
    def _send(sock, payload):
        parts = payload if isinstance(payload, list) else [payload]
        for part in parts:
            sock.sendall(part)
            if len(parts) > 1:
                time.sleep(0.02)        # separate TCP segments

    def _run(self):
        socks = []
        try:
            self._play(socks)
        except Exception as err:  # noqa: BLE001 - reported by check()
            self.errors.append(f"{type(err).__name__}: {err}")
        finally:
            for s in socks:
                s.close()

    def _play(self, socks):
        cmd, data = self._accept()
        socks += [cmd, data]
        for step in self.script:
            kind = step[0]
            if kind == "expect":
                want = step[1]
                got = bytearray()
                while len(got) < len(want):
                    chunk = cmd.recv(len(want) - len(got))
                    if not chunk:
                        break
                    got += chunk
                self.received += got
                if bytes(got) != want:
                    self.errors.append(f"expected {want!r}, got {bytes(got)!r}")
                    return
            elif kind == "send":
                self._send(cmd, step[1])
            elif kind == "data":
                self._send(data, step[1])
            elif kind == "silence":
                time.sleep(step[1])
            elif kind == "wait_reconnect":
                cmd, data = self._accept()
                socks += [cmd, data]
        cmd.settimeout(0.3)
        try:
            extra = cmd.recv(4096)
        except OSError:
            extra = b""
        if extra:
            self.errors.append(f"unexpected bytes after the script: {extra!r}")

    def check(self):
        self.thread.join(timeout=10)
        self._cmd_l.close()
        self._data_l.close()
        assert not self.thread.is_alive(), "script did not finish"
        assert not self.errors, self.errors


def ex(command: bytes, *replies):
    """One exchange: the exact command bytes, then what the server sends back."""
    return [("expect", command)] + [("send", r) for r in replies]


READ_SETTINGS = (
    ex(b"DevParamGet(TD,Time Range)\r", b"0,DevParamGet,1 ns\r")
    + ex(b"DevParamGet(TD,Mode)\r", b"0,DevParamGet,Operate\r")
    + ex(b"DevParamGet(Del,Trig. Mode)\r", b"0,DevParamGet,External\r")
    + ex(b"DevParamGet(TD,Shutter)\r", b"0,DevParamGet,Closed\r")
    + ex(b"DevParamGet(TD,MCP Gain)\r", b"0,DevParamGet,0\r")
    + ex(b"CamParamGet(Acquire,Exposure)\r", b"0,CamParamGet,10 ms\r")
    + ex(b"CamParamGet(Acquire,NrExposures)\r", b"0,CamParamGet,1\r")
    + ex(b"DevParamGet(Del,Delay A)\r", b"0,DevParamGet,0 ns\r")
)
"""The driver reading the unit's settings back (at open, and after a refused change)."""

CAMERA_INFO = (b"0,CamParamGet,OrcaFlash 4.0 V3\r\nProduct number: C13440-20C\r\nSerial number: 301730\r\n"
               b"Firmware: 4.20.B\r\nVersion: 4.20.B03-A19-B02-4.02\r")
OPEN = (
    ex(b"AppInfo(Version)\r", b"0,AppInfo,9.5.0 pf3\r")
    + ex(b"DevParamGet(TD,Device)\r", b"0,DevParamGet,C5680\r")
    + ex(b"DevParamGet(TD,Serial Number)\r", b"0,DevParamGet,S-1234\r")
    # CR LF inside one reply, and the reply split right between a CR and its LF
    + ex(b"CamParamGet(Setup,CameraInfo)\r", [CAMERA_INFO[:31], CAMERA_INFO[31:]])
    # a reply split across three TCP segments, in the real layout
    + ex(b"DevParamInfoEx(TD,Time Range)\r",
         [b"0,DevParamInfoEx,1,1,Time Ra", b"nge,1 ns,2,4,500 ps,1 ns,", b"2 ns,5 ns\r"])
    + ex(b"DevParamInfoEx(TD,MCP Gain)\r", b"0,DevParamInfoEx,1,1,MCP Gain,0,1,0,63\r")
    # a notice and an EC 5 warning arrive between the command and its reply
    + ex(b"AcqAcqMonitor(All)\r", b"4,Livemonitor,RingBuffer,17\r", b"5,Shutter opened, close it\r",
         b"0,AcqAcqMonitor\r")
    + ex(b"CamParamGet(Setup,Binning)\r", b"0,CamParamGet,2 x 2\r")
    + ex(b"CamParamGet(Setup,HWidth)\r", b"0,camparamget,16\r")      # names match case-insensitively
    + ex(b"CamParamGet(Setup,VWidth)\r", b"0,CamParamGet,12\r")
    + READ_SETTINGS
)
CLOSE = ex(b"DevParamSet(TD,MCP Gain,0)\r", b"0,DevParamSet\r")


def _run(script, body, **kw):
    server = ScriptedServer(OPEN + script + CLOSE)
    cam = RemoteExCamera("127.0.0.1", server.port, reply_timeout_s=kw.pop("reply_timeout_s", 2.0), poll_s=0.05, **kw)
    try:
        with cam:
            result = body(cam)
    finally:
        server.check()
    return server, result


def _rows():
    """A (T, P) image as on the wire, distinct everywhere (row = time)."""
    return (np.arange(T * P, dtype=np.uint16).reshape(T, P) * 97 + 5).astype("<u2")


# ------------------------------------------------------------------------------------------ formats
def test_command_and_value_formats_follow_the_manual():
    assert proto.format_command("DevParamSet", "TD", "Time Range", "1 ns") == b"DevParamSet(TD,Time Range,1 ns)\r"
    assert proto.format_command("AsyncCommandStatus") == b"AsyncCommandStatus()\r"
    assert [proto.format_time(t) for t in (1e-9, 500e-12, 2e-6, 3.5e-9, 0.01, 0.0)] == [
        "1 ns", "500 ps", "2 us", "3500 ps", "10 ms", "0 ns"]
    assert [proto.format_number(v) for v in (4, 4.0, 0.5, 2.25)] == ["4", "4", "0.5", "2.25"]
    assert proto.parse_time("500 ps") == pytest.approx(500e-12) and proto.parse_time("2us") == pytest.approx(2e-6)
    with pytest.raises(InvalidParameterError, match="contains"):
        proto.format_command("DevParamSet", "TD", "Mode,Focus")


def test_replies_and_notices_are_told_apart():
    r = proto.parse_reply("0,DevParamGet,1 ns")
    assert (r.code, r.name, r.values, r.is_notice) == (0, "DevParamGet", ("1 ns",), False)
    assert proto.parse_reply("4,Acqmonitor,EndAcq").is_notice
    warning = proto.parse_reply("5,Shutter opened, mind the tube")
    assert warning.is_warning and warning.values == ("Shutter opened, mind the tube",)
    with pytest.raises(DeviceProtocolError, match="error code"):
        proto.parse_reply("RemoteEx Ready")


def test_address_parsing():
    assert parse_address("remoteex://camera-pc") == ("camera-pc", 1001)
    assert parse_address("remoteex://10.0.0.7:2001") == ("10.0.0.7", 2001)
    for bad in ("10.0.0.7:1001", "remoteex://", "remoteex://h:0", "remoteex://h:65535", "remoteex://h:x"):
        with pytest.raises(InvalidParameterError, match="remoteex://HOST"):
            parse_address(bad)


# ------------------------------------------------------------------------------------------ exchanges
def test_open_reads_identity_limits_shape_and_settings():
    def body(cam):
        return cam.identity, (cam.n_pixels, cam.n_bins), cam.settings, cam.allowed_time_ranges_s, cam.gain_range
    def body2(cam):
        return body(cam), cam.readout_info, list(cam.warnings)
    _, ((ident, shape, settings, ranges, gains), readout, warnings) = _run([], body2)
    assert ident.model == "Hamamatsu C5680 (HPD-TA RemoteEx)" and ident.serial == "S-1234"
    assert readout == {"model": "OrcaFlash 4.0 V3", "product_number": "C13440-20C", "serial": "301730",
                       "firmware": "4.20.B", "version": "4.20.B03-A19-B02-4.02"}
    assert ident.firmware == ("HPD-TA 9.5.0 pf3; readout OrcaFlash 4.0 V3 C13440-20C serial 301730 firmware 4.20.B "
                              "version 4.20.B03-A19-B02-4.02")
    assert warnings == ["Shutter opened, close it"]
    assert shape == (8, 6)            # 16 x 12 sensor pixels binned 2 x 2
    assert settings == CameraSettings(1e-9, 0, 10e-3, TriggerMode.EXTERNAL, 1, 0.0, False)
    assert ranges == pytest.approx((500e-12, 1e-9, 2e-9, 5e-9)) and gains == (0, 63)


@pytest.mark.slow
def test_application_not_started_is_started_with_the_long_timeout():
    script = (ex(b"AppInfo(Version)\r", b"3,AppInfo\r") + [("expect", b"AppStart()\r"), ("silence", 0.4),
                                                             ("send", b"0,AppStart\r")] + OPEN)
    server = ScriptedServer(script + CLOSE)
    with RemoteExCamera("127.0.0.1", server.port, reply_timeout_s=0.2, app_start_timeout_s=3.0) as cam:
        assert cam.identity.firmware.startswith("HPD-TA 9.5.0 pf3; readout OrcaFlash")
    server.check()


def test_configure_sends_each_setting_in_the_manuals_format():
    script = (ex(b"DevParamSet(TD,Time Range,2 ns)\r", b"0,DevParamSet\r")
              + ex(b"DevParamSet(Del,Delay A,3500 ps)\r", b"0,DevParamSet\r")
              + ex(b"DevParamSet(Del,Trig. Mode,Internal)\r", b"0,DevParamSet\r")
              + ex(b"CamParamSet(Acquire,Exposure,2 ms)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Acquire,NrExposures,4)\r", b"0,CamParamSet\r")
              + ex(b"DevParamSet(TD,Shutter,Open)\r", b"5,Shutter opened\r", b"0,DevParamSet\r")
              + ex(b"DevParamSet(TD,MCP Gain,33)\r", [b"0,DevPar", b"amSet\r"]))
    _, new = _run(script, lambda cam: cam.configure(time_range_s=2e-9, trigger_delay_s=3.5e-9, trigger_mode="internal",
                                                    exposure_s=0.002, frames_summed=4, shutter_open=True, mcp_gain=33))
    assert new == CameraSettings(2e-9, 33, 0.002, TriggerMode.INTERNAL, 4, 3.5e-9, True)


def test_limits_read_from_the_device_refuse_a_value_before_anything_is_sent():
    def body(cam):
        with pytest.raises(InvalidParameterError, match="streak unit's time ranges.*500 ps, 1 ns, 2 ns, 5 ns"):
            cam.configure(time_range_s=10e-9)       # an SC-1 range this unit did not list
    _run([], body)


def test_acquire_one_frame_notice_before_reply_and_image_in_chunks():
    """Without a ring-buffer notice the image is the current one; its index counts the acquisitions."""
    rows = _rows()
    raw = rows.tobytes()
    script = ([("expect", b"AcqStart(Acquire)\r"), ("send", b"4,Acqmonitor,EndAcq\r"),
               ("send", b"0,AcqStart\r")]
              + ex(b"ImgDataGet(current,Data)\r", b"0,ImgDataGet,8,6,2,16bit\r")
              + [("data", [raw[:10], raw[10:57], raw[57:]])])
    _, frames = _run(script, lambda cam: cam.acquire(1))
    (frame,) = frames
    assert frame.image.shape == (P, T) and frame.image.dtype == np.uint16
    assert np.array_equal(frame.image, rows.T)          # wire rows are time; frames are (pixel, time)
    assert (frame.index, frame.exposure_s, frame.saturated) == (0, 0.01, False) and frame.timestamp_s >= 0


def test_acquire_reads_the_ring_buffer_image_its_notice_names_with_the_cameras_time_stamp():
    rows = _rows()
    script = ([("expect", b"AcqStart(Acquire)\r"), ("send", b"4,Livemonitor,RingBuffer,41\r"),
               ("send", [b"4,Acqmon", b"itor,EndAcq\r"]), ("send", b"0,AcqStart\r")]
              + ex(b"ImgRingBufferGet(Data,41)\r", b"0,ImgRingBufferGet,8,6,2,16bit,41,1250.5\r")
              + [("data", rows.tobytes())])
    _, frames = _run(script, lambda cam: cam.acquire(1))
    assert frames[0].index == 41 and frames[0].timestamp_s == pytest.approx(1.2505)
    assert np.array_equal(frames[0].image, rows.T)


def test_thirty_two_bit_pixels_are_read_and_clipped_with_the_saturation_flag():
    rows = _rows().astype("<u4")
    rows[2, 3] = 70000
    script = ([("expect", b"AcqStart(Acquire)\r"), ("send", b"0,AcqStart\r"), ("send", b"4,Acqmonitor,EndAcq\r")]
              + ex(b"ImgDataGet(current,Data)\r", b"0,ImgDataGet,8,6,4,32bit\r") + [("data", rows.tobytes())])
    _, frames = _run(script, lambda cam: cam.acquire(1))
    assert frames[0].saturated and frames[0].image[3, 2] == 65535 and frames[0].image[0, 0] == rows[0, 0]


def test_time_axis_is_the_scaling_table_in_the_time_ranges_unit():
    table_ns = np.array([0.07, 0.24, 0.41, 0.58, 0.76, 0.93], dtype="<f4")
    raw = table_ns.tobytes()
    script = (ex(b"ImgDataGet(current,ScalingTable,Vertical)\r", b"0,ImgDataGet,6,float32\r")
              + [("data", [raw[:9], raw[9:]])])
    _, axis = _run(script, lambda cam: cam.time_axis_s())
    assert np.allclose(axis, table_ns.astype(np.float64) * 1e-9, rtol=0, atol=1e-18)


def test_status_abort_focus_and_readout():
    script = (ex(b"AcqStatus()\r", b"0,AcqStatus,idle,Acquire\r")
              + ex(b"AcqStop(5000)\r", b"0,AcqStop\r") + ex(b"DevParamSet(TD,MCP Gain,0)\r", b"0,DevParamSet\r")
              + ex(b"DevParamSet(TD,MCP Gain,0)\r", b"0,DevParamSet\r")
              + ex(b"DevParamSet(TD,Mode,Focus)\r", b"0,DevParamSet\r")
              + ex(b"CamParamSet(Setup,HOffs,0)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Setup,HWidth,8)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Setup,HOffs,4)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Setup,VOffs,0)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Setup,VWidth,12)\r", b"0,CamParamSet\r")
              + ex(b"CamParamSet(Setup,Binning,1 x 1)\r", b"0,CamParamSet\r")
              + ex(b"CamParamGet(Setup,Binning)\r", b"0,CamParamGet,1 x 1\r")
              + ex(b"CamParamGet(Setup,HWidth)\r", b"0,CamParamGet,8\r")
              + ex(b"CamParamGet(Setup,VWidth)\r", b"0,CamParamGet,12\r"))

    def body(cam):
        st = cam.status()
        cam.abort()
        cam.set_mode("focus")
        shape = cam.set_readout(binning=1, h_offset=4, h_width=8)
        return st, cam.settings.mcp_gain, cam.mode, shape
    _, (st, gain, mode, shape) = _run(script, body)
    assert st.state == "idle" and gain == 0 and mode == "Focus" and shape == (8, 12)


def test_ec7_on_start_stops_waits_for_idle_and_starts_again():
    rows = _rows()
    script = (ex(b"AcqStart(Acquire)\r", b"7,AcqStart\r")
              + ex(b"AcqStop(5000)\r", b"0,AcqStop\r")
              + ex(b"AsyncCommandStatus()\r", b"0,AsyncCommandStatus,0,0,1,AcqStart\r")
              + ex(b"AsyncCommandStatus()\r", b"0,AsyncCommandStatus,0,0,0\r")
              + ex(b"AcqStart(Acquire)\r", b"4,Livemonitor,RingBuffer,1\r", b"4,Acqmonitor,EndAcq\r", b"0,AcqStart\r")
              + ex(b"ImgRingBufferGet(Data,1)\r", b"0,ImgRingBufferGet,8,6,2,16bit,1,100\r")
              + [("data", rows.tobytes())])
    server, frames = _run(script, lambda cam: cam.acquire(1))
    assert frames[0].index == 1 and server.received.count(b"AcqStart(") == 2


@pytest.mark.slow
def test_lost_acqstart_reply_reconnects_asks_status_and_does_not_start_again():
    """The reply to AcqStart never comes: the driver reconnects both sockets, asks AsyncCommandStatus(),
    sees the acquisition running and waits for it; AcqStart is sent exactly once."""
    rows = _rows()
    script = ([("expect", b"AcqStart(Acquire)\r"), ("wait_reconnect",)]
              + ex(b"AsyncCommandStatus()\r", b"0,AsyncCommandStatus,0,0,1,AcqStart\r")
              + [("send", b"4,Acqmonitor,EndAcq\r")]
              + ex(b"ImgDataGet(current,Data)\r", b"0,ImgDataGet,8,6,2,16bit\r") + [("data", rows.tobytes())])
    server, frames = _run(script, lambda cam: cam.acquire(1), reply_timeout_s=0.3)
    assert server.received.count(b"AcqStart(") == 1 and server.connections == 2
    assert frames[0].index == 0 and np.array_equal(frames[0].image, rows.T)


@pytest.mark.slow
def test_lost_reply_to_a_read_is_asked_again_after_the_status():
    script = ([("expect", b"AcqStatus()\r"), ("wait_reconnect",)]
              + ex(b"AsyncCommandStatus()\r", b"0,AsyncCommandStatus,0,0,0\r")
              + ex(b"AcqStatus()\r", b"0,AcqStatus,idle,Acquire\r"))
    server, st = _run(script, lambda cam: cam.status(), reply_timeout_s=0.3)
    assert st.state == "idle" and server.connections == 2


@pytest.mark.parametrize("code, cls, match", [
    (10, CameraValueRefusedError, r"EC 10 \(parameter out of range\)"),
    (2, UnknownRequestError, r"EC 2 \(unknown command or parameter\)"),
    (7, CameraBusyError, r"EC 7"),
])
@pytest.mark.slow
def test_error_codes_become_the_matching_errors(code, cls, match):
    script = ex(b"DevParamSet(TD,MCP Gain,12)\r", f"{code},DevParamSet\r".encode())

    def body(cam):
        with pytest.raises(cls, match=match) as info:
            cam.configure(mcp_gain=12)
        assert "DevParamSet(TD,MCP Gain,12)" in str(info.value)
    _run(script + READ_SETTINGS, body)


def test_a_server_that_is_not_remoteex_is_refused():
    lst = socket.create_server(("127.0.0.1", 0))
    port = lst.getsockname()[1]

    def serve():
        conn, _ = lst.accept()
        conn.sendall(b"SSH-2.0-OpenSSH\r\n")
        time.sleep(0.5)
        conn.close()
    threading.Thread(target=serve, daemon=True).start()
    with pytest.raises(DeviceProtocolError, match="not a RemoteEx server"):
        RemoteExCamera("127.0.0.1", port, connect_timeout_s=2).open()
    lst.close()


def test_scaling_table_and_image_headers_are_checked():
    with pytest.raises(DeviceProtocolError, match="increasing"):
        proto.decode_scaling_table(struct.pack("<3f", 0.1, 0.3, 0.2), 3, 1e-9)
    with pytest.raises(DeviceProtocolError, match="2 or 4 bytes"):
        proto.parse_image_header(proto.parse_reply("0,ImgDataGet,8,6,3,24bit"))
    with pytest.raises(DeviceProtocolError, match="announced"):
        proto.decode_image(b"\0" * 10, proto.parse_image_header(proto.parse_reply("0,ImgDataGet,8,6,2,16bit")))


def test_a_focusing_unit_is_switched_to_operate_before_acquiring_and_imgsave():
    rows = _rows()
    focus_open = [("send", b"0,DevParamGet,Focus\r") if step == ("send", b"0,DevParamGet,Operate\r") else step
                  for step in OPEN]
    script = (ex(b"DevParamSet(TD,Mode,Operate)\r", b"0,DevParamSet\r")
              + ex(b"AcqStart(Acquire)\r", b"0,AcqStart\r", b"4,Acqmonitor,EndAcq\r")
              + ex(b"ImgDataGet(current,Data)\r", b"0,ImgDataGet,8,6,2,16bit\r") + [("data", rows.tobytes())]
              + ex(b"ImgSave(current,IMG,C:\\data\\spot000.img,1)\r", b"0,ImgSave\r"))
    server = ScriptedServer(focus_open + script + CLOSE)
    with RemoteExCamera("127.0.0.1", server.port, reply_timeout_s=2.0, poll_s=0.05) as cam:
        assert cam.mode == "Focus"
        cam.acquire(1)
        assert cam.mode == "Operate"
        cam.save_image("C:\\data\\spot000.img")
        with pytest.raises(InvalidParameterError, match="ImgSave path"):
            cam.save_image("a,b.img")
    server.check()
