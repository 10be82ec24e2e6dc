"""A scan file another process is writing: the scan command changes nothing in it, says so in words a lab
reads, and does not advise finishing it with --resume; scan-wide events print as the scan's, not as a
position -1."""

import pytest

from nlos_lab.acquisition.events import EventKind, ScanEvent
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.app.cli import main
from nlos_lab.io.scanfile import _writer_lock, read_scan


@pytest.mark.slow
def test_resuming_a_file_another_process_writes_changes_nothing_and_advises_no_resume(tmp_path, monkeypatch,
                                                                                     capsys):
    out = tmp_path / "night.h5"
    emit = ScanRunner._emit

    def emit_and_stop(self, kind, position, message, **kw):   # the operator stops the scan after 2 positions
        emit(self, kind, position, message, **kw)
        if kind == EventKind.ACCEPTED and position == 1:
            self.abort()

    monkeypatch.setattr(ScanRunner, "_emit", emit_and_stop)
    assert main(["scan", "--protocol", "preview", "--sim", "--out", str(out)]) == 4
    monkeypatch.setattr(ScanRunner, "_emit", emit)
    before = read_scan(out).acquired.copy()
    capsys.readouterr()
    held = _writer_lock(out)        # as the process still writing it holds it (a lock is per open file)
    try:
        assert main(["scan", "--resume", str(out), "--sim"]) != 0
    finally:
        import os

        os.close(held)
    err = capsys.readouterr().err
    assert "being written by another process" in err and "changed nothing" in err
    assert "--resume" not in err and "position -1" not in err
    assert "[failed] scan: " in err
    assert (read_scan(out).acquired == before).all() and before.sum() == 2


def test_a_scan_wide_event_line_names_the_scan():
    assert ScanEvent(EventKind.FAILED, -1, "the disk is full").line() == "[failed] scan: the disk is full"
    assert ScanEvent(EventKind.ACCEPTED, 7, "written").line() == "[accepted] position 7: written"
