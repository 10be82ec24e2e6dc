"""The former path of :mod:`nlos_lab.reconstruct.live`, kept for scripts that import it; it only re-exports."""

from nlos_lab.reconstruct.live import *  # noqa: F401,F403
