"""Hidden scenes as surface samples: point, outward normal, area, albedo.

A scene is sampled only as finely as the light transport needs. The default sample spacing, 1 mm,
is about half the path-length spread of the paper's 15 ps FWHM time response (σ ≈ 1.9 mm of path),
so the discreteness of the samples is invisible after the time response. Samples that cannot see
any part of the relay wall (their tangent plane leaves all four wall corners behind) are dropped:
they contribute nothing to a third-bounce measurement.

Scenes made of several solids that can shadow each other (the mannequin) declare it with
``needs_occlusion`` and carry their solids as capsules (a segment swept by a sphere; a sphere is a
capsule of zero length), so the forward model can test shadowing against them. Flat scenes (patch,
letters, plane) do not pay for that test.

All coordinates are in the world frame of ARCHITECTURE.md (wall z = 0, hidden space z > 0), metres.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nlos_lab.errors import SceneError

DEFAULT_SPACING_M = 1.0e-3


@dataclass
class Scene:
    """Surface samples of a hidden scene.

    points (M, 3) m, normals (M, 3) unit, areas (M,) m², albedo (M,) in [0, 1].
    ``capsules`` (Q, 7): a_xyz, b_xyz, radius (m) of the solids, used only when ``needs_occlusion``;
    ``part`` (M,) index of the capsule each sample lies on (-1 for none).
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    albedo: np.ndarray
    needs_occlusion: bool = False
    capsules: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    part: np.ndarray | None = None
    description: str = ""

    def __post_init__(self):
        m = len(self.points)
        if m == 0:
            raise SceneError(f"scene {self.name!r} has no surface samples facing the wall")
        for key, shape in (("points", (m, 3)), ("normals", (m, 3)), ("areas", (m,)), ("albedo", (m,))):
            arr = np.asarray(getattr(self, key), dtype=np.float64)
            if arr.shape != shape:
                raise SceneError(f"scene {self.name!r}: {key} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise SceneError(f"scene {self.name!r}: {key} contains non-finite values")
            setattr(self, key, arr)
        if np.any(self.points[:, 2] <= 0):
            raise SceneError(f"scene {self.name!r}: every point must be in the hidden space (z > 0 m)")
        if np.any(self.areas < 0) or np.any((self.albedo < 0) | (self.albedo > 1)):
            raise SceneError(f"scene {self.name!r}: areas must be >= 0 and albedo within [0, 1]")
        if self.part is None:
            self.part = np.full(m, -1, dtype=np.int64)

    @property
    def n_samples(self) -> int:
        return len(self.points)

    @property
    def total_area_m2(self) -> float:
        return float(self.areas.sum())

    def centroid(self) -> np.ndarray:
        return (self.points * self.areas[:, None]).sum(axis=0) / self.areas.sum()

    def subset(self, keep: np.ndarray) -> Scene:
        return Scene(self.name, self.points[keep], self.normals[keep], self.areas[keep], self.albedo[keep],
                     self.needs_occlusion, self.capsules, self.part[keep], self.description)


# --- primitives -------------------------------------------------------------------------------------------

def _rect(centre, u, v, width_m: float, height_m: float, spacing_m: float):
    """Samples of a rectangle spanned by unit vectors u (width) and v (height); normal = v × u.

    With u = +x and v = +y the normal is -z: the face looks at the wall.
    """
    centre, u, v = (np.asarray(a, dtype=np.float64) for a in (centre, u, v))
    nu = max(1, math.ceil(width_m / spacing_m))
    nv = max(1, math.ceil(height_m / spacing_m))
    du, dv = width_m / nu, height_m / nv
    a = (np.arange(nu) + 0.5) * du - width_m / 2
    b = (np.arange(nv) + 0.5) * dv - height_m / 2
    aa, bb = np.meshgrid(a, b, indexing="ij")
    pts = centre + aa.reshape(-1, 1) * u + bb.reshape(-1, 1) * v
    normal = np.cross(v, u)
    normal /= np.linalg.norm(normal)
    return pts, np.tile(normal, (len(pts), 1)), np.full(len(pts), du * dv)


def _sphere_points(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (golden-angle spiral)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _capsule(a, b, radius_m: float, spacing_m: float):
    """Samples of a capsule's surface: a cylinder from a to b with hemispherical caps."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    axis = b - a
    length = float(np.linalg.norm(axis))
    pts, nrm, areas = [], [], []
    # caps: a whole sphere split by the plane through each end
    n_sph = max(8, math.ceil(4 * math.pi * radius_m**2 / spacing_m**2))
    dirs = _sphere_points(n_sph)
    area_each = 4 * math.pi * radius_m**2 / n_sph
    if length > 0:
        t = axis / length
        along = dirs @ t
        for end, keep in ((a, along <= 0), (b, along > 0)):
            pts.append(end + radius_m * dirs[keep])
            nrm.append(dirs[keep])
            areas.append(np.full(int(keep.sum()), area_each))
        # cylinder
        helper = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(t, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(t, e1)
        n_around = max(8, math.ceil(2 * math.pi * radius_m / spacing_m))
        n_along = max(1, math.ceil(length / spacing_m))
        ang = (np.arange(n_around) + 0.5) * 2 * math.pi / n_around
        s = (np.arange(n_along) + 0.5) / n_along
        ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
        cyl_n = np.tile(ring, (n_along, 1))
        cyl_p = a + np.repeat(s, n_around)[:, None] * axis + radius_m * cyl_n
        pts.append(cyl_p)
        nrm.append(cyl_n)
        areas.append(np.full(len(cyl_p), 2 * math.pi * radius_m * length / (n_around * n_along)))
    else:
        pts.append(a + radius_m * dirs)
        nrm.append(dirs)
        areas.append(np.full(n_sph, area_each))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(areas)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) from points p (M, 3) to the segment a-b."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(p)) if denom == 0 else np.clip((p - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def faces_wall(points: np.ndarray, normals: np.ndarray,
               wall_half_size_m=(0.125, 0.20)) -> np.ndarray:
    """True for samples whose front side sees at least one corner of the (convex, rectangular) wall."""
    hx, hy = wall_half_size_m
    corners = np.array([[sx * hx, sy * hy, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    facing = np.zeros(len(points), dtype=bool)
    for c in corners:
        facing |= np.einsum("ij,ij->i", c - points, normals) > 0
    return facing


def _finish(name, pts, nrm, areas, albedo=1.0, description="", capsules=None, part=None,
            needs_occlusion=False) -> Scene:
    keep = faces_wall(pts, nrm)
    caps = np.zeros((0, 7)) if capsules is None else np.asarray(capsules, dtype=np.float64)
    part_arr = np.full(len(pts), -1, dtype=np.int64) if part is None else np.asarray(part)
    return Scene(name, pts[keep], nrm[keep], areas[keep], np.full(int(keep.sum()), float(albedo)),
                 needs_occlusion, caps, part_arr[keep], description)


# --- the named scenes --------------------------------------------------------------------------------------

def patch(spacing_m: float = DEFAULT_SPACING_M, centre=(0.0, 0.0, 0.25), size_m: float = 0.02) -> Scene:
    """A 2 cm × 2 cm square facing the wall, 25 cm in front of it (the paper's Fig. 2)."""
    pts, nrm, areas = _rect(centre, (1, 0, 0), (0, 1, 0), size_m, size_m, spacing_m)
    return _finish("patch", pts, nrm, areas, description="2 cm x 2 cm square facing the wall at 25 cm")


LETTERS_HEIGHT_M = 0.082
LETTERS_STROKE_M = 0.015
LETTERS_T_WIDTH_M = 0.06
LETTERS_X_M = (-0.065, 0.0, 0.065)
LETTERS_DEPTH_M = (0.22, 0.24, 0.26)


def letters_iti(spacing_m: float = DEFAULT_SPACING_M, depths_m=LETTERS_DEPTH_M) -> Scene:
    """The letters I, T, I (8.2 cm high, strokes 1.5 cm wide) facing the wall at depths 22, 24, 26 cm.

    ``part`` tells the letters apart (0 = left I, 1 = T, 2 = right I).
    """
    h, s, tw = LETTERS_HEIGHT_M, LETTERS_STROKE_M, LETTERS_T_WIDTH_M
    pieces = []
    x0, x1, x2 = LETTERS_X_M
    pieces.append((0, (x0, 0.0), s, h))                     # I
    pieces.append((1, (x1, h / 2 - s / 2), tw, s))          # T bar
    pieces.append((1, (x1, -s / 2), s, h - s))              # T stem
    pieces.append((2, (x2, 0.0), s, h))                     # I
    pts, nrm, areas, part = [], [], [], []
    for letter, (cx, cy), w, hh in pieces:
        p, n, a = _rect((cx, cy, depths_m[letter]), (1, 0, 0), (0, 1, 0), w, hh, spacing_m)
        pts.append(p)
        nrm.append(n)
        areas.append(a)
        part.append(np.full(len(p), letter))
    return _finish("letters-iti", np.concatenate(pts), np.concatenate(nrm), np.concatenate(areas),
                   part=np.concatenate(part),
                   description="letters I, T, I, 8.2 cm high, at 22, 24 and 26 cm from the wall")


# Mannequin solids: (name, a, b, radius). Standing along y, facing the wall; the left leg and right arm
# are closer to the wall than the torso, the other leg and arm further away (the paper's Fig. 3e).
MANNEQUIN_PARTS = (
    ("head", (0.0, 0.075, 0.25), (0.0, 0.075, 0.25), 0.016),
    ("torso", (0.0, 0.005, 0.255), (0.0, 0.045, 0.255), 0.026),
    ("left_arm", (-0.035, 0.055, 0.235), (-0.055, 0.0, 0.225), 0.008),
    ("right_arm", (0.035, 0.055, 0.27), (0.055, 0.0, 0.28), 0.008),
    ("left_leg", (-0.013, -0.01, 0.24), (-0.02, -0.09, 0.225), 0.010),
    ("right_leg", (0.013, -0.01, 0.265), (0.02, -0.09, 0.28), 0.010),
)


def mannequin(spacing_m: float = 1.5e-3) -> Scene:
    """A ~20 cm tall figure of capsules about 25 cm from the wall, limbs at different depths.

    The default spacing is coarser than the flat scenes' (1.5 mm): curved solids spread each sample's
    return over a wider range of path lengths, and the figure has ~10× the area of the patch.
    Samples inside another solid are removed; shadowing between solids is computed (needs_occlusion).
    """
    pts, nrm, areas, part, caps = [], [], [], [], []
    for k, (_, a, b, r) in enumerate(MANNEQUIN_PARTS):
        p, n, ar = _capsule(a, b, r, spacing_m)
        pts.append(p)
        nrm.append(n)
        areas.append(ar)
        part.append(np.full(len(p), k))
        caps.append((*a, *b, r))
    pts, nrm, areas, part = map(np.concatenate, (pts, nrm, areas, part))
    caps = np.asarray(caps)
    inside = np.zeros(len(pts), dtype=bool)
    for k, c in enumerate(caps):
        d = point_segment_distance(pts, c[:3], c[3:6])
        inside |= (d < c[6] * (1 - 1e-9)) & (part != k)
    keep = ~inside
    return _finish("mannequin", pts[keep], nrm[keep], areas[keep], capsules=caps, part=part[keep],
                   needs_occlusion=True,
                   description="~20 cm figure of capsules at ~25 cm; left leg and right arm nearer the wall")


def plane(spacing_m: float = DEFAULT_SPACING_M, centre=(0.0, 0.0, 0.25), size_m: float = 0.10,
          tilt_deg: float = 30.0) -> Scene:
    """A 10 cm × 10 cm plane at 25 cm, tilted by ``tilt_deg`` about the vertical (y) axis."""
    t = math.radians(tilt_deg)
    u = (math.cos(t), 0.0, math.sin(t))
    pts, nrm, areas = _rect(centre, u, (0, 1, 0), size_m, size_m, spacing_m)
    return _finish("plane", pts, nrm, areas,
                   description=f"10 cm x 10 cm plane at 25 cm tilted {tilt_deg:g} deg about y")


def point(position=(0.0, 0.0, 0.25), normal=(0.0, 0.0, -1.0), area_m2: float = 1e-6) -> Scene:
    """A single small Lambertian sample: the analytic test case (one return per (L, w) pair)."""
    n = np.asarray(normal, dtype=np.float64)
    return Scene("point", np.asarray([position], dtype=np.float64), (n / np.linalg.norm(n))[None],
                 np.array([area_m2]), np.array([1.0]), description="a single small sample")


SCENES: dict[str, Callable[..., Scene]] = {
    "patch": patch,
    "letters-iti": letters_iti,
    "mannequin": mannequin,
    "plane": plane,
    "point": point,
}


def make_scene(name: str, **kwargs) -> Scene:
    """A named scene, or a triangle mesh when ``name`` is the path of an .obj or .ply file."""
    if name.lower().endswith((".obj", ".ply")):
        return load_mesh(name, **kwargs)
    try:
        factory = SCENES[name]
    except KeyError:
        raise SceneError(
            f"unknown scene {name!r}; known scenes: {', '.join(SCENES)} (or a path to an .obj/.ply mesh)"
        ) from None
    return factory(**kwargs)


def describe_scenes() -> list[tuple[str, str]]:
    return [(name, (factory.__doc__ or "").strip().splitlines()[0]) for name, factory in SCENES.items()]


# --- meshes ------------------------------------------------------------------------------------------------

def _read_obj(path: Path):
    verts, faces = [], []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) for p in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                for k in range(1, len(idx) - 1):      # fan triangulation of polygons
                    faces.append((idx[0], idx[k], idx[k + 1]))
        except (ValueError, IndexError) as err:
            raise SceneError(f"{path}: line {lineno} is not a valid OBJ vertex or face: {line.strip()!r}") from err
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def _read_ply(path: Path):
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise SceneError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body = data[data.index(b"\n", end) + 1:]
    fmt, elements = None, []
    for line in header:
        p = line.split()
        if not p:
            continue
        if p[0] == "format":
            fmt = p[1]
        elif p[0] == "element":
            elements.append([p[1], int(p[2]), []])
        elif p[0] == "property" and elements:
            elements[-1][2].append(p[1:])
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SceneError(f"{path}: unsupported PLY format {fmt!r}")
    verts = faces = None
    if fmt == "ascii":
        tokens = body.decode("ascii", errors="replace").split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = []
                for prop in props:
                    if prop[0] == "list":
                        n = int(tokens[pos])
                        row.append([int(t) for t in tokens[pos + 1: pos + 1 + n]])
                        pos += 1 + n
                    else:
                        row.append(float(tokens[pos]))
                        pos += 1
                rows.append(row)
            if name == "vertex":
                names = [pr[-1] for pr in props]
                verts = np.array([[r[names.index(c)] for c in "xyz"] for r in rows], dtype=np.float64)
            elif name == "face":
                faces = [r[0] for r in rows]
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for name, count, props in elements:
            if any(pr[0] == "list" for pr in props):
                lst = next(pr for pr in props if pr[0] == "list")
                ct, it = np.dtype(order + _PLY_TYPES[lst[1]]), np.dtype(order + _PLY_TYPES[lst[2]])
                rows = []
                for _ in range(count):
                    n = int(np.frombuffer(body, ct, 1, pos)[0])
                    pos += ct.itemsize
                    rows.append(np.frombuffer(body, it, n, pos).tolist())
                    pos += n * it.itemsize
                if name == "face":
                    faces = rows
            else:
                dt = np.dtype([(pr[1], order + _PLY_TYPES[pr[0]]) for pr in props])
                arr = np.frombuffer(body, dt, count, pos)
                pos += count * dt.itemsize
                if name == "vertex":
                    verts = np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
    if verts is None or faces is None:
        raise SceneError(f"{path}: PLY file needs 'vertex' (x, y, z) and 'face' elements")
    tris = [(f[0], f[k], f[k + 1]) for f in faces for k in range(1, len(f) - 1)]
    return verts, np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def load_mesh(path, spacing_m: float = DEFAULT_SPACING_M, albedo: float = 1.0, two_sided: bool = False,
              name: str | None = None) -> Scene:
    """A triangle mesh (OBJ or PLY, coordinates in metres, world frame) as area-weighted samples.

    Each triangle is split into k² congruent sub-triangles (k chosen so each has at most
    ``spacing_m``² of area) and sampled at their centroids, weighted by their area. Normals follow the
    counter-clockwise winding; ``two_sided`` turns every face towards the wall instead.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"mesh file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        verts, tris = _read_obj(path)
    elif suffix == ".ply":
        verts, tris = _read_ply(path)
    else:
        raise SceneError(f"mesh file {str(path)!r}: unsupported extension {suffix!r} (use .obj or .ply)")
    if len(tris) == 0:
        raise SceneError(f"mesh file {str(path)!r} has no faces")
    if tris.min() < 0 or tris.max() >= len(verts):
        raise SceneError(f"mesh file {str(path)!r}: a face refers to a vertex that does not exist")
    if not np.all(np.isfinite(verts)):
        raise SceneError(f"mesh file {str(path)!r}: non-finite vertex coordinates")
    return mesh_samples(verts, tris, spacing_m=spacing_m, albedo=albedo, two_sided=two_sided,
                        name=name or path.stem)


def mesh_samples(verts: np.ndarray, tris: np.ndarray, spacing_m: float = DEFAULT_SPACING_M,
                 albedo: float = 1.0, two_sided: bool = False, name: str = "mesh") -> Scene:
    """Area-weighted samples of triangles ``tris`` (F, 3) over vertices ``verts`` (V, 3), metres."""
    if not (spacing_m > 0):
        raise SceneError(f"sample spacing must be positive (m), got {spacing_m}")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    good = area > 0
    a, b, c, cross, area = a[good], b[good], c[good], cross[good], area[good]
    normal = cross / (2 * area[:, None])
    k_all = np.maximum(1, np.ceil(np.sqrt(area / spacing_m**2))).astype(np.int64)
    pts, nrm, areas = [], [], []
    for k in np.unique(k_all):
        sel = k_all == k
        # barycentric centroids of the k² sub-triangles: upward (i, j) and downward ones
        bary = []
        for i in range(k):
            for j in range(k - i):
                bary.append(((i + 1 / 3) / k, (j + 1 / 3) / k))
                if i + j < k - 1:
                    bary.append(((i + 2 / 3) / k, (j + 2 / 3) / k))
        bary = np.asarray(bary)
        u, v = bary[:, 0], bary[:, 1]
        p = (a[sel, None, :] + u[None, :, None] * (b[sel] - a[sel])[:, None, :]
             + v[None, :, None] * (c[sel] - a[sel])[:, None, :])
        pts.append(p.reshape(-1, 3))
        nrm.append(np.repeat(normal[sel], len(bary), axis=0))
        areas.append(np.repeat(area[sel] / (k * k), len(bary)))
    pts, nrm, areas = map(np.concatenate, (pts, nrm, areas))
    if two_sided:
        flip = nrm[:, 2] > 0
        nrm[flip] *= -1
    return _finish(name, pts, nrm, areas, albedo=albedo, description=f"triangle mesh, {len(tris)} faces")
