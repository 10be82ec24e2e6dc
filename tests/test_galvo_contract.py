"""One contract for the GalvoScanner interface, run against every implementation.

Implementations: the GD-2 driver talking to the simulated board over a real pseudo-terminal
(``/dev/pts/N``) and over a TCP socket on 127.0.0.1. Each test states a behaviour a lab user relies on.
"""

from __future__ import annotations

import numpy as np
import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.probe import probe_galvo
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.serial_servers import PtyServer, TcpServer

from nlos_lab.acquisition.devices import GalvoScanner, NotArmedError
from nlos_lab.errors import (
    DeviceStateError,
    InterlockError,
    InvalidParameterError,
    LimitError,
    ServoFaultError,
)
from nlos_lab.galvo_optics import default_optics


@pytest.fixture(params=["pty", "tcp"])
def rig(request):
    """(unopened driver, simulated board, port) for each transport."""
    sim = SimGD2(serial="SN0777", firmware="2.0.1")
    if request.param == "pty":
        server = PtyServer(sim)
        port = server.pts_path
        assert port.startswith("/dev/pts/")
    else:
        server = TcpServer(sim)
        port = server.url
    galvo = GD2Galvo(port, reply_timeout_s=0.5)
    yield galvo, sim, port
    galvo.close()
    server.stop()


@pytest.fixture
def galvo(rig):
    g, sim, _port = rig
    g.open()
    return g, sim


def moves_sent(sim) -> int:
    return sum(1 for line in sim.received_lines if line.startswith(b"MOVE"))


def test_is_a_galvo_scanner(rig):
    assert isinstance(rig[0], GalvoScanner)


@pytest.mark.slow
def test_open_close_and_context_manager(rig):
    g, sim, _ = rig
    with g as opened:
        assert opened is g and g.is_open
        assert (g.identity.model, g.identity.serial, g.identity.firmware) == ("GD2", "SN0777", "2.0.1")
    assert not g.is_open
    g.close()  # safe twice
    with pytest.raises(DeviceStateError, match="not open"):
        g.position_codes()
    g.open()
    g.open()  # opening an open device does nothing
    assert sim.opens == 2


def test_settings_are_read_from_the_board(galvo):
    g, sim = galvo
    assert g.volts_per_degree == sim.firmware.volts_per_degree
    assert g.limits_codes == (-32768, 32767)
    assert not g.is_armed
    assert g.optics.volts_per_degree == g.volts_per_degree


def test_soft_limits_are_validated_kept_and_sent(galvo):
    g, sim = galvo
    g.set_limits(-12000, 15000)
    assert g.limits_codes == (-12000, 15000)
    assert sim.firmware.limits == (-12000, 15000)
    for bad in [(100, 100), (200, -200)]:
        with pytest.raises(InvalidParameterError, match="min_code < max_code"):
            g.set_limits(*bad)
    with pytest.raises(LimitError, match="DAC range"):
        g.set_limits(-40000, 0)
    for bad in [(1.5, 10), (True, 10), ("1", 10)]:
        with pytest.raises(InvalidParameterError, match="integer DAC code"):
            g.set_limits(*bad)
    assert sim.firmware.limits == (-12000, 15000)  # refused settings never reached the board


def test_move_needs_arm_and_is_refused_before_sending(galvo):
    g, sim = galvo
    with pytest.raises(NotArmedError, match="not armed") as info:
        g.move_codes(100, 100)
    assert info.value.code == 5
    assert moves_sent(sim) == 0


def test_out_of_limit_moves_never_reach_the_wire(galvo):
    g, sim = galvo
    g.set_limits(-1000, 1000)
    g.arm()
    for x, y in [(1001, 0), (0, -1001), (40000, 0)]:
        with pytest.raises(LimitError):
            g.move_codes(x, y)
    with pytest.raises(InvalidParameterError, match="integer"):
        g.move_codes(1.0, 0)
    assert moves_sent(sim) == 0
    assert sim.moves == 0


def test_arm_move_read_back_and_status(galvo):
    g, sim = galvo
    g.arm()
    assert g.is_armed and g.status().armed
    move = g.move_codes(1200, -800)
    assert (move.x_code, move.y_code) == (1200, -800)
    assert 300e-6 <= move.settle_s <= 5e-3  # the manual's settle range
    assert g.position_codes() == (1200, -800) == sim.position_codes()
    assert g.setpoint_codes == (1200, -800)
    g.disarm()
    assert not g.is_armed and not g.status().armed
    assert sim.beam_wall_point() is None  # outputs at 0 V: the laser spot is no longer steered


def test_point_at_lights_the_wall_point_within_a_tenth_of_a_millimetre(galvo):
    """The driver's optics model (nominal) matches the sim's scanner, so the lit spot is the target."""
    g, sim = galvo
    g.arm()
    for target in [(0.0, 0.0, 0.0), (0.05, 0.1, 0.0), (-0.09, -0.18, 0.0), (0.09, 0.18, 0.0)]:
        move = g.point_at(target)
        assert move.wall_point_m == pytest.approx(target)
        lit = sim.beam_wall_point()
        assert np.linalg.norm(lit - np.asarray(target)) < 1e-4


def test_point_at_refuses_unreachable_or_off_wall_points(galvo):
    g, sim = galvo
    g.arm()
    g.set_limits(-5000, 5000)
    with pytest.raises(LimitError, match="soft limits"):
        g.point_at((0.15, 0.0, 0.0))  # needs more than 5000 codes
    with pytest.raises(InvalidParameterError, match="wall plane"):
        g.point_at((0.0, 0.0, 0.01))
    with pytest.raises(InvalidParameterError):
        g.point_at((0.0, float("nan"), 0.0))
    assert moves_sent(sim) == 0
    assert g.codes_for((0.01, 0.01, 0.0)) == default_optics().codes_for((0.01, 0.01, 0.0))


def test_reset_disarms_and_keeps_our_soft_limits(galvo):
    g, sim = galvo
    g.set_limits(-2000, 2000)
    g.arm()
    g.move_codes(500, 500)
    g.reset()
    assert not g.is_armed and not sim.armed
    assert sim.position_codes() == (0, 0)
    assert g.limits_codes == (-2000, 2000) == sim.firmware.limits  # re-sent after RST reset them


def test_interlock_refuses_arm(galvo):
    g, sim = galvo
    sim.set_interlock(True)
    with pytest.raises(InterlockError, match="ERR 7") as info:
        g.arm()
    assert info.value.code == 7
    assert not g.is_armed and not sim.armed
    st = g.status()
    assert st.interlock_open and not st.ok and st.faults == ("interlock_open",)
    sim.set_interlock(False)
    g.arm()
    assert g.is_armed


def test_servo_fault_is_reported_and_refuses_moves(galvo):
    g, sim = galvo
    g.arm()
    sim.servo_fault("y")
    with pytest.raises(ServoFaultError, match="ERR 6") as info:
        g.move_codes(10, 10)
    assert info.value.code == 6
    st = g.status()
    assert st.y_servo_fault and not st.x_servo_fault
    assert st.fault_events and st.fault_events[0] & 0x08  # the FAULT line that announced it
    assert g.status().fault_events == ()  # reported once
    g.reset()
    assert g.status().ok


def test_probe_prints_identity_status_limits_and_vpd(rig):
    _g, _sim, port = rig
    lines = probe_galvo(port)
    text = "\n".join(lines)
    assert "SN0777" in text and "2.0.1" in text
    assert "-32768" in text and "32767" in text
    assert "0.5 V/deg" in text
    assert "armed: no" in text


def test_optics_model_must_use_the_boards_volts_per_degree(rig):
    g, _sim, port = rig
    g.optics = default_optics(volts_per_degree=0.5)  # before open: checked against the board at open
    g.open()
    with pytest.raises(InvalidParameterError, match="board reports 0.5 V/deg"):
        g.optics = default_optics(volts_per_degree=0.8)
    other = GD2Galvo(port, optics=default_optics(volts_per_degree=0.8))
    g.close()
    with pytest.raises(InvalidParameterError, match="assumes 0.8 V/deg"):
        other.open()
    assert not other.is_open


def test_one_command_in_flight_from_several_threads(galvo):
    """Two threads share the scanner: the lock keeps one command on the wire at a time, so the board
    never answers busy and every thread gets its own reply."""
    import threading

    g, sim = galvo
    g.arm()
    g.move_codes(700, -300)
    results, errors = [], []

    def worker():
        try:
            for _ in range(15):
                results.append(g.position_codes())
                results.append(g.status().armed)
        except Exception as err:  # collected and asserted on in the main thread
            errors.append(err)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == []
    assert results.count((700, -300)) == 30 and results.count(True) == 30
    assert not any(line.startswith(b"ERR 8") for line in sim.sent_lines)


def test_over_temperature_is_reported(galvo):
    g, sim = galvo
    sim.set_over_temperature(True)
    st = g.status()
    assert st.over_temperature and st.faults == ("over_temperature",)
    assert st.fault_events == (0x10,)


def test_an_implementation_missing_a_hook_cannot_be_made():
    """The hooks are abstract: a galvo class that leaves one out fails when built, not at its first move."""
    class NoMove(GalvoScanner):
        def _do_open(self): ...
        def _do_close(self): ...
        def _do_reconnect(self): ...
        def _do_arm(self): ...
        def _do_disarm(self): ...
        def _do_reset(self): ...
        def _do_position(self): ...
        def _do_status(self): ...
        def _do_set_limits(self, min_code, max_code): ...
        def _do_get_limits(self): ...
        def _do_get_vpd(self): ...

    with pytest.raises(TypeError, match="_do_move"):
        NoMove()
