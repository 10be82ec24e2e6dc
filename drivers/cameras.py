"""One place that turns a camera address into its driver: ``VID:PID[:SERIAL]`` (the SC-1 on USB) or
``remoteex://HOST[:PORT]`` (a Hamamatsu streak system run by HPD-TA, over its RemoteEx TCP server)."""

from __future__ import annotations

from nlos_lab.drivers.remoteex import RemoteExCamera, is_remoteex_address
from nlos_lab.drivers.sc1 import SC1Camera

from nlos_lab.acquisition.devices import StreakCamera
from nlos_lab.acquisition.limits import REMOTEEX_LIMITS, SC1_LIMITS, DeviceLimits

ADDRESS_FORMS = "VID:PID[:SERIAL] (SC-1 on USB) or remoteex://HOST[:PORT] (HPD-TA RemoteEx)"


def camera_from_address(address: str, *, backend=None, **kwargs) -> StreakCamera:
    """The driver for ``address`` (not yet opened). ``backend`` is the pyusb backend of an SC-1 (ignored for
    RemoteEx); other keyword arguments go to the driver's constructor."""
    if is_remoteex_address(address):
        return RemoteExCamera.from_address(address, **kwargs)
    return SC1Camera.from_address(address, backend=backend, **kwargs)


def camera_limits_for_address(address: str) -> DeviceLimits:
    """The limits table of the camera ``address`` names, known before it is opened (a protocol is checked
    against it before anything moves; the camera checks again, against what the unit reports, when set)."""
    return REMOTEEX_LIMITS if is_remoteex_address(address) else SC1_LIMITS
