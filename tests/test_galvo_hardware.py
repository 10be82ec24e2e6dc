"""Hardware-in-the-loop tests against a real GD-2 board.

Run with ``pytest --hardware`` and ``NLOS_GD2_PORT`` set to the board's port (e.g. ``/dev/ttyUSB0``).
Moves are made only with ``NLOS_GD2_ALLOW_MOVE=1`` (small steps around the centre, soft limits
+-2000 codes; make sure the laser is blocked or the scan area is safe).
"""

from __future__ import annotations

import os

import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.probe import probe_galvo

PORT = os.environ.get("NLOS_GD2_PORT")

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not PORT, reason="set NLOS_GD2_PORT to the GD-2's serial port"),
]


def test_real_board_identity_and_settings():
    with GD2Galvo(PORT) as g:
        assert g.identity.model == "GD2"
        assert g.identity.serial and g.identity.firmware
        assert g.volts_per_degree > 0
        lo, hi = g.limits_codes
        assert -32768 <= lo < hi <= 32767
        g.status()


def test_real_board_probe_lines():
    lines = probe_galvo(PORT)
    assert lines[0].startswith(f"galvo on {PORT}: GD2")


@pytest.mark.skipif(os.environ.get("NLOS_GD2_ALLOW_MOVE") != "1", reason="set NLOS_GD2_ALLOW_MOVE=1 to move")
def test_real_board_small_moves_settle_and_read_back():
    with GD2Galvo(PORT) as g:
        g.set_limits(-2000, 2000)
        g.arm()
        try:
            for x, y in [(0, 0), (500, -500), (-1000, 1000), (0, 0)]:
                move = g.move_codes(x, y)
                assert 0 < move.settle_s < 0.05
                px, py = g.position_codes()
                assert abs(px - x) <= 2 and abs(py - y) <= 2  # the manual: within 2 codes when settled
        finally:
            g.disarm()
