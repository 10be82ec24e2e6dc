"""The confocal runner's count-rate check on a replayed recording: a 4 × 4 raster written here as a T3 image PTU,
one of whose points counts more photons per second than the protocol allows (pile-up would distort its
histogram), replayed through snAPI's file device behind the simulated GD-2.

The runner retakes that point (the replay is sent back to the same recorded point each time), then pauses
with a reason that names the detector and the count rate; the points before it are in the file.
"""

import importlib.util

import numpy as np
import ptufile
import pytest
from scipy.special import ndtr

from nlos_lab.acquisition.confocal import ConfocalRunner, window_start_bin
from nlos_lab.acquisition.events import DeviceRole, EventKind, PauseCause, RejectReason, ScanState
from nlos_lab.acquisition.protocols import confocal_grid, parse_protocol
from nlos_lab.app.bench import SimConfocalSpec, open_bench
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.scanfile import read_scan

pytestmark = pytest.mark.skipif(importlib.util.find_spec("snAPI") is None, reason="snAPI is not installed")

N = 4
SIDE_M = 0.3
SCANNER_M = np.array([0.0, 0.0, 0.5])
SYNC_HZ = 40e6
BIN_S = 16e-12
DWELL_S = 0.01
FWHM_S = 40e-12
MAX_RATE_HZ = 2e5
HOT = 6                         # the point that counts too fast
MAX_RETAKES = 2



def confocal_protocol(name: str, *, max_count_rate_hz: float, max_retakes: int) -> str:
    """The N × N raster of the recording below, at its dwell and bin width."""
    return f"""
name = "{name}"
[scan]
pattern = "confocal"
points = {N}
side_m = {SIDE_M}
[tcspc]
dwell_s = {DWELL_S}
bin_width_s = {BIN_S}
bins = 256
max_count_rate_hz = {max_count_rate_hz}
[reference]
max_retakes = {max_retakes}
"""


PROTOCOL = confocal_protocol("hot-point", max_count_rate_hz=MAX_RATE_HZ, max_retakes=MAX_RETAKES)


def recording(path, hot: int | None = HOT) -> np.ndarray:
    """(N·N, T) counts: each point's direct reflection (up to 1000 photons, 0.1 MHz over the dwell, falling as
    cos θ / r² across the wall; the point ``hot``, if any, 20 times more), at the delay 2·|scanner − point| / c
    of a sync delay of zero, as a bin-integrated Gaussian of FWHM_S; plus a few dark counts per point. Poisson-drawn,
    written as a GenericT3 image PTU."""
    spots = confocal_grid(N, SIDE_M)
    r = np.linalg.norm(spots - SCANNER_M, axis=1)
    t0 = 2 * r / C_M_PER_S
    n_bins = int(round(1 / SYNC_HZ / BIN_S))
    edges = np.arange(n_bins + 1) * BIN_S
    sigma = FWHM_S / (2 * np.sqrt(2 * np.log(2)))
    lambert = SCANNER_M[2] / r**3
    photons = 1000.0 * lambert / lambert.max()
    if hot is not None:
        photons[hot] *= 20
    expected = photons[:, None] * np.diff(ndtr((edges[None, :] - t0[:, None]) / sigma), axis=1) + 5.0 / n_bins
    counts = np.random.default_rng(5).poisson(expected)
    ptufile.imwrite(path, counts.reshape(N, N, n_bins).astype(np.uint16), 1 / SYNC_HZ, BIN_S, pixel_time=DWELL_S,
                    record_type=ptufile.PtuRecordType.GenericT3, tags={"HW_InpChannels": 1})
    return counts


def recorded(histogram: np.ndarray, written: np.ndarray) -> bool:
    """The histogram holds exactly the written bins (its last bin, the part of a bin the sync period cuts,
    holds nothing)."""
    return np.array_equal(histogram[:written.size], written) and not histogram[written.size:].any()


@pytest.mark.slow
def test_a_point_counting_too_fast_is_retaken_then_the_scan_pauses_naming_the_detector(tmp_path):
    counts = recording(tmp_path / "hot.ptu")
    protocol = parse_protocol(PROTOCOL)
    events = []
    with open_bench(SimConfocalSpec(f"ptu:{tmp_path / 'hot.ptu'}", scanner_m=tuple(SCANNER_M), fwhm_s=FWHM_S)) as bench:
        outcome = ConfocalRunner(protocol, bench, tmp_path / "scan.h5", on_event=events.append).run()
        first = window_start_bin(bench, protocol)
        # a replay goes to any recorded point, and to none it does not hold
        bench.detector.seek(2)
        assert recorded(bench.detector.histogram(DWELL_S).counts, counts[2])
        with pytest.raises(InvalidParameterError, match="beyond the recording"):
            bench.detector.seek(N * N)

    assert outcome.state == ScanState.PAUSED and outcome.acquired == HOT
    at_hot = [e for e in events if e.position == HOT]
    # every take of the hot point is the hot point's recording: the replay stayed on it
    takes = [e.image for e in at_hot if e.kind == EventKind.FRAME_ACQUIRED]
    assert len(takes) == MAX_RETAKES + 1
    assert all(recorded(t, counts[HOT]) for t in takes)
    retakes = [e for e in at_hot if e.kind == EventKind.RETAKE]
    assert len(retakes) == MAX_RETAKES and all(e.reason is RejectReason.COUNT_RATE for e in retakes)
    paused = next(e for e in events if e.kind == EventKind.PAUSED)
    assert (paused.position, paused.cause, paused.device, paused.reason) == (
        HOT, PauseCause.DEVICE, DeviceRole.DETECTOR, RejectReason.COUNT_RATE)
    rate = counts[HOT].sum() / DWELL_S
    assert rate > MAX_RATE_HZ and f"{rate:.4g} counts/s" in paused.message and "detector" in paused.message
    # the points before the hot one are in the file, each its own recorded window after the direct reflection
    scan = read_scan(tmp_path / "scan.h5")
    assert np.array_equal(np.flatnonzero(scan.acquired), np.arange(HOT))
    for i in range(HOT):
        np.testing.assert_array_equal(scan.images[i, 0], counts[i, first:first + scan.setup.n_bins])
