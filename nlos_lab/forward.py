"""Third-bounce transient rendering of streak images (the light transport the paper reconstructs).

For laser spot L_i, hidden sample s_m (normal n_m, area a_m, albedo ρ_m) and wall pixel point w_j,
the expected photon count of the path B → L → s → w → C is

    E = gain · ρ_m a_m · cos θ_L cos θ_s,in cos θ_s,out cos θ_w / (π³ r2² r3²)

with θ_L the angle at L between the wall normal and L→s, θ_s,in / θ_s,out the angles at s between
n_m and s→L / s→w, θ_w the angle at w between the wall normal and w→s (Lambertian wall and object;
the π³ are the three Lambertian reflections' 1/π, the wall's albedo and the camera's étendue are in
``gain``). Paths with a back-facing cosine carry nothing. The return arrives at t = D/c + offset_i,
with D = r1 + r2 + r3 + r4 and ``offset_i`` the acquisition's timing jitter, and is spread by the
camera's Gaussian time response (FWHM ``setup.fwhm_s``) **integrated over each bin**: bin k receives
E · [Φ((t_{k+1} − t)/σ) − Φ((t_k − t)/σ)]. Light whose arrival falls outside the window is dropped,
never wrapped.

Implementation: for each (laser, pixel) pair the returns are first split linearly onto a sub-bin grid
(``SUBSAMPLES`` points per bin), then every grid point is spread with the exactly bin-integrated
Gaussian. The split conserves energy exactly and its error on the bin values is second order in the
sub-bin step (0.5 ps against σ = 6.4 ps: below 0.1 %).

Self-occlusion (a solid of the scene shadowing a path to or from another) is computed only for scenes
that declare ``needs_occlusion``; their solids are capsules, and a path segment is blocked when it
passes closer to a capsule's axis than its radius.

Paired captures (one sensor spot per laser spot, as scanning SPAD setups record them) are rendered
measurement by measurement by :func:`render_paired`.
"""

from __future__ import annotations

import hashlib
import math

import numba as nb
import numpy as np

from nlos_lab import jit_cache
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S, Setup
from nlos_lab.scenes import Scene

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

SUBSAMPLES = 4
RESPONSE_HALF_WIDTH_SIGMAS = 6.0
DEFAULT_GAIN = 1.0e6
"""Photons per unit of the geometric factor: laser pulse energy × exposure × wall albedo × camera
étendue and efficiency. With it the 2 cm patch at 25 cm peaks at a few hundred counts per bin."""


def response_kernel(time_bin_s: float, sigma_s: float, subsamples: int = SUBSAMPLES):
    """Bin-integrated Gaussian for an impulse on the sub-bin grid.

    Returns (kernel, reach) where kernel[d + reach] (d = k·S − n) is the fraction of an impulse at
    sub-bin grid point n that lands in bin k, for −reach ≤ d ≤ reach.
    """
    step = time_bin_s / subsamples
    reach = int(math.ceil(RESPONSE_HALF_WIDTH_SIGMAS * sigma_s / step)) + subsamples
    d = np.arange(-reach, reach + 1, dtype=np.float64)
    # bin k spans [k·S, (k+1)·S) grid steps; the impulse sits at n: offsets d·step … (d+S)·step
    lo = d * step / (sigma_s * math.sqrt(2.0))
    hi = (d + subsamples) * step / (sigma_s * math.sqrt(2.0))
    from scipy.special import erf

    kernel = 0.5 * (erf(hi) - erf(lo))
    return kernel.astype(np.float64), reach


@nb.njit(cache=True, nogil=True)
def _seg_seg_dist2(p0, p1, q0, q1):
    """Squared distance between segments p0-p1 and q0-q1 (3-vectors as tuples of arrays)."""
    d1x, d1y, d1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    d2x, d2y, d2z = q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]
    rx, ry, rz = p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    if a <= 1e-30 and e <= 1e-30:
        s = 0.0
        t = 0.0
    elif a <= 1e-30:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= 1e-30:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-30 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    dx = rx + d1x * s - d2x * t
    dy = ry + d1y * s - d2y * t
    dz = rz + d1z * s - d2z * t
    return dx * dx + dy * dy + dz * dz


@nb.njit(parallel=True, cache=True, nogil=True)
def _visibility(ends, points, part, capsules):
    """vis[e, m]: the segment from wall point ends[e] to sample m misses every other capsule."""
    n_e, n_m, n_q = ends.shape[0], points.shape[0], capsules.shape[0]
    vis = np.ones((n_e, n_m), dtype=np.bool_)
    for e in nb.prange(n_e):
        for m in range(n_m):
            for q in range(n_q):
                if q == part[m]:
                    continue
                r = capsules[q, 6]
                if _seg_seg_dist2(ends[e], points[m], capsules[q, 0:3], capsules[q, 3:6]) < r * r:
                    vis[e, m] = False
                    break
    return vis


@nb.njit(parallel=True, cache=True, nogil=True)
def _render(path_a, gain_a, path_b, gain_b, offsets_s, time_start_s, time_bin_s, n_bins,
            kernel, reach, subsamples, out):
    """out[i, j, :] += Σ_m gain_a[i, m]·gain_b[j, m] spread at t = (path_a[i,m] + path_b[j,m])/c + offset_i.

    path_a/gain_a: (N, M), laser-side terms; path_b/gain_b: (P, M), camera-side terms.
    """
    n_pos, n_m = path_a.shape
    n_pix = path_b.shape[0]
    step = time_bin_s / subsamples
    n_fine = n_bins * subsamples
    pad = reach
    length = n_fine + 2 * pad + 2
    inv_c_step = 1.0 / (C_M_PER_S * step)
    for ij in nb.prange(n_pos * n_pix):
        i = ij // n_pix
        j = ij - i * n_pix
        hist = np.zeros(length, dtype=np.float64)
        lo = length
        hi = -1
        base = (offsets_s[i] - time_start_s) / step
        for m in range(n_m):
            w = gain_a[i, m] * gain_b[j, m]
            if w == 0.0:
                continue
            u = (path_a[i, m] + path_b[j, m]) * inv_c_step + base   # arrival, in sub-bin steps
            if u < -pad or u >= n_fine + pad:
                continue                                             # cannot reach any bin
            n0 = int(math.floor(u))
            frac = u - n0
            idx = n0 + pad
            hist[idx] += w * (1.0 - frac)
            hist[idx + 1] += w * frac
            if idx < lo:
                lo = idx
            if idx + 1 > hi:
                hi = idx + 1
        for idx in range(lo, hi + 1):
            h = hist[idx]
            if h == 0.0:
                continue
            n = idx - pad
            # bins k with |k·S − n| ≤ reach
            k_lo = max(0, -((reach - n) // subsamples))
            k_hi = min(n_bins - 1, (n + reach) // subsamples)
            for k in range(k_lo, k_hi + 1):
                out[i, j, k] += h * kernel[k * subsamples - n + reach]


@nb.njit(parallel=True, cache=True, nogil=True)
def _side_kernel(ends, ends_extra, points, normals, wall_normal, weight, path, gain):
    n_e, n_m = path.shape
    for e in nb.prange(n_e):
        ex, ey, ez = ends[e, 0], ends[e, 1], ends[e, 2]
        for m in range(n_m):
            dx, dy, dz = points[m, 0] - ex, points[m, 1] - ey, points[m, 2] - ez
            r = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            cos_wall = (dx * wall_normal[0] + dy * wall_normal[1] + dz * wall_normal[2]) / r
            cos_obj = -(dx * normals[m, 0] + dy * normals[m, 1] + dz * normals[m, 2]) / r
            path[e, m] = r + ends_extra[e]
            gain[e, m] = cos_wall * cos_obj / (r * r) * weight[m] if (cos_wall > 0 and cos_obj > 0) else 0.0


def _side_terms(ends, ends_extra, points, normals, wall_normal, weight, vis):
    """Path (|end − s| + extra) and cosine / fall-off factor for every (wall point, sample) pair."""
    path = np.empty((len(ends), len(points)))
    gain = np.empty((len(ends), len(points)))
    _side_kernel(np.ascontiguousarray(ends, dtype=np.float64), np.ascontiguousarray(ends_extra, dtype=np.float64),
                 np.ascontiguousarray(points), np.ascontiguousarray(normals), np.asarray(wall_normal, np.float64),
                 np.ascontiguousarray(weight, dtype=np.float64), path, gain)
    if vis is not None:
        gain *= vis
    return path, gain


def render_expected(setup: Setup, scene: Scene, *, time_offsets_s=None, laser_spots=None,
                    gain: float = DEFAULT_GAIN, chunk_samples: int = 4096) -> np.ndarray:
    """Noise-free expected photon counts, float32 (N, P, T), for ``scene`` on ``setup``.

    ``laser_spots`` (N, 3) m overrides the setup's spots (e.g. the one spot a galvo points at);
    ``time_offsets_s`` (N,) shifts each acquisition's arrivals (timing jitter, s).
    """
    spots = setup.laser_spots if laser_spots is None else np.atleast_2d(np.asarray(laser_spots, float))
    if spots.ndim != 2 or spots.shape[1] != 3 or not np.all(np.isfinite(spots)):
        raise InvalidParameterError(f"laser_spots must be a finite (N, 3) array in metres, got {spots.shape}")
    n_pos = len(spots)
    offsets = np.zeros(n_pos) if time_offsets_s is None else np.asarray(time_offsets_s, dtype=np.float64)
    if offsets.shape != (n_pos,) or not np.all(np.isfinite(offsets)):
        raise InvalidParameterError(f"time_offsets_s must be {n_pos} finite values (s), got {offsets.shape}")
    if not (gain >= 0 and math.isfinite(gain)):
        raise InvalidParameterError(f"gain must be a finite non-negative number, got {gain}")
    r1 = np.linalg.norm(spots - setup.laser_origin, axis=1)
    kernel, reach = response_kernel(setup.time_bin_s, setup.sigma_s)
    out = np.zeros((n_pos, setup.n_pixels, setup.n_bins), dtype=np.float64)
    weight_all = scene.albedo * scene.areas * (gain / math.pi**3)
    camera_side = _camera_side(setup, scene, chunk_samples)
    for (start, path_b, gain_b) in camera_side:
        sl = slice(start, start + chunk_samples)
        pts, nrm = scene.points[sl], scene.normals[sl]
        vis_a = None
        if scene.needs_occlusion and len(scene.capsules):
            vis_a = _visibility(spots, pts, scene.part[sl], scene.capsules)
        path_a, gain_a = _side_terms(spots, r1, pts, nrm, setup.wall_normal, weight_all[sl], vis_a)
        _render(np.ascontiguousarray(path_a), np.ascontiguousarray(gain_a), path_b, gain_b, offsets,
                setup.time_start_s, setup.time_bin_s, setup.n_bins, kernel, reach, SUBSAMPLES, out)
    return out.astype(np.float32)


def _camera_side(setup: Setup, scene: Scene, chunk_samples: int) -> list:
    """Camera-side path and gain terms (and shadowing) per chunk of samples, cached on the scene.

    They depend on the wall pixels, the camera origin and the scene only, not on the laser spots or the
    time window, so a rig rendering one spot at a time computes them once.
    """
    key = (hashlib.blake2b(setup.wall_pixels.tobytes() + setup.camera_origin.tobytes()
                           + setup.wall_normal.tobytes(), digest_size=16).digest(), int(chunk_samples))
    cache = scene.__dict__.setdefault("_camera_side_cache", {})
    if key not in cache:
        r4 = setup.r4()
        chunks = []
        for start in range(0, scene.n_samples, chunk_samples):
            sl = slice(start, start + chunk_samples)
            pts, nrm = scene.points[sl], scene.normals[sl]
            vis_b = None
            if scene.needs_occlusion and len(scene.capsules):
                vis_b = _visibility(setup.wall_pixels, pts, scene.part[sl], scene.capsules)
            path_b, gain_b = _side_terms(setup.wall_pixels, r4, pts, nrm, setup.wall_normal, np.ones(len(pts)), vis_b)
            chunks.append((start, np.ascontiguousarray(path_b), np.ascontiguousarray(gain_b)))
        cache.clear()                      # one bench per scene at a time: keep memory bounded
        cache[key] = chunks
    return cache[key]


def render_paired(setup: Setup, scene: Scene, *, exclude_first_and_last: bool = False) -> np.ndarray:
    """Noise-free expected counts (N, 1, T) float32 of ``scene`` for a paired ``setup``, by the forward model.

    Measurement n is rendered by :func:`render_expected` on the bench with the single laser
    spot L_n and the single sensor spot S_n (third bounce, Lambertian cosines, bin-integrated Gaussian time
    response). With ``exclude_first_and_last`` the laser and sensor origins are put on the spots
    themselves, so r1 = r4 = 0: the transient y-tal stores when t_start excludes the first and last bounces.
    """
    if setup.n_pixels != setup.n_positions:
        raise InvalidParameterError("render_paired needs a paired setup (one sensor spot per laser spot)")
    out = np.zeros((setup.n_positions, 1, setup.n_bins), dtype=np.float32)
    for n in range(setup.n_positions):
        spot, sensor = setup.laser_spots[n], setup.wall_pixels[n]
        one = Setup(spot if exclude_first_and_last else setup.laser_origin,
                    sensor if exclude_first_and_last else setup.camera_origin,
                    sensor[None, :], spot[None, :], setup.wall_normal, setup.window, fwhm_s=setup.fwhm_s)
        out[n] = render_expected(one, scene)[0]
    return out
