"""The time-resolved single-photon detector interface (a TCSPC unit and its detector):
``configure(**changes)``, ``arm()``, ``histogram(dwell_s) -> TcspcHistogram``, ``count_rates()``, ``status()``.

A histogram counts the photons of one channel by their time since the sync (the laser's reference pulse), in
bins of ``bin_width_s`` from the sync; bin ``k`` spans ``[k, k + 1) x bin_width_s``. Every setting is checked
against the unit model's limits (:mod:`nlos_lab.acquisition.limits`, e.g. ``MULTIHARP_150_LIMITS``), which the
driver hands to the interface and narrows to what the unit reports when it opens.

Warnings a histogram carries (:class:`TcspcWarning`) and what they raise:

- ``SYNC_LOST`` (no sync during the dwell) and ``SYNC_RATE_TOO_HIGH`` (the divided sync is faster than the
  unit's ``sync_rate_hz`` limit, so syncs are missed) raise :class:`~nlos_lab.errors.SyncLostError`: no
  photon's time since the sync is known;
- ``COUNT_RATE_TOO_HIGH`` (the unit's own warning, or a count rate above the table's ``count_rate_hz``)
  raises :class:`~nlos_lab.errors.CountRateTooHighError`, which a sequencer may retake on;
- ``FIFO_OVERRUN`` (events dropped by the unit) raises :class:`~nlos_lab.errors.FifoOverrunError` (a
  ``CountRateTooHighError``: retake);
- ``INPUT_RATE_ZERO`` (no photon on the channel) and ``TIME_SPAN_TOO_SMALL`` (the histogram's span is shorter
  than the sync period: late photons fall outside, counted in ``counts_outside``) are kept in ``warnings``
  only: the histogram is still true.

A recording replayed as a detector (a PTU file) cannot measure a point again: its histograms come in the
recorded order. Such a detector has ``can_seek`` True and :meth:`TimeResolvedDetector.seek` makes the next
histogram the recorded point ``point_index``, so a scan runner that retakes or resumes a point gets that
point's photons again; a live unit has ``can_seek`` False and measures whatever the optics point at.

The raised error carries the histogram (``err.histogram``). A hook that raises
:class:`~nlos_lab.errors.DeviceDisconnectedError` or :class:`~nlos_lab.errors.DeviceTimeoutError` (the unit, or
the vendor library driving it, stopped answering) puts the detector in the ``disconnected`` state: every
operation then raises :class:`DeviceDisconnectedError` until :meth:`TimeResolvedDetector.reconnect`.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, fields, replace
from enum import Enum

import numpy as np

from nlos_lab.acquisition.devices.base import Device, Identity, ModelLimits
from nlos_lab.acquisition.limits import MULTIHARP_150_LIMITS, DeviceLimits, check_float, check_integer
from nlos_lab.errors import (
    CountRateTooHighError,
    DeviceDisconnectedError,
    DeviceProtocolError,
    DeviceStateError,
    DeviceTimeoutError,
    FifoOverrunError,
    InvalidParameterError,
    SyncLostError,
)


class TcspcWarning(Enum):
    """What a TCSPC unit reports about one dwell (see the module's docstring for what each one raises)."""

    SYNC_LOST = "sync lost"
    SYNC_RATE_TOO_HIGH = "sync rate too high"
    COUNT_RATE_TOO_HIGH = "count rate too high"
    FIFO_OVERRUN = "FIFO overrun"
    INPUT_RATE_ZERO = "no counts on the channel"
    TIME_SPAN_TOO_SMALL = "histogram span shorter than the sync period"


_RAISES = (
    (TcspcWarning.SYNC_LOST, SyncLostError),
    (TcspcWarning.SYNC_RATE_TOO_HIGH, SyncLostError),
    (TcspcWarning.FIFO_OVERRUN, FifoOverrunError),
    (TcspcWarning.COUNT_RATE_TOO_HIGH, CountRateTooHighError),
)
"""Warnings that make a histogram untrustworthy, in the order they are reported (the first one found raises)."""

PER_CHANNEL = ("input_level_v", "input_offset_s")
"""Settings holding one value per input channel (a tuple; a single number sets every channel)."""


@dataclass(frozen=True)
class TcspcSettings:
    """What the unit is set to (SI units); the allowed values are the unit model's limits table.

    ``channel`` is the input (1-based, as the front panel numbers them) whose histogram is returned;
    ``discriminator`` is ``"edge"`` or ``"cfd"``, which sets the meaning of the levels (edge trigger level,
    or the constant-fraction discriminator's level). ``input_level_v`` / ``input_offset_s`` hold one value per
    input channel.
    """

    bin_width_s: float
    sync_divider: int = 1
    channel: int = 1
    discriminator: str = "edge"
    sync_level_v: float = -0.05
    sync_offset_s: float = 0.0
    input_level_v: tuple[float, ...] = ()
    input_offset_s: tuple[float, ...] = ()


TCSPC_SETTING_NAMES = tuple(f.name for f in fields(TcspcSettings))


@dataclass(frozen=True, eq=False)
class TcspcHistogram:
    """One dwell's histogram of one channel.

    ``counts`` (N,) int64: photons by time since the sync, bin ``k`` = ``[k, k + 1) x bin_width_s``, N bins
    covering one divided sync period (``counts_outside`` photons arrived later). ``dwell_s`` is the time
    the histogram integrates (as the unit, or the recording, timed it); ``sync_rate_hz`` the sync rate the
    unit saw (before the divider); ``count_rate_hz`` the channel's photons per second of the dwell.
    """

    counts: np.ndarray
    bin_width_s: float
    dwell_s: float
    sync_rate_hz: float
    count_rate_hz: float
    channel: int
    warnings: tuple[TcspcWarning, ...] = ()
    counts_outside: int = 0

    def time_axis_s(self) -> np.ndarray:
        """The centre of each bin, (N,) s since the sync."""
        return (np.arange(self.counts.size) + 0.5) * self.bin_width_s


@dataclass(frozen=True)
class TcspcRates:
    """The unit's rate meters: the sync (before the divider) and each input, counts per second."""

    sync_rate_hz: float
    channel_rates_hz: tuple[float, ...]


@dataclass(frozen=True)
class TcspcStatus:
    state: str                 # closed | idle | armed | measuring | disconnected
    model: str
    serial: str
    n_channels: int
    histograms_taken: int      # since open
    last_warnings: tuple[TcspcWarning, ...]


class TimeResolvedDetector(ModelLimits, Device):
    """A TCSPC unit: settings with units, ``arm()``, ``histogram(dwell_s)``, count rates, status.

    Public methods validate and keep state, then call the hooks; an invalid value raises
    :class:`InvalidParameterError` (what, which value, what is allowed) before any hook runs. ``configure``
    disarms: call :meth:`arm` again before the next histogram.
    """

    kind = "time-resolved detector"
    limits_owner = "detector"

    def __init__(self, limits: DeviceLimits = MULTIHARP_150_LIMITS) -> None:
        super().__init__()
        self._limits = limits
        self._settings: TcspcSettings | None = None
        self._n_channels = 0
        self._armed = False
        self._measuring = False
        self._disconnected: DeviceDisconnectedError | None = None
        self._taken = 0
        self._last_warnings: tuple[TcspcWarning, ...] = ()

    # life cycle ------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if not self._open:
                super().open()
                try:
                    self._n_channels = int(self._do_channel_count())
                    self._settings = self._do_read_settings()
                except BaseException:
                    self.close()
                    raise
                self._disconnected = None
                self._armed = False
        return self

    def close(self) -> None:
        with self._lock:
            self._armed = False
            super().close()

    @property
    def state(self) -> str:
        if not self._open:
            return "closed"
        if self._disconnected is not None:
            return "disconnected"
        if self._measuring:
            return "measuring"
        return "armed" if self._armed else "idle"

    @property
    def settings(self) -> TcspcSettings:
        self._require_open()
        assert self._settings is not None
        return self._settings

    @property
    def n_channels(self) -> int:
        self._require_open()
        return self._n_channels

    def _require_usable(self) -> None:
        self._require_open()
        if self._disconnected is not None:
            raise DeviceDisconnectedError(f"{self.kind} is disconnected ({self._disconnected}); call reconnect()")

    def _call(self, hook, *args):
        try:
            return hook(*args)
        except (DeviceDisconnectedError, DeviceTimeoutError) as err:
            self._disconnected = err if isinstance(err, DeviceDisconnectedError) else DeviceDisconnectedError(str(err))
            self._armed = False
            raise

    # validation ------------------------------------------------------------------------------------
    def validate_setting(self, name: str, value):
        """Check one setting against this unit's limits; return it in canonical form (the exact choice, an int,
        a tuple of one float per channel). Raises :class:`InvalidParameterError`."""
        if name not in TCSPC_SETTING_NAMES:
            raise InvalidParameterError(f"unknown {self.kind} setting {name!r}; allowed: "
                                        f"{', '.join(TCSPC_SETTING_NAMES)}")
        lim = self._limits[name]
        if name == "discriminator":
            if isinstance(value, str) and value.lower() in lim.choices:
                return value.lower()
            raise InvalidParameterError(f"discriminator must be one of {', '.join(lim.choices)} on the "
                                        f"{self._limits.model}, got {value!r}")
        if name == "channel":
            return check_integer("channel", value, 1, self._n_channels or int(lim.maximum), "(input, 1-based)")
        if name in PER_CHANNEL:
            return self._per_channel(name, value, lim)
        if lim.choices is not None:
            choice = lim.choice_for(value) if _is_number(value) else None
            if choice is None:
                unit = f" {lim.unit}" if lim.unit else ""
                raise InvalidParameterError(f"{name} must be one of {lim.choices_text()}{unit} on the "
                                            f"{self._limits.model}, got {value!r}")
            return choice
        return check_float(name, value, lim.minimum, lim.maximum, lim.unit)

    def _per_channel(self, name: str, value, lim) -> tuple[float, ...]:
        n = self._n_channels
        values = (value,) * n if _is_number(value) else value
        if not isinstance(values, tuple | list) or len(values) != n:
            raise InvalidParameterError(f"{name} must be one number or {n} (one per input channel) in "
                                        f"{lim.unit}, got {value!r}")
        return tuple(check_float(f"{name}[channel {i + 1}]", v, lim.minimum, lim.maximum, lim.unit)
                     for i, v in enumerate(values))

    # operations ------------------------------------------------------------------------------------
    def configure(self, **changes) -> TcspcSettings:
        """Change settings, e.g. ``configure(bin_width_s=64e-12, sync_divider=2, input_level_v=-0.1)``.

        Every value is checked first; nothing reaches the unit if one is invalid. Disarms. Returns the settings.
        """
        with self._lock:
            self._require_usable()
            clean = {name: self.validate_setting(name, value) for name, value in changes.items()}
            if self._measuring:
                raise DeviceStateError(f"cannot change {self.kind} settings during a histogram")
            changed = {k: v for k, v in clean.items() if getattr(self._settings, k) != v}
            if not changed:
                return self._settings
            self._armed = False
            try:
                self._call(self._do_configure, changed)
            except (DeviceDisconnectedError, DeviceTimeoutError):
                raise
            except BaseException:
                try:  # keep our state true to the unit after a partial change
                    self._settings = self._call(self._do_read_settings)
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    pass
                raise
            self._settings = replace(self._settings, **changed)
            return self._settings

    def arm(self):
        """Get ready to measure with the current settings (the unit: settings applied, sync checked)."""
        with self._lock:
            self._require_usable()
            self._call(self._do_arm, self._settings)
            self._armed = True
        return self

    def histogram(self, dwell_s: float) -> TcspcHistogram:
        """Integrate the configured channel for ``dwell_s`` and return its histogram.

        Raises :class:`SyncLostError`, :class:`CountRateTooHighError` / :class:`FifoOverrunError` when the dwell
        cannot be trusted (see the module's docstring); the error carries the histogram.
        """
        lim = self._limits["dwell_s"]
        dwell = check_float("dwell_s", dwell_s, lim.minimum, lim.maximum, lim.unit)
        with self._lock:
            self._require_usable()
            if not self._armed:
                raise DeviceStateError(f"{self.kind} is not armed: call arm() after configure() and before "
                                       "histogram()")
            settings = self._settings
            self._measuring = True
            try:
                hist = self._call(self._do_histogram, dwell, settings)
            finally:
                self._measuring = False
            hist = self._checked(hist, settings)
            self._taken += 1
            self._last_warnings = hist.warnings
        for warning, error in _RAISES:
            if warning in hist.warnings:
                raise error(f"{self.kind} histogram of channel {hist.channel} over {hist.dwell_s:g} s cannot be "
                            f"trusted: {warning.value} (sync {hist.sync_rate_hz:.4g} Hz, channel "
                            f"{hist.count_rate_hz:.4g} counts/s)", histogram=hist)
        return hist

    def _checked(self, hist: TcspcHistogram, settings: TcspcSettings) -> TcspcHistogram:
        """The hook's histogram with its shape checked and the table's rate limits applied as warnings."""
        counts = np.asarray(hist.counts)
        if counts.ndim != 1 or counts.size == 0 or not np.issubdtype(counts.dtype, np.integer) or (counts < 0).any():
            raise DeviceProtocolError(f"{self.kind} returned counts of shape {counts.shape} {counts.dtype}; "
                                      "expected a 1-D array of non-negative integers")
        if not math.isclose(hist.bin_width_s, settings.bin_width_s, rel_tol=1e-9):
            raise DeviceProtocolError(f"{self.kind} returned bins of {hist.bin_width_s:g} s, "
                                      f"{settings.bin_width_s:g} s were set")
        counts = counts.astype(np.int64)
        counts.setflags(write=False)
        warnings = list(hist.warnings)
        sync_max = self._limits["sync_rate_hz"].maximum
        if hist.sync_rate_hz / settings.sync_divider > sync_max and TcspcWarning.SYNC_RATE_TOO_HIGH not in warnings:
            warnings.append(TcspcWarning.SYNC_RATE_TOO_HIGH)
        if (hist.count_rate_hz > self._limits["count_rate_hz"].maximum
                and TcspcWarning.COUNT_RATE_TOO_HIGH not in warnings):
            warnings.append(TcspcWarning.COUNT_RATE_TOO_HIGH)
        if counts.sum() == 0 and TcspcWarning.INPUT_RATE_ZERO not in warnings:
            warnings.append(TcspcWarning.INPUT_RATE_ZERO)
        return replace(hist, counts=counts, warnings=tuple(warnings))

    @property
    def can_seek(self) -> bool:
        """Whether :meth:`seek` works: a recording replayed point by point (False for a live unit)."""
        return False

    def seek(self, point_index: int) -> None:
        """A recording only: make the next histogram the recorded point ``point_index`` (0-based, in recorded
        order). Raises :class:`DeviceStateError` on a live unit, :class:`InvalidParameterError` for a point
        the recording does not hold."""
        index = check_integer("point_index", point_index, 0, 2**40, "(recorded point)")
        with self._lock:
            self._require_usable()
            if not self.can_seek:
                raise DeviceStateError(f"{self.kind} measures live: seek() goes to a recorded point of a replay")
            self._call(self._do_seek, index)

    def count_rates(self) -> TcspcRates:
        """The unit's rate meters now (sync before the divider, each input)."""
        with self._lock:
            self._require_usable()
            return self._call(self._do_count_rates)

    def status(self) -> TcspcStatus:
        ident = self._identity
        return TcspcStatus(self.state, ident.model if ident else "", ident.serial if ident else "",
                           self._n_channels, self._taken, self._last_warnings)

    def reconnect(self, timeout_s: float = 30.0):
        """Reach the unit again after it (or the library driving it) went away, re-apply the settings kept
        here, and arm again if it was armed."""
        check_float("timeout_s", timeout_s, 0.0, 3600.0, "s")
        with self._lock:
            self._require_open()
            was_armed = self._armed or self._disconnected is not None
            self._armed = False
            self._identity = self._do_reconnect(timeout_s)
            self._n_channels = int(self._do_channel_count())
            self._disconnected = None
            wanted = {f.name: getattr(self._settings, f.name) for f in fields(TcspcSettings)}
            self._call(self._do_configure, wanted)
            if was_armed:
                self._call(self._do_arm, self._settings)
                self._armed = True
        return self

    # hooks -----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _do_channel_count(self) -> int:
        """How many input channels the unit has."""

    @abc.abstractmethod
    def _do_read_settings(self) -> TcspcSettings:
        """Every setting as the unit has it now."""

    @abc.abstractmethod
    def _do_configure(self, changes: dict) -> None:
        """Send the changed settings (already validated)."""

    @abc.abstractmethod
    def _do_arm(self, settings: TcspcSettings) -> None:
        """Get ready to measure with ``settings``."""

    @abc.abstractmethod
    def _do_histogram(self, dwell_s: float, settings: TcspcSettings) -> TcspcHistogram:
        """Measure one dwell and return its histogram, with the unit's own warnings."""

    @abc.abstractmethod
    def _do_count_rates(self) -> TcspcRates:
        """Read the rate meters."""

    @abc.abstractmethod
    def _do_reconnect(self, timeout_s: float) -> Identity:
        """Reach the unit again within ``timeout_s``; return its identity."""

    def _do_seek(self, point_index: int) -> None:
        """A replay's: make the next histogram the recorded point ``point_index`` (only called if can_seek)."""
        raise DeviceStateError(f"{self.kind} cannot seek")


def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)
