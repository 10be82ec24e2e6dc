"""The layering of the project, checked on its source (``ast``; nothing is imported): see docs/architecture.md.

1. The core (``nlos_lab`` outside ``nlos_lab/app/``) never imports ``drivers``, ``sim_devices``, ``ui``,
   ``nlos_lab.app``, Qt (PySide6, pyqtgraph) or the transports (serial, usb), anywhere in a file: at the
   top, inside a function, or through ``importlib.import_module("...")``. Only the documented shims
   (``nlos_lab/cli.py``, ``nlos_lab/scripting.py``) reach into ``nlos_lab.app``, and they hold nothing
   but re-exports.
2. The drivers and the simulators never import each other (the simulators stand behind the transport; a
   driver that knew its simulator could not be trusted on the real device), nor ``ui`` or ``nlos_lab.app``.
3. No import circles among the ``nlos_lab`` modules' import-time (top-level) imports.

Each rule is also shown to fail: the tests below plant a violation in a copy of the tree and expect the
checker to name it.
"""

from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("nlos_lab", "drivers", "sim_devices", "ui")
COMPOSITION_ROOT = "nlos_lab.app"
CORE_FORBIDDEN = ("drivers", "sim_devices", "ui", COMPOSITION_ROOT, "PySide6", "pyqtgraph", "serial", "usb")
SHIMS = {"nlos_lab.cli": "nlos_lab.app.cli", "nlos_lab.app.scripting": "nlos_lab.app.scripting",
         **{f"nlos_lab.{old}": f"nlos_lab.{new}" for old, new in (
             ("scanfile", "io.scanfile"), ("benchfile", "io.benchfile"),
             ("hpdta_img", "io.hpdta_img"), ("figures", "io.figures"), ("devices", "acquisition.devices"),
             ("protocols", "acquisition.protocols"), ("sequencer", "acquisition.sequencer"),
             ("calibration", "acquisition.calibration"), ("live", "reconstruct.live"),
             ("sweep", "reconstruct.sweep"))},
         "nlos_lab.ytal": ("nlos_lab.io.ytal", "nlos_lab.io.capture")}
"""Old public paths kept for users and scripts, each with the module it now lives in: a shim imports that
module (the first two reach into ``nlos_lab.app``; ``load_capture`` left ``nlos_lab.io.ytal`` for
``nlos_lab.io.capture``) and does nothing else."""
APART = tuple((a, b) for a in ("drivers", "sim_devices")
              for b in ("drivers", "sim_devices", "ui", COMPOSITION_ROOT) if a != b)
"""Drivers and simulators never import each other, nor the window or the composition root that wires them."""


@dataclass(frozen=True)
class Import:
    module: str          # the importing module, dotted
    target: str          # what it imports, dotted (``from a import b`` gives a.b when that is a module, else a)
    line: int
    top_level: bool      # runs when the module is imported (not inside a function)


def modules(root: Path) -> dict[str, Path]:
    """Every module of the project's packages under ``root``, by dotted name."""
    found = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


class _Collector(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, known: dict[str, Path]):
        self.module, self.is_package, self.known = module, is_package, known
        self.depth = 0
        self.found: list[Import] = []

    def _add(self, target: str, node) -> None:
        self.found.append(Import(self.module, target, node.lineno, self.depth == 0))

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.module.split(".")
            if not self.is_package:
                base = base[:-1]
            base = base[:len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            self._add(sub if sub in self.known else source, node)

    def visit_Call(self, node: ast.Call) -> None:
        fn = node.func
        name = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
        if name in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            self._add(node.args[0].value, node)
        self.generic_visit(node)


def imports(root: Path) -> list[Import]:
    known = modules(root)
    found = []
    for name, path in known.items():
        c = _Collector(name, path.name == "__init__.py", known)
        c.visit(ast.parse(path.read_text(), filename=str(path)))
        found += c.found
    return found


def home_modules(shim: str) -> tuple[str, ...]:
    """The module(s) a shim re-exports."""
    homes = SHIMS[shim]
    return (homes,) if isinstance(homes, str) else tuple(homes)


def _homes(shim: str) -> str:
    return " or ".join(home_modules(shim))


def _is_home(target: str, shim: str) -> bool:
    return any(_within(target, h) for h in home_modules(shim))


def _is_reexport_only(path: Path) -> bool:
    """A shim's body: a docstring, imports, ``__all__ = [...]`` and ``if __name__ == "__main__":``."""
    for i, node in enumerate(ast.parse(path.read_text()).body):
        if i == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            continue
        if isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["__all__"]:
            continue
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            continue
        return False
    return True


def layer_violations(root: Path) -> list[str]:
    """Rules 1 and 2: one line per offending import, ``path:line: what (rule)``."""
    known = modules(root)
    out = []
    found = imports(root)
    for imp in found:
        where = f"{known[imp.module].relative_to(root)}:{imp.line}: {imp.module} imports {imp.target}"
        if _within(imp.module, "nlos_lab") and not _within(imp.module, COMPOSITION_ROOT):
            if imp.module in SHIMS and _is_home(imp.target, imp.module):
                continue
            bad = [f for f in CORE_FORBIDDEN if _within(imp.target, f)]
            if bad:
                out.append(f"{where} (the core never imports {bad[0]}; wire it in {COMPOSITION_ROOT})")
        for a, b in APART:
            if _within(imp.module, a) and _within(imp.target, b):
                out.append(f"{where} ({a} never imports {b})")
    for shim in sorted(SHIMS.keys() & known.keys()):
        if not _is_reexport_only(known[shim]):
            out.append(f"{known[shim].relative_to(root)}: the shim {shim} holds more than re-exports of "
                       f"{_homes(shim)}")
        others = [i for i in found if i.module == shim and not _is_home(i.target, shim)
                  and any(_within(i.target, pkg) for pkg in PACKAGES)]
        for imp in others:
            out.append(f"{known[shim].relative_to(root)}:{imp.line}: the shim {shim} imports {imp.target}, "
                       f"not its new home {_homes(shim)}")
    return list(dict.fromkeys(out))      # one line per import statement, however many names it takes


def import_graph(root: Path, *, top_level_only: bool = True) -> dict[str, set[str]]:
    """Edges between ``nlos_lab`` modules; by default only the imports that run at import time."""
    known = modules(root)
    graph: dict[str, set[str]] = {m: set() for m in known if _within(m, "nlos_lab")}
    for imp in imports(root):
        if imp.module in graph and imp.target in graph and imp.target != imp.module \
                and (imp.top_level or not top_level_only):
            graph[imp.module].add(imp.target)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(groups)


# --- the tree as it is --------------------------------------------------------------------------------------

def test_the_tree_keeps_its_layers():
    assert layer_violations(ROOT) == []


def test_no_import_circles_among_the_core_modules():
    """None at import time, and none either through the imports tucked inside functions (a circle hidden
    that way still ties two modules into one: neither can be read, moved or tested without the other)."""
    assert circles(import_graph(ROOT)) == []
    assert circles(import_graph(ROOT, top_level_only=False)) == []


def test_the_checker_sees_the_composition_root_wiring_the_devices():
    """Guard against a checker that finds nothing because it reads nothing: the composition root's own
    imports of the drivers and simulators are seen (and allowed there)."""
    targets = {(i.module, i.target) for i in imports(ROOT)}
    assert ("nlos_lab.app.bench", "nlos_lab.drivers.gd2") in targets
    assert ("nlos_lab.app.bench", "nlos_lab.sim_devices.rig") in targets
    assert ("nlos_lab.ui.session", "nlos_lab.app.bench") in targets


# --- planted violations, in a copy of the tree ----------------------------------------------------------------

def _copy_tree(tmp_path: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + text)


def test_a_core_module_importing_a_driver_inside_a_function_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "geometry.py", "\n\ndef _planted():\n    from nlos_lab.drivers.gd2 import GD2Galvo\n\n"
                                               "    return GD2Galvo\n")
    found = layer_violations(root)
    assert len(found) == 1
    assert "nlos_lab/geometry.py" in found[0] and "imports nlos_lab.drivers.gd2" in found[0]
    assert "the core never imports drivers" in found[0]


def test_the_core_reaching_qt_the_transports_or_the_composition_root_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "scan.py", "\nimport serial  # noqa\n")
    _append(root / "nlos_lab" / "reconstruct" / "grid.py",
            "\n\ndef _planted():\n    import importlib\n\n    return importlib.import_module('PySide6.QtCore')\n")
    _append(root / "nlos_lab" / "acquisition" / "sequencer.py",
            "\n\ndef _planted():\n    from ..app import bench\n\n    return bench\n")
    found = "\n".join(layer_violations(root))
    assert "nlos_lab/scan.py" in found and "imports serial" in found
    assert "nlos_lab/reconstruct/grid.py" in found and "imports PySide6.QtCore" in found
    assert "nlos_lab/acquisition/sequencer.py" in found and "imports nlos_lab.app.bench" in found


def test_a_driver_importing_a_simulator_and_back_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "drivers" / "gd2.py", "\n\ndef _planted():\n    from nlos_lab.sim_devices.gd2 import SimGD2\n\n"
                                         "    return SimGD2\n")
    _append(root / "sim_devices" / "rig.py", "\nimport nlos_lab.drivers.sc1  # noqa\n")
    found = layer_violations(root)
    assert any("drivers/gd2.py" in f and "drivers never imports sim_devices" in f for f in found), found
    assert any("sim_devices/rig.py" in f and "sim_devices never imports drivers" in f for f in found), found
    assert len(found) == 2
    _append(root / "sim_devices" / "serve.py", "\n\ndef _planted():\n    from nlos_lab.app.bench import open_bench\n\n"
                                               "    return open_bench\n")
    found = layer_violations(root)
    assert any("sim_devices/serve.py" in f and "sim_devices never imports nlos_lab.app" in f for f in found), found


def test_a_shim_that_grows_code_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "scripting.py", "\n\ndef helper():\n    return 1\n")
    assert layer_violations(root) == [
        "nlos_lab/scripting.py: the shim nlos_lab.app.scripting holds more than re-exports of nlos_lab.app.scripting"]


def test_a_moved_module_shim_that_imports_elsewhere_or_grows_code_is_reported(tmp_path):
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "scanfile.py", "\nfrom nlos_lab.io.ytal import load_ytal\nVERSION = 1\n")
    assert layer_violations(root) == [
        "nlos_lab/scanfile.py: the shim nlos_lab.scanfile holds more than re-exports of nlos_lab.io.scanfile",
        "nlos_lab/scanfile.py:5: the shim nlos_lab.scanfile imports nlos_lab.io.ytal, not its new home "
        "nlos_lab.io.scanfile"]


def test_an_import_circle_is_reported(tmp_path):
    """geometry is imported by scanfile; geometry importing scanfile back at its top closes a circle."""
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "geometry.py", "\nfrom nlos_lab import scanfile  # noqa\n")
    found = circles(import_graph(root))
    assert len(found) == 1 and {"nlos_lab.geometry", "nlos_lab.io.scanfile"} <= set(found[0])
    # the same import inside a function runs only when called: not a circle at import time
    root2 = tmp_path / "lazy"
    root2.mkdir()
    _copy_tree(root2)
    _append(root2 / "nlos_lab" / "geometry.py", "\n\ndef _planted():\n    from nlos_lab import scanfile\n\n"
                                                "    return scanfile\n")
    assert circles(import_graph(root2)) == []


def error_classes_outside_errors(root: Path) -> list[str]:
    """Public exception classes the core defines anywhere but ``nlos_lab/errors.py`` (the one home of the
    core's error tree, so a script finds every kind of failure in one place); private control-flow
    exceptions (``_Reject``) are the module's own business."""
    out = []
    for name, path in modules(root).items():
        if not _within(name, "nlos_lab") or name == "nlos_lab.errors":
            continue
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_") and any(
                    ast.unparse(b).split(".")[-1].endswith(("Error", "Exception")) for b in node.bases):
                out.append(f"{path.relative_to(root)}:{node.lineno}: {node.name}")
    return out


def test_every_public_error_class_of_the_core_lives_in_nlos_lab_errors(tmp_path):
    assert error_classes_outside_errors(ROOT) == []
    root = _copy_tree(tmp_path)
    _append(root / "nlos_lab" / "io" / "scanfile.py", "\n\nclass PlantedError(ValueError):\n    pass\n")
    assert [line.split(":")[0] for line in error_classes_outside_errors(root)] == ["nlos_lab/io/scanfile.py"]
