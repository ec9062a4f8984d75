"""The console's pushes, read by a plain WebSocket client beside the live lab of conftest.py:
their rate (at least 10 Hz, and at each box pose), how long a box pose takes from the
bus to a page (the test's own subscriber on the bus beside it), and that a page that stops
reading, a 10 MB body and a burst of requests leave every other page served on time — and the
lab's run unharmed: no robot stopped on a stale command, no controller stop on a stale input,
command ages as the radio reports them."""

from __future__ import annotations

import http.client
import json
import os
import socket
import ssl
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from schemas.messages import ControlStatus, Pose2D, RadioFrame, ServiceStatus


class LabWatch:
    """What would show a console hurting the run: the radio's stale stops and command ages, the
    controller's stops on a stale input."""

    def __init__(self, node) -> None:
        self.lock = threading.Lock()
        self.stale: list[str] = []
        self.ages: list[float] = []
        node.subscribe("radio/*/sent", RadioFrame, self.on_frame)
        node.subscribe("control/status", ControlStatus, self.on_status)

    def on_frame(self, msg: RadioFrame, key: str) -> None:
        with self.lock:
            if msg.reason == "stale":
                self.stale.append(f"{key}: a stop on a stale command")
            if msg.cmd_age_s is not None:  # a fresh command, or the one in force repeated (keepalive)
                self.ages.append(msg.cmd_age_s)

    def on_status(self, msg: ControlStatus, _key: str) -> None:
        if "stale" in msg.reason:
            with self.lock:
                self.stale.append(f"controller: {msg.reason}")


@pytest.fixture(scope="module")
def watch(live) -> LabWatch:
    return LabWatch(live.node)


def open_page(live, **kwargs):
    url = live.url.replace("https://", "wss://") + "/ws"
    return connect(url, ssl=live.ssl_context(), open_timeout=10, max_size=None, **kwargs)


def read_pushes(ws, seconds: float) -> list[tuple[float, dict]]:
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            raw = ws.recv(timeout=left)
        except TimeoutError:
            break
        msg = json.loads(raw)
        if msg.get("type") == "frame":
            out.append((time.time(), msg))
    return out


def cpu_s(pid: int) -> float:
    """A process's CPU time so far (user + system), seconds."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def push_rate(pushes: list[tuple[float, dict]]) -> float:
    return (len(pushes) - 1) / (pushes[-1][0] - pushes[0][0])


def test_pages_get_at_least_10_pushes_a_second_and_each_box_pose_at_once(live, watch):
    poses: dict[tuple[float, float], float] = {}
    lock = threading.Lock()

    def on_pose(msg: Pose2D, _key: str) -> None:
        with lock:
            poses.setdefault((round(msg.x_m, 3), round(msg.y_m, 3)), time.time())

    live.node.subscribe("pose/box", Pose2D, on_pose)
    with open_page(live) as ws, open_page(live) as other:  # two pages open, as the CPU figure has it
        hello = json.loads(ws.recv(timeout=5))
        assert hello["type"] == "hello" and hello["push_hz"] == 10.0 and "crosstrack_m" in hello["series"]
        reader = threading.Thread(target=read_pushes, args=(other, 5.0))
        reader.start()
        cpu_before, wall_before = cpu_s(live.console.pid), time.monotonic()
        pushes = read_pushes(ws, 5.0)
        cpu = (cpu_s(live.console.pid) - cpu_before) / (time.monotonic() - wall_before)
        reader.join()
    rate = push_rate(pushes)
    gaps = np.diff([t for t, _ in pushes])
    latencies = []
    with lock:
        for at, msg in pushes:
            box = msg["map"]["bodies"].get("box")
            seen = poses.get((box["x"], box["y"])) if box else None
            if seen is not None:
                latencies.append(at - seen)
    lat = np.array(sorted(set(latencies)))
    print(f"\nconsole CPU {cpu * 100:.0f} % of a core with two pages open;"
          f" pushes {rate:.1f} Hz (gap p50 {np.median(gaps) * 1000:.0f} ms, max {gaps.max() * 1000:.0f} ms); "
          f"bus to page, box pose: p50 {np.median(lat) * 1000:.0f} ms, p99 {np.percentile(lat, 99) * 1000:.0f} ms, n {len(lat)}")
    assert rate >= 10.0
    assert pushes[0][1]["charts"]["reset"] and not pushes[-1][1]["charts"]["reset"]  # the window first, then what is new
    assert len(lat) > 20 and np.percentile(lat, 50) <= 0.1
    with pytest.raises(InvalidStatus, match="403"):  # another site's page may not read the lab through a visitor
        open_page(live, origin="https://elsewhere.example")


def console_status(live) -> dict:
    (_key, status), = live.node.get("service/console/status", ServiceStatus, timeout=3.0)
    return status.detail


def test_a_page_that_never_reads_is_cut_off_and_others_are_served_meanwhile(live):
    before = console_status(live)["pages_cut_off"]
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connecting: the window it offers stays small
    sock.connect(("127.0.0.1", int(live.url.rsplit(":", 1)[1])))
    with open_page(live, sock=sock, server_hostname="127.0.0.1", max_queue=1, close_timeout=1) as stalled:
        try:
            with open_page(live) as ws:
                pushes = read_pushes(ws, 14.0)  # beyond the console's 10 s send timeout
            gap = max(np.diff([t for t, _ in pushes]))
            print(f"\nbeside a page that never reads: pushes {push_rate(pushes):.1f} Hz, longest gap {gap * 1000:.0f} ms")
            assert push_rate(pushes) >= 10.0
            assert gap < 2.0  # a loaded machine (load average 12 on 2 cores) has stalled a process ~1 s here
            deadline = time.monotonic() + 30
            while console_status(live)["pages_cut_off"] == before and time.monotonic() < deadline:
                time.sleep(0.5)
            assert console_status(live)["pages_cut_off"] > before
        finally:
            # its reader thread waits for a queue nobody drains: end the connection under it, or
            # closing the client would wait for that thread forever
            try:
                stalled.socket.shutdown(socket.SHUT_RDWR)
            except OSError:  # the console cut it off first
                pass


def post(live, path: str, body: bytes, timeout: float = 10.0) -> tuple[int, bytes]:
    request = urllib.request.Request(live.url + path, data=body, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, context=live.ssl_context(), timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_a_huge_body_and_a_burst_of_requests_leave_pages_and_the_lab_unharmed(live, watch):
    started = time.monotonic()
    try:
        status, _ = post(live, "/api/login", b"{" + b" " * 10_000_000 + b"}")
        assert status == 413
    except (ConnectionError, urllib.error.URLError, ssl.SSLError):
        pass  # the console may close the connection on the body it refuses, before the client finished sending
    assert time.monotonic() - started < 10
    statuses = []
    burst_s = []

    def burst() -> None:
        """One client on one connection, as fast as it is answered: a release it may not do."""
        host, port = live.url.removeprefix("https://").split(":")
        conn = http.client.HTTPSConnection(host, int(port), context=live.ssl_context(), timeout=10)
        t0 = time.monotonic()
        for _ in range(1000):
            conn.request("POST", "/api/release", body=b"{}", headers={"Content-Type": "application/json"})
            response = conn.getresponse()
            response.read()
            statuses.append(response.status)
        burst_s.append(time.monotonic() - t0)
        conn.close()

    with open_page(live) as ws:
        threads = [threading.Thread(target=burst)]
        for t in threads:
            t.start()
        pushes = read_pushes(ws, 3.0)
        for t in threads:
            t.join(60)
    assert len(statuses) == 1000 and set(statuses) == {401}  # not logged in: every one refused
    print(f"\n1000 refused releases on one connection in {burst_s[0]:.1f} s ({1000 / burst_s[0]:.0f} a second)")
    assert push_rate(pushes) >= 10.0
    with watch.lock:
        stale, ages = list(watch.stale), np.array(watch.ages)
    print(f"\nthe lab meanwhile: {len(ages)} frames of a command, its age p99 {np.percentile(ages, 99) * 1000:.1f} ms, "
          f"{len(stale)} stale stops")
    assert len(ages) > 100 and not stale, stale[:5]
    # a quiet run's p99 is one keepalive period (0.1 s, tests/load/live.py): the commands kept coming
    assert np.percentile(ages, 99) < 0.25
    assert post(live, "/api/estop", b"{}", timeout=5)[0] == 200  # and anyone may still stop the robots
