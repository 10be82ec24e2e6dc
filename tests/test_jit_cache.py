"""The numba cache directory keyed by the package's sources (nlos_lab/jit_cache.py)."""

import os
import subprocess
import sys
import time

import pytest

from nlos_lab import jit_cache


def test_the_key_follows_every_source_file(tmp_path):
    """Editing any .py file (not only the one a kernel is defined in) gives another cache directory."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("PAD = 1\n")
    (tmp_path / "pkg" / "b.py").write_text("from pkg.a import PAD\n")
    key = jit_cache.sources_key(tmp_path / "pkg")
    assert jit_cache.sources_key(tmp_path / "pkg") == key
    (tmp_path / "pkg" / "a.py").write_text("PAD = 2\n")
    assert jit_cache.sources_key(tmp_path / "pkg") != key


def _env_without_cache_dir(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    return env


@pytest.mark.slow
def test_a_kernel_module_compiles_into_the_keyed_directory(tmp_path):
    """Importing a module that defines cached kernels (it imports numba first) points numba's configuration,
    and the environment its child processes inherit, at this source version's directory."""
    code = ("import os, numba.core.config as c, nlos_lab.forward as f, nlos_lab.jit_cache as j; "
            "print(os.environ['NUMBA_CACHE_DIR'], '|', c.CACHE_DIR, '|', j.configure())")
    out = subprocess.run([sys.executable, "-c", code], env=_env_without_cache_dir(tmp_path), capture_output=True,
                         text=True, check=True)
    env_dir, config_dir, again = (p.strip() for p in out.stdout.split("|"))
    assert env_dir == config_dir == again          # a second call answers the same directory
    assert config_dir.startswith(str(tmp_path / "nlos-lab" / "numba")) and os.path.isdir(config_dir)


@pytest.mark.slow
def test_the_sources_are_hashed_once_per_process(tmp_path):
    """Every kernel module calls configure() at its top; only the first call hashes the sources."""
    code = ("import nlos_lab.jit_cache as j\n"
            "calls = []\n"
            "key = j.sources_key\n"
            "j.sources_key = lambda root: calls.append(root) or key(root)\n"
            "import nlos_lab.forward, nlos_lab.reconstruct.kernels.gather, nlos_lab.reconstruct.kernels.window\n"
            "import nlos_lab.reconstruct.fk\n"
            "print(len(calls), j.configure() == j.configure())\n")
    out = subprocess.run([sys.executable, "-c", code], env=_env_without_cache_dir(tmp_path), capture_output=True,
                         text=True, check=True)
    assert out.stdout.split() == ["1", "True"]


@pytest.mark.slow
def test_importing_the_package_and_a_file_reader_has_no_side_effects(tmp_path):
    """``import nlos_lab`` and reading scan files neither hash the sources nor touch any cache: no
    NUMBA_CACHE_DIR is set, no cache directory is created, numba is not even imported."""
    code = ("import os, sys, nlos_lab, nlos_lab.io.scanfile; "
            "print(os.environ.get('NUMBA_CACHE_DIR'), 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], env=_env_without_cache_dir(tmp_path), capture_output=True,
                         text=True, check=True)
    assert out.stdout.split() == ["None", "False"]
    assert not (tmp_path / "nlos-lab").exists() and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_user_cache_directory_is_left_alone(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "mine"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    code = "import nlos_lab.forward, numba.core.config as c; print(c.CACHE_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "mine") and not (tmp_path / "xdg").exists()


def test_old_source_versions_are_pruned(tmp_path):
    for n in range(jit_cache.KEEP + 2):
        d = tmp_path / f"v{n}"
        d.mkdir()
        os.utime(d, (time.time() - 100 + n, time.time() - 100 + n))
    jit_cache._prune(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"v{n}" for n in range(2, jit_cache.KEEP + 2)]
