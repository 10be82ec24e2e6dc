"""``python -m nlos_lab.app.gui_screenshots [--out DIR] [--sizes WxH,...]``: the bench window's screenshots
(:mod:`nlos_lab.ui.screenshots`), rendered from a window wired as ``nlos-lab gui`` wires it."""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    from nlos_lab.app.cli_gui import make_window
    from nlos_lab.ui.screenshots import main as write_screenshots

    return write_screenshots(make_window, argv)


if __name__ == "__main__":
    sys.exit(main())
