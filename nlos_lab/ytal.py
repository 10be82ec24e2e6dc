"""The former path of :mod:`nlos_lab.io.ytal` (and of ``load_capture``, now :mod:`nlos_lab.io.capture`), kept
for scripts that import it; it only re-exports."""

from nlos_lab.io.capture import load_capture  # noqa: F401
from nlos_lab.io.ytal import *  # noqa: F401,F403
