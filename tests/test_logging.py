"""Logging: ``--verbose`` and ``--log FILE`` on every command (before or after its name), one logger per module
in each layer, and the log a scan appends beside its scan file (device exchanges, the sequencer's positions)."""

import argparse
import logging
import re

import pytest

from nlos_lab.acquisition.events import EventKind
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.app import logs
from nlos_lab.app.cli import build_parser, main
from nlos_lab.io.scanfile import read_scan

MISSING_PORT = "/dev/nonexistent-gd2-port-for-logging"


def _parsers(parser, path=()):
    """Every parser of the command line with its command path (the top-level one first)."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_command_and_sub_command_takes_verbose_and_log():
    found = list(_parsers(build_parser()))
    assert len(found) > 10                             # the top level, every command, devices/bench actions
    assert {("scan",), ("devices", "probe"), ("reconstruct",), ("gui",)} <= {path for path, _ in found}
    for path, parser in found:
        assert {"--verbose", "-v", "--log"} <= set(parser._option_string_actions), path


@pytest.mark.parametrize("argv", [
    ["--verbose", "--log", "x.log", "simulate", "--list"],
    ["simulate", "--list", "--verbose", "--log", "x.log"],
    ["-v", "devices", "probe", "--galvo", "p", "--log", "x.log"],
    ["devices", "probe", "--log", "x.log", "--galvo", "p", "-v"],
    ["--log", "x.log", "scan", "--protocol", "preview", "--sim", "--verbose"],
])
def test_the_options_are_read_before_and_after_the_command(argv):
    verbose, log_file = logs.options(build_parser().parse_args(argv))
    assert verbose is True and str(log_file) == "x.log"


def test_a_value_given_before_the_command_is_not_reset_by_the_command():
    verbose, log_file = logs.options(build_parser().parse_args(["--verbose", "--log", "a.log", "simulate", "--list"]))
    assert (verbose, str(log_file)) == (True, "a.log")
    assert logs.options(build_parser().parse_args(["simulate", "--list"])) == (False, None)


@pytest.mark.parametrize("where", ["before", "after"])
def test_log_file_receives_the_drivers_debug_lines(tmp_path, capsys, where):
    log_file = tmp_path / "probe.log"
    command = ["devices", "probe", "--galvo", MISSING_PORT]
    option = ["--log", str(log_file)]
    assert main(option + command if where == "before" else command + option) == 2
    text = log_file.read_text()
    assert re.search(rf"DEBUG +nlos_lab\.drivers\.gd2 .*{re.escape(MISSING_PORT)}.* cannot be opened", text)
    assert "DEBUG" not in capsys.readouterr().err          # the default level on stderr stays WARNING


@pytest.mark.parametrize("where", ["before", "after"])
def test_verbose_shows_debug_lines_on_stderr(capsys, where):
    command = ["devices", "probe", "--galvo", MISSING_PORT]
    assert main(["--verbose", *command] if where == "before" else [*command, "--verbose"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"DEBUG +nlos_lab\.drivers\.gd2 .* cannot be opened", err)
    assert err.strip().splitlines()[-1].startswith("nlos-lab devices: error:")


def test_a_command_leaves_no_handler_behind_and_debug_off():
    before = {name: list(logging.getLogger(name).handlers) for name in logs.LAYERS}
    main(["devices", "probe", "--galvo", MISSING_PORT, "--verbose"])
    for name in logs.LAYERS:
        assert logging.getLogger(name).handlers == before[name]
    for name in ("nlos_lab.drivers.gd2", "nlos_lab.drivers.sc1", "nlos_lab.acquisition.sequencer"):
        assert not logging.getLogger(name).isEnabledFor(logging.DEBUG), name


def test_debug_is_enabled_only_while_a_handler_wants_it(tmp_path):
    galvo = logging.getLogger("nlos_lab.drivers.gd2")
    with logs.configured():
        assert not galvo.isEnabledFor(logging.DEBUG)       # nothing formats the exchanges at the default level
        assert galvo.isEnabledFor(logging.WARNING)
        with logs.scan_log(tmp_path / "s.h5"):
            assert galvo.isEnabledFor(logging.DEBUG)
        assert not galvo.isEnabledFor(logging.DEBUG)
    with logs.configured(verbose=True):
        assert galvo.isEnabledFor(logging.DEBUG)


def test_an_unwritable_log_file_is_refused_in_one_line(tmp_path, capsys):
    assert main(["simulate", "--list", "--log", str(tmp_path / "no-such-folder" / "x.log")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write the log file" in err[0]


@pytest.mark.slow
def test_a_scan_appends_its_log_beside_the_scan_file_also_on_resume(tmp_path, monkeypatch, capsys):
    out = tmp_path / "night.h5"
    log_path = tmp_path / "night.log"
    emit = ScanRunner._emit
    stop_after = [3]

    def emit_and_stop(self, kind, position, message, **kw):   # the operator stops the first run after 3 positions
        emit(self, kind, position, message, **kw)
        if kind == EventKind.ACCEPTED:
            stop_after[0] -= 1
            if stop_after[0] == 0:
                self.abort()

    monkeypatch.setattr(ScanRunner, "_emit", emit_and_stop)
    assert main(["scan", "--protocol", "preview", "--sim", "--out", str(out)]) == 4      # aborted
    first = log_path.read_text()
    assert first and int(read_scan(out).acquired.sum()) == 3
    monkeypatch.setattr(ScanRunner, "_emit", emit)
    assert main(["scan", "--resume", str(out), "--sim"]) == 0
    text = log_path.read_text()
    assert text.startswith(first)                              # appended, the first run's story kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["night.h5", "night.log"]

    assert re.search(rf"INFO +nlos_lab\.app\.logs .*starting scan {re.escape(str(out))}", first)
    assert re.search(rf"INFO +nlos_lab\.app\.logs .*resuming scan {re.escape(str(out))}", text[len(first):])
    # the device exchanges, from the drivers' loggers at DEBUG: commands sent, replies received
    assert re.search(r"DEBUG +nlos_lab\.drivers\.gd2 .* -> b'MOVE -?\d+ -?\d+\*", text)
    assert re.search(r"DEBUG +nlos_lab\.drivers\.gd2 .* <- b'OK \d+\*", text)
    assert re.search(r"DEBUG +nlos_lab\.drivers\.sc1 .* START 1 frames .* ->", text)
    assert re.search(r"DEBUG +nlos_lab\.drivers\.sc1 .* frame \d+ received \(\d+ bytes", text)
    # the sequencer's positions: every one started and accepted, in one run or the other
    n = read_scan(out).acquired.size
    started = {int(m) for m in re.findall(r"sequencer .*\[position_started\] position (\d+):", text)}
    accepted = [int(m) for m in re.findall(r"sequencer .*\[accepted\] position (\d+):", text)]
    assert started == set(range(n)) and sorted(accepted) == list(range(n))
    # shortened: no frame is dumped into the log
    assert max(len(line) for line in text.splitlines()) < 400


def test_a_log_file_that_cannot_be_written_any_more_says_so_once(tmp_path, capsys, monkeypatch):
    with logs.configured(log_file=tmp_path / "full.log"):
        handler = next(h for h in logging.getLogger("nlos_lab").handlers if isinstance(h, logging.FileHandler))

        def refuse(*args):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(handler.stream, "write", refuse)
        for i in range(5):
            logging.getLogger("nlos_lab.drivers.gd2").debug("line %d", i)
    err = capsys.readouterr().err
    assert err.count("cannot write the log file") == 1 and "No space left" in err and "Traceback" not in err


@pytest.mark.slow
def test_the_demo_writes_a_fresh_scan_log_beside_its_scan(tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "demo-scan.log").write_text("an earlier demo's log\n")
    argv = ["demo", "--out", str(out), "--protocol", "preview", "--scene", "patch", "--preset", "fast"]
    assert main(argv) == 0
    text = (out / "demo-scan.log").read_text()
    assert "an earlier demo's log" not in text               # the demo starts a new scan, and a new log
    assert re.search(r"DEBUG +nlos_lab\.drivers\.gd2 .* -> b'MOVE ", text)
    assert len(re.findall(r"sequencer .*\[accepted\] position \d+:", text)) == 12


@pytest.mark.slow
def test_a_resent_galvo_command_and_a_reconnect_are_warnings(tmp_path, caplog):
    from nlos_lab.drivers.gd2 import GD2Galvo
    from nlos_lab.sim_devices.gd2 import SimGD2
    from nlos_lab.sim_devices.serial_servers import TcpServer

    sim = SimGD2()
    server = TcpServer(sim)
    galvo = GD2Galvo(server.url, reply_timeout_s=0.15, retries=2)
    try:
        with caplog.at_level(logging.DEBUG, logger="nlos_lab.drivers"):
            galvo.open()
            galvo.arm()
            sim.drop_replies(1, command="MOVE")
            galvo.move_codes(100, -200)
            galvo.reconnect()
    finally:
        galvo.close()
        server.stop()
    records = [(r.name, r.levelno, r.getMessage()) for r in caplog.records if r.name == "nlos_lab.drivers.gd2"]
    assert ("nlos_lab.drivers.gd2", logging.WARNING,
            f"GD-2 on {server.url!r}: no reply to 'MOVE 100 -200' (attempt 1 of 3); resending") in records
    assert ("nlos_lab.drivers.gd2", logging.WARNING, f"GD-2 on {server.url!r}: reconnecting") in records
    sent = [m for _, level, m in records if level == logging.DEBUG and " -> b'MOVE 100 -200*" in m]
    assert len(sent) == 2                                    # the command, then its resend


def test_warnings_reach_stderr_by_default_in_the_short_form(capsys):
    with logs.configured():
        logging.getLogger("nlos_lab.drivers.gd2").warning("GD-2 on %r: reconnecting", "/dev/ttyUSB0")
        logging.getLogger("nlos_lab.drivers.gd2").info("not shown")
    assert capsys.readouterr().err == "WARNING nlos_lab.drivers.gd2: GD-2 on '/dev/ttyUSB0': reconnecting\n"
