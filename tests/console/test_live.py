"""What the console pushes to its pages, pure: the map from the lab's messages (plates where the
robots carry them, the path as points, raw fixes only of the last second, trails, truth beside
the estimate), the strip charts counted so a page that falls behind gets the whole window, the
e-stop as the holders report it, the health table, the recordings list and the forms' errors,
which are the `lab` commands' own."""

from __future__ import annotations

import math
from pathlib import Path

import orjson
import pytest

from services.console import actions, recordings
from services.console.health import HealthTable
from services.console.live import CHART_WINDOW_S, SERIES, Charts, LiveView
from services.scene import PLATE_MOUNT_X_M

ROOT = Path(__file__).resolve().parents[2]


def pose(body: str, x: float, y: float, theta: float = 0.0, t: float = 0.0) -> dict:
    return {"t": t, "seq": 0, "body": body, "x_m": x, "y_m": y, "theta_rad": theta, "vx_m_s": 0.0, "vy_m_s": 0.0,
            "omega_rad_s": 0.0, "cov": [0.0] * 9, "stale": False}


def status(crosstrack: float, *, fd=(10.0, 12.0), fm=(9.0, 13.0), v=(0.2, 0.3), w=(0.01, -0.02)) -> dict:
    return {"mode": "pushing", "reason": "", "law": "best", "crosstrack_m": crosstrack, "force_desired_n": list(fd),
            "force_measured_n": list(fm), "command_v_m_s": list(v), "command_omega_rad_s": list(w)}


def test_the_map_holds_bodies_truth_plates_path_fixes_and_trails():
    view = LiveView()
    view.update("pose/robot1", pose("robot1", 1.0, -2.0, math.pi / 2, t=99.95), 100.0)
    view.update("sim/truth/robot1", pose("robot1", 1.05, -2.0, math.pi / 2), 100.0)
    view.update("force/robot1", {"t": 100.0, "robot": "robot1", "force_n": 42.0, "tare_n": 0.0, "stale": False}, 100.0)
    view.update("control/path", {"t": 1.0, "kind": "polyline", "points": [[-6, -5], [6, -5]]}, 100.0)
    for i, t in enumerate((98.5, 99.5, 99.9)):
        view.update("uwb/tag/A1/raw", {"t": t, "tag": "A1", "x_m": float(i), "y_m": 0.0, "z_m": 0.0, "header": "T"}, t)
    m = view.map(100.0)
    assert m["bodies"]["robot1"] == {"x": 1.0, "y": -2.0, "theta": round(math.pi / 2, 4), "stale": False, "t": 99.95}
    assert m["bodies"]["truth/robot1"]["x"] == 1.05
    plate = m["plates"]["robot1"]  # ahead of the robot along its heading, +y here
    assert plate["x"] == pytest.approx(1.0, abs=1e-3) and plate["y"] == pytest.approx(-2.0 + PLATE_MOUNT_X_M, abs=1e-3)
    assert plate["force_n"] == 42.0
    assert m["path"] == {"points": [[-6, -5], [6, -5]], "closed": False}
    assert [f[:2] for f in m["fixes"]] == [[1.0, 0.0], [2.0, 0.0]]  # the fix 1.5 s old is gone
    assert orjson.loads(orjson.dumps(m["trails"])) == {"robot1": [[1.0, -2.0]], "truth/robot1": [[1.05, -2.0]]}
    view.update("control/path", {"t": 2.0, "kind": "circle", "center": [0, 0], "radius_m": 2.5, "clockwise": False}, 101.0)
    circle = view.map(101.0)["path"]
    assert circle["closed"] and all(math.hypot(x, y) == pytest.approx(2.5, abs=1e-3) for x, y in circle["points"])
    assert orjson.loads(orjson.dumps(view.frame(101.0)))["map"]["path"]["closed"]  # JSON as pushed


def test_a_trail_keeps_a_point_a_quarter_second_for_thirty_seconds():
    view = LiveView()
    for i in range(400):  # 40 s at 10 Hz
        view.update("pose/box", pose("box", i * 0.01, 0.0), 1000.0 + i * 0.1)
    trail = view.map(1040.0)["trails"]["box"]
    assert 99 <= len(trail) <= 101  # 30 s of every third pose: the first 0.25 s or more after the last kept
    assert trail[-1][0] == pytest.approx(3.96, abs=0.05)


def test_charts_send_each_point_once_and_the_whole_window_to_a_page_behind():
    charts = Charts(window_s=10.0)
    for i in range(5):
        charts.add(float(i), "crosstrack_m", i * 0.1)
    first = charts.since(None)
    assert first["reset"] and len(first["points"]) == 5 and first["points"][0] == [0.0, SERIES.index("crosstrack_m"), 0.0]
    charts.add(5.0, "crosstrack_m", 0.5)
    charts.add(5.0, "crosstrack_m", float("nan"))  # not a number: not drawn
    nxt = charts.since(first["last"])
    assert not nxt["reset"] and nxt["points"] == [[5.0, 0, 0.5]]
    assert charts.since(nxt["last"])["points"] == []
    for i in range(6, 30):
        charts.add(float(i), "crosstrack_m", 0.0)
    behind = charts.since(nxt["last"])  # its next point was dropped from the window: all again
    assert behind["reset"] and behind["points"][0][0] == 19.0 and len(behind["points"]) == 11


def test_the_controller_status_feeds_every_strip_chart():
    view = LiveView()
    view.update("control/status", status(-0.25), 50.0)
    got = {SERIES[s]: v for _t, s, v in view.charts.since(None)["points"]}
    assert got == {"crosstrack_m": -0.25, "force_desired_n/robot1": 10.0, "force_measured_n/robot1": 9.0,
                   "force_desired_n/robot2": 12.0, "force_measured_n/robot2": 13.0, "v_m_s/robot1": 0.2,
                   "v_m_s/robot2": 0.3, "omega_rad_s/robot1": 0.01, "omega_rad_s/robot2": -0.02}
    assert view.control == {"mode": "pushing", "reason": "", "law": "best", "crosstrack_m": -0.25}
    view.update("control/status", status(0.1), 50.0 + CHART_WINDOW_S + 1)
    assert all(t > 50.0 for t, _s, _v in view.charts.since(None)["points"])  # the first is out of the window


def test_the_estop_shows_at_an_engage_and_then_as_the_holders_say():
    view = LiveView()
    assert view.estop["engaged"] is None
    view.update("estop", {"t": 1.0, "engaged": True, "reason": "box stuck", "source": "lab-cli"}, 1.0)
    assert view.estop["engaged"] is True and view.estop["reason"] == "box stuck (lab-cli)"
    view.holders({"radio": {"engaged": False, "reason": "released by x"}, "controller": {"engaged": True, "reason": "r"}})
    assert view.estop == {"engaged": True, "reason": "r", "holders": {"controller": True, "radio": False}}
    view.holders({"radio": {"engaged": False, "reason": "released"}, "controller": {"engaged": False, "reason": "released"}})
    assert view.estop["engaged"] is False
    view.holders({})
    assert view.estop["engaged"] is None and "no latch holder" in view.estop["reason"]
    view.update("pose/box", {"x_m": "garbage"}, 2.0)
    assert view.counts["bad_messages"] == 1


def svc_status(name: str, uptime: float, published: int, **detail) -> dict:
    return {"service": name, "health": "ok", "uptime_s": uptime, "version": "0.1.0", "counters": {"published": published, "errors": 0},
            "config": {"bus": {"secure": True}}, "detail": detail}


def test_the_health_table_has_every_service_up_or_down_with_rate_and_last_error():
    table = HealthTable(["radio", "uwb"])
    table.token("radio", True)
    table.status(svc_status("radio", 10.0, 100), now=1.0)
    table.status(svc_status("radio", 12.0, 140, link={"last_error": "modem\n gone"}), now=3.0)
    table.token("foxglove", True)  # a service the topic list does not name shows too
    rows = {r["service"]: r for r in table.rows(now=4.0)}
    assert set(rows) == {"radio", "uwb", "foxglove"}
    assert rows["radio"]["up"] and rows["radio"]["rate_hz"] == 20.0 and rows["radio"]["error"] == "modem gone"
    assert rows["radio"]["secure"] is True and rows["radio"]["status_age_s"] == 1.0 and not rows["radio"]["old"]
    assert not rows["uwb"]["up"] and rows["uwb"]["health"] is None
    table.token("radio", False)
    assert not {r["service"]: r for r in table.rows(now=9.0)}["radio"]["up"]
    assert {r["service"]: r for r in table.rows(now=9.0)}["radio"]["old"]


def test_the_recordings_list_rows_and_only_plain_file_names():
    answer = {"t": 0.0, "recording": True, "directory": "recordings", "sessions": [
        {"name": "run2", "state": "recording", "files": ["recordings/run2.mcap"], "started_t": 100.0, "stopped_t": None,
         "messages": 10, "bytes": 2000, "lost": 0},
        {"name": "run1", "state": "finished", "files": ["recordings/run1.mcap"], "started_t": 10.0, "stopped_t": 40.0,
         "messages": 300, "bytes": 5_000_000, "lost": 2}],
        "on_disk": [{"file": "recordings/old.mcap", "bytes": 7, "modified_t": 5.0}, {"file": "recordings/run1.mcap", "bytes": 1,
                                                                                   "modified_t": 40.0}]}
    summaries = {"old.mcap": {"session": "old", "duration_s": 12.5, "messages": 50, "lost": 1}}
    rows = recordings.rows(answer, summaries, {"run1.mcap", "run2.mcap", "old.mcap", "stray.mcap"}, now=130.0)
    by = {r["file"]: r for r in rows}
    assert [r["file"] for r in rows] == ["run2.mcap", "run1.mcap", "old.mcap", "stray.mcap"]
    assert by["run2.mcap"]["duration_s"] == 30.0 and not by["run2.mcap"]["available"]  # still being written
    assert by["run1.mcap"]["duration_s"] == 30.0 and by["run1.mcap"]["lost"] == 2
    assert by["run1.mcap"]["available"] and by["old.mcap"]["duration_s"] == 12.5 and by["old.mcap"]["lost"] == 1
    assert recordings.rows(None, {}, set(), 0.0) == []
    for bad in ("../etc/passwd.mcap", ".hidden.mcap", "a/b.mcap", "run1.txt", "x..mcap"):
        assert recordings.file_name(bad) is None, bad
    assert recordings.file_name("sim-line-best-seed1-20261213-031134.part2.mcap")


def test_the_forms_get_the_cli_s_own_errors():
    assert actions.path_message({"kind": "line", "points": "-6,-5 6,-5"}, 5.0).points == [[-6.0, -5.0], [6.0, -5.0]]
    experiment1 = (ROOT / "sim" / "scenarios" / "experiment1.toml").read_text()
    from_file = actions.path_message({"kind": "scenario", "name": "experiment1.toml", "text": experiment1}, 5.0)
    assert (from_file.kind, from_file.points, from_file.t) == ("polyline", [[-6.0, -5.0], [6.0, -5.0]], 5.0)
    circle = actions.path_message({"kind": "circle", "radius": "2.5", "center": "1,2", "cw": True}, 5.0)
    assert (circle.kind, circle.radius_m, circle.center, circle.clockwise, circle.t) == ("circle", 2.5, [1.0, 2.0], True, 5.0)
    for body, words in (({"kind": "line", "points": "-6,-5"}, "give at least two points"),
                        ({"kind": "line", "points": "-6;-5 6,-5"}, "point '-6;-5': write X,Y in metres"),
                        ({"kind": "circle", "radius": "big"}, "radius 'big' is not a number"),
                        ({"kind": "circle", "radius": "-1"}, "path refused"),
                        ({"kind": "spiral"}, "kind must be line, circle or scenario"),
                        ({"kind": "scenario", "name": "x.toml", "text": "path = ["}, "x.toml: not valid TOML"),
                        ({"kind": "scenario", "name": "x.toml", "text": 'base = "line"\nmass = 3'},
                         "x.toml: unknown field 'mass'"),
                        ({"kind": "scenario", "name": "x.toml", "text": "#" * 40000}, "at most 32 KiB"),
                        ({"kind": "line", "points": "1,1 " * 2000}, "at most 2000 characters")):
        with pytest.raises(actions.ActionError, match=words):
            actions.path_message(body, 0.0)
    assert actions.params_values({"assignments": "k_ct=0.5 law=thesis clamp=true"}) == {"k_ct": 0.5, "law": "thesis", "clamp": True}
    with pytest.raises(actions.ActionError, match="'k_ct': write NAME=VALUE"):
        actions.params_values({"assignments": "k_ct"})
    with pytest.raises(actions.ActionError, match="unknown parameter nope; the controller has: k_ct"):
        actions.params_message({"nope": 1.0}, ["k_ct"], 0.0)
    with pytest.raises(actions.ActionError, match="robot must be one of robot1, robot2"):
        actions.tare_message({"robot": "robot3"}, 0.0)
    assert actions.tare_message({"robot": "robot2"}, 3.0)[0] == "force/robot2/tare"
    assert actions.record_message({"action": "start", "name": "line-1"}, "console:alice", 0.0).name == "line-1"
    with pytest.raises(actions.ActionError, match="session name"):
        actions.record_message({"action": "start", "name": "../x"}, "console:alice", 0.0)
