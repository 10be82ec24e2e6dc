"""Figures of reconstructions: world-frame resampling, the figure's panels, ``nlos-lab plot`` and
``reconstruct --figure``."""

import contextlib
import io
import struct
import subprocess
import sys
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from nlos_lab.app.cli import main
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import write_scan
from nlos_lab.reconstruct import read_reconstruction, write_reconstruction
from nlos_lab.reconstruct.figures import figure_format, reconstruction_figure, write_figure
from nlos_lab.reconstruct.filters import second_derivative_w
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.testing.synthetic import point_scan
from nlos_lab.reconstruct.world_views import (
    depth_image,
    intensity_projections,
    max_projections,
    resample_to_world,
)

NEAR = np.array([-0.05, 0.03, 0.22])     # left (negative x), up (positive y), nearer the wall
FAR = np.array([0.04, -0.02, 0.25])      # right, down, farther from the wall
VOXEL = 0.005


def _rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])


def _fitted_like_axes(tilt_deg=15.0):
    """Axes like those the coarse pass fits to the letters: u along −x, v along −y (the grid is turned 180°
    about the wall normal) and the whole grid tilted about y; w still faces away from the wall."""
    turned = np.diag([-1.0, -1.0, 1.0])
    return turned @ _rot_y(tilt_deg)


def _synthetic_recon(axes, source="two-blobs.h5"):
    """A reconstruction of two small surfaces at NEAR and FAR on a grid with ``axes``: a Gaussian blob of
    confidence at each, and the depth map holding each blob's distance from the wall in its columns."""
    grid = VoxelGrid.from_world_box([-0.09, -0.06, 0.18], [0.09, 0.06, 0.29], VOXEL, axes=axes)
    centres = grid.centres()
    conf = np.zeros(grid.shape)
    for p in (NEAR, FAR):
        conf += np.exp(-np.sum((centres - p) ** 2, axis=-1) / (2 * 0.006 ** 2))
    depth = np.full(grid.shape[:2], np.nan)
    for p in (NEAR, FAR):
        # columns whose axis passes within 8 mm of the blob (measured across the column, along u and v)
        rel = (centres[:, :, 0, :] - p) @ grid.axes[:2].T
        depth[np.hypot(rel[..., 0], rel[..., 1]) < 0.008] = p[2]
    points = np.array([NEAR, FAR])
    return SimpleNamespace(grid=grid, heatmap=conf, filtered=conf, confidence=conf.astype(np.float32),
                           depth_map=depth, points=points, source_scan=source,
                           parameters={"method": "bp", "preset": "fast", "voxel_size_m": VOXEL, "kernel": "gather"},
                           timings={"backprojection_s": 0.1, "total_s": 0.2, "updates": 1})


@pytest.fixture(scope="module")
def recon_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("fig") / "two-blobs-recon.h5"
    write_reconstruction(path, _synthetic_recon(_fitted_like_axes()))
    return path


def _pixels(im):
    """World mm coordinates of the pixel centres of an AxesImage drawn with origin='lower'."""
    x0, x1, y0, y1 = im.get_extent()
    data = np.ma.filled(im.get_array().astype(float), np.nan)
    rows, cols = data.shape
    xs = x0 + (np.arange(cols) + 0.5) * (x1 - x0) / cols
    ys = y0 + (np.arange(rows) + 0.5) * (y1 - y0) / rows
    return data, xs, ys


# --- world-frame resampling ---------------------------------------------------------------------------

def test_resampling_a_rotated_grid_recovers_world_coordinates():
    """Trilinear interpolation is exact for a linear field: a volume holding each voxel's world x, y and
    z, resampled from a turned and tilted grid onto the world grid, gives back the world coordinates of
    the world voxels (away from the box's faces, where the nearest edge voxel is used)."""
    axes = _fitted_like_axes(25.0)
    grid = VoxelGrid.from_world_box([-0.05, -0.04, 0.2], [0.05, 0.04, 0.26], 0.004, axes=axes)
    centres = grid.centres()
    for k in range(3):
        world, lo, pitch = resample_to_world(centres[..., k], grid)
        idx = np.stack(np.meshgrid(*(np.arange(n) for n in world.shape), indexing="ij"), axis=-1)
        pts = lo + (idx + 0.5) * pitch
        frac = grid.world_to_voxel(pts)
        interior = np.all((frac >= 0) & (frac <= np.asarray(grid.shape) - 1), axis=-1)
        assert interior.sum() > 1000
        np.testing.assert_allclose(world[interior], pts[interior][:, k], atol=1e-9)
        # outside the grid's box there is no data
        outside = np.any((frac < -0.5) | (frac > np.asarray(grid.shape) - 0.5), axis=-1)
        assert outside.any() and np.isnan(world[outside]).all()


def test_max_projections_find_a_blob_at_its_world_position():
    """The maximum of each world-plane projection of a confidence blob lies at the blob's world position
    (within a resampled pixel and half a voxel), whatever the grid's orientation."""
    rec = _synthetic_recon(_fitted_like_axes(), source="")
    conf = np.zeros(rec.grid.shape)
    conf += np.exp(-np.sum((rec.grid.centres() - NEAR) ** 2, axis=-1) / (2 * 0.006 ** 2))
    proj = max_projections(conf, rec.grid)
    tol = VOXEL
    for key, (h, v) in {"xy": (0, 1), "xz": (0, 2), "zy": (2, 1)}.items():
        img = proj[key]
        assert (img.horizontal, img.vertical) == (key[0], key[1])
        hs, vs = img.pixel_centres_m()
        r, c = np.unravel_index(np.nanargmax(img.data), img.data.shape)
        assert abs(hs[c] - NEAR[h]) < tol and abs(vs[r] - NEAR[v]) < tol, key


def test_depth_image_puts_each_surface_at_its_world_xy_and_the_nearer_one_in_front():
    """Each column's footprint is drawn at the world x, y where the column meets the plane of its depth;
    where two columns' footprints overlap, the surface nearer the wall (smaller z) is what the wall sees."""
    rec = _synthetic_recon(_fitted_like_axes())
    img = depth_image(rec.depth_map, rec.grid)
    xs, ys = img.pixel_centres_m()
    for p in (NEAR, FAR):
        sel = np.isclose(img.data, p[2])
        cx = xs[np.nonzero(sel)[1]].mean()
        cy = ys[np.nonzero(sel)[0]].mean()
        assert abs(cx - p[0]) < 0.002 and abs(cy - p[1]) < 0.002
    # a second surface behind the near one, in the same columns, stays hidden
    grid = VoxelGrid.from_world_box([-0.02, -0.02, 0.2], [0.02, 0.02, 0.24], VOXEL)
    one = np.full(grid.shape[:2], 0.21)
    two = np.full(grid.shape[:2], 0.23)
    both = depth_image(np.minimum(one, two), grid)
    assert np.nanmax(both.data) == pytest.approx(0.21)


# --- the figure ---------------------------------------------------------------------------------------

@pytest.mark.slow
def test_depth_panel_shows_negative_x_on_the_left_and_positive_y_up(recon_path):
    """On a grid turned 180° about the wall normal (u along −x, v along −y, as the fitted grids are), the
    figure's depth panel still shows the world frame: the surface at negative x and positive y sits in the
    left, upper part of the panel, nearer the wall (smaller z) than the one at positive x, negative y."""
    fig = reconstruction_figure(read_reconstruction(recon_path))
    ax = fig.axes[0]
    assert "depth map" in ax.get_title(loc="left")
    left, right = ax.get_xlim()
    bottom, top = ax.get_ylim()
    assert left < 0 < right and bottom < 0 < top            # x grows to the right, y grows upwards
    im = ax.images[0]
    assert im.origin == "lower"
    data, xs, ys = _pixels(im)
    rows, cols = np.nonzero(np.isfinite(data))
    near = data[rows, cols] < 235.0
    assert near.any() and (~near).any()
    assert xs[cols[near]].max() < 0 < xs[cols[~near]].min()  # the near surface is left of x = 0, the far right
    assert ys[rows[near]].min() > 0 > ys[rows[~near]].max()
    np.testing.assert_allclose(data[rows[near], cols[near]], NEAR[2] * 1e3)
    # the colour bar is labelled with its unit, and so are the axes
    assert "(mm)" in fig.axes[1].get_ylabel() and ax.get_xlabel() == "x (mm)" and ax.get_ylabel() == "y (mm)"


@pytest.mark.slow
def test_projection_panels_are_in_world_mm(recon_path):
    """(c) confidence max along z in x-y, (d) max along x in z-y and (e) max along y in x-z: each panel's
    brightest pixel is at the near blob's world position in mm; (e) has z growing downwards, away from (c)."""
    fig = reconstruction_figure(read_reconstruction(recon_path))
    titles = {ax.get_title(loc="left")[:3]: ax for ax in fig.axes}
    assert "confidence" in titles["(c)"].get_title(loc="left")
    for key, (h, v) in {"(c)": (0, 1), "(d)": (2, 1), "(e)": (0, 2)}.items():
        data, hs, vs = _pixels(titles[key].images[0])
        r, c = np.unravel_index(np.nanargmax(data), data.shape)
        assert abs(hs[c] - NEAR[h] * 1e3) < 5 and abs(vs[r] - NEAR[v] * 1e3) < 5, key
    z_top, z_bottom = titles["(e)"].get_ylim()
    assert z_top > z_bottom                                   # inverted: larger z lower down
    assert titles["(e)"].get_ylabel() == "z (mm)" and titles["(d)"].get_xlabel() == "z (mm)"


def _signed_recon():
    """The two-blob reconstruction whose filtered volume is signed, as the −∂²/∂w² filter leaves it: the
    filtered heatmap of a bright blob at NEAR and a faint one at FAR, on a negative floor everywhere (so
    a picture that kept negative values would show them in every pixel)."""
    rec = _synthetic_recon(_fitted_like_axes(), source="")
    centres = rec.grid.centres()
    heat = 1.0 * np.exp(-np.sum((centres - NEAR) ** 2, axis=-1) / (2 * 0.008 ** 2))
    heat += 0.4 * np.exp(-np.sum((centres - FAR) ** 2, axis=-1) / (2 * 0.008 ** 2))
    filtered = second_derivative_w(heat)
    rec.filtered = (filtered - 0.2 * filtered.max()).astype(np.float32)
    return rec


@pytest.mark.slow
def test_intensity_projections_clip_negatives_and_peak_at_the_brightest_point():
    """The intensity helper's views (from the wall, along y, along x) lie in [0, 1] with a pixel at 1; the
    brightest is at the bright blob's world position in each view; where every voxel along a line of
    sight is negative the view shows 0; the faint blob keeps its share of the bright one's intensity."""
    rec = _signed_recon()
    assert (rec.filtered < 0).mean() > 0.5                    # the precondition: mostly negative values
    views = intensity_projections(rec.filtered, rec.grid)
    signed = max_projections(rec.filtered, rec.grid)
    for key, (h, v) in {"xy": (0, 1), "xz": (0, 2), "zy": (2, 1)}.items():
        img = views[key]
        finite = img.data[np.isfinite(img.data)]
        assert finite.min() == 0.0 and finite.max() == pytest.approx(1.0)
        # NaN exactly where the volume's plain projection has no data (outside the box)
        np.testing.assert_array_equal(np.isnan(img.data), np.isnan(signed[key].data))
        hs, vs = img.pixel_centres_m()
        # lines of sight 25 mm or more from both blobs meet only negative voxels: drawn as 0, not below
        far = np.ones(img.data.shape, dtype=bool)
        for p in (NEAR, FAR):
            far &= np.hypot(hs[None, :] - p[h], vs[:, None] - p[v]) > 0.025
        far &= np.isfinite(img.data)
        assert far.sum() > 100 and np.all(signed[key].data[far] < 0) and np.all(img.data[far] == 0.0)
        r, c = np.unravel_index(np.nanargmax(img.data), img.data.shape)
        assert abs(hs[c] - NEAR[h]) < VOXEL and abs(vs[r] - NEAR[v]) < VOXEL, key
    xs, ys = views["xy"].pixel_centres_m()
    at_far = views["xy"].data[np.argmin(np.abs(ys - FAR[1])), np.argmin(np.abs(xs - FAR[0]))]
    assert 0.15 < at_far < 0.6                                # relative to the bright blob, not to 0.2·max
    # a volume with no positive value gives zeros (no division by zero)
    none = intensity_projections(-np.abs(rec.filtered) - 1.0, rec.grid)["xy"].data
    assert np.all(none[np.isfinite(none)] == 0.0)


@pytest.mark.slow
def test_intensity_panel_is_beside_the_depth_map_and_shows_no_negative_values():
    """Panel (b), right of (a) in the same row, is the intensity seen from the wall: world x across, y up,
    values in [0, 1] (negative filtered values drawn as 0, the colour bar starting at 0), brightest at the
    bright blob's world x, y, labelled "intensity (relative)"."""
    rec = _signed_recon()
    fig = reconstruction_figure(rec)
    titles = {ax.get_title(loc="left")[:3]: ax for ax in fig.axes if ax.get_title(loc="left")}
    assert set(titles) == {"(a)", "(b)", "(c)", "(d)", "(e)"}
    a, b = titles["(a)"], titles["(b)"]
    assert "intensity" in b.get_title(loc="left") and "along z" in b.get_title(loc="left")
    pa, pb = a.get_position(), b.get_position()
    assert pb.x0 > pa.x1 and pb.y0 == pytest.approx(pa.y0) and pb.height == pytest.approx(pa.height)
    assert b.get_xlabel() == "x (mm)" and b.get_ylabel() == "y (mm)"
    assert b.get_xlim() == pytest.approx(a.get_xlim()) and b.get_ylim() == pytest.approx(a.get_ylim())
    im = b.images[0]
    data, xs, ys = _pixels(im)
    finite = data[np.isfinite(data)]
    assert finite.size > 100 and finite.min() == 0.0 and finite.max() == pytest.approx(1.0)
    assert np.mean(finite == 0.0) > 0.5                       # the negative floor is drawn as 0, not as grey
    assert im.norm.vmin == 0.0 and im.norm.vmax == 1.0
    r, c = np.unravel_index(np.nanargmax(data), data.shape)
    assert abs(xs[c] - NEAR[0] * 1e3) < 5 and abs(ys[r] - NEAR[1] * 1e3) < 5
    bars = [ax for ax in fig.axes if ax.get_ylabel() == "intensity (relative)"]
    assert len(bars) == 1 and bars[0].get_position().x0 > pb.x1


@pytest.mark.parametrize("box_m", [([-0.09, -0.06, 0.18], [0.09, 0.06, 0.29]),      # like the letters' box
                                   ([-0.15, -0.01, 0.24], [0.15, 0.01, 0.26])])     # a thin --box
@pytest.mark.slow
def test_panels_share_one_scale_and_stay_readable(box_m):
    """Every panel draws a millimetre with the same length on paper, across and up (so sizes and depths can
    be compared between panels), and even a 300 × 20 × 20 mm volume gets panels over an inch high."""
    grid = VoxelGrid.from_world_box(*box_m, VOXEL)
    rec = _synthetic_recon(np.eye(3))
    rec.grid, rec.confidence, rec.filtered = grid, np.zeros(grid.shape, np.float32), np.zeros(grid.shape)
    rec.depth_map = np.full(grid.shape[:2], 0.25)
    fig = reconstruction_figure(rec)
    w_in, h_in = fig.get_size_inches()
    scales = []
    for ax in (a for a in fig.axes if a.images and a.get_title(loc="left")):
        pos = ax.get_position()
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        scales += [pos.width * w_in / abs(x1 - x0), pos.height * h_in / abs(y1 - y0)]
        assert pos.height * h_in > 1.0
    assert len(scales) == 10
    np.testing.assert_allclose(scales, scales[0], rtol=1e-6)


@pytest.mark.slow
def test_title_names_scan_method_preset_and_voxel_size(recon_path):
    """The title says which scan, method, preset and voxel size made the reconstruction."""
    fig = reconstruction_figure(read_reconstruction(recon_path))
    title = fig._suptitle.get_text()
    for part in ("two-blobs.h5", "backprojection", "(bp)", "preset fast", "5 mm voxels"):
        assert part in title


@pytest.mark.slow
@pytest.mark.parametrize("ext, magic", [(".png", b"\x89PNG\r\n\x1a\n"), (".pdf", b"%PDF-"), (".svg", b"<?xml")])
def test_plot_writes_each_format(recon_path, tmp_path, capsys, ext, magic):
    """``nlos-lab plot --out`` writes the format its extension names; the PNG is at least 1600 px wide."""
    out = tmp_path / f"fig{ext}"
    assert main(["plot", str(recon_path), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    head = out.read_bytes()[:64]
    assert head.startswith(magic)
    if ext == ".png":
        width, height = struct.unpack(">II", head[16:24])
        assert width >= 1600 and height > 400
    if ext == ".svg":
        assert b"<svg" in out.read_bytes()[:2000]


@pytest.mark.slow
def test_plot_defaults_to_recon_with_png_and_refuses_to_overwrite(recon_path, tmp_path, capsys):
    """Without --out the figure goes beside RECON with .png; a second run refuses to replace it unless
    --overwrite, in one line, and leaves the first figure alone."""
    local = tmp_path / "r.h5"
    local.write_bytes(recon_path.read_bytes())
    assert main(["plot", str(local)]) == 0
    png = tmp_path / "r.png"
    first = png.read_bytes()
    assert first.startswith(b"\x89PNG")
    capsys.readouterr()
    assert main(["plot", str(local)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err and "--overwrite" in err
    assert png.read_bytes() == first
    assert main(["plot", str(local), "--overwrite"]) == 0


@pytest.mark.parametrize("case, message", [
    ("bad-extension", "use one of .png, .svg, .pdf"),
    ("missing", "no such reconstruction file"),
    ("not-hdf5", "not an HDF5 file"),
    ("missing-folder", "does not exist"),
    ("scan-file", "is not a reconstruction file, and cannot be read as a capture either: file is missing"),
])
def test_plot_bad_input_is_one_line(recon_path, tmp_path, capsys, case, message):
    """Bad input exits with status 2 and one line naming what was wrong; nothing is written."""
    argv = {
        "bad-extension": ["plot", str(recon_path), "--out", str(tmp_path / "fig.jpg")],
        "missing": ["plot", str(tmp_path / "nope.h5")],
        "not-hdf5": ["plot", str(tmp_path / "text.h5")],
        "missing-folder": ["plot", str(recon_path), "--out", str(tmp_path / "no" / "fig.png")],
        "scan-file": ["plot", str(tmp_path / "scan.h5"), "--out", str(tmp_path / "fig.png")],
    }[case]
    (tmp_path / "text.h5").write_text("not a reconstruction")
    with h5py.File(tmp_path / "scan.h5", "w") as f:      # a broken scan file: neither a reconstruction nor a capture
        f.attrs["format"] = "nlos-lab-scan"
        f.attrs["format_version"] = 1
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert not list(tmp_path.glob("*.png")) and not (tmp_path / "fig.jpg").exists()


@pytest.mark.slow
def test_same_reconstruction_gives_the_same_file(recon_path, tmp_path):
    """No date or random ids in the files: drawing one reconstruction twice gives identical bytes."""
    for ext in (".svg", ".pdf"):
        one = write_figure(recon_path, tmp_path / f"one{ext}").read_bytes()
        two = write_figure(recon_path, tmp_path / f"two{ext}").read_bytes()
        assert one == two, ext


@pytest.mark.slow
def test_drawing_leaves_no_global_matplotlib_state(recon_path, tmp_path):
    """Drawing a figure neither imports pyplot (no global figure manager, no GUI backend) nor leaves the
    rcParams changed, so a notebook or the Qt window that draws one keeps its own settings."""
    code = (
        "import sys, matplotlib\n"
        # reading rcParams["backend"] itself would resolve the backend through pyplot
        "before = {k: matplotlib.rcParams[k] for k in matplotlib.rcParams if k != 'backend'}\n"
        "from nlos_lab.reconstruct.figures import write_figure\n"
        f"write_figure({str(recon_path)!r}, {str(tmp_path / 'f.png')!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules, [m for m in sys.modules if 'pyplot' in m]\n"
        "changed = [k for k in before if matplotlib.rcParams[k] != before[k]]\n"
        "assert not changed, changed\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "f.png").exists()


def test_figure_format_names_the_allowed_extensions():
    assert figure_format("a/b.PDF") == "pdf"
    with pytest.raises(Exception, match=r"\.tiff.*use one of \.png, \.svg, \.pdf"):
        figure_format("x.tiff")


@pytest.mark.slow
def test_write_figure_takes_a_reconstruction_in_memory(tmp_path):
    """The demo and the GUI pass the reconstruction object itself; an empty surface still gives a figure
    that says so."""
    rec = _synthetic_recon(np.eye(3))
    rec.depth_map = np.full(rec.grid.shape[:2], np.nan)
    out = write_figure(rec, tmp_path / "empty.png")
    assert out.read_bytes().startswith(b"\x89PNG")
    fig = reconstruction_figure(rec)
    assert any("no surface" in t.get_text() for t in fig.axes[0].texts)


# --- reconstruct --figure on a real reconstruction -------------------------------------------------------

POINT = np.array([[-0.02, 0.015, 0.25]])
BOX = ["-0.035", "0.035", "-0.035", "0.035", "0.23", "0.27"]


@pytest.fixture(scope="module")
def point_recon(tmp_path_factory):
    """``reconstruct --figure`` of a point scatterer at negative x and positive y (30 positions, 64 pixels),
    run once for the tests below: (exit code, stdout, stderr, recon.h5, recon.png)."""
    tmp = tmp_path_factory.mktemp("point")
    setup = default_setup(n_positions=30, n_pixels=64)
    setup, _ = fit_time_window(setup, POINT)
    scan_path = tmp / "point.h5"
    write_scan(scan_path, point_scan(setup, POINT, dtype=np.uint16))
    out = tmp / "recon.h5"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["reconstruct", str(scan_path), "--out", str(out), "--voxel-size", "0.004", "--box", *BOX,
                     "--figure"])
    return code, stdout.getvalue(), stderr.getvalue(), out, tmp / "recon.png"


@pytest.mark.slow
def test_reconstruct_figure_draws_the_point_where_it_is(point_recon):
    """``reconstruct --figure`` writes recon.png beside recon.h5. For a point scatterer at negative x and
    positive y (the surface it leaves is a small cap around it) the depth panel of the same figure puts
    that cap around the point, its centre within one 4 mm voxel, at the point's distance from the wall (a
    mirrored panel would put it 40 mm right and 30 mm down)."""
    code, out_text, err_text, out, png = point_recon
    assert code == 0, err_text
    assert str(png) in out_text and png.read_bytes().startswith(b"\x89PNG")
    data, xs, ys = _pixels(reconstruction_figure(read_reconstruction(out)).axes[0].images[0])
    rows, cols = np.nonzero(np.isfinite(data))
    assert len(rows) > 0
    p_mm = POINT[0] * 1e3
    assert abs(xs[cols].mean() - p_mm[0]) < 4 and abs(ys[rows].mean() - p_mm[1]) < 4
    assert np.all(np.abs(data[rows, cols] - p_mm[2]) < 4)


@pytest.mark.slow
def test_intensity_panel_of_a_point_scatterer_peaks_at_its_world_xy(point_recon):
    """The intensity panel (b) of the point's reconstruction: its brightest pixel lies where the filtered
    volume's brightest voxel is (within half a 4 mm voxel and a pixel), within the bright spot around the
    point's world x, y (30 positions × 64 pixels leave a spot of a few voxels whose brightest voxel is off
    its centre by up to two; a mirrored panel would be 50 mm off), and the half-maximum spot is centred
    on the point within a voxel; the filtered volume's negative side lobes (there are some) appear
    nowhere: every pixel is in [0, 1]."""
    code, _, err_text, out, _ = point_recon
    assert code == 0, err_text
    rec = read_reconstruction(out)
    assert float(rec.filtered.min()) < -0.05 * float(rec.filtered.max())     # the −∂²/∂w² filter's side lobes
    fig = reconstruction_figure(rec)
    (panel,) = [ax for ax in fig.axes if ax.get_title(loc="left").startswith("(b) intensity")]
    data, xs, ys = _pixels(panel.images[0])
    finite = data[np.isfinite(data)]
    assert finite.size > 100 and finite.min() >= 0.0 and finite.max() == pytest.approx(1.0)
    r, c = np.unravel_index(np.nanargmax(data), data.shape)
    peak_mm = rec.grid.voxel_to_world(np.array(np.unravel_index(np.argmax(rec.filtered), rec.grid.shape),
                                               dtype=float)) * 1e3
    pixel_mm = (xs[1] - xs[0])
    voxel_mm = float(rec.grid.voxel_size[0]) * 1e3
    assert abs(xs[c] - peak_mm[0]) <= voxel_mm / 2 + pixel_mm and abs(ys[r] - peak_mm[1]) <= voxel_mm / 2 + pixel_mm
    p_mm = POINT[0] * 1e3
    assert np.hypot(xs[c] - p_mm[0], ys[r] - p_mm[1]) < 2.5 * voxel_mm
    spot_r, spot_c = np.nonzero(data > 0.5)
    assert abs(xs[spot_c].mean() - p_mm[0]) < voxel_mm and abs(ys[spot_r].mean() - p_mm[1]) < voxel_mm


def test_reconstruct_figure_refuses_an_existing_figure_before_any_work(tmp_path, capsys):
    """Without --overwrite an existing recon.png is refused in one line before the scan is even read (the
    scan named here does not exist), and the figure stays as it was; --out ending in .png is refused too,
    since the figure would replace the reconstruction."""
    old = tmp_path / "recon.png"
    old.write_bytes(b"an earlier figure")
    code = main(["reconstruct", str(tmp_path / "missing-scan.h5"), "--out", str(tmp_path / "recon.h5"), "--figure"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and str(old) in err and "--overwrite" in err
    assert old.read_bytes() == b"an earlier figure"
    code = main(["reconstruct", str(tmp_path / "missing-scan.h5"), "--out", str(tmp_path / "r.png"), "--figure"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "would draw over the reconstruction file" in err
