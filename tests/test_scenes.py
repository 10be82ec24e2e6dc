"""Hidden scenes: sizes, depths and mesh sampling match what each scene claims to be."""

import struct

import numpy as np
import pytest

from nlos_lab.errors import SceneError
from nlos_lab.scenes import MANNEQUIN_PARTS, load_mesh, make_scene, mesh_samples


def test_patch_is_a_2cm_square_facing_the_wall_at_25cm():
    s = make_scene("patch")
    assert s.total_area_m2 == pytest.approx(4e-4, rel=1e-9)
    assert np.allclose(s.points[:, 2], 0.25)
    assert np.allclose(s.normals, [0, 0, -1])
    assert np.ptp(s.points[:, 0]) == pytest.approx(0.019, abs=1e-9)   # sample centres 1 mm apart
    assert not s.needs_occlusion


def test_letters_are_8_2cm_high_at_three_depths_between_22_and_26cm():
    s = make_scene("letters-iti")
    depths = [np.unique(s.points[s.part == k, 2]) for k in range(3)]
    assert [d.tolist() for d in depths] == [[0.22], [0.24], [0.26]]
    for k in range(3):
        y = s.points[s.part == k, 1]
        assert np.ptp(y) + 1e-3 == pytest.approx(0.082, abs=1e-3)
    i_width = np.ptp(s.points[s.part == 0, 0]) + 1e-3
    assert i_width == pytest.approx(0.015, abs=1e-3)
    t_width = np.ptp(s.points[s.part == 1, 0]) + 1e-3
    assert t_width > 2 * i_width                                      # the T's bar is wider than an I


def test_mannequin_is_20cm_tall_at_25cm_with_limbs_at_different_depths():
    s = make_scene("mannequin")
    assert s.needs_occlusion and len(s.capsules) == len(MANNEQUIN_PARTS)
    assert 0.17 < np.ptp(s.points[:, 1]) < 0.23
    assert 0.22 < s.centroid()[2] < 0.28
    names = [p[0] for p in MANNEQUIN_PARTS]
    depth = {n: s.points[s.part == k, 2].mean() for k, n in enumerate(names)}
    assert depth["left_leg"] < depth["torso"] - 0.01 < depth["right_leg"] - 0.02
    assert depth["left_arm"] < depth["torso"] - 0.01 < depth["right_arm"] - 0.02
    # every sample's front side sees the wall (the rest was never built)
    assert np.all(s.normals[:, 2] < 1.0)


def test_plane_is_tilted():
    s = make_scene("plane", tilt_deg=30.0)
    slope = np.polyfit(s.points[:, 0], s.points[:, 2], 1)[0]
    assert slope == pytest.approx(np.tan(np.radians(30.0)), rel=1e-9)


def test_unknown_scene_lists_the_known_ones():
    with pytest.raises(SceneError, match="known scenes: patch, letters-iti"):
        make_scene("teapot")


def _square_mesh():
    # a 4 cm x 4 cm square at z = 0.3, two triangles wound so the normal faces the wall (-z)
    v = np.array([[-0.02, -0.02, 0.3], [0.02, -0.02, 0.3], [0.02, 0.02, 0.3], [-0.02, 0.02, 0.3]])
    f = np.array([[0, 2, 1], [0, 3, 2]])
    return v, f


def test_mesh_samples_are_area_weighted_and_conserve_area():
    v, f = _square_mesh()
    s = mesh_samples(v, f, spacing_m=2e-3)
    assert s.total_area_m2 == pytest.approx(16e-4, rel=1e-12)
    assert np.allclose(s.normals, [0, 0, -1])
    assert np.allclose(s.centroid(), [0, 0, 0.3], atol=1e-12)
    assert np.max(s.areas) <= (2e-3) ** 2 * 1.0001


def test_obj_and_ply_meshes_load_to_the_same_samples(tmp_path):
    v, f = _square_mesh()
    obj = tmp_path / "sq.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(
        f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    ascii_ply = tmp_path / "sq.ply"
    ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                         "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                         + "".join(f"{x} {y} {z}\n" for x, y, z in v) + "".join(f"3 {a} {b} {c}\n" for a, b, c in f))
    bin_ply = tmp_path / "sqb.ply"
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
              b"property double z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n")
    body = b"".join(struct.pack("<3d", *row) for row in v) + b"".join(
        struct.pack("<B3i", 3, *row) for row in f)
    bin_ply.write_bytes(header + body)
    ref = load_mesh(obj, spacing_m=4e-3)
    for other in (load_mesh(ascii_ply, spacing_m=4e-3), load_mesh(bin_ply, spacing_m=4e-3)):
        np.testing.assert_allclose(other.points, ref.points, atol=1e-7)
        np.testing.assert_allclose(other.areas, ref.areas, rtol=1e-6)


def test_mesh_errors_are_specific(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 1\nv 1 0 1\nf 1 2 7\n")
    with pytest.raises(SceneError, match="refers to a vertex that does not exist"):
        load_mesh(bad)
    garbage = tmp_path / "g.obj"
    garbage.write_text("v 0 zero 1\n")
    with pytest.raises(SceneError, match="line 1"):
        load_mesh(garbage)
    away = tmp_path / "away.obj"
    away.write_text("v 0 0 0.3\nv 0.01 0 0.3\nv 0 0.01 0.3\nf 1 2 3\n")   # normal +z: faces away
    with pytest.raises(SceneError, match="no surface samples facing the wall"):
        load_mesh(away)
    assert load_mesh(away, two_sided=True).n_samples > 0
