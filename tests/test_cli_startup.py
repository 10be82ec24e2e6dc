"""The command line starts without the reconstruction, numba or the simulators, and every command it lists runs.

``nlos-lab --help`` lists the commands from the static table of :mod:`nlos_lab.app.cli`; a command's module (and
what its options describe) is imported only when that command is parsed. Checked in a fresh interpreter, whose
``sys.modules`` after the help says what the start imported. How long it takes is measured by
bench/cli_startup.py, not here.
"""

import json
import subprocess
import sys

import pytest

from nlos_lab.app import cli

HEAVY = ("numba", "scipy", "h5py", "matplotlib", "nlos_lab.reconstruct", "nlos_lab.sim_devices", "nlos_lab.drivers")

_PROBE = """
import json, runpy, sys
sys.argv = ["nlos-lab", *json.loads(sys.argv[1])]
try:
    runpy.run_module("nlos_lab", run_name="__main__")
except SystemExit as end:
    code = end.code
else:
    code = 0
print(json.dumps({"code": code, "modules": sorted(sys.modules)}), file=sys.stderr)
"""


def _run(*argv: str) -> tuple[int, str, list[str]]:
    """``python -m nlos_lab ARGV`` in a fresh interpreter: exit status, stdout, the modules it imported."""
    done = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(argv)], capture_output=True, text=True,
                          timeout=300)
    report = json.loads(done.stderr.strip().splitlines()[-1])
    return report["code"], done.stdout, report["modules"]


def _heavy(modules: list[str]) -> list[str]:
    return [m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY)]


def test_the_top_level_help_imports_no_command_and_no_heavy_library():
    code, out, modules = _run("--help")
    assert code == 0 and _heavy(modules) == []
    assert not [m for m in modules if m.startswith("nlos_lab.app.cli_")]
    for command in cli.COMMANDS:
        assert command.name in out and command.help.split()[0] in out


def test_the_version_and_a_bad_command_need_no_command_module_either():
    code, out, modules = _run("--version")
    assert code == 0 and out.startswith("nlos-lab ") and _heavy(modules) == []
    code, _, modules = _run("no-such-command")
    assert code == 2 and _heavy(modules) == []


def test_a_file_command_imports_only_its_own_module():
    """``bench --help`` needs neither the reconstruction nor the simulators; its module alone is imported."""
    code, out, modules = _run("bench", "--help")
    assert code == 0 and "init" in out and _heavy(modules) == []
    assert [m for m in modules if m.startswith("nlos_lab.app.cli_")] == ["nlos_lab.app.cli_bench"]


def test_the_table_names_exactly_the_commands_their_modules_register():
    """Each command's module adds the parser of the name the table gives it, with the table's one-line help."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert list(sub.choices) == [c.name for c in cli.COMMANDS]
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert helps == {c.name: c.help for c in cli.COMMANDS}


@pytest.mark.parametrize("name", [c.name for c in cli.COMMANDS])
def test_every_listed_command_runs_its_own_help(name, capsys):
    with pytest.raises(SystemExit) as end:
        cli.main([name, "--help"])
    assert end.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: nlos-lab {name}") and "--verbose" in out and "--log FILE" in out


@pytest.mark.parametrize("argv", [["-v", "bench", "check", "X"], ["bench", "check", "X", "--verbose"],
                                  ["--log", "L", "bench", "check", "X"], ["bench", "--log", "L", "check", "X"]])
def test_logging_options_before_or_after_the_command_reach_the_lazy_parser(argv):
    """The first pass learns the command with the logging options anywhere; the second parses them for real."""
    from nlos_lab.app import logs

    assert cli.command_of(argv) == "bench"
    args = cli.build_parser([cli.command_of(argv)]).parse_args(argv)
    verbose, log_file = logs.options(args)
    assert verbose == ("-v" in argv or "--verbose" in argv) and (log_file is not None) == ("--log" in argv)
