"""Serve a simulated serial device on real transports: a pseudo-terminal and a TCP socket.

:class:`PtyServer` makes a pty pair (``os.openpty``), puts it in raw mode, closes its own copy of the
slave side and serves the master side from a thread. The host opens the slave ``/dev/pts/N`` exactly
like a USB-serial port. A pty has no DTR line, but its master side sees the slave being opened and
closed (``POLLHUP`` on the master while no one holds the slave open), and that is used as the DTR
reset: each open attaches a fresh link (the board resets and sends its banner). A disconnect closes
the master (the host's reads and writes then fail) and makes a new pty; ``link_path``, a symlink kept
pointing at the current ``/dev/pts/N`` (like ``/dev/serial/by-id/...``), gives hosts a stable name to
reopen.

:class:`TcpServer` listens on 127.0.0.1 (``port=0``: the system picks a free port, see ``.port``); one
client at a time is served: a new connection takes the port over from the previous one; each
connection is a port open.
Hosts use ``socket://127.0.0.1:PORT``.

Both talk to a *device* with ``attach(name) -> link`` and ``detach(link)``; a link has
``feed(bytes)``, ``take_output() -> bytes``, ``next_due()`` and ``dropped`` (see :mod:`nlos_lab.sim_devices.gd2`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
import tty

IDLE_POLL_S = 0.005



def _poll_wait(link, longest_s: float = 0.05) -> float:
    """How long a server may block before the link's next scheduled output is due."""
    if link is not None:
        due = link.next_due()
        if due is not None:
            return min(longest_s, max(0.0, due - time.monotonic()))
    return longest_s

class PtyPort:
    """A raw pty pair whose slave the host opens; the master side is read and written here."""

    def __init__(self):
        master, slave = os.openpty()
        tty.setraw(slave)
        self.pts_path = os.ttyname(slave)
        os.close(slave)  # from now on the master sees POLLHUP whenever no host holds the slave open
        self.master = master
        self._poll = select.poll()
        self._poll.register(master, select.POLLIN | select.POLLHUP | select.POLLERR)

    def host_connected(self, timeout_s: float) -> tuple[bool, bool]:
        """(host has the slave open, bytes are waiting), waiting up to ``timeout_s`` for input."""
        events = self._poll.poll(max(0, int(timeout_s * 1000)))
        flags = 0
        for _fd, ev in events:
            flags |= ev
        if flags & (select.POLLHUP | select.POLLERR):
            return False, False
        return True, bool(flags & select.POLLIN)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except OSError:
            return b""

    def write(self, data: bytes) -> bool:
        try:
            view = memoryview(data)
            while view:
                n = os.write(self.master, view)
                view = view[n:]
            return True
        except OSError:
            return False

    def close(self) -> None:
        if self.master >= 0:
            with contextlib.suppress(OSError):
                os.close(self.master)
            self.master = -1


_log = logging.getLogger(__name__)


class PtyServer:
    """Serve ``device`` on a pty; see the module docstring."""

    def __init__(self, device, link_path: str | None = None):
        self.device = device
        self.link_path = link_path
        self._stop = threading.Event()
        self._port = PtyPort()
        self._update_link()
        _log.debug("serving %s on %s", type(device).__name__, self.path)
        self._thread = threading.Thread(target=self._run, name=f"pty-server {self._port.pts_path}",
                                        daemon=True)
        self._thread.start()

    @property
    def pts_path(self) -> str:
        """The current ``/dev/pts/N`` (it changes after a disconnect)."""
        return self._port.pts_path

    @property
    def path(self) -> str:
        """The name hosts should open: ``link_path`` if given, else the current ``/dev/pts/N``."""
        return self.link_path or self._port.pts_path

    def _update_link(self) -> None:
        if self.link_path:
            tmp = f"{self.link_path}.new"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self._port.pts_path, tmp)
            os.replace(tmp, self.link_path)

    def _run(self) -> None:
        link = None
        while not self._stop.is_set():
            wait = _poll_wait(link)
            connected, readable = self._port.host_connected(wait)
            if not connected:
                if link is not None:
                    self.device.detach(link)
                    link = None
                self._stop.wait(IDLE_POLL_S)
                continue
            if link is None:
                link = self.device.attach("pty")
            if link.dropped:
                self.device.detach(link)
                link = None
                self._port.close()
                self._port = PtyPort()  # the device comes back on a new pty, like a re-plugged adapter
                self._update_link()
                continue
            if readable:
                data = self._port.read()
                if data:
                    link.feed(data)
            out = link.take_output()
            if out:
                self._port.write(out)
        if link is not None:
            self.device.detach(link)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._port.close()
        if self.link_path:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link_path)


class TcpServer:
    """Serve ``device`` on a TCP socket bound to ``host`` (127.0.0.1); see the module docstring."""

    def __init__(self, device, host: str = "127.0.0.1", port: int = 0):
        self.device = device
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        _log.debug("serving %s on %s:%d", type(device).__name__, self.host, self.port)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"tcp-server {self.port}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def _run(self) -> None:
        client: socket.socket | None = None
        link = None

        def drop():
            nonlocal client, link
            if link is not None:
                self.device.detach(link)
                link = None
            if client is not None:
                with contextlib.suppress(OSError):
                    client.shutdown(socket.SHUT_RDWR)
                client.close()
                client = None

        while not self._stop.is_set():
            wait = _poll_wait(link)
            watched = [self._listener] + ([client] if client is not None else [])
            readable, _, _ = select.select(watched, [], [], wait)
            if self._listener in readable:
                try:
                    conn, _addr = self._listener.accept()
                except OSError:
                    conn = None
                if conn is not None:
                    drop()  # a new connection takes the port over (the previous host is gone or done)
                    client = conn
                    client.setblocking(False)
                    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    link = self.device.attach("tcp")
                    continue
            if client is None or link is None:
                continue
            if link.dropped:
                drop()
                continue
            if client in readable:
                try:
                    data = client.recv(4096)
                except BlockingIOError:
                    data = None
                except OSError:
                    data = b""
                if data == b"":
                    drop()
                    continue
                if data:
                    link.feed(data)
            out = link.take_output()
            if out:
                try:
                    client.setblocking(True)
                    client.sendall(out)
                    client.setblocking(False)
                except OSError:
                    drop()
        drop()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._listener.close()
