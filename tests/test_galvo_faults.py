"""Fault tests: each asserts the outcome a lab user needs when the link or the board misbehaves.

The real driver talks to the simulated GD-2 over a pty (through its stable symlink, like
``/dev/serial/by-id``) or TCP; faults are injected in the simulated board's wire layer.
"""

from __future__ import annotations

import os
import time

import pytest
from nlos_lab.drivers.gd2 import LINK_ERRORS, GD2Galvo
from nlos_lab.sim_devices.gd2 import SimGD2, frame_line
from nlos_lab.sim_devices.gd2_firmware import GD2Firmware
from nlos_lab.sim_devices.serial_servers import PtyServer, TcpServer

from nlos_lab.acquisition.devices import GalvoResetError
from nlos_lab.errors import (
    DeviceDisconnectedError,
    DeviceProtocolError,
    DeviceTimeoutError,
    InterlockError,
    ServoFaultError,
)


@pytest.fixture(params=["pty", "tcp"])
def link(request, tmp_path):
    sim = SimGD2()
    if request.param == "pty":
        server = PtyServer(sim, link_path=str(tmp_path / "gd2"))
        port = server.path
        assert os.path.realpath(port).startswith("/dev/pts/")
    else:
        server = TcpServer(sim)
        port = server.url
    galvo = GD2Galvo(port, reply_timeout_s=0.15, retries=3)
    galvo.open()
    yield galvo, sim
    galvo.close()
    server.stop()


def sent(sim, prefix: bytes) -> list[bytes]:
    return [line for line in sim.received_lines if line.startswith(prefix)]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["corrupt_replies", "bad_checksum_replies", "drop_replies"])
def test_damaged_or_lost_move_reply_is_retried_and_the_mirror_moves_once(link, fault):
    g, sim = link
    g.arm()
    getattr(sim, fault)(1, command="MOVE")
    move = g.move_codes(2500, -1500)
    assert (move.x_code, move.y_code) == (2500, -1500)
    assert sim.moves == 1  # the resent MOVE is to the same absolute setpoint: no second motion
    assert sim.move_commands == 2
    moves = sent(sim, b"MOVE")
    assert moves == [b"MOVE 2500 -1500*3F\n"] * 2  # resent byte for byte
    assert g.position_codes() == (2500, -1500)


def test_command_damaged_on_the_way_in_is_resent_and_executed_once(link):
    g, sim = link
    g.arm()
    sim.corrupt_commands(1)
    g.move_codes(300, 400)
    assert sim.move_commands == 1 and sim.moves == 1
    assert len(sent(sim, b"MOVE")) == 2  # the first was answered ERR 1 and not executed


def test_reply_damaged_every_time_gives_a_protocol_error_naming_the_command(link):
    g, sim = link
    g.arm()
    sim.corrupt_replies(10, command="MOVE")
    with pytest.raises(DeviceProtocolError, match=r"damaged reply to 'MOVE 10 20' on all 4 attempts"):
        g.move_codes(10, 20)
    assert len(sent(sim, b"MOVE")) == 4  # bounded: retries + 1
    assert sim.moves == 1


@pytest.mark.slow
def test_no_reply_at_all_gives_a_timeout_naming_the_command(link):
    g, sim = link
    sim.drop_replies(10, command="POS?")
    with pytest.raises(DeviceTimeoutError, match=r"no reply to 'POS\?' after 4 attempts"):
        g.position_codes()
    assert len(sent(sim, b"POS?")) == 4


@pytest.mark.slow
def test_a_late_reply_does_not_confuse_later_commands(link):
    """The MOVE reply comes after the driver gave up waiting: the resend is answered ERR 8 busy after it."""
    g, sim = link
    g.arm()
    sim.delay_replies(0.2, command="MOVE")
    g.move_codes(1000, 1000)
    assert sim.moves == 1
    assert g.position_codes() == (1000, 1000)
    assert g.status().armed
    assert g.position_codes() == (1000, 1000)


@pytest.mark.slow
def test_disconnect_raises_a_clear_error_and_the_next_call_reconnects(link):
    g, sim = link
    g.set_limits(-20000, 20000)
    g.arm()
    g.move_codes(100, 100)
    opens = sim.opens
    sim.disconnect()
    with pytest.raises(DeviceDisconnectedError, match="disconnected during") as info:
        g.move_codes(200, 200)
    assert isinstance(info.value.__cause__, LINK_ERRORS)
    assert not g.is_armed
    # the next call reopens the port: the board was reset (disarmed), our soft limits are sent again
    st = g.status()
    assert sim.opens == opens + 1
    assert not st.armed
    assert g.limits_codes == (-20000, 20000) == sim.firmware.limits
    g.arm()
    g.move_codes(200, 200)
    assert sim.position_codes() == (200, 200)


@pytest.mark.slow
def test_a_dropped_link_is_always_reported_as_disconnected_whatever_the_transport_raised(link):
    """A pulled cable shows up as an error from write(), from flush() (``termios.error`` on a pseudo-terminal
    whose other end closed between the two, which is not an OSError) or from the next read, depending on
    timing: every one of them must become the driver's DeviceDisconnectedError, never a raw transport
    exception, or the sequencer could not reconnect. The race is hit by commanding right after the drop."""
    g, sim = link
    for i in range(16):
        g.arm()                  # reopens the port after the previous drop; the board came back disarmed
        sim.disconnect()
        raised = None
        for _ in range(3):       # the command may still get through before the simulator hangs up
            try:
                g.move_codes(100 + i, 100)
            except DeviceDisconnectedError as err:
                raised = err
                break
        assert raised is not None, "the link was dropped but three moves went through"
        assert isinstance(raised.__cause__, LINK_ERRORS)


@pytest.mark.slow
def test_explicit_reconnect(link):
    g, sim = link
    opens = sim.opens
    g.reconnect()
    assert sim.opens == opens + 1
    assert g.identity.serial == "SN0042"


def test_interlock_refuses_arm_with_the_manuals_error(link):
    g, sim = link
    sim.set_interlock(True)
    with pytest.raises(InterlockError, match="ERR 7 interlock") as info:
        g.arm()
    assert info.value.code == 7
    assert not sim.armed
    assert sim.beam_wall_point() is None
    assert sent(sim, b"ARM") == [b"ARM*5E\n"]  # a refusal is final, not retried


def test_interlock_opening_while_armed_disarms_and_is_reported(link):
    g, sim = link
    g.arm()
    g.move_codes(500, 500)
    sim.set_interlock(True)
    st = g.status()
    assert st.interlock_open and not st.armed and not g.is_armed
    assert st.fault_events == (0x20,)


def test_servo_that_does_not_settle_answers_err_6(link):
    g, sim = link
    g.arm()
    sim.stick_servo("x")
    with pytest.raises(ServoFaultError, match="ERR 6 servo"):
        g.move_codes(3000, 0)
    st = g.status()
    assert st.x_servo_fault and st.fault_events == (0x05,)


@pytest.mark.slow
def test_power_cycle_is_seen_as_a_reset(link):
    g, sim = link
    g.set_limits(-3000, 3000)
    g.arm()
    sim.power_cycle()
    time.sleep(sim.boot_s + 0.05)  # the banner arrives between commands
    with pytest.raises(GalvoResetError, match="reset itself"):
        g.move_codes(10, 10)
    assert not g.is_armed
    assert sim.firmware.limits == (-3000, 3000)  # the interface sent its soft limits again


def test_realistic_timing_waits_for_the_servo():
    """With realistic timing the driver still gets its replies (sent only after the modelled settle time,
    see the scheduling test below): OK <settle_us> reports the manual's ranges, and a stuck servo's ERR 6,
    sent after 50 ms, arrives within the reply timeout."""
    sim = SimGD2(realistic_timing=True)
    server = TcpServer(sim)
    try:
        with GD2Galvo(server.url, reply_timeout_s=0.5) as g:
            g.arm()
            small = g.move_codes(1000, 0)  # 0.61 deg: the manual says 300-500 us
            assert 300e-6 <= small.settle_s <= 500e-6
            g.move_codes(-32768, -32768)
            move = g.move_codes(32767, 32767)
            expected_us = GD2Firmware().settle_us((-32768, -32768), (32767, 32767))
            assert move.settle_s == pytest.approx(expected_us * 1e-6)
            assert 4.5e-3 < move.settle_s <= 5e-3  # the manual: a full-scale step takes up to 5 ms
            sim.stick_servo("y")
            with pytest.raises(ServoFaultError):
                g.move_codes(0, 0)  # ERR 6 comes after 50 ms, still inside the reply timeout
    finally:
        server.stop()


def test_sim_answers_busy_in_order_while_a_reply_is_pending():
    sim = SimGD2(realistic_timing=True, boot_s=0.0)
    link = sim.attach("test")
    now = time.monotonic() + 1.0
    link.feed(frame_line("ARM"), now)
    link.feed(frame_line("MOVE 30000 0"), now)
    link.feed(frame_line("POS?"), now)  # arrives while the MOVE is still settling
    settle_us = GD2Firmware().settle_us((0, 0), (30000, 0))
    assert link.take_output(now + settle_us * 1e-6 / 2).split(b"\n")[1:] == [b"OK*04", b""]  # not yet
    out = link.take_output(now + 1.0)
    assert out == frame_line(f"OK {settle_us}") + b"ERR 8 busy*60\n"


def test_sim_rejects_bad_checksums_and_ignores_commands_before_the_banner():
    sim = SimGD2(boot_s=10.0)
    link = sim.attach("test")
    link.feed(b"*IDN?*56\n")  # still booting: lost
    assert link.take_output(time.monotonic() + 20) == b"GD2 READY*5A\n"
    link.ready_at = 0.0
    link.feed(b"*IDN?*57\n*IDN?\nSTAT?*2d\n*IDN?*56\n")
    assert link.take_output() == (b"ERR 1 checksum*79\nERR 1 checksum*79\nERR 1 checksum*79\n"
                                  b"GD2,SN0042,1.3.0*18\n")


def test_board_still_gone_keeps_raising_disconnected_until_it_is_back():
    sim = SimGD2()
    server = TcpServer(sim)
    port = server.port
    g = GD2Galvo(server.url, reply_timeout_s=0.15)
    try:
        g.open()
        sim.disconnect()
        server.stop()  # the board stays away
        with pytest.raises(DeviceDisconnectedError):
            g.position_codes()
        with pytest.raises(DeviceDisconnectedError, match="still gone") as info:
            g.position_codes()  # the reconnect attempt fails: still a clear disconnected error
        assert info.value.__cause__ is not None
        server = TcpServer(sim, port=port)  # plugged in again
        assert g.position_codes() == (0, 0)
        assert g.identity.serial == "SN0042"
    finally:
        g.close()
        server.stop()
