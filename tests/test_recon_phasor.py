"""Phasor-field reconstruction: the definition (virtual pulse, two real backprojections, magnitude), its
linearity (incremental = batch), the refusal of unsampled wavelengths, and a patch found at its depth."""

import numpy as np
import pytest

from nlos_lab.app import cli_reconstruct as reconstruct_cli
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import C_M_PER_S, default_setup, fit_time_window
from nlos_lab.reconstruct import ReconParams, methods, preset, reconstruct
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.phasor import PhasorBackprojector, PhasorPulse, filter_transients, phasor_pulse
from nlos_lab.reconstruct.testing.reference import reference_backprojection
from nlos_lab.reconstruct.testing.synthetic import point_scan
from nlos_lab.scenes import patch
from nlos_lab.simulate import simulate_scan

pytestmark = pytest.mark.usefixtures("each_kernel")


def small_case():
    point = (0.01, -0.01, 0.25)
    setup = default_setup(n_positions=3, n_pixels=12, n_bins=160)
    setup, _ = fit_time_window(setup, np.array([point]))
    scan = point_scan(setup, [point], jitter_s=[0.0, 0.7e-12, -1.3e-12])
    grid = VoxelGrid.from_world_box([-0.006, -0.006, 0.242], [0.006, 0.006, 0.258], 0.004)
    return scan, grid


def numpy_pulse(wavelength_m, cycles, bin_path_m):
    """P(k·δ) = exp(2πi·kδ/λ)·exp(−(kδ)²/2σ²), σ = cycles·λ/6, k = −⌈3σ/δ⌉…⌈3σ/δ⌉, unit envelope sum."""
    sigma = cycles * wavelength_m / 6
    half = int(np.ceil(3 * sigma / bin_path_m))
    x = np.arange(-half, half + 1) * bin_path_m
    env = np.exp(-x**2 / (2 * sigma**2))
    return env * np.exp(2j * np.pi * x / wavelength_m) / env.sum()


def test_phasor_equals_a_plain_numpy_reference():
    """|Σ (r2 r3) · (h ⊛ P)(x)|: every transient convolved (np.convolve, "same") with the virtual pulse,
    real and imaginary parts backprojected by the slow float64 reference, then the magnitude. The
    kernels' result agrees to 1e-4 of the maximum."""
    scan, grid = small_case()
    setup = scan.setup
    wavelength, cycles = 0.008, 4.0
    taps = numpy_pulse(wavelength, cycles, C_M_PER_S * setup.time_bin_s)
    images = scan.images.astype(np.float64)
    field = np.array([[np.convolve(row, taps, mode="same") for row in img] for img in images])
    parts = [reference_backprojection(grid, setup.laser_spots, setup.laser_origin, setup.wall_pixels,
                                      setup.camera_origin, part, scan.jitter_s, setup.time_start_s,
                                      setup.time_bin_s) for part in (field.real, field.imag)]
    expected = np.hypot(*parts)
    pb = PhasorBackprojector(setup, grid, phasor_pulse(ReconParams(wavelength_m=wavelength, pulse_cycles=cycles),
                                                       setup.time_bin_s))
    pb.add_scan(scan)
    np.testing.assert_allclose(pb.heatmap, expected, rtol=0, atol=1e-4 * expected.max())


def test_fft_filter_equals_np_convolve():
    """The FFT filter is the centred linear convolution, including the window's edges."""
    rng = np.random.default_rng(3)
    rows = rng.random((5, 97))
    taps = PhasorPulse(0.006, 3.0, 6e-4).taps()
    expected = np.array([np.convolve(r, taps, mode="same") for r in rows])
    np.testing.assert_allclose(filter_transients(rows, taps), expected, rtol=0, atol=1e-12)


def test_incremental_equals_batch():
    """Backprojection is linear: adding positions one by one accumulates the same complex volume."""
    scan, grid = small_case()
    pulse = phasor_pulse(ReconParams(wavelength_m=0.008), scan.setup.time_bin_s)
    batch = PhasorBackprojector(scan.setup, grid, pulse)
    batch.add_scan(scan)
    one = PhasorBackprojector(scan.setup, grid, pulse)
    for i in (2, 0, 1):
        one.add_position(i, scan.corrected_image(i), scan.jitter_s[i])
    np.testing.assert_allclose(one.complex_volume, batch.complex_volume, rtol=0,
                               atol=1e-6 * np.abs(batch.complex_volume).max())
    with pytest.raises(InvalidParameterError, match="already added"):
        one.add_position(1, scan.corrected_image(1), scan.jitter_s[1])
    assert one.positions_added == [2, 0, 1]


def test_a_wavelength_shorter_than_two_bins_is_refused():
    """2 ps bins are 0.6 mm of path: λ = 1 mm cannot be carried; with time downsampling 2, neither 2 mm."""
    scan, _ = small_case()
    with pytest.raises(InvalidParameterError, match="shorter than two time bins"):
        reconstruct(scan, ReconParams(method="phasor", wavelength_m=1e-3), box=[-0.01, 0.01, -0.01, 0.01, 0.24, 0.26])
    with pytest.raises(InvalidParameterError, match="time downsampling"):
        phasor_pulse(ReconParams(wavelength_m=2e-3), scan.setup.time_bin_s, time_factor=2)
    assert phasor_pulse(ReconParams(wavelength_m=1.3e-3), scan.setup.time_bin_s).wavelength_m == 1.3e-3


def test_defaults_follow_voxel_and_bin():
    """Default λ = max(4 voxels, 4 downsampled bins of path); default 3 cycles."""
    p = phasor_pulse(ReconParams(voxel_size_m=3e-3), 2e-12)
    assert p.wavelength_m == pytest.approx(0.012) and p.cycles == 3.0
    p = phasor_pulse(ReconParams(voxel_size_m=1e-3), 2e-12, time_factor=4)
    assert p.wavelength_m == pytest.approx(4 * 4 * C_M_PER_S * 2e-12)


@pytest.mark.parametrize("bad", [{"method": "fourier"}, {"wavelength_m": -1.0}, {"wavelength_m": float("nan")},
                                 {"pulse_cycles": 0.5}, {"pulse_cycles": True}])
def test_bad_method_parameters_are_refused(bad):
    with pytest.raises(InvalidParameterError):
        ReconParams(**bad)


@pytest.mark.slow
def test_patch_is_found_at_its_depth_and_the_file_records_the_pulse(tmp_path, capsys):
    """The 2 cm patch at 25 cm (forward model, noise; 24 positions × 168 pixels) by ``--method phasor``
    from the command line: the median depth of its surface points is within one fine voxel (3 mm) of
    25 cm, and ``parameters`` records the method and the pulse used."""
    from nlos_lab.io.scanfile import write_scan
    from nlos_lab.reconstruct.recfile import read_reconstruction

    scan = simulate_scan(patch(), default_setup(n_positions=24, n_pixels=168), seed=1)
    src = tmp_path / "scan.h5"
    write_scan(src, scan)
    out = tmp_path / "recon.h5"
    args = reconstruct_cli.parse_args([str(src), "--out", str(out), "--method", "phasor"])
    assert reconstruct_cli.run(args) == 0
    recon = read_reconstruction(out)
    assert recon.parameters["method"] == "phasor"
    assert recon.parameters["wavelength_m"] == pytest.approx(0.012)
    assert recon.parameters["pulse_cycles"] == 3.0
    pts = recon.points
    assert len(pts) >= 10
    assert abs(np.median(pts[:, 2]) - 0.25) <= 0.003
    assert np.all(np.abs(pts[:, :2]) <= 0.01 + 0.01)


def test_bad_method_on_the_command_line_exits_2(tmp_path, capsys):
    args = reconstruct_cli.parse_args([str(tmp_path / "none.h5"), "--out", str(tmp_path / "r.h5"),
                                       "--method", "sonar"])
    assert reconstruct_cli.run(args) == 2
    assert f"unknown method 'sonar'; choose one of {', '.join(methods.choices())}" in capsys.readouterr().err


def test_preset_balanced_phasor_on_a_paired_capture():
    """Phasor runs on paired captures through the paired kernel: a point's magnitude peaks at its voxel."""
    from nlos_lab.geometry import Setup, TimeWindow
    from nlos_lab.scan import Scan

    n = 8
    xs = np.linspace(-0.15, 0.15, n)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n, n))], axis=-1).reshape(-1, 3)
    setup = Setup([0.1, 0.0, 0.6], [-0.1, 0.0, 0.6], spots, spots, [0, 0, 1.0], TimeWindow(0.0, 4e-12, 1))
    point = np.array([0.0, 0.0, 0.25])
    d = setup.path_lengths(point).diagonal()
    setup = setup.with_window(TimeWindow(d.min() / C_M_PER_S - 40 * 4e-12, 4e-12, 256))
    from nlos_lab.reconstruct.testing.synthetic import point_images
    full = point_images(setup, [point])
    images = np.stack([full[i, i][None, :] for i in range(len(spots))]).astype(np.float32)
    scan = Scan(setup=setup, images=images, acquired=np.ones(len(spots), bool), jitter_s=np.zeros(len(spots)),
                power=np.ones(len(spots)), layout="paired")
    recon = reconstruct(scan, preset("balanced").with_(method="phasor"), box=[-0.03, 0.03, -0.03, 0.03, 0.22, 0.28])
    peak = recon.grid.voxel_to_world(np.unravel_index(np.argmax(recon.heatmap), recon.grid.shape))
    assert np.linalg.norm(peak - point) <= np.max(recon.grid.voxel_size) * 1.5
    assert recon.parameters["kernel"] == "paired"


def test_live_phasor_position_by_position_equals_batch():
    """The live worker accumulates the complex volume as positions arrive (any order): its final |V|
    equals the batch pipeline's phasor heatmap on the same grid; f-k has no live form and is refused."""
    from nlos_lab.reconstruct.live import LiveReconstruction

    scan, grid = small_case()
    params = ReconParams(method="phasor", wavelength_m=0.008, pixel_factor=1)
    live = LiveReconstruction(scan.setup, params=params, grid=grid, min_interval_s=1e9)
    for i in (1, 2, 0):
        live.submit(i, scan.corrected_image(i), scan.jitter_s[i])
    snap = live.close()
    assert live.error is None and snap.positions == 3
    batch = reconstruct(scan, params, grid=grid)
    np.testing.assert_allclose(snap.heatmap, batch.heatmap, rtol=0, atol=1e-5 * batch.heatmap.max())
    np.testing.assert_array_equal(snap.filtered, snap.heatmap)
    with pytest.raises(InvalidParameterError, match="no live form"):
        LiveReconstruction(scan.setup, params=ReconParams(method="fk"), grid=grid)


def _dip(recon, separation_m, depth_m=0.25):
    """Along x through both patches: the lowest filtered value between the two peaks over the smaller peak
    (max over ±3 mm in y and ±6 mm in depth, 1.5 mm steps). Below 0.75: two objects told apart."""
    filt = np.clip(recon.filtered, 0, None)
    xs = np.arange(-0.05, 0.0501, 0.0015)
    prof = []
    for x in xs:
        pts = np.array([[x, y, depth_m + dz] for y in (-0.003, 0.0, 0.003) for dz in np.arange(-0.006, 0.0061, 0.0015)])
        idx = np.round(recon.grid.world_to_voxel(pts)).astype(int)
        ok = np.all((idx >= 0) & (idx < np.asarray(recon.grid.shape)), axis=1)
        prof.append(filt[tuple(idx[ok].T)].max() if ok.any() else 0.0)
    prof = np.array(prof)
    ia, ib = np.argmin(abs(xs + separation_m / 2)), np.argmin(abs(xs - separation_m / 2))
    peak = min(prof[ia - 2:ia + 3].max(), prof[ib - 2:ib + 3].max())
    return prof[ia:ib + 1].min() / peak


@pytest.mark.slow
def test_phasor_tells_apart_patches_closer_than_backprojection_does():
    """Two 1 cm patches at 25 cm, 3 cm apart along x (forward model, noise, 24 positions × 168 pixels,
    balanced, the same box): phasor's magnitude dips to ≤ 0.75 of the peaks between them, bp's −∂²/∂w²
    does not. Measured with this scene (dip ratio bp / phasor, default pulse λ = 12 mm, 3 cycles): 2.0 cm
    0.85 / 0.81, 2.5 cm 0.86 / 0.57, 3.0 cm 0.84 / 0.38, 3.5 cm 0.66 / 0.26, 4.0 cm 0.52 / 0.19: phasor
    separates them from 2.5 cm, bp from 3.5 cm."""
    sep = 0.03
    a, b = patch(centre=(-sep / 2, 0, 0.25), size_m=0.01), patch(centre=(sep / 2, 0, 0.25), size_m=0.01)
    from nlos_lab.scenes import Scene
    scene = Scene("two", *(np.concatenate([getattr(a, k), getattr(b, k)])
                           for k in ("points", "normals", "areas", "albedo")))
    scan = simulate_scan(scene, default_setup(n_positions=24, n_pixels=168), seed=2)
    box = [-0.06, 0.06, -0.03, 0.03, 0.22, 0.28]
    dips = {m: _dip(reconstruct(scan, preset("balanced").with_(method=m), box=box), sep) for m in ("bp", "phasor")}
    assert dips["phasor"] <= 0.75 < dips["bp"], dips


@pytest.mark.slow
def test_letters_each_at_its_true_depth_by_phasor():
    """Letters I, T, I at 22, 24, 26 cm (30 positions × 336 pixels, noise), ``--method phasor`` with the
    coarse pass: each letter's dominant depth (mode of the surface depths on its footprint) within one
    balanced voxel (3 mm) of the truth, in the right order."""
    from nlos_lab.reconstruct.accuracy import dominant_depth, on_footprint
    from nlos_lab.scenes import LETTERS_DEPTH_M, make_scene

    scene = make_scene("letters-iti")
    scan = simulate_scan(scene, setup=default_setup(n_positions=30, n_pixels=336), seed=2)
    recon = reconstruct(scan, preset("balanced").with_(method="phasor"))
    depths = []
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = on_footprint(recon.points, scene.points[scene.part == k])
        assert on.sum() >= 10, f"letter {k}: only {on.sum()} surface points on its footprint"
        depths.append(dominant_depth(recon.points[on, 2]))
        assert depths[-1] == pytest.approx(depth, abs=0.003), f"letter {k}"
    assert depths[0] < depths[1] < depths[2]
