"""The PicoQuant driver on snAPI's file device: PTU image recordings written here with ptufile are replayed
through the vendor's code path (its worker process, unfold), and the histograms give back the recorded photons.

Each snAPI replay costs more than a second, so one module-scoped replay serves the photon tests.
"""

from __future__ import annotations

import importlib.util
import os
import signal

import numpy as np
import ptufile
import pytest
from nlos_lab.drivers.picoquant import PicoQuantTCSPC

from nlos_lab.errors import DeviceDisconnectedError, DeviceStateError, InvalidParameterError

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("snAPI") is None, reason="snAPI is not installed")]

SYNC_HZ = 40e6
RES_S = 100e-12
PIXEL_S = 1e-3
Y, X, H = 3, 4, 64


def write_image(path, seed):
    """A Y x X image, one channel, H recorded bins of RES_S; pixel k's photons sit in their own bins."""
    rng = np.random.default_rng(seed)
    data = rng.poisson(0.6, (Y, X, H)).astype(np.uint16)
    ptufile.imwrite(path, data, 1 / SYNC_HZ, RES_S, pixel_time=PIXEL_S, record_type=ptufile.PtuRecordType.GenericT3,
                    tags={"HW_InpChannels": 1})
    return data


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    path = tmp_path_factory.mktemp("ptu") / "image.ptu"
    data = write_image(path, seed=11)
    det = PicoQuantTCSPC(f"ptu:{path}").open()
    yield det, data
    det.close()


def test_every_photon_back_at_its_bin_pixel_by_pixel(replay):
    """Windows walk the pixels in recorded order (rows, then columns in a row), and each pixel's histogram at
    the file's own resolution is exactly what was written; nothing falls after the sync period."""
    det, data = replay
    det.rewind()
    det.configure(bin_width_s=RES_S, channel=1)
    det.arm()
    for y in range(Y):
        for x in range(X):
            h = det.histogram(PIXEL_S)
            assert h.counts.size == round(1 / SYNC_HZ / RES_S)
            np.testing.assert_array_equal(h.counts[:H], data[y, x])
            assert h.counts[H:].sum() == 0 and h.counts_outside == 0
            assert h.dwell_s == pytest.approx(PIXEL_S) and h.sync_rate_hz == pytest.approx(SYNC_HZ)
            assert h.count_rate_hz == pytest.approx(data[y, x].sum() / PIXEL_S)
    with pytest.raises(DeviceStateError, match="exhausted"):
        det.histogram(PIXEL_S)


@pytest.mark.parametrize("factor", [2, 8])
def test_coarser_bins_sum_the_recorded_bins(replay, factor):
    """A bin width of ``factor`` recorded bins holds exactly the sum of those bins, for every pixel."""
    det, data = replay
    det.rewind()
    det.configure(bin_width_s=RES_S * factor)
    det.arm()
    for y in range(Y):
        for x in range(X):
            h = det.histogram(PIXEL_S)
            expected = data[y, x].reshape(H // factor, factor).sum(axis=1)
            np.testing.assert_array_equal(h.counts[: H // factor], expected)
            assert h.counts.sum() == data[y, x].sum()


def test_replay_settings_refused_in_one_line(replay):
    """Bin widths that are not whole multiples (2**k) of the file's resolution, a divider other than the
    recorded one and a dwell that is not the pixel time are refused, naming the value and what is allowed."""
    det, _ = replay
    with pytest.raises(InvalidParameterError, match=r"bin_width_s must be one of 1e-10, 2e-10"):
        det.configure(bin_width_s=1.5 * RES_S)
    with pytest.raises(InvalidParameterError, match="sync_divider must be one of 1"):
        det.configure(sync_divider=2)
    with pytest.raises(InvalidParameterError, match="channel must be 1 ... 1"):
        det.configure(channel=2)
    det.rewind()
    det.arm()
    with pytest.raises(InvalidParameterError, match="pixel time 0.001 s") as err:
        det.histogram(2 * PIXEL_S)
    assert "\n" not in str(err.value)
    rates = det.count_rates()
    assert rates.sync_rate_hz == pytest.approx(SYNC_HZ) and rates.channel_rates_hz[0] > 0


def test_killed_worker_is_a_disconnect_and_reconnect_resumes_the_folder(tmp_path):
    """A folder of two recordings plays in name order; killing the worker (as a crash of the vendor library
    would) makes the next histogram a disconnect, reconnect() starts a new worker and the windows go on from
    the pixel after the last one returned, into the second file. Closing twice is harmless."""
    first = write_image(tmp_path / "a.ptu", seed=1)
    second = write_image(tmp_path / "b.ptu", seed=2)
    det = PicoQuantTCSPC(f"ptu:{tmp_path}").open()
    try:
        det.arm()
        np.testing.assert_array_equal(det.histogram(PIXEL_S).counts[:H], first[0, 0])
        pid = det.worker_pid
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(DeviceDisconnectedError, match="died"):
            det.histogram(PIXEL_S)
        assert det.state == "disconnected"
        det.reconnect()
        assert det.worker_pid not in (None, pid) and det.state == "armed"
        got = [det.histogram(PIXEL_S).counts[:H] for _ in range(2 * Y * X - 1)]
        expected = [*first.reshape(-1, H)[1:], *second.reshape(-1, H)]
        np.testing.assert_array_equal(np.array(got), np.array(expected))
    finally:
        det.close()
        det.close()
    assert det.worker_pid is None and det.state == "closed"
