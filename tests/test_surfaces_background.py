"""Surfaces only where there is an object (nlos_lab.reconstruct.surfaces).

The scans are simulated with the forward model and noise (nlos_lab.simulate) on the streak bench with 24
laser positions × 168 pixels: the spots lie in rows 7.5 cm apart across the camera line, a sparse
aperture whose arcs and phasor side lobes fill the columns beside an object. The boxes are much wider
than the objects, so most columns of the grid hold nothing.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nlos_lab.geometry import default_setup
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.filters import confidence, second_derivative_w
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.surfaces import extract_surface, resolution_warning
from nlos_lab.scenes import Scene, patch, plane
from nlos_lab.simulate import simulate_scan

# module fixtures reconstruct whole simulated scans (seconds each); the fast lane leaves them out
pytestmark = pytest.mark.slow


def _joined(name, *parts):
    scene = Scene(name, *(np.concatenate([getattr(p, k) for p in parts])
                          for k in ("points", "normals", "areas", "albedo")))
    scene.part = np.concatenate([np.full(p.n_samples, k) for k, p in enumerate(parts)])
    return scene


def _distances(points, scene):
    """Distance (m) of each point to the nearest true surface sample, and the part that sample is on."""
    d, i = cKDTree(scene.points).query(np.asarray(points).reshape(-1, 3))
    return d, scene.part[i]


def _reconstructions(scene, box, seed):
    scan = simulate_scan(scene, setup=default_setup(n_positions=24, n_pixels=168), seed=seed)
    wall_point = scan.setup.laser_spots.mean(axis=0)
    out = {}
    for method in ("bp", "phasor"):
        recon = reconstruct(scan, preset("balanced").with_(method=method), box=box)
        # the same volumes with every confident maximum kept: the surfaces as they were before the tests
        old = extract_surface(recon.confidence, recon.filtered, recon.grid, wall_point, scan.setup.wall_normal,
                              0.5, heatmap=recon.heatmap, background_fraction=0.0, envelope=False)
        out[method] = (recon, old)
    return out


@pytest.fixture(scope="module")
def two_patches():
    """Two 2 cm patches 8 cm apart (at 25 and 23 cm) in a 20 × 16 × 14 cm box: ~4 % of its columns hold them."""
    scene = _joined("two patches", patch(centre=(-0.04, 0.0, 0.25)), patch(centre=(0.04, 0.0, 0.23)))
    return scene, _reconstructions(scene, [-0.10, 0.10, -0.08, 0.08, 0.18, 0.32], seed=4)


@pytest.fixture(scope="module")
def two_plates():
    """Two 4 × 2 cm plates side by side (centres 6 cm apart along x), 5 cm apart in depth (22 and 27 cm),
    in a 16 × 16 × 11 cm box."""
    def plate(centre):
        square = plane(centre=centre, size_m=0.04, tilt_deg=0.0)
        return square.subset(np.abs(square.points[:, 1] - centre[1]) <= 0.01)

    scene = _joined("two plates", plate((-0.03, 0.0, 0.22)), plate((0.03, 0.0, 0.27)))
    return scene, _reconstructions(scene, [-0.08, 0.08, -0.08, 0.08, 0.19, 0.30], seed=4)


@pytest.mark.parametrize("method", ["bp", "phasor"])
def test_empty_columns_get_no_surface(two_patches, method):
    """Columns that hold nothing get no point: every surface point lies within 2 cm of a patch, and both
    patches keep their points (at least as many within 5 mm of each as a 2 cm patch has columns at
    3 mm along its side, squared, halved: 22)."""
    scene, recons = two_patches
    recon, _old = recons[method]
    d, part = _distances(recon.points, scene)
    assert len(d) and d.max() <= 0.02, f"{method}: a point {d.max() * 1e3:.1f} mm from both patches"
    for k in range(2):
        assert np.count_nonzero((d <= 0.005) & (part == k)) >= 22, f"{method}: patch {k} lost its surface"


def test_the_patches_side_lobes_are_what_the_floor_removes(two_patches):
    """The scene does exercise the floor: keeping every confident maximum, phasor's side lobes (the laser
    rows 7.5 cm apart) put points more than 2 cm from both patches, in columns that hold nothing."""
    scene, recons = two_patches
    _recon, old = recons["phasor"]
    d, _part = _distances(old.points, scene)
    assert np.any(d > 0.02)


@pytest.mark.parametrize("method", ["bp", "phasor"])
def test_two_plates_have_their_points_on_the_plates(two_plates, method):
    """Two plates at 22 and 27 cm: at most 5 % of the points lie farther than 5 mm from the plates, no
    larger a share than with every confident maximum kept, and every point within 5 mm of a plate then
    is still there (the plates lose nothing)."""
    scene, recons = two_plates
    recon, old = recons[method]
    d, part = _distances(recon.points, scene)
    d_old, part_old = _distances(old.points, scene)
    off, off_old = np.mean(d > 0.005), np.mean(d_old > 0.005)
    assert off <= 0.05, f"{method}: {off * 100:.1f} % of the points off the plates"
    assert off <= off_old
    for k in range(2):
        kept = np.count_nonzero((d <= 0.005) & (part == k))
        before = np.count_nonzero((d_old <= 0.005) & (part_old == k))
        assert kept >= before > 0, f"{method}: plate {k} has {kept} points, {before} before"


def _column_grid(nw=30):
    return VoxelGrid(origin=[0, 0, 0.2], axes=np.eye(3), voxel_size=0.003, shape=(1, 1, nw))


def _two_columns(far_c, far_heat, nw=80):
    """A grid of 30 columns along x at 5 mm, from 0.2 m: the object in column 2 at 0.25 m (heat 1), a weaker
    maximum in column 27 at voxel ``far_c`` (25 columns away: alone in the 20³ confidence window)."""
    grid = VoxelGrid(origin=[0, 0, 0.2], axes=np.eye(3), voxel_size=0.005, shape=(30, 1, nw))
    c = np.arange(nw)
    heat = np.zeros(grid.shape)
    heat[2, 0] = np.exp(-0.5 * ((c - 10) / 1.0) ** 2)
    heat[27, 0] = far_heat * np.exp(-0.5 * ((c - far_c) / 1.0) ** 2)
    filt = second_derivative_w(heat)
    return grid, heat, filt, confidence(filt, window=20)


def test_a_weak_column_alone_in_its_window_gets_no_point():
    """The confidence divides by the maximum of a 20³ window: a column whose only response is 0.36 of the
    object's, as far from the wall point as the object and farther than the window from it, still holds a
    confident maximum. It stands below 0.4 of the maximum with or without the distance fall-off, so it
    gets no point; the object's column keeps its own."""
    grid, heat, filt, conf = _two_columns(far_c=10, far_heat=0.36)
    wall_point = [(2 + 27) / 2 * 0.005, 0, 0]          # both maxima equally far from it
    old = extract_surface(conf, filt, grid, wall_point, [0, 0, 1], heatmap=heat, background_fraction=0.0)
    assert sorted(old.columns[:, 0].tolist()) == [2, 27]         # the weak column passed the confidence
    surf = extract_surface(conf, filt, grid, wall_point, [0, 0, 1], heatmap=heat)
    assert surf.columns[:, 0].tolist() == [2]
    assert np.isnan(surf.depth_map[27, 0]) and surf.depth_map[2, 0] == pytest.approx(0.25, abs=1e-6)


def test_a_far_surface_is_compared_with_the_fall_off_taken_out():
    """A surface twice as far from the wall returns 1/(r2·r3)² and the backprojection gives back r2·r3
    (α = 1): a quarter of the heat. This one's 0.36 of the maximum (just above the confidence's V0) is
    below the floor, but with the fall-off (distance² from the wall point) taken out it is the stronger of
    the two: it keeps its point."""
    grid, heat, filt, conf = _two_columns(far_c=60, far_heat=0.36)    # 0.25 m and 0.5 m from the wall
    wall_point = [(2 + 27) / 2 * 0.005, 0, 0]
    surf = extract_surface(conf, filt, grid, wall_point, [0, 0, 1], heatmap=heat)
    assert sorted(surf.columns[:, 0].tolist()) == [2, 27]
    assert surf.depth_map[27, 0] == pytest.approx(0.5, abs=1e-6)
    flat = extract_surface(conf, filt, grid, wall_point, [0, 0, 1], heatmap=heat, falloff=np.ones(grid.shape))
    assert flat.columns[:, 0].tolist() == [2]                       # without the compensation it is dropped


def test_an_envelope_has_one_peak_and_keeps_a_surface_behind_another():
    """Along a column an envelope |V| with a side lobe 2.5 voxels behind its peak is one response: one
    point, at the peak. A second surface farther than the envelope's ±3σ (6 voxels behind) is kept."""
    grid = _column_grid()
    c = np.arange(30)

    def g(centre):
        return np.exp(-0.5 * ((c - centre) / 0.8) ** 2)

    lobe = (g(10) + 0.75 * g(12.5))[None, None]
    conf = confidence(lobe, window=20)
    both = extract_surface(conf, lobe, grid, [0, 0, 0], [0, 0, 1], heatmap=lobe, envelope=False)
    assert len(both.points) == 2                                  # two maxima pass the confidence
    one = extract_surface(conf, lobe, grid, [0, 0, 0], [0, 0, 1], heatmap=lobe)     # filtered is heatmap
    assert len(one.points) == 1 and one.points[0, 2] == pytest.approx(0.2 + 10 * 0.003, abs=0.5 * 0.003)
    behind = (g(10) + 0.75 * g(16))[None, None]
    two = extract_surface(confidence(behind, window=20), behind, grid, [0, 0, 0], [0, 0, 1], heatmap=behind)
    assert sorted(np.round((two.points[:, 2] - 0.2) / 0.003).tolist()) == [10, 16]


def test_backprojection_layers_are_not_merged():
    """−∂²/∂w² separates surfaces by its negative lobes: two heat ridges 3 voxels apart in a bp volume
    (filtered is not the heatmap) both stay surfaces."""
    grid = _column_grid()
    c = np.arange(30)
    heat = (np.exp(-0.5 * ((c - 10) / 0.7) ** 2) + 0.8 * np.exp(-0.5 * ((c - 13) / 0.7) ** 2))[None, None]
    filt = second_derivative_w(heat)
    surf = extract_surface(confidence(filt, window=20), filt, grid, [0, 0, 0], [0, 0, 1], heatmap=heat)
    assert sorted(np.round((surf.points[:, 2] - 0.2) / 0.003).tolist()) == [10, 13]


@pytest.mark.parametrize("bad", [{"background_fraction": 1.0}, {"background_fraction": -0.1},
                                 {"background_fraction": float("nan")}, {"merge_m": -1e-3},
                                 {"falloff": np.ones((2, 2, 2))}])
def test_bad_options_are_refused_in_one_line(bad):
    from nlos_lab.errors import InvalidParameterError

    grid = _column_grid()
    vol = np.zeros(grid.shape)
    with pytest.raises(InvalidParameterError) as err:
        extract_surface(vol, vol, grid, [0, 0, 0], [0, 0, 1], **bad)
    assert "\n" not in str(err.value)


def test_a_sparse_wall_sampling_is_reported():
    """The 12-position bench samples the wall across the camera line at three rows of laser spots, 15 cm
    apart, for a scene 25 cm away: the warning names the gap and the axis. 30 positions (rows ≤ 6 cm
    apart) get none, nor does a confocal scan on a 64 × 64 lattice over 0.8 m (12.7 mm pitch both ways)."""
    from types import SimpleNamespace

    grid = VoxelGrid.from_world_box([-0.1, -0.1, 0.2], [0.1, 0.1, 0.3], 0.005)
    sparse = resolution_warning(default_setup(n_positions=12, n_pixels=168), grid)
    assert sparse is not None and "150 mm gap along y" in sparse and "\n" not in sparse
    assert resolution_warning(default_setup(n_positions=30, n_pixels=168), grid) is None
    xs = np.linspace(-0.4, 0.4, 64)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((64, 64))], axis=-1).reshape(-1, 3)
    confocal = SimpleNamespace(laser_spots=spots, wall_pixels=spots, wall_normal=np.array([0.0, 0.0, 1.0]))
    assert resolution_warning(confocal, grid) is None


def test_the_preview_says_it_cannot_resolve_the_scene():
    """The letters I, T, I reconstructed from a 12-position scan at the fast preset (the preview): the
    warning is given for the grid the pipeline makes."""
    scan = simulate_scan("letters-iti", setup=default_setup(n_positions=12, n_pixels=168), seed=0)
    recon = reconstruct(scan, preset("fast"))
    assert resolution_warning(scan.setup, recon.grid) is not None
