"""The `lab` commands against a real router with real services: record/history with the
recorder, topics/echo/hz on live traffic, path/params/estop with the controller service, and
clear errors with a non-zero exit for each way they can fail."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path as FilePath

import pytest
import zenoh

from ops import CommandError
from ops.topics import RateMeter, classify, relative_key
from schemas import codec
from schemas.messages import ControlParams, Path, Pose2D, ServiceStatus
from services.recordings import open_recording
from tests.cli import in_process, run_lab
from tests.recorder.test_service import wait_ready

ROOT = FilePath(__file__).resolve().parents[2]


@pytest.fixture
def cli(lab, capsys, monkeypatch):
    return in_process(lab, capsys, monkeypatch)


def _pose(x: float = 0.0) -> Pose2D:
    return Pose2D(t=time.time(), body="box", x_m=x, y_m=-5.0, theta_rad=0.0, vx_m_s=0.0, vy_m_s=0.0,
                  omega_rad_s=0.0, cov=[0.0] * 9, stale=False)


class Streamer:
    """Poses on pose/box at a fixed rate from a thread, until stopped."""

    def __init__(self, client, hz: float) -> None:
        self.pub = client.publisher("pose/box", Pose2D)
        self.stop = threading.Event()
        self.sent = 0

        def run():
            nxt = time.monotonic()
            while not self.stop.is_set():
                self.pub.put(_pose(self.sent))
                self.sent += 1
                nxt += 1 / hz
                self.stop.wait(max(0.0, nxt - time.monotonic()))

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


# --- pure pieces -----------------------------------------------------------------------------


def test_rate_meter_closed_form():
    m = RateMeter(window_s=10)
    for i in range(11):  # 10 intervals of 0.1 s, stamps at 0.1 s too
        m.add(100.0 + 0.1 * i, 5.0 + 0.1 * i, seq=i if i != 7 else 8, key="k")
    s = m.stats(101.0)
    assert s["rate_hz"] == pytest.approx(10.0) and s["source_rate_hz"] == pytest.approx(10.0)
    assert s["min_s"] == pytest.approx(0.1) and s["std_s"] == pytest.approx(0.0, abs=1e-9)
    assert s["lost"] == 1 and s["n"] == 11
    assert m.stats(120.0)["n"] == 0  # the window slides on with time, not with arrivals


def test_classify_and_keys():
    assert classify(12.1, 12.0, True) == "ok" and classify(5.0, 12.0, True) == "slow"
    assert classify(20.0, 12.0, True) == "fast" and classify(None, 0.0, True) == "event"
    assert classify(23.0, 12.0, True, 24.0) == "ok" and classify(30.0, 12.0, True, 24.0) == "fast"  # a rate that varies
    assert classify(3.0, None, False) == "not in topic list"
    assert relative_key("lab/pose/box", "lab") == "pose/box" and relative_key("pose/*", "lab") == "pose/*"
    with pytest.raises(CommandError):
        relative_key("pose//box", "lab")


# --- record and history ----------------------------------------------------------------------


def test_record_and_history_from_the_command_line(lab, cli, tmp_path):
    lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path)})
    client = lab.client()
    wait_ready(client)
    out = cli("record", "start", "--name", "cli-run", "--param", "experiment=2", "--param", "operator=ann")
    assert out.returncode == 0 and f"recording cli-run to {tmp_path / 'cli-run.mcap'}" in out.stdout
    again = cli("record", "start")
    assert again.returncode == 1 and "already recording session 'cli-run'" in again.stderr
    pub = lab.client("poses", who="uwb").publisher("pose/box", Pose2D)
    for i in range(25):
        pub.put(_pose(i))
        time.sleep(0.005)
    time.sleep(0.5)
    hist = cli("history", "pose/box", "--since", "-30")
    assert hist.returncode == 0
    lines = hist.stdout.strip().splitlines()
    assert [json.loads(line.split(" ", 1)[1])["x_m"] for line in lines] == list(range(25))
    as_json = json.loads(cli("history", "lab/pose/box", "--json").stdout)
    assert len(as_json["pose/box"]) == 25
    missing = cli("history", "nothing/here")
    assert missing.returncode == 1 and "keeps no history of nothing/here" in missing.stderr
    stopped = cli("record", "stop")
    assert stopped.returncode == 0 and "stopped cli-run: 25 messages, 0 lost" in stopped.stdout
    listed = json.loads(cli("record", "list", "--json").stdout)
    assert listed["sessions"][0]["name"] == "cli-run" and listed["sessions"][0]["state"] == "finished"
    (tmp_path / "older.mcap").write_bytes(b"from an earlier run")
    table = cli("record", "list").stdout
    assert "cli-run" in table and "other files in" in table and "older.mcap" in table
    assert open_recording(tmp_path / "cli-run.mcap").session["params"] == {"experiment": 2.0, "operator": "ann"}
    idle = cli("record", "stop")
    assert idle.returncode == 1 and "not recording" in idle.stderr
    bad = cli("record", "start", "--name", "a/b")
    assert bad.returncode == 1 and "session name" in bad.stderr


def test_record_and_history_without_a_recorder_say_so(lab, cli):
    for args in (("record", "start"), ("record", "list"), ("history", "pose/box")):
        out = cli(*args)
        assert out.returncode == 1 and "no recorder answered" in out.stderr, args


# --- topics, echo, hz ------------------------------------------------------------------------


def test_topics_echo_and_hz_on_live_traffic(lab, cli):
    client = lab.client(who="uwb")
    stream = Streamer(client, hz=25.0)
    try:
        time.sleep(0.5)
        topics = cli("topics", "--seconds", "2", "--json")
        assert topics.returncode == 0
        rows = {r["key"]: r for r in json.loads(topics.stdout)["keys"]}
        box = rows["pose/box"]
        assert box["rate_hz"] == pytest.approx(25.0, rel=0.25) and (box["expected_hz"], box["expected_max_hz"]) == (12.0, 24.0)
        assert box["state"] == "ok" and box["schema"] == "clusterbus.Pose2D.v1" and box["lost"] == 0
        assert box["writers"] == ["uwb", "replay"]
        assert "uwb/tag/*/raw" in json.loads(topics.stdout)["silent"]
        table = cli("topics", "--seconds", "1")
        assert "lab/pose/box" in table.stdout and "silent" in table.stdout
        header, box_line = table.stdout.splitlines()[0], next(line for line in table.stdout.splitlines() if "lab/pose/box" in line)
        assert header.split()[-1] == "writers" and box_line.split()[-2:] == ["uwb,", "replay"]

        echo = cli("echo", "pose/box", "-n", "3", "--timeout", "5")
        assert echo.returncode == 0
        msgs = [json.loads(line) for line in echo.stdout.strip().splitlines()]
        assert len(msgs) == 3 and all(m["body"] == "box" for m in msgs)
        assert [m["seq"] for m in msgs] == list(range(msgs[0]["seq"], msgs[0]["seq"] + 3))
        wild = cli("echo", "lab/pose/*", "-n", "1", "--timeout", "5")
        assert wild.stdout.startswith("lab/pose/box {")

        hz = cli("hz", "pose/box", "--seconds", "2.5", "--every", "1")
        assert hz.returncode == 0
        last = hz.stdout.strip().splitlines()[-1]
        rate = float(last.split(": ", 1)[1].split(" Hz")[0])
        assert rate == pytest.approx(25.0, rel=0.2) and "lost 0" in last and "expected 12-24 Hz" in last
    finally:
        stream.close()


def test_echo_marks_invalid_messages_and_times_out(lab, cli):
    client = lab.client(who="uwb")
    raw = client.session

    def later():
        time.sleep(0.8)
        block = zenoh.CongestionControl.BLOCK  # a session put's default, DROP, may shed under load
        raw.put("lab/pose/box", b'{"t": 1, "seq": 0}', congestion_control=block)
        raw.put("lab/pose/box", codec.encode(_pose(), 1), congestion_control=block)

    threading.Thread(target=later, daemon=True).start()
    out = cli("echo", "pose/box", "-n", "1", "--timeout", "5")
    assert out.returncode == 0 and "INVALID" in out.stderr and json.loads(out.stdout)["seq"] == 1
    quiet = cli("echo", "pose/nobody", "--timeout", "0.5")
    assert quiet.returncode == 1 and "no messages on lab/pose/nobody" in quiet.stderr
    short = cli("echo", "pose/nobody", "-n", "2", "--timeout", "0.3")
    assert short.returncode == 1 and "0 of 2 messages" in short.stderr
    assert cli("hz", "pose/nobody", "--seconds", "0.5").returncode == 1
    assert cli("topics", "--seconds", "0.5").returncode == 1  # nothing on the bus at all


# --- path, params, estop with the real controller --------------------------------------------


def test_path_params_and_estop_with_the_controller(lab, cli, tmp_path):
    lab.start("controller")
    client = lab.client()
    assert cli("path").stdout.strip() == "no path set"
    out = cli("path", "line", "-6,-5", "6,-5")
    assert out.returncode == 0 and "path set: line -6,-5 6,-5" in out.stdout
    [(_k, held)] = client.get("control/path", Path)
    assert held.kind == "polyline" and held.points == [[-6.0, -5.0], [6.0, -5.0]]
    assert "line -6,-5 6,-5" in cli("path").stdout
    circle = cli("path", "circle", "2.5", "--cw", "--center=-1,0.5")
    assert circle.returncode == 0
    [(_k, held)] = client.get("control/path", Path)
    assert held.kind == "circle" and held.clockwise is True and held.center == [-1.0, 0.5] and held.radius_m == 2.5
    assert cli("path", "file", str(ROOT / "sim" / "scenarios" / "experiment1.toml")).returncode == 0
    [(_k, held)] = client.get("control/path", Path)
    assert held.kind == "polyline" and held.points == [[-6.0, -5.0], [6.0, -5.0]]
    assert cli("path", "circle", "2.5", "--cw", "--center=-1,0.5").returncode == 0

    (tmp_path / "typo.toml").write_text('base = "line"\n[path]\nkind = "polyline"\npoints = [[0, 0]]\n')
    for args, words in ((("path", "line", "0,0", "0,0"), "zero length"),
                        (("path", "file", str(tmp_path / "typo.toml")), "typo.toml: path.points"),
                        (("path", "file", str(tmp_path / "none.toml")), "none.toml: cannot read it"),
                        (("path", "line", "1,2"), "at least two points"),
                        (("path", "line", "1;2", "3,4"), "write X,Y"),
                        (("path", "circle", "0.1"), "radius_m"),
                        (("path", "line", "0,0", "20000,0"), "millimetres")):
        bad = cli(*args)
        assert bad.returncode == 1 and words in bad.stderr, (args, bad.stderr)
    [(_k, held)] = client.get("control/path", Path)
    assert held.kind == "circle"  # nothing bad reached the controller

    params = json.loads(cli("params", "--json").stdout)
    assert "k_ct" in params
    changed = cli("params", "set", f"k_ct={params['k_ct'] + 0.1}")
    assert changed.returncode == 0
    [(_k, now)] = client.get("control/params", ControlParams)
    assert now.values["k_ct"] == pytest.approx(params["k_ct"] + 0.1)
    unknown = cli("params", "set", "no_such_gain=1")
    assert unknown.returncode == 1 and "unknown parameter no_such_gain" in unknown.stderr
    refused = cli("params", "set", "law=sideways")
    assert refused.returncode == 1 and "the controller kept law=" in refused.stderr
    assert cli("params", "set", "k_ct").returncode == 1

    engaged = cli("estop", "--reason", "test stop")
    assert engaged.returncode == 0 and "E-STOP ENGAGED" in engaged.stdout and "controller" in engaged.stdout
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        status = client.get("service/controller/status", ServiceStatus)[0][1]
        if status.detail.get("estop", {}).get("engaged"):
            break
        time.sleep(0.1)
    assert status.detail["estop"]["engaged"] is True and status.detail["estop"]["reason"].startswith("test stop (lab-cli@")
    assert cli("estop", "--release").returncode == 0


def test_estop_with_nobody_to_act_on_it_exits_1(lab, cli):
    out = cli("estop")
    assert out.returncode == 1 and "E-STOP ENGAGED" in out.stderr and "no radio or controller" in out.stderr


def test_an_estop_typed_in_a_hurry_still_engages(lab, cli):
    """Words after `lab estop`, even a mistyped flag, are its reason: the engage goes out all the
    same. A release stays strict."""
    lab.start("controller")
    out = cli("estop", "box", "tipping", "--reaosn")
    assert out.returncode == 0 and "E-STOP ENGAGED (box tipping --reaosn); confirmed by controller" in out.stdout, out
    release = cli("estop", "--release", "--bogus")
    assert release.returncode == 2 and "unrecognized arguments: --bogus" in release.stderr
    assert cli("estop", "--release", "all", "clear").returncode == 0


def test_path_and_params_without_a_controller(lab, cli):
    for args in (("path", "line", "-6,-5", "6,-5"), ("params",), ("params", "set", "k_ct=1")):
        out = cli(*args)
        assert out.returncode == 1 and "no controller answered" in out.stderr, args


def test_a_command_without_a_router_fails_in_seconds():
    t0 = time.monotonic()
    out = run_lab(None, "topics")
    assert out.returncode == 1 and "cannot reach a zenoh router" in out.stderr
    assert time.monotonic() - t0 < 20
