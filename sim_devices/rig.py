"""The simulated rig: a hidden scene behind the relay wall, a laser steered by the galvo, the SC-1.

When the simulated camera needs a frame, the rig asks its ``spot_source`` where the beam hits the wall
(the simulated galvo's ``beam_wall_point()``: a (3,) point in metres, or None when the laser is not
on the wall) and renders, through :func:`nlos_lab.forward.render_expected`, the third-bounce light of
the scene lit from that spot, plus the calibration spot, with the laser's timing jitter and power drift
and the camera's dark counts and shot noise from :mod:`nlos_lab.noise`.

Camera model (SI units):
- Time: row ``k`` of a frame is at ``sweep_start_s + axis_k``, where ``axis`` is the camera's calibrated
  non-linear row-centre axis for the current time range (:func:`nlos_lab.sim_devices.sc1.sweep_time_axis_s`) and
  ``sweep_start_s = time_origin_s + trigger_delay_s``. ``time_origin_s`` defaults to the bench window's
  ``time_start_s``: with trigger delay 0 the sweep opens where the bench's window does. Rows are filled
  by rendering onto a linear grid of ``time_range / height`` bins and resampling at the row centres
  (counts scaled by each row's width).
- Counts scale with ``exposure_s x frames_summed / reference_exposure_s`` and with the MCP gain as
  ``2 ** ((gain - reference_gain) / 6)`` (reference 40: 1x). Closed shutter: dark counts only.
  Internal trigger: the sweep is not locked to the laser, so each pixel's light is spread evenly over
  the rows (the sequencer must use external trigger for time-resolved data).
- One jitter and one power draw per transferred frame (``NoiseModel.draw``).

Fault knob: :meth:`Rig.shift_pointing` moves the laser's pointing by a wall offset for chosen frames;
the calibration spot moves with it (and, by default, the scanned spot too).

Renders are cached per (spot, time range, trigger delay), so a scan that returns to a spot, or takes
several frames there, renders it once.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from nlos_lab.sim_devices.sc1 import FrameContext, SC1Firmware, sweep_time_axis_s
from nlos_lab.sim_devices.usb_backend import SimUSBBackend

from nlos_lab.errors import InvalidParameterError
from nlos_lab.forward import render_expected
from nlos_lab.geometry import (
    C_M_PER_S,
    DEFAULT_BINS,
    DEFAULT_PIXELS,
    DEFAULT_SCENE,
    DEFAULT_SEED,
    Setup,
    TimeWindow,
    default_setup,
    fit_time_window,
)
from nlos_lab.noise import NoiseModel, calibration_spot_image
from nlos_lab.scenes import Scene, make_scene
from nlos_lab.simulate import default_calibration_spot

REFERENCE_EXPOSURE_S = 10e-3
REFERENCE_GAIN = 40
_PAD_BINS = 24


@dataclass(frozen=True)
class FrameRecord:
    """What the rig put into one frame (ground truth for tests and for the sequencer's checks)."""

    frame_index: int
    spot_m: tuple[float, float, float] | None
    calibration_point_m: tuple[float, float, float]
    jitter_s: float
    power: float
    sweep_start_s: float


@dataclass
class _Shift:
    offset_m: np.ndarray
    first_frame: int
    last_frame: int | None  # inclusive; None: until cleared
    moves_scan_spot: bool


class Rig:
    """The simulated bench. ``rig.camera`` is the SC-1 firmware; ``rig.usb_backend()`` its pyusb bus."""

    def __init__(self, scene: Scene | str = DEFAULT_SCENE, setup: Setup | None = None, *,
                 spot_source: Callable[[], object] | None = None, noise: NoiseModel | None = None,
                 seed: int = DEFAULT_SEED, n_pixels: int = DEFAULT_PIXELS, n_bins: int = DEFAULT_BINS,
                 camera_serial: str = "SC1SIM0001",
                 realistic_timing: bool = False, fit_window: bool = True, time_origin_s: float | None = None,
                 cache_size: int = 128):
        self.scene = make_scene(scene) if isinstance(scene, str) else scene
        if setup is None:
            setup = default_setup(n_pixels=n_pixels, n_bins=n_bins)
        if fit_window:
            setup, _ = fit_time_window(setup, self.scene.points)
        self.setup = setup
        self.noise = NoiseModel() if noise is None else noise
        self.seed = int(seed)
        self._frames_at_spot: dict[tuple, int] = {}
        self.spot_source = spot_source if spot_source is not None else (lambda: None)
        self.time_origin_s = setup.time_start_s if time_origin_s is None else float(time_origin_s)
        self.calibration_spot = default_calibration_spot(setup, self.noise.calibration_counts)
        self.camera = SC1Firmware(camera_serial, width=setup.n_pixels, height=setup.n_bins,
                                  image_source=self.render_frame, realistic_timing=realistic_timing)
        self.records: list[FrameRecord] = []
        self._shifts: list[_Shift] = []
        self._frames_rendered = 0
        self._cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._cache_size = int(cache_size)
        self.cache_hits = 0
        self.cache_misses = 0
        pitch = np.diff(setup.wall_pixels, axis=0)
        self._pixel_pitch = (np.linalg.norm(pitch, axis=1).mean() if len(pitch) else 1.0)
        self._line_dir = (pitch.mean(axis=0) / self._pixel_pitch) if len(pitch) else np.array([1.0, 0, 0])

    # ------------------------------------------------------------------------------------- wiring
    def attach_galvo(self, galvo) -> None:
        """Take the beam's wall point from a simulated galvo (anything with ``beam_wall_point()``)."""
        self.spot_source = galvo.beam_wall_point

    def usb_backend(self) -> SimUSBBackend:
        return SimUSBBackend(self.camera)

    # ------------------------------------------------------------------------------------- faults
    def shift_pointing(self, offset_m, n_frames: int | None = None, after_frames: int = 0,
                       moves_scan_spot: bool = True) -> None:
        """Laser pointing shift: from ``after_frames`` frames from now, for ``n_frames`` frames (None: until
        :meth:`clear_pointing_shift`), the beam lands ``offset_m`` (3,) m away on the wall; the calibration
        spot moves by the offset (and the scanned spot too unless ``moves_scan_spot`` is False)."""
        off = np.asarray(offset_m, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)) or abs(off @ self.setup.wall_normal) > 1e-12:
            raise InvalidParameterError(f"offset_m must be a finite (3,) offset in the wall plane (m), got {off}")
        if n_frames is not None and (int(n_frames) != n_frames or n_frames < 1):
            raise InvalidParameterError(f"n_frames must be a positive integer or None, got {n_frames!r}")
        if int(after_frames) != after_frames or after_frames < 0:
            raise InvalidParameterError(f"after_frames must be an integer >= 0, got {after_frames!r}")
        first = self._frames_rendered + int(after_frames)
        last = None if n_frames is None else first + int(n_frames) - 1
        self._shifts.append(_Shift(off, first, last, moves_scan_spot))

    def clear_pointing_shift(self) -> None:
        self._shifts.clear()

    def _active_shift(self, frame: int) -> _Shift | None:
        for shift in reversed(self._shifts):
            if shift.first_frame <= frame and (shift.last_frame is None or frame <= shift.last_frame):
                return shift
        return None

    # ------------------------------------------------------------------------------------- rendering
    def sweep_start_s(self, trigger_delay_s: float) -> float:
        """Arrival time (since the pulse left the laser origin) at which the camera's sweep opens."""
        return self.time_origin_s + trigger_delay_s

    def _linear_setup(self, time_range_s: float, trigger_delay_s: float, height: int) -> Setup:
        bin_s = time_range_s / height
        start = self.sweep_start_s(trigger_delay_s) - _PAD_BINS * bin_s
        return self.setup.with_window(TimeWindow(start, bin_s, height + 2 * _PAD_BINS))

    def expected_linear(self, spot_m, time_range_s: float, trigger_delay_s: float) -> np.ndarray:
        """Noise-free scene light (P, T + padding) on the linear grid of :meth:`_linear_setup` (cached)."""
        spot = np.asarray(spot_m, dtype=np.float64)
        key = (tuple(np.round(spot, 9)), float(time_range_s), float(trigger_delay_s))
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            self.cache_hits += 1
            return cached
        self.cache_misses += 1
        lin = self._linear_setup(time_range_s, trigger_delay_s, self.setup.n_bins)
        image = render_expected(lin, self.scene, laser_spots=spot[None])[0]
        image.setflags(write=False)
        self._cache[key] = image
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return image

    def _calibration(self, shift: _Shift | None):
        spot = self.calibration_spot
        if shift is None:
            return spot, 0.0, 0.0, np.asarray(spot.wall_point)
        point = np.asarray(spot.wall_point) + shift.offset_m
        b, c = self.setup.laser_origin, self.setup.camera_origin
        old = np.linalg.norm(b - spot.wall_point) + np.linalg.norm(np.asarray(spot.wall_point) - c)
        new = np.linalg.norm(b - point) + np.linalg.norm(point - c)
        pixel_shift = float(shift.offset_m @ self._line_dir) / self._pixel_pitch
        return spot, pixel_shift, (new - old) / C_M_PER_S, point

    def render_frame(self, ctx: FrameContext) -> np.ndarray:
        """The SC-1's image source: expected counts with noise, (P, T) float, for the current settings."""
        s = ctx.settings
        frame = self._frames_rendered
        self._frames_rendered += 1
        shift = self._active_shift(frame)
        raw_spot = self.spot_source()
        spot = None if raw_spot is None else np.asarray(raw_spot, dtype=np.float64).reshape(3)
        if spot is not None and shift is not None and shift.moves_scan_spot:
            spot = spot + shift.offset_m
        rng = self._frame_rng(spot)
        jitter, power = self.noise.draw(rng, 1)
        jitter_s, power_f = float(jitter[0]), float(power[0])
        cal, pixel_shift, cal_dt, cal_point = self._calibration(shift)
        sweep_start = self.sweep_start_s(s["trigger_delay_s"])
        self.records.append(FrameRecord(ctx.frame_index, None if spot is None else tuple(map(float, spot)),
                                        tuple(map(float, cal_point)), jitter_s, power_f, sweep_start))
        height = ctx.height
        lit = s["shutter_open"] == 1.0 and spot is not None
        if not lit:
            expected = np.zeros((ctx.width, height))
        else:
            lin = self._linear_setup(s["time_range_s"], s["trigger_delay_s"], height)
            light = np.asarray(self.expected_linear(spot, s["time_range_s"], s["trigger_delay_s"]), np.float64)
            if cal.counts > 0:
                light = light + calibration_spot_image(lin, cal, jitter_s=cal_dt, pixel_shift=pixel_shift)
            scale = (s["exposure_s"] * s["frames_summed"] / REFERENCE_EXPOSURE_S
                     * 2.0 ** ((s["mcp_gain"] - REFERENCE_GAIN) / 6.0))
            if s["trigger_mode"] == 1.0:
                expected = self._resample(light, lin, sweep_start + ctx.time_axis_s - jitter_s) * scale
                expected *= (np.gradient(ctx.time_axis_s) / lin.time_bin_s)[None, :]
            else:  # free-running sweep: the light of each pixel is spread evenly over the rows
                expected = np.repeat(light.sum(axis=1, keepdims=True) / height, height, axis=1) * scale
        return self.noise.record(expected, rng, power=power_f if lit else 1.0).astype(np.float64)

    def _frame_rng(self, spot: np.ndarray | None) -> np.random.Generator:
        """The noise of a frame depends only on the seed, the lit spot and how many frames that spot got
        before: a scan resumed in a new process records the same data as one that was never interrupted."""
        key = (None,) if spot is None else tuple(int(round(v * 1e7)) for v in spot)   # 0.1 µm grid
        k = self._frames_at_spot.get(key, 0)
        self._frames_at_spot[key] = k + 1
        words = [self.seed, k] + [v & 0xFFFFFFFF for v in key if v is not None]
        return np.random.default_rng(words)

    @staticmethod
    def _resample(light: np.ndarray, lin: Setup, times_s: np.ndarray) -> np.ndarray:
        """Linear interpolation of per-bin counts (P, n) on ``lin``'s bin centres at ``times_s`` (T,)."""
        f = (times_s - lin.time_start_s) / lin.time_bin_s - 0.5
        i0 = np.clip(np.floor(f).astype(np.int64), 0, lin.n_bins - 2)
        w = np.clip(f - i0, 0.0, 1.0)
        return light[:, i0] * (1.0 - w)[None, :] + light[:, i0 + 1] * w[None, :]

    # ------------------------------------------------------------------------------------- helpers
    def time_axis_s(self) -> np.ndarray:
        """The camera's current row-centre arrival times in the bench's convention (T,) s."""
        p = self.camera.parameters()
        return self.sweep_start_s(p["trigger_delay_s"]) + sweep_time_axis_s(p["time_range_s"], self.setup.n_bins)
