"""The simulated rig: the camera shows the hidden scene lit from the spot the galvo points at.

Physics checked: for a single small hidden sample s, light from laser spot L reaches camera pixel j at
t_j = (|B - L| + |L - s| + |s - w_j| + |w_j - C|) / c (ARCHITECTURE.md), so each pixel's arrival-time
centroid, read on the camera's calibrated (non-linear) time axis, must follow that hyperbola, and moving
the spot shifts the whole curve by the change of |B - L| + |L - s|. The calibration spot is a direct
reflection B -> P -> C at a wall point P in the camera's view: a pointing shift moves P, so the spot
moves across pixels by offset / pixel pitch and in time by the change of |B - P| + |P - C|.
"""

import numpy as np
import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.sc1 import SC1Camera
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.serial_servers import PtyServer

from nlos_lab.geometry import C_M_PER_S, default_setup
from nlos_lab.noise import NoiseModel
from nlos_lab.scenes import Scene

HIDDEN = np.array([0.01, 0.0, 0.25])
QUIET = NoiseModel(jitter_rms_s=0.0, power_rms=0.0, dark_counts_per_bin=0.0, shot_noise=False,
                   calibration_counts=0.0)


def _point_scene():
    return Scene("sample", HIDDEN[None], np.array([[0.0, 0.0, -1.0]]), np.array([1e-4]), np.array([1.0]))


def _small_setup(n_pixels=24, n_bins=256):
    return default_setup(n_positions=1, n_pixels=n_pixels, n_bins=n_bins, time_bin_s=1e-9 / n_bins)


def _predicted_arrival_s(setup, spot):
    spot = np.asarray(spot)
    w = setup.wall_pixels
    d = (np.linalg.norm(setup.laser_origin - spot) + np.linalg.norm(spot - HIDDEN)
         + np.linalg.norm(w - HIDDEN, axis=1) + np.linalg.norm(w - setup.camera_origin, axis=1))
    return d / C_M_PER_S


def _arrival_centroids_s(image, times_s):
    img = image.astype(np.float64)
    return (img * times_s[None, :]).sum(axis=1) / img.sum(axis=1)


class _Spot:
    def __init__(self, point):
        self.point = None if point is None else np.asarray(point, dtype=np.float64)

    def __call__(self):
        return self.point


@pytest.fixture
def quiet_rig():
    spot = _Spot((0.0, 0.1, 0.0))
    rig = Rig(_point_scene(), _small_setup(), spot_source=spot, noise=QUIET)
    cam = SC1Camera(backend=rig.usb_backend()).open()
    cam.configure(shutter_open=True, trigger_mode="external", mcp_gain=40, exposure_s=0.5)
    yield rig, cam, spot
    cam.close()


def test_each_pixel_sees_the_return_when_the_geometry_says(quiet_rig):
    rig, cam, spot = quiet_rig
    times = rig.sweep_start_s(cam.settings.trigger_delay_s) + cam.time_axis_s()
    for point in [(0.0, 0.1, 0.0), (0.05, -0.12, 0.0), (-0.08, 0.16, 0.0)]:
        spot.point = np.array(point)
        image = cam.acquire(1)[0].image
        measured = _arrival_centroids_s(image, times)
        predicted = _predicted_arrival_s(rig.setup, point)
        assert np.max(np.abs(measured - predicted)) < 0.5e-12
        assert np.argmin(measured) == np.argmin(predicted)  # the apex sits where the geometry puts it


def test_moving_the_spot_shifts_the_curve_by_the_change_of_r1_plus_r2(quiet_rig):
    rig, cam, spot = quiet_rig
    times = rig.sweep_start_s(0.0) + cam.time_axis_s()
    a, b = np.array([0.0, 0.05, 0.0]), np.array([0.0, 0.17, 0.0])
    spot.point = a
    ta = _arrival_centroids_s(cam.acquire(1)[0].image, times)
    spot.point = b
    tb = _arrival_centroids_s(cam.acquire(1)[0].image, times)
    origin = rig.setup.laser_origin
    delta = (np.linalg.norm(origin - b) + np.linalg.norm(b - HIDDEN)
             - np.linalg.norm(origin - a) - np.linalg.norm(a - HIDDEN)) / C_M_PER_S
    assert abs(delta) > 20e-12                      # the shift is large against the tolerance
    assert np.allclose(tb - ta, delta, atol=0.5e-12)


def test_trigger_delay_and_time_range_move_the_sweep_not_the_light(quiet_rig):
    """In absolute time the return stays put when the sweep opens later or spans a longer range; in rows
    it moves earlier by the delay."""
    _, _, spot = quiet_rig
    fitted = Rig(_point_scene(), _small_setup(), noise=QUIET).time_origin_s
    rig = Rig(_point_scene(), _small_setup(), spot_source=spot, noise=QUIET, time_origin_s=fitted - 0.25e-9)
    cam = SC1Camera(backend=rig.usb_backend()).open()
    cam.configure(shutter_open=True, trigger_mode="external", mcp_gain=40, exposure_s=0.5)
    predicted = _predicted_arrival_s(rig.setup, spot.point)
    rows = np.arange(cam.n_bins)
    base = cam.acquire(1)[0].image
    cam.configure(trigger_delay_s=0.2e-9)
    later = cam.acquire(1)[0].image
    row_width_s = 1e-9 / cam.n_bins
    moved_rows = _arrival_centroids_s(base, rows) - _arrival_centroids_s(later, rows)
    assert np.allclose(moved_rows, 0.2e-9 / row_width_s, rtol=0.05)
    times = rig.sweep_start_s(0.2e-9) + cam.time_axis_s()
    assert np.max(np.abs(_arrival_centroids_s(later, times) - predicted)) < 0.5e-12
    cam.configure(time_range_s=2e-9)
    wide = cam.acquire(1)[0].image
    times = rig.sweep_start_s(0.2e-9) + cam.time_axis_s()
    assert np.max(np.abs(_arrival_centroids_s(wide, times) - predicted)) < 1e-12
    cam.close()


def test_counts_scale_with_exposure_times_frames_summed(quiet_rig):
    rig, cam, spot = quiet_rig
    one = cam.acquire(1)[0].image.astype(np.float64).sum()
    cam.configure(exposure_s=0.25, frames_summed=4)
    four = cam.acquire(1)[0].image.astype(np.float64).sum()
    assert four / one == pytest.approx(2.0, rel=1e-3)


def test_closed_shutter_or_no_beam_gives_only_dark_counts():
    dark = NoiseModel(jitter_rms_s=0.0, power_rms=0.0, dark_counts_per_bin=7.0, shot_noise=False)
    spot = _Spot((0.0, 0.1, 0.0))
    rig = Rig(_point_scene(), _small_setup(), spot_source=spot, noise=dark)
    with SC1Camera(backend=rig.usb_backend()) as cam:
        cam.configure(trigger_mode="external", mcp_gain=40, exposure_s=0.5)
        assert np.all(cam.acquire(1)[0].image == 7)             # shutter closed (power-up)
        cam.configure(shutter_open=True)
        assert cam.acquire(1)[0].image.max() > 1000             # lit
        spot.point = None                                         # galvo disarmed: no beam on the wall
        assert np.all(cam.acquire(1)[0].image == 7)


def test_renders_are_cached_per_spot(quiet_rig):
    rig, cam, spot = quiet_rig
    first = cam.acquire(3)
    assert (rig.cache_misses, rig.cache_hits) == (1, 2)
    assert all(np.array_equal(f.image, first[0].image) for f in first)
    spot.point = np.array([0.02, -0.1, 0.0])
    cam.acquire(1)
    assert rig.cache_misses == 2


def _spot_centroid(image, spot, times_s):
    lo, hi = spot.pixel - 12, spot.pixel + 13
    region = image[lo:hi].astype(np.float64)
    t_profile = region.sum(axis=0)
    k = int(np.argmax(t_profile))
    window = region[:, max(0, k - 10):k + 11]
    total = window.sum()
    pixel = (window.sum(axis=1) * np.arange(lo, hi)).sum() / total
    time_s = (window.sum(axis=0) * times_s[max(0, k - 10):k + 11]).sum() / total
    return pixel, time_s


def test_pointing_shift_moves_the_calibration_spot_for_the_given_frames():
    noise = NoiseModel(jitter_rms_s=0.0, power_rms=0.0, dark_counts_per_bin=0.0, shot_noise=False)
    setup = _small_setup(n_pixels=64, n_bins=256)
    rig = Rig("patch", setup, spot_source=lambda: np.array([0.0, 0.1, 0.0]), noise=noise)
    spot = rig.calibration_spot
    pitch = float(np.linalg.norm(setup.wall_pixels[1] - setup.wall_pixels[0]))
    offset = np.array([-5 * pitch, 0.0, 0.0])
    with SC1Camera(backend=rig.usb_backend()) as cam:
        cam.configure(trigger_mode="external", mcp_gain=40, shutter_open=True)
        times = rig.sweep_start_s(0.0) + cam.time_axis_s()
        rig.shift_pointing(offset, n_frames=2, after_frames=1)
        frames = cam.acquire(4)
    measured = [_spot_centroid(f.image, spot, times) for f in frames]
    point = np.asarray(spot.wall_point)
    b, c = setup.laser_origin, setup.camera_origin
    dt = (np.linalg.norm(b - (point + offset)) + np.linalg.norm(point + offset - c)
          - np.linalg.norm(b - point) - np.linalg.norm(point - c)) / C_M_PER_S
    (p0, t0), (p1, t1), (p2, t2), (p3, t3) = measured
    assert p0 == pytest.approx(spot.pixel, abs=0.05) and p3 == pytest.approx(spot.pixel, abs=0.05)
    assert p1 == pytest.approx(spot.pixel - 5, abs=0.05) and p2 == pytest.approx(spot.pixel - 5, abs=0.05)
    assert t3 == pytest.approx(t0, abs=0.1e-12)
    assert t1 - t0 == pytest.approx(dt, abs=0.3e-12) and t2 - t0 == pytest.approx(dt, abs=0.3e-12)
    assert [r.calibration_point_m for r in rig.records][1] == pytest.approx(tuple(point + offset))


def test_the_galvo_sim_over_a_pty_steers_what_the_camera_sees():
    """End to end: GD2Galvo.point_at over a real pty moves the beam; the SC-1 driver's frame shows the
    hidden sample lit from that wall point."""
    sim = SimGD2()
    rig = Rig(_point_scene(), _small_setup(), noise=QUIET)
    rig.attach_galvo(sim)
    server = PtyServer(sim)
    galvo = GD2Galvo(server.pts_path, reply_timeout_s=0.5)
    try:
        with galvo, SC1Camera(backend=rig.usb_backend()) as cam:
            cam.configure(shutter_open=True, trigger_mode="external", mcp_gain=40, exposure_s=0.5)
            assert cam.acquire(1)[0].image.max() == 0                 # disarmed: no beam
            galvo.arm()
            times = rig.sweep_start_s(0.0) + cam.time_axis_s()
            for target in [(0.05, 0.1, 0.0), (-0.06, -0.15, 0.0)]:
                galvo.point_at(target)
                image = cam.acquire(1)[0].image
                assert np.linalg.norm(np.asarray(rig.records[-1].spot_m) - target) < 1e-4
                measured = _arrival_centroids_s(image, times)
                assert np.max(np.abs(measured - _predicted_arrival_s(rig.setup, target))) < 0.5e-12
    finally:
        server.stop()


def test_pointing_shift_arguments_are_checked():
    rig = Rig(_point_scene(), _small_setup(), noise=QUIET)
    with pytest.raises(ValueError, match="wall plane"):
        rig.shift_pointing((0.0, 0.0, 0.01))
    with pytest.raises(ValueError, match="n_frames"):
        rig.shift_pointing((0.01, 0.0, 0.0), n_frames=0)
