"""The package as a user gets it: a wheel built from the sources holds one import package (``nlos_lab``) with
its data and the licence, and installed in a fresh environment, away from the checkout, it runs the demo
and builds the bench window from its own files, with no generic top-level name (``drivers``, ``ui``)."""

from __future__ import annotations

import fnmatch
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path, PurePosixPath

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
PACKAGES: list[str] = SETUPTOOLS["packages"]
PACKAGE_DIR: dict[str, str] = SETUPTOOLS.get("package-dir", {})
PACKAGE_DATA: dict[str, list[str]] = SETUPTOOLS.get("package-data", {})
VERSION = PYPROJECT["project"]["version"]
DIST_INFO = f"nlos_lab-{VERSION}.dist-info"
GENERIC_NAMES = ("drivers", "sim_devices", "ui", "protocols")
"""Top-level names the repository's folders would install as without the package-dir mapping."""

DEMO_OUTPUTS = ("demo-scan.h5", "demo-recon.h5", "demo-points.ply", "demo-depth.png")

# What a clean clone does not hold (.gitignore): a copy without them builds what a clean clone builds.
_NOT_SOURCES = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "*.pyc",
                                      ".pytest_cache", ".ruff_cache", ".hypothesis", "out", "*.h5")


def _source_folder(package: str) -> Path:
    """The folder setuptools builds ``package`` from: the longest prefix of its name that package-dir maps."""
    parts = package.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in PACKAGE_DIR:
            return ROOT / PACKAGE_DIR[prefix] / Path(*parts[n:])
    return ROOT / Path(*parts)


def _is_package_data(package: str, relative: str) -> bool:
    patterns = [*PACKAGE_DATA.get(package, []), *PACKAGE_DATA.get("*", []), *PACKAGE_DATA.get("", [])]
    return any(fnmatch.fnmatch(relative, pattern) for pattern in patterns)


def _files_of(package: str) -> list[str]:
    """Paths, relative to the package's folder, of its files and of those in its subfolders that are not
    packages themselves (data folders); compiled files left out."""
    folder = _source_folder(package)
    files = []
    for path in sorted(folder.rglob("*")):
        inner = path.relative_to(folder).parent
        if not path.is_file() or "__pycache__" in path.parts or path.suffix == ".pyc":
            continue
        subfolders = [folder.joinpath(*inner.parts[:n + 1]) for n in range(len(inner.parts))]
        if not any((sub / "__init__.py").is_file() for sub in subfolders):
            files.append(path.relative_to(folder).as_posix())
    return files


def _shipped_files() -> set[str]:
    """Paths inside the wheel of every module and declared data file of the listed packages."""
    return {f"{package.replace('.', '/')}/{relative}" for package in PACKAGES for relative in _files_of(package)
            if ("/" not in relative and relative.endswith(".py")) or _is_package_data(package, relative)}


def test_every_package_folder_is_listed_and_every_listed_package_has_its_folder():
    """setuptools ships only the listed packages: a folder with an __init__.py under a mapped folder that is
    missing from ``packages`` would install without that subpackage, and an entry without its folder
    (a renamed folder, or one shadowed by a longer mapping) breaks the build."""
    found: dict[str, list[Path]] = {}
    for package, folder in PACKAGE_DIR.items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            found.setdefault(".".join((package, *init.parent.relative_to(base).parts)), []).append(init.parent)
    assert "nlos_lab.drivers" in found and "nlos_lab.protocol_files" in found   # the walk saw the mapped folders
    unlisted = sorted(f"{name} ({found[name][0].relative_to(ROOT)})" for name in set(found) - set(PACKAGES))
    assert not unlisted, f"packages missing from [tool.setuptools] packages in pyproject.toml: {unlisted}"
    clashes = {name: [str(f.relative_to(ROOT)) for f in folders] for name, folders in found.items()
               if len(folders) > 1}
    assert not clashes, f"two folders map to one package (the longer mapping wins, the other is lost): {clashes}"
    for package in PACKAGES:
        folder = _source_folder(package)
        assert (folder / "__init__.py").is_file(), f"{package} is listed, but {folder} has no __init__.py"


def test_every_data_file_of_a_package_folder_is_declared_package_data():
    """A non-Python file in a package's folder (a protocol, a style sheet) installs only when package-data
    names it; a new one left out would work in the checkout and be missing from the wheel."""
    undeclared = [f"{_source_folder(package).relative_to(ROOT).as_posix()}/{relative}"
                  for package in PACKAGES for relative in _files_of(package)
                  if not relative.endswith(".py") and not _is_package_data(package, relative)]
    assert not undeclared, f"files not in [tool.setuptools.package-data] of pyproject.toml: {undeclared}"


def _build_backend_missing() -> str | None:
    """Why the test interpreter cannot build the wheel without fetching the build backend, or None."""
    for text in PYPROJECT["build-system"]["requires"]:
        requirement = Requirement(text)
        try:
            installed = importlib.metadata.version(requirement.name)
        except importlib.metadata.PackageNotFoundError:
            return f"{requirement.name} (build-system requires {text}) is not installed"
        if not requirement.specifier.contains(installed, prereleases=True):
            return f"{requirement.name} {installed} is installed, the build-system requires {text}"
    setuptools_version = Version(importlib.metadata.version("setuptools"))
    if setuptools_version < Version("70.1"):
        # bdist_wheel moved into setuptools in 70.1; before, it is the separate wheel package
        try:
            importlib.metadata.version("wheel")
        except importlib.metadata.PackageNotFoundError:
            return f"setuptools {setuptools_version} builds wheels only with the wheel package, not installed"
    return None


def _run(args, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(a) for a in args], capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, (f"{' '.join(map(str, args))} exited {proc.returncode}\n"
                                  f"stdout: {proc.stdout[-3000:]}\nstderr: {proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built by the test interpreter's own setuptools from a copy of the sources (setuptools'
    build/ folder in a checkout keeps files of earlier builds, which would ship, and concurrent builds
    would share it)."""
    reason = _build_backend_missing()
    if reason:
        pytest.skip(f"cannot build the wheel offline: {reason}; pip install 'setuptools>=70.1' into the test "
                    f"environment")
    source = tmp_path_factory.mktemp("sources") / "nlos-lab"
    shutil.copytree(ROOT, source, ignore=_NOT_SOURCES)
    out = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "--disable-pip-version-check", "-w", out, source], timeout=600)
    wheels = list(out.glob("nlos_lab-*.whl"))
    assert len(wheels) == 1, f"expected one nlos_lab wheel in {out}, found {[w.name for w in out.iterdir()]}"
    return wheels[0]


@pytest.mark.slow
def test_the_wheel_holds_one_import_package_with_its_modules_data_and_licence(wheel):
    """Every module and declared data file of the listed packages (the shipped protocols, py.typed), under
    nlos_lab/ only: nothing else at the top, no generic name, and the repository's LICENSE in the metadata."""
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        licences = [n for n in names if n.startswith(f"{DIST_INFO}/") and PurePosixPath(n).name == "LICENSE"]
        licence = archive.read(licences[0]) if len(licences) == 1 else None
        entry_points = archive.read(f"{DIST_INFO}/entry_points.txt").decode()
    top_level = {name.split("/")[0] for name in names}
    assert top_level == {"nlos_lab", DIST_INFO}, f"unexpected top-level entries: {top_level - {'nlos_lab', DIST_INFO}}"
    named = {"nlos_lab/protocol_files/paper-60.toml", "nlos_lab/py.typed", "nlos_lab/drivers/gd2.py",
             "nlos_lab/sim_devices/rig.py", "nlos_lab/ui/main_window.py", "nlos_lab/ui/app.py"}
    missing = sorted((named | _shipped_files()) - names)
    assert not missing, f"missing from the wheel: {missing}"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")], "compiled files in the wheel"
    assert licence == (ROOT / "LICENSE").read_bytes(), f"the dist-info holds {licences} instead of the LICENSE"
    script = PYPROJECT["project"]["scripts"]["nlos-lab"]
    assert f"nlos-lab = {script}" in entry_points


def _clean_env(cache: Path) -> dict[str, str]:
    """The environment a user's shell would give: no PYTHONPATH (nothing reaches the checkout) and no
    variables of this package that a test set; numba compiles into ``cache``, not the user's cache (whose
    older source versions a new one would prune)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PYTHON", "NLOS_", "NUMBA_CACHE")) and k != "VIRTUAL_ENV"}
    env.update(XDG_CACHE_HOME=str(cache), QT_QPA_PLATFORM="offscreen", PYTHONNOUSERSITE="1")
    return env


class FreshInstall:
    """A fresh virtual environment holding the wheel; its scripts run from an empty folder outside the checkout."""

    def __init__(self, home: Path, wheel: Path):
        self.venv = home / "venv"
        self.cwd = home / "work"
        self.cwd.mkdir()
        self.env = _clean_env(home / "cache")
        self.bin = self.venv / ("Scripts" if os.name == "nt" else "bin")
        self.python = self.bin / ("python.exe" if os.name == "nt" else "python")
        _run([sys.executable, "-m", "venv", self.venv], cwd=self.cwd, env=self.env, timeout=300)
        _run([self.python, "-m", "pip", "install", "--no-deps", "--no-index", "--disable-pip-version-check", wheel],
             cwd=self.cwd, env=self.env, timeout=300)
        self.site = Path(self.run_python("import sysconfig; print(sysconfig.get_path('purelib'))").strip())
        # The dependencies come from the test environment instead of the registry. A .pth line that is a
        # folder only appends it to sys.path: Python processes the .pth files of site-packages folders, not of
        # folders named this way, so the test environment's editable-install finder (its own .pth) stays out.
        self.test_site = list(dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")]))
        (self.site / "_test_environment_dependencies.pth").write_text("\n".join(self.test_site) + "\n")

    def run_python(self, code: str, *args, timeout: float = 300) -> str:
        return _run([self.python, "-c", code, *args], cwd=self.cwd, env=self.env, timeout=timeout).stdout

    def run_script(self, name: str, *args, timeout: float = 300) -> subprocess.CompletedProcess:
        return _run([self.bin / name, *args], cwd=self.cwd, env=self.env, timeout=timeout)


@pytest.fixture(scope="module")
def fresh(wheel, tmp_path_factory) -> FreshInstall:
    return FreshInstall(tmp_path_factory.mktemp("fresh"), wheel)


def _inside(path: str | Path, folder: Path) -> bool:
    return Path(path).resolve().is_relative_to(folder.resolve())


_WHERE_FROM = """
import importlib, importlib.metadata, json, sys
modules = ["nlos_lab", "nlos_lab.app.cli", "nlos_lab.drivers.gd2", "nlos_lab.sim_devices.rig", "nlos_lab.ui",
           "nlos_lab.protocol_files"]
files = {name: importlib.import_module(name).__file__ for name in modules}
generic = {}
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
        generic[name] = "imported"
    except ModuleNotFoundError:
        generic[name] = "not found"
from nlos_lab.acquisition.protocols import PROTOCOLS_DIR
dist = importlib.metadata.distribution("nlos-lab")
print(json.dumps({"files": files, "generic": generic, "protocols_dir": str(PROTOCOLS_DIR),
                  "dist_at": str(dist.locate_file("")), "dist_files": [str(f) for f in dist.files or []],
                  "finders": [m for m in sys.modules if m.startswith("__editable__")], "sys_path": sys.path}))
"""


@pytest.mark.slow
def test_the_fresh_install_imports_its_own_copy_and_no_generic_top_level_name(fresh):
    found = json.loads(fresh.run_python(_WHERE_FROM, *GENERIC_NAMES))
    assert not found["finders"], f"the checkout's editable-install finder is loaded: {found['finders']}"
    for name, file in found["files"].items():
        assert _inside(file, fresh.site) and not _inside(file, ROOT), f"{name} imported from {file}"
    assert _inside(found["protocols_dir"], fresh.site), found["protocols_dir"]
    assert Path(found["dist_at"]).resolve() == fresh.site.resolve(), "nlos-lab's metadata is not the wheel's"
    assert "nlos_lab/protocol_files/paper-60.toml" in found["dist_files"]
    assert found["generic"] == dict.fromkeys(GENERIC_NAMES, "not found")
    checkout = [p for p in found["sys_path"] if p and _inside(p, ROOT) and p not in fresh.test_site]
    assert not checkout, f"folders of the checkout on sys.path: {checkout}"


_REQUIREMENTS_MET = """
import importlib.metadata as md, json
from packaging.requirements import Requirement
checked, unmet = [], []
for text in md.requires("nlos-lab") or []:
    requirement = Requirement(text)
    if requirement.marker is not None and not requirement.marker.evaluate({"extra": ""}):
        continue                                       # an extra's requirement (test tools)
    checked.append(requirement.name)
    try:
        installed = md.version(requirement.name)
    except md.PackageNotFoundError:
        unmet.append(f"{text}: not installed")
        continue
    if not requirement.specifier.contains(installed, prereleases=True):
        unmet.append(f"{text}: {installed} installed")
print(json.dumps({"checked": checked, "unmet": unmet}))
"""


@pytest.mark.slow
def test_every_requirement_of_the_installed_distribution_is_met(fresh):
    """What the demo and the window below run on is what the wheel declares, so they prove the declared
    dependencies suffice only when each is installed at an allowed version."""
    result = json.loads(fresh.run_python(_REQUIREMENTS_MET))
    declared = [Requirement(text).name for text in PYPROJECT["project"]["dependencies"]]
    assert result["checked"] == declared
    assert not result["unmet"], f"requirements of nlos-lab not met: {result['unmet']}"


@pytest.mark.slow
def test_the_installed_command_runs_the_demo_from_outside_the_checkout(fresh):
    """The README's main job on the installed package: the shipped paper-60 protocol (package data) on the
    simulated bench, reconstructed, every result written and named."""
    from nlos_lab.io.scanfile import read_scan
    from nlos_lab.reconstruct import read_reconstruction

    out = fresh.cwd / "demo-out"
    proc = fresh.run_script("nlos-lab", "demo", "--out", out, timeout=1200)
    assert "Traceback" not in proc.stderr
    for name in DEMO_OUTPUTS:
        assert str(out / name) in proc.stdout, f"{name} not named in the demo's output"
    protocol = tomllib.loads((ROOT / "protocols" / "paper-60.toml").read_text(encoding="utf-8"))
    scan = read_scan(out / "demo-scan.h5")
    assert scan.acquired.all() and scan.setup.n_positions == protocol["scan"]["positions"]
    assert len(read_reconstruction(out / "demo-recon.h5").points) > 0
    assert (out / "demo-points.ply").read_bytes().startswith(b"ply\n")
    png = (out / "demo-depth.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and b"IEND" in png[-12:]
    help_text = _run([fresh.python, "-m", "nlos_lab", "demo", "--help"], cwd=fresh.cwd, env=fresh.env).stdout
    assert "--protocol" in help_text                     # python -m nlos_lab is the same command line


_WINDOW = """
import sys
from pathlib import Path
from PySide6 import QtWidgets
app = QtWidgets.QApplication([])
from nlos_lab.app.cli_gui import make_window
from nlos_lab.ui import main_window
win = make_window(output_dir=Path(sys.argv[1]), refresh_ms=40)
win.show()
app.processEvents()
win.close()
app.processEvents()
print(main_window.__file__)
"""


@pytest.mark.slow
def test_the_installed_window_builds_offscreen(fresh):
    """The bench window, wired as ``nlos-lab gui`` wires it, built from the installed modules and closed."""
    out = fresh.cwd / "window-out"
    out.mkdir()
    module_file = fresh.run_python(_WINDOW, out).strip().splitlines()[-1]
    assert _inside(module_file, fresh.site), f"the window came from {module_file}"
