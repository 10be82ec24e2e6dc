"""A RemoteEx peer that misbehaves cannot make the driver hold unbounded memory: a small fake server on
127.0.0.1 answers the open as a real HPD-TA would, then floods the command port without a CR, announces
an image of 10^5 x 10^5 pixels or a scaling table of 10^9 values, or sends 10^5 notices nobody reads.
Each flood ends in one clear error (the notices in a bounded queue), and the memory the driver allocates
meanwhile (tracemalloc, all threads) stays under 10 MB."""

import contextlib
import socket
import threading
import tracemalloc

import pytest
from nlos_lab.drivers.remoteex import RemoteExCamera

from nlos_lab.errors import DeviceProtocolError

LIMIT_BYTES = 10 * 1024 * 1024
FLOOD_BYTES = 64 * 1024 * 1024

ANSWERS = {
    "AppInfo(Version)": "0,AppInfo,9.5.0 pf3",
    "DevParamGet(TD,Device)": "0,DevParamGet,C5680",
    "DevParamGet(TD,Serial Number)": "0,DevParamGet,S-1",
    "CamParamGet(Setup,CameraInfo)": "0,CamParamGet,OrcaFlash 4.0 V3\r\nSerial number: 1",
    "DevParamInfoEx(TD,Time Range)": "0,DevParamInfoEx,1,1,Time Range,1 ns,2,2,1 ns,2 ns",
    "DevParamInfoEx(TD,MCP Gain)": "0,DevParamInfoEx,1,1,MCP Gain,0,1,0,63",
    "AcqAcqMonitor(All)": "0,AcqAcqMonitor",
    "CamParamGet(Setup,Binning)": "0,CamParamGet,1 x 1",
    "CamParamGet(Setup,HWidth)": "0,CamParamGet,8",
    "CamParamGet(Setup,VWidth)": "0,CamParamGet,6",
    "DevParamGet(TD,Time Range)": "0,DevParamGet,1 ns",
    "DevParamGet(TD,Mode)": "0,DevParamGet,Operate",
    "DevParamGet(Del,Trig. Mode)": "0,DevParamGet,Internal",
    "DevParamGet(TD,Shutter)": "0,DevParamGet,Closed",
    "DevParamGet(TD,MCP Gain)": "0,DevParamGet,0",
    "CamParamGet(Acquire,Exposure)": "0,CamParamGet,10 ms",
    "CamParamGet(Acquire,NrExposures)": "0,CamParamGet,1",
    "DevParamGet(Del,Delay A)": "0,DevParamGet,0 ns",
    "DevParamSet(TD,MCP Gain,0)": "0,DevParamSet",
    "AcqStart(Acquire)": "0,AcqStart\r4,Acqmonitor,EndAcq",
}


class HostileServer:
    """Answers ``ANSWERS``; the command named ``hostile`` gets ``reply`` (or nothing) and then ``flood`` bytes
    on the ``flood_port`` ("cmd" or "data"), sent until the driver hangs up."""

    def __init__(self, hostile: str, reply: str | None, flood_port: str, answers: dict | None = None):
        self.hostile, self.reply, self.flood_port = hostile, reply, flood_port
        self.answers = {**ANSWERS, **(answers or {})}
        self.flooded = 0
        for _ in range(50):
            self.cmd_l = socket.create_server(("127.0.0.1", 0))
            try:
                self.data_l = socket.create_server(("127.0.0.1", self.cmd_l.getsockname()[1] + 1))
                break
            except OSError:
                self.cmd_l.close()
        self.port = self.cmd_l.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        cmd, _ = self.cmd_l.accept()
        cmd.sendall(b"RemoteEx Ready\r")
        data, _ = self.data_l.accept()
        data.sendall(b"RemoteEx Data Ready\r")
        buf = b""
        try:
            while True:
                chunk = cmd.recv(4096)
                if not chunk:
                    return
                buf += chunk
                while b"\r" in buf:
                    line, buf = buf.split(b"\r", 1)
                    text = line.decode()
                    if text == self.hostile:
                        if self.reply is not None:
                            cmd.sendall(self.reply.encode() + b"\r")
                        self._flood(cmd if self.flood_port == "cmd" else data)
                        return
                    cmd.sendall(self.answers.get(text, f"2,{text.split('(')[0]}").encode() + b"\r")
        except OSError:
            return
        finally:
            for s in (cmd, data):
                s.close()

    def _flood(self, sock):
        block = b"A" * (1 << 20)
        with contextlib.suppress(OSError):
            while self.flooded < FLOOD_BYTES:
                sock.sendall(block)
                self.flooded += len(block)

    def close(self):
        self.thread.join(timeout=20)
        self.cmd_l.close()
        self.data_l.close()


@contextlib.contextmanager
def _memory_bound():
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        yield
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak - before < LIMIT_BYTES, f"the driver held {(peak - before) / 1e6:.1f} MB"


def _camera(server, reply_timeout_s=5.0):
    return RemoteExCamera("127.0.0.1", server.port, reply_timeout_s=reply_timeout_s, poll_s=0.05,
                          zero_gain_on_close=False)


def test_a_command_port_flood_without_cr_is_one_protocol_error():
    server = HostileServer("AppInfo(Version)", None, "cmd")
    try:
        with _memory_bound(), pytest.raises(DeviceProtocolError) as info:
            _camera(server).open()
    finally:
        server.close()
    message = str(info.value)
    assert "without ending the message (CR)" in message and "longest legal reply" in message
    assert "\n" not in message
    assert server.flooded < FLOOD_BYTES          # the driver hung up instead of reading all of it


def test_an_image_of_ten_to_the_ten_pixels_is_refused_before_a_byte_is_read():
    server = HostileServer("ImgDataGet(current,Data)", "0,ImgDataGet,100000,100000,2,16bit", "data")
    try:
        with _memory_bound():
            cam = _camera(server).open()
            with pytest.raises(DeviceProtocolError, match="100000 x 100000 pixels, the readout is 8 x 6") as info:
                cam.acquire(1)
            cam.close()
    finally:
        server.close()
    assert "\n" not in str(info.value)


def test_a_scaling_table_of_ten_to_the_nine_values_is_refused_before_it_is_read():
    server = HostileServer("ImgDataGet(current,ScalingTable,Vertical)", "0,ImgDataGet,1000000000,float32", "data")
    try:
        with _memory_bound():
            cam = _camera(server).open()
            with pytest.raises(DeviceProtocolError, match="1000000000 values, the readout has 6 rows") as info:
                cam.time_axis_s()
            cam.close()
    finally:
        server.close()
    assert "\n" not in str(info.value)


@pytest.mark.slow
def test_a_flood_of_notices_is_kept_bounded():
    notices = "\r".join(f"4,Livemonitor,RingBuffer,{i}" for i in range(100_000))
    server = HostileServer("AppEnd()", None, "cmd", answers={"AcqAcqMonitor(All)": notices + "\r0,AcqAcqMonitor"})
    try:
        with _memory_bound():
            cam = _camera(server, reply_timeout_s=60.0).open()     # parsing 10^5 notices under tracemalloc
            held = cam._notices.qsize()
            cam.close()
    finally:
        server.close()
    assert 0 < held <= 256
