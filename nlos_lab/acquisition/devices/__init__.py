"""Device interfaces that the sequencer drives: one base class per device kind.

- :mod:`~nlos_lab.acquisition.devices.base`: :class:`Identity`, :class:`Device` (life cycle, lock, refusals);
- :mod:`~nlos_lab.acquisition.devices.galvo`: :class:`GalvoScanner` and what it reports;
- :mod:`~nlos_lab.acquisition.devices.camera`: :class:`StreakCamera`, :class:`CameraSettings`, :class:`Frame`;
- :mod:`~nlos_lab.acquisition.devices.tcspc`: :class:`TimeResolvedDetector` (a TCSPC unit), :class:`TcspcHistogram`.

Public methods validate their arguments (against :mod:`nlos_lab.acquisition.limits`) and keep state, then
call the implementation's abstract hooks (``_do_*``). Real drivers (``drivers/``) and simulated devices
(``sim_devices/``) implement the hooks only, so both raise the same errors for the same mistakes. The
errors are the kinds of failure in :mod:`nlos_lab.errors`, re-exported here. The core never names a
concrete device.
"""

from nlos_lab.acquisition.devices.base import Device, Identity
from nlos_lab.acquisition.devices.camera import (
    CAMERA_MAX_FRAMES,
    CAMERA_SETTING_NAMES,
    CAMERA_TIME_RANGES_S,
    CameraSettings,
    CameraStatus,
    Frame,
    StreakCamera,
    TriggerMode,
    validate_camera_setting,
)
from nlos_lab.acquisition.devices.galvo import CODE_MAX, CODE_MIN, GalvoMove, GalvoScanner, GalvoStatus
from nlos_lab.acquisition.devices.tcspc import (
    TCSPC_SETTING_NAMES,
    TcspcHistogram,
    TcspcRates,
    TcspcSettings,
    TcspcStatus,
    TcspcWarning,
    TimeResolvedDetector,
)
from nlos_lab.errors import (
    AcquisitionAbortedError,
    CameraBusyError,
    CameraDisconnectedError,
    CameraValueRefusedError,
    CountRateTooHighError,
    DeviceDisconnectedError,
    DeviceProtocolError,
    DeviceRefusedError,
    DeviceStateError,
    FifoOverrunError,
    FrameTransferError,
    GalvoBusyError,
    GalvoCommandError,
    GalvoResetError,
    InvalidParameterError,
    LimitError,
    NotArmedError,
    NoTriggerError,
    SyncLostError,
    TcspcDataError,
    TubeProtectionError,
    UnknownRequestError,
)
from nlos_lab.galvo_optics import GalvoOptics, default_optics

__all__ = [
    "CAMERA_MAX_FRAMES", "CAMERA_SETTING_NAMES", "CAMERA_TIME_RANGES_S", "CODE_MAX", "CODE_MIN",
    "AcquisitionAbortedError", "CameraBusyError", "CameraDisconnectedError", "CameraSettings", "CameraStatus",
    "CameraValueRefusedError", "Device", "DeviceDisconnectedError", "DeviceProtocolError", "DeviceRefusedError",
    "DeviceStateError", "Frame", "FrameTransferError", "GalvoBusyError", "GalvoCommandError", "GalvoMove",
    "GalvoOptics", "GalvoResetError", "GalvoScanner", "GalvoStatus", "Identity", "InvalidParameterError",
    "LimitError", "NoTriggerError", "NotArmedError", "StreakCamera", "TriggerMode", "TubeProtectionError",
    "UnknownRequestError", "default_optics", "validate_camera_setting",
    "TCSPC_SETTING_NAMES", "CountRateTooHighError", "FifoOverrunError", "SyncLostError", "TcspcDataError",
    "TcspcHistogram", "TcspcRates", "TcspcSettings", "TcspcStatus", "TcspcWarning", "TimeResolvedDetector",
]
