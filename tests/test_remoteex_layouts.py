"""Every reply layout of the manual's section "Reply layouts (as real systems send them)"
(shared/devices/hamamatsu-remoteex.md) through the driver's real parser: the message framing (a CR not
followed by LF ends a message), the reply split, and the parser of each reply kind.

The example strings marked "manual" are copied from that section (a fact of the wire); where the section
gives a layout without an example, the reply here is written in that layout with values of our own.
"""

import struct

import numpy as np
import pytest
from nlos_lab.drivers import remoteex_protocol as proto

from nlos_lab.errors import DeviceProtocolError

# manual: DevParamInfoEx, type 1 (numeric) and type 2 (list)
MCP_GAIN = "0,DevParamInfoEx,1,1,MCP Gain,0,1,0,63"
TIME_RANGE = "0,DevParamInfoEx,1,1,Time Range,1 ns,2,4,500 ps,1 ns,2 ns,5 ns"
# manual: CamParamGet(Setup,CameraInfo), CR LF inside one reply ("..." as the manual writes it)
CAMERA_INFO = ("0,CamParamGet,OrcaFlash 4.0 V3\r\nProduct number: C13440-20C\r\nSerial number: 301730\r\n"
               "Firmware: ...\r\nVersion: ...")
# manual: notices (Seq is the manual's placeholder; 12 stands for it)
LIVE_NOTICE = "4,Livemonitor,RingBuffer,12"
END_NOTICE = "4,Acqmonitor,EndAcq"
# in the layouts the section gives without an example
CAM_INFO_EX_LIST = "0,CamParamInfoEx,Binning,2 x 2,2,3,1 x 1,2 x 2,4 x 4"
CAM_INFO_EX_TIME = "0,CamParamInfoEx,Exposure,10 ms,4,3,1 ms,10 ms,100 ms"
CAM_INFO_EX_NUMERIC = "0,CamParamInfoEx,HWidth,672,1,1,1344"
DEV_INFO = "0,DevParamInfo,MCP Gain,12,1,0,63"
CAM_INFO = "0,CamParamInfo,Exposure,10 ms,4"
IMAGE = "0,ImgDataGet,672,508,2,16bit"
SCALING = "0,ImgDataGet,508,float32"
RING = "0,ImgRingBufferGet,672,508,4,32bit,12,86400123"
ACQ_BUSY = "0,AcqStatus,busy,Acquire"
ACQ_IDLE = "0,AcqStatus,idle,Live"
ASYNC_ACTIVE = "0,AsyncCommandStatus,0,0,1,AcqStart"
ASYNC_IDLE = "0,AsyncCommandStatus,0,0,0"
WARNING = "5,Shutter is open, the MCP gain is 40\r\ncheck the light level"
SYNCHROSCAN_RANGE = "0,DevParamInfoEx,1,1,Time Range,2,2,5,1,2,3,4,5"

ALL = [MCP_GAIN, TIME_RANGE, CAMERA_INFO, LIVE_NOTICE, END_NOTICE, CAM_INFO_EX_LIST, CAM_INFO_EX_TIME,
       CAM_INFO_EX_NUMERIC, DEV_INFO, CAM_INFO, IMAGE, SCALING, RING, ACQ_BUSY, ACQ_IDLE, ASYNC_ACTIVE, ASYNC_IDLE,
       WARNING, SYNCHROSCAN_RANGE]


def _framed(messages):
    return b"".join(m.encode("latin-1") + b"\r" for m in messages)


def test_the_stream_of_every_layout_splits_into_its_messages_at_any_segment_boundary():
    """All replies back to back, cut into TCP segments at every possible point: the same messages come out,
    CR LF kept inside CameraInfo and the warning, a CR followed by anything else ending a message."""
    wire = _framed(ALL)
    for cut in range(1, len(wire)):
        splitter = proto.MessageSplitter()
        got = splitter.feed(wire[:cut])      # a CR last in a segment is held back: an LF may follow
        got += splitter.feed(wire[cut:])
        got += splitter.flush()
        assert got == ALL, cut


def test_a_cr_at_the_end_of_what_arrived_waits_for_a_possible_lf():
    splitter = proto.MessageSplitter()
    assert splitter.feed(b"0,CamParamGet,OrcaFlash 4.0 V3\r") == [] and splitter.ends_with_cr
    assert splitter.feed(b"\nSerial number: 1\r") == [] and splitter.ends_with_cr
    assert splitter.flush() == ["0,CamParamGet,OrcaFlash 4.0 V3\r\nSerial number: 1"]
    assert splitter.pending == 0


def _one(text):
    return proto.parse_reply(text)


def test_dev_param_info_ex_numeric_and_list():
    gain = proto.parse_dev_param_info_ex(_one(MCP_GAIN))
    assert (gain.control, gain.status, gain.label, gain.current, gain.kind) == (True, True, "MCP Gain", "0", 1)
    assert (gain.minimum, gain.maximum) == (0, 63)
    rng = proto.parse_dev_param_info_ex(_one(TIME_RANGE))
    assert (rng.label, rng.current, rng.kind) == ("Time Range", "1 ns", 2)
    assert rng.choices == ("500 ps", "1 ns", "2 ns", "5 ns")
    # the layout this driver read before (label,type,current) is refused, not misread
    with pytest.raises(DeviceProtocolError):
        proto.parse_dev_param_info_ex(_one("0,DevParamInfoEx,Time Range,2,1 ns,4,500 ps,1 ns,2 ns,5 ns"))


def test_synchroscan_time_ranges_are_ids_and_their_table_is_in_ps():
    rng = proto.parse_dev_param_info_ex(_one(SYNCHROSCAN_RANGE))
    assert rng.current == "2" and rng.choices == ("1", "2", "3", "4", "5")
    assert all(proto.is_range_id(c) for c in rng.choices) and not proto.is_range_id("1 ns")
    assert proto.scaling_unit_s("3") == 1e-12


@pytest.mark.parametrize("time_range, unit_s", [("500 ps", 1e-12), ("1 ns", 1e-9), ("500 ns", 1e-9),
                                                ("2 µs", 1e-6), ("10 us", 1e-6)])
def test_scaling_table_unit_is_the_time_ranges_own_prefix(time_range, unit_s):
    assert proto.scaling_unit_s(time_range) == unit_s


def test_camera_info_holds_the_readouts_identity():
    reply = _one(CAMERA_INFO)
    assert (reply.code, reply.name) == (0, "CamParamGet")
    info = proto.parse_camera_info(",".join(reply.values))
    assert info == {"model": "OrcaFlash 4.0 V3", "product_number": "C13440-20C", "serial": "301730",
                    "firmware": "...", "version": "..."}


def test_notices_and_warnings():
    live, end = _one(LIVE_NOTICE), _one(END_NOTICE)
    assert live.is_notice and (live.name, live.values) == ("Livemonitor", ("RingBuffer", "12"))
    assert end.is_notice and (end.name, end.values) == ("Acqmonitor", ("EndAcq",))
    warning = _one(WARNING)
    assert warning.is_warning and not warning.name
    assert warning.values == ("Shutter is open, the MCP gain is 40\r\ncheck the light level",)


def test_cam_param_info_ex_list_exposure_and_numeric():
    binning = proto.parse_cam_param_info_ex(_one(CAM_INFO_EX_LIST))
    assert (binning.label, binning.current, binning.kind) == ("Binning", "2 x 2", 2)
    assert binning.choices == ("1 x 1", "2 x 2", "4 x 4") and binning.control is None
    exposure = proto.parse_cam_param_info_ex(_one(CAM_INFO_EX_TIME))
    assert exposure.kind == 4 and exposure.choices == ("1 ms", "10 ms", "100 ms")
    width = proto.parse_cam_param_info_ex(_one(CAM_INFO_EX_NUMERIC))
    assert (width.current, width.minimum, width.maximum) == ("672", 1, 1344)


def test_param_info_without_ex():
    gain = proto.parse_param_info(_one(DEV_INFO))
    assert (gain.label, gain.current, gain.kind, gain.minimum, gain.maximum) == ("MCP Gain", "12", 1, 0, 63)
    exposure = proto.parse_param_info(_one(CAM_INFO))
    assert (exposure.label, exposure.current, exposure.kind, exposure.minimum) == ("Exposure", "10 ms", 4, None)


def test_image_scaling_and_ring_buffer_headers():
    image = proto.parse_image_header(_one(IMAGE), expected=(672, 508))
    assert (image.width, image.height, image.bytes_per_pixel, image.kind, image.n_bytes) == (
        672, 508, 2, "16bit", 672 * 508 * 2)
    assert proto.parse_scaling_count(_one(SCALING), expected=508) == 508
    ring = proto.parse_ring_buffer_header(_one(RING), expected=(672, 508))
    assert (ring.bytes_per_pixel, ring.seq, ring.timestamp_ms) == (4, 12, 86400123.0)
    with pytest.raises(DeviceProtocolError, match="readout is 640 x 512"):
        proto.parse_image_header(_one(IMAGE), expected=(640, 512))
    with pytest.raises(DeviceProtocolError, match="512 rows"):
        proto.parse_scaling_count(_one(SCALING), expected=512)
    table = struct.pack("<3f", 0.1, 0.2, 0.3)
    assert np.allclose(proto.decode_scaling_table(table, 3, 1e-12), [0.1e-12, 0.2e-12, 0.3e-12])


def test_acq_status_and_async_command_status():
    assert proto.parse_acq_status(_one(ACQ_BUSY)) == proto.AcqStatus(True, "Acquire")
    assert proto.parse_acq_status(_one(ACQ_IDLE)) == proto.AcqStatus(False, "Live")
    active = proto.parse_async_status(_one(ASYNC_ACTIVE))
    assert not active.idle and active.command == "AcqStart"
    idle = proto.parse_async_status(_one(ASYNC_IDLE))
    assert idle.idle and idle.command == ""
