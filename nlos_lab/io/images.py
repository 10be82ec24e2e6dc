"""Minimal PNG output (8-bit RGB) and a perceptual colour map, for depth-map pictures without a plotting
library. NaN pixels are drawn in a neutral grey."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

# anchor colours of a dark-blue → green → yellow ramp (perceptually ordered, colour-blind safe)
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
NAN_RGB = (128, 128, 128)


def colourise(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Map a 2-D array to (H, W, 3) uint8 along the ramp; NaN → grey."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    lo = np.nanmin(v) if vmin is None and finite.any() else (vmin if vmin is not None else 0.0)
    hi = np.nanmax(v) if vmax is None and finite.any() else (vmax if vmax is not None else 1.0)
    span = hi - lo if hi > lo else 1.0
    t = np.clip((np.where(finite, v, lo) - lo) / span, 0, 1) * (len(_RAMP) - 1)
    k = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - k)[..., None]
    rgb = _RAMP[k] * (1 - f) + _RAMP[k + 1] * f
    rgb[~finite] = NAN_RGB
    return np.rint(rgb).astype(np.uint8)


def write_png(path, rgb: np.ndarray, scale: int = 1) -> Path:
    """Write (H, W, 3) uint8 as a PNG, each pixel repeated ``scale`` times in both directions."""
    img = np.asarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got {img.shape}")
    if scale > 1:
        img = img.repeat(scale, axis=0).repeat(scale, axis=1)
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[row].tobytes() for row in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    path = Path(path)
    path.write_bytes(png)
    return path


def depth_picture(points: np.ndarray, pixel_m: float, margin_px: int = 2) -> tuple[np.ndarray, float, float]:
    """A picture of surface points as seen from the wall: x to the right, y up, colour = depth z (m).

    Each point fills the pixel it falls in (the nearest point to the wall wins); returns the RGB image and
    the depth range of the colour ramp.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.full((8, 8, 3), NAN_RGB, dtype=np.uint8), float("nan"), float("nan")
    lo = pts[:, :2].min(axis=0) - margin_px * pixel_m
    ij = np.floor((pts[:, :2] - lo) / pixel_m).astype(int)
    w, h = ij.max(axis=0) + 1 + margin_px
    depth = np.full((h, w), np.nan)
    for (i, j), z in zip(ij, pts[:, 2], strict=True):
        row = h - 1 - j                        # y up
        if not depth[row, i] <= z:
            depth[row, i] = z
    zmin, zmax = float(pts[:, 2].min()), float(pts[:, 2].max())
    return colourise(depth, zmin, zmax), zmin, zmax
