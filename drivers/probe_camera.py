"""Connect to a streak camera, describe it in a few lines, disconnect (``nlos-lab devices probe --camera``)."""

from __future__ import annotations

import math

import numpy as np
from nlos_lab.drivers.cameras import camera_from_address
from nlos_lab.drivers.remoteex import describe_readout, is_remoteex_address


def probe_camera(address: str, backend=None) -> list[str]:
    """Identity, status, settings and time axis of the camera at ``address`` as printable lines: an SC-1 at
    ``"VID:PID[:SERIAL]"`` or a Hamamatsu streak system at ``"remoteex://HOST[:PORT]"``.

    ``backend`` is the SC-1's pyusb backend (None: pyusb's default, i.e. libusb and real hardware; for the
    simulated camera of ``nlos-lab sim-devices`` pass ``nlos_lab.sim_devices.usb_bridge.backend_for("HOST:PORT")``).
    Raises the driver's errors (DeviceNotFoundError when no such camera is there). Nothing is
    changed on the camera: no setting is written and no acquisition started.
    """
    kwargs = {"zero_gain_on_close": False} if is_remoteex_address(address) else {}
    with camera_from_address(address, backend=backend, **kwargs) as cam:
        ident = cam.identity
        st = cam.status()
        s = cam.settings
        axis = cam.time_axis_s()
        linear = (np.arange(cam.n_bins) + 0.5) * s.time_range_s / cam.n_bins
        bend_ps = float(np.max(np.abs(axis - linear))) * 1e12
        extra = []
        if is_remoteex_address(address):
            ranges = ", ".join(f"{t * 1e9:g}" for t in cam.allowed_time_ranges_s)
            lo, hi = cam.gain_range
            extra = [f"  streak unit: mode {cam.mode}, time ranges {ranges} ns"
                     + (" (synchroscan IDs)" if cam.synchroscan else "") + f", MCP gain {lo} ... {hi}"]
            info = cam.readout_info
            extra.append(f"  readout: {describe_readout(info)}" if info else
                         "  readout: (no CameraInfo from CamParamGet(Setup,CameraInfo))")
            if cam.warnings:
                extra.append("  warnings: " + " | ".join(" ".join(w.split()) for w in cam.warnings))
        return [
            f"camera at {cam.address}: {ident.model} serial {ident.serial} firmware {ident.firmware}, "
            f"{cam.n_pixels} pixels x {cam.n_bins} time rows, 16 bit",
            f"  status: {st.state}, last error {st.last_error} ({st.last_error_text}), "
            f"frames remaining {st.frames_remaining}"
            + ("" if math.isnan(st.temperature_c) else f", sensor {st.temperature_c:.1f} degC"),
            f"  settings: time range {s.time_range_s * 1e9:g} ns, MCP gain {s.mcp_gain}, exposure "
            f"{s.exposure_s * 1e3:g} ms x {s.frames_summed} summed, trigger {s.trigger_mode.name.lower()}, "
            f"delay {s.trigger_delay_s * 1e9:g} ns, shutter {'open' if s.shutter_open else 'closed'}",
            f"  time axis: rows {axis[0] * 1e12:.2f} ... {axis[-1] * 1e12:.2f} ps after the sweep start, "
            f"up to {bend_ps:.2f} ps off linear",
        ] + extra
