"""The parts of the layering that import-linter cannot check, read from the source (``ast``; nothing is imported).

The layers themselves are import-linter contracts (pyproject.toml's ``[tool.importlinter]``, run by
tests/test_import_contracts.py). Two rules stay here:

1. No module outside the composition root (``nlos_lab.app``) imports by name at run time
   (``importlib.import_module("...")``, ``__import__``): import-linter sees only import statements, so such an
   import would slip past every contract.
2. Every public exception class of the core (the ``nlos_lab/`` folder) lives in ``nlos_lab/errors.py``.

Each rule is also shown to fail on a violation planted in a copy of the source.
"""

from __future__ import annotations

import ast
import shutil
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMPOSITION_ROOT = "nlos_lab.app"
ERRORS_MODULE = "nlos_lab.errors"


def package_dirs(root: Path) -> dict[str, str]:
    """Installed package -> folder of the checkout (pyproject's ``[tool.setuptools.package-dir]``)."""
    return tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def modules(root: Path) -> dict[str, Path]:
    """Every module of the package under ``root``, by the dotted name it has once installed."""
    found = {}
    for package, folder in package_dirs(root).items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = list(path.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join([package, *parts])] = path
    return found


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def dynamic_imports(root: Path) -> list[str]:
    """Rule 1: ``path:line: module imports by name`` for each call of ``import_module`` or ``__import__``."""
    out = []
    for name, path in modules(root).items():
        if _within(name, COMPOSITION_ROOT):
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Call):
                fn = node.func
                called = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
                if called in ("import_module", "__import__"):
                    out.append(f"{path.relative_to(root)}:{node.lineno}: {name} imports by name "
                               f"({ast.unparse(node)}); import it with an import statement")
    return out


def error_classes_outside_errors(root: Path) -> list[str]:
    """Rule 2: public exception classes the core defines anywhere but ``nlos_lab/errors.py`` (the one home of
    the core's error tree, so a script finds every kind of failure in one place); private control-flow
    exceptions (``_Reject``) are the module's own business, and the drivers' protocol errors are the drivers'."""
    core = root / package_dirs(root)["nlos_lab"]
    out = []
    for name, path in modules(root).items():
        if name == ERRORS_MODULE or not path.is_relative_to(core):
            continue
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_") and any(
                    ast.unparse(b).split(".")[-1].endswith(("Error", "Exception")) for b in node.bases):
                out.append(f"{path.relative_to(root)}:{node.lineno}: {node.name}")
    return out


# --- the tree as it is ----------------------------------------------------------------------------------------

def test_the_checker_reads_the_mapped_folders_under_their_installed_names():
    """Guard against a checker that finds nothing because it reads nothing."""
    found = modules(ROOT)
    assert found["nlos_lab.drivers.gd2"] == ROOT / "drivers" / "gd2.py"
    assert found["nlos_lab.sim_devices.rig"] == ROOT / "sim_devices" / "rig.py"
    assert found["nlos_lab.ui.session"] == ROOT / "ui" / "session.py"
    assert found["nlos_lab.geometry"] == ROOT / "nlos_lab" / "geometry.py"


@pytest.mark.slow
def test_no_module_outside_the_composition_root_imports_by_name():
    assert dynamic_imports(ROOT) == []


@pytest.mark.slow
def test_every_public_error_class_of_the_core_lives_in_nlos_lab_errors():
    assert error_classes_outside_errors(ROOT) == []


# --- planted violations, in a copy of the source (what the tree itself holds is left out) ---------------------

def _copy_tree(dest: Path) -> Path:
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")
    for folder in package_dirs(ROOT).values():
        shutil.copytree(ROOT / folder, dest / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + text)


@pytest.mark.slow
def test_an_import_by_name_is_reported_outside_the_composition_root_only(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "reconstruct" / "grid.py",
            "\n\ndef _planted():\n    import importlib\n\n    return importlib.import_module('PySide6.QtCore')\n")
    _append(root / "sim_devices" / "rig.py", "\n\ndef _planted():\n    return __import__('nlos_lab.drivers.sc1')\n")
    _append(root / "nlos_lab" / "app" / "bench.py",
            "\n\ndef _planted():\n    import importlib\n\n    return importlib.import_module('nlos_lab.drivers.sc1')\n")
    found = [line for line in dynamic_imports(root) if line not in dynamic_imports(ROOT)]
    assert [line.split(":")[0] for line in found] == ["nlos_lab/reconstruct/grid.py", "sim_devices/rig.py"], found
    assert "nlos_lab.reconstruct.grid imports by name (importlib.import_module('PySide6.QtCore'))" in found[0]
    assert "nlos_lab.sim_devices.rig imports by name (__import__('nlos_lab.drivers.sc1'))" in found[1]


@pytest.mark.slow
def test_a_public_error_class_outside_nlos_lab_errors_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "io" / "scanfile.py", "\n\nclass PlantedError(ValueError):\n    pass\n")
    _append(root / "nlos_lab" / "io" / "ytal.py", "\n\nclass _PlantedReject(Exception):\n    pass\n")
    _append(root / "drivers" / "gd2.py", "\n\nclass PlantedDriverError(Exception):\n    pass\n")
    found = [line for line in error_classes_outside_errors(root) if line not in error_classes_outside_errors(ROOT)]
    assert [line.split(":")[0] for line in found] == ["nlos_lab/io/scanfile.py"], found
