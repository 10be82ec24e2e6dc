"""The exception tree of nlos-lab.

Every error the package raises derives from :class:`NlosLabError`, so a script or the GUI can catch
one type. Subclasses say what kind of thing went wrong; the message says which value, what was wrong
and what is allowed. Transport errors (pyserial, pyusb, h5py, OS) are translated at the boundary and
chained with ``raise ... from err``.
"""


class NlosLabError(Exception):
    """Root of every error raised by nlos-lab."""


class InvalidParameterError(NlosLabError, ValueError):
    """A parameter is out of range, of the wrong type or inconsistent with another one."""


class GeometryError(InvalidParameterError):
    """The bench geometry is not usable (non-finite values, wrong shapes, points on the wrong side)."""


class SceneError(InvalidParameterError):
    """A hidden scene cannot be built or loaded (unknown name, unreadable mesh, empty scene)."""


class ScanFileError(NlosLabError):
    """A scan or reconstruction file cannot be read or written."""


class FileBusyError(ScanFileError):
    """Another process is writing the scan file (it holds the file's writer lock): nothing may write it now,
    and it is that process's to finish."""


class NotHDF5Error(ScanFileError):
    """The file is not an HDF5 file at all."""


class FormatError(ScanFileError):
    """The file is HDF5 but not the expected format or version."""


class MissingItemError(ScanFileError):
    """A dataset, group or attribute required by the file contract is missing."""


class YtalFormatError(FormatError):
    """A y-tal capture that cannot be imported (unknown H_format, inconsistent axes, missing geometry)."""


class ImgFileError(ScanFileError):
    """An ITEX .img file (or a set manifest) is damaged, truncated or not what the import needs."""


class MalformedItemError(ScanFileError):
    """An item of the file has the wrong shape, dtype, units or non-finite values."""


class ReconstructionError(NlosLabError):
    """A reconstruction cannot be run with the given data or parameters."""


class NonFiniteDataError(ReconstructionError, ValueError):
    """An image or calibration value holds NaN or Inf."""


class MemoryBudgetError(ReconstructionError):
    """A reconstruction would need more memory than is available."""


class ReconstructionCancelled(ReconstructionError):
    """A reconstruction job was asked to stop before it finished; it wrote nothing."""


class ProtocolFileError(InvalidParameterError):
    """A scan protocol file is invalid (unknown key, wrong type, out-of-range value)."""


class DeviceError(NlosLabError):
    """A device (real or simulated) failed or refused an operation."""


class DeviceNotFoundError(DeviceError):
    """No device matching the given port, address or identity could be found."""


class DeviceDisconnectedError(DeviceError):
    """The device went away (unplugged, port closed, bus reset)."""


class DeviceTimeoutError(DeviceError):
    """The device did not answer in time, after the allowed retries."""


class DeviceProtocolError(DeviceError):
    """The device answered something the wire protocol does not allow (bad checksum, bad frame)."""


class DeviceStateError(DeviceError):
    """The operation is not allowed in the device's current state (not open, not armed, busy)."""


class DeviceRefusedError(DeviceError):
    """The device refused a command and said why (an ``ERR`` reply, a STALL with a status code)."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.code = code


class LimitError(DeviceRefusedError, InvalidParameterError):
    """A requested position or setting is outside the device's limits."""


class InterlockError(DeviceRefusedError):
    """The laser safety interlock is open."""


class ServoFaultError(DeviceRefusedError):
    """A galvo servo did not settle or reports a fault."""


# Kinds of device failure. Each driver maps its vendor's codes (a GD-2 ``ERR n``, an SC-1 "last error",
# a RemoteEx EC) onto these; the ``code`` attribute of a refusal carries the vendor's own number.

class NotArmedError(DeviceRefusedError, DeviceStateError):
    """A move was asked of a galvo whose outputs are not armed."""


class GalvoBusyError(DeviceRefusedError, DeviceStateError):
    """The galvo controller was still busy with a previous command (the command was not executed)."""


class GalvoCommandError(DeviceRefusedError, DeviceProtocolError):
    """The galvo controller rejected a command as malformed (bad checksum, unknown command, bad argument)."""


class GalvoResetError(DeviceStateError):
    """The galvo controller reset itself unasked: it is disarmed with full-range limits."""


class CameraValueRefusedError(LimitError):
    """The camera refused a setting's value as out of its range."""


class CameraBusyError(DeviceRefusedError, DeviceStateError):
    """The camera is acquiring and cannot change a parameter or start again."""


class NoTriggerError(DeviceRefusedError):
    """External trigger mode and no trigger (laser sync) arrived."""


class TubeProtectionError(DeviceRefusedError):
    """Overexposure: the camera protected its tube (shutter closed, MCP gain set to 0)."""


class UnknownRequestError(DeviceRefusedError, DeviceProtocolError):
    """The camera does not know a request or parameter it was sent, or could not parse it."""


class CameraDisconnectedError(DeviceDisconnectedError):
    """The camera went away during an acquisition; ``frames`` holds the good frames before it."""

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class FrameTransferError(DeviceProtocolError):
    """Frames kept arriving damaged (or cut short) after the allowed re-acquisitions.

    ``frames`` holds the good frames received; no frame with bad data is ever returned.
    """

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class AcquisitionAbortedError(DeviceStateError):
    """``abort()`` stopped an acquisition; ``frames`` holds the good frames received before it."""

    def __init__(self, message: str, frames=()):
        super().__init__(message)
        self.frames = list(frames)


class TcspcDataError(DeviceError):
    """A time-resolved detector measured a histogram that cannot be trusted; ``histogram`` holds it, with its
    ``warnings``, for a log or a figure (never for a scan file)."""

    def __init__(self, message: str, histogram=None):
        super().__init__(message)
        self.histogram = histogram


class CountRateTooHighError(TcspcDataError):
    """The detector channel counted faster than the unit can time (pile-up, dead time): the histogram is
    distorted; the position can be retaken, e.g. at lower laser power."""


class FifoOverrunError(CountRateTooHighError):
    """The TCSPC unit's event buffer overflowed during the dwell: photons were dropped; retake."""


class SyncLostError(TcspcDataError):
    """The sync (the laser's reference pulse) stopped or ran faster than the unit takes during the dwell: the
    photons' times since the sync are unknown."""


class SequencerError(NlosLabError):
    """A scan could not be run or resumed."""
