"""Reach a simulated USB device in another process: a TCP server next to the device model and a pyusb
backend that forwards to it.

``nlos-lab sim-devices`` runs the rig and a :class:`DeviceServer` on 127.0.0.1; another process points
its driver at it with ``backend=backend_for("127.0.0.1:PORT")`` (or the environment variable
``NLOS_SC1_SIM=127.0.0.1:PORT`` read by :func:`backend_from_env`) and the driver's pyusb calls run as
on a local bus. If the server goes away the device is reported as having left the bus (ENODEV).

Wire format, both directions: ``<u32 json length><u32 payload length><json><payload>`` (little-endian).
Requests: ``{"op": "descriptors" | "bus_state" | "control" | "bulk_read", ...}``; an OUT control
transfer's data and every IN reply's bytes travel as the payload. Replies are ``{"ok": true, ...}`` or
``{"error": "stall" | "gone" | "nodata" | "overflow", "code": int, "message": str}``.
This is a test fixture protocol between our own processes, bound to the loopback interface only.
"""

from __future__ import annotations

import json
import os
import socket
import socketserver
import struct
import threading

from nlos_lab.sim_devices.sc1 import Gone, NoData, Overflow, Stall
from nlos_lab.sim_devices.usb_backend import SimUSBBackend

from nlos_lab.errors import InvalidParameterError

ENV_VAR = "NLOS_SC1_SIM"
_FRAME = struct.Struct("<II")
_MAX_JSON = 1 << 20
_MAX_PAYLOAD = 1 << 28


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed the connection")
        buf += chunk
    return bytes(buf)


def _send(sock: socket.socket, message: dict, payload: bytes = b"") -> None:
    body = json.dumps(message).encode()
    sock.sendall(_FRAME.pack(len(body), len(payload)) + body + payload)


def _recv(sock: socket.socket) -> tuple[dict, bytes]:
    n_json, n_payload = _FRAME.unpack(_recv_exact(sock, _FRAME.size))
    if n_json > _MAX_JSON or n_payload > _MAX_PAYLOAD:
        raise ConnectionError(f"message too large ({n_json} + {n_payload} bytes)")
    message = json.loads(_recv_exact(sock, n_json))
    return message, _recv_exact(sock, n_payload)


_ERRORS = {"stall": Stall, "gone": Gone, "nodata": NoData, "overflow": Overflow}


class _Handler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        model = self.server.model  # type: ignore[attr-defined]
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.server.track(sock)  # type: ignore[attr-defined]
        while True:
            try:
                request, payload = _recv(sock)
            except (ConnectionError, OSError, ValueError):
                return
            try:
                reply, out = self._serve(model, request, payload)
            except Stall as exc:
                reply, out = {"error": "stall", "code": exc.code, "message": str(exc)}, b""
            except (Gone, NoData, Overflow) as exc:
                kind = {Gone: "gone", NoData: "nodata", Overflow: "overflow"}[type(exc)]
                reply, out = {"error": kind, "code": 0, "message": str(exc)}, b""
            try:
                _send(sock, reply, out)
            except OSError:
                return

    @staticmethod
    def _serve(model, request: dict, payload: bytes) -> tuple[dict, bytes]:
        op = request.get("op")
        if op == "descriptors":
            return {"ok": True, "result": model.descriptors()}, b""
        if op == "bus_state":
            return {"ok": True, "result": model.bus_state()}, b""
        if op == "control":
            data = payload if not request["bmRequestType"] & 0x80 else None
            reply = model.control(request["bmRequestType"], request["bRequest"], request["wValue"],
                                  request["wIndex"], data, request["length"])
            return {"ok": True}, reply
        if op == "bulk_read":
            return {"ok": True}, model.bulk_read(request["endpoint"], request["length"], request["timeout_s"])
        return {"error": "stall", "code": 5, "message": f"unknown bridge op {op!r}"}, b""


class DeviceServer(socketserver.ThreadingTCPServer):
    """Serve one device model on ``host:port`` (port 0 picks a free one; see :attr:`port`)."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, model, host: str = "127.0.0.1", port: int = 0):
        self.model = model
        super().__init__((host, port), _Handler)
        self._thread: threading.Thread | None = None
        self._clients: set[socket.socket] = set()
        self._clients_lock = threading.Lock()

    def track(self, sock: socket.socket) -> None:
        with self._clients_lock:
            self._clients.add(sock)

    def shutdown_request(self, request) -> None:
        with self._clients_lock:
            self._clients.discard(request)
        super().shutdown_request(request)

    @property
    def port(self) -> int:
        return self.server_address[1]

    @property
    def address(self) -> str:
        return f"{self.server_address[0]}:{self.port}"

    def start(self) -> DeviceServer:
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05},
                                        name=f"sc1-bridge-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and drop every client connection (as if the serving process had ended)."""
        self.shutdown()
        self.server_close()
        with self._clients_lock:
            clients = list(self._clients)
        for sock in clients:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)


class RemoteDevice:
    """A device model reached through a :class:`DeviceServer` (one connection per calling thread)."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 2.0):
        self.host, self.port = host, int(port)
        self.connect_timeout_s = connect_timeout_s
        self._local = threading.local()
        self._descriptors: dict | None = None
        self._all: set[socket.socket] = set()
        self._all_lock = threading.Lock()

    def _sock(self) -> socket.socket:
        sock = getattr(self._local, "sock", None)
        if sock is None:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                raise Gone(f"simulated camera at {self.host}:{self.port} is not reachable: {exc}") from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._local.sock = sock
            with self._all_lock:
                self._all.add(sock)
        return sock

    def _drop(self) -> None:
        sock = getattr(self._local, "sock", None)
        self._local.sock = None
        if sock is not None:
            with self._all_lock:
                self._all.discard(sock)
            sock.close()

    def close(self) -> None:
        """Close every connection this object opened (from any thread)."""
        with self._all_lock:
            socks, self._all = self._all, set()
        for sock in socks:
            sock.close()

    def _call(self, message: dict, payload: bytes = b"", wait_s: float = 0.0) -> tuple[dict, bytes]:
        sock = self._sock()
        if sock.fileno() < 0:  # closed by close() from another thread
            self._local.sock = None
            sock = self._sock()
        try:
            sock.settimeout(self.connect_timeout_s + wait_s + 5.0)
            _send(sock, message, payload)
            reply, data = _recv(sock)
        except (OSError, ConnectionError, ValueError) as exc:
            self._drop()
            raise Gone(f"lost the simulated camera at {self.host}:{self.port}: {exc}") from exc
        if "error" in reply:
            kind = reply["error"]
            if kind == "stall":
                raise Stall(int(reply.get("code", 5)), reply.get("message", ""))
            raise _ERRORS.get(kind, Gone)(reply.get("message", kind))
        return reply, data

    def descriptors(self) -> dict:
        if self._descriptors is None:
            result = self._call({"op": "descriptors"})[0]["result"]
            result["strings"] = {int(k): v for k, v in result["strings"].items()}
            self._descriptors = result
        return self._descriptors

    def bus_state(self) -> dict:
        return self._call({"op": "bus_state"})[0]["result"]

    def control(self, bm_request_type, b_request, w_value, w_index, data=None, length=0) -> bytes:
        message = {"op": "control", "bmRequestType": int(bm_request_type), "bRequest": int(b_request),
                   "wValue": int(w_value), "wIndex": int(w_index), "length": int(length)}
        return self._call(message, bytes(data or b""))[1]

    def bulk_read(self, endpoint: int, length: int, timeout_s: float) -> bytes:
        message = {"op": "bulk_read", "endpoint": int(endpoint), "length": int(length),
                   "timeout_s": float(timeout_s)}
        return self._call(message, wait_s=float(timeout_s))[1]


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InvalidParameterError(f"simulated camera address must be HOST:PORT (e.g. 127.0.0.1:5005), "
                                    f"got {text!r}")
    return host, int(port)


def backend_for(address: str) -> SimUSBBackend:
    """A pyusb backend whose bus holds the simulated camera served at ``address`` ("HOST:PORT")."""
    host, port = parse_host_port(address)
    return SimUSBBackend(RemoteDevice(host, port))


def backend_from_env(camera_sim: str | None = None) -> SimUSBBackend | None:
    """The backend for ``--camera-sim HOST:PORT`` or, without it, ``$NLOS_SC1_SIM``; None if neither is set
    (then pyusb's default backend, i.e. real hardware, is used)."""
    address = camera_sim or os.environ.get(ENV_VAR)
    return backend_for(address) if address else None
