"""The former path of :mod:`nlos_lab.acquisition.devices`, kept for scripts that import it; it only re-exports."""

from nlos_lab.acquisition.devices import *  # noqa: F401,F403
