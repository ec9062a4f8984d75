"""Loss counted per publisher through a real recorder process on a real router: two publishers
on one key, a message that fails its schema, and a `lab replay` beside the live stream — each
with the numbers the session, its end metadata and the file must show."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from schemas import codec
from schemas.messages import Pose2D
from services.recorder.core import Recorder, RecorderConfig
from services.recordings import open_recording
from tests.cli import in_process
from tests.recorder.test_service import LOSSLESS, _control, _pose, _status, poses, recorder  # noqa: F401
from tests.support.poll import wait_for


def test_two_publishers_on_one_key_lose_nothing(recorder, lab):  # noqa: F811
    _child, client, tmp_path = recorder
    first, second = lab.client("uwb-a", who="uwb"), lab.client("uwb-b", who="uwb")
    a = first.publisher("pose/box", Pose2D, qos=LOSSLESS)
    b = second.publisher("pose/box", Pose2D, qos=LOSSLESS)
    _control(client, "start", "two")
    for _ in range(300):  # a alone at first, then both interleaved: seq 299, 0, 300, 1, 301, ...
        a.put(_pose())
    for _ in range(200):
        b.put(_pose())
        a.put(_pose())
    wait_for(lambda: _status(client).detail["session_messages"] >= 700, what="700 messages recorded")
    stopped = _control(client, "stop")
    # per key, as before: 299→0, 0→300, 300→1 ... counted 200 restarts and 79,700 lost
    assert stopped["messages"] == 700 and stopped["lost"] == 0 and stopped["restarts"] == {} and stopped["gaps"] == {}
    rec = open_recording(tmp_path / "two.mcap")
    assert rec.end["lost"] == 0 and rec.end["publishers"] == {"pose/box": 2}
    channels = {}
    for m in rec.messages(lambda ch: ch.topic == "lab/pose/box"):
        channels.setdefault(m.channel.metadata["publisher"], []).append(m.sequence)
    assert sorted(len(s) for s in channels.values()) == [200, 500]
    assert all(s == list(range(len(s))) for s in channels.values())  # each publisher's count, whole, in order


def test_a_message_that_fails_its_schema_is_a_reject_not_a_loss(recorder, poses):  # noqa: F811
    _child, client, tmp_path = recorder
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    _control(client, "start", "rejects")
    for i in range(10):
        if i in (3, 7):  # the publisher counts these two but they fail the schema: no pose fields
            pub._zpub.put(json.dumps({"t": time.time(), "seq": pub._seq}).encode(),
                          source_info=zenoh.SourceInfo(pub._zpub.id, pub._seq))
            pub._seq += 1
        else:
            pub.put(_pose())
    wait_for(lambda: _status(client).detail["session_messages"] >= 8, what="8 messages recorded")
    wait_for(lambda: _status(client).counters["rejected"] >= 2, what="2 rejects")
    stopped = _control(client, "stop")
    # before: the two rejects vanished before their seq was seen: 2 lost, no reject count in the file
    assert stopped["messages"] == 8 and stopped["rejected"] == {"pose/box": 2} and stopped["lost"] == 0
    assert _status(client).detail["rejected"] == {"pose/box": 2}
    end = open_recording(tmp_path / "rejects.mcap").end
    assert end["rejected"] == {"pose/box": 2}
    assert end["lost"] == 0 and end["gaps"] == {}  # their seq arrived: counted, not lost


T0 = 1_797_000_000.0


@pytest.fixture
def old_run(tmp_path):
    """A recording of 60 box poses (seq 0-59) over 5 s, made by the recorder core."""
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path / "old"), prefix="lab")
    rec.start(T0, "old-run")
    for i in range(60):
        t = T0 + i / 12
        rec.on_message("pose/box", codec.encode(_pose(x=i * 0.1), i), int(t * 1e9))
    return rec.stop(T0 + 5).files[0]


def test_a_replay_beside_the_live_stream_is_filed_apart(recorder, poses, lab, old_run, capsys, monkeypatch):  # noqa: F811
    _child, client, tmp_path = recorder
    cli = in_process(lab, capsys, monkeypatch)
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for _ in range(40_000):  # the live stream has been up a while: its count is far from the replay's
        pub._seq += 1
    _control(client, "start", "beside")
    done = threading.Event()
    live = []

    def publish_live():
        while not done.is_set():
            live.append(pub.put(_pose()))
            time.sleep(0.01)

    thread = threading.Thread(target=publish_live)
    thread.start()
    try:
        out = cli("replay", str(old_run), "--rate", "5", "--quiet")
    finally:
        done.set()
        thread.join()
    assert out.returncode == 0, out.stderr
    wait_for(lambda: _status(client).detail["session_messages"] >= len(live), what="the live poses recorded")
    stopped = _control(client, "stop")
    # before: one sequence per key, live 40,0xx beside replayed 0-59: ~2.4 million "lost"
    assert stopped["lost"] == 0 and stopped["duplicates"] == {} and stopped["restarts"] == {}
    assert stopped["messages"] == len(live) and stopped["replayed"] == 60
    rec = open_recording(tmp_path / "beside.mcap")
    by_topic: dict[str, list[int]] = {}
    for m in rec.messages(lambda ch: not ch.derived):
        by_topic.setdefault(m.channel.topic, []).append(m.sequence)
        if m.channel.topic.startswith("replay/"):
            assert m.channel.metadata["replay"] == old_run.name
    assert by_topic["replay/lab/pose/box"] == list(range(60))
    assert by_topic["lab/pose/box"] == live
    assert rec.end["replayed"] == 60 and rec.end["replay"]["lost"] == 0 and rec.end["lost"] == 0
    # and history holds the live poses only
