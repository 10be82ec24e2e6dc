"""Connect to a device, describe it in a few lines, disconnect (``nlos-lab devices probe``)."""

from __future__ import annotations

from nlos_lab.drivers.gd2 import GD2Galvo


def probe_galvo(port_or_url: str, *, banner_timeout_s: float | None = None) -> list[str]:
    """Identity, status, soft limits and V/deg of the GD-2 on ``port_or_url``, as printable lines.

    Raises the driver's errors (DeviceNotFoundError when nothing answers). Nothing is moved or armed.
    """
    kwargs = {} if banner_timeout_s is None else {"banner_timeout_s": banner_timeout_s}
    with GD2Galvo(port_or_url, **kwargs) as galvo:
        ident = galvo.identity
        st = galvo.status()
        lo, hi = galvo.limits_codes
        lines = [
            f"galvo on {port_or_url}: {ident.model} serial {ident.serial} firmware {ident.firmware}"
            + ("" if galvo.banner_seen else " (no banner: the board was already running)"),
            f"  status flags 0x{st.flags:02X}: armed: {'yes' if st.armed else 'no'}, faults: "
            + (", ".join(st.faults) if st.faults else "none"),
            f"  soft limits: {lo} .. {hi} codes ({lo * 10 / 32768:+.3f} .. {hi * 10 / 32768:+.3f} V)",
            f"  servo scale: {galvo.volts_per_degree:g} V/deg",
        ]
        if st.fault_events:
            lines.append("  FAULT reports: " + ", ".join(f"0x{f:02X}" for f in st.fault_events))
    return lines
