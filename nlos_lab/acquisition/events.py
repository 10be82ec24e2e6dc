"""What a scan runner tells its listeners: the kinds of event, the states of a run, and the event record.

Every value here is a :class:`enum.StrEnum` whose value is the text the scan file (``/calibration/events``,
field ``kind``) and the command line have always used, so ``ev.kind == "accepted"`` and a stored ``b"fault"``
keep meaning what they did. A listener decides from the fields (``kind``, ``device``, ``reason``, ``cause``),
never from ``message``: the message is the sentence shown to a person and recorded as the event's reason.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from nlos_lab.errors import InvalidParameterError


class EventKind(StrEnum):
    """What happened. Events with a position refer to that laser position; scan-wide ones carry -1."""

    STARTED = "started"                    # the run began (or resumed a partial file)
    REFERENCE = "reference"                # the calibration spot's reference was measured
    POSITION_STARTED = "position_started"  # the galvo is about to move to a position
    FRAME_ACQUIRED = "frame_acquired"      # a frame came off the camera (not yet checked)
    CALIBRATION = "calibration"            # the calibration spot of a frame was measured (jitter, power)
    ACCEPTED = "accepted"                  # the frame passed the checks and was written
    REJECTED = "rejected"                  # the frame (or a re-calibration) failed a check: ``reason`` says which
    RETAKE = "retake"                      # the frame is taken again: ``reason`` says why
    RECALIBRATE = "recalibrate"            # a re-calibration was asked for (a value of the file format)
    FAULT = "fault"                        # a device failed: ``device`` says which
    RECONNECTED = "reconnected"            # the device that failed is back: ``device`` says which
    PAUSED = "paused"                      # the run stopped between positions: ``cause`` says why
    RESUMED = "resumed"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"                      # the run ended on an error (``device`` set when a device gave up)


class ScanState(StrEnum):
    """The state of a scan runner; a finished run's outcome is one of DONE, PAUSED, ABORTED, FAILED."""

    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"


class DeviceRole(StrEnum):
    """Which device of the bench an event is about."""

    GALVO = "galvo"
    CAMERA = "camera"
    DETECTOR = "detector"                  # the time-resolved detector (TCSPC unit) of a confocal bench


class RejectReason(StrEnum):
    """Which check a frame or a re-calibration failed (the paper's Methods: spot, jitter, power)."""

    SPOT_NOT_FOUND = "spot_not_found"      # no calibration spot in the frame
    POINTING_SHIFT = "pointing_shift"      # the spot moved on the wall: the laser pointing changed
    JITTER = "jitter"                      # the spot's time offset is beyond the jitter tolerance
    POWER = "power"                        # the spot's intensity is beyond the power tolerance
    MISSED_TRIGGER = "missed_trigger"      # the camera missed a laser trigger during the exposure
    DIRECT_NOT_FOUND = "direct_not_found"  # a confocal histogram shows no direct reflection off the wall
    COUNT_RATE = "count_rate"              # the detector counted too fast (pile-up) or dropped photons


class PauseCause(StrEnum):
    """Why a run paused."""

    OPERATOR = "operator"                  # pause() was called (the operator, a script, a signal)
    CALIBRATION = "calibration"            # the checks kept failing (``reason``: the last failed check)
    DEVICE = "device"                      # a device kept failing after reconnects (``device``: which)


def now_iso() -> str:
    """The current UTC time as the event record stores it (ISO-8601, milliseconds)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _as_member(enum_type, value, what: str, *, optional: bool = True):
    if isinstance(value, enum_type) or (value is None and optional):
        return value
    try:
        return enum_type(value)
    except ValueError:
        allowed = ", ".join(m.value for m in enum_type)
        raise InvalidParameterError(f"unknown {what} {value!r} of a scan event (allowed: {allowed})") from None


@dataclass(frozen=True)
class ScanEvent:
    """One thing the runner did.

    kind: what happened (:class:`EventKind`; a string with one of its values is converted).
    position: the laser position, -1 for scan-wide events.
    message: the sentence for a person (the log, the scan file's ``reason`` field); nothing decides on it.
    jitter_s, power: the calibration spot's time offset and relative power where measured, else NaN.
    image: the frame, for ``frame_acquired`` and ``accepted``.
    device: the device a ``fault``, ``reconnected``, device-caused ``paused`` or ``failed`` is about.
    reason: the failed check of a ``rejected`` or ``retake``, and of a ``paused`` for calibration.
    cause: why a ``paused`` happened.
    """

    kind: EventKind
    position: int
    message: str
    time: str = field(default_factory=now_iso)
    jitter_s: float = math.nan
    power: float = math.nan
    image: np.ndarray | None = field(default=None, repr=False, compare=False)
    device: DeviceRole | None = None
    reason: RejectReason | None = None
    cause: PauseCause | None = None

    def __post_init__(self):
        object.__setattr__(self, "kind", _as_member(EventKind, self.kind, "kind", optional=False))
        object.__setattr__(self, "device", _as_member(DeviceRole, self.device, "device"))
        object.__setattr__(self, "reason", _as_member(RejectReason, self.reason, "reason"))
        object.__setattr__(self, "cause", _as_member(PauseCause, self.cause, "pause cause"))

    def line(self) -> str:
        """The event as a progress line for a person: ``[kind] position N: message``, or ``[kind] scan:
        message`` for a scan-wide event."""
        where = f"position {self.position}" if self.position >= 0 else "scan"
        return f"[{self.kind}] {where}: {self.message}"

    def __str__(self) -> str:
        """One log line, as ``on_event=print`` shows it: time, kind, position, message and the set fields."""
        where = f" position {self.position}" if self.position >= 0 else ""
        fields = [f"{name} {value}" for name, value in (("device", self.device), ("reason", self.reason),
                                                         ("cause", self.cause)) if value is not None]
        if not math.isnan(self.jitter_s):
            fields.append(f"jitter {self.jitter_s * 1e12:.2f} ps")
        if not math.isnan(self.power):
            fields.append(f"power {self.power:.3f}")
        extra = f" ({', '.join(fields)})" if fields else ""
        return f"{self.time} [{self.kind}]{where}: {self.message}{extra}"
