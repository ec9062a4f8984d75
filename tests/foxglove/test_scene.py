"""services/scene.py against closed forms: a plate's arrow is as long as its force, the box's
corners are where a 4 × 0.21 m box at its pose has them, the path and the fences are where the
controller's path and parameters put them, raw fixes older than a second are gone, a mode change
is one log line; every message validates against Foxglove's official JSON schemas (tests/foxglove/data)
and against the schema texts the bridge advertises."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import pytest

from services import scene
from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M
from sim.physics import BoxParams, PlateParams, RobotParams

DATA = Path(__file__).parent / "data"
SHARED = Path(__file__).parents[1] / "data" / "foxglove"  # the pose and frame schemas, shared with the recorder's tests
OFFICIAL = {name: jsonschema.Draft202012Validator(json.loads(path.read_text()))
            for name, path in [("foxglove.SceneUpdate", DATA / "foxglove.SceneUpdate.json"),
                               ("foxglove.Log", DATA / "foxglove.Log.json"),
                               ("foxglove.FrameTransform", SHARED / "foxglove.FrameTransform.json"),
                               ("foxglove.PoseInFrame", SHARED / "foxglove.PoseInFrame.json")]}
OURS = {name: jsonschema.Draft202012Validator(json.loads(text)) for name, text in scene.SCHEMAS.items()}
S = 1_000_000_000


def pose(body: str, x: float, y: float, theta: float) -> dict:
    return {"t": 1.0, "seq": 0, "body": body, "x_m": x, "y_m": y, "theta_rad": theta, "vx_m_s": 0.0, "vy_m_s": 0.0,
            "omega_rad_s": 0.0, "cov": [0.0] * 9, "stale": False}


def check(name: str, msg: dict) -> None:
    OFFICIAL[name].validate(msg)
    OURS[name].validate(msg)


def entity(update: dict, entity_id: str) -> dict:
    return next(e for e in update["entities"] if e["id"] == entity_id)


def rotate(q: dict, x: float, y: float) -> tuple[float, float]:
    """A point rotated by a yaw quaternion."""
    theta = 2 * math.atan2(q["z"], q["w"])
    return x * math.cos(theta) - y * math.sin(theta), x * math.sin(theta) + y * math.cos(theta)


def test_geometry_is_the_simulators():
    assert (scene.BOX_LENGTH_M, scene.BOX_DEPTH_M) == (BoxParams().length_m, BoxParams().depth_m)
    assert (scene.ROBOT_LENGTH_M, scene.ROBOT_WIDTH_M) == (RobotParams().length_m, RobotParams().width_m)
    plate = PlateParams()
    assert (scene.PLATE_WIDTH_M, scene.PLATE_THICKNESS_M, scene.PLATE_MOUNT_X_M) == (plate.width_m, plate.thickness_m, plate.mount_x_m)


@pytest.mark.parametrize("force_n", [0.0, 12.5, 54.7, 240.0, -8.0])
def test_a_plates_arrow_is_as_long_as_its_force(force_n):
    s = scene.Scene()
    s.update("pose/robot1", pose("robot1", 1.0, -6.0, math.pi / 2), 1 * S)
    s.update("force/robot1", {"t": 1.0, "seq": 0, "robot": "robot1", "force_n": force_n, "tare_n": 0.0, "stale": False}, 1 * S)
    update = s.scene_update(2 * S)
    check("foxglove.SceneUpdate", update)
    plate = entity(update, "robot1/plate")
    assert plate["frame_id"] == "robot1/plate" and plate["frame_locked"]
    (arrow,) = plate["arrows"]
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(abs(force_n) / 100.0)
    ahead = rotate(arrow["pose"]["orientation"], 1.0, 0.0)[0]
    assert ahead == pytest.approx(1.0 if force_n >= 0 else -1.0)  # +x of the plate: into the box
    assert not entity(update, "robot1")["arrows"]
    assert all(e["id"] != "robot2/plate" for e in update["entities"])  # robot2 never seen: not drawn


def test_the_box_corners_and_the_frame_tree():
    s = scene.Scene()
    theta = math.radians(30)
    out = s.update("pose/box", pose("box", 2.0, -5.0, theta), 3 * S)
    (tf,) = [m for topic, name, m in out if topic == "foxglove/tf/pose/box"]
    check("foxglove.FrameTransform", tf)
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "box")
    assert tf["timestamp"] == {"sec": 3, "nsec": 0}
    box = entity(s.scene_update(3 * S), "box")
    assert box["frame_id"] == "box" and box["frame_locked"]
    (cube,) = box["cubes"]
    sx, sy = cube["size"]["x"], cube["size"]["y"]
    corners = sorted((round(tf["translation"]["x"] + dx, 6), round(tf["translation"]["y"] + dy, 6))
                     for dx, dy in (rotate(tf["rotation"], cx * sx / 2, cy * sy / 2) for cx in (-1, 1) for cy in (-1, 1)))
    # closed form: centre ± the half depth along the box's x axis ± the half length along its y
    want = sorted((round(2.0 + a * 0.105 * math.cos(theta) - b * 2.0 * math.sin(theta), 6),
                   round(-5.0 + a * 0.105 * math.sin(theta) + b * 2.0 * math.cos(theta), 6)) for a in (-1, 1) for b in (-1, 1))
    assert corners == want


def test_a_robot_pose_brings_its_plate_frame():
    s = scene.Scene()
    out = {topic: m for topic, _name, m in s.update("pose/robot2", pose("robot2", 0.0, 0.0, 0.0), S)}
    plate = out["foxglove/tf/robot2/plate"]
    check("foxglove.FrameTransform", plate)
    assert (plate["parent_frame_id"], plate["child_frame_id"]) == ("robot2", "robot2/plate")
    assert plate["translation"]["x"] == pytest.approx(0.284)
    truth = {topic: m for topic, _n, m in s.update("sim/truth/box", pose("box", 0.0, 0.0, 0.0), S)}
    assert truth["foxglove/tf/sim/truth/box"]["child_frame_id"] == "truth/box"


def test_path_workspace_and_geofence():
    s = scene.Scene()
    update = s.scene_update(S)
    assert all(e["id"] != "path" for e in update["entities"])
    ws = [(p["x"], p["y"]) for p in entity(update, "workspace")["lines"][0]["points"]]
    assert sorted(ws) == sorted(scene.rectangle(WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M))
    s.update("control/params", {"t": 0.0, "values": {"geofence_m": 1.5}}, S)
    fence = entity(s.scene_update(S), "geofence")["lines"][0]
    assert fence["type"] == 1 and max(p["x"] for p in fence["points"]) == pytest.approx(WORKSPACE_HALF_X_M + 1.5)
    s.update("control/path", {"t": 0.0, "kind": "polyline", "points": [[-6, -5], [6, -5]]}, S)
    line = entity(s.scene_update(S), "path")["lines"][0]
    assert line["type"] == 0 and [(p["x"], p["y"]) for p in line["points"]] == [(-6, -5), (6, -5)]
    s.update("control/path", {"t": 0.0, "kind": "circle", "center": [1.0, -2.0], "radius_m": 2.5, "clockwise": False}, S)
    update = s.scene_update(S)
    check("foxglove.SceneUpdate", update)
    circle = entity(update, "path")["lines"][0]
    assert circle["type"] == 1 and len(circle["points"]) == scene.CIRCLE_SEGMENTS
    assert all(math.hypot(p["x"] - 1.0, p["y"] + 2.0) == pytest.approx(2.5) for p in circle["points"])


def test_the_last_second_of_raw_fixes_and_the_estimate():
    s = scene.Scene()
    for i in range(24):  # 12 Hz for two seconds
        s.update("uwb/tag/0021F7B1/raw", {"t": 0.0, "seq": i, "tag": "0021F7B1", "x_m": i * 0.1, "y_m": 0.0, "z_m": 1.5,
                                          "header": "T"}, i * S // 12)
    s.update("uwb/tag/0021F7B1/est", {"t": 0.0, "seq": 0, "tag": "0021F7B1", "x_m": 2.3, "y_m": 0.1, "vx_m_s": 0.0,
                                      "vy_m_s": 0.0, "cov": [0.0] * 4, "age_s": 0.0, "stale": False}, 23 * S // 12)
    update = s.scene_update(23 * S // 12)
    check("foxglove.SceneUpdate", update)
    spheres = entity(update, "tag/0021F7B1")["spheres"]
    raw = [sp for sp in spheres if sp["size"]["x"] < 0.1]
    assert len(raw) == 13  # fixes 11..23: 12 intervals of 1/12 s, the window's ends included
    assert min(sp["pose"]["position"]["x"] for sp in raw) == pytest.approx(1.1)
    (est,) = [sp for sp in spheres if sp["size"]["x"] >= 0.1]
    assert (est["pose"]["position"]["x"], est["pose"]["position"]["y"]) == (2.3, 0.1)
    later = entity(s.scene_update(10 * S), "tag/0021F7B1")["spheres"]
    assert len(later) == 1  # the fixes aged out; the estimate stays


def test_a_mode_change_is_one_log_line():
    s = scene.Scene()
    status = {"t": 0.0, "seq": 0, "mode": "pushing", "reason": "on the path"}
    logs = [m for i in range(5) for topic, _n, m in s.update("control/status", status, (i + 1) * S) if topic == scene.LOG_TOPIC]
    assert len(logs) == 1 and logs[0]["message"] == "pushing: on the path" and logs[0]["level"] == 2
    (stop,) = [m for _t, _n, m in s.update("control/status", {**status, "mode": "stopped", "reason": "e-stop engaged"}, 9 * S)]
    check("foxglove.Log", stop)
    assert stop["level"] == 3 and stop["timestamp"] == {"sec": 9, "nsec": 0}


# --- a pose as PoseInFrame and FrameTransform (the recorder writes them too) -------------------

POSE = {"t": 1797000000.25, "seq": 3, "body": "box", "x_m": -4.0, "y_m": -7.5, "theta_rad": 2.0, "vx_m_s": 0.0,
        "vy_m_s": 0.0, "omega_rad_s": 0.0, "cov": [0.0] * 9, "stale": False}


def test_pose_in_frame_matches_the_official_foxglove_schema():
    msg = scene.pose_in_frame(POSE, 1797000000_250000000)
    OFFICIAL["foxglove.PoseInFrame"].validate(msg)
    assert msg["timestamp"] == {"sec": 1797000000, "nsec": 250_000_000}
    assert msg["frame_id"] == "world"
    assert msg["pose"]["position"] == {"x": -4.0, "y": -7.5, "z": 0.0}
    q = msg["pose"]["orientation"]
    assert math.isclose(2 * math.atan2(q["z"], q["w"]), 2.0) and q["x"] == q["y"] == 0.0
    assert math.isclose(q["z"] ** 2 + q["w"] ** 2, 1.0)


def test_frame_transform_matches_the_official_foxglove_schema():
    msg = scene.frame_transform(POSE, "box", 12_500_000_000)
    OFFICIAL["foxglove.FrameTransform"].validate(msg)
    assert msg["parent_frame_id"] == "world" and msg["child_frame_id"] == "box"
    assert msg["timestamp"] == {"sec": 12, "nsec": 500_000_000}
    assert scene.frame_name("sim/truth/robot2") == "truth/robot2" and scene.frame_name("pose/robot1") == "robot1"


def test_our_registered_foxglove_schemas_agree_with_the_official_ones():
    """The schema text the bridge and the recorder register names the same type, fields and requirements."""
    for name in (scene.POSE_SCHEMA, scene.TRANSFORM_SCHEMA):
        ours = json.loads(scene.SCHEMAS[name])
        official = json.loads((SHARED / f"{name}.json").read_text())
        assert ours["title"] == official["title"] == name
        assert set(ours["required"]) == set(official["required"])

        def walk(a: dict, b: dict, path: str) -> None:
            assert a.get("type") == b.get("type"), path
            for field, sub in a.get("properties", {}).items():
                assert field in b["properties"], f"{path}.{field} is not in Foxglove's schema"
                walk(sub, b["properties"][field], f"{path}.{field}")

        walk(ours, official, name)
    msg = scene.pose_in_frame(POSE, 1)
    jsonschema.Draft202012Validator(json.loads(scene.SCHEMAS[scene.POSE_SCHEMA])).validate(msg)


def test_foxglove_time_is_unsigned():
    assert scene.foxglove_time(-3) == {"sec": 0, "nsec": 0}
    assert scene.foxglove_time(1_999_999_999) == {"sec": 1, "nsec": 999_999_999}


def test_a_flooded_tag_shows_at_most_its_cap_of_raw_fixes():
    s = scene.Scene()
    for i in range(1000):  # 1 kHz for a second: far past the tag's 12 Hz
        s.update("uwb/tag/0021F7B1/raw", {"t": 0.0, "seq": i, "tag": "0021F7B1", "x_m": 0.0, "y_m": 0.0, "z_m": 1.5,
                                          "header": "T"}, i * S // 1000)
    assert len(entity(s.scene_update(S), "tag/0021F7B1")["spheres"]) == scene.RAW_FIXES_MAX
