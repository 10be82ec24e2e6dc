"""Simulated scans: a hidden scene rendered on a bench, recorded with noise, calibration measured.

This is the job of ``nlos-lab simulate``; the simulated rig of ``sim_devices`` uses the same parts
position by position, the simulated bench's calibration spot (:func:`default_calibration_spot`) included.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable

import numpy as np

import nlos_lab
from nlos_lab.acquisition.calibration import measure_spot
from nlos_lab.errors import InvalidParameterError
from nlos_lab.forward import render_expected
from nlos_lab.geometry import DEFAULT_POSITIONS, DEFAULT_SEED, Setup, default_setup, fit_time_window
from nlos_lab.noise import NoiseModel, calibration_spot_image
from nlos_lab.scan import EVENT_DTYPE, CalibrationSpot, GroundTruth, Scan
from nlos_lab.scenes import Scene, make_scene


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def default_calibration_spot(setup: Setup, counts: float, bin_index: float = 20.5,
                             half_width_px: int = 4) -> CalibrationSpot:
    """The calibration spot of the default bench: near the +x end of the camera line, early in the window.

    A split-off portion of the beam, delayed to arrive ``bin_index`` bins after the window opens,
    before any third-bounce light (the window leaves 44 bins before the scene's first return): 6 σ of
    the time response from the window's start and from the scene's earliest light.
    """
    # 3 half-widths (6 sigma of its profile) from the end of the line: none of the spot falls off it
    pixel = setup.n_pixels - 1 - 3 * half_width_px if setup.n_pixels > 6 * half_width_px else setup.n_pixels // 2
    return CalibrationSpot(pixel=int(pixel), half_width_px=int(half_width_px),
                           time_s=setup.time_start_s + bin_index * setup.time_bin_s, counts=float(counts),
                           wall_point=tuple(float(x) for x in setup.wall_pixels[pixel]))


def simulate_scan(scene: Scene | str, setup: Setup | None = None, n_positions: int = DEFAULT_POSITIONS,
                  seed: int = DEFAULT_SEED, noise: NoiseModel | None = None, fit_window: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> Scan:
    """Render ``scene`` on ``setup`` (default: the paper's bench with ``n_positions`` spots) and record it.

    The time window is placed on the scene (:func:`nlos_lab.geometry.fit_time_window`) unless
    ``fit_window`` is False. Each position gets its own jitter and power draw; the calibration spot is
    measured in every recorded frame and its time offset and relative intensity are stored as the
    scan's ``jitter_s`` and ``power`` (the injected values go to the ground truth). Deterministic for
    a given ``seed``.
    """
    if isinstance(scene, str):
        scene = make_scene(scene)
    if setup is None:
        if int(n_positions) != n_positions or n_positions < 1:
            raise InvalidParameterError(f"n_positions must be a positive integer, got {n_positions}")
        setup = default_setup(n_positions=int(n_positions))
    if fit_window:
        setup, _fits = fit_time_window(setup, scene.points)
    noise = NoiseModel() if noise is None else noise
    rng = np.random.default_rng(seed)
    n = setup.n_positions
    jitter, power = noise.draw(rng, n)
    spot = default_calibration_spot(setup, noise.calibration_counts) if noise.calibration_counts > 0 else None
    images = np.zeros((n, setup.n_pixels, setup.n_bins), dtype=np.uint16)
    measured_jitter = np.zeros(n)
    measured_power = np.ones(n)
    events = [(_now(), -1, "reference", "nominal calibration spot of the simulated bench", 0.0, 1.0)]
    batch = max(1, min(n, 8))
    for start in range(0, n, batch):
        idx = np.arange(start, min(n, start + batch))
        expected = render_expected(setup, scene, time_offsets_s=jitter[idx], laser_spots=setup.laser_spots[idx])
        for k, i in enumerate(idx):
            spot_img = calibration_spot_image(setup, spot, jitter_s=jitter[i]) if spot else None
            images[i] = noise.record(expected[k], rng, power=power[i], spot_image=spot_img)
            if spot is not None:
                m = measure_spot(images[i], setup, spot, dark_counts_per_bin=noise.dark_counts_per_bin)
                if m.found:
                    measured_jitter[i] = m.jitter_s(spot)
                    measured_power[i] = m.power(spot)
                    events.append((_now(), int(i), "accepted", "calibration spot measured",
                                   measured_jitter[i], measured_power[i]))
                else:
                    events.append((_now(), int(i), "rejected", "calibration spot not found", np.nan, np.nan))
            if progress is not None:
                progress(int(i) + 1, n)
    background = np.full((setup.n_pixels, setup.n_bins), noise.dark_counts_per_bin, dtype=np.float32)
    return Scan(
        setup=setup,
        images=images,
        acquired=np.ones(n, dtype=bool),
        jitter_s=measured_jitter,
        power=measured_power,
        background=background,
        events=np.array(events, dtype=EVENT_DTYPE),
        calibration_spot=spot,
        ground_truth=GroundTruth(scene.name, scene.points, scene.normals, jitter_s=jitter, power=power),
        protocol=f'# simulated scan\nscene = "{scene.name}"\npositions = {n}\nseed = {seed}\n',
        created=_now(),
        software_version=nlos_lab.__version__,
    )
