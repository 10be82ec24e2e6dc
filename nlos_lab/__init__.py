"""nlos-lab: bench software for non-line-of-sight imaging (Velten et al. streak-camera backprojection).

Importing the package does nothing beyond defining these names: the numba kernel cache is configured by
the kernel modules themselves when they are first imported (see :mod:`nlos_lab.jit_cache`).
"""

from nlos_lab.errors import NlosLabError

__version__ = "0.1.0"
__all__ = ["NlosLabError", "__version__"]
