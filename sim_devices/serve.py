"""Start the simulated GD-2 on a pty and on TCP (for ``nlos-lab sim-devices`` and the test rig).

The pty's stable link lives in a temporary folder ``nlos-gd2-*`` that ``stop()`` removes. A process that
cannot run ``stop()`` (SIGKILL, a crash) leaves its folder behind with a dangling link, so each folder
records its owner (``owner``: process id and start time) and every start first removes the folders of
owners that are gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Callable

from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.serial_servers import PtyServer, TcpServer

LINK_DIR_PREFIX = "nlos-gd2-"
OWNER_FILE = "owner"
UNOWNED_GRACE_S = 60.0
"""A folder without an owner record (written before owners were recorded, or just being made) is left alone
this long."""


def _start_token(pid: int) -> str:
    """The process's start time in clock ticks since boot (``/proc/PID/stat``), to tell a reused pid apart;
    "" where there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return ""
    fields = stat[stat.rfind(b")") + 2:].split()
    return fields[19].decode() if len(fields) > 19 else ""


def _alive(pid: int, token: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True              # someone else's process, alive
    return not token or _start_token(pid) in ("", token)


def _is_stale(folder: str) -> bool:
    try:
        with open(os.path.join(folder, OWNER_FILE)) as f:
            pid_text, _, token = f.read().strip().partition(" ")
        return not _alive(int(pid_text), token)
    except FileNotFoundError:
        pass
    except (OSError, ValueError):
        return False
    try:
        if time.time() - os.lstat(folder).st_mtime < UNOWNED_GRACE_S:
            return False
        link = os.path.join(folder, "gd2")
        return not os.path.exists(link)         # a dangling link (its pty is gone) or none at all
    except OSError:
        return False


def remove_stale_link_folders(base: str | None = None) -> list[str]:
    """Remove this user's ``nlos-gd2-*`` folders in ``base`` (default: the temporary folder) whose owner
    process is gone; returns the folders removed. Folders of running processes are kept."""
    base = tempfile.gettempdir() if base is None else base
    removed = []
    try:
        entries = list(os.scandir(base))
    except OSError:
        return removed
    for entry in entries:
        try:
            if (not entry.name.startswith(LINK_DIR_PREFIX) or not entry.is_dir(follow_symlinks=False)
                    or entry.stat(follow_symlinks=False).st_uid != os.getuid()):
                continue
        except OSError:
            continue
        if _is_stale(entry.path):
            shutil.rmtree(entry.path, ignore_errors=True)
            if not os.path.exists(entry.path):
                removed.append(entry.path)
    return removed


def _make_link_folder() -> str:
    remove_stale_link_folders()
    folder = tempfile.mkdtemp(prefix=LINK_DIR_PREFIX)
    pid = os.getpid()
    with open(os.path.join(folder, OWNER_FILE), "w") as f:
        f.write(f"{pid} {_start_token(pid)}\n")
    return folder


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
    folder = _make_link_folder() if own_dir else link_dir
    try:
        pty_server = PtyServer(sim, link_path=os.path.join(folder, "gd2"))
    except BaseException:
        if own_dir:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    try:
        tcp_server = TcpServer(sim, host=host, port=tcp_port)
    except BaseException:
        pty_server.stop()
        if own_dir:
            shutil.rmtree(folder, ignore_errors=True)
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
