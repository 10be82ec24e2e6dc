"""``python -m nlos_lab``: the ``nlos-lab`` command line."""

import sys

from nlos_lab.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
