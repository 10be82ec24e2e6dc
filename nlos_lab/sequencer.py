"""The former path of :mod:`nlos_lab.acquisition.sequencer`, kept for scripts that import it; it only re-exports."""

from nlos_lab.acquisition.sequencer import *  # noqa: F401,F403
