"""nlos-lab: bench software for non-line-of-sight imaging (Velten et al. streak-camera backprojection)."""

from nlos_lab import jit_cache
from nlos_lab.errors import NlosLabError

# before any module defines a cached numba function (see jit_cache: a cache keyed by the package's sources)
jit_cache.configure()

__version__ = "0.1.0"
__all__ = ["NlosLabError", "__version__"]
