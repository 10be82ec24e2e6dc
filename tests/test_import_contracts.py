"""The layering contracts of pyproject.toml's ``[tool.importlinter]``, checked by import-linter.

import-linter builds its graph from the folder the root package is found in, but ``drivers/``,
``sim_devices/``, ``ui/`` and ``protocols/`` join ``nlos_lab`` only when it is installed (pyproject's
``[tool.setuptools.package-dir]``): in the checkout they lie beside ``nlos_lab/``, where import-linter cannot see
them. So each check lays the tree out as it installs, in a temporary folder (every mapped folder copied to its
dotted place, the mapping read from pyproject.toml), and runs ``lint-imports`` from that folder. import-linter puts
its working directory first on ``sys.path`` and the editable install's finder comes after every path entry, so
``nlos_lab`` is the copy; the planted violations below, in the copy's drivers and simulators, show that it is.

Each contract is also shown to fail: every case plants one import (or one new module) in a fresh copy and expects
import-linter to report that contract broken.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"


def _config() -> dict:
    return tomllib.loads(PYPROJECT.read_text())


def contract_names() -> dict[str, str]:
    """Each contract's name (what import-linter prints) by its id."""
    return {c["id"]: c["name"] for c in _config()["tool"]["importlinter"]["contracts"]}


def assemble(dest: Path) -> Path:
    """The package as it installs, under ``dest``: each folder of ``package-dir`` copied to its dotted place.

    Sorted, a package comes before the packages mapped into it; a mapped package that already has a folder
    of that name inside its parent's copy raises, since the installed package would not hold that folder."""
    for package, folder in sorted(_config()["tool"]["setuptools"]["package-dir"].items()):
        shutil.copytree(ROOT / folder, dest.joinpath(*package.split(".")),
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def lint(tree: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the assembled ``tree``, with the contracts of the checkout's pyproject.toml."""
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.fail("import-linter is not installed: install the test extras (pip install -e '.[test]')")
    # a wide console keeps each contract's name and its KEPT/BROKEN on one line
    env = {**os.environ, "PYTHONPATH": str(tree), "COLUMNS": "500"}
    return subprocess.run([str(exe), "--no-cache", "--no-logo", str(PYPROJECT)], cwd=tree, env=env,
                          capture_output=True, text=True)


def _report(result: subprocess.CompletedProcess[str]) -> str:
    return result.stdout + result.stderr


# --- the tree as it is ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_the_tree_keeps_every_contract(tmp_path):
    result = lint(assemble(tmp_path))
    assert result.returncode == 0, _report(result)
    for name in contract_names().values():
        assert f"{name} KEPT" in result.stdout, _report(result)


# --- planted violations, one per copy -------------------------------------------------------------------------

def _in_function(statement: str) -> str:
    return f"\n\ndef _planted():\n    {statement}\n"


PLANTED = [
    # a model module reaching a driver, even where it runs only when called
    ("layers", "nlos_lab/geometry.py", _in_function("from nlos_lab.drivers.gd2 import GD2Galvo"),
     "nlos_lab.geometry -> nlos_lab.drivers.gd2"),
    # a new module of the package has no place until the layers contract gives it one
    ("layers", "nlos_lab/unplaced.py", "import numpy\n", "- nlos_lab.unplaced"),
    # the window reaching into the composition root instead of being handed its benches
    ("layers", "nlos_lab/ui/session.py", _in_function("from nlos_lab.app.bench import open_bench"),
     "nlos_lab.ui.session -> nlos_lab.app.bench"),
    # acquisition and reconstruction are independent; an import for type hints only ties them as much
    ("layers", "nlos_lab/reconstruct/grid.py",
     "\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n"
     "    from nlos_lab.acquisition.limits import DeviceLimits\n",
     "nlos_lab.reconstruct.grid -> nlos_lab.acquisition.limits"),
    # a driver that knew its simulator could not be trusted on the real device
    ("layers", "nlos_lab/drivers/gd2.py", _in_function("from nlos_lab.sim_devices import gd2_firmware"),
     "nlos_lab.drivers.gd2 -> nlos_lab.sim_devices.gd2_firmware"),
    # PicoQuant's TCSPC library belongs to its driver: the core never imports it
    ("core-libraries", "nlos_lab/acquisition/devices/camera.py", _in_function("import snAPI"),
     "nlos_lab.acquisition.devices.camera -> snAPI"),
    ("core-libraries", "nlos_lab/io/scanfile.py", "\nimport serial  # noqa: E402\n", "nlos_lab.io.scanfile -> serial"),
    # a driver that rendered a scene could hand back a measurement no device made
    ("drivers", "nlos_lab/drivers/sc1.py", _in_function("from nlos_lab import simulate"),
     "nlos_lab.drivers.sc1 -> nlos_lab.simulate"),
    # a simulator implementing the driver's interface would test nothing of the driver
    ("sim-devices", "nlos_lab/sim_devices/gd2.py", "\nfrom nlos_lab.acquisition.devices import GalvoScanner  # noqa\n",
     "nlos_lab.sim_devices.gd2 -> nlos_lab.acquisition.devices"),
    # gd2 imports gd2_protocol at its top; the way back, inside a function, still closes a circle
    ("no-circles", "nlos_lab/drivers/gd2_protocol.py", _in_function("from nlos_lab.drivers import gd2"),
     ".gd2_protocol -> .gd2"),
]


def test_every_contract_has_a_planted_violation():
    assert {case[0] for case in PLANTED} == set(contract_names())


@pytest.mark.parametrize(("contract", "path", "planted", "reported"), PLANTED,
                         ids=[f"{c}:{p.removeprefix('nlos_lab/')}" for c, p, _, _ in PLANTED])
@pytest.mark.slow
def test_a_planted_import_breaks_its_contract(tmp_path, contract, path, planted, reported):
    tree = assemble(tmp_path)
    target = tree / path
    target.write_text((target.read_text() if target.exists() else "") + planted)
    result = lint(tree)
    assert result.returncode != 0, _report(result)
    assert f"{contract_names()[contract]} BROKEN" in result.stdout, _report(result)
    assert reported in result.stdout, _report(result)
