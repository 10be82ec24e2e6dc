"""Turn an exception into what the operator reads: a one-line summary and what to do about it.

The window never shows a traceback. Errors of nlos-lab (:class:`~nlos_lab.errors.NlosLabError`) carry a
clear message already; this module adds the remedy for the kind of error. Anything else (a bug) is
shown by type and message and logged with its traceback through :mod:`logging` for the developers.
"""

from __future__ import annotations

import errno
import logging
from dataclasses import dataclass

from nlos_lab import errors as e

log = logging.getLogger("nlos_lab.ui")


@dataclass(frozen=True)
class ErrorReport:
    title: str       # what failed, e.g. "Connect failed"
    message: str     # the error's own message, one paragraph
    remedy: str      # what the operator can do

    def text(self) -> str:
        return f"{self.title}: {self.message}\n{self.remedy}"


_REMEDIES: list[tuple[type, str]] = [
    (e.InterlockError, "Close the laser safety interlock, then try again."),
    (e.ServoFaultError, "Check the galvo servos (a mirror may be blocked); clear the fault, then resume or reconnect."),
    (e.LimitError, "Pick positions or settings inside the device's limits (see the protocol's dry run)."),
    (e.DeviceNotFoundError, "Check that the device is powered and plugged in, and that the galvo port and the "
                            "camera VID:PID are right; then press Connect again."),
    (e.DeviceDisconnectedError, "Check the cable and power of the device, then reconnect (or resume the scan)."),
    (e.DeviceTimeoutError, "The device stopped answering: check its cable and power, then reconnect."),
    (e.DeviceError, "Check the device and its connection, then reconnect."),
    (e.ProtocolFileError, "Fix the protocol file as the message says (docs/protocols.md lists every key), "
                          "then load it again."),
    (e.NotHDF5Error, "Pick an nlos-lab scan (.h5) or reconstruction file."),
    (e.ScanFileError, "Pick another file, or check that this one is an nlos-lab file that was written completely."),
    (e.SequencerError, "Check the protocol and the devices, then start again."),
    (e.ReconstructionError, "Check the scan (it needs accepted positions) and the reconstruction settings."),
    (e.InvalidParameterError, "Correct the value named in the message and try again."),
]


def _disk_full(err: BaseException) -> bool:
    while err is not None:
        if isinstance(err, OSError) and err.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def describe_error(err: BaseException, title: str, *, data_note: str = "") -> ErrorReport:
    """The report shown for ``err`` (``title`` says what was being done, ``data_note`` where data is safe)."""
    message = str(err) or type(err).__name__
    if _disk_full(err):
        remedy = "The disk is full: free some space (or pick an output folder on another disk), then resume."
    elif isinstance(err, e.NlosLabError):
        remedy = next((r for cls, r in _REMEDIES if isinstance(err, cls)), "See the event log for details.")
    elif isinstance(err, OSError):
        remedy = "Check the path and its permissions, then try again."
    else:
        log.error("unexpected error during %s", title, exc_info=(type(err), err, err.__traceback__))
        message = f"{type(err).__name__}: {message}"
        remedy = "This is a bug in nlos-lab; the details went to the log. Recorded data is safe."
    if data_note:
        remedy = f"{remedy} {data_note}"
    return ErrorReport(title, message, remedy)
