"""SC-1 wire protocol, byte for byte: what the driver sends on endpoint 0, what it accepts on 0x81.

Expected bytes are written out here from the manual (shared/devices/streak-camera-sc1.md), not taken
from the code under test.
"""

import struct
import zlib

import numpy as np
import pytest
import usb.core
from nlos_lab.drivers import sc1_protocol as proto
from nlos_lab.drivers.sc1 import SC1Camera, parse_address
from nlos_lab.sim_devices.sc1 import FrameContext, SC1Firmware, ramp_pattern, sweep_time_axis_s
from nlos_lab.sim_devices.usb_backend import SimUSBBackend

from nlos_lab.errors import DeviceProtocolError, InvalidParameterError

W, H = 8, 6


def _info_bytes(serial=b"CAM-7", firmware=b"2.1", width=672, height=512, version=1):
    body = b"SC1I" + struct.pack("<HHHBB", version, width, height, 16, 0)
    body += serial.ljust(16, b"\0") + firmware.ljust(8, b"\0")
    return body.ljust(64, b"\0")


def _frame_bytes(image_rows: np.ndarray, index=3, flags=0, ts_ns=123_456_789, exposure=0.25, crc=None,
                 magic=b"SC1F", payload_size=None):
    payload = image_rows.astype("<u2").tobytes()
    crc = zlib.crc32(payload) if crc is None else crc
    h, w = image_rows.shape
    head = magic + struct.pack("<HHIHHHHQdII", 1, 64, index, w, h, 2, flags, ts_ns, exposure,
                               len(payload) if payload_size is None else payload_size, crc)
    return head.ljust(64, b"\0") + payload


def test_get_info_layout_is_decoded_field_by_field():
    info = proto.parse_info(_info_bytes())
    assert (info.protocol_version, info.width, info.height, info.bits_per_pixel) == (1, 672, 512, 16)
    assert info.serial == "CAM-7" and info.firmware == "2.1"


def test_get_info_with_wrong_magic_or_length_is_refused():
    with pytest.raises(DeviceProtocolError, match="magic"):
        proto.parse_info(b"XXXX" + _info_bytes()[4:])
    with pytest.raises(DeviceProtocolError, match="64"):
        proto.parse_info(_info_bytes()[:40])


def test_get_status_layout():
    raw = bytes([2, 4]) + (513).to_bytes(2, "little") + struct.pack("<f", -21.5)
    st = proto.parse_status(raw)
    assert (st.state, st.last_error, st.frames_remaining, st.temperature_c) == (2, 4, 513, -21.5)
    assert st.state_name == "reading out" and "tube protection" in st.error_name


def test_param_is_little_endian_float64():
    assert proto.pack_param(2.0) == bytes([0, 0, 0, 0, 0, 0, 0, 0x40])
    assert proto.parse_param(bytes([0, 0, 0, 0, 0, 0, 0xF0, 0x3F])) == 1.0


def test_frame_header_and_payload_rows_are_time():
    """Payload is row-major with row = time: value at byte offset 2*(t*W + p) is pixel p at row t."""
    rows = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 3
    header, wire = proto.parse_frame(_frame_bytes(rows, index=3, flags=0b11), W, H)
    assert (header.frame_index, header.width, header.height, header.timestamp_ns) == (3, W, H, 123_456_789)
    assert header.exposure_s == 0.25 and header.flags == 3
    assert wire.shape == (H, W) and wire[2, 5] == rows[2, 5] == 3 * (2 * W + 5)


@pytest.mark.parametrize("damage, match", [
    (dict(magic=b"SC1G"), "magic"),
    (dict(crc=12345), "CRC"),
    (dict(payload_size=10), "payload size"),
])
def test_damaged_frames_do_not_parse(damage, match):
    rows = np.ones((H, W), dtype=np.uint16)
    with pytest.raises(proto.FrameDamagedError, match=match):
        proto.parse_frame(_frame_bytes(rows, **damage), W, H)


def test_truncated_payload_and_wrong_size_do_not_parse():
    good = _frame_bytes(np.ones((H, W), dtype=np.uint16))
    with pytest.raises(proto.FrameDamagedError, match="payload bytes"):
        proto.parse_frame(good[:-2], W, H)
    with pytest.raises(proto.FrameDamagedError, match="camera is"):
        proto.parse_frame(good, W + 1, H)


def test_time_axis_must_increase():
    good = np.array([1e-12, 2e-12, 4e-12], dtype="<f4").tobytes()
    assert np.allclose(proto.parse_time_axis(good, 3), [1e-12, 2e-12, 4e-12])
    with pytest.raises(DeviceProtocolError, match="increasing"):
        proto.parse_time_axis(np.array([2e-12, 1e-12, 3e-12], "<f4").tobytes(), 3)


def test_camera_address_parsing():
    assert parse_address("1209:5c01") == (0x1209, 0x5C01, None)
    assert parse_address("1209:5C01:SC1-0042") == (0x1209, 0x5C01, "SC1-0042")
    for bad in ("1209", "zz:5c01", "12345:1"):
        with pytest.raises(InvalidParameterError):
            parse_address(bad)


# ---------------------------------------------------------------------------- the driver on the wire
@pytest.fixture
def fw():
    return SC1Firmware("SC1-PROTO", width=W, height=H)


@pytest.fixture
def cam(fw):
    with SC1Camera(serial="SC1-PROTO", backend=SimUSBBackend(fw)) as camera:
        fw.requests.clear()
        yield camera


def test_open_reads_info_then_every_parameter(fw):
    with SC1Camera(backend=SimUSBBackend(fw)):
        vendor = [r for r in fw.requests if r[1] != 0x06]  # leave out string descriptor reads
    assert vendor[0] == (0xC0, 0x01, 0, 0, 64)
    assert vendor[1:] == [(0xC0, 0x11, pid, 0, 8) for pid in range(1, 8)]


def test_serial_number_is_read_from_the_string_descriptor(fw):
    with SC1Camera(serial="SC1-PROTO", backend=SimUSBBackend(fw)):
        strings = [r for r in fw.requests if r[:2] == (0x80, 0x06)]
    assert (0x80, 0x06, 0x0300, 0, 254) in strings            # LANGID table
    assert (0x80, 0x06, 0x0303, 0x0409, 254) in strings       # iSerialNumber = 3, en-US


def test_configure_sends_set_param_with_float64_data(cam, fw):
    cam.configure(exposure_s=0.05, mcp_gain=12, shutter_open=True, trigger_mode="external")
    assert sorted(fw.requests) == sorted([
        (0x40, 0x10, 3, 0, struct.pack("<d", 0.05)),
        (0x40, 0x10, 2, 0, struct.pack("<d", 12.0)),
        (0x40, 0x10, 7, 0, struct.pack("<d", 1.0)),
        (0x40, 0x10, 4, 0, struct.pack("<d", 1.0)),
    ])


def test_acquire_sends_start_with_the_frame_count_in_wvalue(cam, fw):
    cam.acquire(3)
    assert fw.requests[0] == (0x40, 0x20, 3, 0, b"")


def test_abort_and_status_and_time_axis_requests(cam, fw):
    cam.abort()
    cam.status()
    cam.time_axis_s()
    assert fw.requests == [(0x40, 0x21, 0, 0, b""), (0xC0, 0x30, 0, 0, 8), (0xC0, 0x31, 0, 0, 4 * H)]


def test_wire_rows_are_time_and_the_driver_transposes(fw):
    """The firmware's transfer, decoded here by hand, has rows of time; the driver's image is (P, T)."""
    dev = usb.core.find(idVendor=0x1209, idProduct=0x5C01, backend=SimUSBBackend(fw))
    dev.set_configuration()
    dev.ctrl_transfer(0x40, 0x20, 1, 0, None)
    transfer = bytes(dev.read(0x81, 4096))
    assert transfer[:4] == b"SC1F" and len(transfer) == 64 + W * H * 2
    rows = np.frombuffer(transfer[64:], dtype="<u2").reshape(H, W)
    ctx = FrameContext({}, 0, 0, W, H, sweep_time_axis_s(1e-9, H))
    expected_pt = ramp_pattern(ctx)                         # (P, T) as the source renders it
    assert np.array_equal(rows, expected_pt.T.astype(np.uint16))
    fw2 = SC1Firmware("SC1-PROTO", width=W, height=H)
    with SC1Camera(backend=SimUSBBackend(fw2)) as cam:
        image = cam.acquire(1)[0].image
    assert image.shape == (W, H) and image.dtype == np.uint16
    assert np.array_equal(image, expected_pt.astype(np.uint16))


@pytest.mark.parametrize("width, height", [(32, 1023), (8, 28), (5, 7)])
def test_frames_ending_on_packet_and_read_boundaries_are_reassembled(width, height):
    """64 + 2*32*1023 = 65536 bytes (one full 64 KiB read, then the zero-length packet); 64 + 2*8*28 = 512
    (one full packet); 64 + 70 (a short packet). Two frames in a row must come out whole and in order."""
    fw = SC1Firmware("SC1-EDGE", width=width, height=height)
    with SC1Camera(backend=SimUSBBackend(fw)) as cam:
        frames = cam.acquire(2)
    assert [f.index for f in frames] == [0, 1]
    for f in frames:
        ctx = FrameContext({}, f.index, 0, width, height, sweep_time_axis_s(1e-9, height))
        assert np.array_equal(f.image, ramp_pattern(ctx).astype(np.uint16))


def test_an_unknown_request_stalls_and_status_says_unknown_request(fw):
    dev = usb.core.find(idVendor=0x1209, idProduct=0x5C01, backend=SimUSBBackend(fw))
    with pytest.raises(usb.core.USBError) as info:
        dev.ctrl_transfer(0xC0, 0x7F, 0, 0, 8)
    assert info.value.errno == 32  # EPIPE: STALL
    status = bytes(dev.ctrl_transfer(0xC0, 0x30, 0, 0, 8))
    assert status[1] == 5
