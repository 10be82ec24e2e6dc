"""Light transport: third-bounce returns of hidden points, checked against closed-form physics."""

import math

import numpy as np
import pytest
from scipy.special import erf

from nlos_lab.forward import DEFAULT_GAIN, SUBSAMPLES, render_expected, response_kernel
from nlos_lab.geometry import C_M_PER_S, TimeWindow, default_setup, fit_time_window
from nlos_lab.scenes import Scene, point


def _geometric_factor(setup, p, n):
    """gain·a·cosθ_L·cosθ_in·cosθ_out·cosθ_w / (π³ r2² r3²) for every (laser, pixel): the Lambertian
    third-bounce energy of a small sample of area a = 1e-6 m² (the `point` scene)."""
    L, W = setup.laser_spots, setup.wall_pixels
    d2 = p - L
    r2 = np.linalg.norm(d2, axis=1)
    d3 = p - W
    r3 = np.linalg.norm(d3, axis=1)
    cos_l = d2[:, 2] / r2
    cos_in = -(d2 @ n) / r2
    cos_out = -(d3 @ n) / r3
    cos_w = d3[:, 2] / r3
    return (DEFAULT_GAIN * 1e-6 / math.pi**3 * (cos_l * cos_in / r2**2)[:, None]
            * (cos_out * cos_w / r3**2)[None, :]), r2, r3


@pytest.fixture(scope="module")
def point_setup():
    p = np.array([0.02, -0.01, 0.25])
    setup, fits = fit_time_window(default_setup(), p[None])
    assert fits
    return setup, p


def test_single_point_peaks_at_the_analytic_bin(point_setup):
    """For every (laser spot, pixel) the brightest bin is floor((D/c − t0)/Δt), D = r1+r2+r3+r4."""
    setup, p = point_setup
    img = render_expected(setup, point(tuple(p)))
    expected_bin = setup.window.bin_of_path(setup.path_lengths(p))
    assert np.array_equal(img.argmax(axis=2), expected_bin)


def test_integrated_counts_follow_the_inverse_square_falloff(point_setup):
    """Summed over time, each return equals the Lambertian factor ∝ cosines / (r2·r3)², at two depths."""
    setup, p = point_setup
    for depth in (0.25, 0.30):
        q = np.array([p[0], p[1], depth])
        s, _ = fit_time_window(setup, q[None])
        img = render_expected(s, point(tuple(q)))
        g, r2, r3 = _geometric_factor(s, q, np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(img.sum(axis=2), g, rtol=1e-5)
        # remove the cosines: what is left scales exactly as 1 / (r2 r3)^2
        cosines = g * (r2[:, None] * r3[None, :]) ** 2
        scaled = img.sum(axis=2) * (r2[:, None] * r3[None, :]) ** 2 / cosines
        np.testing.assert_allclose(scaled, scaled.mean(), rtol=1e-5)


@pytest.mark.parametrize("frac", [0.0, 0.13, 0.5, 0.77])
def test_time_response_is_integrated_over_each_bin(frac):
    """A return at a fractional position gets Φ(t_{k+1}) − Φ(t_k) of its energy in bin k (not the
    Gaussian's value at the bin centre), and the bins add up to the whole energy."""
    setup = default_setup(n_positions=1, n_pixels=1)
    p = np.array([0.0, 0.0, 0.25])
    d = setup.path_lengths(p)[0, 0]
    t0 = d / C_M_PER_S - (200 + frac) * setup.time_bin_s
    setup = setup.with_window(TimeWindow(t0, setup.time_bin_s, setup.n_bins))
    img = render_expected(setup, point(tuple(p)))[0, 0].astype(np.float64)
    total = _geometric_factor(setup, p, np.array([0.0, 0.0, -1.0]))[0][0, 0]
    edges = (np.arange(setup.n_bins + 1) - (200 + frac)) * setup.time_bin_s
    analytic = total * 0.5 * np.diff(erf(edges / (setup.sigma_s * math.sqrt(2))))
    np.testing.assert_allclose(img, analytic, atol=2e-3 * analytic.max())
    assert img.sum() == pytest.approx(total, rel=1e-5)


def test_response_kernel_conserves_energy_at_every_sub_bin_phase():
    kernel, reach = response_kernel(2e-12, 15e-12 / 2.3548)
    for phase in range(SUBSAMPLES):
        assert kernel[phase::SUBSAMPLES].sum() == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("shift_bins", [-60, 512 + 60])
def test_returns_outside_the_window_are_dropped_not_wrapped(shift_bins):
    """A point whose returns arrive 60 bins before the window or after its end leaves every bin empty."""
    setup = default_setup(n_positions=4, n_pixels=16)
    p = np.array([0.0, 0.0, 0.25])
    lo, hi = setup.path_range(p[None])
    if shift_bins < 0:
        t0 = hi / C_M_PER_S - shift_bins * setup.time_bin_s
    else:
        t0 = lo / C_M_PER_S - shift_bins * setup.time_bin_s
    setup = setup.with_window(TimeWindow(t0, setup.time_bin_s, setup.n_bins))
    img = render_expected(setup, point(tuple(p)))
    assert not np.any(img)


def test_return_straddling_the_window_end_is_cut_not_wrapped():
    """A return centred on the window end keeps its early half; nothing appears at the window's start."""
    setup = default_setup(n_positions=1, n_pixels=1)
    p = np.array([0.0, 0.0, 0.25])
    d = setup.path_lengths(p)[0, 0]
    t0 = d / C_M_PER_S - setup.n_bins * setup.time_bin_s          # centred on the window end
    setup = setup.with_window(TimeWindow(t0, setup.time_bin_s, setup.n_bins))
    img = render_expected(setup, point(tuple(p)))[0, 0]
    total = _geometric_factor(setup, p, np.array([0.0, 0.0, -1.0]))[0][0, 0]
    assert img[:100].sum() == 0
    assert img.sum() == pytest.approx(total / 2, rel=2e-3)


def test_jitter_offset_shifts_the_whole_transient():
    """An acquisition with timing offset δ equals one recorded with the window opened δ earlier."""
    setup, fits = fit_time_window(default_setup(n_positions=3, n_pixels=40), np.array([[0.0, 0.0, 0.25]]))
    scene = point((0.0, 0.0, 0.25))
    delta = 3.3e-12
    shifted = render_expected(setup, scene, time_offsets_s=np.full(3, delta))
    moved = setup.with_window(TimeWindow(setup.time_start_s - delta, setup.time_bin_s, setup.n_bins))
    np.testing.assert_allclose(shifted, render_expected(moved, scene), rtol=1e-4, atol=1e-9)


def test_back_facing_surfaces_return_nothing():
    setup, _ = fit_time_window(default_setup(n_positions=4, n_pixels=16), np.array([[0.0, 0.0, 0.25]]))
    away = Scene("away", np.array([[0.0, 0.0, 0.25]]), np.array([[0.0, 0.0, 1.0]]), np.array([1e-6]),
                 np.array([1.0]))
    assert not np.any(render_expected(setup, away))


@pytest.mark.slow
def test_occlusion_is_computed_only_for_scenes_that_declare_it():
    """A sphere between the wall and a point shadows it when, and only when, the scene asks for occlusion."""
    setup, _ = fit_time_window(default_setup(n_positions=6, n_pixels=24), np.array([[0.0, 0.0, 0.30]]))
    blocker = np.array([[0.0, 0.0, 0.15, 0.0, 0.0, 0.15, 0.06]])      # sphere, r = 6 cm, at 15 cm
    base = dict(points=np.array([[0.0, 0.0, 0.30]]), normals=np.array([[0.0, 0.0, -1.0]]),
                areas=np.array([1e-6]), albedo=np.array([1.0]), capsules=blocker, part=np.array([-1]))
    shadowed = render_expected(setup, Scene("s", needs_occlusion=True, **base))
    free = render_expected(setup, Scene("f", needs_occlusion=False, **base))
    assert free.sum() > 0
    assert shadowed.sum() < 0.2 * free.sum()


def test_bad_arguments_are_rejected():
    setup = default_setup(n_positions=2, n_pixels=4)
    with pytest.raises(ValueError, match="time_offsets_s must be 2 finite values"):
        render_expected(setup, point(), time_offsets_s=[0.0, np.nan])
    with pytest.raises(ValueError, match="laser_spots"):
        render_expected(setup, point(), laser_spots=np.zeros((2, 2)))
