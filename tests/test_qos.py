"""Quality of service per key: the policy in topics.toml's [qos] table against what a late or
lost sample costs, the pure pick of a key's entry, and the QoS a sample really carries through
a real router from a Node's publishers and puts."""

from __future__ import annotations

import threading
import time
import tomllib
from importlib import resources

import pytest
import zenoh

import schemas
from schemas.messages import EStop, Pose2D, VelocityCommand
from services.bus.qos import PRIORITIES, UNLISTED, Qos, key_qos, lab_qos, parse_qos, qos_for

TABLE = lab_qos()


def rank(key: str) -> int:
    """0 is the highest priority."""
    return PRIORITIES.index(TABLE[key].priority)


# --- the lab's policy ----------------------------------------------------------------------------


def test_every_key_but_the_liveliness_tokens_has_exactly_one_entry():
    listed = {t.key for t in schemas.topics() if t.kind != "liveliness"}
    assert set(TABLE) == listed


def test_the_estop_goes_ahead_of_everything_and_is_never_shed():
    for key in ("estop", "estop/release"):  # one queue: a release never overtakes the engage it names
        assert TABLE[key] == Qos("block", "real_time", True)
    assert all(rank(k) > rank("estop") for k in TABLE if not k.startswith("estop"))


def test_commands_are_shed_rather_than_late_and_outrank_all_telemetry():
    assert TABLE["cmd/*"] == Qos("drop", "interactive_high", True)
    streams = [t.key for t in schemas.topics() if t.kind == "stream" and t.key != "cmd/*"]
    assert streams and all(rank(k) > rank("cmd/*") for k in streams)


def test_every_stream_is_shed_toward_a_slow_consumer_and_every_put_is_not():
    """A stream's next sample supersedes it (≤ 0.5 s away); a put (a path, a tare, a recording)
    comes once, so it must get through."""
    for t in schemas.topics():
        if t.kind == "stream":
            assert TABLE[t.key].congestion == "drop", t.key
        elif t.kind == "put":
            assert TABLE[t.key].congestion == "block", t.key


def test_raw_readings_yield_to_what_the_controller_reads_and_status_is_background():
    for raw in ("uwb/tag/*/raw", "force/*/raw"):
        assert rank(raw) > rank("pose/*") and rank(raw) > rank("force/*")
    assert TABLE["pose/*"].express and TABLE["force/*"].express
    for key in ("service/*/status", "recorder/sessions", "history/**"):
        assert TABLE[key].priority == "background"


# --- the pick, pure ------------------------------------------------------------------------------


def test_a_key_takes_its_most_specific_entry_and_an_unlisted_one_the_lossless_default():
    table = {"sim/truth/*": Qos("drop", "data_low", False), "sim/truth/contact/*": Qos("block", "data", True),
             "history/**": Qos("drop", "background", False)}
    assert qos_for("sim/truth/box", table) == table["sim/truth/*"]
    assert qos_for("sim/truth/contact/robot1", table) == table["sim/truth/contact/*"]
    assert qos_for("history/pose/box", table) == table["history/**"]
    assert qos_for("sim/truth/*", table) == table["sim/truth/*"]  # the pattern itself
    assert qos_for("test/anything", table) == UNLISTED == Qos("block", "data", False)
    assert key_qos("cmd/robot2") == TABLE["cmd/*"] and key_qos("uwb/tag/0021F7B1/raw") == TABLE["uwb/tag/*/raw"]


def test_zenoh_options_and_text():
    assert Qos("drop", "interactive_high", True).zenoh_options() == {
        "congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.INTERACTIVE_HIGH, "express": True}
    assert Qos("block", "real_time", True).text() == "block real_time express"
    assert Qos("drop", "background", False).text() == "drop background"


def _shipped() -> dict:
    return tomllib.loads((resources.files("schemas") / "topics.toml").read_text(encoding="utf-8"))


@pytest.mark.parametrize("change, message", [
    (lambda q: q.pop("cmd/*"), "no entry for cmd/*"),
    (lambda q: q.update({"alive/*": {"congestion": "drop", "priority": "data", "express": False}}), "'alive/*'"),
    (lambda q: q.update({"pose/x": {"congestion": "drop", "priority": "data", "express": False}}), "not a key"),
    (lambda q: q["pose/*"].update(priority="urgent"), "priority 'urgent'"),
    (lambda q: q["pose/*"].update(congestion="block_first"), "congestion 'block_first'"),
    (lambda q: q["pose/*"].update(express="yes"), "express"),
    (lambda q: q["pose/*"].pop("express"), "exactly congestion, priority and express"),
    (lambda q: q["pose/*"].update(reliable=True), "exactly congestion, priority and express"),
])
def test_a_bad_table_is_refused_naming_the_key(change, message):
    data = _shipped()
    assert parse_qos(data) == TABLE
    change(data["qos"])
    with pytest.raises(ValueError, match=message.replace("*", r"\*").replace("(", r"\(")):
        parse_qos(data)
    with pytest.raises(ValueError, match=r"no \[qos\] table"):
        parse_qos({k: v for k, v in data.items() if k != "qos"})


# --- through a real router -----------------------------------------------------------------------


def _qos_of_samples(session: zenoh.Session, key: str, n: int):
    got, done = {}, threading.Event()

    def on(sample: zenoh.Sample) -> None:
        got[str(sample.key_expr)] = (sample.congestion_control, sample.priority, sample.express)
        if len(got) >= n:
            done.set()

    return session.declare_subscriber(key, on), got, done


@pytest.mark.plain_tcp
def test_publishers_puts_and_replies_carry_their_keys_qos(lab):
    sender = lab.client("qos-sender")
    listener = lab.client("qos-listener")
    sub, got, done = _qos_of_samples(listener.session, "lab/**", 4)
    try:
        cmd = sender.publisher("cmd/robot1", VelocityCommand)
        pose = sender.publisher("pose/bench-qos", Pose2D)
        pose_not_express = sender.publisher("pose/bench-qos2", Pose2D, express=False)
        time.sleep(0.3)  # the subscriber's interest reaches the publishers
        cmd.put(VelocityCommand(t=0.0, robot="robot1", v_m_s=0.1, omega_rad_s=0.0, ttl_s=0.5))
        pose.put(Pose2D(t=0.0, body="box", x_m=0, y_m=0, theta_rad=0, vx_m_s=None, vy_m_s=None, omega_rad_s=None,
                        cov=[0.0] * 9, stale=False))
        pose_not_express.put(Pose2D(t=0.0, body="box", x_m=0, y_m=0, theta_rad=0, vx_m_s=None, vy_m_s=None,
                                    omega_rad_s=None, cov=[0.0] * 9, stale=False))
        sender.put("estop", EStop(t=0.0, engaged=True, reason="qos test", source="test"))
        assert done.wait(5.0), got
    finally:
        sub.undeclare()
    C, P = zenoh.CongestionControl, zenoh.Priority
    assert got == {"lab/cmd/robot1": (C.DROP, P.INTERACTIVE_HIGH, True), "lab/pose/bench-qos": (C.DROP, P.DATA_HIGH, True),
                   "lab/pose/bench-qos2": (C.DROP, P.DATA_HIGH, False), "lab/estop": (C.BLOCK, P.REAL_TIME, True)}




def test_lab_topics_shows_each_keys_qos():
    from ops.topics import RateMeter, topic_rows

    meters = {"pose/box": RateMeter(), "estop": RateMeter(), "test/unlisted": RateMeter()}
    rows = {r["key"]: r["qos"] for r in topic_rows(meters, 0.0)}
    assert rows == {"pose/box": "drop data_high express", "estop": "block real_time express", "test/unlisted": "block data"}
