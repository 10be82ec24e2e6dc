"""Checks of command-line values shared by several ``nlos-lab`` commands, made before anything is created.

Each is an ``argparse`` ``type=`` (the parser then exits with status 2 and one line naming the option) or a
function raising :class:`~nlos_lab.errors.InvalidParameterError` with what was wrong and what is allowed.
"""

from __future__ import annotations

import argparse

MAX_SEED = 2**63 - 1
"""Seeds are recorded in scan files as 64-bit integers; numpy's generators take any non-negative integer."""


def seed_arg(text: str) -> int:
    """``--seed``: an integer from 0 to 2**63 - 1."""
    try:
        value = int(str(text).strip(), 10)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(
            f"must be an integer from 0 to {MAX_SEED} (2**63 - 1, recorded in the scan file), got {text!r}")
    return value
