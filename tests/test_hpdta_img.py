"""HPD-TA ITEX ``.img`` streak images: the layout byte by byte, a set of them imported as a scan file equal to
the one the sequencer recorded, and damaged files refused with one line naming the file.

Round trip: a short scan runs through the sequencer with the GD-2 and RemoteEx drivers on the simulated
rig; after each accepted position HPD-TA (the simulator) saves its current image with ``ImgSave``. The
images, a bench description and a manifest of the laser spots then go through ``nlos-lab convert``;
geometry, raw images, time window and non-linear time axis, background and calibration spot must equal
the sequencer's file. (Jitter and power are the sequencer's own calibration-spot analysis, which HPD-TA
does not make: the import records 0 and 1.)
"""

import struct
import subprocess
import sys

import numpy as np
import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from nlos_lab.drivers.remoteex import RemoteExCamera
from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.serve import start_galvo_servers
from protocol_texts import protocol_text

from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import Bench, ScanRunner
from nlos_lab.errors import ImgFileError
from nlos_lab.io.benchfile import write_bench_description
from nlos_lab.io.hpdta_img import ImgFile, import_img_set, read_img, write_img
from nlos_lab.io.scanfile import read_scan

PROTOCOL = protocol_text("img-roundtrip", positions=4, camera={"time_range_s": 1e-9, "trigger_delay_s": 2e-11})


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "nlos_lab", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("img")
    rig = Rig("patch", seed=3, n_pixels=24, n_bins=128)
    galvo = SimGD2()
    rig.attach_galvo(galvo)
    pty, _tcp, stop_galvo = start_galvo_servers(galvo)
    sim = SimRemoteEx.from_rig(rig).start()
    camera = RemoteExCamera("127.0.0.1", sim.port)
    bench = Bench(galvo=GD2Galvo(pty), camera=camera, geometry=rig.setup, time_origin_s=rig.time_origin_s,
                  calibration_spot=rig.calibration_spot, dark_counts_per_bin=rig.noise.dark_counts_per_bin,
                  close_hooks=[stop_galvo, sim.stop])

    def on_event(ev):
        if ev.kind == "accepted":        # HPD-TA's current image is the frame just written
            camera.save_image(str(folder / f"spot{ev.position:03d}.img"))

    with bench:
        outcome = ScanRunner(parse_protocol(PROTOCOL), bench, folder / "scan.h5", on_event=on_event).run()
    assert outcome.state == "done", outcome.reason
    write_bench_description(folder / "bench.toml", rig.setup, rig.time_origin_s, rig.calibration_spot,
                            rig.noise.dark_counts_per_bin)
    scan = read_scan(folder / "scan.h5")
    lines = ['bench = "bench.toml"']
    for i, spot in enumerate(scan.setup.laser_spots):
        lines += ["[[image]]", f'file = "spot{i:03d}.img"', f"spot_m = [{', '.join(repr(float(v)) for v in spot)}]"]
    (folder / "set.toml").write_text("\n".join(lines) + "\n")
    return folder, scan


@pytest.mark.slow
def test_imported_set_equals_the_sequencers_scan(recorded, tmp_path):
    folder, scan = recorded
    out = tmp_path / "imported.h5"
    res = _cli("convert", folder / "set.toml", out)
    assert res.returncode == 0, res.stderr
    got = read_scan(out)
    a, b = got.setup, scan.setup
    for name in ("laser_origin", "camera_origin", "wall_pixels", "laser_spots", "wall_normal"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.time_start_s, a.time_bin_s, a.n_bins) == (b.time_start_s, b.time_bin_s, b.n_bins)
    assert got.images.dtype == scan.images.dtype and np.array_equal(got.images, scan.images)
    assert scan.time_axis_s is not None and np.array_equal(got.time_axis_s, scan.time_axis_s)
    assert np.array_equal(got.background, scan.background) and got.acquired.all() and scan.acquired.all()
    assert got.calibration_spot == scan.calibration_spot
    assert scan.images.max() > 100                     # a lit scene, not empty frames


@pytest.mark.slow
def test_saved_img_carries_the_settings_and_the_scaling_table(recorded):
    folder, scan = recorded
    img = read_img(folder / "spot000.img")
    assert img.pixels.shape == (128, 24) and img.pixels.dtype == np.dtype("<u2")    # rows of time
    assert img.time_range_s == pytest.approx(1e-9) and img.trigger_delay_s == pytest.approx(2e-11)
    assert img.mode == "Operate" and img.sections["Application"]["Software"] == "HPD-TA"
    assert np.array_equal(scan.setup.time_start_s + img.time_axis_s, scan.time_axis_s)


def _sample(tmp_path, **kw):
    rows = (np.arange(6 * 4, dtype=np.uint16).reshape(6, 4) * 1000 + 7)
    img = ImgFile(pixels=rows, time_axis_s=np.array([0.1, 0.25, 0.4, 0.6, 0.75, 0.9]) * 1e-9, time_range_s=1e-9,
                  mcp_gain=40, mode="Operate", exposure_s=0.01, n_exposures=3, trigger_delay_s=0.0, **kw)
    return write_img(tmp_path / "a.img", img), rows


def test_layout_byte_by_byte(tmp_path):
    path, rows = _sample(tmp_path)
    data = path.read_bytes()
    magic, comment_len, width, height, x_off, y_off, ftype = struct.unpack_from("<2s6H", data)
    assert (magic, width, height, x_off, y_off, ftype) == (b"IM", 4, 6, 0, 0, 2)
    assert data[14:64] == bytes(50)                            # reserved
    comment = data[64:64 + comment_len].decode("ascii")
    assert comment.startswith('[Application],Software="HPD-TA"') and "\r\n[Streak camera]," in comment
    assert 'Time Range="1 ns"' in comment and "MCP Gain=40" in comment and "NrExposure=3" in comment
    start = 64 + comment_len
    assert np.array_equal(np.frombuffer(data, "<u2", 24, start).reshape(6, 4), rows)
    table_at = start + 48
    assert f'ScalingYScalingFile="#{table_at:09d},0006"' in comment and len(data) == table_at + 24
    assert np.allclose(np.frombuffer(data, "<f4", 6, table_at), [0.1, 0.25, 0.4, 0.6, 0.75, 0.9])
    back = read_img(path)
    assert np.array_equal(back.pixels, rows) and back.mcp_gain == 40 and back.n_exposures == 3
    assert back.exposure_s == pytest.approx(0.01)


@pytest.mark.parametrize("keep, match", [
    (40, "shorter than the 64-byte ITEX header"),
    (70, "comment length .* runs past the end"),
    (-30, r"pixels of 2 bytes need \d+ bytes, the file has"),
    (-4, "the scaling table needs bytes"),
])
def test_truncated_files_are_refused_naming_the_file(tmp_path, keep, match):
    path, _ = _sample(tmp_path)
    data = path.read_bytes()
    if keep < 0:
        pixel_end = len(data) - 24
        keep = pixel_end + keep if keep == -30 else len(data) + keep
    path.write_bytes(data[:keep])
    with pytest.raises(ImgFileError, match=match) as info:
        read_img(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def _patch(data: bytes, offset: int, new: bytes) -> bytes:
    return data[:offset] + new + data[offset + len(new):]


@pytest.mark.parametrize("damage, match", [
    (lambda d: _patch(d, 0, b"XM"), "not the ITEX magic"),
    (lambda d: _patch(d, 12, struct.pack("<H", 7)), "file type 7 is unknown"),
    (lambda d: _patch(d, 4, struct.pack("<H", 0)), "image size 0 x 6"),
    (lambda d: _patch(d, 70, b"\xff"), "not ASCII"),
    (lambda d: d.replace(b"#0000", b"#9999", 1), "the scaling table needs bytes|overlaps"),
    (lambda d: d[:-8] + struct.pack("<2f", 0.5, 0.2), "not a finite, strictly increasing"),
    (lambda d: d.replace(b"[Streak camera]", b"Streak camera]X", 1), "does not start with"),
])
def test_corrupted_files_are_refused_naming_the_file(tmp_path, damage, match):
    path, _ = _sample(tmp_path)
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(ImgFileError, match=match) as info:
        read_img(path)
    assert str(path) in str(info.value)


@pytest.mark.slow
def test_convert_refuses_a_damaged_member_of_the_set_with_one_line(recorded, tmp_path):
    folder, _ = recorded
    import shutil

    for f in folder.glob("*.img"):
        shutil.copy(f, tmp_path / f.name)
    shutil.copy(folder / "bench.toml", tmp_path / "bench.toml")
    shutil.copy(folder / "set.toml", tmp_path / "set.toml")
    victim = tmp_path / "spot002.img"
    victim.write_bytes(victim.read_bytes()[:-1000])
    res = _cli("convert", tmp_path / "set.toml", tmp_path / "out.h5")
    assert res.returncode == 2
    line = res.stderr.strip()
    assert "\n" not in line and "spot002.img" in line and "truncated" in line
    assert not (tmp_path / "out.h5").exists()


@pytest.mark.parametrize("manifest, match", [
    ('[[image]]\nfile = "a.img"\nspot_m = [0, 0, 0]\n', "needs bench"),
    ('bench = "bench.toml"\n', "at least one"),
    ('bench = "bench.toml"\n[[image]]\nfile = "a.img"\nspot_m = [0, 0]\n', "three finite numbers"),
    ('bench = "bench.toml"\nextra = 1\n', "unknown key 'extra'"),
])
def test_bad_manifests_are_refused(recorded, tmp_path, manifest, match):
    folder, _ = recorded
    (tmp_path / "bench.toml").write_text((folder / "bench.toml").read_text())
    _sample(tmp_path)
    (tmp_path / "set.toml").write_text(manifest)
    with pytest.raises(ImgFileError, match=match):
        import_img_set(tmp_path / "set.toml")


def test_an_image_that_does_not_fit_the_bench_is_refused(recorded, tmp_path):
    folder, _ = recorded
    (tmp_path / "bench.toml").write_text((folder / "bench.toml").read_text())
    _sample(tmp_path)                                   # 4 pixels per row; the bench has 24 wall pixels
    (tmp_path / "set.toml").write_text('bench = "bench.toml"\n[[image]]\nfile = "a.img"\nspot_m = [0.0, 0.1, 0.0]\n')
    with pytest.raises(ImgFileError, match="4 pixels per row, the bench description 24 wall pixels"):
        import_img_set(tmp_path / "set.toml")


@pytest.mark.slow
def test_a_scan_file_exports_as_an_img_set_that_imports_back_equal(recorded, tmp_path):
    folder, scan = recorded
    res = _cli("convert", folder / "scan.h5", tmp_path / "set.toml")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.toml", "set_000.img", "set_001.img", "set_002.img",
                                                           "set_003.img", "set_bench.toml"]
    res = _cli("convert", tmp_path / "set.toml", tmp_path / "back.h5")
    assert res.returncode == 0, res.stderr
    back = read_scan(tmp_path / "back.h5")
    assert np.array_equal(back.images, scan.images) and np.array_equal(back.setup.laser_spots, scan.setup.laser_spots)
    assert np.array_equal(back.setup.wall_pixels, scan.setup.wall_pixels)
    assert back.setup.time_start_s == scan.setup.time_start_s and back.setup.time_bin_s == scan.setup.time_bin_s
    assert np.allclose(back.time_axis_s, scan.time_axis_s, rtol=0, atol=1e-18)
    assert np.array_equal(back.background, scan.background)
    res = _cli("convert", folder / "scan.h5", tmp_path / "set.toml")
    assert res.returncode == 2 and "already exists" in res.stderr
