"""Byte-exact tests of the GD-2 driver against recorded exchanges, on a real pseudo-terminal.

A scripted peer plays the board: it waits for the driver to open the pty, then alternates between
expecting exact bytes from the host and sending recorded reply bytes. Any difference between what the
driver sent and the recording fails the test. Reply lines are written out literally (checksums as the
manual defines them: XOR of the body, two upper-case hex digits; ``*IDN?*56``, ``MOVE 1200 -800*07`` and
``OK 420*12`` are the manual's own examples).
"""

from __future__ import annotations

import threading
import time

import pytest
from nlos_lab.drivers import gd2_protocol as proto
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.sim_devices.serial_servers import PtyPort

from nlos_lab.acquisition.devices import GalvoCommandError, GalvoResetError, NotArmedError
from nlos_lab.errors import (
    DeviceNotFoundError,
    DeviceProtocolError,
    DeviceTimeoutError,
    InterlockError,
    LimitError,
    ServoFaultError,
)

BANNER = b"GD2 READY*5A\n"
# the driver's open: banner, identity, then the interface syncs VPD, limits and status
OPEN = [
    ("send", BANNER),
    ("expect", b"*IDN?*56\n"), ("send", b"GD2,SN0042,1.3.0*18\n"),
    ("expect", b"VPD?*7D\n"), ("send", b"VPD 0.5*49\n"),
    ("expect", b"LIM?*77\n"), ("send", b"LIM -32768 32767*6A\n"),
    ("expect", b"STAT?*2D\n"), ("send", b"STAT 00*32\n"),
]
ARM = [("expect", b"ARM*5E\n"), ("send", b"OK*04\n")]


def xor_hex(body: bytes) -> bytes:
    value = 0
    for b in body:
        value ^= b
    return b"%02X" % value


class ScriptedPeer:
    """Plays a recorded exchange from the board's side of a pty; records any mismatch."""

    def __init__(self, script, boot_s: float = 0.1, step_timeout_s: float = 3.0):
        self.port = PtyPort()
        self.script = list(script)
        self.boot_s = boot_s
        self.step_timeout_s = step_timeout_s
        self.errors: list[str] = []
        self.received = bytearray()
        self.done = threading.Event()
        self.steps_done = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def path(self) -> str:
        return self.port.pts_path

    def _run(self) -> None:
        deadline = time.monotonic() + 10
        while not self.port.host_connected(0.01)[0]:
            if time.monotonic() > deadline:
                self.errors.append("the host never opened the port")
                self.done.set()
                return
            time.sleep(0.005)
        time.sleep(self.boot_s)  # like the board: the banner comes after the reset, not during the open
        buffer = bytearray()
        for kind, data in self.script:
            if kind == "send":
                self.port.write(data)
            elif kind == "sleep":
                time.sleep(data)
            else:
                end = time.monotonic() + self.step_timeout_s
                while len(buffer) < len(data) and time.monotonic() < end:
                    connected, readable = self.port.host_connected(0.01)
                    if readable:
                        chunk = self.port.read()
                        buffer += chunk
                        self.received += chunk
                got, buffer = bytes(buffer[:len(data)]), buffer[len(data):]
                if got != data:
                    self.errors.append(f"step {self.steps_done}: expected {data!r}, host sent {got!r}")
                    break
            self.steps_done += 1
        # keep recording whatever else the host sends, for 'nothing more was sent' checks
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            connected, readable = self.port.host_connected(0.01)
            if readable:
                self.received += self.port.read()
        self.done.set()

    def finish(self) -> None:
        assert self.done.wait(15), "scripted peer did not finish"
        self._thread.join(5)
        self.port.close()
        assert self.errors == []
        assert self.steps_done == len(self.script)


@pytest.fixture
def peer_factory():
    peers = []

    def make(script, **kw):
        peer = ScriptedPeer(script, **kw)
        peers.append(peer)
        return peer

    yield make
    for p in peers:
        p.port.close()


def driver(peer, **kw) -> GD2Galvo:
    kw.setdefault("reply_timeout_s", 0.3)
    return GD2Galvo(peer.path, **kw)


# framing ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("line", [b"*IDN?*56", b"MOVE 1200 -800*07", b"OK 420*12"])
def test_manual_examples_frame_and_unframe(line):
    """The manual's own examples: the XOR checksum of the body, two upper-case hex digits."""
    body = line[:line.rfind(b"*")].decode()
    assert proto.frame(body) == line + b"\n"
    assert proto.unframe(line) == body


def test_recorded_lines_carry_the_xor_checksum():
    for kind, data in OPEN + ARM:
        line = data.rstrip(b"\n")
        body, digits = line[:line.rfind(b"*")], line[line.rfind(b"*") + 1:]
        assert digits == xor_hex(body), (kind, data)


@pytest.mark.parametrize("line", [b"OK 420", b"OK 420*13", b"OK 420*1", b"OK*04x", b"ok 420*52",
                                  b"POS 1 2*4f"])
def test_unframe_rejects_missing_wrong_or_lowercase_checksums(line):
    with pytest.raises(proto.FrameError):
        proto.unframe(line)


def test_frame_refuses_lines_longer_than_80_bytes():
    proto.frame("X" * 77)  # 77 + '*HH' = 80 bytes
    with pytest.raises(ValueError, match="at most 80 bytes"):
        proto.frame("X" * 78)


def test_banner_timing_defaults_follow_the_manual():
    assert proto.BANNER_GIVE_UP_S == 2.5
    assert GD2Galvo("loop://").banner_timeout_s == 2.5


# exchanges -------------------------------------------------------------------------------------------
def test_open_arm_move_byte_for_byte(peer_factory):
    peer = peer_factory(OPEN + ARM + [
        ("expect", b"MOVE 1200 -800*07\n"), ("send", b"OK 420*12\n"),
        ("expect", b"POS?*73\n"), ("send", b"POS 1201 -799*54\n"),
    ])
    with driver(peer) as g:
        assert g.identity.serial == "SN0042" and g.identity.firmware == "1.3.0"
        assert g.banner_seen
        assert g.volts_per_degree == 0.5
        assert g.limits_codes == (-32768, 32767)
        g.arm()
        move = g.move_codes(1200, -800)
        assert move.settle_s == pytest.approx(420e-6)
        assert g.position_codes() == (1201, -799)
    peer.finish()


def test_banner_without_checksum_is_accepted(peer_factory):
    peer = peer_factory([("send", b"GD2 READY\n")] + OPEN[1:])
    with driver(peer) as g:
        assert g.banner_seen
    peer.finish()


@pytest.mark.slow
def test_no_banner_then_idn_once_means_the_board_was_running(peer_factory):
    """No banner within the wait: the host sends *IDN? once; a valid reply is enough, no second *IDN?."""
    peer = peer_factory(OPEN[1:3] + OPEN[3:])
    with driver(peer, banner_timeout_s=0.3) as g:
        assert not g.banner_seen
        assert g.identity.serial == "SN0042"
    peer.finish()
    assert peer.received.count(b"*IDN?*56\n") == 1


@pytest.mark.slow
def test_no_banner_and_no_idn_reply_is_not_found_after_the_bounded_retries(peer_factory):
    """Nothing on the port: the *IDN? goes out retries + 1 times, then a not-found error that says so."""
    peer = peer_factory([("expect", b"*IDN?*56\n")] * 3)
    with pytest.raises(DeviceNotFoundError,
                       match=r"no GD-2 answered .*then 3 '\*IDN\?' attempts of 0.2 s each, and nothing came back"):
        driver(peer, banner_timeout_s=0.2, reply_timeout_s=0.2, retries=2).open()
    peer.finish()
    assert bytes(peer.received) == b"*IDN?*56\n" * 3


RUNNING_IDN = [("expect", b"*IDN?*56\n"), ("send", b"GD2,SN0042,1.3.0*18\n")]


@pytest.mark.slow
def test_running_board_with_a_damaged_first_idn_reply_is_asked_again(peer_factory):
    """A board already running (no banner) whose first *IDN? reply arrives damaged: the damaged line
    proves a board is there, so the identity is asked for again and the connect succeeds."""
    peer = peer_factory([("expect", b"*IDN?*56\n"), ("send", b"GD2,SN0042,1.3.0*19\n")]  # XOR is 18
                        + RUNNING_IDN + OPEN[3:])
    with driver(peer, banner_timeout_s=0.3) as g:
        assert not g.banner_seen
        assert (g.identity.serial, g.identity.firmware) == ("SN0042", "1.3.0")
        assert b"GD2,SN0042,1.3.0*19" in g.discarded_lines
    peer.finish()
    assert peer.received.count(b"*IDN?*56\n") == 2


@pytest.mark.slow
def test_running_board_with_a_dropped_first_idn_reply_is_asked_again(peer_factory):
    """A board already running whose first *IDN? reply is lost on the line: resent after the reply
    timeout, within the normal retries."""
    peer = peer_factory([("expect", b"*IDN?*56\n")] + RUNNING_IDN + OPEN[3:])
    with driver(peer, banner_timeout_s=0.3, reply_timeout_s=0.2) as g:
        assert not g.banner_seen
        assert g.identity.serial == "SN0042"
    peer.finish()
    assert peer.received.count(b"*IDN?*56\n") == 2


def test_garbled_idn_replies_on_every_attempt_say_a_device_answers(peer_factory):
    """Every reply damaged: the error names what happened (garbled answers), not 'no board'."""
    bad = [("expect", b"*IDN?*56\n"), ("send", b"GD2,SN0042,1.3.0*00\n")]
    peer = peer_factory(bad * 2)
    with pytest.raises(DeviceProtocolError, match=r"a device answers on .* damaged on 2 of 2 attempts"):
        driver(peer, banner_timeout_s=0.2, retries=1).open()
    peer.finish()


def test_reply_with_bad_checksum_is_resent_identically(peer_factory):
    peer = peer_factory(OPEN + [
        ("expect", b"POS?*73\n"), ("send", b"POS 1 2*40\n"),  # damaged: the body XOR is 4F
        ("expect", b"POS?*73\n"), ("send", b"POS 1 2*4F\n"),
    ])
    with driver(peer) as g:
        assert g.position_codes() == (1, 2)
        assert b"POS 1 2*40" in g.discarded_lines
    peer.finish()


def test_damaged_replies_on_every_attempt_raise_protocol_error_naming_the_command(peer_factory):
    bad = [("expect", b"POS?*73\n"), ("send", b"POS 1 2*00\n")]
    peer = peer_factory(OPEN + bad * 3)
    with driver(peer, retries=2) as g, pytest.raises(DeviceProtocolError, match=r"'POS\?'.*3 attempts"):
        g.position_codes()
    peer.finish()


def test_missing_reply_is_resent_then_times_out_naming_the_command(peer_factory):
    peer = peer_factory(OPEN + [("expect", b"LIM?*77\n")] * 2)
    with driver(peer, retries=1, reply_timeout_s=0.1) as g, \
            pytest.raises(DeviceTimeoutError, match=r"no reply to 'LIM\?' after 2 attempts"):
        g._do_get_limits()
    peer.finish()


def test_fault_lines_between_replies_are_recorded_not_taken_as_replies(peer_factory):
    peer = peer_factory(OPEN + [
        ("send", b"FAULT 20*68\n"),  # unsolicited, between commands: interlock opened
        ("expect", b"POS?*73\n"), ("send", b"FAULT 24*6C\n"), ("send", b"POS 0 0*4C\n"),
        ("expect", b"STAT?*2D\n"), ("send", b"STAT 24*34\n"),
    ])
    with driver(peer) as g:
        time.sleep(0.1)
        assert g.position_codes() == (0, 0)
        st = g.status()
        assert st.interlock_open and st.x_servo_fault and not st.armed
        assert st.fault_events == (0x20, 0x24)
        assert [flags for _t, flags in g.fault_log] == [0x20, 0x24]
    peer.finish()


def test_stale_reply_of_the_wrong_form_is_skipped(peer_factory):
    peer = peer_factory(OPEN + [("expect", b"POS?*73\n"), ("send", b"OK*04\n"), ("send", b"POS 3 4*4B\n")])
    with driver(peer) as g:
        assert g.position_codes() == (3, 4)
        assert b"OK*04" in g.discarded_lines
    peer.finish()


@pytest.mark.parametrize(("reply", "error", "code"), [
    (b"ERR 4 limits*77\n", LimitError, 4),
    (b"ERR 5 disarmed*71\n", NotArmedError, 5),
    (b"ERR 6 servo*0E\n", ServoFaultError, 6),
    (b"ERR 2 unknown*1F\n", GalvoCommandError, 2),
    (b"ERR 3 argument*65\n", GalvoCommandError, 3),
])
@pytest.mark.slow
def test_err_replies_to_move_raise_the_matching_error(peer_factory, reply, error, code):
    body = reply.rstrip(b"\n")
    assert body[body.rfind(b"*") + 1:] == xor_hex(body[:body.rfind(b"*")])
    peer = peer_factory(OPEN + ARM + [("expect", b"MOVE 1200 -800*07\n"), ("send", reply)])
    with driver(peer) as g:
        g.arm()
        with pytest.raises(error, match=f"ERR {code}") as info:
            g.move_codes(1200, -800)
        assert info.value.code == code
        if error is NotArmedError:
            assert not g.is_armed  # the kept state follows the board
    peer.finish()
    assert peer.received.count(b"MOVE") == 1  # refusals are final: never resent


def test_arm_with_interlock_open_raises_interlock_error(peer_factory):
    peer = peer_factory(OPEN + [("expect", b"ARM*5E\n"), ("send", b"ERR 7 interlock*1D\n")])
    with driver(peer) as g:
        with pytest.raises(InterlockError, match="ERR 7 interlock") as info:
            g.arm()
        assert info.value.code == 7
        assert not g.is_armed
    peer.finish()


def test_err_1_checksum_means_not_executed_and_is_resent(peer_factory):
    peer = peer_factory(OPEN + ARM + [
        ("expect", b"MOVE 1200 -800*07\n"), ("send", b"ERR 1 checksum*79\n"),
        ("expect", b"MOVE 1200 -800*07\n"), ("send", b"OK 420*12\n"),
    ])
    with driver(peer) as g:
        g.arm()
        assert g.move_codes(1200, -800).settle_s == pytest.approx(420e-6)
    peer.finish()


def test_out_of_limit_move_is_refused_before_anything_is_sent(peer_factory):
    peer = peer_factory(OPEN + ARM + [
        ("expect", b"LIM -1000 1000*65\n"), ("send", b"OK*04\n"),
    ])
    with driver(peer) as g:
        g.arm()
        g.set_limits(-1000, 1000)
        with pytest.raises(LimitError, match="outside the soft limits"):
            g.move_codes(1001, 0)
    peer.finish()
    assert b"MOVE" not in peer.received


def test_banner_while_waiting_for_a_reply_is_a_reset(peer_factory):
    peer = peer_factory(OPEN + ARM + [
        ("expect", b"MOVE 1200 -800*07\n"), ("send", BANNER),
        # the interface re-syncs with the board after the reset
        ("expect", b"VPD?*7D\n"), ("send", b"VPD 0.5*49\n"),
        ("expect", b"LIM?*77\n"), ("send", b"LIM -32768 32767*6A\n"),
        ("expect", b"STAT?*2D\n"), ("send", b"STAT 00*32\n"),
    ])
    with driver(peer) as g:
        g.arm()
        with pytest.raises(GalvoResetError, match="reset itself"):
            g.move_codes(1200, -800)
        assert not g.is_armed
    peer.finish()


def test_loop_url_is_opened_but_an_echo_is_no_gd2():
    """``loop://`` echoes the host's own ``*IDN?``: not a valid identity, so the open fails clearly."""
    g = GD2Galvo("loop://", banner_timeout_s=0.05, reply_timeout_s=0.05)
    with pytest.raises(DeviceNotFoundError, match="no GD-2 answered on 'loop://'"):
        g.open()
    assert not g.is_open
    assert b"*IDN?*56" in g.discarded_lines


def test_unopenable_port_is_not_found():
    with pytest.raises(DeviceNotFoundError, match="cannot open the GD-2 port") as info:
        GD2Galvo("/dev/nonexistent-gd2-port").open()
    assert info.value.__cause__ is not None
