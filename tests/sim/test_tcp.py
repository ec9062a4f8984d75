"""services.sim.tcp.DeviceServer with plain sockets as its clients: what the simulator
broadcasts reaches every client, what clients send is collected in order with arrival times
(and bounded), `send` writes at once and returns only when everything is out, `drop_clients`
closes the connections but keeps listening, and the waits time out with a sentence."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from services.sim.tcp import MAX_PENDING_BYTES, DeviceServer


@pytest.fixture
def server():
    s = DeviceServer("test")
    yield s
    s.stop()


def connect(server: DeviceServer) -> socket.socket:
    return socket.create_connection((server.host, server.port), timeout=5)


def read_exactly(sock: socket.socket, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = sock.recv(min(65536, n - len(out)))
        if not chunk:
            break
        out += chunk
    return bytes(out)


def test_broadcast_reaches_every_client_and_what_they_send_is_collected_in_order(server):
    assert server.url == f"socket://127.0.0.1:{server.port}"
    a, b = connect(server), connect(server)
    try:
        server.wait_connected(count=2)
        assert server.clients == 2
        server.broadcast(b"fix 1\n")
        assert read_exactly(a, 6) == b"fix 1\n" and read_exactly(b, 6) == b"fix 1\n"
        t0 = time.monotonic()
        a.sendall(b"frame")
        chunks = server.wait(lambda: server.take_received_timed(), 5)
        assert [c for _t, c in chunks] == [b"frame"] and t0 <= chunks[0][0] <= time.monotonic()
        assert server.take_received() == []  # taken once
    finally:
        a.close()
        b.close()


def test_uncollected_chunks_are_bounded_oldest_first():
    server = DeviceServer("bounded", max_received_chunks=2)
    sock = connect(server)
    try:
        server.wait_connected()
        for i in range(3):
            sock.sendall(b"%d" % i)
            server.wait(lambda: server.bytes_received == i + 1, 5)
        assert server.take_received() == [b"1", b"2"] and server.dropped_received == 1
    finally:
        sock.close()
        server.stop()


def test_send_writes_now_and_returns_when_a_slow_reader_has_everything(server):
    sock = connect(server)
    try:
        server.wait_connected()
        data = bytes(range(256)) * (3 * MAX_PENDING_BYTES // 256 + 7)  # more than one client buffer
        got: list[bytes] = []
        reader = threading.Thread(target=lambda: (time.sleep(0.2), got.append(read_exactly(sock, len(data)))))
        reader.start()
        t0 = time.monotonic()
        t_write = server.send(data)
        assert t0 <= t_write and server.bytes_sent == len(data)  # all out when send returns
        reader.join(5)
        assert got == [data] and server.clients == 1  # all of it, in order, client kept
    finally:
        sock.close()


def test_send_without_a_client_is_an_error():
    server = DeviceServer("nobody")
    try:
        with pytest.raises(ConnectionError, match="nobody: no client"):
            server.send(b"x")
    finally:
        server.stop()


def test_drop_clients_closes_the_connection_and_keeps_listening(server):
    first = connect(server)
    try:
        server.wait_connected()
        server.drop_clients()
        assert first.recv(10) == b"" and server.clients == 0  # EOF: the device vanished
        second = connect(server)
        server.wait_connected(count=2)
        server.send(b"back\n")
        assert read_exactly(second, 5) == b"back\n"
        second.close()
    finally:
        first.close()


def test_waits_time_out_with_a_sentence(server):
    with pytest.raises(TimeoutError, match="test: 0 of 1 connections in 0.2 s"):
        server.wait_connected(timeout_s=0.2)
    with pytest.raises(TimeoutError, match="did not see what was waited for"):
        server.wait(lambda: False, 0.1)


def test_stop_twice_is_harmless():
    server = DeviceServer("twice")
    server.stop()
    server.stop()
