"""The time-resolved detector interface and the PicoQuant driver's checks that need no vendor library:
settings are refused (what, which value, what is allowed) before any hook runs; the warnings that make a
histogram untrustworthy raise the errors the module promises; a damaged PTU file is refused in one line
before the worker process (snAPI) is even started; addresses parse."""

from __future__ import annotations

import numpy as np
import ptufile
import pytest
from nlos_lab.drivers.picoquant import PicoQuantTCSPC, check_ptu, parse_address
from nlos_lab.drivers.tcspc import tcspc_limits_for_address

from nlos_lab.acquisition.devices import (
    Identity,
    TcspcHistogram,
    TcspcRates,
    TcspcSettings,
    TcspcWarning,
    TimeResolvedDetector,
)
from nlos_lab.acquisition.limits import HYDRAHARP_400_LIMITS, MULTIHARP_150_LIMITS, PTU_REPLAY_LIMITS
from nlos_lab.errors import (
    CountRateTooHighError,
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceStateError,
    FifoOverrunError,
    InvalidParameterError,
    SyncLostError,
)

N_CHANNELS = 2
BIN_S = MULTIHARP_150_LIMITS["bin_width_s"].choices[4]


class FakeUnit(TimeResolvedDetector):
    """Hooks that record what reached them and return a histogram with the warnings a test plants."""

    def __init__(self, limits=MULTIHARP_150_LIMITS):
        super().__init__(limits)
        self.calls: list[tuple] = []
        self.warnings: tuple = ()
        self.count_rate_hz = 1e5
        self.fail_with: Exception | None = None

    def _do_open(self):
        return Identity("fake", "0001", "1")

    def _do_close(self):
        self.calls.append(("close",))

    def _do_channel_count(self):
        return N_CHANNELS

    def _do_read_settings(self):
        return TcspcSettings(bin_width_s=BIN_S, input_level_v=(-0.05,) * N_CHANNELS,
                             input_offset_s=(0.0,) * N_CHANNELS)

    def _do_configure(self, changes):
        self.calls.append(("configure", changes))

    def _do_arm(self, settings):
        self.calls.append(("arm",))

    def _do_histogram(self, dwell_s, settings):
        if self.fail_with is not None:
            raise self.fail_with
        self.calls.append(("histogram", dwell_s))
        counts = np.zeros(16, np.int64)
        counts[3] = 7
        return TcspcHistogram(counts, settings.bin_width_s, dwell_s, 40e6, self.count_rate_hz, settings.channel,
                              self.warnings)

    def _do_count_rates(self):
        return TcspcRates(40e6, (1e5,) * N_CHANNELS)

    def _do_reconnect(self, timeout_s):
        self.calls.append(("reconnect",))
        self.fail_with = None
        return Identity("fake", "0001", "1")


@pytest.fixture
def unit():
    u = FakeUnit().open()
    yield u
    u.close()


@pytest.mark.parametrize("name, value, allowed", [
    ("bin_width_s", 3e-12, "5e-12, 1e-11"),
    ("sync_divider", 3, "1, 2, 4, 8, 16"),
    ("channel", 0, f"1 ... {N_CHANNELS}"),
    ("channel", N_CHANNELS + 1, f"1 ... {N_CHANNELS}"),
    ("sync_level_v", 1.5, "-1.2 ... 1.2 V"),
    ("input_level_v", (-0.1,), f"{N_CHANNELS} (one per input channel)"),
    ("input_offset_s", (0.0, 1e-6), "-9.9999e-08 ... 9.9999e-08 s"),
    ("discriminator", "cfd", "edge"),
    ("shutter_open", True, "bin_width_s"),
])
def test_bad_settings_are_refused_before_any_hook(unit, name, value, allowed):
    """Each value outside the MultiHarp's table is refused in one line naming the setting, the value and what
    the table allows; nothing reaches the unit."""
    with pytest.raises(InvalidParameterError) as err:
        unit.configure(**{name: value})
    text = str(err.value)
    assert "\n" not in text and name.split("[")[0] in text and allowed in text
    assert not [c for c in unit.calls if c[0] == "configure"]


def test_one_bad_value_sends_nothing(unit):
    """A valid change beside an invalid one is not sent either: the unit sees all or nothing."""
    with pytest.raises(InvalidParameterError):
        unit.configure(sync_divider=2, bin_width_s=1.0)
    assert unit.settings.sync_divider == 1 and not [c for c in unit.calls if c[0] == "configure"]


def test_per_channel_values_and_single_number(unit):
    """A single level sets every channel; a tuple sets each; only changed settings reach the unit."""
    unit.configure(input_level_v=-0.1)
    assert unit.settings.input_level_v == (-0.1,) * N_CHANNELS
    unit.configure(input_level_v=(-0.1, -0.2), sync_divider=4)
    assert unit.calls[-1] == ("configure", {"input_level_v": (-0.1, -0.2), "sync_divider": 4})


def test_limits_are_the_models(unit):
    """A HydraHarp table (CFD discriminators, levels 0 ... 1 V) refuses the MultiHarp's negative edge level."""
    hh = FakeUnit(HYDRAHARP_400_LIMITS).open()
    with pytest.raises(InvalidParameterError, match="0 ... 1 V"):
        hh.configure(sync_level_v=-0.05)
    hh.configure(discriminator="cfd", sync_level_v=0.05)
    unit.configure(sync_level_v=-0.05)


def test_histogram_needs_arm_and_configure_disarms(unit):
    with pytest.raises(DeviceStateError, match="arm"):
        unit.histogram(0.01)
    unit.arm()
    assert unit.histogram(0.01).counts[3] == 7
    unit.configure(bin_width_s=BIN_S * 2)
    with pytest.raises(DeviceStateError, match="arm"):
        unit.histogram(0.01)


@pytest.mark.parametrize("dwell", [0.0, 1e-4, 1e5, float("nan"), "1"])
def test_dwell_outside_the_table_is_refused(unit, dwell):
    unit.arm()
    with pytest.raises(InvalidParameterError, match="dwell_s"):
        unit.histogram(dwell)
    assert not [c for c in unit.calls if c[0] == "histogram"]


@pytest.mark.parametrize("warning, error", [
    (TcspcWarning.SYNC_LOST, SyncLostError),
    (TcspcWarning.SYNC_RATE_TOO_HIGH, SyncLostError),
    (TcspcWarning.COUNT_RATE_TOO_HIGH, CountRateTooHighError),
    (TcspcWarning.FIFO_OVERRUN, FifoOverrunError),
])
def test_untrustworthy_warnings_raise_with_the_histogram(unit, warning, error):
    unit.warnings = (warning,)
    unit.arm()
    with pytest.raises(error) as err:
        unit.histogram(0.01)
    assert warning in err.value.histogram.warnings and err.value.histogram.counts[3] == 7


def test_harmless_warnings_are_kept(unit):
    unit.warnings = (TcspcWarning.TIME_SPAN_TOO_SMALL,)
    unit.arm()
    assert unit.histogram(0.01).warnings == (TcspcWarning.TIME_SPAN_TOO_SMALL,)
    assert unit.status().last_warnings == (TcspcWarning.TIME_SPAN_TOO_SMALL,)


def test_count_rate_above_the_table_raises(unit):
    """A channel counting faster than the model's count_rate_hz limit raises even when the unit did not warn."""
    unit.count_rate_hz = MULTIHARP_150_LIMITS["count_rate_hz"].maximum * 1.01
    unit.arm()
    with pytest.raises(CountRateTooHighError) as err:
        unit.histogram(0.01)
    assert TcspcWarning.COUNT_RATE_TOO_HIGH in err.value.histogram.warnings


def test_disconnect_state_until_reconnect(unit):
    unit.arm()
    unit.fail_with = DeviceDisconnectedError("worker died")
    with pytest.raises(DeviceDisconnectedError):
        unit.histogram(0.01)
    assert unit.state == "disconnected"
    with pytest.raises(DeviceDisconnectedError, match="reconnect"):
        unit.count_rates()
    unit.reconnect()
    assert unit.state == "armed" and unit.histogram(0.01).counts[3] == 7


def test_close_twice(unit):
    unit.close()
    unit.close()
    assert unit.calls.count(("close",)) == 1 and unit.state == "closed"


# ------------------------------------------------------------------------------------------ the driver, no snAPI
def _image(path, rng):
    data = rng.poisson(0.5, (2, 3, 32)).astype(np.uint16)
    ptufile.imwrite(path, data, 1 / 40e6, 100e-12, pixel_time=1e-3, record_type=ptufile.PtuRecordType.GenericT3,
                    tags={"HW_InpChannels": 1})
    return path


@pytest.fixture
def bad_files(tmp_path):
    good = _image(tmp_path / "good.ptu", np.random.default_rng(1)).read_bytes()
    with ptufile.PtuFile(tmp_path / "good.ptu") as ptu:
        offset = ptu.record_offset
    (tmp_path / "truncated.ptu").write_bytes(good[: offset + (len(good) - offset) // 2])
    garbage = bytearray(good)
    garbage[offset + 40: offset + 240] = np.random.default_rng(2).integers(0, 256, 200, np.uint8).tobytes()
    (tmp_path / "garbage.ptu").write_bytes(bytes(garbage))
    (tmp_path / "notptu.ptu").write_bytes(b"hello world" * 20)
    return tmp_path


@pytest.mark.parametrize("name, why", [
    ("truncated.ptu", "truncated"), ("garbage.ptu", "damaged"), ("notptu.ptu", "not a readable PTU"),
    ("missing.ptu", "no such file"),
])
def test_bad_ptu_refused_in_one_line_before_the_worker(bad_files, name, why):
    """The file is checked with ptufile before a worker starts: a driver whose worker cannot start at all
    (no such interpreter) still gives the file's own refusal."""
    det = PicoQuantTCSPC(f"ptu:{bad_files / name}", python=str(bad_files / "no-python"))
    with pytest.raises(DeviceNotFoundError) as err:
        det.open()
    text = str(err.value)
    assert "\n" not in text and name in text and why in text
    assert not det.is_open and det.worker_pid is None


def test_check_ptu_reads_the_recording(tmp_path):
    rec = check_ptu(_image(tmp_path / "im.ptu", np.random.default_rng(3)))
    assert rec.is_image and rec.pixels_in_line == 3 and rec.resolution_s == pytest.approx(100e-12)
    assert rec.sync_period_s == pytest.approx(25e-9) and rec.pixel_time_s == pytest.approx(1e-3)


@pytest.mark.parametrize("address, parsed", [
    ("picoquant:1045483", ("unit", "1045483")), ("picoquant:", ("unit", "")), ("PicoQuant:", ("unit", "")),
    ("ptu:/data/run 1", ("file", "/data/run 1")),
])
def test_addresses(address, parsed):
    assert parse_address(address) == parsed


@pytest.mark.parametrize("address", ["ptu:", "picoquant:12/34", "remoteex://host", "1045483"])
def test_bad_addresses(address):
    with pytest.raises(InvalidParameterError, match="picoquant:SERIAL|serial"):
        parse_address(address)


def test_limits_for_address():
    assert tcspc_limits_for_address("ptu:/x.ptu") is PTU_REPLAY_LIMITS
    assert tcspc_limits_for_address("picoquant:") is MULTIHARP_150_LIMITS
