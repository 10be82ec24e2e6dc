"""Resume finishes a partial scan on exactly the bench it was started on: the scene, seed, rig and protocol
recorded in the file, never those of the protocol's [simulation] table or of the command line.

The demo's path is the case that went wrong: its rig images one scene (letters) while the protocol it runs
names another (here patch). A scan stopped part way and resumed must equal, bit for bit, an uninterrupted
scan of the same scene and seed; anything that would mix two scenes, seeds or protocols in one file is
refused with a one-line reason before the file is touched."""

import shutil

import numpy as np
import pytest
from nlos_lab.drivers.gd2 import GD2Galvo
from protocol_texts import protocol_text

from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner, read_resume_info
from nlos_lab.app.bench import open_sim_bench
from nlos_lab.app.cli import main
from nlos_lab.errors import SequencerError
from nlos_lab.geometry import default_setup
from nlos_lab.io.scanfile import open_scan_file, read_scan, write_scan
from nlos_lab.simulate import simulate_scan

PROTOCOL = protocol_text("provenance", positions=6)
SCENE, SEED, PIXELS = "letters-iti", 3, 336   # the rig's scene differs from the protocol's, as in the demo


def _scan(out, stop_after=None):
    with open_sim_bench(SCENE, seed=SEED, n_pixels=PIXELS) as bench:
        runner = ScanRunner(parse_protocol(PROTOCOL), bench, out)
        accepted = []

        def on_event(ev):
            if ev.kind == "accepted":
                accepted.append(ev.position)
                if stop_after is not None and len(accepted) == stop_after:
                    runner.abort()

        runner.on_event = on_event
        return runner.run()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("provenance")
    assert _scan(d / "ref.h5").state == "done"
    outcome = _scan(d / "partial.h5", stop_after=2)
    assert outcome.state == "aborted" and outcome.acquired == 2
    return d / "ref.h5", d / "partial.h5"


@pytest.fixture
def partial(files, tmp_path):
    path = tmp_path / "partial.h5"
    shutil.copy(files[1], path)
    return path


def _acquired(path) -> int:
    with open_scan_file(path) as h5:
        return int(h5["streak/acquired"][()].sum())


@pytest.mark.slow
def test_the_file_records_the_rig_it_was_started_on(partial):
    info = read_resume_info(partial)
    assert info.provenance["simulation_scene"] == SCENE and info.provenance["simulation_seed"] == SEED
    assert info.provenance["simulation_rig"]["n_pixels"] == PIXELS
    assert info.ground_truth_scene == SCENE and info.protocol.scene == "patch"
    assert (info.acquired, info.positions) == (2, 6)


@pytest.mark.slow
def test_stopped_scan_resumed_equals_an_uninterrupted_one(files, partial, tmp_path, capsys):
    """Resumed with the matching protocol given again (accepted): the remaining positions are rendered from
    the recorded scene and seed on the recorded 336-pixel rig, so the file is the uninterrupted scan's."""
    (tmp_path / "same.toml").write_text(protocol_text("renamed copy", positions=6))
    assert main(["scan", "--resume", str(partial), "--sim", "--protocol", str(tmp_path / "same.toml")]) == 0
    err = capsys.readouterr().err
    assert f"scene '{SCENE}', seed {SEED}" in err
    ref, done = read_scan(files[0]), read_scan(partial)
    assert done.acquired.all()
    assert np.array_equal(done.images, ref.images)
    assert np.array_equal(done.jitter_s, ref.jitter_s) and np.array_equal(done.power, ref.power)
    assert done.ground_truth.scene == SCENE
    assert np.array_equal(done.ground_truth.points, ref.ground_truth.points)


@pytest.mark.slow
def test_a_script_resumes_on_the_rig_the_file_records(files, partial):
    from nlos_lab.app.scripting import open_sim_bench_to_resume, run_protocol

    with open_sim_bench_to_resume(partial) as bench:
        result = run_protocol(None, bench, partial, resume=True)
    assert result.outcome.state == "done"
    assert np.array_equal(result.scan.images, read_scan(files[0]).images)


@pytest.mark.parametrize("extra, message", [
    (["--seed", "4"], f"--seed 4 conflicts with the seed {SEED} that"),
    (["--protocol", "preview"], "conflicts with the one stored in"),
    ([], None),      # without --sim: the file was made on the simulated rig
])
@pytest.mark.slow
def test_conflicting_resume_is_refused_in_one_line_and_leaves_the_file(partial, capsys, extra, message):
    args = ["scan", "--resume", str(partial), *extra] + (["--sim"] if extra else [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert (message or "finish it with: nlos-lab scan --resume") in err[0]
    assert _acquired(partial) == 2


@pytest.mark.slow
def test_a_bench_of_another_scene_or_seed_is_refused_by_the_runner(partial):
    """Scripts and the GUI resume through ScanRunner: it compares the bench with the file's record."""
    for scene, seed, why in (("patch", SEED, "started with scene 'letters-iti'; this bench has scene 'patch'"),
                             (SCENE, 9, "started with seed 3; this bench has seed 9")):
        with open_sim_bench(scene, seed=seed, n_pixels=PIXELS) as bench, \
                pytest.raises(SequencerError, match=why):
            ScanRunner(None, bench, partial, resume=True)
    assert _acquired(partial) == 2


def test_failure_before_the_file_is_reopened_reports_what_the_file_holds(partial):
    """A resume whose galvo cannot be opened fails before any write: the outcome counts the 2 positions
    the file holds (not 0), and the file still holds them."""
    with open_sim_bench(SCENE, seed=SEED, n_pixels=PIXELS) as bench:
        bench.galvo = GD2Galvo("/dev/nonexistent-gd2-port")
        outcome = ScanRunner(None, bench, partial, resume=True).run()
    assert outcome.state == "failed" and "cannot open the GD-2 port" in outcome.reason
    assert (outcome.acquired, outcome.positions) == (2, 6)
    assert _acquired(partial) == 2


def test_a_resume_that_fails_before_writing_says_the_file_is_unchanged(partial, capsys):
    """The same on the command line: another writer holds the file, so the resume fails before its first
    write; the message gives the 2 positions the file still holds, not 0, and does not advise finishing it
    with --resume: the process that holds it is writing it."""
    from nlos_lab.io.scanfile import _release, _writer_lock

    lock = _writer_lock(partial)
    try:
        assert main(["scan", "--resume", str(partial), "--sim"]) == 2
    finally:
        _release(lock, partial)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "being written by another process" in last
    assert f"changed nothing in it (2/6 positions in {partial})" in last
    assert "--resume" not in last
    assert _acquired(partial) == 2


def test_a_new_scan_that_fails_before_creating_its_file_says_nothing_was_written(tmp_path, capsys):
    from nlos_lab.sim_devices.rig import Rig

    from nlos_lab.io.benchfile import write_bench_description

    rig = Rig("patch")
    write_bench_description(tmp_path / "bench.toml", rig.setup, rig.time_origin_s, rig.calibration_spot,
                            rig.noise.dark_counts_per_bin)
    (tmp_path / "p.toml").write_text(PROTOCOL)
    out = tmp_path / "never.h5"
    code = main(["scan", "--protocol", str(tmp_path / "p.toml"), "--galvo", "/dev/nonexistent-gd2-port",
                 "--camera", "1209:5c01", "--bench", str(tmp_path / "bench.toml"), "--out", str(out)])
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]      # after the progress line of the 'failed' event
    assert code == 2 and last.startswith("nlos-lab scan: error: scan failed (DeviceNotFoundError")
    assert "nothing was written" in last and "are safe" not in err and "Traceback" not in err
    assert not out.exists()


def test_a_simulate_file_is_not_resumable_and_says_why(tmp_path, capsys):
    path = tmp_path / "sim.h5"
    write_scan(path, simulate_scan("point", setup=default_setup(n_positions=2, n_pixels=16, n_bins=64)))
    assert main(["scan", "--resume", str(path), "--sim"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "written by `nlos-lab simulate`, not by a scan, and cannot be resumed" in err[0]
    assert "unknown key" not in err[0]
