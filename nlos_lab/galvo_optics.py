"""Geometry of the GD-2 two-mirror galvo scanner: command codes <-> beam <-> wall point.

The model (SI units: metres, radians; volts and degrees only where the manual states them):

* DAC codes are integers in [-32768, 32767]; a code is ``code * 10 / 32768`` volts.
* A mirror turns mechanically by ``theta = V / volts_per_degree`` degrees; the reflected beam turns by
  ``2 * theta`` (optical angle ``phi``).
* The beam hits the X mirror first, then the Y mirror a distance ``e`` (``mirror_separation_m``)
  further along. In the *scanner frame* the Y mirror's rotation axis is the x axis through the origin,
  the X mirror's pivot sits at ``(0, 0, e)`` (unfolded), and with both codes at zero the beam leaves
  along ``-z``. For optical angles ``phi_x``, ``phi_y`` the beam leaves the Y mirror at
  ``o = (e tan phi_x, 0, 0)`` with direction ``u = (sin phi_x, cos phi_x sin phi_y, -cos phi_x cos phi_y)``.
  This gives the classic pincushion: on a plane at distance d, ``y = d tan phi_y`` and
  ``x = (sqrt(d^2 + y^2) + e) tan phi_x``.
* The scanner's *pose* maps scanner to world frame: ``world = R @ local + position_m`` with ``R`` the
  rotation of ``orientation_rotvec`` (a rotation vector in radians). The world frame is the one of
  ARCHITECTURE.md: the relay wall is the plane z = 0 and the scanner sits at z > 0. With the identity
  orientation a scanner at z > 0 shoots straight at the wall, +x codes move the spot towards +x and
  +y codes towards +y.

The inverse (which codes light a given wall point) is closed form: bring the point into the scanner
frame, ``phi_y = atan2(p_y, -p_z)`` and ``phi_x = atan2(p_x, e + hypot(p_y, p_z))``, then round to the
nearest code (one code moves the spot by about 0.013 mm at 0.6 m with 0.5 V/deg).
:func:`fit_calibration` fits the pose (and optionally ``e`` and the V/deg scale) to measured
(codes, wall spot) pairs with :func:`scipy.optimize.least_squares`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from nlos_lab.errors import GeometryError, InvalidParameterError, LimitError

CODE_MIN = -32768
CODE_MAX = 32767
VOLTS_PER_CODE = 10.0 / 32768.0
"""Volts per DAC code (the manual: code x 10/32768 V)."""

DEFAULT_VOLTS_PER_DEGREE = 0.5
DEFAULT_MIRROR_SEPARATION_M = 0.010
WALL_PLANE_TOLERANCE_M = 1e-6
"""How far from z = 0 a point may be and still count as a point on the wall."""

FREE_PARAMETERS = ("position", "orientation", "mirror_separation", "volts_per_degree")


def _vec3(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} must be a finite 3-vector, got {np.asarray(value).tolist()!r}")
    return arr


def look_at_rotvec(position_m, target_m) -> np.ndarray:
    """Rotation vector of a scanner at ``position_m`` whose zero-code beam hits ``target_m``.

    The scanner's y axis is kept in the plane spanned by world +y and the beam, so +y codes still move
    the spot upwards (towards +y) on the wall.
    """
    pos = _vec3("position_m", position_m)
    tgt = _vec3("target_m", target_m)
    beam = tgt - pos
    norm = float(np.linalg.norm(beam))
    if norm == 0.0:
        raise GeometryError("the scanner cannot aim at its own position")
    z_axis = -beam / norm  # the beam leaves along -z of the scanner frame
    y_axis = np.array([0.0, 1.0, 0.0]) - z_axis * z_axis[1]
    if np.linalg.norm(y_axis) < 1e-9:
        raise GeometryError("a scanner aiming straight along the world y axis has no defined 'up'")
    y_axis /= np.linalg.norm(y_axis)
    x_axis = np.cross(y_axis, z_axis)
    return Rotation.from_matrix(np.column_stack([x_axis, y_axis, z_axis])).as_rotvec()


@dataclass(frozen=True)
class GalvoOptics:
    """Pose and optics of a two-mirror galvo scanner (see the module docstring for the model).

    Attributes:
        position_m: (3,) world position of the Y mirror's pivot, where the beam leaves the scanner.
        orientation_rotvec: (3,) rotation vector (rad) from scanner frame to world frame.
        mirror_separation_m: ``e``, the distance from the X mirror to the Y mirror along the beam.
        volts_per_degree: the servo drivers' scale (the board's ``VPD?``), V per mechanical degree.
    """

    position_m: np.ndarray
    orientation_rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mirror_separation_m: float = DEFAULT_MIRROR_SEPARATION_M
    volts_per_degree: float = DEFAULT_VOLTS_PER_DEGREE

    def __post_init__(self):
        pos = _vec3("position_m", self.position_m)
        if pos[2] <= 0:
            raise GeometryError(
                f"the scanner must sit in front of the wall (z > 0), got position {pos.tolist()}")
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "orientation_rotvec", _vec3("orientation_rotvec", self.orientation_rotvec))
        e = float(self.mirror_separation_m)
        if not (math.isfinite(e) and 0.0 <= e < 0.1):
            raise GeometryError(f"mirror_separation_m must be in [0, 0.1) m, got {self.mirror_separation_m}")
        object.__setattr__(self, "mirror_separation_m", e)
        vpd = float(self.volts_per_degree)
        if not (math.isfinite(vpd) and vpd > 0):
            raise InvalidParameterError(
                f"volts_per_degree must be a positive number, got {self.volts_per_degree}")
        object.__setattr__(self, "volts_per_degree", vpd)

    @property
    def rotation_matrix(self) -> np.ndarray:
        return Rotation.from_rotvec(self.orientation_rotvec).as_matrix()

    # codes <-> optical angles ------------------------------------------------------------------------
    def optical_angles_rad(self, codes) -> np.ndarray:
        """Optical deflection angles (phi_x, phi_y) in radians for codes (..., 2): 2 * V / VPD degrees."""
        volts = np.asarray(codes, dtype=np.float64) * VOLTS_PER_CODE
        return np.deg2rad(2.0 * volts / self.volts_per_degree)

    def codes_of_angles(self, optical_angles_rad) -> np.ndarray:
        """Float codes for optical angles (..., 2) in radians (the inverse of :meth:`optical_angles_rad`)."""
        mech_deg = np.rad2deg(np.asarray(optical_angles_rad, dtype=np.float64)) / 2.0
        return mech_deg * self.volts_per_degree / VOLTS_PER_CODE

    # forward -----------------------------------------------------------------------------------------
    def beam(self, codes) -> tuple[np.ndarray, np.ndarray]:
        """The beam leaving the scanner for codes (..., 2): (origin (..., 3) m, unit direction (..., 3))."""
        phi = self.optical_angles_rad(codes)
        px, py = phi[..., 0], phi[..., 1]
        e = self.mirror_separation_m
        origin = np.stack([e * np.tan(px), np.zeros_like(px), np.zeros_like(px)], axis=-1)
        direction = np.stack([np.sin(px), np.cos(px) * np.sin(py), -np.cos(px) * np.cos(py)], axis=-1)
        rot = self.rotation_matrix
        return origin @ rot.T + self.position_m, direction @ rot.T

    def wall_points_or_nan(self, codes) -> np.ndarray:
        """Wall points (..., 3) m hit by codes (..., 2); rows whose beam misses the wall are NaN."""
        origin, direction = self.beam(codes)
        dz = direction[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dz < 0, -origin[..., 2] / dz, np.nan)
        t = np.where(t > 0, t, np.nan)
        hit = origin + t[..., None] * direction
        hit[..., 2] = np.where(np.isnan(t), np.nan, 0.0)
        return hit

    def wall_point(self, codes) -> np.ndarray:
        """The wall point (3,) or points (n, 3), in metres, that codes (2,) or (n, 2) light.

        Raises GeometryError when a beam does not reach the wall (it points away from it).
        """
        arr = np.asarray(codes)
        if arr.shape[-1:] != (2,) or arr.ndim > 2:
            raise InvalidParameterError(f"codes must have shape (2,) or (n, 2), got {arr.shape}")
        hit = self.wall_points_or_nan(arr)
        bad = np.isnan(hit[..., 0])
        if np.any(bad):
            first = arr.reshape(-1, 2)[int(np.argmax(bad.reshape(-1)))]
            raise GeometryError(f"the beam for codes {first.tolist()} does not reach the wall plane z = 0")
        return hit

    # inverse -----------------------------------------------------------------------------------------
    def float_codes_for(self, wall_points_m) -> np.ndarray:
        """Exact (non-integer) codes (..., 2) whose beam passes through the given points (..., 3)."""
        pts = np.asarray(wall_points_m, dtype=np.float64)
        local = (pts - self.position_m) @ self.rotation_matrix  # R^T (p - T), row-wise
        px, py, pz = local[..., 0], local[..., 1], local[..., 2]
        if np.any(pz >= 0):
            raise GeometryError("a wall point lies behind the scanner (the beam cannot reach it)")
        phi_y = np.arctan2(py, -pz)
        phi_x = np.arctan2(px, self.mirror_separation_m + np.hypot(py, pz))
        return self.codes_of_angles(np.stack([phi_x, phi_y], axis=-1))

    def codes_for(self, wall_point_m) -> tuple[int, int]:
        """The integer codes (x, y) whose beam lands nearest to ``wall_point_m`` (3,) m on the wall.

        Raises InvalidParameterError for a point off the wall plane and LimitError when the point needs
        codes outside the DAC's range [-32768, 32767].
        """
        pt = _vec3("wall_point_m", wall_point_m)
        if abs(pt[2]) > WALL_PLANE_TOLERANCE_M:
            raise InvalidParameterError(
                f"wall point {pt.tolist()} is not on the wall plane z = 0 "
                f"(|z| must be <= {WALL_PLANE_TOLERANCE_M} m)")
        exact = self.float_codes_for(pt)
        base = np.floor(exact)
        best, best_err = None, math.inf
        for dx in (0.0, 1.0):  # the nearest wall spot is one of the four surrounding integer codes
            for dy in (0.0, 1.0):
                cand = base + (dx, dy)
                if np.any(cand < CODE_MIN) or np.any(cand > CODE_MAX):
                    continue
                hit = self.wall_points_or_nan(cand)
                err = float(np.hypot(hit[0] - pt[0], hit[1] - pt[1]))
                if err < best_err:
                    best, best_err = cand, err
        if best is None:
            raise LimitError(
                f"wall point {pt.tolist()} m needs codes {np.round(exact).astype(int).tolist()}, outside the "
                f"DAC range [{CODE_MIN}, {CODE_MAX}]", code=None)
        return int(best[0]), int(best[1])


def default_optics(volts_per_degree: float = DEFAULT_VOLTS_PER_DEGREE, position_m=None, aim_m=(0.0, 0.0, 0.0),
                   mirror_separation_m: float = DEFAULT_MIRROR_SEPARATION_M) -> GalvoOptics:
    """The nominal scanner: at the laser origin of ``default_setup()`` (unless given), aimed at ``aim_m``."""
    from nlos_lab.geometry import DEFAULT_LASER_ORIGIN_M

    pos = np.array(DEFAULT_LASER_ORIGIN_M if position_m is None else position_m, dtype=np.float64)
    return GalvoOptics(position_m=pos, orientation_rotvec=look_at_rotvec(pos, aim_m),
                       mirror_separation_m=mirror_separation_m, volts_per_degree=volts_per_degree)


# calibration fit -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationFit:
    """The result of :func:`fit_calibration`.

    ``parameter_std`` holds the one-sigma uncertainty of each free parameter (same order as
    ``parameter_names``), estimated from the Jacobian and the residual scatter.
    """

    optics: GalvoOptics
    residuals_m: np.ndarray
    rms_m: float
    max_m: float
    parameter_names: tuple[str, ...]
    parameter_values: np.ndarray
    parameter_std: np.ndarray


def _names(free: tuple[str, ...]) -> tuple[str, ...]:
    names: list[str] = []
    for item in free:
        if item == "position":
            names += ["position_x_m", "position_y_m", "position_z_m"]
        elif item == "orientation":
            names += ["rotvec_x", "rotvec_y", "rotvec_z"]
        elif item == "mirror_separation":
            names.append("mirror_separation_m")
        elif item == "volts_per_degree":
            names.append("volts_per_degree")
    return tuple(names)


def _pack(optics: GalvoOptics, free: tuple[str, ...]) -> np.ndarray:
    parts = []
    for item in free:
        if item == "position":
            parts.append(optics.position_m)
        elif item == "orientation":
            parts.append(optics.orientation_rotvec)
        elif item == "mirror_separation":
            parts.append([optics.mirror_separation_m])
        elif item == "volts_per_degree":
            parts.append([optics.volts_per_degree])
    return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])


def _unpack(vector: np.ndarray, base: GalvoOptics, free: tuple[str, ...]) -> dict:
    values = {"position_m": base.position_m, "orientation_rotvec": base.orientation_rotvec,
              "mirror_separation_m": base.mirror_separation_m, "volts_per_degree": base.volts_per_degree}
    i = 0
    for item in free:
        if item == "position":
            values["position_m"] = vector[i:i + 3]
            i += 3
        elif item == "orientation":
            values["orientation_rotvec"] = vector[i:i + 3]
            i += 3
        elif item == "mirror_separation":
            values["mirror_separation_m"] = float(vector[i])
            i += 1
        elif item == "volts_per_degree":
            values["volts_per_degree"] = float(vector[i])
            i += 1
    return values


def fit_calibration(codes, wall_points_m, initial: GalvoOptics,
                    free: tuple[str, ...] = ("position", "orientation", "mirror_separation"),
                    ) -> CalibrationFit:
    """Fit the scanner model to measured wall spots.

    Args:
        codes: (n, 2) integer codes that were commanded.
        wall_points_m: (n, 3) measured wall spots (z = 0) in metres.
        initial: the starting model (e.g. :func:`default_optics` with the board's VPD); parameters not
            named in ``free`` are kept from it.
        free: which parameters to fit, from ``FREE_PARAMETERS``. The default leaves the V/deg scale at
            the board's value: with it free, ``e`` and the x scale are nearly degenerate.

    The fit minimises the in-plane distances between predicted and measured spots.
    """
    free = tuple(free)
    unknown = [f for f in free if f not in FREE_PARAMETERS]
    if unknown or not free or len(set(free)) != len(free):
        raise InvalidParameterError(f"free must be distinct names from {FREE_PARAMETERS}, got {free}")
    c = np.asarray(codes)
    w = np.asarray(wall_points_m, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise InvalidParameterError(f"codes must be (n, 2), got shape {c.shape}")
    if w.shape != (c.shape[0], 3):
        raise InvalidParameterError(f"wall_points_m must be ({c.shape[0]}, 3) to match codes, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise InvalidParameterError("wall_points_m must be finite")
    if np.any(np.abs(w[:, 2]) > 1e-3):
        raise InvalidParameterError("measured wall spots must lie on the wall plane z = 0 (|z| <= 1 mm)")
    if np.any(c < CODE_MIN) or np.any(c > CODE_MAX):
        raise InvalidParameterError(f"codes must lie in [{CODE_MIN}, {CODE_MAX}]")
    names = _names(free)
    if 2 * c.shape[0] < len(names) + 4:
        raise InvalidParameterError(
            f"need at least {(len(names) + 5) // 2} measured spots to fit {len(names)} parameters, "
            f"got {c.shape[0]}")
    c = c.astype(np.float64)

    def model(vector):
        try:
            optics = GalvoOptics(**_unpack(vector, initial, free))
        except (GeometryError, InvalidParameterError):
            return None
        return optics.wall_points_or_nan(c)

    def residuals(vector):
        hit = model(vector)
        if hit is None:
            return np.full(2 * c.shape[0], 1e3)
        res = (hit[:, :2] - w[:, :2]).ravel()
        return np.where(np.isfinite(res), res, 1e3)

    x0 = _pack(initial, free)
    sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    fitted = GalvoOptics(**_unpack(sol.x, initial, free))
    res = sol.fun.reshape(-1, 2)
    dist = np.hypot(res[:, 0], res[:, 1])
    dof = max(1, sol.fun.size - sol.x.size)
    sigma2 = float(sol.fun @ sol.fun) / dof
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(sol.x.size, np.nan)
    return CalibrationFit(optics=fitted, residuals_m=dist, rms_m=float(np.sqrt(np.mean(dist ** 2))),
                          max_m=float(dist.max()), parameter_names=names, parameter_values=sol.x.copy(),
                          parameter_std=std)
