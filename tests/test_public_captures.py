"""The field's public captures, reconstructed by the default command as a new user would run it.

The Stanford confocal release (O'Toole, Lindell, Wetzstein 2018; ``../shared/data/README.md``): a chart of
3 × 3 retroreflective dots and a resolution chart of bar groups, both about 0.40 m from the wall, scanned on
64 × 64 points over 0.4 m with 4 ps bins. ``nlos-lab reconstruct FILE.mat --out r.h5`` with no other option
must read the MATLAB file, remove the direct reflection, choose the method for a confocal capture and put
the charts where they are. The data are read from ``../shared/data/``; without them these tests fail.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.signal import find_peaks

from nlos_lab.app.cli import main
from nlos_lab.reconstruct.recfile import read_reconstruction

# the shared captures' reconstructions take seconds each; the fast lane leaves them out
pytestmark = pytest.mark.slow

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CHART_DEPTH_M = 0.40
DEPTH_TOL_M = 0.01


def _capture(name: str) -> Path:
    path = DATA / name
    if not path.is_file():
        pytest.fail(f"the public capture {path} is missing: these tests need ../shared/data/ beside the checkout")
    return path


@pytest.fixture(scope="module")
def reconstructions(tmp_path_factory):
    out = tmp_path_factory.mktemp("public")
    recs = {}
    for key, name in (("dots", "data_dot_chart_40cm.mat"), ("bars", "data_resolution_chart_40cm.mat")):
        target = out / f"{key}.h5"
        assert main(["reconstruct", str(_capture(name)), "--out", str(target)]) == 0
        recs[key] = read_reconstruction(target)
    return recs


def _front_view(rec) -> np.ndarray:
    """The intensity seen from the wall on the capture's own lattice: per scan point, the maximum over depth
    of the non-negative volume, relative to its maximum."""
    image = np.clip(np.asarray(rec.filtered, dtype=np.float64), 0, None).max(axis=2)
    return image / image.max()


def _blobs(image: np.ndarray, level: float):
    labels, n = ndimage.label(image > level)
    return labels, n


def test_the_default_method_of_a_confocal_capture_runs_on_its_own_lattice(reconstructions):
    for rec in reconstructions.values():
        p = rec.parameters
        assert p["method_requested"] == "auto" and p["method"] == "lct" and p["own_grid"]
        assert rec.grid.shape[:2] == (64, 64)
        np.testing.assert_allclose(rec.grid.voxel_size[:2], 0.4 / 63, rtol=1e-6)


def test_the_nine_dots_are_nine_separate_maxima_on_a_regular_lattice(reconstructions):
    """At half the brightest intensity the dot chart falls apart into exactly nine blobs; their centres lie on
    a 3 × 3 lattice (three columns and three rows, 8–12 cm apart, each centre within 1.5 cm of its node) at
    the chart's depth."""
    rec = reconstructions["dots"]
    image = _front_view(rec)
    labels, n = _blobs(image, 0.5)
    assert n == 9, f"{n} blobs at half maximum"
    centres = np.array(ndimage.center_of_mass(image, labels, range(1, n + 1)))        # (a, b) lattice indices
    xy = rec.grid.origin[:2] + centres * rec.grid.voxel_size[:2]
    nodes = []
    for axis in (0, 1):
        order = np.sort(xy[:, axis])
        groups = order.reshape(3, 3)                # three columns (rows) of three dots each
        assert np.all(np.ptp(groups, axis=1) <= 0.03), f"axis {'xy'[axis]}: {np.round(groups, 3)}"
        means = groups.mean(axis=1)
        gaps = np.diff(means)
        assert np.all((gaps >= 0.08) & (gaps <= 0.12)), f"axis {'xy'[axis]}: spacings {gaps}"
        nodes.append(means)
    for x, y in xy:
        node = np.array([nodes[0][np.argmin(np.abs(nodes[0] - x))], nodes[1][np.argmin(np.abs(nodes[1] - y))]])
        assert np.linalg.norm(node - (x, y)) <= 0.015
    depth = rec.depth_map[labels > 0]
    assert abs(np.nanmedian(depth) - CHART_DEPTH_M) <= DEPTH_TOL_M


def _return_depths(rec, name: str) -> np.ndarray:
    """Per scan point of ``rec``'s lattice, the depth the raw data put the nearest surface at: the half round
    trip of the point's own transient peak (5-bin running mean), straight from the capture, no reconstruction.
    For a scan point facing a surface parallel to the wall this is the surface's distance."""
    from scipy.ndimage import uniform_filter1d

    from nlos_lab.geometry import C_M_PER_S
    from nlos_lab.io.capture import load_capture

    scan = load_capture(_capture(name))
    setup = scan.setup
    rows = uniform_filter1d(np.asarray(scan.images[:, 0, :], dtype=np.float64), 5, axis=1)
    t = setup.time_start_s + (np.argmax(rows, axis=1) + 0.5) * setup.time_bin_s - scan.jitter_s
    z = (C_M_PER_S * t - setup.r1() - setup.r4()) / 2
    index = np.rint((setup.laser_spots[:, :2] - rec.grid.origin[:2]) / rec.grid.voxel_size[:2]).astype(int)
    out = np.full(rec.grid.shape[:2], np.nan)
    out[index[:, 0], index[:, 1]] = z
    return out


def test_the_resolution_chart_shows_its_bar_groups_at_their_depths(reconstructions):
    """At half the brightest intensity the resolution chart shows at least four separate bar groups (each at
    least 3 × 3 scan points); each group lies where the raw transients of the scan points in front of it put
    the nearest surface (within two of the lattice's depth samples; the chart stands about 1.4 cm deeper at
    one end than at the other in the data themselves), and every group is at 0.40 m ± 1.5 cm; across the
    bars of at least one group the intensity dips by at least 15 % of the maximum between two bars."""
    rec = reconstructions["bars"]
    image = _front_view(rec)
    labels, n = _blobs(image, 0.5)
    sizes = ndimage.sum(np.ones_like(image), labels, range(1, n + 1))
    groups = [k + 1 for k in range(n) if sizes[k] >= 9]
    assert len(groups) >= 4, f"{len(groups)} groups of {n} blobs"
    raw = _return_depths(rec, "data_resolution_chart_40cm.mat")
    for k in groups:
        depth = float(np.nanmedian(rec.depth_map[labels == k]))
        nearest = float(np.min(raw[labels == k]))
        assert abs(depth - nearest) <= 2 * rec.grid.voxel_size[2], \
            f"group {k} at {depth:.4f} m, its transients at {nearest:.4f} m"
        assert abs(depth - CHART_DEPTH_M) <= 0.015, f"group {k} at {depth:.4f} m"
    dips = []
    for box in ndimage.find_objects(labels):
        for axis in (0, 1):
            profile = image[box].mean(axis=axis)
            _, props = find_peaks(profile, prominence=0.0)
            dips.append(float(np.max(props["prominences"], initial=0.0)))
    assert max(dips) >= 0.15, dips


def test_plot_draws_a_capture_as_reconstruct_would(tmp_path):
    """``nlos-lab plot CAPTURE.mat`` reconstructs with the defaults in memory and writes only the figure."""
    import matplotlib.image

    out = tmp_path / "bars.png"
    assert main(["plot", str(_capture("data_resolution_chart_40cm.mat")), "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.png"]
    assert matplotlib.image.imread(out).shape[1] == 2000
    assert main(["plot", str(_capture("data_resolution_chart_40cm.mat")), "--out", str(out)]) != 0  # no overwrite
