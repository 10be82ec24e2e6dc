"""Scan protocols: the shipped ones load, and bad files are refused with key, value and what is allowed."""

import numpy as np
import pytest

from nlos_lab.acquisition.protocols import PROTOCOLS_DIR, load_protocol, parse_protocol
from nlos_lab.errors import ProtocolFileError

MINIMAL = """
name = "t"
[scan]
pattern = "lines"
positions = 6
"""


@pytest.mark.parametrize("name, positions", [("paper-60", 60), ("preview", 12), ("letters-depth", 60)])
def test_shipped_protocols_load(name, positions):
    p = load_protocol(name)
    assert p.n_positions == positions
    assert p.source == (PROTOCOLS_DIR / f"{name}.toml").read_text()
    assert np.all(np.abs(p.spots_m[:, 1]) >= 0.03)           # never on the camera line


def test_defaults_fill_what_a_protocol_leaves_out():
    p = parse_protocol(MINIMAL)
    assert p.camera.time_range_s == 1e-9 and p.calibration.max_retakes == 3 and p.output == "t.h5"


def test_explicit_spots():
    p = parse_protocol('[scan]\npattern = "explicit"\nspots_m = [[0.0, 0.05], [0.02, -0.05]]\n')
    np.testing.assert_array_equal(p.spots_m, [[0.0, 0.05, 0.0], [0.02, -0.05, 0.0]])


@pytest.mark.parametrize("text, message", [
    (MINIMAL + "colour = 3\n", "[scan] has unknown key 'colour'; allowed keys:"),
    ("nmae = 'x'\n" + MINIMAL, "[top level] has unknown key 'nmae'"),
    (MINIMAL + "[camera]\nmcp_gain = 'high'\n", "[camera] mcp_gain = 'high': expected an integer"),
    (MINIMAL + "[camera]\nmcp_gain = 64\n", "[camera] mcp_gain = 64 is out of range: allowed [0, 63]"),
    (MINIMAL + "[camera]\nmcp_gain = 4.5\n", "[camera] mcp_gain = 4.5: expected an integer"),
    (MINIMAL + "[camera]\nexposure_s = 0.0001\n", "[camera] exposure_s = 0.0001 is out of range: allowed [0.001, 10]"),
    (MINIMAL + "[camera]\ntime_range_s = 3e-9\n", "time_range_s = 3e-09: allowed values are 5e-10, 1e-09"),
    (MINIMAL + "[camera]\ntrigger = 'auto'\n", "[camera] trigger = 'auto': allowed values are 'internal', 'external'"),
    (MINIMAL + "[calibration]\njitter_tolerance_s = 0\n", "jitter_tolerance_s = 0 is out of range: allowed (0"),
    ("[scan]\npositions = 0\n", "[scan] positions = 0 is out of range: allowed [1, 10000]"),
    ("[scan]\npattern = 'spiral'\n", "[scan] pattern = 'spiral': allowed values are 'lines', 'explicit'"),
    ("[scan]\npattern = 'explicit'\nspots_m = [[0.0, 0.5]]\n", "[scan] spots_m[0][1] = 0.5 is out of range"),
    ("[scan]\npattern = 'explicit'\nspots_m = [[0.0]]\n", "spots_m[0] = [0.0]: expected [x, y] in metres"),
    ("name = 't'\n", "missing [scan] table"),
    ("[scan\n", "not valid TOML"),
])
def test_bad_protocols_are_refused_with_a_clear_message(text, message):
    with pytest.raises(ProtocolFileError) as info:
        parse_protocol(text)
    assert message in str(info.value)


def test_missing_protocol_file_lists_the_shipped_ones(tmp_path):
    shipped = "confocal-32, confocal-64, letters-depth, paper-60, preview"
    with pytest.raises(ProtocolFileError, match=f"does not exist .shipped protocols: {shipped}"):
        load_protocol(tmp_path / "nope.toml")
