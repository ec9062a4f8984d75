"""TCP servers that stand in for the lab's serial devices, so the real services connect to the
simulator with a pyserial URL (``socket://127.0.0.1:5117``) exactly as they would to a
networked hub or a serial-to-TCP adapter. The service tests and the benches use the same
stand-in in front of a real service.

One `DeviceServer` per device port. Bytes the simulator sends (`broadcast`) go to every
connected client (a UWB hub or a base modem serves whoever listens); bytes a client sends (the
radio link) are queued, each chunk with the monotonic time it arrived, for the simulator to
collect with `take_received`. Each client's outgoing buffer is bounded: a client that stops
reading is disconnected and counted, never allowed to make the simulator buffer without limit.
One thread serves all sockets of a server and exits when ``stop()`` is called.

A test or a bench that times what it writes uses `send`, which writes from the calling thread
at once and returns when the bytes are out, and `wait`/`wait_connected`, which wake on every
connection, arrival and drop; `drop_clients` closes the connections as a device that vanished
would. This module knows nothing about lines or protocols.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

MAX_PENDING_BYTES = 1 << 20  # per client; a serial line would have dropped far less
MAX_RECEIVED_CHUNKS = 10_000  # bytes nobody collected are dropped beyond this

log = logging.getLogger("clusterbus.sim.tcp")

T = TypeVar("T")


class DeviceServer:
    """Listens on ``host:port`` (port 0 picks a free one; see ``port``). At most
    ``max_received_chunks`` uncollected chunks are kept (None: all, for a bench or a test
    that reads them at the end)."""

    def __init__(self, name: str, host: str = "127.0.0.1", port: int = 0, *,
                 max_received_chunks: int | None = MAX_RECEIVED_CHUNKS) -> None:
        self.name = name
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._clients: dict[socket.socket, bytearray] = {}
        self._lock = threading.Lock()
        # notified on every connection, arrival, drop and emptied client buffer; `_events`
        # counts them, so a waiter that looked without the lock misses none
        self._changed = threading.Condition(self._lock)
        self._events = 0
        self._max_received = max_received_chunks
        self._received: deque[tuple[float, bytes]] = deque()  # (monotonic arrival, bytes)
        self._stop = threading.Event()
        self._drop_all = threading.Event()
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
    def url(self) -> str:
        """The pyserial URL a service is given to reach this server."""
        return f"socket://{self.host}:{self.port}"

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

    # --- for a test or a bench ------------------------------------------------------------------

    def send(self, data: bytes, timeout_s: float = 10.0) -> float:
        """Write ``data`` to every connected client now, from this thread, and return once it is
        all out: what the socket does not take at once is left to the server thread, which this
        waits for, a client's buffer bound at a time. Returns the monotonic time just before the
        first write. Raises ConnectionError when no client is connected, TimeoutError when a
        client does not read."""
        with self._lock:
            socks = list(self._clients)
        if not socks:
            raise ConnectionError(f"{self.name}: no client connected to send to")
        t = time.monotonic()
        for start in range(0, len(data), MAX_PENDING_BYTES):
            self._send_piece(socks, data[start:start + MAX_PENDING_BYTES], timeout_s)
        return t

    def _send_piece(self, socks: list[socket.socket], data: bytes, timeout_s: float) -> None:
        queued = []
        for sock in socks:
            with self._lock:
                buf = self._clients.get(sock)
                if buf is None:  # gone meanwhile
                    continue
                if not buf:  # nothing queued before it: write at once
                    try:
                        sent = sock.send(data)
                    except BlockingIOError:
                        sent = 0
                    except OSError:
                        continue  # the server thread sees the failure and drops the client
                    self.bytes_sent += sent
                    if sent == len(data):
                        continue
                    buf += data[sent:]
                else:
                    buf += data
                queued.append(sock)
        if queued:
            self._wake()
            self.wait(lambda: not any(self._clients.get(s) for s in queued), timeout_s)

    def wait(self, predicate: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Until ``predicate()`` is truthy, looked at again after every connection, arrival and
        drop; returns its value, or raises TimeoutError."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                seen = self._events
            value = predicate()
            if value:
                return value
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.name}: the device stand-in did not see what was waited for in {timeout_s:g} s")
            with self._changed:
                self._changed.wait_for(lambda: self._events != seen, left)

    def wait_connected(self, timeout_s: float = 10.0, count: int = 1) -> None:
        """Until a client is connected and ``count`` have connected in all."""
        try:
            self.wait(lambda: self.connections >= count and self.clients > 0, timeout_s)
        except TimeoutError:
            raise TimeoutError(f"{self.name}: {self.connections} of {count} connections in {timeout_s:g} s") from None

    def drop_clients(self) -> None:
        """Close every client's connection while still listening, as a device that vanished
        and came back at once would."""
        self._drop_all.set()
        self._wake()
        self.wait(lambda: not self._drop_all.is_set(), 2.0)

    def _note_event(self) -> None:
        """Under the lock: wake the waiters."""
        self._events += 1
        self._changed.notify_all()

    def stop(self) -> None:
        if self._stop.is_set():
            return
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
            if self._drop_all.is_set():
                with self._lock:
                    socks = list(self._clients)
                for sock in socks:
                    self._drop(sock, "dropped by the stand-in")
                self._drop_all.clear()
                with self._lock:
                    self._note_event()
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
        with self._lock:
            self.connections += 1
            self._note_event()
        log.info("%s: client %s:%s connected", self.name, addr[0], addr[1])

    def _drop(self, sock: socket.socket, why: str) -> None:
        with self._lock:
            self._clients.pop(sock, None)
            self._note_event()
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
            if self._max_received is not None and len(self._received) >= self._max_received:
                self._received.popleft()
                self.dropped_received += 1
            self._received.append((time.monotonic(), data))
            self._note_event()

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
        with self._lock:
            self.bytes_sent += sent  # under the lock: `send` counts from another thread
            buf = self._clients.get(sock)
            if buf is not None:
                del buf[:sent]
                if not buf:
                    self._note_event()

    def counters(self) -> dict:
        return {
            "port": self.port,
            "clients": self.clients,
            "connections": self.connections,
            "bytes_sent": self.bytes_sent,
            "bytes_received": self.bytes_received,
            "dropped_clients": self.dropped_clients,
        }
