"""One place that turns a time-resolved detector's address into its driver: ``picoquant:SERIAL`` /
``picoquant:`` (a PicoQuant TCSPC unit through snAPI) or ``ptu:PATH`` (a PTU recording replayed through
snAPI's file device)."""

from __future__ import annotations

from nlos_lab.drivers.picoquant import ADDRESS_FORMS, PicoQuantTCSPC, parse_address

from nlos_lab.acquisition.devices import TimeResolvedDetector
from nlos_lab.acquisition.limits import MULTIHARP_150_LIMITS, PTU_REPLAY_LIMITS, DeviceLimits

__all__ = ["ADDRESS_FORMS", "tcspc_from_address", "tcspc_limits_for_address"]


def tcspc_from_address(address: str, **kwargs) -> TimeResolvedDetector:
    """The driver for ``address`` (not yet opened); keyword arguments go to the driver's constructor."""
    return PicoQuantTCSPC.from_address(address, **kwargs)


def tcspc_limits_for_address(address: str) -> DeviceLimits:
    """The limits table known before the unit opens: a recording's, or the MultiHarp's (the unit narrows it to
    its own model and what it reports when it opens)."""
    kind, _ = parse_address(address)
    return PTU_REPLAY_LIMITS if kind == "file" else MULTIHARP_150_LIMITS
