"""The former path of :mod:`nlos_lab.io.hpdta_img`, kept for scripts that import it; it only re-exports."""

from nlos_lab.io.hpdta_img import *  # noqa: F401,F403
