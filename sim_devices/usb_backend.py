"""A pyusb backend whose bus holds simulated devices, so a driver's real ``usb.core`` calls run unchanged.

``usb.core.find(idVendor=..., backend=SimUSBBackend(SC1Firmware()))`` returns an ordinary
``usb.core.Device``; its ``set_configuration``, ``ctrl_transfer``, ``read`` and ``serial_number`` go
through pyusb's own code into the methods below, which talk to the device model.

A device model is anything with ``descriptors()``, ``bus_state()``, ``control(...)`` and
``bulk_read(endpoint, length, timeout_s)`` raising the exceptions of :mod:`nlos_lab.sim_devices.sc1`
(:class:`~nlos_lab.sim_devices.sc1.SC1Firmware` in-process, :class:`~nlos_lab.sim_devices.usb_bridge.RemoteDevice`
over TCP). Those exceptions become the ``usb.core.USBError`` that libusb 1.0 would give, with the
same ``errno`` and libusb error code: a STALL is ``EPIPE`` (LIBUSB_ERROR_PIPE, -9), a device that left
the bus ``ENODEV`` (LIBUSB_ERROR_NO_DEVICE, -4), a timeout ``usb.core.USBTimeoutError`` ``ETIMEDOUT``
(-7), a babbling transfer ``EOVERFLOW`` (-8).
"""

from __future__ import annotations

import errno
from dataclasses import dataclass

import usb.backend
import usb.core
from nlos_lab.sim_devices.sc1 import Gone, NoData, Overflow, Stall

LIBUSB_ERROR_NO_DEVICE = -4
LIBUSB_ERROR_NOT_FOUND = -5
LIBUSB_ERROR_TIMEOUT = -7
LIBUSB_ERROR_OVERFLOW = -8
LIBUSB_ERROR_PIPE = -9


class _Descriptor:
    """Descriptor fields as attributes, the shape pyusb reads them in."""

    def __init__(self, fields: dict, **extra):
        self.__dict__.update(fields)
        self.__dict__.update(extra)


@dataclass(frozen=True)
class _DeviceId:
    model: object
    generation: int
    bus: int
    address: int


class _Handle:
    def __init__(self, dev: _DeviceId):
        self.dev = dev
        self.closed = False
        self.configuration = 0
        self.claimed: set[int] = set()


def _usb_error(exc: Exception) -> usb.core.USBError:
    if isinstance(exc, Stall):
        return usb.core.USBError(f"Pipe error (STALL: {exc})", LIBUSB_ERROR_PIPE, errno.EPIPE)
    if isinstance(exc, Gone):
        return usb.core.USBError(f"No such device (it may have been disconnected): {exc}",
                                 LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
    if isinstance(exc, NoData):
        return usb.core.USBTimeoutError("Operation timed out", LIBUSB_ERROR_TIMEOUT, errno.ETIMEDOUT)
    if isinstance(exc, Overflow):
        return usb.core.USBError(f"Overflow: {exc}", LIBUSB_ERROR_OVERFLOW, errno.EOVERFLOW)
    raise TypeError(f"not a simulated USB condition: {exc!r}")


_CONDITIONS = (Stall, Gone, NoData, Overflow)


class SimUSBBackend(usb.backend.IBackend):
    """The bus: the device models plugged into it. Attach more with :meth:`plug`."""

    def __init__(self, *models):
        super().__init__()
        self.models = list(models)
        self._descriptors: dict[int, dict] = {}

    def plug(self, model) -> None:
        self.models.append(model)

    def close(self) -> None:
        """Release what the device models hold open (the bridge's sockets); the bus stays usable."""
        for model in self.models:
            close = getattr(model, "close", None)
            if close is not None:
                close()

    def _desc(self, model) -> dict:
        key = id(model)
        if key not in self._descriptors:
            self._descriptors[key] = model.descriptors()
        return self._descriptors[key]

    # ------------------------------------------------------------------------------ enumeration
    def enumerate_devices(self):
        for model in self.models:
            try:
                state = model.bus_state()
            except Gone:
                continue
            if state["attached"]:
                yield _DeviceId(model, state["generation"], state["bus"], state["address"])

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev: _DeviceId):
        return _Descriptor(self._desc(dev.model)["device"], bus=dev.bus, address=dev.address,
                           port_number=1, port_numbers=(1,))

    def get_configuration_descriptor(self, dev: _DeviceId, config: int):
        if config != 0:
            raise IndexError(f"configuration index {config} does not exist (the device has one)")
        return _Descriptor(self._desc(dev.model)["configuration"], extra_descriptors=[])

    def get_interface_descriptor(self, dev: _DeviceId, intf: int, alt: int, config: int):
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError(f"no interface {intf} alternate setting {alt} in configuration {config}")
        return _Descriptor(self._desc(dev.model)["interface"], extra_descriptors=[])

    def get_endpoint_descriptor(self, dev: _DeviceId, ep: int, intf: int, alt: int, config: int):
        endpoints = self._desc(dev.model)["endpoints"]
        if config != 0 or intf != 0 or alt != 0 or not 0 <= ep < len(endpoints):
            raise IndexError(f"no endpoint {ep} in interface {intf}")
        return _Descriptor(endpoints[ep], extra_descriptors=[])

    # ------------------------------------------------------------------------------ handles
    def _alive(self, handle: _Handle) -> None:
        if handle.closed:
            raise usb.core.USBError("Invalid parameter: device handle is closed", -2, errno.EINVAL)
        try:
            state = handle.dev.model.bus_state()
        except Gone as exc:
            raise _usb_error(exc) from None
        if not state["attached"] or state["generation"] != handle.dev.generation:
            raise _usb_error(Gone("the device left the bus"))

    def open_device(self, dev: _DeviceId):
        handle = _Handle(dev)
        self._alive(handle)
        return handle

    def close_device(self, dev_handle: _Handle):
        dev_handle.closed = True

    def set_configuration(self, dev_handle: _Handle, config_value: int):
        self._alive(dev_handle)
        if config_value not in (0, 1):
            raise usb.core.USBError("Entity not found", LIBUSB_ERROR_NOT_FOUND, errno.ENOENT)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle: _Handle):
        self._alive(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int):
        self._alive(dev_handle)
        if intf != 0 or altsetting != 0:
            raise usb.core.USBError("Entity not found", LIBUSB_ERROR_NOT_FOUND, errno.ENOENT)

    def claim_interface(self, dev_handle: _Handle, intf: int):
        self._alive(dev_handle)
        if intf != 0:
            raise usb.core.USBError("Entity not found", LIBUSB_ERROR_NOT_FOUND, errno.ENOENT)
        dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle: _Handle, intf: int):
        dev_handle.claimed.discard(intf)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int):
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int):
        return None

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int):
        return None

    def clear_halt(self, dev_handle: _Handle, ep: int):
        self._alive(dev_handle)

    def reset_device(self, dev_handle: _Handle):
        self._alive(dev_handle)

    # ------------------------------------------------------------------------------ transfers
    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):  # noqa: N803
        self._alive(dev_handle)
        size = len(data) * data.itemsize
        try:
            if bmRequestType & 0x80:  # IN
                reply = dev_handle.dev.model.control(bmRequestType, bRequest, wValue, wIndex, None, size)
                n = min(len(reply), size)
                data[:n] = type(data)(data.typecode, reply[:n])
                return n
            dev_handle.dev.model.control(bmRequestType, bRequest, wValue, wIndex, data.tobytes(), 0)
            return size
        except _CONDITIONS as exc:
            raise _usb_error(exc) from exc

    def bulk_read(self, dev_handle: _Handle, ep, intf, buff, timeout):
        self._alive(dev_handle)
        if intf not in dev_handle.claimed:
            raise usb.core.USBError("Resource busy: interface not claimed", -6, errno.EBUSY)
        size = len(buff) * buff.itemsize
        timeout_s = 1e6 if timeout == 0 else timeout / 1000.0  # libusb: 0 means no timeout
        try:
            chunk = dev_handle.dev.model.bulk_read(ep, size, timeout_s)
        except _CONDITIONS as exc:
            raise _usb_error(exc) from exc
        buff[:len(chunk)] = type(buff)(buff.typecode, chunk)
        return len(chunk)

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        raise usb.core.USBError("Pipe error: the SC-1 has no OUT endpoint", LIBUSB_ERROR_PIPE, errno.EPIPE)
