"""The voxel grid: an oriented box of voxels in the world frame.

A grid is given by

* ``origin`` (3,) m: the world position of the *centre* of voxel (0, 0, 0);
* ``axes`` (3, 3): rows are the unit vectors u, v, w (orthonormal); w faces away from the wall;
* ``voxel_size`` (3,) m: the voxel pitch along u, v and w;
* ``shape`` (nu, nv, nw): the number of voxels along each axis.

The centre of voxel (a, b, c) is ``origin + a·du·u + b·dv·v + c·dw·w``. Fractional voxel indices
are allowed everywhere (a surface point refined to sub-voxel depth has a fractional c).
Arrays on the grid are indexed ``[a, b, c]`` (C order, w fastest), so a column along w is
``array[a, b, :]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError

_ORTHO_TOL = 1e-6


def _finite_vec3(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == ():
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise InvalidParameterError(f"{name} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidParameterError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def check_voxel_size(value) -> np.ndarray:
    """A voxel size (scalar or per axis, m) as a (3,) array; raises unless every entry is finite and > 0."""
    arr = _finite_vec3("voxel_size", value)
    if np.any(arr <= 0):
        raise InvalidParameterError(
            f"voxel size must be positive along every axis (m), got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class VoxelGrid:
    """An oriented box of ``shape`` voxels; see the module docstring for the conventions."""

    origin: np.ndarray
    axes: np.ndarray
    voxel_size: np.ndarray
    shape: tuple[int, int, int]

    def __post_init__(self):
        object.__setattr__(self, "origin", _finite_vec3("grid origin", self.origin))
        axes = np.asarray(self.axes, dtype=np.float64)
        if axes.shape != (3, 3) or not np.all(np.isfinite(axes)):
            raise InvalidParameterError(f"grid axes must be a finite (3, 3) array, got shape {axes.shape}")
        if not np.allclose(axes @ axes.T, np.eye(3), atol=_ORTHO_TOL):
            raise InvalidParameterError("grid axes must be orthonormal rows u, v, w")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "voxel_size", check_voxel_size(self.voxel_size))
        shape = tuple(self.shape)
        if len(shape) != 3 or any(int(n) != n or n < 1 for n in shape):
            raise InvalidParameterError(
                f"grid shape must be three positive integers (an empty box has no voxels), got {shape}")
        object.__setattr__(self, "shape", tuple(int(n) for n in shape))

    # construction --------------------------------------------------------------------------------
    @classmethod
    def from_extent(cls, axes, lo_uvw, hi_uvw, voxel_size) -> VoxelGrid:
        """The grid covering the box ``lo_uvw ≤ (p·u, p·v, p·w) ≤ hi_uvw`` (coordinates along the axes, m).

        The number of voxels along each axis is ``ceil(extent / voxel_size)`` (at least 1) and the grid
        is centred on the box, so it covers the box completely.
        """
        axes = np.asarray(axes, dtype=np.float64)
        lo = _finite_vec3("box lower corner", lo_uvw)
        hi = _finite_vec3("box upper corner", hi_uvw)
        size = check_voxel_size(voxel_size)
        extent = hi - lo
        if np.any(extent <= 0):
            bad = int(np.argmax(extent <= 0))
            raise InvalidParameterError(
                f"empty box: along axis {'uvw'[bad]} the upper bound {hi[bad]:.6g} m is not above the lower "
                f"bound {lo[bad]:.6g} m")
        shape = np.maximum(1, np.ceil(extent / size - 1e-9)).astype(int)
        centre = (lo + hi) / 2
        first = centre - (shape - 1) / 2 * size          # coordinates of voxel 0's centre along u, v, w
        origin = axes.T @ first
        return cls(origin=origin, axes=axes, voxel_size=size, shape=tuple(int(n) for n in shape))

    @classmethod
    def from_world_box(cls, lo_xyz, hi_xyz, voxel_size, axes=None) -> VoxelGrid:
        """The grid (along ``axes``, default world x, y, z) covering the world box ``lo_xyz``–``hi_xyz``."""
        lo = _finite_vec3("box lower corner", lo_xyz)
        hi = _finite_vec3("box upper corner", hi_xyz)
        if np.any(hi - lo <= 0):
            bad = int(np.argmax(hi - lo <= 0))
            raise InvalidParameterError(
                f"empty box: along {'xyz'[bad]} the upper bound {hi[bad]:.6g} m is not above the lower "
                f"bound {lo[bad]:.6g} m")
        axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        coords = corners @ axes.T
        return cls.from_extent(axes, coords.min(axis=0), coords.max(axis=0), voxel_size)

    # sizes ----------------------------------------------------------------------------------------
    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def extent_m(self) -> np.ndarray:
        """Edge lengths of the box the voxels cover, (3,) m."""
        return np.asarray(self.shape) * self.voxel_size

    @property
    def half_diagonal_m(self) -> float:
        """Half the space diagonal of one voxel (m): every point of a voxel is this close to its centre."""
        return 0.5 * float(np.linalg.norm(self.voxel_size))

    # transforms -----------------------------------------------------------------------------------
    def voxel_to_world(self, index) -> np.ndarray:
        """World positions (…, 3) m of (fractional) voxel indices (…, 3)."""
        idx = np.asarray(index, dtype=np.float64)
        return self.origin + (idx * self.voxel_size) @ self.axes

    def world_to_voxel(self, points) -> np.ndarray:
        """Fractional voxel indices (…, 3) of world points (…, 3) m; integers are voxel centres."""
        pts = np.asarray(points, dtype=np.float64)
        return ((pts - self.origin) @ self.axes.T) / self.voxel_size

    def centres(self) -> np.ndarray:
        """World positions of every voxel centre, (nu, nv, nw, 3) m."""
        idx = np.stack(np.meshgrid(*(np.arange(n) for n in self.shape), indexing="ij"), axis=-1)
        return self.voxel_to_world(idx)

    def corners(self) -> np.ndarray:
        """The 8 corners of the box the voxels cover, (8, 3) m."""
        lo = -0.5 * np.ones(3)
        hi = np.asarray(self.shape) - 0.5
        idx = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        return self.voxel_to_world(idx)

    def check_facing(self, wall_normal) -> None:
        """Raise unless the w axis points away from the wall (w · normal > 0)."""
        n = np.asarray(wall_normal, dtype=np.float64)
        if float(self.axes[2] @ n) <= 0:
            raise InvalidParameterError("the grid's w axis must face away from the wall (w · wall_normal > 0)")

    # (de)serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"origin_m": self.origin.tolist(), "axes": self.axes.tolist(),
                "voxel_size_m": self.voxel_size.tolist(), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> VoxelGrid:
        return cls(origin=d["origin_m"], axes=d["axes"], voxel_size=d["voxel_size_m"], shape=tuple(d["shape"]))


def wall_frame(wall_normal) -> np.ndarray:
    """Axes (rows u, v, w) aligned with the wall: w = the wall normal, u as close to world x as possible.

    For the standard world frame (normal +z) this is the identity.
    """
    w = np.asarray(wall_normal, dtype=np.float64)
    w = w / np.linalg.norm(w)
    ref = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - (ref @ w) * w
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return np.stack([u, v, w])


def voxel_count_for(extent_m, voxel_size) -> int:
    """Number of voxels a box of ``extent_m`` (3,) m needs at ``voxel_size``."""
    size = check_voxel_size(voxel_size)
    return int(math.prod(max(1, math.ceil(e / s - 1e-9)) for e, s in zip(extent_m, size, strict=True)))
