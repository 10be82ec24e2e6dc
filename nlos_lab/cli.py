"""``python -m nlos_lab.cli``: the ``nlos-lab`` command line, which lives in :mod:`nlos_lab.app.cli`.

This path is kept because scripts and tests run the commands as ``python -m nlos_lab.cli``; it only
re-exports (the layering check allows it nothing else).
"""

import sys

from nlos_lab.app.cli import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
