"""Recovery of simulated hidden scenes (nlos_lab.simulate: forward model + shot noise, dark counts,
jitter and power drift, calibration spot measured), reconstructed at the ``balanced`` preset.

To fit 2 CPU cores the scans are smaller than the paper's 60 positions × 672 pixels where the physics
allows, as each test says; depth (along the wall normal) is set by the time resolution, which fewer
pixels or positions do not change, while fewer positions do add backprojection ghosts.
"""

import numpy as np
import pytest

from nlos_lab.geometry import default_setup
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.accuracy import dominant_depth, front_depth_under, on_footprint
from nlos_lab.scenes import LETTERS_DEPTH_M, MANNEQUIN_PARTS, make_scene
from nlos_lab.simulate import simulate_scan

# module fixtures reconstruct whole simulated scans (seconds each); the fast lane leaves them out
pytestmark = pytest.mark.slow


def test_patch_centre_within_one_fine_voxel():
    """The paper's 2 cm patch at 25 cm, found by the coarse pass and reconstructed on the fine grid.

    20 positions × 224 pixels: a single compact patch needs no more for the coarse pass to find it.
    The confidence-weighted centre of the surface points must be within one balanced voxel (3 mm) of the
    patch centre, in every coordinate and in distance.
    """
    scene = make_scene("patch")
    scan = simulate_scan(scene, setup=default_setup(n_positions=20, n_pixels=224), seed=1)
    params = preset("balanced")
    recon = reconstruct(scan, params)
    assert recon.coarse is not None and len(recon.points) >= 4
    centre = np.average(recon.points, axis=0, weights=recon.surface.confidence)
    truth = scene.points.mean(axis=0)
    assert np.linalg.norm(centre - truth) <= params.voxel_size_m
    # and the fine grid holds the whole patch
    idx = recon.grid.world_to_voxel(scene.points)
    assert np.all(idx >= -0.5) and np.all(idx <= np.array(recon.grid.shape) - 0.5)


@pytest.fixture(scope="module")
def letters():
    """Letters I, T, I at 22, 24 and 26 cm, 30 positions × 336 pixels, coarse pass + fine grid (no box)."""
    scene = make_scene("letters-iti")
    scan = simulate_scan(scene, setup=default_setup(n_positions=30, n_pixels=336), seed=2)
    recon = reconstruct(scan, preset("balanced"))
    assert recon.coarse is not None
    return scene, recon


def test_letters_each_at_its_true_depth(letters):
    """Each letter's dominant depth (mode of the surface depths on its footprint) within 1 mm of the truth.

    1 mm is a third of a balanced voxel: it needs the sub-voxel depth refinement and the sub-bin jitter
    correction (the simulated jitter is ~2 ps rms ≈ 0.3 mm of depth).
    """
    scene, recon = letters
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = on_footprint(recon.points, scene.points[scene.part == k])
        assert on.sum() >= 10, f"letter {k}: only {on.sum()} surface points on its footprint"
        assert dominant_depth(recon.points[on, 2]) == pytest.approx(depth, abs=1e-3), f"letter {k}"


def test_letters_told_apart(letters):
    """The three letters come out as three depth layers 2 cm apart, in the right order from left to right."""
    scene, recon = letters
    depths = [dominant_depth(recon.points[on_footprint(recon.points, scene.points[scene.part == k]), 2])
              for k in range(3)]
    assert depths[0] < depths[1] < depths[2]
    assert np.all(np.diff(depths) > 0.015)


def test_mannequin_limbs_at_different_depths():
    """The mannequin's head, torso, arms and near leg come out at the depth of the surface the wall sees.

    30 positions × 336 pixels. For every surface point on a part's footprint the true depth below it is
    the nearest-to-the-wall true sample of that part within 3 mm in (x, y); the median error must be
    within one balanced voxel (3 mm), and the left arm (nearer the wall) and right arm (further) must come
    out more than 3 cm apart (truth: ≈ 4.5 cm). The right leg is not asserted: it is the part furthest from
    the wall and 3–4 cm behind the left leg, its signal falls below the global confidence threshold
    V0 = 0.3 of the maximum, and the few points on its footprint belong to the left leg (see
    docs/reconstruction.md, limitations).
    """
    scene = make_scene("mannequin")
    scan = simulate_scan(scene, setup=default_setup(n_positions=30, n_pixels=336), seed=3)
    params = preset("balanced")
    recon = reconstruct(scan, params, box=[-0.09, 0.09, -0.12, 0.12, 0.18, 0.32])
    depth = {}
    for k, (name, _a, _b, _radius) in enumerate(MANNEQUIN_PARTS):
        if name == "right_leg":
            continue
        part = scene.points[scene.part == k]
        on = on_footprint(recon.points, part, radius_m=0.003)
        assert on.sum() >= 10, f"{name}: only {on.sum()} surface points"
        error = recon.points[on, 2] - front_depth_under(recon.points[on], part, 0.003)
        assert abs(np.median(error)) <= params.voxel_size_m, f"{name}: median depth error {np.median(error):.4f} m"
        depth[name] = np.median(recon.points[on, 2])
    assert depth["right_arm"] - depth["left_arm"] > 0.03
    assert depth["left_leg"] < depth["torso"] < depth["right_arm"]
