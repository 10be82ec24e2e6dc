"""The former path of :mod:`nlos_lab.acquisition.protocols`, kept for scripts that import it; it only re-exports."""

from nlos_lab.acquisition.protocols import *  # noqa: F401,F403
