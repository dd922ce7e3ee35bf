"""Lets Foxglove WebSocket clients that ask for ``foxglove.websocket.v1`` reach the foxglove-sdk server.

The SDK's server (foxglove-sdk 0.30) accepts only the subprotocol ``foxglove.sdk.v1`` and answers anything else with
HTTP 400, with no option to change it; Foxglove's own ws-protocol client (``@foxglove/ws-protocol``), Lichtblick and
older Foxglove builds offer ``foxglove.websocket.v1``, the same protocol (the SDK's is its renamed successor: same
opcodes, same JSON and binary messages). This relay listens on the viewer-facing port, rewrites the one header of the
opening handshake in each direction (the request offers ``foxglove.sdk.v1`` instead, the answer names the client's
``foxglove.websocket.v1``), and then copies bytes both ways unchanged to the SDK's server on a private loopback port.

Bounded: at most ``max_clients`` connections; a slow viewer blocks only its own relay thread, so the SDK's socket to it
fills and the SDK drops that viewer's oldest messages (``backlog_messages``), as it does without the relay.
"""

from __future__ import annotations

import socket
import threading

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
WS_PROTOCOL_SUBPROTOCOL = "foxglove.websocket.v1"
HEAD_LIMIT = 64 * 1024  # bytes of an HTTP handshake head, at most
HANDSHAKE_TIMEOUT_S = 10.0
CHUNK = 64 * 1024


def _offered(head: bytes) -> list[str]:
    """The subprotocols a request head offers, in order (every Sec-WebSocket-Protocol line)."""
    out = []
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"sec-websocket-protocol":
            out += [p.strip() for p in value.decode("latin-1").split(",") if p.strip()]
    return out


def _replace_protocol(head: bytes, value: str) -> bytes:
    """The head with its Sec-WebSocket-Protocol lines replaced by one that says ``value``."""
    lines = [ln for ln in head.split(b"\r\n") if ln.partition(b":")[0].strip().lower() != b"sec-websocket-protocol"]
    return b"\r\n".join([*lines, f"Sec-WebSocket-Protocol: {value}".encode()])


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """(head without its blank line, bytes after it) of an HTTP message; ConnectionError if there is none."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        if len(buf) > HEAD_LIMIT:
            raise ConnectionError("handshake head too long")
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        buf += chunk
    head, rest = buf.split(b"\r\n\r\n", 1)
    return head, rest


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while data := src.recv(CHUNK):
            dst.sendall(data)
    except OSError:
        pass
    for s in (dst, src):
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class SubprotocolRelay:
    """Listens on ``host:port`` and relays every WebSocket client to the SDK's server at 127.0.0.1:``backend_port``.

    Raises:
        OSError: when ``host:port`` cannot be bound.
    """

    def __init__(self, host: str, port: int, backend_port: int, max_clients: int = 16):
        self.backend = ("127.0.0.1", backend_port)
        bare = host.strip("[]")  # an IPv6 literal as the launch file writes it
        family = socket.AF_INET6 if ":" in bare else socket.AF_INET
        self.listener = socket.create_server((bare, port), family=family)
        self.port = self.listener.getsockname()[1]
        self.slots = threading.BoundedSemaphore(max_clients)
        self.connections: set[socket.socket] = set()
        self.lock = threading.Lock()
        self.closed = False
        self.thread = threading.Thread(target=self._accept, name="foxglove-relay", daemon=True)
        self.thread.start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return  # closed
            if not self.slots.acquire(blocking=False):
                client.close()  # at the limit: refused, like a full server
                continue
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _track(self, *socks: socket.socket, add: bool) -> bool:
        with self.lock:
            if add and self.closed:
                return False
            for s in socks:
                (self.connections.add if add else self.connections.discard)(s)
            return True

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            client.settimeout(HANDSHAKE_TIMEOUT_S)
            head, rest = _read_head(client)
            offered = _offered(head)
            rename = SDK_SUBPROTOCOL not in offered and WS_PROTOCOL_SUBPROTOCOL in offered
            if rename:
                head = _replace_protocol(head, SDK_SUBPROTOCOL)
            backend = socket.create_connection(self.backend, timeout=HANDSHAKE_TIMEOUT_S)
            if not self._track(client, backend, add=True):
                return
            backend.sendall(head + b"\r\n\r\n" + rest)
            answer, rest = _read_head(backend)
            if rename and SDK_SUBPROTOCOL.encode() in answer.lower():
                answer = _replace_protocol(answer, WS_PROTOCOL_SUBPROTOCOL)
            client.sendall(answer + b"\r\n\r\n" + rest)
            client.settimeout(None)
            backend.settimeout(None)
            up = threading.Thread(target=_pump, args=(client, backend), daemon=True)
            up.start()
            _pump(backend, client)
            up.join()
        except (OSError, ConnectionError):
            pass
        finally:
            for s in (client, backend):
                if s is not None:
                    self._track(s, add=False)
                    s.close()
            self.slots.release()

    def close(self) -> None:
        """Stop accepting and end every relayed connection (idempotent)."""
        with self.lock:
            if self.closed:
                return
            self.closed = True
            conns = list(self.connections)
        try:
            self.listener.shutdown(socket.SHUT_RDWR)  # wakes the accept() in progress (close alone does not)
        except OSError:
            pass
        self.listener.close()
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.thread.join(5)
