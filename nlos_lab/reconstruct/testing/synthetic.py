"""Synthetic transients of point scatterers, straight from the path lengths (for tests and self-checks).

A point s of albedo ρ seen from laser position i and pixel j contributes a Gaussian pulse (the camera's
time response, FWHM ``setup.fwhm_s``) centred on ``D_ij(s)/c + jitter_i``, with amplitude
ρ / (r2·r3)² (the two inverse-square falls of the third bounce), integrated over each time bin.
This is *not* the project's forward model (``nlos_lab.forward``); it is small and independent so the
reconstruction can be tested without it.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf

from nlos_lab.geometry import C_M_PER_S, Setup
from nlos_lab.scan import Scan


def point_images(setup: Setup, points, albedo=None, jitter_s=None, scale: float = 1.0) -> np.ndarray:
    """Noise-free (N, P, T) float64 images of the point scatterers ``points`` (M, 3) m."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    rho = np.ones(len(pts)) if albedo is None else np.asarray(albedo, dtype=np.float64)
    jit = np.zeros(setup.n_positions) if jitter_s is None else np.asarray(jitter_s, dtype=np.float64)
    edges = setup.time_start_s + np.arange(setup.n_bins + 1) * setup.time_bin_s
    sigma = setup.sigma_s
    out = np.zeros((setup.n_positions, setup.n_pixels, setup.n_bins))
    for s, a in zip(pts, rho, strict=True):
        r2 = np.linalg.norm(setup.laser_spots - s, axis=1)
        r3 = np.linalg.norm(setup.wall_pixels - s, axis=1)
        t = setup.path_lengths(s) / C_M_PER_S + jit[:, None]
        amp = a / (r2[:, None] * r3[None, :]) ** 2
        cdf = 0.5 * (1 + erf((edges[None, None, :] - t[:, :, None]) / (np.sqrt(2) * sigma)))
        out += amp[:, :, None] * np.diff(cdf, axis=2)
    peak = out.max()
    return out * (scale / peak) if peak > 0 else out


def point_scan(setup: Setup, points, *, albedo=None, jitter_s=None, scale: float = 1000.0,
               dtype=np.float32) -> Scan:
    """A complete :class:`Scan` of point scatterers (every position acquired, power 1)."""
    n = setup.n_positions
    jit = np.zeros(n) if jitter_s is None else np.asarray(jitter_s, dtype=np.float64)
    images = point_images(setup, points, albedo, jit, scale).astype(dtype)
    return Scan(setup=setup, images=images, acquired=np.ones(n, dtype=bool), jitter_s=jit, power=np.ones(n))
