"""Bench geometry: the paper's layout, path lengths and the time-bin mapping."""

import numpy as np
import pytest

from nlos_lab.errors import GeometryError, InvalidParameterError
from nlos_lab.geometry import (
    C_M_PER_S,
    Setup,
    TimeWindow,
    camera_line,
    default_setup,
    fit_time_window,
    laser_spot_pattern,
)


def test_default_bench_follows_the_paper():
    s = default_setup()
    assert (s.n_positions, s.n_pixels, s.n_bins) == (60, 672, 512)
    assert s.time_bin_s == pytest.approx(2e-12)
    assert s.fwhm_s == pytest.approx(15e-12)
    # laser and camera about 0.6 m from the wall, on the hidden side (z > 0)
    for origin in (s.laser_origin, s.camera_origin):
        assert 0.5 < np.linalg.norm(origin) < 0.7 and origin[2] > 0
    # everything on the 25 cm x 40 cm wall plane z = 0
    for pts in (s.wall_pixels, s.laser_spots):
        assert np.all(pts[:, 2] == 0)
        assert np.all(np.abs(pts[:, 0]) <= 0.125) and np.all(np.abs(pts[:, 1]) <= 0.20)


def test_laser_spots_avoid_the_camera_line_and_form_vertical_lines():
    """No spot lies on the camera line (y = 0): single-bounce light never enters the camera."""
    spots = laser_spot_pattern(60, n_lines=4)
    assert len(spots) == 60
    assert np.all(np.abs(spots[:, 1]) >= 0.03 - 1e-12)
    assert len(np.unique(spots[:, 0])) == 4
    assert np.sum(spots[:, 1] > 0) == 32 and np.sum(spots[:, 1] < 0) == 28


@pytest.mark.parametrize("n", [1, 2, 3, 7, 59, 61])
def test_laser_spot_pattern_gives_the_requested_count(n):
    spots = laser_spot_pattern(n)
    assert spots.shape == (n, 3)
    assert len(np.unique(spots, axis=0)) == n


def test_path_lengths_are_the_four_segments():
    s = default_setup(n_positions=3, n_pixels=5)
    p = np.array([0.01, -0.02, 0.3])
    d = s.path_lengths(p)
    i, j = 2, 4
    expected = (np.linalg.norm(s.laser_origin - s.laser_spots[i]) + np.linalg.norm(s.laser_spots[i] - p)
                + np.linalg.norm(p - s.wall_pixels[j]) + np.linalg.norm(s.wall_pixels[j] - s.camera_origin))
    assert d[i, j] == pytest.approx(expected, rel=1e-15)


def test_bin_mapping_is_floor_of_time_over_bin():
    w = TimeWindow(time_start_s=1e-9, time_bin_s=2e-12, n_bins=512)
    d_left_edge_of_bin_7 = (1e-9 + 7 * 2e-12) * C_M_PER_S
    assert w.bin_of_path(d_left_edge_of_bin_7 * (1 + 1e-12)) == 7
    assert w.bin_of_path(d_left_edge_of_bin_7 * (1 - 1e-12)) == 6
    assert w.bin_of_path(0.0) < 0                       # before the window
    assert w.bin_of_path(w.time_end_s * C_M_PER_S * 1.001) >= 512


def test_fit_time_window_holds_the_scene():
    s = default_setup()
    pts = np.array([[0.0, 0.0, 0.25], [0.01, 0.01, 0.24]])
    fitted, fits = fit_time_window(s, pts, margin_bins=40)
    lo, hi = fitted.path_range(pts)
    assert fits
    # the earliest return sits on the left edge of bin 40, the latest well before the end
    assert (lo / C_M_PER_S - fitted.time_start_s) / fitted.time_bin_s == pytest.approx(40, abs=1e-6)
    assert fitted.window.bin_of_path(hi) < 512


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_geometry_is_rejected(bad):
    s = default_setup(n_positions=2, n_pixels=3)
    pix = s.wall_pixels.copy()
    pix[1, 0] = bad
    with pytest.raises(GeometryError, match="wall_pixels must be finite; row 1"):
        Setup(s.laser_origin, s.camera_origin, pix, s.laser_spots, s.wall_normal, s.window)


def test_bad_time_window_and_sizes_are_rejected():
    with pytest.raises(GeometryError, match="time_bin_s must be a positive"):
        TimeWindow(0.0, -1e-12, 10)
    with pytest.raises(GeometryError, match="n_bins must be a positive integer"):
        TimeWindow(0.0, 1e-12, 0)
    with pytest.raises(InvalidParameterError, match="n_pixels"):
        camera_line(0)
    s = default_setup(n_positions=2, n_pixels=3)
    with pytest.raises(GeometryError, match="unit vector"):
        Setup(s.laser_origin, s.camera_origin, s.wall_pixels, s.laser_spots, np.array([0, 0, 2.0]), s.window)
