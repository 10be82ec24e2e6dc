"""Start the bench window: ``main(openers, argv=None, sim=False) -> int`` (the exit status of the Qt event loop).

``openers`` (:class:`nlos_lab.ui.session.BenchOpeners`) is how the window opens benches; the composition root
gives it (:func:`nlos_lab.app.cli_gui.make_window` builds a window wired as ``nlos-lab gui`` does).
"""

from __future__ import annotations

import sys
from pathlib import Path

from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED


def make_window(openers, *, sim: bool = False, scene: str | None = None, seed: int = DEFAULT_SEED,
                protocol: str | None = None, output_dir: Path | None = None, refresh_ms: int = 100, settings=None):
    """Build the window (a QApplication must exist); with ``sim`` it starts connecting to the simulated rig.

    The simulated scene is the protocol's [simulation] scene when it names one (as for ``nlos-lab scan
    --sim``), else ``scene`` (default patch); a ``scene`` that contradicts the protocol's is refused.
    ``settings`` (a QSettings, see nlos_lab.ui.settings): where the window remembers its layout and the last protocol
    and files; None (the default: tests, screenshots) remembers nothing.
    """
    from nlos_lab.ui.main_window import MainWindow

    from nlos_lab.errors import InvalidParameterError, NlosLabError

    if protocol and scene:
        from nlos_lab.acquisition.protocols import load_protocol

        try:
            named = load_protocol(protocol).scene
        except NlosLabError:
            named = None               # the window shows why the protocol does not load
        if named and named != scene:
            raise InvalidParameterError(f"--scene {scene} contradicts the protocol {protocol}, which names the "
                                        f"scene {named}; leave out --scene (the protocol's scene is used)")
    win = MainWindow(openers, refresh_ms=refresh_ms, output_dir=output_dir, settings=settings)
    if protocol:
        win.load_protocol(protocol)
    if sim:
        recorded = win.protocol.scene if win.protocol is not None and win.protocol.scene else None
        scene = recorded or scene or DEFAULT_SCENE
        win.devices.scene.setCurrentText(scene)
        win.devices.seed.setValue(seed)
        win.connect_sim(scene, seed, False)
    return win


def main(openers, argv: list[str] | None = None, sim: bool = False, *, scene: str | None = None,
         seed: int = DEFAULT_SEED, protocol: str | None = None, output_dir: Path | None = None) -> int:
    """Run the bench GUI until its window closes. ``argv`` goes to Qt (e.g. ``["-platform", "offscreen"]``)."""
    from PySide6 import QtWidgets

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(
        [sys.argv[0] if sys.argv else "nlos-lab", *(argv or [])])
    from nlos_lab.ui.settings import ORGANISATION, user_settings

    app.setApplicationName("nlos-lab")
    app.setOrganizationName(ORGANISATION)
    win = make_window(openers, sim=sim, scene=scene, seed=seed, protocol=protocol, output_dir=output_dir,
                      settings=user_settings())
    win.show()
    return int(app.exec())
