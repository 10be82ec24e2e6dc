"""nlos-lab: bench software for non-line-of-sight imaging (Velten et al. streak-camera backprojection)."""

from nlos_lab.errors import NlosLabError

__version__ = "0.1.0"
__all__ = ["NlosLabError", "__version__"]
