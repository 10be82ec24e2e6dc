"""The command-line options shared by several ``nlos-lab`` commands and the checks of their values, made
before anything is created.

Each option that more than one command takes is declared once here (``add_*_argument``), with its unit, its
range check and the rig's default from :mod:`nlos_lab.geometry`; the simulators' own command uses them too,
which is why they live in the core rather than in the composition root. Each check is an ``argparse``
``type=`` (the parser then exits with status 2 and one line naming the option) or a function raising
:class:`~nlos_lab.errors.InvalidParameterError` with what was wrong and what is allowed.
"""

from __future__ import annotations

import argparse
import numbers

from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED, MAX_SEED

SEED_RANGE = f"an integer from 0 to {MAX_SEED} (2**63 - 1, recorded in the scan file)"


def seed_arg(text: str) -> int:
    """``--seed``: an integer from 0 to 2**63 - 1."""
    try:
        value = int(str(text).strip(), 10)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be {SEED_RANGE}, got {text!r}")
    return value


def check_seed(seed, what: str = "seed") -> int:
    """A seed given in code (a script, the window): an integer (not a bool) from 0 to 2**63 - 1."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed <= MAX_SEED:
        raise InvalidParameterError(f"{what} must be {SEED_RANGE}, got {seed!r}")
    return int(seed)


# --- options shared by several commands: each declared once, here (the simulators' own command included) ---

SEED_HELP = "seed of the simulated noise, jitter and power drift, an integer 0 ... 2**63-1"


def add_seed_argument(parser: argparse.ArgumentParser, *, default: int | None = DEFAULT_SEED,
                      default_help: str | None = None) -> None:
    """``--seed S`` with its range check (:func:`seed_arg`); ``default_help`` words a default that is not a
    number (a command that takes the seed from elsewhere when none is given)."""
    said = default_help if default_help is not None else f"default {default}"
    parser.add_argument("--seed", type=seed_arg, default=default, metavar="S", help=f"{SEED_HELP} ({said})")


def add_scene_argument(parser: argparse.ArgumentParser, *, default: str | None = DEFAULT_SCENE,
                       default_help: str | None = None) -> None:
    """``--scene NAME``: a scene name or a mesh file; by default the rig's (:data:`DEFAULT_SCENE`).
    ``default_help`` words a default that is not a scene name (another source, or none)."""
    from nlos_lab.scenes import SCENES

    said = default_help if default_help is not None else f"default {default}"
    parser.add_argument("--scene", default=default, metavar="NAME",
                        help=f"hidden scene of the simulated rig: {', '.join(SCENES)} (nlos-lab simulate --list "
                             "says what each is), or the path of an .obj/.ply mesh in metres, world frame (wall "
                             f"z = 0, hidden side z > 0) ({said})")


def add_realistic_timing_argument(parser: argparse.ArgumentParser) -> None:
    """``--realistic-timing``: the simulated devices take their real time instead of answering at once."""
    parser.add_argument("--realistic-timing", action="store_true",
                        help="simulated devices take their real time (galvo settling, exposure x frames summed, "
                             "~40 ms readout per frame) instead of answering at once")
