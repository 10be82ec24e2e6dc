"""Logging set-up of the command line: ``--verbose``, ``--log FILE`` and the log a scan writes beside its file.

Every module that has something to say logs to ``logging.getLogger(__name__)``, so the loggers form one tree
with a branch per layer (``nlos_lab.drivers.*`` for the real drivers, ``nlos_lab.sim_devices.*`` for the
simulated rig, the rest for the core and the composition root). Handlers are attached here, to the top logger, and
nowhere else: a library user (a script, the GUI) who configures nothing gets Python's default (warnings to
stderr), and the core stays free of any set-up. See docs/logging.md.

Levels: by default only WARNING and above reach stderr (the command line prints its own progress and scan
events there already); ``--verbose`` shows everything from DEBUG on stderr; ``--log FILE`` appends
everything from DEBUG to FILE. A layer's logger is set to DEBUG only while a handler wants DEBUG, so that a
run without one does not even format the drivers' debug lines.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path

LAYERS = ("nlos_lab",)
"""The top loggers: every handler of this module is attached to each of them (the drivers and the simulated
devices log under ``nlos_lab.drivers`` and ``nlos_lab.sim_devices``, so the package's logger holds them all)."""

FORMAT = "%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s [%(threadName)s]: %(message)s"
DATE_FORMAT = "%Y-%m-%d %H:%M:%S"
SHORT_FORMAT = "%(levelname)s %(name)s: %(message)s"
"""Without ``--verbose`` stderr shows the few warnings without the time and thread."""
DEFAULT_STDERR_LEVEL = logging.WARNING

_HELP_VERBOSE = "show every log line, from DEBUG on (device exchanges, scan positions), on stderr"
_HELP_LOG = "append every log line, from DEBUG on, to FILE (a scan also writes SCAN.log beside its scan file)"


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    """``--verbose`` and ``--log FILE`` on ``parser`` and, recursively, on every sub-command under it, so that
    they may be given before or after the sub-command. Their defaults are suppressed so that a sub-command's
    parser does not overwrite a value given before it; read them with :func:`options`."""
    group = parser.add_argument_group("logging")
    group.add_argument("--verbose", "-v", action="store_true", default=argparse.SUPPRESS, help=_HELP_VERBOSE)
    group.add_argument("--log", type=Path, metavar="FILE", default=argparse.SUPPRESS, help=_HELP_LOG)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):    # aliases name the same parser
                add_log_arguments(sub)


def options(args) -> tuple[bool, Path | None]:
    """(verbose, log file) of parsed arguments."""
    return bool(getattr(args, "verbose", False)), getattr(args, "log", None)


def _formatter(short: bool = False) -> logging.Formatter:
    return logging.Formatter(SHORT_FORMAT if short else FORMAT, DATE_FORMAT)


class _Installed:
    """Handlers attached to the layer loggers, and the levels those loggers had before; undone in reverse."""

    def __init__(self):
        self._handlers: list[logging.Handler] = []
        self._levels = {name: logging.getLogger(name).level for name in LAYERS}

    def add(self, handler: logging.Handler) -> None:
        for name in LAYERS:
            logging.getLogger(name).addHandler(handler)
        self._handlers.append(handler)
        _update_levels()

    def remove(self) -> None:
        for handler in reversed(self._handlers):
            for name in LAYERS:
                logging.getLogger(name).removeHandler(handler)
            handler.close()
        self._handlers.clear()
        for name, level in self._levels.items():
            logging.getLogger(name).setLevel(level)
        _update_levels()


def _update_levels() -> None:
    """Each layer logger at the lowest level one of its handlers takes (none: left as it is)."""
    for name in LAYERS:
        logger = logging.getLogger(name)
        ours = [h.level for h in logger.handlers if getattr(h, "_nlos_lab", False)]
        if ours:
            logger.setLevel(min(ours))


def _mark(handler: logging.Handler, level: int, short: bool = False) -> logging.Handler:
    handler.setLevel(level)
    handler.setFormatter(_formatter(short))
    handler._nlos_lab = True
    return handler


class _LogFile(logging.FileHandler):
    """A log file that, when a write fails (a full disk), says so once on stderr and stops writing, instead of
    printing a traceback for every line; the scan itself goes on."""

    broken = False

    def emit(self, record):
        if not self.broken:
            super().emit(record)

    def handleError(self, record):
        if self.broken:
            return
        self.broken = True
        err = sys.exc_info()[1]
        with contextlib.suppress(Exception):
            print(f"nlos-lab: cannot write the log file {self.baseFilename} any more ({err}); it stops here",
                  file=sys.stderr, flush=True)


def _file_handler(path: Path) -> logging.Handler:
    path = Path(path)
    try:
        return _mark(_LogFile(path, mode="a", encoding="utf-8"), logging.DEBUG)
    except OSError as err:
        from nlos_lab.errors import NlosLabError

        raise NlosLabError(f"cannot write the log file {path}: {err.strerror or err}") from err


@contextlib.contextmanager
def configured(verbose: bool = False, log_file: Path | None = None):
    """Logging for one command: a stderr handler (DEBUG with ``verbose``, else WARNING) and, with
    ``log_file``, a file handler taking everything from DEBUG. Removed again on exit (commands run in
    one process, as the tests do, do not pile up handlers)."""
    installed = _Installed()
    try:
        installed.add(_mark(logging.StreamHandler(sys.stderr), logging.DEBUG if verbose else DEFAULT_STDERR_LEVEL,
                            short=not verbose))
        if log_file is not None:
            installed.add(_file_handler(log_file))
        yield
    finally:
        installed.remove()


def scan_log_path(scan_path: Path) -> Path:
    """Where the log of the scan file ``scan_path`` goes: beside it, ``SCAN.log`` for ``SCAN.h5``."""
    return Path(scan_path).with_suffix(".log")


@contextlib.contextmanager
def scan_log(scan_path: Path, headline: str = ""):
    """While the block runs, append every log line from DEBUG on to :func:`scan_log_path` of ``scan_path``
    (appended to on resume, so one file tells the whole story of a scan). Yields the log's path."""
    path = scan_log_path(scan_path)
    installed = _Installed()
    try:
        installed.add(_file_handler(path))
        if headline:
            logging.getLogger(__name__).info("%s", headline)
        yield path
    finally:
        installed.remove()
