"""The two-mirror galvo model: forward map, closed-form inverse, and the calibration fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nlos_lab.errors import GeometryError, InvalidParameterError, LimitError
from nlos_lab.galvo_optics import (
    VOLTS_PER_CODE,
    GalvoOptics,
    default_optics,
    fit_calibration,
    look_at_rotvec,
)

CODE_STEP = st.integers(min_value=-20000, max_value=20000)


def perturbed_pose(dx, dy, dz, rx, ry, rz, e):
    base = default_optics()
    return GalvoOptics(position_m=base.position_m + (dx, dy, dz),
                       orientation_rotvec=base.orientation_rotvec + (rx, ry, rz),
                       mirror_separation_m=e, volts_per_degree=base.volts_per_degree)


POSES = st.builds(
    perturbed_pose,
    st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.1, 0.2),
    st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.008, 0.012),
)


def test_pincushion_matches_the_closed_form_for_a_scanner_facing_the_wall():
    """Scanner at distance d facing the wall: y = d tan(phi_y), x = (sqrt(d^2 + y^2) + e) tan(phi_x),
    with optical angles phi = 2 * (code * 10/32768 V) / VPD degrees."""
    d, e, vpd = 0.6, 0.011, 0.4
    optics = GalvoOptics(position_m=(0.0, 0.0, d), mirror_separation_m=e, volts_per_degree=vpd)
    codes = np.array([[0, 0], [8000, 0], [0, -12000], [15000, 9000], [-20000, 20000]])
    phi = np.deg2rad(2 * codes * VOLTS_PER_CODE / vpd)
    y = d * np.tan(phi[:, 1])
    x = (np.sqrt(d ** 2 + y ** 2) + e) * np.tan(phi[:, 0])
    hit = optics.wall_point(codes)
    np.testing.assert_allclose(hit[:, 0], x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(hit[:, 1], y, rtol=0, atol=1e-12)
    assert np.all(hit[:, 2] == 0)


def test_mechanical_angle_doubles_in_the_beam():
    """One mirror turned by theta turns the beam by 2 theta: with e = 0 the angle between the beams for
    codes 0 and c is exactly 2 * c * 10/32768 / VPD degrees."""
    optics = GalvoOptics(position_m=(0.0, 0.0, 0.5), mirror_separation_m=0.0, volts_per_degree=0.5)
    for axis in (0, 1):
        code = np.zeros(2)
        code[axis] = 6000
        _, d0 = optics.beam(np.zeros(2))
        _, d1 = optics.beam(code)
        angle = math.degrees(math.acos(float(np.clip(d0 @ d1, -1, 1))))
        assert angle == pytest.approx(2 * 6000 * VOLTS_PER_CODE / 0.5, rel=1e-12)


def test_default_scanner_sits_at_the_laser_origin_and_aims_at_the_wall_centre():
    from nlos_lab.geometry import DEFAULT_LASER_ORIGIN_M

    optics = default_optics()
    np.testing.assert_allclose(optics.position_m, DEFAULT_LASER_ORIGIN_M)
    np.testing.assert_allclose(optics.wall_point((0, 0)), [0, 0, 0], atol=1e-12)
    right, up = optics.wall_point((5000, 0)), optics.wall_point((0, 5000))
    assert right[0] > 0.05 and abs(right[1]) < 1e-12  # +x codes move the spot to +x
    assert up[1] > 0.05  # +y codes move the spot up


def test_look_at_aims_the_zero_beam():
    pos, target = np.array([0.1, -0.2, 0.7]), np.array([-0.05, 0.1, 0.0])
    optics = GalvoOptics(position_m=pos, orientation_rotvec=look_at_rotvec(pos, target))
    np.testing.assert_allclose(optics.wall_point((0, 0)), target, atol=1e-12)


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(POSES, CODE_STEP, CODE_STEP)
def test_round_trip_codes_to_wall_to_codes_is_exact(optics, cx, cy):
    """The inverse is exact, so the codes that lit a wall point are the nearest codes for it."""
    point = optics.wall_point((cx, cy))
    assert optics.codes_for(point) == (cx, cy)
    np.testing.assert_allclose(optics.float_codes_for(point), [cx, cy], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(POSES, st.floats(-0.2, 0.2), st.floats(-0.25, 0.25))
def test_inverse_lands_within_a_tenth_of_a_millimetre(optics, x, y):
    """codes_for(w) lights a spot within 0.1 mm of w; no neighbouring code does better."""
    target = np.array([x, y, 0.0])
    cx, cy = optics.codes_for(target)
    err = np.linalg.norm(optics.wall_point((cx, cy)) - target)
    assert err < 1e-4
    for dx, dy in [(1, 0), (-1, 0), (0, 1), (0, -1)]:
        assert np.linalg.norm(optics.wall_point((cx + dx, cy + dy)) - target) >= err - 1e-12


def test_inverse_refuses_points_it_cannot_reach():
    optics = default_optics()
    with pytest.raises(LimitError, match="DAC range"):
        optics.codes_for((3.0, 0.0, 0.0))  # ~79 degrees off axis: beyond +-20 mechanical degrees
    with pytest.raises(InvalidParameterError, match="wall plane"):
        optics.codes_for((0.0, 0.0, 0.2))
    with pytest.raises(GeometryError):
        GalvoOptics(position_m=(0.0, 0.0, -0.5))  # behind the wall
    with pytest.raises(GeometryError, match="does not reach"):
        GalvoOptics(position_m=(0.0, 0.0, 0.5), orientation_rotvec=(math.pi, 0, 0)).wall_point((0, 0))


def _grid(n=9, span=14000):
    axis = np.linspace(-span, span, n).round().astype(int)
    return np.array([(x, y) for x in axis for y in axis])


def test_calibration_fit_recovers_the_scanner_from_noisy_spots():
    """Spots measured with 50 um noise on a 9 x 9 grid: the fit recovers pose and mirror separation to
    within 5 standard errors (from the fit's own covariance), its residual RMS is the noise
    (sqrt(2) * sigma for 2-D scatter), and the calibrated inverse then lands within 0.1 mm of the
    target on the true scanner while the nominal model misses by millimetres."""
    rng = np.random.default_rng(7)
    sigma = 50e-6
    truth = perturbed_pose(0.004, -0.006, 0.012, 0.01, -0.015, 0.02, 0.0115)
    codes = _grid()
    measured = truth.wall_point(codes)
    measured[:, :2] += rng.normal(0, sigma, size=(len(codes), 2))
    fit = fit_calibration(codes, measured, initial=default_optics())

    true_values = np.concatenate([truth.position_m, truth.orientation_rotvec, [truth.mirror_separation_m]])
    assert fit.parameter_names[-1] == "mirror_separation_m"
    assert np.all(fit.parameter_std > 0)
    assert np.all(np.abs(fit.parameter_values - true_values) < 5 * fit.parameter_std)
    assert 0.8 < fit.rms_m / (math.sqrt(2) * sigma) < 1.2

    targets = [np.array([x, y, 0.0]) for x in (-0.1, 0.0, 0.08) for y in (-0.15, 0.05, 0.17)]
    for target in targets:
        calibrated = truth.wall_point(fit.optics.codes_for(target))
        nominal = truth.wall_point(default_optics().codes_for(target))
        assert np.linalg.norm(calibrated - target) < 1e-4
        assert np.linalg.norm(nominal - target) > 1e-3


def test_calibration_can_fit_volts_per_degree_too():
    """With exact spots the model is identifiable with VPD free as well: the fit recovers it."""
    truth = GalvoOptics(position_m=(0.05, 0.01, 0.6), orientation_rotvec=(0.01, 0.08, 0.0),
                        mirror_separation_m=0.009, volts_per_degree=0.52)
    codes = _grid(11, 18000)
    start = GalvoOptics(position_m=(0.05, 0.0, 0.58), orientation_rotvec=(0.0, 0.08, 0.0),
                        mirror_separation_m=0.010, volts_per_degree=0.5)
    fit = fit_calibration(codes, truth.wall_point(codes), initial=start,
                          free=("position", "orientation", "mirror_separation", "volts_per_degree"))
    assert fit.optics.volts_per_degree == pytest.approx(0.52, rel=1e-6)
    assert fit.max_m < 1e-9


@pytest.mark.parametrize(("codes", "points", "message"), [
    (np.zeros((3, 2)), np.zeros((3, 3)), "at least"),
    (np.zeros((10, 3)), np.zeros((10, 3)), r"\(n, 2\)"),
    (np.zeros((10, 2)), np.zeros((9, 3)), "to match codes"),
    (np.zeros((10, 2)), np.full((10, 3), np.nan), "finite"),
    (np.zeros((10, 2)), np.full((10, 3), 0.01), "wall plane"),
    (np.full((10, 2), 40000), np.zeros((10, 3)), "codes must lie"),
])
def test_calibration_input_is_checked(codes, points, message):
    with pytest.raises(InvalidParameterError, match=message):
        fit_calibration(codes, points, initial=default_optics())


def test_calibration_rejects_unknown_free_parameters():
    with pytest.raises(InvalidParameterError, match="free must be"):
        fit_calibration(_grid(), np.zeros((81, 3)), initial=default_optics(), free=("focus",))
