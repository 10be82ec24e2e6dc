"""Reconstructions resampled into the world frame for display (numpy only, no Qt).

A reconstruction lives on its fitted grid (u, v, w): the coarse pass orients the fine grid on the object's
principal axes, so u may point along −x and v along −y (a view drawn in (u, v) is then the scene turned by
180°). The views show the world frame instead, as seen from the wall: x to the right, y up, depth = distance
from the wall plane z = 0 along its normal +z (ARCHITECTURE.md, conventions of the physics).

The raster covers the x–y footprint of the grid's box with square pixels of the finer in-plane voxel pitch.
Arrays are indexed ``image[ix, iy]`` (x first, y up), pyqtgraph's column-major image order.

* :func:`max_projection`: for every raster pixel the largest value of the volume along the depth (z)
  direction, sampled by nearest voxel at half the finest voxel pitch (inverse mapping, so a rotated grid leaves
  no holes); NaN where the line of sight misses the grid. A grid whose w axis is the wall normal (the live
  search grid) takes each column's maximum, drawn at the column's footprint (sampled 2 × 2).
* :func:`column_points`: the world position of each column's surface point (its depth from the depth map).
* :func:`depth_image`: those points drawn onto the raster, each column's footprint sampled 2 × 2 so that a
  rotated grid leaves no holes; where several fall on one pixel the one nearest the wall wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlos_lab.reconstruct.world_views import column_points as _figure_column_points

MM = 1e3
MAX_SLICES = 256          # depth samples per line of sight in a max projection through a tilted grid


@dataclass(frozen=True)
class WorldRaster:
    """A square-pixel raster in the world x–y plane: pixel (0, 0) centred at (x0_m, y0_m)."""

    x0_m: float
    y0_m: float
    pixel_m: float
    shape: tuple[int, int]          # (nx, ny)

    @property
    def x_m(self) -> np.ndarray:
        return self.x0_m + self.pixel_m * np.arange(self.shape[0])

    @property
    def y_m(self) -> np.ndarray:
        return self.y0_m + self.pixel_m * np.arange(self.shape[1])

    def rect_mm(self) -> tuple[float, float, float, float]:
        """(left, bottom, width, height) of the raster's outer edges in mm, for placing an image."""
        return ((self.x0_m - self.pixel_m / 2) * MM, (self.y0_m - self.pixel_m / 2) * MM,
                self.shape[0] * self.pixel_m * MM, self.shape[1] * self.pixel_m * MM)

    def index(self, xy_m: np.ndarray) -> np.ndarray:
        """Integer pixel indices (…, 2) of world points (…, 2+) m (may fall outside the raster)."""
        xy = np.asarray(xy_m, dtype=np.float64)[..., :2]
        return np.rint((xy - (self.x0_m, self.y0_m)) / self.pixel_m).astype(np.int64)


def world_raster(grid, pixel_m: float | None = None) -> WorldRaster:
    """The raster covering the x–y footprint of ``grid``'s box (pixel: the finer of the u, v pitches)."""
    pixel = float(pixel_m) if pixel_m is not None else float(min(grid.voxel_size[0], grid.voxel_size[1]))
    corners = grid.corners()
    lo, hi = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
    n = np.maximum(1, np.ceil((hi - lo) / pixel - 1e-9)).astype(int)
    centre = (lo + hi) / 2
    first = centre - (n - 1) / 2 * pixel
    return WorldRaster(float(first[0]), float(first[1]), pixel, (int(n[0]), int(n[1])))


def max_projection(volume: np.ndarray, grid, raster: WorldRaster) -> np.ndarray:
    """The maximum of ``volume`` (nu, nv, nw) along z for every raster pixel, (nx, ny); NaN off the grid."""
    vol = np.asarray(volume)
    if abs(abs(float(grid.axes[2, 2])) - 1.0) < 1e-9:
        # w along the wall normal (the live search grid, a wall-oriented fine grid): each column is one line of
        # sight, so its maximum is drawn where the column stands (footprint sampled 2 × 2, as the depth image)
        return _scatter(raster, grid, vol.max(axis=2), np.maximum, -np.inf)
    corners = grid.corners()
    z_lo, z_hi = float(corners[:, 2].min()), float(corners[:, 2].max())
    # finer than any voxel, so every voxel a line of sight crosses is seen (at most MAX_SLICES samples a line)
    dz = max(float(min(grid.voxel_size)) / 2, (z_hi - z_lo) / MAX_SLICES)
    zs = np.arange(z_lo + dz / 2, z_hi, dz)
    nx, ny = raster.shape
    # voxel index of (x, y, z) = base(x, y) + z · step: one affine map, evaluated slice block by slice block
    xx, yy = np.meshgrid(raster.x_m, raster.y_m, indexing="ij")
    base = grid.world_to_voxel(np.stack([xx, yy, np.zeros_like(xx)], axis=-1)).reshape(-1, 3)
    step = (grid.axes @ np.array([0.0, 0.0, 1.0])) / grid.voxel_size
    shape = np.asarray(grid.shape)
    flat = vol.reshape(-1)
    out = np.full(nx * ny, -np.inf)
    hit = np.zeros(nx * ny, dtype=bool)
    block = max(1, 2_000_000 // max(1, nx * ny))
    for k0 in range(0, len(zs), block):
        z = zs[k0:k0 + block]
        idx = np.rint(base[None, :, :] + z[:, None, None] * step).astype(np.int64)      # (nz, nx·ny, 3)
        ok = np.all((idx >= 0) & (idx < shape), axis=-1)
        lin = np.where(ok, (idx[..., 0] * shape[1] + idx[..., 1]) * shape[2] + idx[..., 2], 0)
        vals = np.where(ok, flat[lin].astype(np.float64), -np.inf)
        out = np.maximum(out, vals.max(axis=0))
        hit |= ok.any(axis=0)
    out[~hit] = np.nan
    return out.reshape(nx, ny)


def column_points(grid, depth_map: np.ndarray, *, offsets=((0.0, 0.0),)) -> tuple[np.ndarray, np.ndarray]:
    """World points (K, 3) m of the columns with a finite depth, and their depths (K,) m: the figures' own
    :func:`nlos_lab.reconstruct.world_views.column_points`, once per offset (voxels along u, v) so the
    points sample each column's footprint."""
    depth = np.asarray(depth_map, dtype=np.float64)
    pts, depths = [], []
    for offset in offsets:
        p, ab = _figure_column_points(depth, grid, offset)
        pts.append(p)
        depths.append(depth[ab[:, 0], ab[:, 1]])
    return np.concatenate(pts).reshape(-1, 3), np.concatenate(depths)


_QUARTERS = ((-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25))


def _scatter(raster: WorldRaster, grid, column_values: np.ndarray, combine, empty: float) -> np.ndarray:
    """Column values (nu, nv) drawn at their columns' x–y footprint (w along z), ``combine`` where they meet."""
    nu, nv = column_values.shape
    a, b = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    out = np.full(raster.shape, empty)
    vals = np.asarray(column_values, dtype=np.float64).reshape(-1)
    for du, dv in _QUARTERS:
        pts = grid.voxel_to_world(np.stack([a.reshape(-1) + du, b.reshape(-1) + dv, np.zeros(a.size)], axis=1))
        ij = raster.index(pts)
        ok = np.all((ij >= 0) & (ij < np.asarray(raster.shape)), axis=1)
        combine.at(out, (ij[ok, 0], ij[ok, 1]), vals[ok])
    out[out == empty] = np.nan
    return out


def depth_image(grid, depth_map: np.ndarray, raster: WorldRaster) -> np.ndarray:
    """The depth map (m) drawn in the world frame, (nx, ny); NaN where no column has a surface."""
    pts, depth = column_points(grid, depth_map, offsets=_QUARTERS)
    out = np.full(raster.shape, np.inf)
    if len(pts):
        ij = raster.index(pts)
        ok = np.all((ij >= 0) & (ij < np.asarray(raster.shape)), axis=1)
        np.minimum.at(out, (ij[ok, 0], ij[ok, 1]), depth[ok])
    out[~np.isfinite(out)] = np.nan
    return out


@dataclass(frozen=True)
class WorldViews:
    """What the reconstruction view draws: three images on one world raster."""

    raster: WorldRaster
    filtered_max: np.ndarray        # (nx, ny), filtered heatmap's maximum along depth
    confidence_max: np.ndarray      # (nx, ny), confidence's maximum along depth
    depth_m: np.ndarray             # (nx, ny) m from the wall, NaN where no surface
    points_m: np.ndarray            # (K, 3) m, one surface point per column with a surface


def world_views(grid, filtered: np.ndarray, confidence: np.ndarray, depth_map: np.ndarray) -> WorldViews:
    raster = world_raster(grid)
    pts, _ = column_points(grid, depth_map)
    return WorldViews(raster, max_projection(filtered, grid, raster), max_projection(confidence, grid, raster),
                      depth_image(grid, depth_map, raster), pts)
