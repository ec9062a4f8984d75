"""The bus layer through a real router with a real service process (tests/support/echo.py), over
plain TCP: its made-up services have no identity in the lab's access control."""

from __future__ import annotations

import json
import signal
import threading
import time

import pytest
import zenoh

from schemas import codec
from schemas.messages import Pose2D, ServiceStatus
from services.bus import QueryError
from tests.examples import EXAMPLES

pytestmark = pytest.mark.plain_tcp

POSE = next(e for e in EXAMPLES if isinstance(e, Pose2D))


def _status(client, name: str) -> ServiceStatus:
    answers = client.get(f"service/{name}/status", ServiceStatus)
    assert len(answers) == 1
    return answers[0][1]


def _collector(client, key: str):
    got: list[Pose2D] = []
    arrived = threading.Event()

    def on(msg, _key):
        got.append(msg)
        arrived.set()

    client.subscribe(key, Pose2D, on)
    return got, arrived


def test_garbage_is_counted_and_dropped_and_the_next_valid_message_arrives(lab):
    lab.start("echo", package="tests.support.echo")
    client = lab.client()
    got, arrived = _collector(client, "echo/out")
    good = json.loads(codec.encode(POSE))
    garbage = [
        b"not json at all",
        b"\xff\xfe\xfa not utf-8",
        b'{"t": NaN, "seq": 1}',
        b"[1, 2, 3]",
        json.dumps({**good, "x_m": "minus four"}).encode(),  # wrong type
        json.dumps({k: v for k, v in good.items() if k != "theta_rad"}).encode(),  # missing field
        json.dumps({**good, "cov": [0.0] * 8}).encode(),  # wrong shape
        json.dumps({**good, "body": "x" * (2 << 20)}).encode(),  # huge
        b"[" * 50_000,  # deep
    ]
    raw = client.session
    block = zenoh.CongestionControl.BLOCK  # a session put's default, DROP, may shed under load
    for payload in garbage:
        raw.put("lab/echo/in", payload, congestion_control=block)
    raw.delete("lab/echo/in", congestion_control=block)
    raw.put("lab/echo/in", codec.encode(POSE), encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=block)
    assert arrived.wait(5), "the valid message after the garbage never came back"
    assert got[0].x_m == POSE.x_m and got[0].body == POSE.body
    counters = _status(client, "echo").counters
    assert counters["rejected"] == len(garbage) + 1  # + the DELETE
    assert counters["received"] == len(garbage) + 2
    assert counters["published"] == 1 and counters["errors"] == 0
    assert "rejected a message on lab/echo/in" in lab.logs()


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda e: type(e).__name__)
def test_a_publisher_writes_the_codec_s_bytes(msg):
    """The bus layer's per-type encoder and decoder (`codec.encoder`, `codec.decoder`) against
    the codec, for every message type, with its optional fields set and unset; a NaN is refused
    as the codec does."""
    from dataclasses import fields, replace

    encode, decode = codec.encoder(type(msg)), codec.decoder(type(msg))
    unset = replace(msg, **{f.name: None for f in fields(msg) if f.default is None})
    for variant in (msg, unset):
        assert encode(variant, 12345) == codec.encode(variant, 12345)
        assert decode(encode(variant, 12345)) == codec.decode(type(msg), codec.encode(variant, 12345))
    if hasattr(msg, "t"):
        with pytest.raises(codec.MessageError):
            encode(replace(msg, t=float("nan")), 1)


def test_publisher_numbers_its_messages(lab):
    lab.start("echo", package="tests.support.echo")
    client = lab.client()
    got, _ = _collector(client, "echo/out")
    pub = client.publisher("echo/in", Pose2D)
    for _ in range(20):
        pub.put(POSE)
    deadline = time.monotonic() + 5
    while len(got) < 20 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [m.seq for m in got] == list(range(20))


def test_status_answers_health_counters_config_version_uptime(lab):
    lab.start("echo", package="tests.support.echo")
    client = lab.client()
    time.sleep(0.3)
    status = _status(client, "echo")
    assert status.service == "echo" and status.health == "ok"
    assert status.version and status.uptime_s > 0
    assert {"received", "rejected", "published", "dropped"} <= set(status.counters)
    assert status.counters["ticks"] >= 3  # the 20 Hz tick ran
    assert status.config["bus"]["connect"] == [lab.endpoint] and status.config["bus"]["prefix"] == "lab"
    assert status.detail["pid"] > 0
    assert sorted(client.alive()) == ["echo", "router"]


def test_sigterm_stops_within_two_seconds_with_status_0_and_the_token_goes(lab):
    child = lab.start("echo", package="tests.support.echo")
    client = lab.client()
    assert "echo" in client.alive()
    t0 = time.monotonic()
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(5) == 0
    assert time.monotonic() - t0 < 2.0
    child.expected_exit = True
    deadline = time.monotonic() + 2.0  # the router tells its clients once it sees the session gone
    while "echo" in client.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "echo" not in client.alive()


def test_sigint_also_stops_cleanly(lab):
    child = lab.start("echo", package="tests.support.echo")
    child.proc.send_signal(signal.SIGINT)
    assert child.proc.wait(5) == 0
    child.expected_exit = True


def test_a_service_started_before_its_router_waits_and_joins(lab_without_router):
    lab = lab_without_router
    child = lab.start("echo", package="tests.support.echo", wait=False)
    time.sleep(1.5)
    assert child.proc.poll() is None, "the service gave up instead of waiting for the router"
    lab.stack.start_router()
    lab.stack.wait_alive(["echo"], timeout_s=10)


def test_a_service_waiting_for_a_router_still_stops_on_sigterm(lab_without_router):
    child = lab_without_router.start("echo", package="tests.support.echo", wait=False)
    time.sleep(1.0)
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(3) == 0
    child.expected_exit = True


def test_query_errors_come_back_as_errors(lab):
    client = lab.client()

    def refuse(_request):
        raise QueryError("no such session")

    server = lab.client("server")
    server.queryable("thing", refuse)
    time.sleep(0.2)
    try:
        client.get("thing", Pose2D)
    except QueryError as exc:
        assert "no such session" in str(exc)
    else:
        raise AssertionError("an error reply was not raised")


def test_status_is_gathered_when_asked_and_still_answers_while_the_service_is_busy(lab):
    from services.bus import Node

    bus = lab.stack.client_settings()
    with Node("gathering", bus, handle_signals=False, connect_timeout_s=5) as node:
        asked = []

        def refresh():
            asked.append(time.monotonic())
            node.detail["refreshes"] = len(asked)

        node.on_status(refresh)
        node.ready()
        client = lab.client()
        assert _status(client, "gathering").detail["refreshes"] == 1
        assert _status(client, "gathering").detail["refreshes"] == 2
        with node.lock:  # a handler that hangs
            t0 = time.monotonic()
            busy = _status(client, "gathering")
            waited = time.monotonic() - t0
        assert busy.detail["refreshes"] == 2 and "busy" in busy.detail["status_refresh"]
        assert 0.4 < waited < 1.9
        assert "status_refresh" not in _status(client, "gathering").detail


def test_deferred_work_runs_after_a_moment_or_before_the_next_input_whichever_is_first(lab, monkeypatch):
    from services.bus import Node
    from services.bus import node as node_module
    from services.bus.node import DEFER_S

    bus = lab.stack.client_settings()
    client = lab.client()
    order: list[str] = []
    with Node("deferring", bus, handle_signals=False, connect_timeout_s=5) as node:
        arrived = threading.Event()

        def on_pose(_msg, _key):
            order.append("handler")
            arrived.set()

        node.subscribe("defer/in", Pose2D, on_pose)
        node.ready()
        time.sleep(0.3)
        # alone, it runs after DEFER_S
        with node.lock:
            t0 = time.monotonic()
            node.defer(lambda: order.append(f"alone {time.monotonic() - t0:.4f}"))
            assert order == []
        deadline = time.monotonic() + 2.0
        while not order and time.monotonic() < deadline:
            time.sleep(0.001)
        assert order and order[0].startswith("alone")
        assert DEFER_S * 0.9 <= float(order[0].split()[1]) < 0.5
        # an input that comes first finds it done (the timer set far off: only the input runs it)
        monkeypatch.setattr(node_module, "DEFER_S", 30.0)
        order.clear()
        with node.lock:
            node.defer(lambda: order.append("deferred"))
        client.put("defer/in", POSE)
        assert arrived.wait(2.0)
        assert order == ["deferred", "handler"]
        # and close does the rest
        order.clear()
        with node.lock:
            node.defer(lambda: order.append("at close"))
    assert order == ["at close"]
