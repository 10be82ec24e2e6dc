"""Start the simulated GD-2 on a pty and on TCP (for ``nlos-lab sim-devices`` and the test rig)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable

from sim_devices.gd2 import SimGD2
from sim_devices.serial_servers import PtyServer, TcpServer


def start_galvo_servers(sim: SimGD2 | None = None, *, tcp_port: int = 0, host: str = "127.0.0.1",
                        link_dir: str | None = None) -> tuple[str, int, Callable[[], None]]:
    """Serve one simulated GD-2 on a pseudo-terminal and on a TCP socket.

    Returns ``(pty_path, tcp_port, stop)``. ``pty_path`` is a symlink (in ``link_dir``, or a fresh
    temporary folder) to the current ``/dev/pts/N``; it stays valid after a simulated disconnect, when
    the device comes back on a new pty. Connect with ``GD2Galvo(pty_path)`` or
    ``GD2Galvo(f"socket://127.0.0.1:{tcp_port}")``. Both links reach the same board (keep a reference
    to ``sim`` to inject faults or to read :meth:`SimGD2.beam_wall_point`); opening either resets it.
    ``stop()`` stops both servers and removes the link (idempotent).
    """
    sim = sim if sim is not None else SimGD2()
    own_dir = link_dir is None
    folder = tempfile.mkdtemp(prefix="nlos-gd2-") if own_dir else link_dir
    pty_server = PtyServer(sim, link_path=os.path.join(folder, "gd2"))
    try:
        tcp_server = TcpServer(sim, host=host, port=tcp_port)
    except BaseException:
        pty_server.stop()
        raise
    stopped = False

    def stop() -> None:
        nonlocal stopped
        if stopped:
            return
        stopped = True
        tcp_server.stop()
        pty_server.stop()
        if own_dir:
            with contextlib.suppress(OSError):
                shutil.rmtree(folder)

    return pty_server.path, tcp_server.port, stop
