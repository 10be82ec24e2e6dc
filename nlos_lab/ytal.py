"""The former path of :mod:`nlos_lab.io.ytal`, kept for scripts that import it; it only re-exports."""

from nlos_lab.io.ytal import *  # noqa: F401,F403
