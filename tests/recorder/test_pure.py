"""The recorder's pure parts against answers worked out by hand: sequence gaps, the history
ring and its selector, session names and rotation (the Foxglove scene it writes is
services/scene.py's: tests/foxglove/test_scene.py)."""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from pathlib import Path

import pytest

from schemas import codec
from schemas.messages import History
from services.recorder.gaps import SequenceGaps
from services.recorder.history import (
    RING_OVERHEAD_BYTES,
    SAMPLE_OVERHEAD_BYTES,
    HistoryBuffer,
    Window,
    WindowError,
    history_reply,
    parse_window,
)
from services.recorder.naming import Rotation, check_name, part_file, unique_name

DATA = Path(__file__).resolve().parent.parent / "data"


# --- sequence gaps ---------------------------------------------------------------------------


def test_gaps_count_missing_messages_per_key():
    g = SequenceGaps()
    for seq in (7, 8, 9, 12, 13, 20):  # joined at 7: nothing before counts; 10, 11 and 14-19 lost
        g.observe("pose/box", seq)
    for seq in range(5):
        g.observe("pose/robot1", seq)
    assert g.lost_by_key() == {"pose/box": 8}
    assert g.total_lost == 8
    assert g.keys["pose/robot1"].received == 5 and g.keys["pose/robot1"].lost == 0


def test_gaps_restart_and_duplicate_are_told_apart_from_loss():
    g = SequenceGaps()
    assert [g.observe("cmd/robot1", s) for s in (100, 101, 2, 3, 3, 4)] == [0, 0, 2, 0, 0, 0]
    # restarted publisher: 0 and 1 of its new count never arrived
    s = g.summary()
    assert s["lost"] == 2 and s["restarts"] == {"cmd/robot1": 1} and s["duplicates"] == {"cmd/robot1": 1}


def _account(events) -> dict:
    g = SequenceGaps()
    for key, seq, publisher in events:
        g.observe(key, seq, publisher)
    return g.summary()


def test_a_reordered_message_is_late_not_lost():
    # ...9, 11, 10, 12...: the per-key count before said 12 lost and a restart
    s = _account([("pose/box", seq, "uwb") for seq in (*range(10), 11, 10, *range(12, 20))])
    assert s["lost"] == 0 and s["late"] == {"pose/box": 1} and s["restarts"] == {} and s["duplicates"] == {}


def test_a_message_that_never_comes_stays_lost_beside_a_late_one():
    s = _account([("pose/box", seq, "uwb") for seq in (0, 1, 4, 2, 5, 6)])  # 2 late, 3 never came
    assert s["lost"] == 1 and s["late"] == {"pose/box": 1}


def test_two_publishers_on_one_key_lose_nothing():
    # 1,000 messages each, interleaved, one counting from 0 and one from 5,000: before, 5,498,500 lost
    events = [e for i in range(1000) for e in (("pose/box", i, "a"), ("pose/box", 5000 + i, "b"))]
    s = _account(events)
    assert s["lost"] == 0 and s["restarts"] == {} and s["publishers"] == {"pose/box": 2}


def test_a_replay_beside_the_live_stream_is_a_stream_of_its_own():
    # live at seq 40,000.. and a replay of seq 0.. at half its rate: before, 40,999,000 lost
    events = []
    for i in range(2000):
        events.append(("pose/box", 40_000 + i, "live"))
        if i % 2 == 0:
            events.append(("pose/box", i // 2, "replay"))
    s = _account(events)
    assert s["lost"] == 0 and s["duplicates"] == {} and s["publishers"] == {"pose/box": 2}


def test_a_restart_at_zero_from_the_same_publisher_is_a_restart_not_a_loss():
    s = _account([("pose/box", seq, "uwb") for seq in (*range(50), *range(10))])
    assert s["lost"] == 0 and s["restarts"] == {"pose/box": 1} and s["duplicates"] == {}
    # back below the reorder window: a restart too, and 0-2 of the new count were lost
    s = _account([("pose/box", seq, "uwb") for seq in (*range(5000), *range(3, 10))])
    assert s["lost"] == 3 and s["restarts"] == {"pose/box": 1}


def test_samples_without_a_publisher_id_share_one_stream():
    assert _account([("pose/box", s, None) for s in (0, 1, 3, 2, 4)])["lost"] == 0


def test_a_jump_far_beyond_the_reorder_window_keeps_memory_bounded():
    g = SequenceGaps(window=100)
    for seq in (0, 1_000_000, 999_950, 1):  # 999,950 is within the window: late; 1 is a restart
        g.observe("pose/box", seq, "uwb")
    stream = g.keys["pose/box"].streams["uwb"]
    assert g.total_lost == 999_999 - 1 + 1 and g.keys["pose/box"].late == 1 and g.keys["pose/box"].restarts == 1
    assert len(stream.missing) <= 200


def test_rejects_are_counted_per_key_apart_from_loss():
    g = SequenceGaps()
    for seq in (0, 1, 2):
        g.observe("pose/box", seq, "uwb")
    g.reject("pose/box")
    g.reject("pose/box")
    g.reject("force/robot1")
    s = g.summary()
    assert s["lost"] == 0 and s["rejected"] == {"force/robot1": 1, "pose/box": 2} and g.total_rejected == 3


# --- history ---------------------------------------------------------------------------------


def test_history_keeps_order_and_answers_windows():
    h = HistoryBuffer(max_age_s=60, max_bytes_per_key=1_000_000)
    for i in range(10):
        h.add("pose/box", 100.0 + i, b'{"i":%d}' % i)
    got = h.window("pose/box", Window(103.0, 106.0))
    assert [t for t, _ in got] == [103.0, 104.0, 105.0]  # start inclusive, end exclusive
    assert h.window("pose/nothing", Window(0, 1e12)) == []
    assert h.oldest_t("pose/box") == 100.0


def test_history_is_bounded_in_bytes_and_in_age():
    payload = b"x" * 80
    per_sample = len(payload) + SAMPLE_OVERHEAD_BYTES
    h = HistoryBuffer(max_age_s=10, max_bytes_per_key=per_sample * 5)
    for i in range(12):
        h.add("k", float(i), payload)
    assert [t for t, _ in h.window("k", Window(-math.inf, math.inf))] == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert h.stats()["bytes"] == per_sample * 5 + RING_OVERHEAD_BYTES and h.evicted == 7
    h.expire(now=19.5)  # older than 9.5 goes
    assert [t for t, _ in h.window("k", Window(-math.inf, math.inf))] == [10.0, 11.0]
    h.expire(now=100.0)
    assert h.keys() == [] and h.stats()["samples"] == 0


def test_history_selector_parsing():
    now = 1_797_000_000.0
    assert parse_window({"since": "-30"}, now) == Window(now - 30, math.inf)
    assert parse_window({"start": "1796999900", "end": "1796999950"}, now) == Window(now - 100, now - 50)
    assert parse_window({"start": "-20", "end": "-10"}, now) == Window(now - 20, now - 10)
    assert parse_window({}, now) == Window(-math.inf, math.inf)
    assert parse_window({"start": "2026-12-12T05:20:00+00:00"}, now).start_t == \
        datetime(2026, 12, 12, 5, 20, tzinfo=timezone.utc).timestamp()
    assert parse_window({"_time": "whatever", "since": "-1"}, now).start_t == now - 1  # zenoh's own
    for bad, text in [({"since": "30"}, "negative"), ({"since": "abc"}, "negative"), ({"start": "yesterday"}, "ISO"),
                      ({"start": "1797000010", "end": "1797000005"}, "before start"), ({"limit": "3"}, "unknown parameter"),
                      ({"since": "-5", "start": "1"}, "not both"), ({"end": "nan"}, "finite"),
                      # before: "internal error", and the Unix epoch
                      ({"start": "0001-01-01T00:00:00"}, "not a time"), ({"start": "5"}, "write start=-5"),
                      ({"end": "0"}, "before 2001"), ({"start": ""}, "not a time"), ({"start": "1e400"}, "finite")]:
        with pytest.raises(WindowError, match=text):
            parse_window(bad, now)


def test_history_has_an_overall_bound_and_the_largest_key_pays():
    per_sample = 100 + SAMPLE_OVERHEAD_BYTES
    h = HistoryBuffer(max_age_s=60, max_bytes_per_key=1_000_000, max_total_bytes=2 * RING_OVERHEAD_BYTES + 30 * per_sample)
    for i in range(5):
        h.add("force/robot1", float(i), b"q" * 100)  # a quiet key
    for i in range(100):
        h.add("uwb/tag/flood/raw", float(i), b"f" * 100)  # a flood
    assert h.stats()["bytes"] <= h.max_total_bytes
    assert len(h.window("force/robot1", Window(0, 1e9))) == 5  # untouched
    flood = h.window("uwb/tag/flood/raw", Window(0, 1e9))
    assert len(flood) == 25 and flood[0][0] == 75.0  # the newest 25, oldest dropped first
    assert h.evicted == 75


def test_history_reply_is_a_valid_message_and_is_cut_to_its_budget():
    samples = [(100.0 + i, json.dumps({"t": 100.0 + i, "seq": i, "pad": "y" * 100}).encode()) for i in range(50)]
    encoded = history_reply("pose/box", samples, Window(-math.inf, math.inf), now=200.0, buffered_from_t=100.0,
                            budget_bytes=1500)
    reply = codec.decode(History, encoded)  # valid against its schema
    assert reply.truncated and 5 <= len(reply.samples) < 50
    assert reply.next_start_t == samples[len(reply.samples)][0]
    assert [s["message"]["seq"] for s in reply.samples] == list(range(len(reply.samples)))
    assert reply.start_t == 100.0 and reply.end_t == 200.0
    assert [s["received_t"] for s in reply.samples] == [t for t, _p in samples[:len(reply.samples)]]
    whole = codec.decode(History, history_reply("pose/box", samples, Window(90.0, 300.0), now=200.0, buffered_from_t=100.0))
    assert not whole.truncated and len(whole.samples) == 50 and whole.next_start_t is None
    assert whole.start_t == 90.0 and whole.end_t == 300.0
    assert [s["message"] for s in whole.samples] == [json.loads(p) for _t, p in samples]  # byte for byte, as recorded
    empty = codec.decode(History, history_reply("pose/box", [], Window(90.0, 300.0), now=200.0, buffered_from_t=None))
    assert empty.samples == [] and not empty.truncated and empty.buffered_from_t is None


# --- names and rotation ----------------------------------------------------------------------


def test_session_names_parts_and_collisions():
    assert part_file("run1", 1) == "run1.mcap" and part_file("run1", 3) == "run1.part3.mcap"
    assert unique_name("run1", set()) == "run1"
    assert unique_name("run1", {"run1.mcap", "run1_2.mcap"}) == "run1_3"
    assert check_name("exp-1_line.a") == "exp-1_line.a"
    for bad in ("", "-x", "a b", "../etc", "x" * 65, "run.mcap", "a/b"):
        with pytest.raises(ValueError):
            check_name(bad)


def test_rotation_by_size_or_age():
    r = Rotation(max_bytes=1000, max_s=60)
    assert not r.due(999, 59.9)
    assert r.due(1000, 0) and r.due(0, 60)
    assert not Rotation(0, 0).due(10**12, 1e9)
