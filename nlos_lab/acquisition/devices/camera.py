"""The streak camera interface: settings with units, ``acquire(n) -> list[Frame]``, ``abort()``, time axis.

Every setting is checked against the camera model's limits (:mod:`nlos_lab.acquisition.limits`); a driver
hands its model's table to the interface (``StreakCamera(limits=...)``, :meth:`StreakCamera._set_limits`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, fields, replace
from enum import IntEnum

import numpy as np

from nlos_lab.acquisition.devices.base import Device, Identity, ModelLimits
from nlos_lab.acquisition.limits import DEFAULT_CAMERA_LIMITS, DeviceLimits, check_float, check_integer, check_setting
from nlos_lab.errors import (
    CameraBusyError,
    DeviceDisconnectedError,
    DeviceProtocolError,
    DeviceRefusedError,
)

CAMERA_TIME_RANGES_S = DEFAULT_CAMERA_LIMITS["time_range_s"].choices
"""The full-sweep time ranges of the default camera table (``DEFAULT_CAMERA_LIMITS``), s."""
CAMERA_MAX_FRAMES = int(DEFAULT_CAMERA_LIMITS["n_frames"].maximum)


class TriggerMode(IntEnum):
    INTERNAL = 0
    EXTERNAL = 1  # laser sync


@dataclass(frozen=True)
class CameraSettings:
    """What the camera is set to (SI units); the allowed values are the camera model's limits table.

    The defaults are a safe state to start from: the lowest MCP gain, the shutter closed, the internal
    trigger, a 1 ns sweep of one 10 ms exposure.
    """

    time_range_s: float = 1e-9      # full sweep, one of the model's time ranges
    mcp_gain: int = 0
    exposure_s: float = 10e-3       # one frame
    trigger_mode: TriggerMode = TriggerMode.INTERNAL
    frames_summed: int = 1          # summed on the camera per transferred frame
    trigger_delay_s: float = 0.0
    shutter_open: bool = False


CAMERA_SETTING_NAMES = tuple(f.name for f in fields(CameraSettings))


def validate_camera_setting(name: str, value, limits: DeviceLimits = DEFAULT_CAMERA_LIMITS):
    """Check one setting against a camera model's limits (the default camera's unless given); return it
    in canonical form (``trigger_mode`` as a :class:`TriggerMode`).

    Raises :class:`InvalidParameterError` naming the setting, the value and what is allowed.
    """
    value = check_setting(limits, name, value)
    if name == "trigger_mode":
        return TriggerMode[value.upper()]
    return value


@dataclass(frozen=True, eq=False)
class Frame:
    """One transferred frame.

    ``image`` is (P, T) uint16 counts in our convention, pixel first, time last: ``image[p, t]`` is
    spatial pixel ``p`` at time row ``t`` (row 0 earliest). Cameras send rows of time (``height`` rows
    of ``width`` pixels); drivers transpose. ``index`` counts frames since the camera's power-up,
    ``timestamp_s`` is the end of exposure in seconds since power-up (camera clock), ``exposure_s`` the
    exposure of one frame as the camera reports it (the frame integrates ``exposure_s x frames_summed``).
    ``saturated``: some pixels reached 65535. ``missed_trigger``: a trigger was missed during exposure.
    """

    image: np.ndarray
    index: int
    timestamp_s: float
    exposure_s: float
    saturated: bool
    missed_trigger: bool
    frames_summed: int = 1


@dataclass(frozen=True)
class CameraStatus:
    state: str               # idle | exposing | reading out | error
    last_error: int          # the camera's own error number, 0 for none
    last_error_text: str     # what the camera says it means
    frames_remaining: int
    temperature_c: float


class StreakCamera(ModelLimits, Device):
    """A streak camera: settings with units, ``acquire(n) -> list[Frame]``, ``abort()``, time axis.

    Public methods validate and keep state, then call the hooks; invalid values raise
    :class:`InvalidParameterError` before any hook runs. ``acquire`` runs its hook without holding the
    device lock so that ``abort()`` from another thread can stop it. A hook that raises
    :class:`DeviceDisconnectedError` puts the camera in the ``disconnected`` state: every operation then
    raises that error until :meth:`reconnect` finds the camera again (and re-applies the settings kept).
    """

    kind = "streak camera"
    limits_owner = "camera"

    def __init__(self, limits: DeviceLimits = DEFAULT_CAMERA_LIMITS) -> None:
        super().__init__()
        self._limits = limits
        self._settings = CameraSettings()
        self._shape: tuple[int, int] | None = None
        self._acquiring = False
        self._abort_requested = False  # set by abort(), reset when an acquisition starts; hooks poll it
        self._disconnected: DeviceDisconnectedError | None = None
        self._axis_cache: tuple[float, np.ndarray] | None = None

    # life cycle ------------------------------------------------------------------------------------
    def open(self):
        with self._lock:
            if not self._open:
                super().open()
                try:
                    self._shape = self._do_sensor_shape()
                    self._settings = self._do_read_settings()
                except BaseException:
                    self.close()
                    raise
                self._disconnected = None
                self._axis_cache = None
        return self

    @property
    def state(self) -> str:
        if not self._open:
            return "closed"
        if self._disconnected is not None:
            return "disconnected"
        return "acquiring" if self._acquiring else "idle"

    @property
    def settings(self) -> CameraSettings:
        return self._settings

    @property
    def n_pixels(self) -> int:
        """P, spatial pixels per frame (the wire's width)."""
        self._require_usable()
        assert self._shape is not None
        return self._shape[0]

    @property
    def n_bins(self) -> int:
        """T, time rows per frame (the wire's height)."""
        self._require_usable()
        assert self._shape is not None
        return self._shape[1]

    def _require_usable(self) -> None:
        self._require_open()
        if self._disconnected is not None:
            raise DeviceDisconnectedError(f"{self.kind} is disconnected ({self._disconnected}); "
                                          "call reconnect() once it is back on the bus")

    def _call(self, hook, *args):
        try:
            return hook(*args)
        except DeviceDisconnectedError as err:
            self._disconnected = err
            raise

    # operations ------------------------------------------------------------------------------------
    def configure(self, **changes) -> CameraSettings:
        """Change settings, e.g. ``configure(time_range_s=1e-9, exposure_s=0.05, shutter_open=True)``.

        Every value is checked first; nothing is sent if one is invalid. Returns the new settings.
        """
        clean = {name: validate_camera_setting(name, value, self._limits) for name, value in changes.items()}
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise self._refused(CameraBusyError,
                                    "cannot change camera settings during an acquisition; abort() first")
            changed = {k: v for k, v in clean.items() if getattr(self._settings, k) != v}
            if not changed:
                return self._settings
            try:
                self._call(self._do_configure, changed)
            except DeviceDisconnectedError:
                raise
            except BaseException:
                try:  # keep our state true to the device after a partial change
                    self._settings = self._call(self._do_read_settings)
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    pass
                raise
            self._settings = replace(self._settings, **changed)
            if "time_range_s" in changed:
                self._axis_cache = None
            return self._settings

    def acquire(self, n_frames: int = 1) -> list[Frame]:
        """Acquire ``n_frames`` (1 ... 65535) good frames with the current settings and return them."""
        most = self._limits["n_frames"]
        n = check_integer("n_frames", n_frames, int(most.minimum), int(most.maximum), most.unit)
        with self._lock:
            self._require_usable()
            if self._acquiring:
                raise self._refused(CameraBusyError, "an acquisition is already running on this camera")
            self._abort_requested = False
            self._acquiring = True
            settings = self._settings
        try:
            frames = self._call(self._do_acquire, n, settings)
        except DeviceRefusedError:
            # e.g. tube protection: the camera changed its own settings (shutter closed, gain 0)
            try:
                self._settings = self._call(self._do_read_settings)
            except Exception:  # noqa: BLE001 - the refusal is the error to report
                pass
            raise
        finally:
            self._acquiring = False
        if len(frames) != n:
            raise DeviceProtocolError(f"{self.kind} returned {len(frames)} frames, {n} were asked for")
        return frames

    def abort(self) -> None:
        """Stop a running acquisition (frames not yet sent are dropped); harmless when idle."""
        self._require_usable()
        self._abort_requested = True
        self._call(self._do_abort)

    def time_axis_s(self) -> np.ndarray:
        """Calibrated centre time of each time row, (T,) s since the start of the sweep, as the camera
        reports it for the current time range (the sweep is slightly non-linear)."""
        with self._lock:
            self._require_usable()
            key = self._settings.time_range_s
            if self._axis_cache is None or self._axis_cache[0] != key:
                axis = np.asarray(self._call(self._do_time_axis), dtype=np.float64)
                if axis.shape != (self.n_bins,):
                    raise DeviceProtocolError(f"time axis has shape {axis.shape}, expected ({self.n_bins},)")
                axis.setflags(write=False)
                self._axis_cache = (key, axis)
            return self._axis_cache[1]

    def status(self) -> CameraStatus:
        self._require_usable()
        return self._call(self._do_status)

    def reconnect(self, timeout_s: float = 5.0):
        """Find the camera again after it dropped off the bus and re-apply the settings kept here."""
        check_float("timeout_s", timeout_s, 0.0, 3600.0, "s")
        with self._lock:
            self._require_open()
            self._identity = self._do_reconnect(timeout_s)
            self._shape = self._do_sensor_shape()
            self._disconnected = None
            self._axis_cache = None
            wanted = {f.name: getattr(self._settings, f.name) for f in fields(CameraSettings)}
            self._call(self._do_configure, wanted)
        return self

    # hooks -----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _do_sensor_shape(self) -> tuple[int, int]:
        """(P pixels, T time rows)."""

    @abc.abstractmethod
    def _do_read_settings(self) -> CameraSettings:
        """Read every setting from the camera."""

    @abc.abstractmethod
    def _do_configure(self, changes: dict) -> None:
        """Send the changed settings (already validated), in the order the camera needs."""

    @abc.abstractmethod
    def _do_acquire(self, n_frames: int, settings: CameraSettings) -> list[Frame]:
        """Acquire ``n_frames`` good frames with ``settings``; poll ``_abort_requested``."""

    @abc.abstractmethod
    def _do_abort(self) -> None:
        """Stop a running acquisition on the camera."""

    @abc.abstractmethod
    def _do_time_axis(self) -> np.ndarray:
        """The calibrated centre time of each time row, (T,) s."""

    @abc.abstractmethod
    def _do_status(self) -> CameraStatus:
        """The camera's state and last error."""

    @abc.abstractmethod
    def _do_reconnect(self, timeout_s: float) -> Identity:
        """Find the camera again within ``timeout_s``; return its identity."""
