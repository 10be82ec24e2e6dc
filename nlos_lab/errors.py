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


class NotHDF5Error(ScanFileError):
    """The file is not an HDF5 file at all."""


class FormatError(ScanFileError):
    """The file is HDF5 but not the expected format or version."""


class MissingItemError(ScanFileError):
    """A dataset, group or attribute required by the file contract is missing."""


class MalformedItemError(ScanFileError):
    """An item of the file has the wrong shape, dtype, units or non-finite values."""


class ReconstructionError(NlosLabError):
    """A reconstruction cannot be run with the given data or parameters."""


class MemoryBudgetError(ReconstructionError):
    """A reconstruction would need more memory than is available."""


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


class SequencerError(NlosLabError):
    """A scan could not be run or resumed."""
