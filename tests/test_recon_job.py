"""The one front door from a capture to the output files: ``ReconJob`` and ``run_job``.

The capture is a point scatterer (12 laser positions × 64 pixels, small for 2 cores). The job must write
what ``nlos-lab reconstruct`` writes, report its progress as objects stage by stage, refuse what it can
before reading the capture, and leave nothing behind when it is cancelled.
"""

import json

import h5py
import numpy as np
import pytest

from nlos_lab.app.cli import main
from nlos_lab.errors import InvalidParameterError, ReconstructionCancelled
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.io.scanfile import write_scan
from nlos_lab.reconstruct import read_reconstruction
from nlos_lab.reconstruct.job import (
    PARTIAL_SCAN,
    READING,
    WRITING,
    ReconJob,
    run_job,
)
from nlos_lab.reconstruct.params import ReconParams, from_settings, preset
from nlos_lab.reconstruct.pipeline import COARSE_PASS, FINE_PASS
from nlos_lab.reconstruct.ply import read_ply
from nlos_lab.reconstruct.testing.synthetic import point_scan

POINT = np.array([[0.005, -0.004, 0.25]])
BOX = (-0.02, 0.02, -0.02, 0.02, 0.23, 0.27)
N_POSITIONS = 12


def _point_setup():
    setup, _ = fit_time_window(default_setup(n_positions=N_POSITIONS, n_pixels=64), POINT)
    return setup


@pytest.fixture(scope="module")
def scan_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("point") / "point.h5"
    write_scan(path, point_scan(_point_setup(), POINT, dtype=np.uint16))
    return path


@pytest.fixture(scope="module")
def partial_path(tmp_path_factory):
    """The point scanned at the first half of the positions only (a scan stopped half-way)."""
    scan = point_scan(_point_setup(), POINT, dtype=np.uint16)
    scan.acquired[N_POSITIONS // 2:] = False
    scan.images[N_POSITIONS // 2:] = 0
    path = tmp_path_factory.mktemp("partial") / "partial.h5"
    write_scan(path, scan)
    return path


def _datasets(path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda key, item: out.__setitem__(key, item[()]) if isinstance(item, h5py.Dataset) else None)
        out["parameters"] = json.loads(f.attrs["parameters"])
        out["source_scan"] = f.attrs["source_scan"]
    return out


def _no_leftovers(folder, *keep):
    """Only the files in ``keep`` are in ``folder``: no output, no temporary name of one."""
    assert sorted(p.name for p in folder.iterdir()) == sorted(keep)


@pytest.mark.slow
def test_run_job_writes_what_the_command_line_writes(scan_path, tmp_path, capsys):
    """From Python, run_job makes the command's files: every dataset, the parameters (with positions_total
    and partial_scan), the source and the PLY are the same; the figure is drawn beside it too."""
    cli_out, job_out = tmp_path / "cli" / "r.h5", tmp_path / "job" / "r.h5"
    cli_out.parent.mkdir()
    job_out.parent.mkdir()
    assert main(["reconstruct", str(scan_path), "--out", str(cli_out), "--preset", "fast", "--figure"]) == 0
    capsys.readouterr()
    result = run_job(ReconJob(capture=scan_path, out=job_out, params=preset("fast"), figure=True))
    assert result.written == (job_out, job_out.with_suffix(".ply"), job_out.with_suffix(".png"))
    a, b = _datasets(cli_out), _datasets(job_out)
    assert sorted(a) == sorted(b)
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key], equal_nan=True), key
        else:
            assert a[key] == b[key], key
    assert b["parameters"]["positions_total"] == N_POSITIONS and b["parameters"]["partial_scan"] is False
    assert job_out.with_suffix(".ply").read_text() == cli_out.with_suffix(".ply").read_text()
    assert job_out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the result holds what the file holds
    np.testing.assert_array_equal(result.recon.points, read_reconstruction(job_out).points)


def test_progress_arrives_stage_by_stage_and_each_stage_reaches_its_total(scan_path, tmp_path):
    """Reading, the coarse pass, the fine pass and writing each report in turn; within a stage done only
    grows, never passes total, and ends at total. The passes count the laser positions backprojected."""
    steps = []
    run_job(ReconJob(capture=scan_path, out=tmp_path / "r.h5", params=preset("fast").with_(chunk_positions=5)),
            progress=steps.append)
    stages = list(dict.fromkeys(s.stage for s in steps))
    assert stages == [READING, COARSE_PASS, FINE_PASS, WRITING]
    for stage in stages:
        mine = [s for s in steps if s.stage == stage]
        # contiguous: no other stage's step between the first and last of this one
        first, last = steps.index(mine[0]), len(steps) - 1 - steps[::-1].index(mine[-1])
        assert last - first + 1 == len(mine), stage
        assert all(0 <= s.done <= s.total for s in mine), stage
        assert [s.done for s in mine] == sorted(s.done for s in mine), stage
        assert mine[-1].done == mine[-1].total, stage
        assert all(s.message for s in mine)
    fine = [s for s in steps if s.stage == FINE_PASS]
    # 12 positions in chunks of 5: counted after each chunk
    assert [(s.done, s.total) for s in fine if s.done] == [(5, 12), (10, 12), (12, 12)]
    assert [s for s in steps if s.stage == COARSE_PASS][-1].total == N_POSITIONS


def test_a_cancel_stops_between_chunks_and_leaves_no_file(scan_path, tmp_path):
    """Cancel once the fine pass has backprojected its first chunk: the job stops at the next chunk (no
    further step reaches the caller) and writes nothing, not even a temporary file."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    steps = []

    def cancel():
        return any(s.stage == FINE_PASS and s.done >= 3 for s in steps)

    job = ReconJob(capture=scan_path, out=out_dir / "r.h5", params=preset("fast").with_(chunk_positions=3), box=BOX)
    with pytest.raises(ReconstructionCancelled, match="point.h5 cancelled"):
        run_job(job, progress=steps.append, cancel=cancel)
    assert steps[-1].stage == FINE_PASS and (steps[-1].done, steps[-1].total) == (3, N_POSITIONS)
    _no_leftovers(out_dir)


def test_a_cancel_while_writing_keeps_the_earlier_outputs_untouched(scan_path, tmp_path):
    """Replacing earlier outputs (overwrite): a cancel after the new reconstruction file is written, before
    the outputs are moved into place, leaves the earlier file and PLY byte for byte as they were."""
    out = tmp_path / "r.h5"
    run_job(ReconJob(capture=scan_path, out=out, params=preset("fast").with_(voxel_size_m=0.006), box=BOX))
    before = {p.name: p.read_bytes() for p in (out, out.with_suffix(".ply"))}
    steps = []
    job = ReconJob(capture=scan_path, out=out, params=preset("fast").with_(voxel_size_m=0.004), box=BOX,
                   overwrite=True)
    with pytest.raises(ReconstructionCancelled):
        run_job(job, progress=steps.append, cancel=lambda: any(s.stage == WRITING and s.done >= 1 for s in steps))
    assert {p.name: p.read_bytes() for p in (out, out.with_suffix(".ply"))} == before
    _no_leftovers(tmp_path, *before)


@pytest.mark.parametrize("change, message", [
    ({"box": (0.02, -0.02, -0.02, 0.02, 0.23, 0.27)}, "box is empty along X"),
    ({"box": (-0.02, 0.02, -0.02, 0.02, -0.1, 0.27)}, "behind the relay wall"),
    ({"box": (-0.02, 0.02, -0.02, 0.02, 0.23)}, "box needs 6 values"),
    ({"params": "fast"}, "params must be a ReconParams"),
    ({"out": "missing/r.h5"}, "does not exist; create it first"),
    ({"out": "r.png", "figure": True}, "the figure would draw over the reconstruction file"),
    ({"out": "r.ply"}, "the points would be written over the reconstruction file"),
    ({"out": "taken.h5"}, "taken.h5 already exists; refusing to overwrite it"),
    ({"out": "r.h5", "ply_out": "taken.ply"}, "taken.ply already exists"),
])
def test_bad_input_is_refused_before_the_capture_is_read(scan_path, tmp_path, monkeypatch, change, message):
    """A job that cannot succeed whatever the capture holds is refused before the capture is opened."""
    import nlos_lab.io.capture as capture

    read = []
    monkeypatch.setattr(capture, "load_capture", lambda *a, **k: read.append(a) or pytest.fail("read"))
    (tmp_path / "taken.h5").write_bytes(b"earlier")
    (tmp_path / "taken.ply").write_bytes(b"earlier")
    fields = {"capture": scan_path, "out": "r.h5", "params": preset("fast"), **change}
    fields["out"] = tmp_path / fields["out"]
    if "ply_out" in fields:
        fields["ply_out"] = tmp_path / fields["ply_out"]
    steps = []
    with pytest.raises(InvalidParameterError, match=message):
        run_job(ReconJob(**fields), progress=steps.append)
    assert read == [] and steps == []
    assert (tmp_path / "taken.h5").read_bytes() == b"earlier"


def test_bad_parameters_are_refused_where_they_are_made():
    """ReconParams is the one place a value is checked, in one wording that names the command's option."""
    with pytest.raises(InvalidParameterError, match=r"voxel_size_m must be a positive number of metres "
                                                    r"\(--voxel-size\), got 0"):
        from_settings("fast", voxel_size_m=0)
    with pytest.raises(InvalidParameterError, match=r"pixel_factor must be a positive integer \(--downsample\)"):
        ReconParams(pixel_factor=0)
    with pytest.raises(InvalidParameterError, match="unknown method 'sonar'"):
        from_settings("fast", method="sonar")
    assert from_settings("fast", downsample=2.0).pixel_factor == 2 and isinstance(ReconParams(time_factor=3.0)
                                                                                   .time_factor, int)


def test_a_downsampling_too_coarse_for_the_capture_is_refused_before_any_pass(scan_path, tmp_path):
    """64 pixels summed by 16 leave 4 pixel groups, fewer than a surface needs: refused once the capture is
    read (its size is known), before the coarse pass starts."""
    steps = []
    with pytest.raises(InvalidParameterError, match="downsampling by 16 .* 4 pixel groups of 64"):
        run_job(ReconJob(capture=scan_path, out=tmp_path / "r.h5", params=from_settings("fast", downsample=16)),
                progress=steps.append)
    assert {s.stage for s in steps} == {READING}
    _no_leftovers(tmp_path)


def test_the_windows_final_reconstruction_writes_the_ply_and_records_a_partial_scan(partial_path, qtbot):
    """The window's worker runs the job: a scan stopped half-way is reconstructed from its 6 acquired
    positions, the file says it is partial (6 of 12), the PLY lies beside it with the file's points, and
    the warning comes back as data for the window to show."""
    pytest.importorskip("pytestqt")
    from nlos_lab.ui.postscan import FinalReconstruction

    final = FinalReconstruction()
    done, errors, shares = [], [], []
    final.finished.connect(done.append)
    final.error.connect(errors.append)
    final.progress.connect(lambda share, message: shares.append(share))
    assert final.start(partial_path, "fast", "bp")
    qtbot.waitUntil(lambda: bool(done or errors), timeout=120_000)
    final.wait()
    assert not errors, errors[0]
    result = done[0]
    assert result.out_path == partial_path.with_name("partial-recon.h5")
    params = read_reconstruction(result.out_path).parameters
    assert params["partial_scan"] is True and params["positions_total"] == N_POSITIONS
    assert params["positions_used"] == N_POSITIONS // 2
    assert result.ply_path == result.out_path.with_suffix(".ply")
    points, _ = read_ply(result.ply_path)
    np.testing.assert_allclose(points, read_reconstruction(result.out_path).points, rtol=1e-6)
    assert [w.kind for w in result.warnings if w.kind == PARTIAL_SCAN] == [PARTIAL_SCAN]
    assert "6/12 positions acquired" in next(w.message for w in result.warnings if w.kind == PARTIAL_SCAN)
    # the bar only moves forward, from the reading to the writing
    assert shares == sorted(shares) and shares[-1] == 1.0
