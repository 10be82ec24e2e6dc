"""The bench window's protocol: load and validate one (against the connected camera's limits), dry-run it.

A protocol that names another scene than the connected simulated rig shows reconnects the rig on that scene,
as ``nlos-lab scan --sim`` would image the protocol's scene. A confocal protocol needs a time-resolved detector:
it loads once a confocal bench is connected (checked against that detector's limits), and is refused, with the
command that runs it, while none is.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.ui.errors import describe_error
from nlos_lab.ui.panels import unique_path
from PySide6 import QtCore

from nlos_lab.acquisition.protocols import ConfocalProtocol, Protocol, load_protocol
from nlos_lab.errors import NlosLabError


class ProtocolRoom(QtCore.QObject):
    """Protocol panel ↔ the loaded protocol, for the window ``win``."""

    def __init__(self, win):
        super().__init__(win)
        self.win = win
        self.protocol: Protocol | None = None
        win.protocol_panel.load_requested.connect(self.load_protocol)
        win.protocol_panel.dry_run_requested.connect(self._dry_run)
        win.session.dry_run_done.connect(win.protocol_panel.show_dry_run, QtCore.Qt.ConnectionType.QueuedConnection)

    def _limits(self) -> dict:
        """The connected camera's (or detector's) limits table, which a protocol is checked against; the default
        (SC-1) table while no camera is connected."""
        session = self.win.session
        if not session.is_connected:
            return {}
        if session.is_confocal:
            return {"tcspc_limits": session.bench.detector.limits}
        return {"camera_limits": session.bench.camera.limits}

    @QtCore.Slot(str)
    def load_protocol(self, path_or_name: str) -> bool:
        """Load and validate a protocol (a path or a shipped name); errors go to the banner."""
        win = self.win
        try:
            if not path_or_name:
                raise NlosLabError("no protocol file given: pick a shipped protocol or open a .toml file")
            protocol = load_protocol(path_or_name, **self._limits())
            if isinstance(protocol, ConfocalProtocol) and not win.session.is_confocal:
                raise NlosLabError(
                    f"{protocol.name} is a confocal raster for a SPAD and a TCSPC unit, and no time-resolved detector "
                    "is connected. Connect one (Devices → detector: ptu:RECORDING.ptu behind the simulated GD-2, or "
                    "picoquant:SERIAL), then load it again; or run it from the command line: nlos-lab scan "
                    f"--protocol {path_or_name} --sim --tcspc ptu:RECORDING.ptu (or --tcspc picoquant:SERIAL on a "
                    "real bench)")
        except Exception as err:  # noqa: BLE001 - shown in the window
            self.protocol = None
            win.protocol_panel.show_protocol(None)
            win.show_error(describe_error(err, "Protocol not loaded"))
            win.update_controls()
            return False
        self.protocol = protocol
        win.files.remember("protocol", path_or_name)
        win.protocol_panel.show_protocol(protocol)
        win.devices.lock_scene(protocol.scene)
        run_panel, session = win.run_panel, win.session
        if not run_panel.out_path.text().strip() or not run_panel.out_path.isModified():
            run_panel.out_path.setText(str(unique_path(win.output_dir / Path(protocol.output).name)))
        if not session.scan_running:
            run_panel.set_progress(0, protocol.n_positions, None)
        win.log.add("protocol", f"loaded {protocol.name}: {protocol.n_positions} positions")
        if win.banner.isVisible() and win.banner.title_is("Protocol not loaded"):
            win.banner.hide()
        win.update_controls()
        info = session.info
        if (info is not None and info.mode == "sim" and not info.confocal and protocol.scene
                and protocol.scene != info.scene and not session.scan_running):
            win.connection.reconnect_sim(protocol.scene, session.seed,
                                         f"the protocol {protocol.name} names the scene {protocol.scene}; the "
                                         f"simulated rig showed {info.scene}: reconnecting it on {protocol.scene}")
        return True

    def _dry_run(self) -> None:
        if self.protocol is not None:
            self.win.session.dry_run(self.protocol)
