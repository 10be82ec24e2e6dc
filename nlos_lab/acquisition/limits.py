"""The one table of device-setting limits: every setting's name, SI unit, allowed range or choices, and why.

Everything that checks a device setting reads it from here: the device interfaces
(:func:`check_setting`, used by :meth:`StreakCamera.configure <nlos_lab.acquisition.devices.StreakCamera.configure>`
and the galvo's code checks), protocol validation (:mod:`nlos_lab.acquisition.protocols`), the drivers and the
simulated devices. A device model whose manual offers other values gets its own named table here
(:data:`REMOTEEX_LIMITS`); its driver hands that table, narrowed to what the unit itself reports, to the
interface, so validation uses the model's own values. :data:`DEFAULT_CAMERA_LIMITS` (the SC-1's) applies where
the camera is not known yet, e.g. when a protocol file is checked before a bench is opened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from nlos_lab.errors import InvalidParameterError
from nlos_lab.galvo_optics import CODE_MAX, CODE_MIN


@dataclass(frozen=True)
class Limit:
    """One setting's allowed values: a closed range ``minimum ... maximum`` or a tuple of ``choices``.

    ``unit`` is the SI unit of the value (``"s"``), or what a pure number counts (``"frames"``, ``"code"``,
    ``""`` for a dimensionless gain step). ``labels`` name the choices as the device writes them (``"500 ps"``),
    where it has its own spelling. ``source`` says where the values come from.
    """

    name: str
    unit: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple | None = None
    integer: bool = False
    source: str = ""
    labels: tuple[str, ...] | None = None

    def allows(self, value, rel_tol: float = 1e-9) -> bool:
        """Whether ``value`` is allowed (choices compared with a relative tolerance ``rel_tol``)."""
        if self.choices is not None:
            return self.choice_for(value, rel_tol) is not None
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        if not math.isfinite(v) or (self.integer and v != int(v)):
            return False
        return (self.minimum is None or v >= self.minimum) and (self.maximum is None or v <= self.maximum)

    def choice_for(self, value, rel_tol: float = 1e-9):
        """The choice ``value`` stands for (numbers within ``rel_tol`` of it), or None."""
        assert self.choices is not None
        for allowed in self.choices:
            if isinstance(allowed, bool) or isinstance(allowed, str):
                if value == allowed and type(value) is type(allowed):
                    return allowed
            elif isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool):
                if abs(float(value) - allowed) <= rel_tol * abs(allowed):
                    return allowed
        return None

    def choices_text(self) -> str:
        """The choices as an error message lists them (numbers in ``%g``)."""
        assert self.choices is not None
        return ", ".join(f"{a:g}" if isinstance(a, float) else str(a) for a in self.choices)


@dataclass(frozen=True)
class DeviceLimits:
    """The limits of one device model: ``limits[name]`` is the :class:`Limit` of setting ``name``."""

    model: str
    items: tuple[Limit, ...]

    def __getitem__(self, name: str) -> Limit:
        for item in self.items:
            if item.name == name:
                return item
        raise KeyError(name)

    def __contains__(self, name: str) -> bool:
        return any(item.name == name for item in self.items)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(item.name for item in self.items)

    def narrowed(self, model: str | None = None, **changes: dict) -> DeviceLimits:
        """A copy with some limits replaced, e.g. by what a unit reports about itself:
        ``narrowed(time_range_s={"choices": (...), "source": "DevParamInfoEx"})``."""
        unknown = sorted(set(changes) - set(self.names))
        if unknown:
            raise InvalidParameterError(f"{self.model} has no setting {unknown[0]!r}; it has {', '.join(self.names)}")
        items = tuple(replace(item, **changes[item.name]) if item.name in changes else item for item in self.items)
        return DeviceLimits(model or self.model, items)


# ------------------------------------------------------------------------------------------ the table
GD2_LIMITS = DeviceLimits("GD-2 galvo DAC", (
    Limit("code", "code", CODE_MIN, CODE_MAX, integer=True,
          source="GD-2 manual, MOVE and LIM: 16-bit DAC codes, code x 10/32768 V on each channel"),
))
"""The GD-2's command codes (both channels, moves and soft limits)."""

DEFAULT_GALVO_LIMITS = GD2_LIMITS
"""The limits a galvo interface checks codes against unless its driver hands it its model's."""

SC1_TIME_RANGES_S = (0.5e-9, 1e-9, 2e-9, 5e-9, 10e-9)

SC1_LIMITS = DeviceLimits("SC-1 streak camera", (
    Limit("time_range_s", "s", choices=SC1_TIME_RANGES_S, source="SC-1 manual, parameter 1 (full sweep)"),
    Limit("mcp_gain", "", 0, 63, integer=True, source="SC-1 manual, parameter 2 (integer steps)"),
    Limit("exposure_s", "s", 1e-3, 10.0, source="SC-1 manual, parameter 3 (one frame)"),
    Limit("trigger_mode", "", choices=("internal", "external"),
          source="SC-1 manual, parameter 4: 0 internal, 1 external (laser sync)"),
    Limit("frames_summed", "frames", 1, 1000, integer=True,
          source="SC-1 manual, parameter 5 (summed on the camera per transferred frame)"),
    Limit("trigger_delay_s", "s", 0.0, 20e-9, source="SC-1 manual, parameter 6"),
    Limit("shutter_open", "", choices=(False, True), source="SC-1 manual, parameter 7: 0 closed, 1 open"),
    Limit("n_frames", "frames", 1, 65535, integer=True, source="SC-1 manual, START: a u16 number of frames"),
))
"""The SC-1's settings, as its manual lists them."""

REMOTEEX_TIME_RANGES_S = (0.2e-9, 0.5e-9, 1e-9, 2e-9, 5e-9, 10e-9, 20e-9)

REMOTEEX_MODEL_MARK = "(HPD-TA RemoteEx)"
"""How a camera run through RemoteEx names itself: its identity's model ends with this (``Hamamatsu C5680
(HPD-TA RemoteEx)``), and so does the ``camera_model`` a scan file records."""

REMOTEEX_LIMITS = SC1_LIMITS.narrowed(
    f"Hamamatsu streak camera {REMOTEEX_MODEL_MARK}",
    time_range_s={"choices": REMOTEEX_TIME_RANGES_S,
                  "source": "a typical HPD-TA streak unit's list (check); at open the driver replaces it with the "
                            "list the unit reports (DevParamInfoEx(TD,Time Range)), or for a synchroscan unit "
                            "with the times the bench gives its range IDs"},
    mcp_gain={"source": "RemoteEx page: 0-63 on common units (check); at open the driver replaces it with the "
                        "range the unit reports (DevParamInfoEx(TD,MCP Gain))"},
    exposure_s={"source": "not on the RemoteEx page: the SC-1's range until checked on a real readout camera"},
    frames_summed={"source": "NrExposures; not on the RemoteEx page: the SC-1's range until checked"},
    trigger_delay_s={"source": "Delay A of the delay box, 0-20 ns: a guess, the RemoteEx page gives no range (check)"},
    n_frames={"source": "frames per acquire() call; one AcqStart each, the SC-1's count kept for the interface"},
)
"""Hamamatsu streak systems driven through HPD-TA's RemoteEx server (before the unit reports its own lists)."""

DEFAULT_CAMERA_LIMITS = SC1_LIMITS
"""The limits used where the camera is not known (protocol files checked before a bench opens)."""


def camera_limits_for_model(model: str | None) -> DeviceLimits:
    """The table of the camera that named itself ``model`` (its identity, as a scan file records it in
    ``camera_model``): a RemoteEx unit's, or the default table for the SC-1, an unknown or an unrecorded model.
    A RemoteEx unit narrows its table to what it reports when it opens, and checks the settings again then."""
    if model and model.endswith(REMOTEEX_MODEL_MARK):
        return REMOTEEX_LIMITS
    return DEFAULT_CAMERA_LIMITS


# ------------------------------------------------------------------------------------------ TCSPC units
def binned_widths_s(base_resolution_s: float, max_binning: int) -> tuple[float, ...]:
    """The bin widths of a PicoQuant unit: its base resolution times 2**k, k = 0 ... ``max_binning``."""
    return tuple(base_resolution_s * 2.0 ** k for k in range(max_binning + 1))


_SNAPI = "snAPI 1.2.5 docstrings (Device.set*)"
_DWELL = Limit("dwell_s", "s", 1e-3, 3600.0,
               source="snAPI histogram.measure takes acqTime in whole ms; at most an hour per position is ours")

MULTIHARP_150_LIMITS = DeviceLimits("PicoQuant MultiHarp 150/160", (
    Limit("bin_width_s", "s", choices=binned_widths_s(5e-12, 24),
          source=f"{_SNAPI}, setBinning 0-24: base resolution x 2**binning; 5 ps for 150 P / 160 (150 N: 80 ps), "
                 "replaced at open by the unit's BaseResolution"),
    Limit("sync_divider", "", choices=(1, 2, 4, 8, 16), source=f"{_SNAPI}, setSyncDiv"),
    Limit("discriminator", "", choices=("edge",), source=f"{_SNAPI}: edge triggers only (setSyncEdgeTrig)"),
    Limit("sync_level_v", "V", -1.2, 1.2, source=f"{_SNAPI}, setSyncEdgeTrig: -1200 ... 1200 mV"),
    Limit("input_level_v", "V", -1.2, 1.2, source=f"{_SNAPI}, setInputEdgeTrig: -1200 ... 1200 mV"),
    Limit("sync_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setSyncChannelOffset: +-99999 ps"),
    Limit("input_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setInputChannelOffset: +-99999 ps"),
    Limit("channel", "channel", 1, 64, integer=True,
          source="MultiHarp 150: 4-16 inputs, 160: up to 64 (check); narrowed at open to the unit's NumChans"),
    Limit("sync_rate_hz", "Hz", 0.0, 78e6, source=f"{_SNAPI}, setSyncDiv: keep the divided sync below 78 MHz"),
    Limit("count_rate_hz", "Hz", 0.0, 78e6,
          source="MultiHarp 150 manual: about 78 Mcps per input (check against the unit's manual)"),
    _DWELL,
))
"""PicoQuant MultiHarp 150 / 160 (edge-triggered inputs)."""

HYDRAHARP_400_LIMITS = DeviceLimits("PicoQuant HydraHarp 400", (
    Limit("bin_width_s", "s", choices=binned_widths_s(1e-12, 26),
          source=f"{_SNAPI}, setBinning 0-26 on HH400: 1 ps x 2**binning"),
    Limit("sync_divider", "", choices=(1, 2, 4, 8, 16), source=f"{_SNAPI}, setSyncDiv"),
    Limit("discriminator", "", choices=("cfd",), source=f"{_SNAPI}: constant-fraction inputs (setSyncCFD)"),
    Limit("sync_level_v", "V", 0.0, 1.0, source=f"{_SNAPI}, setSyncCFD on HH400: discriminator 0 ... 1000 mV"),
    Limit("input_level_v", "V", 0.0, 1.0, source=f"{_SNAPI}, setInputCFD on HH400: discriminator 0 ... 1000 mV"),
    Limit("sync_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setSyncChannelOffset: +-99999 ps"),
    Limit("input_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setInputChannelOffset: +-99999 ps"),
    Limit("channel", "channel", 1, 8, integer=True, source="HydraHarp 400: 2-8 inputs; narrowed at open"),
    Limit("sync_rate_hz", "Hz", 0.0, 12.5e6,
          source="HydraHarp 400 manual: 12.5 MHz after the divider in T3 (unchecked)"),
    Limit("count_rate_hz", "Hz", 0.0, 12.5e6, source="HydraHarp 400 manual: 12.5 Mcps per input (unchecked)"),
    _DWELL,
))
"""PicoQuant HydraHarp 400 (constant-fraction discriminators)."""

PICOHARP_330_LIMITS = DeviceLimits("PicoQuant PicoHarp 330", (
    Limit("bin_width_s", "s", choices=binned_widths_s(1e-12, 24),
          source=f"{_SNAPI}, setBinning 0-24 on PH330: 1 ps x 2**binning"),
    Limit("sync_divider", "", choices=(1, 2, 4, 8), source=f"{_SNAPI}, setSyncDiv on PH330"),
    Limit("discriminator", "", choices=("edge",), source=f"{_SNAPI}: the PH330's CFD mode is not driven here"),
    Limit("sync_level_v", "V", -1.5, 1.5, source=f"{_SNAPI}, setSyncEdgeTrig on PH330: -1500 ... 1500 mV"),
    Limit("input_level_v", "V", -1.5, 1.5, source=f"{_SNAPI}, setInputEdgeTrig on PH330: -1500 ... 1500 mV"),
    Limit("sync_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setSyncChannelOffset: +-99999 ps"),
    Limit("input_offset_s", "s", -99.999e-9, 99.999e-9, source=f"{_SNAPI}, setInputChannelOffset: +-99999 ps"),
    Limit("channel", "channel", 1, 4, integer=True, source="PicoHarp 330: 1-4 inputs (check); narrowed at open"),
    Limit("sync_rate_hz", "Hz", 0.0, 80e6, source="PicoHarp 330 manual: 80 MHz after the divider (unchecked)"),
    Limit("count_rate_hz", "Hz", 0.0, 80e6, source="PicoHarp 330 manual: 80 Mcps per input (unchecked)"),
    _DWELL,
))
"""PicoQuant PicoHarp 330 (edge triggers)."""

PTU_REPLAY_LIMITS = MULTIHARP_150_LIMITS.narrowed(
    "PicoQuant PTU file replay",
    bin_width_s={"choices": binned_widths_s(1e-12, 24),
                 "source": "replaced at open by the file's resolution x 2**k, k = 0 ... 15 (whole bins only)"},
    sync_divider={"choices": (1,), "source": "replaced at open by the divider the file was recorded with"},
    channel={"source": "narrowed at open to the file's input channels"},
    count_rate_hz={"maximum": math.inf, "source": "a recording is replayed as it was: no count-rate limit"},
    sync_rate_hz={"maximum": math.inf, "source": "a recording is replayed as it was: no sync-rate limit"},
)
"""A PTU recording replayed through snAPI's file device; levels and offsets are kept but act on nothing."""

TCSPC_LIMITS_BY_MODEL = {"MultiHarp": MULTIHARP_150_LIMITS, "HydraHarp 400": HYDRAHARP_400_LIMITS,
                         "PicoHarp 330": PICOHARP_330_LIMITS}
"""A unit's table by the start of the model name it reports (snAPI's deviceConfig ``Model``)."""


# ------------------------------------------------------------------------------------------ checks
def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)


def check_integer(name: str, value, lo: int, hi: int, unit: str = "") -> int:
    """An integer ``lo ... hi`` (floats holding an integer are accepted); InvalidParameterError otherwise."""
    unit = f" {unit}" if unit else ""
    if not _number(value) or not (math.isfinite(float(value)) and float(value) == int(value)):
        raise InvalidParameterError(f"{name} must be an integer {lo} ... {hi}{unit}, got {value!r}")
    if not lo <= int(value) <= hi:
        raise InvalidParameterError(f"{name} must be {lo} ... {hi}{unit}, got {int(value)}")
    return int(value)


def check_float(name: str, value, lo: float, hi: float, unit: str) -> float:
    """A finite number ``lo ... hi`` in ``unit``; InvalidParameterError otherwise."""
    if not _number(value):
        raise InvalidParameterError(f"{name} must be a number of {unit}, {lo:g} ... {hi:g}, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InvalidParameterError(f"{name} must be {lo:g} ... {hi:g} {unit}, got {v!r}")
    return v


def check_setting(limits: DeviceLimits, name: str, value):
    """Check one camera setting against ``limits``; return it in canonical form (the exact choice, an int,
    a bool; ``trigger_mode`` as the lower-case choice name). Raises :class:`InvalidParameterError` naming the
    setting, the value and what is allowed."""
    if name not in limits or name == "n_frames":
        allowed = ", ".join(n for n in limits.names if n != "n_frames")
        raise InvalidParameterError(f"unknown camera setting {name!r}; allowed: {allowed}")
    lim = limits[name]
    if name == "trigger_mode":
        if isinstance(value, str) and value.lower() in lim.choices:
            return value.lower()
        if _number(value) and not isinstance(value, float | np.floating) and 0 <= value < len(lim.choices):
            return lim.choices[int(value)]
        raise InvalidParameterError(f"trigger_mode must be 'internal' (0) or 'external' (1), got {value!r}")
    if name == "shutter_open":
        if isinstance(value, bool | np.bool_) or value in (0, 1):
            return bool(value)
        raise InvalidParameterError(f"shutter_open must be True (open) or False (closed), got {value!r}")
    if lim.choices is not None:
        v = check_float(name, value, 0.0, 1.0, lim.unit)
        choice = lim.choice_for(v)
        if choice is None:
            raise InvalidParameterError(f"{name} must be one of {lim.choices_text()} {lim.unit}, got {v!r}")
        return choice
    if lim.integer:
        return check_integer(name, value, int(lim.minimum), int(lim.maximum), lim.unit)
    return check_float(name, value, lim.minimum, lim.maximum, lim.unit)
