"""What the reconstruction view draws, in the world frame (numpy only, no Qt).

The pictures themselves are the figures' (:mod:`nlos_lab.reconstruct.world_views`): the depth image is
:func:`~nlos_lab.reconstruct.world_views.depth_image` at its own default pitch, so the window and ``nlos-lab plot``
show the same depth image of one reconstruction; the intensity, the confidence and the signed filtered heatmap
are :func:`~nlos_lab.reconstruct.world_views.intensity_projections` and
:func:`~nlos_lab.reconstruct.world_views.max_projections` seen from the wall ("xy"). Only the display choices
live here: how finely the volumes are resampled (they are drawn on the GUI thread) and how a
:class:`~nlos_lab.reconstruct.world_views.WorldImage` (``data[row along y, column along x]``) becomes
pyqtgraph's column-major ``image[ix, iy]`` on axes in mm.
"""

from __future__ import annotations

import numpy as np

from nlos_lab.reconstruct.world_views import WorldImage, depth_image, intensity_projections, max_projections

MM = 1e3
#: each volume view is resampled onto at most this many world voxels
MAX_VIEW_VOXELS = 500_000
#: the views, in the order of the reconstruction view's View box
VIEWS = ("intensity", "depth", "confidence", "filtered")


def volume_pitch_m(grid) -> float | None:
    """The resampling pitch of the volume views: a grid on the world axes (the live search grid) is sampled at
    its own voxel centres, which is exact; any other at the figures' default (None: half the finest voxel)."""
    on_world_axes = bool(np.allclose(np.abs(grid.axes), np.round(np.abs(grid.axes))))
    return float(min(grid.voxel_size)) if on_world_axes else None


def view_images(grid, filtered: np.ndarray, confidence: np.ndarray, depth_map: np.ndarray,
                max_voxels: int = MAX_VIEW_VOXELS) -> dict[str, WorldImage]:
    """The four pictures of a reconstruction as seen from the wall, keyed by :data:`VIEWS`; values as the
    figures give them (intensity relative, confidence and filtered in their own units, depth in m)."""
    pitch = volume_pitch_m(grid)
    return {"intensity": intensity_projections(filtered, grid, pitch, max_voxels)["xy"],
            "depth": depth_image(depth_map, grid),
            "confidence": max_projections(confidence, grid, pitch, max_voxels)["xy"],
            "filtered": max_projections(filtered, grid, pitch, max_voxels)["xy"]}


def plot_array(image: WorldImage, scale: float = 1.0) -> np.ndarray:
    """``image``'s values times ``scale`` as pyqtgraph's column-major ``array[ix, iy]`` (x first, y up)."""
    return (np.asarray(image.data, dtype=np.float64) * scale).T


def rect_mm(image: WorldImage) -> tuple[float, float, float, float]:
    """(left, bottom, width, height) of ``image``'s outer pixel edges in mm, for placing it on the plot."""
    h0, h1, v0, v1 = (float(e) * MM for e in image.extent_m)
    return h0, v0, h1 - h0, v1 - v0
