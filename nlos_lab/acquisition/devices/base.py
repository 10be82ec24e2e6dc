"""What every device interface shares: identity, the open/close life cycle, one lock, refusals.

Public methods validate their arguments and keep state, then call the implementation's hooks (abstract
methods whose names start with ``_do_``). Real drivers (``drivers/``) and simulated devices (``sim_devices/``)
implement the hooks only, so both raise the same errors for the same mistakes.
"""

from __future__ import annotations

import abc
import threading
from dataclasses import dataclass

from nlos_lab.acquisition.limits import DeviceLimits
from nlos_lab.errors import DeviceRefusedError, DeviceStateError, InvalidParameterError


@dataclass(frozen=True)
class Identity:
    """What a device says it is."""

    model: str
    serial: str
    firmware: str


class Device(abc.ABC):
    """Common life cycle: open/close (idempotent), context manager, identity, one lock per device.

    ``refusal_codes`` maps a kind of refusal (an error class) to the number the implementation's own device
    gives it; a refusal the interface raises before anything reaches the wire carries that number as its
    ``code``, so it reads the same as the device's own refusal would. The interface itself knows no vendor's
    numbers: a driver fills the mapping in.
    """

    kind = "device"
    refusal_codes: dict[type[DeviceRefusedError], int] = {}

    def __init__(self) -> None:
        self._open = False
        self._identity: Identity | None = None
        self._lock = threading.RLock()

    # life cycle ----------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if not self._open:
                self._identity = self._do_open()
                self._open = True
        return self

    def close(self) -> None:
        """Close the device; safe to call more than once and on a device that never opened."""
        with self._lock:
            if self._open:
                try:
                    self._do_close()
                finally:
                    self._open = False

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def identity(self) -> Identity:
        self._require_open()
        assert self._identity is not None
        return self._identity

    def _require_open(self) -> None:
        if not self._open:
            raise DeviceStateError(f"{self.kind} is not open: call open() (or use it as a context manager) first")

    def _refused(self, kind: type[DeviceRefusedError], message: str) -> DeviceRefusedError:
        """A refusal of ``kind`` raised by the interface, with the device's own number for it if it has one."""
        return kind(message, code=self.refusal_codes.get(kind))

    # hooks ---------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _do_open(self) -> Identity:
        """Connect and return what the device says it is."""

    @abc.abstractmethod
    def _do_close(self) -> None:
        """Disconnect (called once per successful open)."""


class ModelLimits:
    """For a device whose settings are checked against its model's table (:mod:`nlos_lab.acquisition.limits`),
    kept as ``self._limits``: the table, and the drivers' way to replace it once the unit says what it has."""

    limits_owner = "device"
    """How a refused table names the device (``"camera limits must be ..."``)."""

    @property
    def limits(self) -> DeviceLimits:
        """The limits every setting is checked against: this model's table."""
        return self._limits

    def _set_limits(self, limits: DeviceLimits) -> None:
        """For drivers: check settings against ``limits`` from now on (e.g. narrowed to what the unit reports)."""
        if not isinstance(limits, DeviceLimits):
            raise InvalidParameterError(f"{self.limits_owner} limits must be a DeviceLimits, got "
                                        f"{type(limits).__name__}")
        self._limits = limits
