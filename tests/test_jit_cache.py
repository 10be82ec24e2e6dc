"""The numba cache directory keyed by the package's sources (nlos_lab/jit_cache.py)."""

import os
import subprocess
import sys
import time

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


def test_a_fresh_process_compiles_into_the_keyed_directory(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    code = "import nlos_lab, os, numba.core.config as c; print(os.environ['NUMBA_CACHE_DIR'], '|', c.CACHE_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    env_dir, config_dir = (p.strip() for p in out.stdout.split("|"))
    assert env_dir == config_dir
    assert config_dir.startswith(str(tmp_path / "nlos-lab" / "numba")) and os.path.isdir(config_dir)


def test_a_user_cache_directory_is_left_alone(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "mine"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    code = "import nlos_lab, numba.core.config as c; print(c.CACHE_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "mine") and not (tmp_path / "xdg").exists()


def test_old_source_versions_are_pruned(tmp_path):
    for n in range(jit_cache.KEEP + 2):
        d = tmp_path / f"v{n}"
        d.mkdir()
        os.utime(d, (time.time() - 100 + n, time.time() - 100 + n))
    jit_cache._prune(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"v{n}" for n in range(2, jit_cache.KEEP + 2)]
