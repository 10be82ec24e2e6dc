"""Scan events as structured records: kinds, states, the device a fault is about, the check a frame failed.

The sequencer drives the real drivers against the simulated rig (GD-2 over a pty, SC-1 over its pyusb
backend); faults are injected in the simulated devices. Listeners (the window, the command line) decide from
the fields; the message is only the sentence shown to a person and recorded in the scan file.
"""

import threading

import h5py
import numpy as np
import pytest
from protocol_texts import protocol_text

from nlos_lab.acquisition.events import DeviceRole, EventKind, PauseCause, RejectReason, ScanEvent, ScanState
from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.errors import InvalidParameterError
from nlos_lab.io.scanfile import read_scan


def protocol(n=4, ptol=0.2, retakes=2):
    return parse_protocol(protocol_text("events", positions=n, camera={"time_range_s": 1e-9, "frames_summed": 1},
                                        calibration={"jitter_tolerance_s": 10e-12, "power_tolerance": ptol,
                                                     "spot_shift_tolerance_px": 1.5, "max_retakes": retakes}))


def recorded(path) -> list[tuple]:
    """The scan file's event record: (position, kind, reason) as stored bytes."""
    with h5py.File(path, "r") as h5:
        ev = h5["calibration/events"][()]
    return [(int(e["position"]), bytes(e["kind"]), bytes(e["reason"])) for e in ev]


def of_kind(events, kind):
    return [e for e in events if e.kind == kind]


def test_kinds_and_states_equal_the_strings_the_scan_file_and_the_command_line_use():
    """The enums are the file format's words: each member is equal to, formats as and hashes like its
    string, so stored kinds (``b"fault"``) and comparisons with strings keep their meaning."""
    assert [k.value for k in EventKind] == [
        "started", "reference", "position_started", "frame_acquired", "calibration", "accepted", "rejected",
        "retake", "recalibrate", "fault", "reconnected", "paused", "resumed", "done", "aborted", "failed"]
    assert {s.value for s in ScanState} >= {"done", "paused", "aborted", "failed"}
    for member in (*EventKind, *ScanState, *DeviceRole, *RejectReason, *PauseCause):
        assert member == member.value and f"{member}" == member.value and str(member) == member.value
        assert hash(member) == hash(member.value) and len(member.value) <= 16   # fits the record's S16 kind
    ev = ScanEvent("fault", 2, "text", device="camera", reason="jitter", cause="device")
    assert (ev.kind, ev.device, ev.reason, ev.cause) == (EventKind.FAULT, DeviceRole.CAMERA, RejectReason.JITTER,
                                                         PauseCause.DEVICE)
    assert type(ev.kind) is EventKind and type(ev.device) is DeviceRole
    with pytest.raises(InvalidParameterError, match="unknown device 'laser'.*galvo, camera"):
        ScanEvent("fault", 2, "text", device="laser")
    with pytest.raises(InvalidParameterError, match="unknown kind 'moved'"):
        ScanEvent("moved", 2, "text")


def test_a_printed_event_is_one_readable_log_line():
    """``on_event=print`` (the scripting example) shows words, not enum reprs: the kind as the log writes it,
    the position, the message and the fields that are set, with jitter in ps."""
    line = str(ScanEvent("fault", 3, "link lost", time="T", device="galvo"))
    assert line == "T [fault] position 3: link lost (device galvo)"
    line = str(ScanEvent("calibration", 2, "spot measured", time="T", jitter_s=1.5e-12, power=0.98))
    assert line == "T [calibration] position 2: spot measured (jitter 1.50 ps, power 0.980)"
    assert str(ScanEvent("done", -1, "scan complete", time="T")) == "T [done]: scan complete"
    assert "EventKind" not in line


@pytest.mark.slow
def test_a_complete_scan_records_the_enum_values_and_its_outcome_is_a_state(bench, tmp_path):
    """Every event the runner recorded is in the file with the kind's string and the message as reason, in
    order; the outcome's state is a ScanState."""
    events = []
    out = ScanRunner(protocol(), bench, tmp_path / "s.h5", on_event=events.append).run()
    assert out.state is ScanState.DONE and out.acquired == 4
    assert all(type(e.kind) is EventKind for e in events)
    stored = recorded(out.path)
    kept = {EventKind.REFERENCE, EventKind.ACCEPTED, EventKind.DONE}
    expected = [(e.position, e.kind.value.encode(), e.message.encode()) for e in events if e.kind in kept]
    assert stored == expected
    assert all(e.device is None and e.reason is None and e.cause is None for e in events)


@pytest.mark.slow
def test_a_galvo_that_keeps_answering_garbage_gives_a_galvo_fault_and_a_galvo_reconnect(bench, tmp_path):
    """Every reply to the MOVE of position 2 arrives damaged, resends included (the driver gives up after 4
    attempts): the fault and the reconnect name the galvo in their device field, the scan completes."""
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.ACCEPTED and ev.position == 1:
            bench.sim_galvo.corrupt_replies(4, command="MOVE")

    out = ScanRunner(protocol(), bench, tmp_path / "g.h5", on_event=on_event).run()
    assert out.state is ScanState.DONE
    faults, back = of_kind(events, EventKind.FAULT), of_kind(events, EventKind.RECONNECTED)
    assert faults and back
    assert all(e.device is DeviceRole.GALVO for e in faults + back)
    assert faults[0].position == back[0].position == 2
    assert (2, b"fault", faults[0].message.encode()[:128]) in recorded(out.path)     # the record's S128 reason


@pytest.mark.slow
def test_a_camera_disconnect_gives_a_camera_fault_and_a_camera_reconnect(bench, tmp_path):
    """The camera drops off the bus halfway through the frame of position 1 and comes back 0.3 s later: the
    fault and the reconnect name the camera."""
    cam = bench.rig.camera
    cam.faults.disconnect_mid_frame = 3 + 1
    timer = threading.Timer(0.3, cam.replug)
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.FAULT and not timer.is_alive() and not cam.attached:
            timer.start()

    out = ScanRunner(protocol(), bench, tmp_path / "c.h5", on_event=on_event).run()
    timer.join()
    assert out.state is ScanState.DONE
    faults, back = of_kind(events, EventKind.FAULT), of_kind(events, EventKind.RECONNECTED)
    assert faults and back
    assert all(e.device is DeviceRole.CAMERA for e in faults + back)


@pytest.mark.slow
def test_a_galvo_that_never_comes_back_pauses_with_the_device_as_cause(bench, tmp_path):
    """The galvo's link drops and its servers stop: the scan pauses; the paused event names the device as
    its cause and the galvo as the device, the positions written stay in the file."""
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.ACCEPTED and ev.position == 1:
            bench.sim_galvo.disconnect()
            bench.close_hooks[0]()            # stop the servers: the port is gone for good

    out = ScanRunner(protocol(), bench, tmp_path / "p.h5", on_event=on_event).run()
    assert out.state is ScanState.PAUSED
    (paused,) = of_kind(events, EventKind.PAUSED)
    assert paused.cause is PauseCause.DEVICE and paused.device is DeviceRole.GALVO and paused.reason is None
    assert paused.message == out.reason
    assert read_scan(out.path).acquired.tolist() == [True, True, False, False]


def test_a_camera_gone_at_the_start_fails_the_scan_naming_the_camera(bench, tmp_path):
    """The camera drops off the bus as the scan starts and stays away; with no retakes allowed the reference
    cannot be measured and the run fails at once: its failed event names the camera (the outcome's reason is
    the device error)."""
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.STARTED:
            bench.rig.camera.unplug()

    out = ScanRunner(protocol(retakes=0), bench, tmp_path / "f.h5", on_event=on_event).run()
    assert out.state is ScanState.FAILED and out.acquired == 0
    (failed,) = of_kind(events, EventKind.FAILED)
    assert failed.device is DeviceRole.CAMERA and failed.message == out.reason and "Error: " in out.reason


@pytest.mark.slow
def test_a_pointing_shift_is_rejected_and_retaken_for_that_reason(bench, tmp_path):
    """A 3 mm pointing shift on the frame of position 2 (3 reference frames and 2 accepted before it): the
    rejection and its retake carry the pointing-shift reason."""
    bench.rig.shift_pointing((0.003, 0.0, 0.0), n_frames=1, after_frames=3 + 2)
    events = []
    out = ScanRunner(protocol(), bench, tmp_path / "s.h5", on_event=events.append).run()
    assert out.state is ScanState.DONE
    (rejected,) = of_kind(events, EventKind.REJECTED)
    (retake,) = of_kind(events, EventKind.RETAKE)
    assert rejected.position == retake.position == 2
    assert rejected.reason is retake.reason is RejectReason.POINTING_SHIFT


@pytest.mark.slow
def test_power_beyond_its_tolerance_is_rejected_recorded_and_pauses_for_calibration(bench, tmp_path):
    """A power tolerance of 1e-6 no laser meets: the first position's frames are rejected for power, and
    after its retakes the scan pauses for calibration naming power as the last failed check. The rejection's
    sentence (with its ± sign) is in the file's event record, in UTF-8."""
    events = []
    out = ScanRunner(protocol(ptol=1e-6), bench, tmp_path / "w.h5", on_event=events.append).run()
    assert out.state is ScanState.PAUSED
    rejected = of_kind(events, EventKind.REJECTED)
    assert len(rejected) == 3 and all(e.reason is RejectReason.POWER for e in rejected)
    assert all(abs(e.power - 1) > 1e-6 and np.isfinite(e.jitter_s) for e in rejected)
    (paused,) = of_kind(events, EventKind.PAUSED)
    assert paused.cause is PauseCause.CALIBRATION and paused.reason is RejectReason.POWER and paused.device is None
    stored = [r for p, k, r in recorded(out.path) if k == b"rejected"]
    assert [r.decode() for r in stored] == [e.message for e in rejected]
    assert "±" in stored[0].decode()
    assert not read_scan(out.path).acquired.any()


@pytest.mark.slow
def test_a_spot_off_at_the_start_pauses_for_calibration_and_a_resume_after_realigning_finishes(bench, tmp_path):
    """The laser pointing is 3 mm off for good before the scan starts: every re-calibration of the start
    reference is rejected for a pointing shift and the scan pauses for calibration before position 0 (the file
    holds no position). Realigned (shift cleared), the resumed file completes."""
    bench.rig.shift_pointing((0.003, 0.0, 0.0))
    events = []
    path = tmp_path / "r.h5"
    out = ScanRunner(protocol(), bench, path, on_event=events.append).run()
    assert out.state is ScanState.PAUSED and out.acquired == 0
    rejected = of_kind(events, EventKind.REJECTED)
    assert len(rejected) == 3 and all(e.reason is RejectReason.POINTING_SHIFT for e in rejected)
    (paused,) = of_kind(events, EventKind.PAUSED)
    assert (paused.position, paused.cause, paused.reason) == (0, PauseCause.CALIBRATION, RejectReason.POINTING_SHIFT)
    bench.rig.clear_pointing_shift()
    again = ScanRunner(None, bench, path, resume=True).run()
    assert again.state is ScanState.DONE and read_scan(path).acquired.all()


@pytest.mark.slow
def test_a_missed_trigger_is_retaken_for_that_reason(bench, tmp_path):
    """The camera misses the laser trigger on the frame of position 0 (after the 3 reference frames): the
    frame is retaken with the missed-trigger reason and the position is then accepted."""
    events = []

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.POSITION_STARTED and ev.position == 0:
            bench.rig.camera.faults.missed_triggers = 1

    out = ScanRunner(protocol(n=2), bench, tmp_path / "m.h5", on_event=on_event).run()
    assert out.state is ScanState.DONE
    (retake,) = of_kind(events, EventKind.RETAKE)
    assert retake.position == 0 and retake.reason is RejectReason.MISSED_TRIGGER


def test_an_operator_pause_says_so_in_its_cause(bench, tmp_path):
    """pause() from another thread (here: the listener) gives a paused event whose cause is the operator,
    whatever reason text it was given."""
    events = []
    runner = ScanRunner(protocol(), bench, tmp_path / "o.h5")

    def on_event(ev):
        events.append(ev)
        if ev.kind == EventKind.ACCEPTED and ev.position == 0:
            runner.pause("the galvo: camera is fine")

    runner.on_event = on_event
    out = runner.run()
    assert out.state is ScanState.PAUSED and runner.state is ScanState.PAUSED
    (paused,) = of_kind(events, EventKind.PAUSED)
    assert paused.cause is PauseCause.OPERATOR and paused.device is None and paused.position == 1


# the window reads the fields, not the message -------------------------------------------------------------

@pytest.mark.slow
def test_the_window_marks_the_device_the_event_names_not_the_one_its_message_starts_with(qtbot, window):
    """A camera fault whose message begins with "galvo: " lights the camera's fault lamp and leaves the galvo's
    alone; a galvo reconnect whose message begins with "camera" marks the galvo as recovered."""
    devices = window.devices
    galvo_before = devices.galvo_light.state
    window.session.scan_event.emit(ScanEvent(EventKind.FAULT, 3, "galvo: DeviceTimeoutError: no reply",
                                             device=DeviceRole.CAMERA))
    qtbot.waitUntil(lambda: devices.camera_light.state == "fault", timeout=5000)
    assert devices.galvo_light.state == galvo_before
    assert "galvo: DeviceTimeoutError: no reply" in devices.camera_text.text()
    window.session.scan_event.emit(ScanEvent(EventKind.RECONNECTED, 3, "camera reconnected; retaking",
                                             device=DeviceRole.GALVO))
    qtbot.waitUntil(lambda: devices.galvo_light.state == "warn", timeout=5000)
    assert devices.camera_light.state == "fault" and "recovered" in devices.galvo_text.text()
    # the event log is drawn by the window's redraw timer, later than the lamps: wait for its lines
    qtbot.waitUntil(lambda: "[fault]" in window.log.toPlainText() and "[reconnected]" in window.log.toPlainText(),
                    timeout=5000)


@pytest.mark.slow
def test_the_window_tells_an_operator_pause_from_a_needed_one_by_its_cause(qtbot, window):
    """A pause for calibration whose text reads like the operator's gets the error banner (fix the cause); an
    operator pause with any text gets the warning."""
    window.session.scan_event.emit(ScanEvent(EventKind.PAUSED, 2, "paused by the operator",
                                             cause=PauseCause.CALIBRATION, reason=RejectReason.JITTER))
    qtbot.waitUntil(lambda: window.banner.isVisible(), timeout=5000)
    assert window.banner.level == "error" and "Fix the cause" in window.banner.plain_text()
    window.session.scan_event.emit(ScanEvent(EventKind.PAUSED, 2, "position 2: the calibration checks failed",
                                             cause=PauseCause.OPERATOR))
    qtbot.waitUntil(lambda: window.banner.level == "warning", timeout=5000)
    assert "Press Resume to go on" in window.banner.plain_text()
