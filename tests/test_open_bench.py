"""The one bench opener (nlos_lab.app.bench.open_bench), which the command line, scripts and the GUI share:
what it refuses before anything is started, and a real bench opened from a bench description over the
camera bridge, as `nlos-lab sim-devices` serves it."""

import numpy as np
import pytest

from nlos_lab.app import scripting
from nlos_lab.app.bench import SimBench, open_bench, real_geometry
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import default_setup
from nlos_lab.io.benchfile import write_bench_description
from nlos_lab.simulate import default_calibration_spot


def test_a_real_bench_without_a_geometry_source_is_refused():
    """The devices cannot tell where the wall pixels are; the paper's nominal bench is never assumed."""
    for opener in (open_bench, scripting.open_bench):
        with pytest.raises(InvalidParameterError, match="needs its measured geometry") as err:
            opener(galvo="/dev/ttyUSB0", camera="1209:5c01")
        assert "nominal bench is not assumed" in str(err.value) and "\n" not in str(err.value)


def test_unclear_bench_requests_are_refused_with_what_is_wrong(tmp_path):
    with pytest.raises(InvalidParameterError, match="a real bench needs camera"):
        open_bench(galvo="/dev/ttyUSB0")
    with pytest.raises(InvalidParameterError, match="do not go with sim=True"):
        open_bench(sim=True, galvo="/dev/ttyUSB0")
    with pytest.raises(InvalidParameterError, match="one source of the bench geometry, not bench_file and "
                                                    "geometry_scan"):
        real_geometry(bench_file=tmp_path / "a.toml", geometry_scan=tmp_path / "b.h5")
    setup = default_setup(n_pixels=8, n_bins=16)
    with pytest.raises(InvalidParameterError, match="also needs time_origin_s, calibration_spot"):
        real_geometry(geometry=setup)


def test_a_real_bench_from_a_bench_file_over_the_camera_bridge(tmp_path):
    """The path of `nlos-lab scan --galvo --camera --camera-sim --bench`: the GD-2 driver on the rig's pty,
    the SC-1 driver through the bridge, the geometry exactly as the bench file states it."""
    from nlos_lab.sim_devices.run_rig import start_rig

    rig = start_rig("patch", n_pixels=32, n_bins=64, remoteex_port=None)
    try:
        r = rig.rig
        path = write_bench_description(tmp_path / "bench.toml", r.setup, r.time_origin_s, r.calibration_spot,
                                       r.noise.dark_counts_per_bin)
        with scripting.open_bench(galvo=rig.galvo_pty, camera=rig.camera_usb_id, camera_sim=rig.camera_address,
                                  bench_file=path) as bench:
            assert not isinstance(bench, SimBench) and bench.provenance == {}
            np.testing.assert_array_equal(bench.geometry.wall_pixels, r.setup.wall_pixels)
            assert bench.time_origin_s == r.time_origin_s and bench.calibration_spot.pixel == r.calibration_spot.pixel
            bench.galvo.open()
            bench.camera.open()
            assert (bench.camera.n_pixels, bench.camera.n_bins) == (32, 64)
            assert "GD2" in bench.galvo.identity.model and len(bench.close_hooks) == 1   # the bridge's sockets
    finally:
        rig.stop()


def test_the_simulated_bench_and_a_geometry_given_as_values():
    with open_bench(sim=True, scene="patch", seed=4, n_pixels=32, n_bins=64) as bench:
        assert isinstance(bench, SimBench)
        assert bench.provenance["simulation_scene"] == "patch" and bench.provenance["simulation_seed"] == 4
    with pytest.raises(InvalidParameterError, match="transport must be 'pty' or 'tcp'"):
        open_bench(sim=True, transport="usb")
    setup = default_setup(n_pixels=4, n_bins=8)
    assert real_geometry(geometry=setup, time_origin_s=1e-9,
                         calibration_spot=default_calibration_spot(setup, counts=1.0)).time_origin_s == 1e-9


def test_devices_probe_reaches_the_camera_as_a_scan_does(capsys):
    """`nlos-lab devices probe --camera VID:PID --camera-sim HOST:PORT` takes the camera's transport from the
    same place as a scan (the bridge to `nlos-lab sim-devices`) and prints what the camera says."""
    from nlos_lab.sim_devices.run_rig import start_rig

    from nlos_lab.app.cli import main

    rig = start_rig("patch", n_pixels=32, n_bins=64, remoteex_port=None)
    try:
        assert main(["devices", "probe", "--galvo", rig.galvo_pty, "--camera", rig.camera_usb_id,
                     "--camera-sim", rig.camera_address]) == 0
    finally:
        rig.stop()
    out = capsys.readouterr().out
    assert "SC-1" in out and "GD2" in out
