"""Where numba keeps the compiled kernels: a cache directory keyed by the package's own sources.

numba's on-disk cache (``cache=True``) notices an edit of a function's own file, not of the modules that
function takes constants or inlined helpers from: a kernel compiled against ``kernel.PAD_FRONT`` or the
intrinsics of ``reconstruct/kernels/simd.py`` would keep running the old value after an upgrade that changed only
those modules, and compute wrong heatmaps without any error. So, unless the user has chosen a cache
directory (``NUMBA_CACHE_DIR``, whose invalidation is then theirs), the package points numba at
``$XDG_CACHE_HOME/nlos-lab/numba/<hash of every .py file of nlos_lab>`` (``~/.cache`` without XDG): any change
of the sources starts a fresh cache (one recompilation, tens of seconds), and an unchanged install reuses
its compiled kernels across runs. Caches of older source versions are removed, keeping the
:data:`KEEP` most recently used. The directory is set in numba's configuration when numba is already
imported, and passed as ``NUMBA_CACHE_DIR`` (so child processes use it too).

Nothing happens on ``import nlos_lab``: each module that defines ``cache=True`` kernels calls
:func:`configure` at its top, before defining them. The first call in a process does the work (hashing
the sources, pruning); later calls return the same answer at once.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

KEEP = 4


def sources_key(root: Path) -> str:
    """A hash of the relative path and contents of every .py file under ``root``."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_base() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "nlos-lab" / "numba"


_UNSET = object()
_configured: object = _UNSET


def configure() -> Path | None:
    """Point numba's cache at this source version's directory; None if the user set NUMBA_CACHE_DIR or the
    directory cannot be made (numba then uses its default places). Computed once per process."""
    global _configured
    if _configured is _UNSET:
        _configured = _configure()
    return _configured


def _configure() -> Path | None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    path = cache_base() / sources_key(Path(__file__).resolve().parent)
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.utime(path)                       # marks it most recently used
    except OSError:
        return None
    os.environ["NUMBA_CACHE_DIR"] = str(path)    # child processes, and numba if it is imported later
    if "numba" in sys.modules:               # numba read its configuration already
        from numba.core import config

        config.CACHE_DIR = str(path)
    _prune(path.parent)
    return path


def _prune(base: Path) -> None:
    try:
        dirs = sorted((d for d in base.iterdir() if d.is_dir()), key=lambda d: d.stat().st_mtime, reverse=True)
    except OSError:
        return
    for old in dirs[KEEP:]:
        shutil.rmtree(old, ignore_errors=True)
