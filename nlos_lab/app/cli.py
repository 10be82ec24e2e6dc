"""The ``nlos-lab`` command line (contract in ARCHITECTURE.md).

Every command prints progress on long work to stderr, exits non-zero with a one-line reason on bad
input, explains each option with its unit in ``--help``, and takes ``--verbose`` and ``--log FILE`` before
or after its name (:mod:`nlos_lab.app.logs`, docs/logging.md).

The top-level parser knows the commands from :data:`COMMANDS`, a static table of each command's name, one-line
help and the module that defines it, and imports a command's module only when that command is parsed: building
a command's options may import what they describe (the reconstruction methods, the scenes, the simulators), and
``nlos-lab --help`` needs none of it. :func:`main` therefore parses twice: once with every command a bare
placeholder, to learn which command is given, then with that command's own parser in place.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable
from dataclasses import dataclass

from nlos_lab.errors import NlosLabError

PROG = "nlos-lab"


@dataclass(frozen=True)
class Command:
    """One ``nlos-lab`` command: its ``name``, its one-line ``help`` (the listing of ``nlos-lab --help``), and
    ``module``'s function ``register(sub)``, which adds the command's parser (named ``name``, description and
    options) to the sub-parsers ``sub`` and sets its ``func``."""

    name: str
    module: str
    help: str
    register: str = "register"


COMMANDS: tuple[Command, ...] = (
    Command("simulate", "nlos_lab.app.cli_simulate",
            "render a simulated streak-camera scan of a hidden scene to a scan file"),
    Command("reconstruct", "nlos_lab.app.cli_reconstruct",
            "reconstruct a capture: volume, filter, confidence, surfaces"),
    Command("scan", "nlos_lab.app.cli_scan", "run a scan protocol and write a crash-safe scan file"),
    Command("gui", "nlos_lab.app.cli_gui",
            "the bench window: devices, protocol, live streak image and reconstruction"),
    Command("demo", "nlos_lab.app.cli_demo", "simulated scan + live and final reconstruction, end to end"),
    Command("devices", "nlos_lab.app.cli_devices", "talk to the devices (probe: connect, print identity and status)"),
    Command("sim-devices", "nlos_lab.app.cli_devices",
            "run the simulated rig (GD-2 on a pty and TCP, SC-1 on a TCP bridge) until Ctrl-C",
            register="register_sim_devices"),
    Command("convert", "nlos_lab.app.cli_convert",
            "convert a y-tal HDF5 capture or a MATLAB capture (.mat) to an nlos-lab scan file, or a scan file to "
            "y-tal"),
    Command("bench", "nlos_lab.app.cli_bench",
            "write a bench description template (init) or name every defect of one (check)"),
    Command("plot", "nlos_lab.app.cli_plot",
            "draw a reconstruction file as a figure (PNG, SVG or PDF) in world-frame mm"),
    Command("sweep", "nlos_lab.app.cli_sweep",
            "batch reconstructions and parameter sweeps on Dask (a local cluster unless --scheduler)"),
)
_BY_NAME = {c.name: c for c in COMMANDS}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")


class _Commands:
    """The sub-parsers as a command module sees them: a parser it adds gets its one-line help from
    :data:`COMMANDS` (the table is the one place that help is written)."""

    def __init__(self, sub):
        self._sub = sub

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        if name not in _BY_NAME:
            raise LookupError(f"command {name!r} is registered by a module but missing from COMMANDS in {__name__}")
        kwargs.setdefault("help", _BY_NAME[name].help)
        return self._sub.add_parser(name, **kwargs)


def _top_parser() -> tuple[_Parser, argparse._SubParsersAction]:
    from nlos_lab import __version__

    parser = _Parser(prog=PROG, description="Bench software for non-line-of-sight imaging (Velten et al. 2012).")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    return parser, sub


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The ``nlos-lab`` parser with the full parsers of ``commands`` (None: every command; their modules are
    imported) and a bare placeholder for each other command (its name and help only)."""
    from nlos_lab.app import logs

    wanted = set(_BY_NAME) if commands is None else set(commands)
    parser, sub = _top_parser()
    commands_view = _Commands(sub)
    for command in COMMANDS:
        if command.name in wanted:
            getattr(importlib.import_module(command.module), command.register)(commands_view)
            if command.name not in sub.choices:
                raise LookupError(f"{command.module}.{command.register} did not add the command {command.name!r}")
        else:
            sub.add_parser(command.name, help=command.help, add_help=False)
    logs.add_log_arguments(parser)     # on every command, before or after its name
    return parser


def command_of(argv: list[str]) -> str:
    """The command named on the command line ``argv``, found with every command a placeholder: only the
    top-level options (``--help``, ``--version``, ``--verbose``, ``--log FILE``) are read, and they act
    (``nlos-lab --help`` prints the table's listing and exits) without any command module being imported."""
    from nlos_lab.app import logs

    parser, sub = _top_parser()
    for command in COMMANDS:
        sub.add_parser(command.name, help=command.help, add_help=False)
    logs.add_log_arguments(parser)
    args, _ = parser.parse_known_args(argv)
    return args.command


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser([command_of(argv)])
    args = parser.parse_args(argv)
    from nlos_lab.app import logs

    verbose, log_file = logs.options(args)
    try:
        with logs.configured(verbose, log_file):
            return int(args.func(args) or 0)
    except NlosLabError as err:
        print(f"{PROG} {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
