"""TCP servers that stand in for the lab's serial devices, so the real services connect to the
simulator with a pyserial URL (``socket://127.0.0.1:5117``) exactly as they would to a
networked hub or a serial-to-TCP adapter.

One `DeviceServer` per device port. Bytes the simulator sends go to every connected client
(a UWB hub or a base modem serves whoever listens); bytes a client sends (the radio link) are
queued for the simulator to collect with `take_received`. Each client's outgoing buffer is
bounded: a client that stops reading is disconnected and counted, never allowed to make the
simulator buffer without limit. One thread serves all sockets of a server and exits when
``stop()`` is called. This module knows nothing about lines or protocols.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections import deque

MAX_PENDING_BYTES = 1 << 20  # per client; a serial line would have dropped far less
MAX_RECEIVED_CHUNKS = 10_000  # bytes nobody collected are dropped beyond this

log = logging.getLogger("clusterbus.sim.tcp")


class DeviceServer:
    """Listens on ``host:port`` (port 0 picks a free one; see ``port``)."""

    def __init__(self, name: str, host: str, port: int) -> None:
        self.name = name
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._clients: dict[socket.socket, bytearray] = {}
        self._lock = threading.Lock()
        self._received: deque[tuple[float, bytes]] = deque()  # (monotonic arrival, bytes)
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self.connections = 0
        self.dropped_clients = 0
        self.bytes_sent = 0
        self.bytes_received = 0
        self.dropped_received = 0
        self._thread = threading.Thread(target=self._serve, name=f"tcp-{name}", daemon=True)
        self._thread.start()

    # --- for the simulator -----------------------------------------------------------------------

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def broadcast(self, data: bytes) -> None:
        """Queue ``data`` for every connected client (nothing happens without clients)."""
        if not data:
            return
        with self._lock:
            for buf in self._clients.values():
                buf += data
        self._wake()

    def take_received(self) -> list[bytes]:
        """Everything clients sent since the last call, in arrival order."""
        return [data for _t, data in self.take_received_timed()]

    def take_received_timed(self) -> list[tuple[float, bytes]]:
        """The same, each chunk with the monotonic time it arrived."""
        with self._lock:
            out = list(self._received)
            self._received.clear()
        return out

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        self._thread.join(2.0)
        for sock in list(self._clients):
            sock.close()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._selector.close()

    # --- the server thread ---------------------------------------------------------------------

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already awake, or closing

    def _serve(self) -> None:
        while not self._stop.is_set():
            self._update_interest()
            for key, events in self._selector.select(timeout=0.2):
                if key.data == "wake":
                    try:
                        self._wake_r.recv(4096)
                    except BlockingIOError:
                        pass
                elif key.fileobj is self._listener:
                    self._accept()
                else:
                    sock = key.fileobj
                    if events & selectors.EVENT_READ:
                        self._read(sock)
                    if events & selectors.EVENT_WRITE:
                        self._write(sock)

    def _update_interest(self) -> None:
        with self._lock:
            items = list(self._clients.items())
        for sock, buf in items:
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if buf else 0)
            try:
                self._selector.modify(sock, events)
            except (KeyError, ValueError, OSError):
                pass

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._clients[sock] = bytearray()
        self._selector.register(sock, selectors.EVENT_READ)
        self.connections += 1
        log.info("%s: client %s:%s connected", self.name, addr[0], addr[1])

    def _drop(self, sock: socket.socket, why: str) -> None:
        with self._lock:
            self._clients.pop(sock, None)
        try:
            self._selector.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
        log.info("%s: client gone (%s)", self.name, why)

    def _read(self, sock: socket.socket) -> None:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(sock, str(exc))
            return
        if not data:
            self._drop(sock, "closed by the client")
            return
        self.bytes_received += len(data)
        with self._lock:
            if len(self._received) >= MAX_RECEIVED_CHUNKS:
                self._received.popleft()
                self.dropped_received += 1
            self._received.append((time.monotonic(), data))

    def _write(self, sock: socket.socket) -> None:
        with self._lock:
            buf = self._clients.get(sock)
            if buf is None:
                return
            if len(buf) > MAX_PENDING_BYTES:
                self.dropped_clients += 1
                overflow = True
            else:
                overflow = False
                chunk = bytes(buf)
        if overflow:
            self._drop(sock, f"not reading: more than {MAX_PENDING_BYTES} bytes pending")
            return
        try:
            sent = sock.send(chunk)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(sock, str(exc))
            return
        self.bytes_sent += sent
        with self._lock:
            buf = self._clients.get(sock)
            if buf is not None:
                del buf[:sent]

    def counters(self) -> dict:
        return {
            "port": self.port,
            "clients": self.clients,
            "connections": self.connections,
            "bytes_sent": self.bytes_sent,
            "bytes_received": self.bytes_received,
            "dropped_clients": self.dropped_clients,
        }
