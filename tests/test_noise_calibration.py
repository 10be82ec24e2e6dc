"""Recording stage and calibration spot: noise statistics, saturation, jitter and power tracking."""

import numpy as np
import pytest

from nlos_lab.acquisition.calibration import measure_spot
from nlos_lab.geometry import default_setup
from nlos_lab.noise import SATURATION_COUNTS, NoiseModel, calibration_spot_image
from nlos_lab.simulate import default_calibration_spot


@pytest.fixture(scope="module")
def setup():
    return default_setup(n_positions=4, n_pixels=672)


@pytest.mark.parametrize("jitter_ps", [-7.3, -1.0, 0.0, 0.5, 2.25, 11.0])
def test_calibration_spot_moves_by_exactly_the_injected_jitter(setup, jitter_ps):
    """Noise free, the spot's measured arrival moves by the injected jitter to within 0.01 ps."""
    spot = default_calibration_spot(setup, 40_000)
    img = calibration_spot_image(setup, spot, jitter_s=jitter_ps * 1e-12)
    m = measure_spot(img, setup, spot, dark_counts_per_bin=0.0)
    assert m.found
    assert m.jitter_s(spot) * 1e12 == pytest.approx(jitter_ps, abs=0.01)
    assert m.power(spot) == pytest.approx(1.0, abs=1e-6)
    assert m.pixel == pytest.approx(spot.pixel, abs=1e-6)


def test_recorded_spot_tracks_jitter_and_power_within_shot_noise(setup):
    """With shot noise and dark counts the spot still gives jitter within 0.3 ps and power within 2 %."""
    spot = default_calibration_spot(setup, 40_000)
    noise = NoiseModel()
    rng = np.random.default_rng(3)
    for jitter, power in ((1.7e-12, 0.95), (-3.1e-12, 1.04)):
        frame = noise.record(np.zeros((setup.n_pixels, setup.n_bins)), rng, power=power,
                             spot_image=calibration_spot_image(setup, spot, jitter_s=jitter))
        m = measure_spot(frame, setup, spot, dark_counts_per_bin=noise.dark_counts_per_bin)
        assert abs(m.jitter_s(spot) - jitter) < 0.3e-12
        assert m.power(spot) == pytest.approx(power, rel=0.02)


def test_pointing_shift_moves_the_spot_pixel(setup):
    spot = default_calibration_spot(setup, 40_000)
    img = calibration_spot_image(setup, spot, pixel_shift=3.0)
    assert measure_spot(img, setup, spot, dark_counts_per_bin=0.0).pixel == pytest.approx(spot.pixel + 3, abs=0.05)


def test_no_spot_is_reported_as_not_found(setup):
    spot = default_calibration_spot(setup, 40_000)
    frame = NoiseModel().record(np.zeros((setup.n_pixels, setup.n_bins)), np.random.default_rng(0))
    assert not measure_spot(frame, setup, spot, dark_counts_per_bin=0.5).found


def test_shot_noise_is_poisson_and_dark_counts_add():
    """Mean and variance of recorded counts both equal expected + dark (Poisson), within 2 %."""
    noise = NoiseModel(dark_counts_per_bin=2.0)
    expected = np.full((200, 500), 30.0)
    frame = noise.record(expected, np.random.default_rng(1)).astype(float)
    assert frame.mean() == pytest.approx(32.0, rel=0.02)
    assert frame.var() == pytest.approx(32.0, rel=0.02)


def test_counts_saturate_at_16_bits():
    frame = NoiseModel().record(np.full((2, 3), 1e6), np.random.default_rng(0))
    assert frame.dtype == np.uint16 and np.all(frame == SATURATION_COUNTS)


def test_same_seed_same_record_different_seed_different():
    noise = NoiseModel()
    expected = np.random.default_rng(9).random((10, 50)) * 100
    a = noise.record(expected, np.random.default_rng(5))
    b = noise.record(expected, np.random.default_rng(5))
    c = noise.record(expected, np.random.default_rng(6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_bad_noise_parameters_are_rejected():
    with pytest.raises(ValueError, match="jitter_rms_s must be finite and >= 0"):
        NoiseModel(jitter_rms_s=-1e-12)
    with pytest.raises(ValueError, match="power_rms must be < 0.5"):
        NoiseModel(power_rms=0.7)
