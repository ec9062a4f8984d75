"""The recorder as a process on a real router: sessions over lab/recorder/control, the files it
leaves after SIGTERM and after kill -9, loss in its status and metadata, the history queryable,
the path asked from the controller's queryable when a session starts, and the Foxglove scene in
the file: valid against Foxglove's schemas and the very scene the bridge shows."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path as Pathlib

import jsonschema
import pytest
import zenoh

from ops.replay import Selection
from schemas import codec, topics
from schemas.messages import (
    ControlParams,
    ControlStatus,
    Force,
    History,
    Path,
    Pose2D,
    RecorderControl,
    RecorderSessions,
    ServiceStatus,
    TagFix,
)
from services.bus import QueryError
from services.bus.qos import Qos
from services.foxglove.bridge import Bridge
from services.recordings import open_recording
from tests.support.poll import wait_for

FOXGLOVE_SCHEMAS = {p.stem: jsonschema.Draft202012Validator(json.loads(p.read_text())) for p in [
    *(Pathlib(__file__).parents[1] / "data" / "foxglove").glob("*.json"),
    *(Pathlib(__file__).parents[1] / "foxglove" / "data").glob("*.json")]}


def _pose(body: str = "box", x: float = 0.0) -> Pose2D:
    return Pose2D(t=time.time(), body=body, x_m=x, y_m=-5.0, theta_rad=0.1, vx_m_s=0.2, vy_m_s=0.0,
                  omega_rad_s=0.0, cov=[0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.001], stale=False)


def _control(client, action: str, name: str | None = None) -> dict:
    answers = client.get("recorder/control", RecorderSessions, timeout=3,
                         payload=RecorderControl(t=time.time(), action=action, name=name, source="pytest"))
    assert len(answers) == 1
    return answers[0][1].sessions[0]


def _status(client) -> ServiceStatus:
    return client.get("service/recorder/status", ServiceStatus)[0][1]


@pytest.fixture
def recorder(lab, tmp_path):
    child = lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path), "RECORDER_FLUSH_S": "0.25"})
    client = lab.client()
    wait_ready(client)
    return child, client, tmp_path


# The tests' bursts come faster than any live rate: lossless, so that every count is exact
# (a pose key's own QoS sheds under load, services/bus/qos.py).
LOSSLESS = Qos("block", "data", express=False)


@pytest.fixture
def poses(lab):
    """A client with uwb's identity, the only one that may publish poses."""
    return lab.client("poses", who="uwb")


def wait_ready(client, timeout: float = 10.0) -> None:
    """The liveliness token comes with the node, a moment before the recorder has declared its
    subscribers and queryables; its status shows `recording` once it has."""
    def ready():
        try:
            answers = client.get("service/recorder/status", ServiceStatus, timeout=1.0)
        except QueryError:
            return False
        return bool(answers) and "recording" in answers[0][1].detail
    wait_for(ready, timeout, "the recorder to finish starting")


def test_a_session_over_the_bus_records_every_message(recorder, poses):
    _child, client, tmp_path = recorder
    started = _control(client, "start", "bus-run")
    assert started["state"] == "recording" and started["files"] == [str(tmp_path / "bus-run.mcap")]
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for i in range(60):
        pub.put(_pose(x=0.01 * i))
        time.sleep(0.002)
    wait_for(lambda: _status(client).detail["session_messages"] >= 60, what="60 messages recorded")
    stopped = _control(client, "stop")
    assert stopped["state"] == "finished" and stopped["messages"] == 60 and stopped["lost"] == 0
    listed = client.get("recorder/sessions", RecorderSessions)[0][1]
    assert not listed.recording and listed.sessions[0]["name"] == "bus-run"
    rec = open_recording(tmp_path / "bus-run.mcap")
    assert rec.finished
    poses = [m for m in rec.messages() if m.channel.topic == "lab/pose/box"]
    assert [m.sequence for m in poses] == list(range(60))
    assert [json.loads(m.data)["x_m"] for m in poses] == pytest.approx([0.01 * i for i in range(60)])


def test_control_errors_are_answered_not_swallowed(recorder):
    _child, client, _ = recorder
    with pytest.raises(QueryError, match="not recording"):
        _control(client, "stop")
    with pytest.raises(QueryError, match="name: 'no/slashes' does not match"):
        _control(client, "start", "no/slashes")
    with pytest.raises(QueryError, match="RecorderControl"):
        client.get("recorder/control", RecorderSessions, payload=_pose())
    idle = client.get("recorder/control", RecorderSessions)[0][1]  # no payload: the current session
    assert idle.recording is False and idle.sessions == []


def test_a_put_on_the_control_key_starts_and_stops_too(recorder):
    _child, client, tmp_path = recorder
    client.put("recorder/control", RecorderControl(t=time.time(), action="start", name="by-put"))
    wait_for(lambda: _status(client).detail["recording"] == "by-put", what="the session to start")
    client.put("recorder/control", RecorderControl(t=time.time(), action="stop"))
    wait_for(lambda: _status(client).detail["recording"] is None, what="the session to stop")
    assert open_recording(tmp_path / "by-put.mcap").finished


def test_sigterm_finalizes_the_file_within_two_seconds(recorder, poses):
    child, client, tmp_path = recorder
    _control(client, "start", "term")
    pub = poses.publisher("pose/robot1", Pose2D, qos=LOSSLESS)
    for _ in range(30):
        pub.put(_pose("robot1"))
    wait_for(lambda: _status(client).detail["session_messages"] >= 30, what="30 messages recorded")
    t0 = time.monotonic()
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(5) == 0
    assert time.monotonic() - t0 < 2.0
    child.expected_exit = True
    rec = open_recording(tmp_path / "term.mcap")
    assert rec.finished and rec.end["reason"] == "shutdown"
    assert sum(1 for m in rec.messages() if m.channel.topic == "lab/pose/robot1") == 30


def test_autostart_records_from_the_start_and_finalizes_on_sigterm(lab, tmp_path, poses):
    child = lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path), "RECORDER_AUTOSTART": "auto-run"})
    client = lab.client()
    wait_ready(client)
    assert _status(client).detail["recording"] == "auto-run"
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for i in range(10):
        pub.put(_pose(x=i))
    wait_for(lambda: _status(client).detail["session_messages"] >= 10, what="10 messages recorded")
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(5) == 0
    child.expected_exit = True
    rec = open_recording(tmp_path / "auto-run.mcap")
    assert rec.finished and rec.session["source"] == "RECORDER_AUTOSTART"
    assert [json.loads(m.data)["x_m"] for m in rec.messages() if m.channel.topic == "lab/pose/box"] == list(range(10))


def test_kill_9_leaves_everything_before_the_last_flush_readable(recorder, poses):
    child, client, tmp_path = recorder
    _control(client, "start", "killed")
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for i in range(100):
        pub.put(_pose(x=i))
    wait_for(lambda: _status(client).detail["session_messages"] >= 100, what="100 messages recorded")
    time.sleep(1.0)  # > the flush period (0.25 s here, at most 1 s by default)
    child.proc.send_signal(signal.SIGKILL)
    child.proc.wait(5)
    child.expected_exit = True
    rec = open_recording(tmp_path / "killed.mcap")
    assert not rec.finished
    seqs = [m.sequence for m in rec.messages() if m.channel.topic == "lab/pose/box"]
    assert seqs == list(range(100))
    assert rec.problem is None or "summary" in rec.problem  # ends without the summary a finish writes


def test_sequence_gaps_show_in_status_and_session_metadata(recorder, poses):
    _child, client, tmp_path = recorder
    _control(client, "start", "lossy")
    raw = poses.session
    for seq in (0, 1, 2, 6, 7, 9):  # 3, 4, 5 and 8 never sent: four lost
        raw.put("lab/pose/box", codec.encode(_pose(), seq), congestion_control=zenoh.CongestionControl.BLOCK)  # never shed
    wait_for(lambda: _status(client).detail["session_messages"] >= 6, what="6 messages recorded")
    status = _status(client)
    assert status.detail["lost"] == 4 and status.detail["gaps"] == {"pose/box": 4}
    assert status.counters["lost"] == 4
    stopped = _control(client, "stop")
    assert stopped["lost"] == 4 and stopped["gaps"] == {"pose/box": 4}
    end = open_recording(tmp_path / "lossy.mcap").end
    assert end["lost"] == 4 and end["gaps"] == {"pose/box": 4}


def test_history_answers_since_and_start_end(recorder, poses):
    _child, client, _ = recorder
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    other = poses.publisher("pose/robot2", Pose2D, qos=LOSSLESS)
    t_before = time.time()
    for i in range(20):
        pub.put(_pose(x=i))
        other.put(_pose("robot2", x=-i))
        time.sleep(0.01)
    t_mid = time.time()
    for i in range(20, 30):
        pub.put(_pose(x=i))
        time.sleep(0.01)
    wait_for(lambda: _status(client).detail["history"]["samples"] >= 50, what="history to fill")
    [(key, last30)] = client.get("history/pose/box?since=-30", History)
    assert key == "history/pose/box" and last30.key == "pose/box"
    assert [s["message"]["x_m"] for s in last30.samples] == list(range(30))
    received = [s["received_t"] for s in last30.samples]
    assert received == sorted(received) and not last30.truncated
    [(_k, early)] = client.get(f"history/pose/box?start={t_before};end={t_mid}", History)
    assert [s["message"]["x_m"] for s in early.samples] == list(range(20))
    both = dict(client.get("history/pose/*?since=-30", History))
    assert set(both) == {"history/pose/box", "history/pose/robot2"}
    assert len(both["history/pose/robot2"].samples) == 20
    with pytest.raises(QueryError, match="negative"):
        client.get("history/pose/box?since=30", History)
    with pytest.raises(QueryError, match="keeps no history"):
        client.get("history/not/recorded", History)
    # before: "internal error", and start=5 meant the Unix epoch
    with pytest.raises(QueryError, match="start='0001-01-01T00:00:00': not a time"):
        client.get("history/pose/box?start=0001-01-01T00:00:00", History)
    with pytest.raises(QueryError, match="write start=-5"):
        client.get("history/pose/box?start=5", History)


def test_a_session_asks_the_controller_for_the_path_it_holds(recorder, lab):
    """The path was put before the recorder started: the new file must still hold it."""
    _child, client, tmp_path = recorder
    held = Path(t=1.0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=True)
    lab.client("controller", who="controller").queryable("control/path", lambda _req: held)  # the controller's get, played by the test
    _control(client, "start", "with-path")
    wait_for(lambda: _status(client).detail["session_messages"] >= 1, what="the answer to be recorded")
    stopped = _control(client, "stop")
    assert stopped["messages"] >= 1
    paths = [json.loads(m.data) for m in open_recording(tmp_path / "with-path.mcap").messages()
             if m.channel.topic == "lab/control/path"]
    assert paths == [codec.to_dict(held)]


def test_a_bad_recordings_directory_leaves_the_recorder_serving_degraded(lab, tmp_path, poses):
    """Before: autostart into an unusable directory killed the recorder (and with it `lab up`)."""
    not_a_dir = tmp_path / "recordings"
    not_a_dir.write_text("a file where the directory should be")
    child = lab.start("recorder", env={"RECORDINGS_DIR": str(not_a_dir), "RECORDER_AUTOSTART": "lab"})
    client = lab.client()
    wait_ready(client)
    status = _status(client)
    assert status.health == "degraded" and "recordings directory" in status.detail["problem"]
    assert status.detail["recording"] is None
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for i in range(5):
        pub.put(_pose(x=float(i)))

    def history():
        try:
            return client.get("history/pose/box", History)[0][1].samples
        except QueryError:
            return []
    wait_for(lambda: len(history()) == 5, what="the history of 5 poses")
    assert child.proc.poll() is None  # alive
    not_a_dir.unlink()  # the directory is usable again: a start works and the problem clears
    started = _control(client, "start", "after")
    assert started["state"] == "recording"
    wait_for(lambda: _status(client).health == "ok", what="health ok again")
    assert _status(client).detail["problem"] is None
    _control(client, "stop")


def test_a_full_disk_degrades_the_recorder_and_the_session_resumes_when_there_is_room(lab, tmp_path, poses):
    """A real 1 MiB tmpfs as RECORDINGS_DIR: the session waits (health degraded, the reason in
    the status), writes again into a new part once space is freed, and what `lab record stop`
    says is what the files hold."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (not root)")
    try:
        filler = disk / "filler"
        filler.write_bytes(bytes(1_048_576 - 120_000))
        lab.start("recorder", env={"RECORDINGS_DIR": str(disk), "RECORDER_FLUSH_S": "0.1",
                                   "RECORDER_CHUNK_BYTES": "4096", "RECORDER_FOXGLOVE": "0"})
        client = lab.client()
        wait_ready(client)
        _control(client, "start", "full")
        pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
        sent = 0
        while _status(client).detail["session_state"] == "recording" and sent < 5000:
            for _ in range(100):
                pub.put(_pose(x=0.001 * sent))
                sent += 1
            time.sleep(0.15)
        status = _status(client)
        assert status.detail["session_state"] == "waiting" and status.health == "degraded"
        assert "No space left" in status.detail["problem"]
        filler.unlink()
        wait_for(lambda: _status(client).detail["session_state"] == "recording", 5.0, "writing again")
        assert _status(client).health == "ok"
        for _ in range(100):
            pub.put(_pose(x=0.001 * sent))
            sent += 1
        wait_for(lambda: _status(client).detail["session_messages"] + _status(client).detail["session_unwritten"] >= sent,
                 what="every pose accounted for")
        stopped = _control(client, "stop")
        assert stopped["state"] == "finished" and stopped["write_errors"] == 1
        assert stopped["files"] == [str(disk / "full.mcap"), str(disk / "full.part2.mcap")]
        in_files = sum(1 for f in stopped["files"] for m in open_recording(f).messages() if m.channel.topic == "lab/pose/box")
        assert in_files == stopped["messages"] and stopped["messages"] + stopped["unwritten"] == sent
        assert stopped["lost"] == 0
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)  # lazy: the recorder may hold it until teardown


def test_a_flood_of_raw_fixes_from_another_process_costs_the_recorder_no_pose(recorder, poses, lab):
    """The keys the router may shed come in on a session of their own: a raw-fix flood faster
    than the recorder can take fills only that link; the poses, on their own QoS (drop), are
    all recorded (#17 item 3)."""
    _child, client, tmp_path = recorder
    _control(client, "start", "flooded")
    flood = subprocess.Popen([sys.executable, "-m", "ops.bench.overload", "flood"], text=True,
                             env=lab.stack.child_env({"LAB_IDENTITY": "uwb"}), stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert flood.stdout.readline().strip() == "ready"
        flood.stdin.write("flood 200000 3\n")
        flood.stdin.flush()
        pub = poses.publisher("pose/box", Pose2D)
        for i in range(150):
            pub.put(_pose(x=0.01 * i))
            time.sleep(0.02)
        flooded = json.loads(flood.stdout.readline())["sent"]
    finally:
        flood.stdin.close()
        flood.wait(10)
    time.sleep(1.0)  # the last poses through the recorder's backlog of fixes
    _control(client, "stop")
    rec = open_recording(tmp_path / "flooded.mcap")
    fixes = sum(1 for m in rec.messages() if m.channel.topic == "lab/uwb/tag/FLOOD/raw")
    assert [m.sequence for m in rec.messages() if m.channel.topic == "lab/pose/box"] == list(range(150)), \
        f"{fixes} of {flooded} flooded fixes recorded"


def test_log_time_is_the_routers_timestamp_of_each_sample(recorder, poses, lab):
    """Every receiver of a put sees the same router timestamp; the file's log time is it, not
    the recorder's clock (#17 item 5)."""
    _child, client, tmp_path = recorder
    stamps: list[int] = []
    watcher = lab.client("watcher")
    sub = watcher.session.declare_subscriber(
        "lab/pose/box", lambda s: stamps.append(s.timestamp.get_time_as_ntp64().as_nanos()))
    time.sleep(0.3)  # the watcher's interest reaches the router
    _control(client, "start", "stamped")
    pub = poses.publisher("pose/box", Pose2D, qos=LOSSLESS)
    for i in range(20):
        pub.put(_pose(x=float(i)))
        time.sleep(0.005)
    wait_for(lambda: _status(client).detail["session_messages"] >= 20 and len(stamps) >= 20, what="20 poses")
    stopped = _control(client, "stop")
    sub.undeclare()
    assert stopped["arrival_logged"] == 0
    rec = open_recording(tmp_path / "stamped.mcap")
    logged = [m.log_time_ns for m in rec.messages() if m.channel.topic == "lab/pose/box"]
    assert logged == stamps and logged == sorted(logged)
    assert rec.session["log_time"] == "router-timestamp"
    lag = _status(client).detail["lag_ms"]
    assert sum(lag["counts"]) >= 20


def test_the_path_and_gains_in_force_are_in_a_file_begun_before_the_controller(lab, tmp_path):
    """`lab up`: the recorder autostarts first and the controller's gains are never put. When
    the controller comes up, the recorder asks it and writes both answers (#17 item 5)."""
    child = lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path), "RECORDER_AUTOSTART": "early"})
    client = lab.client()
    wait_ready(client)
    held_path = Path(t=1.0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=True)
    held_params = ControlParams(t=2.0, values={"lookahead_m": 0.6, "k_ct": 1.5})
    time.sleep(1.5)  # the session's own question went unanswered: no controller yet
    controller = lab.client("controller", who="controller", announce=True)  # its token, then its queryables
    controller.queryable("control/path", lambda _req: held_path)
    controller.queryable("control/params", lambda _req: held_params)

    def recorded() -> int:
        return _status(client).detail["session_messages"]
    wait_for(lambda: recorded() >= 2, 10.0, "both answers recorded")
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(5) == 0
    child.expected_exit = True
    messages = {m.channel.topic: json.loads(m.data) for m in open_recording(tmp_path / "early.mcap").messages()}
    assert messages["lab/control/path"] == codec.to_dict(held_path)
    assert messages["lab/control/params"] == codec.to_dict(held_params)


class _Collected:
    """A bridge channel that keeps what it is given (the SDK's would hand it to clients)."""

    def __init__(self) -> None:
        self.logged: list[bytes] = []

    def log(self, msg: bytes, *, log_time: int | None = None) -> None:
        self.logged.append(msg)

    def has_sinks(self) -> bool:
        return True


def test_a_recording_holds_the_scene_the_bridge_shows(recorder, poses, lab):
    """#18 item 2: the recorder draws services/scene.py into every file; each message valid
    against Foxglove's official schemas, and the bridge fed the file's bus messages at their log
    times gives the same frames, poses, log lines and scenes."""
    _child, client, tmp_path = recorder
    _control(client, "start", "scene")
    plates = lab.client("force", who="force").publisher("force/robot1", Force, qos=LOSSLESS)
    status = lab.client("controller", who="controller").publisher("control/status", ControlStatus, qos=LOSSLESS)
    box, robot1 = (poses.publisher(f"pose/{body}", Pose2D, qos=LOSSLESS) for body in ("box", "robot1"))
    fixes = poses.publisher("uwb/tag/0021F7B1/raw", TagFix, qos=LOSSLESS)
    n = 40
    for i in range(n):  # 2 s at 20 Hz
        box.put(_pose("box", 0.05 * i))
        robot1.put(_pose("robot1", 0.05 * i - 0.4))
        fixes.put(TagFix(t=time.time(), tag="0021F7B1", x_m=0.05 * i, y_m=-5.1, z_m=0.4, header="T"))
        plates.put(Force(t=time.time(), robot="robot1", force_n=2.0 * i, tare_n=0.0, stale=False))
        if i % 20 == 0:
            mode = "approaching" if i < 20 else "pushing"
            status.put(ControlStatus(t=time.time(), mode=mode, reason=f"{mode} the box", law="best", desired=None,
                                     measured=None, theta_d_rad=None, crosstrack_m=None, torque_nm=None, segment=0,
                                     force_desired_n=[0.0, 0.0], force_measured_n=[0.0, 0.0], integrators={}, overruns=0))
        time.sleep(0.05)
    wait_for(lambda: _status(client).detail["session_messages"] >= 4 * n + 2, what="every message recorded")
    stopped = _control(client, "stop")
    assert stopped["lost"] == 0

    bridge = Bridge(topics(), "lab", lambda _topic, _schema, _text: _Collected())
    recorded: dict[str, list[bytes]] = {}
    recording = open_recording(tmp_path / "scene.mcap")
    replayed = Selection("lab", None, include_commands=True)
    on_the_bus = {ch.topic for ch in recording.channels_in_summary if replayed.key_of(ch) is not None}
    assert on_the_bus == {"lab/pose/box", "lab/pose/robot1", "lab/uwb/tag/0021F7B1/raw", "lab/force/robot1",
                          "lab/control/status"} and not replayed.skipped  # `lab replay` never sends the scene
    for m in recording.messages():
        if not m.channel.derived:
            bridge.on_sample(m.channel.topic[len("lab/"):], m.data, m.log_time_ns)
            continue
        FOXGLOVE_SCHEMAS[m.channel.schema_name].validate(json.loads(m.data))
        recorded.setdefault(m.channel.topic, []).append(m.data)
        if m.channel.topic == "foxglove/scene":  # drawn from what came before it, at its log time
            assert json.loads(m.data) == bridge.scene.scene_update(m.log_time_ns)
    assert 15 <= len(recorded["foxglove/scene"]) <= 21  # about 10 Hz over the 2 s
    scene = json.loads(recorded["foxglove/scene"][-1])
    assert {"box", "robot1", "robot1/plate", "tag/0021F7B1", "workspace", "geofence"} <= {e["id"] for e in scene["entities"]}
    assert [json.loads(m)["message"] for m in recorded["foxglove/log"]] == ["approaching: approaching the box",
                                                                            "pushing: pushing the box"]
    for topic in ("foxglove/pose/box", "foxglove/tf/pose/box", "foxglove/pose/robot1", "foxglove/tf/pose/robot1",
                  "foxglove/tf/robot1/plate", "foxglove/log"):
        assert len(recorded[topic]) == (2 if topic == "foxglove/log" else n), topic
        assert [json.loads(m) for m in recorded[topic]] == [json.loads(m) for m in bridge.channel(topic, "", "").logged]
