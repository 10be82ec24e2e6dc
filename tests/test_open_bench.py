"""The one bench opener (nlos_lab.app.bench.open_bench), which the command line, scripts and the GUI share, and
the bench specs it opens: what they refuse before anything is started, and a real bench opened from a bench
description over the camera bridge, as `nlos-lab sim-devices` serves it."""

import numpy as np
import pytest

from nlos_lab.acquisition.bench_spec import RealBenchSpec, ResumedRigSpec, SimRigSpec
from nlos_lab.app import scripting
from nlos_lab.app.bench import SimBench, open_bench, real_geometry
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import MAX_SEED, default_setup
from nlos_lab.io.benchfile import BenchDescription, write_bench_description
from nlos_lab.simulate import default_calibration_spot


def test_a_real_bench_without_a_geometry_source_is_refused():
    """The devices cannot tell where the wall pixels are; the paper's nominal bench is never assumed."""
    assert scripting.open_bench is open_bench and scripting.RealBenchSpec is RealBenchSpec
    with pytest.raises(InvalidParameterError, match="needs its measured geometry") as err:
        RealBenchSpec(galvo="/dev/ttyUSB0", camera="1209:5c01")
    assert "nominal bench is not assumed" in str(err.value) and "\n" not in str(err.value)


def test_unclear_bench_requests_are_refused_with_what_is_wrong(tmp_path):
    with pytest.raises(InvalidParameterError, match="a real bench needs camera"):
        RealBenchSpec(galvo="/dev/ttyUSB0", bench_file=tmp_path / "a.toml")
    with pytest.raises(InvalidParameterError, match="one source of the bench geometry, not bench_file and "
                                                    "geometry_scan"):
        RealBenchSpec(galvo="g", camera="c", bench_file=tmp_path / "a.toml", geometry_scan=tmp_path / "b.h5")
    with pytest.raises(InvalidParameterError, match="geometry must be a BenchDescription"):
        RealBenchSpec(galvo="g", camera="c", geometry=default_setup(n_pixels=8, n_bins=16))
    with pytest.raises(InvalidParameterError, match="takes a SimRigSpec, ResumedRigSpec or RealBenchSpec"):
        open_bench({"sim": True})


@pytest.mark.parametrize("fields, message", [
    ({"seed": -1}, "seed must be an integer from 0 to"), ({"seed": MAX_SEED + 1}, "seed must be an integer from 0 to"),
    ({"seed": True}, "seed must be an integer"), ({"seed": 1.0}, "seed must be an integer"),
    ({"n_pixels": 0}, "n_pixels must be an integer 1 ... 65535"), ({"n_bins": 4}, "n_bins must be an integer 8"),
    ({"transport": "usb"}, "transport must be 'pty' or 'tcp'"), ({"scene": ""}, "scene must be a scene name"),
])
def test_a_simulated_rig_spec_refuses_what_no_rig_can_be(fields, message):
    """Checked when the spec is made: nothing is started for a request that cannot be opened."""
    with pytest.raises(InvalidParameterError, match=message):
        SimRigSpec(**fields)


def test_a_real_bench_file_is_not_resumed_on_the_simulated_rig(tmp_path):
    """A file without the simulated rig's provenance names the bench it needs instead."""
    from protocol_texts import tiny_protocol

    from nlos_lab.acquisition.protocols import parse_protocol
    from nlos_lab.acquisition.sequencer import ScanRunner
    from nlos_lab.errors import SequencerError

    out = tmp_path / "real.h5"
    with open_bench(SimRigSpec(n_pixels=32, n_bins=64)) as bench:
        bench.provenance.clear()          # as a real bench records it: no simulation attributes
        bench.ground_truth = None
        runner = ScanRunner(parse_protocol(tiny_protocol(2)), bench, out)
        runner.abort()
        runner.run()
    with pytest.raises(SequencerError, match="recorded on a real bench"):
        open_bench(ResumedRigSpec(out))


def test_a_real_bench_from_a_bench_file_over_the_camera_bridge(tmp_path):
    """The path of `nlos-lab scan --galvo --camera --camera-sim --bench`: the GD-2 driver on the rig's pty,
    the SC-1 driver through the bridge, the geometry exactly as the bench file states it."""
    from nlos_lab.sim_devices.run_rig import start_rig

    rig = start_rig("patch", n_pixels=32, n_bins=64, remoteex_port=None)
    try:
        r = rig.rig
        path = write_bench_description(tmp_path / "bench.toml", r.setup, r.time_origin_s, r.calibration_spot,
                                       r.noise.dark_counts_per_bin)
        with scripting.open_bench(RealBenchSpec(galvo=rig.galvo_pty, camera=rig.camera_usb_id,
                                                camera_sim=rig.camera_address, bench_file=path)) as bench:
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
    with open_bench(SimRigSpec("patch", seed=4, n_pixels=32, n_bins=64)) as bench:
        assert isinstance(bench, SimBench)
        assert bench.provenance["simulation_scene"] == "patch" and bench.provenance["simulation_seed"] == 4
        assert (bench.rig.setup.n_pixels, bench.rig.setup.n_bins) == (32, 64)
    setup = default_setup(n_pixels=4, n_bins=8)
    given = BenchDescription(setup, 1e-9, default_calibration_spot(setup, counts=1.0))
    assert real_geometry(RealBenchSpec(galvo="g", camera="c", geometry=given)) is given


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
