"""Filtering and confidence: from the heatmap to a map of where surfaces are.

* ``"d2w"`` (the paper): minus the second derivative of the heatmap along w, the grid axis facing away
  from the wall: ``F[c] = −(H[c+1] − 2 H[c] + H[c−1])`` (edge values repeated at the grid's ends). The
  sign is chosen so that a heatmap ridge (a surface) gives a positive peak.
* ``"log"``: minus the Laplacian of a Gaussian of width ``sigma_m`` (metres, converted per axis to
  voxels), positive on blobs and ridges of about that size.

Confidence (the paper's soft threshold on local contrast): the filtered heatmap's negative values are
clipped to 0 (they mark the troughs beside a surface, never a surface), the result is divided by its
global maximum, giving V in [0, 1], and

    V' = tanh(k (V − V0)) · V / m_loc,

with ``m_loc`` the maximum of V in a ``window``³-voxel neighbourhood (k = 20, V0 = 0.3, window = 20 by
default). V' lies in (−1, 1]; where the whole heatmap is zero (no signal) everything is 0, never NaN.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from nlos_lab.errors import InvalidParameterError

FILTERS = ("d2w", "log")


def second_derivative_w(heat: np.ndarray) -> np.ndarray:
    """−∂²H/∂w² in units of the heatmap per voxel² (stencil −1, 2, −1 along the last axis), float64."""
    h = np.asarray(heat, dtype=np.float64)
    if h.shape[-1] < 3:
        return np.zeros_like(h)      # a second derivative needs three samples along w
    return ndimage.correlate1d(h, np.array([-1.0, 2.0, -1.0]), axis=-1, mode="nearest")


def laplacian_of_gaussian(heat: np.ndarray, sigma_m: float, voxel_size) -> np.ndarray:
    """−∇²(G_σ * H), σ = ``sigma_m`` converted to voxels along each axis, float64."""
    if not np.isfinite(sigma_m) or sigma_m <= 0:
        raise InvalidParameterError(f"the LoG filter width must be a positive length (m), got {sigma_m}")
    sigma_vox = float(sigma_m) / np.asarray(voxel_size, dtype=np.float64)
    return -ndimage.gaussian_laplace(np.asarray(heat, dtype=np.float64), sigma=sigma_vox, mode="nearest")


def apply_filter(heat: np.ndarray, kind: str = "d2w", *, voxel_size=None, log_sigma_m: float = 3e-3) -> np.ndarray:
    if kind == "d2w":
        return second_derivative_w(heat)
    if kind == "log":
        if voxel_size is None:
            raise InvalidParameterError("the LoG filter needs the voxel size")
        return laplacian_of_gaussian(heat, log_sigma_m, voxel_size)
    raise InvalidParameterError(f"unknown filter {kind!r}; choose one of {', '.join(FILTERS)}")


def normalised(filtered: np.ndarray) -> np.ndarray:
    """The filtered heatmap with negatives clipped, divided by its maximum: [0, 1]; all 0 if no signal."""
    v = np.clip(np.asarray(filtered, dtype=np.float64), 0.0, None)
    peak = float(v.max()) if v.size else 0.0
    if not peak > 0 or not np.isfinite(peak):
        return np.zeros_like(v)
    return v / peak


def confidence(filtered: np.ndarray, *, k: float = 20.0, v0: float = 0.3, window: int = 20) -> np.ndarray:
    """The paper's confidence V' = tanh(k(V − V0))·V/m_loc (see the module docstring), float64."""
    if not np.isfinite(k) or k <= 0:
        raise InvalidParameterError(f"confidence steepness k must be positive, got {k}")
    if not np.isfinite(v0) or not 0 <= v0 < 1:
        raise InvalidParameterError(f"confidence threshold V0 must be in [0, 1), got {v0}")
    if int(window) != window or window < 1:
        raise InvalidParameterError(f"confidence window must be a positive number of voxels, got {window}")
    v = normalised(filtered)
    m_loc = ndimage.maximum_filter(v, size=int(window), mode="nearest")
    ratio = np.divide(v, m_loc, out=np.zeros_like(v), where=m_loc > 0)
    return np.tanh(k * (v - v0)) * ratio
