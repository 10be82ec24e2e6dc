"""Hardware-in-the-loop: the sequencer drives the real drivers against the simulated rig.

The GD-2 driver talks pyserial to the simulated board on a pseudo-terminal; the SC-1 driver talks
pyusb to the simulated camera through its pyusb backend; the rig renders the scene lit from the spot
the simulated galvo points at.
"""

import threading

import h5py
import numpy as np
import pytest
from protocol_texts import protocol_text

from nlos_lab.acquisition.calibration import measure_spot
from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner, dry_run
from nlos_lab.app.bench import open_sim_bench
from nlos_lab.io.scanfile import read_scan


def protocol(n=6, jtol=10e-12):
    return parse_protocol(protocol_text("hil", positions=n, camera={"time_range_s": 1e-9, "frames_summed": 1},
                                        calibration={"jitter_tolerance_s": jtol, "spot_shift_tolerance_px": 1.5,
                                                     "max_retakes": 3}))


def run(bench, path, proto=None, **kw):
    events = []
    runner = ScanRunner(proto or protocol(), bench, path, on_event=events.append, **kw)
    return runner, runner.run(), events


def accepted_records(bench, events):
    """The rig's ground-truth record of every frame the sequencer accepted, in position order."""
    frames = [e for e in events if e.kind == "frame_acquired"]
    assert len(frames) == len(bench.rig.records)
    accepted, last = {}, None
    for ev in events:
        if ev.kind == "frame_acquired":
            last = bench.rig.records[frames.index(ev)]
        elif ev.kind == "accepted":
            accepted[ev.position] = last
    return [accepted[i] for i in sorted(accepted)]


@pytest.mark.slow
def test_scan_completes_and_the_file_is_valid(bench, tmp_path):
    runner, out, events = run(bench, tmp_path / "s.h5")
    assert out.state == "done" and out.acquired == 6
    scan = read_scan(out.path)
    assert scan.acquired.all() and scan.images.shape == (6, 672, 512)
    assert scan.time_axis_s is not None and np.all(np.diff(scan.time_axis_s) > 0)
    kinds = [k.decode() for k in scan.events["kind"]]
    assert kinds[0] == "reference" and kinds.count("accepted") == 6 and kinds[-1] == "done"
    # the spots the galvo really lit are the protocol's, to 0.1 mm on the wall
    lit = np.array([r.spot_m for r in accepted_records(bench, events)])
    np.testing.assert_allclose(lit, runner.protocol.spots_m, atol=1e-4)


@pytest.mark.slow
def test_injected_jitter_is_measured_to_1ps_and_corrected(bench, tmp_path):
    """The stored jitter equals the rig's injected timing offset within 1 ps, and after correcting
    by it the calibration spot sits at its nominal time in every position (within 1 ps)."""
    _, out, events = run(bench, tmp_path / "j.h5")
    scan = read_scan(out.path)
    injected = np.array([r.jitter_s for r in accepted_records(bench, events)])
    assert np.std(injected) > 1e-12                       # the rig really jittered
    assert np.max(np.abs(scan.jitter_s - injected)) < 1e-12
    spot = scan.calibration_spot
    for i in range(scan.setup.n_positions):
        m = measure_spot(scan.images[i], scan.setup, spot, dark_counts_per_bin=0.5, time_centres_s=scan.time_axis_s)
        assert abs(m.time_s - scan.jitter_s[i] - spot.time_s) < 1e-12


@pytest.mark.slow
def test_pointing_shift_discards_the_frame_recalibrates_and_retakes(bench, tmp_path):
    """A 3 mm pointing shift on the frame of position 2 (3 reference frames + 2 accepted before it):
    that frame is discarded, a re-calibration and a retake follow, and no position holds shifted data."""
    bench.rig.shift_pointing((0.003, 0.0, 0.0), n_frames=1, after_frames=3 + 2)
    _, out, events = run(bench, tmp_path / "p.h5")
    assert out.state == "done"
    kinds = [(e.kind, e.position) for e in events if e.kind not in ("frame_acquired", "calibration")]
    i = kinds.index(("rejected", 2))
    assert "pointing shift" in events[[e.kind for e in events].index("rejected")].message
    assert kinds[i + 1] == ("reference", 2) and kinds[i + 2] == ("retake", 2) and kinds[i + 3] == ("accepted", 2)
    nominal = bench.rig.records[0].calibration_point_m
    shifted = [k for k, r in enumerate(bench.rig.records) if r.calibration_point_m != nominal]
    assert len(shifted) == 1
    shifted_image = [e.image for e in events if e.kind == "frame_acquired"][shifted[0]]
    scan = read_scan(out.path)
    assert not any(np.array_equal(scan.images[i], shifted_image) for i in range(scan.setup.n_positions))
    with h5py.File(out.path, "r") as h5:
        reasons = [r.decode() for r in h5["calibration/events"]["reason"]]
    assert any("pointing shift" in r for r in reasons) and any("re-calibration after" in r for r in reasons)


@pytest.mark.slow
def test_jitter_beyond_tolerance_is_retaken(tmp_path):
    """With a 0.5 ps tolerance against ~2 ps rms jitter most frames are rejected and retaken; the scan
    pauses with the reason once a position exhausts its retakes, and every accepted position passes."""
    with open_sim_bench("patch", seed=5) as bench:
        _, out, events = run(bench, tmp_path / "t.h5", proto=protocol(n=4, jtol=0.5e-12))
    assert any(e.kind == "retake" for e in events)
    scan = read_scan(out.path)
    assert np.all(np.abs(scan.jitter_s[scan.acquired]) <= 0.5e-12)
    if out.state == "paused":
        assert "retakes did not pass the calibration checks" in out.reason


@pytest.mark.slow
def test_camera_disconnect_mid_frame_reconnects_and_loses_nothing(bench, tmp_path):
    """The camera drops off the bus halfway through the frame of position 3 and comes back 0.3 s later:
    the runner reconnects, retakes, and the positions recorded before are unchanged."""
    cam = bench.rig.camera
    cam.faults.disconnect_mid_frame = 3 + 3
    timer = threading.Timer(0.3, cam.replug)
    seen = {}

    def watch(ev):
        if ev.kind == "accepted":
            seen[ev.position] = ev.image.copy()
        if ev.kind == "fault" and not timer.is_alive():
            timer.start()

    runner = ScanRunner(protocol(), bench, tmp_path / "d.h5", on_event=watch)
    out = runner.run()
    timer.join()
    kinds = [e.kind for e in runner.events]
    assert "fault" in kinds and "reconnected" in kinds
    assert out.state == "done"
    scan = read_scan(out.path)
    for i, img in seen.items():
        assert np.array_equal(scan.images[i], img)


@pytest.mark.slow
def test_galvo_disconnect_without_return_pauses_with_the_reason(bench, tmp_path):
    """The galvo's link drops and never comes back: the scan pauses naming the device, the positions
    already written stay in a valid file."""
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == "accepted" and ev.position == 1:
            bench.sim_galvo.disconnect()
            bench.close_hooks[0]()            # stop the servers: the port is gone for good

    runner = ScanRunner(protocol(), bench, tmp_path / "g.h5", on_event=on_event)
    out = runner.run()
    assert out.state == "paused" and "galvo" in out.reason.lower()
    scan = read_scan(out.path)
    assert scan.acquired.tolist()[:2] == [True, True] and not scan.acquired[2:].any()


@pytest.mark.slow
def test_pause_resume_and_abort_from_another_thread(bench, tmp_path):
    runner = ScanRunner(protocol(n=8), bench, tmp_path / "c.h5", stop_when_paused=False)
    paused = threading.Event()

    def on_event(ev):
        if ev.kind == "accepted" and ev.position == 1:
            threading.Thread(target=runner.pause).start()
        if ev.kind == "paused":
            paused.set()
            threading.Timer(0.2, runner.resume).start()
        if ev.kind == "accepted" and ev.position == 5:
            runner.abort()

    runner.on_event = on_event
    out = runner.run()
    kinds = [e.kind for e in runner.events]
    assert paused.is_set() and "resumed" in kinds
    assert out.state == "aborted" and out.acquired == 6
    assert read_scan(out.path).acquired.tolist() == [True] * 6 + [False] * 2


def test_positions_out_of_reach_are_refused_before_any_motion(bench, tmp_path):
    far = parse_protocol('[scan]\npattern = "explicit"\nspots_m = [[0.0, 0.05], [0.124, 0.199]]\n')
    bench.galvo.open()
    bench.camera.open()
    bench.galvo.set_limits(-6000, 6000)
    report = dry_run(far, bench)
    assert not report.ok and "position 1" in report.problems[0] and "galvo" in report.problems[0]
    moves_before = bench.sim_galvo.moves
    out = ScanRunner(far, bench, tmp_path / "x.h5").run()
    assert out.state == "failed" and "ProtocolFileError" in out.reason and "fails the dry run" in out.reason
    assert bench.sim_galvo.moves == moves_before
    assert not (tmp_path / "x.h5").exists()


def test_spot_on_the_camera_line_is_refused(bench):
    bad = parse_protocol('[scan]\npattern = "explicit"\nspots_m = [[0.0, 0.002]]\n')
    bench.galvo.open()
    bench.camera.open()
    report = dry_run(bad, bench)
    assert any("single-bounce light would enter the camera" in p for p in report.problems)
