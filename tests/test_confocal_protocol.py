"""Confocal raster protocols: the shipped ones load into their grids, and bad values are refused in one line
naming the key, the value and what is allowed, before any device moves."""

import numpy as np
import pytest

from nlos_lab.acquisition.limits import MULTIHARP_150_LIMITS
from nlos_lab.acquisition.protocols import PROTOCOLS_DIR, is_confocal_protocol, load_protocol, parse_protocol
from nlos_lab.errors import ProtocolFileError

MINIMAL = """
name = "c"
[scan]
pattern = "confocal"
points = 4
side_m = 0.3
"""


@pytest.mark.parametrize("name, points", [("confocal-32", 32), ("confocal-64", 64)])
def test_shipped_confocal_protocols_load(name, points):
    p = load_protocol(name)
    assert p.is_confocal and is_confocal_protocol(name)
    assert p.n_positions == points * points and p.tcspc.dwell_s == 0.01
    assert p.source == (PROTOCOLS_DIR / f"{name}.toml").read_text()


def test_the_grid_is_square_centred_and_recorded_line_by_line():
    """Point k lies on line k // N (y) at column k % N (x), a pitch side / (N − 1) apart, centred where asked."""
    p = parse_protocol(MINIMAL.replace("side_m = 0.3", "side_m = 0.3\ncentre_m = [0.1, -0.05]"))
    pitch = 0.3 / 3
    assert p.pitch_m == pytest.approx(pitch)
    grid = p.spots_m.reshape(4, 4, 3)
    np.testing.assert_allclose(np.diff(grid[:, :, 0], axis=1), pitch)     # along a line: x
    np.testing.assert_allclose(np.diff(grid[:, :, 1], axis=0), pitch)     # line to line: y
    np.testing.assert_allclose(p.spots_m.mean(axis=0), [0.1, -0.05, 0.0], atol=1e-12)
    assert not p.spots_m[:, 2].any()


def test_defaults_and_a_time_window_in_seconds():
    p = parse_protocol(MINIMAL + "[tcspc]\nbin_width_s = 16e-12\ntime_window_s = 4.096e-9\n")
    assert p.tcspc.n_bins == 256 and p.reference.max_retakes == 3 and p.output == "c.h5"
    assert not is_confocal_protocol("preview") and not load_protocol("preview").is_confocal


@pytest.mark.parametrize("text, message", [
    (MINIMAL.replace("points = 4", "points = 1"), "[scan] points = 1 is out of range: allowed [2, 100]"),
    (MINIMAL.replace("points = 4", "points = 4.5"), "[scan] points = 4.5: expected an integer"),
    (MINIMAL + "positions = 3\n", "[scan] has unknown key 'positions'; allowed keys:"),
    (MINIMAL.replace("side_m = 0.3", "side_m = 0"), "[scan] side_m = 0 is out of range: allowed (0, 5]"),
    (MINIMAL + "centre_m = [0.1]\n", "[scan] centre_m = [0.1]: expected [x, y] in metres"),
    (MINIMAL + "[tcspc]\ndwell_s = 1e-4\n", "[tcspc] dwell_s = 0.0001 is out of range: allowed [0.001, 3600]"),
    (MINIMAL + "[tcspc]\nbin_width_s = 3e-12\n", "[tcspc] bin_width_s = 3e-12: allowed values on the PicoQuant PTU"),
    (MINIMAL + "[tcspc]\nbins = 100\ntime_window_s = 1e-9\n", "[tcspc] give bins or time_window_s"),
    (MINIMAL + "[tcspc]\nbin_width_s = 8e-12\ntime_window_s = 1.003e-9\n",
     "[tcspc] time_window_s = 1.003e-09 is not a whole number of bins of 8e-12 s"),
    (MINIMAL + "[tcspc]\nbins = 40000\n", "[tcspc] bins = 40000 is out of range: allowed [1, 32768]"),
    (MINIMAL + "[tcspc]\nmax_count_rate_hz = 0\n", "[tcspc] max_count_rate_hz = 0 is out of range"),
    (MINIMAL + "[tcspc]\ngain = 3\n", "[tcspc] has unknown key 'gain'; allowed keys:"),
    (MINIMAL + "[reference]\njitter_tolerance_s = 0\n", "[reference] jitter_tolerance_s = 0 is out of range"),
    (MINIMAL + "[reference]\nmax_retakes = -1\n", "[reference] max_retakes = -1 is out of range: allowed [0, 100]"),
    (MINIMAL + "[camera]\nmcp_gain = 40\n", "[camera] is for streak scans; a confocal protocol"),
    (MINIMAL + "[output]\npath = '/tmp/x.h5'\n", "[output] path = '/tmp/x.h5' is absolute"),
])
def test_bad_values_are_refused_in_one_line(text, message):
    with pytest.raises(ProtocolFileError) as info:
        parse_protocol(text)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_bin_widths_are_those_of_the_detector_it_will_run_on():
    """A MultiHarp 150 P bins at 5 ps × 2**k: the shipped 8 ps bins are refused against its table, 10 ps pass."""
    text = (PROTOCOLS_DIR / "confocal-32.toml").read_text()
    with pytest.raises(ProtocolFileError, match=r"bin_width_s = 8e-12: allowed values on the PicoQuant MultiHarp"):
        parse_protocol(text, tcspc_limits=MULTIHARP_150_LIMITS)
    finer = parse_protocol(text.replace("8e-12", "10e-12"), tcspc_limits=MULTIHARP_150_LIMITS)
    assert finer.tcspc.bin_width_s == 10e-12
