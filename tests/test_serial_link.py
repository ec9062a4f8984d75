"""services.serial_link: the pure line framer against hand-made byte streams, and the link
against real pyserial URLs (the device stand-in for socket://, loop://, real ptys behind a
by-id style link): lines arrive, an overlong line is dropped, a vanished socket is reopened
with backoff, a device plugged in late or back under another name is found by itself."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from services.serial_link import Backoff, LineFramer, SerialLink
from tests.support.device import DeviceStandIn


def test_framer_splits_lines_across_chunks_and_strips_cr():
    framer = LineFramer(16)
    assert framer.feed(b"ab") == []
    assert framer.feed(b"c\r\nde\nf") == [b"abc", b"de"]
    assert framer.feed(b"g\n") == [b"fg"]
    assert framer.overlong == 0 and framer.pending_bytes == 0


def test_framer_drops_an_overlong_line_whole_and_keeps_its_bound():
    framer = LineFramer(8)
    assert framer.feed(b"ok\n" + b"x" * 5) == [b"ok"]
    assert framer.feed(b"y" * 100) == []
    assert framer.pending_bytes == 0  # nothing of the overlong line is kept
    for _ in range(1000):
        assert framer.feed(b"z" * 1000) == []
    assert framer.pending_bytes == 0
    assert framer.feed(b"tail\nnext\n") == [b"next"]  # the overlong line's end is dropped too
    assert framer.overlong == 1
    assert framer.feed(b"123456789\n12345678\n") == [b"12345678"]  # 9 bytes with its LF: over
    assert framer.overlong == 2


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_socket_link_reads_lines_survives_the_socket_closing_and_reports_state():
    hub = DeviceStandIn()
    stop = threading.Event()
    lines: list[bytes] = []
    states: list[bool] = []
    link = SerialLink(hub.url, max_line_bytes=32, backoff=Backoff(0.05, 0.2), name="test")
    thread = link.start_reader(stop, lines.append, lambda up, _text: states.append(up))
    try:
        hub.wait_connected(timeout_s=5)
        # pyserial's socket:// open() ends with reset_input_buffer(), which discards whatever
        # arrived meanwhile: only bytes sent after the link reports connected are promised.
        assert _wait(lambda: link.connected)
        hub.send(b"one\r\ntwo\n" + b"x" * 100 + b"\nthree\n")
        assert _wait(lambda: len(lines) == 3)
        assert lines == [b"one", b"two", b"three"] and link.framer.overlong == 1
        assert link.connected and states == [True]
        hub.drop_clients()  # the hub goes away ...
        assert _wait(lambda: states[:2] == [True, False])
        assert link.failures >= 1
        hub.wait_connected(timeout_s=5, count=2)  # ... and takes the link's next attempt: it reopened by itself
        assert _wait(lambda: link.connected)
        hub.send(b"four\n")
        assert _wait(lambda: lines[-1:] == [b"four"])
        assert states == [True, False, True] and link.opens == 2
    finally:
        stop.set()
        thread.join(3)
        hub.stop()
    assert not thread.is_alive()


def test_link_keeps_retrying_with_backoff_while_nothing_listens():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    stop = threading.Event()
    link = SerialLink(f"socket://127.0.0.1:{port}", backoff=Backoff(0.02, 0.1))
    thread = link.start_reader(stop, lambda _l: None)
    try:
        assert _wait(lambda: link.failures >= 4, 3.0)
        assert not link.connected and "cannot open" in link.last_error
    finally:
        stop.set()
        thread.join(2)
    assert not thread.is_alive()


def test_a_device_plugged_in_late_and_back_under_another_name_is_found(tmp_path):
    # what /dev/serial/by-id holds: a name that stays, linked to whichever node the adapter got
    by_id = tmp_path / "usb-FTDI_FT231X_USB_UART_D30A1B2C-if00-port0"
    stop = threading.Event()
    lines: list[bytes] = []
    states: list[bool] = []
    link = SerialLink(str(by_id), backoff=Backoff(0.05, 0.2), name="late")
    thread = link.start_reader(stop, lines.append, lambda up, _text: states.append(up))
    ptys: list[int] = []
    try:
        assert _wait(lambda: link.failures >= 2)  # not plugged in: the service is up, retrying
        master, node = os.openpty()
        ptys += [master, node]
        by_id.symlink_to(os.ttyname(node))
        assert _wait(lambda: link.connected)
        os.write(master, b"one\n")
        assert _wait(lambda: lines == [b"one"])
        for fd in ptys:  # unplugged: the node goes ...
            os.close(fd)
        ptys.clear()
        by_id.unlink()
        assert _wait(lambda: states[-1:] == [False])
        master, node = os.openpty()  # ... and the adapter comes back as another one
        ptys += [master, node]
        by_id.symlink_to(os.ttyname(node))
        assert _wait(lambda: link.connected and link.opens == 2, 5.0)
        os.write(master, b"two\n")
        assert _wait(lambda: lines[-1:] == [b"two"])
        assert states == [True, False, True]
    finally:
        stop.set()
        thread.join(3)
        for fd in ptys:
            os.close(fd)
    assert not thread.is_alive()


def test_loop_url_echoes_written_bytes_as_lines():
    stop = threading.Event()
    lines: list[bytes] = []
    link = SerialLink("loop://", name="loop")
    thread = link.start_reader(stop, lines.append)
    try:
        assert _wait(lambda: link.connected)
        assert link.write(b"hello\nwor")
        assert link.write(b"ld\n")
        assert _wait(lambda: lines == [b"hello", b"world"])
    finally:
        stop.set()
        thread.join(2)
    assert not link.write(b"after close\n") and link.writes_failed == 1


def test_bad_url_is_a_failed_open_not_an_exception():
    stop = threading.Event()
    link = SerialLink("nosuchscheme://x", backoff=Backoff(0.01, 0.02))
    thread = link.start_reader(stop, lambda _l: None)
    try:
        assert _wait(lambda: link.failures >= 2, 2.0)
        assert not link.connected
    finally:
        stop.set()
        thread.join(2)


@pytest.mark.parametrize("size", [1, 7, 4096])
def test_framer_chunking_does_not_change_the_lines(size):
    stream = b"".join(f"T,line{i}\r\n".encode() for i in range(200))
    framer = LineFramer(64)
    out = []
    for i in range(0, len(stream), size):
        out += framer.feed(stream[i : i + size])
    assert out == [f"T,line{i}".encode() for i in range(200)]
