"""A hidden patch in a confocal y-tal capture is reconstructed at its true position.

The transients come from the project's forward model (third bounce, Lambertian cosines, the camera's
bin-integrated Gaussian response; :func:`render_paired` renders one laser spot and one sensor spot at a
time) with Poisson noise, written in y-tal's confocal layout (H (T, Sx, Sy), laser grid = sensor grid,
times in metres of optical path), read back through :func:`load_capture` and reconstructed by the whole
pipeline (coarse pass, fine pass, filter, confidence, surfaces) with no box given.
"""

import argparse

import h5py
import numpy as np
import pytest

from nlos_lab.app import cli_convert
from nlos_lab.app import cli_reconstruct as reconstruct_cli
from nlos_lab.forward import render_paired
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.io.capture import load_capture
from nlos_lab.reconstruct import preset, reconstruct
from nlos_lab.reconstruct.recfile import read_reconstruction
from nlos_lab.scenes import patch

BIN_S = 4e-12
LASER_XYZ = np.array([0.1, 0.0, 0.6])
SENSOR_XYZ = np.array([-0.1, 0.0, 0.6])


def _confocal_capture(path, centre, *, n=24, wall_m=0.30, size_m=0.04, accounts=True, n_bins=256, bin_s=BIN_S,
                      seed=0):
    xs = np.linspace(-wall_m / 2, wall_m / 2, n)
    grid = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n, n))], axis=-1)
    spots = grid.reshape(-1, 3)
    setup = Setup(LASER_XYZ, SENSOR_XYZ, spots, spots, np.array([0.0, 0.0, 1.0]), TimeWindow(0.0, bin_s, 1))
    d = setup.path_lengths(centre).diagonal()
    if not accounts:
        d = d - np.linalg.norm(spots - LASER_XYZ, axis=1) - np.linalg.norm(spots - SENSOR_XYZ, axis=1)
    t0 = float(d.min()) / C_M_PER_S - 30 * bin_s
    setup = setup.with_window(TimeWindow(t0, bin_s, n_bins))
    counts = render_paired(setup, patch(centre=tuple(centre), size_m=size_m), exclude_first_and_last=not accounts)
    counts = counts * (500.0 / counts.max())
    noisy = np.random.default_rng(seed).poisson(counts).astype(np.float32)
    with h5py.File(path, "w") as h5:
        h5["H"] = noisy[:, 0, :].T.reshape(n_bins, n, n)
        h5["H_format"] = np.int64(1)                                  # T_Sx_Sy
        h5["laser_grid_xyz"] = grid
        h5["sensor_grid_xyz"] = grid
        if accounts:
            h5["laser_xyz"], h5["sensor_xyz"] = LASER_XYZ, SENSOR_XYZ
        h5["delta_t"] = bin_s * C_M_PER_S                            # metres of optical path
        h5["t_start"] = t0 * C_M_PER_S
        h5["t_accounts_first_and_last_bounces"] = accounts
    return path


PITCH_M = 0.30 / 23
"""The scan pitch of the default capture: 24 spots over 30 cm."""


def _check_recovered(points, centre, size_m, depth_tol_m=0.003, lateral_tol_m=0.005, margin_m=0.008,
                     min_points=10):
    assert len(points) >= min_points
    depth = np.median(points[:, 2])
    assert abs(depth - centre[2]) <= depth_tol_m
    mid = np.median(points[:, :2], axis=0)
    assert np.linalg.norm(mid - centre[:2]) <= lateral_tol_m
    # the surface stays on the patch's footprint (grown by a voxel, or a scan pitch on the capture's lattice)
    assert np.all(np.abs(points[:, :2] - centre[:2]) <= size_m / 2 + margin_m)


def _check_on_lattice(recon, centre, size_m):
    """The default (auto) reconstruction of a confocal capture: the light-cone transform on the capture's own
    lattice, one column per scan point, the patch within one depth sample (3 mm) and one pitch laterally."""
    assert recon.parameters["method"] == "lct" and recon.parameters["own_grid"]
    _check_recovered(recon.points, centre, size_m, lateral_tol_m=PITCH_M, margin_m=PITCH_M, min_points=4)


@pytest.mark.slow
@pytest.mark.parametrize("accounts", [True, False])
def test_confocal_patch_is_recovered_at_its_position(tmp_path, accounts):
    """With t_start counting the first and last bounces, and without (then y-tal's paths are r2 + r3 only,
    and the capture gives no laser or sensor origin): the same patch, 4 cm at (3, −2, 25) cm, by the default
    method and by backprojection on a 3 mm grid."""
    centre = np.array([0.03, -0.02, 0.25])
    scan = load_capture(_confocal_capture(tmp_path / "c.h5", centre, accounts=accounts))
    assert scan.is_paired and scan.images.shape == (576, 1, 256)
    _check_on_lattice(reconstruct(scan, preset("balanced")), centre, 0.04)
    _check_recovered(reconstruct(scan, preset("balanced").with_(method="bp")).points, centre, 0.04)


@pytest.mark.slow
def test_wide_wall_capture_is_searched_over_its_wall(tmp_path):
    """A 1 m relay wall with a 6 cm patch 60 cm away, outside the paper's 40 cm search cube: the coarse pass
    searches a cube as wide as the wall in use (still 50 voxels a side) and finds it, for backprojection (the
    default method reconstructs confocal captures on their own lattice, which spans the wall anyway). 16 ps
    bins, so the 256-bin window (1.2 m of path) holds the returns from every spot."""
    centre = np.array([-0.2, 0.15, 0.6])
    path = _confocal_capture(tmp_path / "w.h5", centre, n=16, wall_m=1.0, size_m=0.06, bin_s=16e-12, seed=1)
    recon = reconstruct(load_capture(path), preset("fast").with_(method="bp"))
    assert recon.parameters["coarse"]["grid"]["voxel_size_m"][0] == pytest.approx(0.02)
    _check_recovered(recon.points, centre, 0.06, depth_tol_m=0.006, lateral_tol_m=0.01)


@pytest.mark.slow
def test_converted_capture_reconstructs_from_the_command_line(tmp_path, capsys):
    """``nlos-lab convert`` then ``nlos-lab reconstruct`` on the scan file it wrote."""
    centre = np.array([0.03, -0.02, 0.25])
    src = _confocal_capture(tmp_path / "c.h5", centre)
    parser = argparse.ArgumentParser(prog="nlos-lab")
    cli_convert.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["convert", str(src), str(tmp_path / "scan.h5")])
    assert args.func(args) == 0
    assert "576 paired measurements" in capsys.readouterr().out
    out = tmp_path / "recon.h5"
    assert reconstruct_cli.run(reconstruct_cli.parse_args([str(tmp_path / "scan.h5"), "--out", str(out)])) == 0
    _check_on_lattice(read_reconstruction(out), centre, 0.04)


@pytest.mark.slow
def test_reconstruct_reads_ytal_captures_directly(tmp_path):
    """`nlos-lab reconstruct` takes a y-tal confocal file as it is, without `convert` first."""
    centre = np.array([0.03, -0.02, 0.25])
    src = _confocal_capture(tmp_path / "c.h5", centre)
    out = tmp_path / "recon.h5"
    assert reconstruct_cli.run(reconstruct_cli.parse_args([str(src), "--out", str(out)])) == 0
    _check_on_lattice(read_reconstruction(out), centre, 0.04)
