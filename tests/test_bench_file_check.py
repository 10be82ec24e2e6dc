"""Bench description files: `nlos-lab bench init` writes a commented template that `nlos-lab bench check`
accepts, the compact camera line reads like the explicit rows, an edited template runs a scan against the
simulated devices in another process, and each broken file is named by `check` in exactly one line, the same
line the reader refuses it with."""

import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from sim_devices_process import running_sim_devices

from nlos_lab.app.cli import main
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import Setup, TimeWindow, default_setup
from nlos_lab.io.benchfile import (
    bench_template,
    check_bench_description,
    load_bench_description,
    write_bench_description,
)
from nlos_lab.io.scanfile import read_scan
from nlos_lab.scan import CalibrationSpot
from nlos_lab.simulate import default_calibration_spot


def _check(path, capsys):
    """Exit status of `nlos-lab bench check PATH` and its stdout lines (the last is the summary)."""
    code = main(["bench", "check", str(path)])
    return code, capsys.readouterr().out.strip().splitlines()


def _set(text: str, key: str, value: str, *, table: str | None = None) -> str:
    """``text`` with the line ``key = ...`` (in ``[table]`` when given) set to ``key = value``."""
    start = 0 if table is None else text.index(f"[{table}]\n")
    match = re.compile(rf"^{re.escape(key)} = .*$", re.M).search(text, start)
    assert match, key
    return text[:match.start()] + f"{key} = {value}" + text[match.end():]


@pytest.fixture()
def template(tmp_path, capsys):
    path = tmp_path / "bench.toml"
    assert main(["bench", "init", str(path)]) == 0
    capsys.readouterr()
    return path


def test_init_writes_a_commented_template_that_check_accepts(template, capsys):
    text = template.read_text()
    data = tomllib.loads(text)
    assert set(data) >= {"laser_origin_m", "camera_origin_m", "wall_normal", "time_origin_s", "camera",
                         "calibration_spot"}
    # each value has a comment above it (or above its table) that gives its unit
    lines = text.splitlines()
    unit = {"laser_origin_m": "in m", "camera_origin_m": "in m", "wall_normal": "world frame", "time_origin_s": "in s",
            "fwhm_s": "in s", "dark_counts_per_bin": "dark counts", "start": "in m", "end": "in m",
            "pixels": "pixel count", "pixel": "pixel", "half_width_px": "pixels", "time_s": "in s",
            "counts": "counts", "wall_point_m": "in m"}
    seen = set()
    for i, line in enumerate(lines):
        key = re.match(r"^([a-z_]+) = ", line)
        if key:
            j = i - 1
            while not lines[j].startswith("#"):
                j -= 1
            block = []
            while j >= 0 and lines[j].startswith("#"):
                block.append(lines[j])
                j -= 1
            assert unit[key.group(1)] in " ".join(block), (key.group(1), block)
            seen.add(key.group(1))
    assert seen == set(unit)
    assert "z = 0" in text and "metres and seconds" in text.lower()
    code, out = _check(template, capsys)
    assert code == 0 and len(out) == 1 and out[0].startswith(f"OK: {template}: 672 camera pixels")
    # as written it is the paper's bench, the simulated rig's nominal geometry
    bench = load_bench_description(template)
    paper = default_setup()
    np.testing.assert_allclose(bench.geometry.wall_pixels, paper.wall_pixels, atol=1e-9)
    np.testing.assert_allclose(bench.geometry.laser_origin, paper.laser_origin)
    spot = bench.calibration_spot
    np.testing.assert_allclose(spot.wall_point, bench.geometry.wall_pixels[spot.pixel], atol=1e-9)


def test_init_refuses_to_overwrite_without_the_flag(template, capsys):
    template.write_text("# mine\n")
    assert main(["bench", "init", str(template)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert template.read_text() == "# mine\n"
    assert main(["bench", "init", str(template), "--overwrite"]) == 0
    assert template.read_text() == bench_template()


def test_files_written_by_sim_devices_read_as_before(tmp_path, capsys):
    """The explicit form (one row per pixel) reads exactly; the compact line gives the same pixels."""
    setup = default_setup(n_pixels=64)
    spot = default_calibration_spot(setup, counts=1000.0)
    explicit = write_bench_description(tmp_path / "explicit.toml", setup, 5.5e-9, spot, 0.5)
    bench = load_bench_description(explicit)
    np.testing.assert_array_equal(bench.geometry.wall_pixels, setup.wall_pixels)
    assert bench.calibration_spot == spot and bench.time_origin_s == 5.5e-9 and bench.dark_counts_per_bin == 0.5
    assert _check(explicit, capsys)[0] == 0
    text = explicit.read_text()
    rows = re.search(r"^wall_pixels_m = \[.*?^\]\n", text, re.M | re.S)
    first, last = setup.wall_pixels[0].tolist(), setup.wall_pixels[-1].tolist()
    compact = tmp_path / "compact.toml"
    compact.write_text(text[:rows.start()] + text[rows.end():].replace(
        "[calibration_spot]", f"[camera.line]\nstart = {first}\nend = {last}\npixels = 64\n\n[calibration_spot]"))
    np.testing.assert_allclose(load_bench_description(compact).geometry.wall_pixels, setup.wall_pixels, atol=1e-15)
    # with explicit rows, [camera.line] may declare the pixel count, which must match
    declared = tmp_path / "declared.toml"
    declared.write_text(text + "\n[camera.line]\npixels = 64\n")
    assert _check(declared, capsys)[0] == 0
    declared.write_text(text + "\n[camera.line]\npixels = 672\n")
    code, out = _check(declared, capsys)
    assert code == 2 and out[:-1] == [f"bench description {declared}: wall_pixels_m has 64 rows but [camera.line] "
                                      "pixels = 672; give one row per camera pixel"]


def _template_text() -> str:
    return bench_template()


def _explicit_text(tmp_path, pixels) -> str:
    setup = Setup(np.array([0.08, 0.0, 0.58]), np.array([-0.08, 0.0, 0.58]), pixels, pixels[:1],
                  np.array([0.0, 0.0, 1.0]), TimeWindow(5.5e-9, 1e-12, 1))
    spot = CalibrationSpot(2, 1, 5.6e-9, 100.0, tuple(pixels[2]))
    return write_bench_description(tmp_path / "explicit.toml", setup, 5.5e-9, spot).read_text()


BROKEN = {
    "missing key": (lambda t: re.sub(r"^time_origin_s = .*\n", "", t, flags=re.M), "missing time_origin_s"),
    "unknown key": (lambda t: "exposure_s = 0.01\n" + t, "unknown key 'exposure_s'"),
    "out of range": (lambda t: _set(t, "time_origin_s", "1.0"), "time_origin_s = 1.0 is outside"),
    "wrong type": (lambda t: _set(t, "pixels", '"672"', table="camera.line"), "pixels = '672' must be an integer"),
    "spot pixel beyond the line": (lambda t: _set(t, "pixel", "672", table="calibration_spot"),
                                   "pixel = 672.0 is outside"),
    "spot running off the line": (lambda t: _set(_set(t, "pixel", "669", table="calibration_spot"), "wall_point_m",
                                                 "[0.09925595, 0.0, 0.0]"),
                                  "pixels 665 to 673 (pixel 669 ± half_width_px 4) run off the camera line"),
    "spot wall point off the line": (lambda t: _set(t, "wall_point_m", "[0.0963, 0.05, 0.0]"),
                                     "from the camera line where its pixel 659 ± 4 looks"),
    "pixels off the wall plane": (lambda t: _set(t, "start", "[-0.0998, 0.0, 0.01]", table="camera.line"),
                                  "camera pixel 0 sees [-0.0998, 0, 0.01] m, 10 mm off the wall plane z = 0"),
    "laser behind the wall": (lambda t: _set(t, "laser_origin_m", "[0.08, 0.0, -0.58]"),
                              "laser_origin_m = [0.08, 0, -0.58] is behind the wall"),
    "camera on the wall": (lambda t: _set(t, "camera_origin_m", "[-0.08, 0.0, 0.0]"),
                           "camera_origin_m = [-0.08, 0, 0] is behind the wall"),
    "wall normal not unit": (lambda t: _set(t, "wall_normal", "[0.0, 0.0, 2.0]"), "has length 2; it must be a unit"),
    "zero-length line": (lambda t: _set(t, "end", "[-0.09985119047619, 0.0, 0.0]", table="camera.line"),
                         "start and end are the same point"),
    "too few pixels": (lambda t: _set(t, "pixels", "1", table="camera.line"), "pixels = 1.0 is outside"),
    "both forms": (lambda t: "wall_pixels_m = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]\n" + t, "keep one of them"),
    "no pixels at all": (lambda t: re.sub(r"\[camera\.line\]\n(.*\n){3}", "", t), "missing wall_pixels_m"),
    "calibration spot value missing": (lambda t: re.sub(r"^counts = .*\n", "", t, flags=re.M),
                                       "[calibration_spot]: missing counts"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BROKEN))
def test_each_broken_template_is_named_in_exactly_one_line(tmp_path, capsys, name):
    edit, expected = BROKEN[name]
    text = edit(_template_text())
    assert text != _template_text()
    path = tmp_path / "broken.toml"
    path.write_text(text)
    code, out = _check(path, capsys)
    assert code == 2, out
    defects, summary = out[:-1], out[-1]
    assert len(defects) == 1, defects
    assert expected in defects[0] and str(path) in defects[0]
    assert summary == f"{path}: 1 defect"
    # the reader and the check are one pass: the reader refuses with the very line `check` printed, except for
    # the spot's wall point, which is recorded but never used, so the reader tolerates it
    if name == "spot wall point off the line":
        assert load_bench_description(path).calibration_spot.pixel == 659
    else:
        with pytest.raises(InvalidParameterError) as err:
            load_bench_description(path)
        assert str(err.value) == defects[0]


def test_a_pixel_line_out_of_order_is_named(tmp_path, capsys):
    pixels = np.array([[x, 0.0, 0.0] for x in (-0.03, -0.02, -0.01, 0.01, 0.0, 0.02, 0.03)])
    path = tmp_path / "bench.toml"
    path.write_text(_explicit_text(tmp_path, pixels))
    code, out = _check(path, capsys)
    assert code == 2 and len(out) == 2
    assert "the camera pixel line does not increase at pixel 4" in out[0]
    pixels[[3, 4]] = pixels[[4, 3]]
    path.write_text(_explicit_text(tmp_path, pixels))
    assert _check(path, capsys)[0] == 0


def test_check_names_every_defect_of_a_file(tmp_path, capsys):
    text = _set(_set(_template_text(), "laser_origin_m", "[0.08, 0.0, -0.58]"), "fwhm_s", "-1.0")
    text = re.sub(r"^half_width_px = .*\n", "", text, flags=re.M)
    path = tmp_path / "bench.toml"
    path.write_text(text)
    code, out = _check(path, capsys)
    assert code == 2 and out[-1] == f"{path}: 3 defects"
    assert [k for k in ("fwhm_s", "missing half_width_px", "laser_origin_m") if any(k in line for line in out[:-1])] \
        == ["fwhm_s", "missing half_width_px", "laser_origin_m"]
    assert [d.key for d in check_bench_description(path)[1]] == ["fwhm_s", "calibration_spot.half_width_px",
                                                                 "laser_origin_m"]


def test_check_of_a_file_that_is_not_there_or_not_toml_is_one_line(tmp_path, capsys):
    code, out = _check(tmp_path / "none.toml", capsys)
    assert code == 2 and "does not exist" in out[0] and len(out) == 2
    (tmp_path / "bad.toml").write_text("laser_origin_m = [0.08,\n")
    code, out = _check(tmp_path / "bad.toml", capsys)
    assert code == 2 and len(out) == 2 and "bad.toml" in out[0]


@pytest.mark.slow
def test_an_edited_template_runs_a_preview_scan_on_the_simulated_devices(tmp_path, capsys):
    """The operator's way: init, fill in the measured values, check, scan."""
    sim_bench = tmp_path / "sim_bench.toml"
    with running_sim_devices(tmp_path / "sim.log", "--scene", "patch", "--write-bench", sim_bench,
                             "--duration-s", 120, "--link-dir", tmp_path) as log:
        pty = re.search(r"pty (\S+)", log).group(1)
        bridge = re.search(r"TCP bridge (\S+)", log).group(1)
        camera = re.search(r"camera SC-1 (\S+):", log).group(1)
        measured = tomllib.loads(sim_bench.read_text())
        bench = tmp_path / "bench.toml"
        assert main(["bench", "init", str(bench)]) == 0
        text = bench.read_text()
        # the rig's window is fitted to its scene: its time origin and spot time are what the lab would measure
        text = _set(text, "time_origin_s", repr(measured["time_origin_s"]))
        for key in ("time_s", "counts"):
            text = _set(text, key, repr(measured["calibration_spot"][key]), table="calibration_spot")
        bench.write_text(text)
        capsys.readouterr()
        code, out = _check(bench, capsys)
        assert code == 0 and out[0].startswith("OK:"), out
        out_file = tmp_path / "preview.h5"
        res = subprocess.run([sys.executable, "-m", "nlos_lab", "scan", "--protocol", "preview",
                              "--galvo", pty, "--camera", camera, "--camera-sim", bridge, "--bench", str(bench),
                              "--out", str(out_file)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    scan = read_scan(out_file)
    assert scan.acquired.all() and scan.setup.n_positions == 12 and scan.images.max() > 100
    np.testing.assert_allclose(scan.setup.wall_pixels, np.asarray(measured["wall_pixels_m"]), atol=1e-9)
