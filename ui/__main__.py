"""``python -m ui [--sim]``: the bench window without the nlos-lab command line."""

import argparse
import sys

from nlos_lab.ui.cli import add_arguments, run

parser = argparse.ArgumentParser(prog="python -m ui", description="nlos-lab bench window")
add_arguments(parser)
sys.exit(run(parser.parse_args()))
