"""What the window says when a device stops a scan: one sentence for a person, from the event's fields.

The scan runner names the device a fault is about (``ScanEvent.device``) and where it happened (the
position); its message holds the driver's own words, which go to the event log. The banner says in plain
words which device, where, and what to do before pressing Resume.
"""

from __future__ import annotations

from nlos_lab.acquisition.events import DeviceRole

_WHAT = {
    DeviceRole.CAMERA: ("camera", "stopped answering", "Reconnect it"),
    DeviceRole.GALVO: ("galvo", "stopped answering (its link dropped or a servo is stuck)",
                       "Fix the cause (cable, power, a blocked mirror)"),
    DeviceRole.DETECTOR: ("detector", "stopped answering or counted beyond its limits",
                          "Check its cable, its sync input and the light on it"),
}


def device_name(device: DeviceRole | str | None) -> str:
    """"camera", "galvo", or "a device" when the event names none."""
    if device is None:
        return "a device"
    return _WHAT[DeviceRole(device)][0]


def fault_sentence(device: DeviceRole | str | None, position: int, *, still: bool = False) -> str:
    """"The camera stopped answering at position 12. Reconnect it, then press Resume." (``still``: a resume
    found it not back yet)."""
    where = f" at position {position}" if position is not None and position >= 0 else ""
    if device is None:
        return f"A device stopped answering{where}. Check the devices, then press Resume."
    name, what, todo = _WHAT[DeviceRole(device)]
    if still:
        return f"The {name} is still not answering{where}. {todo}, then press Resume."
    return f"The {name} {what}{where}. {todo}, then press Resume."
