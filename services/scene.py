"""The lab as a Foxglove 3D scene, built from the lab's own messages: the frame tree (`world` →
`box`, `robot1`, `robot2`, `truth/*` in simulation, and each robot → its plate) as
`foxglove.FrameTransform`, each pose as `foxglove.PoseInFrame`, the drawn entities as one
`foxglove.SceneUpdate` (the 4 × 0.21 m box, the robots' footprints, each plate with an arrow as
long as its measured force, the path, the workspace and the geofence, the last second of raw UWB
fixes per tag and the tag estimates), and the controller's mode and its reason as `foxglove.Log`.

One module for every place that shows the scene: the foxglove bridge live, and the recorder in
its files, so a recording opened in Foxglove looks like the live view. Feed every message to
`Scene.update` (it returns what follows from that message at once: a pose as
`foxglove.PoseInFrame` and its transforms, a mode change's log line), and call
`Scene.scene_update` at the rate the scene is drawn. Pure: dicts in, dicts out, every time passed
in (integer nanoseconds, the caller's receive clock); no I/O, no clock, no threads. The schema
texts are written here from Foxglove's published field lists; the tests hold the messages to the
official schema files.
"""

from __future__ import annotations

import json
import math
from collections import deque

from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M

WORLD_FRAME = "world"  # the lab's global frame (origin at the workspace centre, z up)
POSE_SCHEMA = "foxglove.PoseInFrame"
TRANSFORM_SCHEMA = "foxglove.FrameTransform"
SCENE_SCHEMA = "foxglove.SceneUpdate"
LOG_SCHEMA = "foxglove.Log"
SCENE_TOPIC = "foxglove/scene"
LOG_TOPIC = "foxglove/log"

# Geometry (the simulator's sim/physics.py holds the same numbers; a test keeps them equal)
BOX_LENGTH_M, BOX_DEPTH_M = 4.0, 0.21  # the thesis's cardboard box (§3.2)
ROBOT_LENGTH_M, ROBOT_WIDTH_M = 0.508, 0.497  # Pioneer 3-AT
PLATE_WIDTH_M, PLATE_THICKNESS_M = 0.28, 0.05  # Vernier FP-BTA
PLATE_MOUNT_X_M = 0.284  # plate centre, robot frame
ROBOTS = ("robot1", "robot2")
GEOFENCE_M = 0.5  # the controller's default `geofence_m`, until its parameters say otherwise
RAW_FIX_WINDOW_NS = 1_000_000_000  # raw UWB fixes shown: the last second per tag
# ...at most this many (12 Hz a tag): a flooded tag must not make each scene megabytes
RAW_FIXES_MAX = 48
CIRCLE_SEGMENTS = 72
LOG_LEVEL = {"idle": 2, "approaching": 2, "pushing": 2, "done": 2, "stopped": 3}  # INFO; stopped WARNING

_COLOR = {
    "box": (0.80, 0.60, 0.35, 0.9), "robot1": (0.20, 0.45, 0.90, 0.9), "robot2": (0.90, 0.35, 0.20, 0.9),
    "truth": (0.5, 0.5, 0.5, 0.35), "plate": (0.2, 0.2, 0.2, 1.0), "force": (0.95, 0.1, 0.1, 1.0),
    "path": (0.1, 0.7, 0.2, 1.0), "workspace": (0.6, 0.6, 0.6, 1.0), "geofence": (0.9, 0.2, 0.2, 0.8),
    "raw": (0.6, 0.2, 0.8, 0.6), "estimate": (0.1, 0.1, 0.1, 1.0),
}


def foxglove_time(t_ns: int) -> dict:
    """{sec, nsec} of a time in integer nanoseconds (negative clamps to 0: Foxglove times are
    unsigned)."""
    ns = max(0, int(t_ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def yaw_quaternion(theta_rad: float) -> dict:
    """The rotation by ``theta_rad`` about +z (counter-clockwise seen from above)."""
    half = 0.5 * theta_rad
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def frame_name(rel_key: str) -> str:
    """The Foxglove frame of a pose key: `pose/box` → `box`, `sim/truth/box` → `truth/box`."""
    if rel_key.startswith("pose/"):
        return rel_key[len("pose/"):]
    if rel_key.startswith("sim/truth/"):
        return "truth/" + rel_key[len("sim/truth/"):]
    return rel_key


def pose_in_frame(pose: dict, stamp_ns: int) -> dict:
    """A `clusterbus.Pose2D.v1` dict as a `foxglove.PoseInFrame` in the world frame, stamped
    ``stamp_ns`` (the receive time, not the message's `t`: a simulator's `t` may count from 0,
    and Foxglove looks transforms up on the playback clock)."""
    return {"timestamp": foxglove_time(stamp_ns), "frame_id": WORLD_FRAME,
            "pose": {"position": {"x": float(pose["x_m"]), "y": float(pose["y_m"]), "z": 0.0},
                     "orientation": yaw_quaternion(float(pose["theta_rad"]))}}


def frame_transform(pose: dict, child_frame: str, stamp_ns: int) -> dict:
    """A `clusterbus.Pose2D.v1` dict as the `foxglove.FrameTransform` world → ``child_frame``,
    stamped ``stamp_ns``."""
    return {"timestamp": foxglove_time(stamp_ns), "parent_frame_id": WORLD_FRAME, "child_frame_id": child_frame,
            "translation": {"x": float(pose["x_m"]), "y": float(pose["y_m"]), "z": 0.0},
            "rotation": yaw_quaternion(float(pose["theta_rad"]))}


def plate_frame(robot: str) -> str:
    return f"{robot}/plate"


def _color(name: str) -> dict:
    r, g, b, a = _COLOR[name]
    return {"r": r, "g": g, "b": b, "a": a}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, theta: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quaternion(theta)}


def _entity(entity_id: str, frame: str, stamp_ns: int, *, frame_locked: bool = False, **primitives: list) -> dict:
    """A SceneEntity with every field the schema requires (empty primitive lists included)."""
    out = {"timestamp": foxglove_time(stamp_ns), "frame_id": frame, "id": entity_id,
           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": frame_locked, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.get(kind, [])
    return out


def _cube(length: float, width: float, height: float, color: str, x: float = 0.0) -> dict:
    return {"pose": _pose(x, 0.0, height / 2.0), "size": {"x": length, "y": width, "z": height}, "color": _color(color)}


def _line(points: list[tuple[float, float]], color: str, *, loop: bool = False, thickness: float = 0.04) -> dict:
    return {"type": 1 if loop else 0, "pose": _pose(), "thickness": thickness, "scale_invariant": False,
            "points": [{"x": float(x), "y": float(y), "z": 0.01} for x, y in points], "color": _color(color),
            "colors": [], "indices": []}


def _sphere(x: float, y: float, diameter: float, color: str) -> dict:
    return {"pose": _pose(x, y, diameter / 2.0), "size": {"x": diameter, "y": diameter, "z": diameter},
            "color": _color(color)}


def force_arrow(force_n: float) -> dict:
    """The arrow on a plate, in the plate's frame: from the plate's face along +x (into the box),
    its length in metres the measured force in newtons divided by 100 (a 50 N push: 0.5 m). A
    negative reading (the plate pulled, or a tare off) points back."""
    length = abs(force_n) / 100.0
    head = min(0.1, length / 2.0)
    return {"pose": _pose(PLATE_THICKNESS_M / 2.0, 0.0, 0.15, 0.0 if force_n >= 0 else math.pi),
            "shaft_length": max(0.0, length - head), "shaft_diameter": 0.03, "head_length": head,
            "head_diameter": 0.07, "color": _color("force")}


def rectangle(half_x: float, half_y: float) -> list[tuple[float, float]]:
    """Corners of an axis-aligned rectangle about the origin, counter-clockwise."""
    return [(-half_x, -half_y), (half_x, -half_y), (half_x, half_y), (-half_x, half_y)]


def path_line(path: dict) -> dict | None:
    """A `clusterbus.Path.v1` as a line primitive in the world frame (a circle as a loop of
    CIRCLE_SEGMENTS chords), or None for a path without geometry."""
    if path.get("kind") == "circle" and path.get("center") and path.get("radius_m"):
        cx, cy = path["center"]
        r = float(path["radius_m"])
        return _line([(cx + r * math.cos(2 * math.pi * i / CIRCLE_SEGMENTS), cy + r * math.sin(2 * math.pi * i / CIRCLE_SEGMENTS))
                      for i in range(CIRCLE_SEGMENTS)], "path", loop=True)
    points = path.get("points") or []
    return _line([(p[0], p[1]) for p in points], "path") if len(points) >= 2 else None


def log_message(status: dict, stamp_ns: int) -> dict:
    """A `foxglove.Log` line of the controller's mode and its reason."""
    mode = str(status.get("mode", ""))
    reason = str(status.get("reason", ""))
    return {"timestamp": foxglove_time(stamp_ns), "level": LOG_LEVEL.get(mode, 2),
            "message": f"{mode}: {reason}" if reason else mode, "name": "controller", "file": "", "line": 0}


def _kind(rel_key: str) -> str:
    """What a key is to the scene: pose, force, raw, estimate, path, params, status, or "" (not drawn)."""
    if rel_key.startswith(("pose/", "sim/truth/")):
        return "pose"
    if rel_key.startswith("force/") and rel_key.count("/") == 1:
        return "force"
    if rel_key.startswith("uwb/tag/") and rel_key.endswith(("/raw", "/est")):
        return "raw" if rel_key.endswith("/raw") else "estimate"
    return {"control/path": "path", "control/params": "params", "control/status": "status"}.get(rel_key, "")


class Scene:
    """The latest of what the scene shows, from the messages fed to ``update``."""

    def __init__(self) -> None:
        self.poses: dict[str, dict] = {}  # frame (box, robot1, truth/box ...) -> Pose2D
        self.forces: dict[str, float] = {}  # robot -> measured force, N
        self.path: dict | None = None
        self.geofence_m = GEOFENCE_M
        self.estimates: dict[str, dict] = {}  # tag -> TagEstimate
        self.raw: dict[str, deque[tuple[int, float, float]]] = {}  # tag -> (stamp, x, y), the newest
        self._mode: tuple[str, str] | None = None
        self.fed = False  # whether any message it draws from came (a file of other keys holds no scene)
        self._kinds: dict[str, str] = {}  # relative key -> what it is to the scene, worked out once

    def update(self, rel_key: str, msg: dict, stamp_ns: int) -> list[tuple[str, str, dict]]:
        """Take in one message on ``rel_key`` (relative to the prefix), received at ``stamp_ns``;
        returns the (topic, schema name, message) it gives rise to at once: for a pose the body's
        `foxglove.PoseInFrame` and world → body (and robot → plate for a robot's), a log line
        when the mode or its reason changes."""
        kind = self._kinds.get(rel_key)
        if kind is None:
            kind = self._kinds[rel_key] = _kind(rel_key)
        out: list[tuple[str, str, dict]] = []
        if kind == "pose" and "x_m" in msg and "theta_rad" in msg:
            frame = frame_name(rel_key)
            self.poses[frame] = msg
            out.append((f"foxglove/{rel_key}", POSE_SCHEMA, pose_in_frame(msg, stamp_ns)))
            out.append((f"foxglove/tf/{rel_key}", TRANSFORM_SCHEMA, frame_transform(msg, frame, stamp_ns)))
            if frame in ROBOTS:
                out.append((f"foxglove/tf/{plate_frame(frame)}", TRANSFORM_SCHEMA, self.plate_transform(frame, stamp_ns)))
        elif kind == "force" and "force_n" in msg:
            self.forces[rel_key[len("force/"):]] = float(msg["force_n"])
        elif kind == "raw":
            # bounded by RAW_FIXES_MAX; scene_update keeps the last second (this runs for every fix)
            tag = msg["tag"]
            fixes = self.raw.get(tag)
            if fixes is None:
                fixes = self.raw[str(tag)] = deque(maxlen=RAW_FIXES_MAX)
            fixes.append((stamp_ns, float(msg["x_m"]), float(msg["y_m"])))
        elif kind == "estimate":
            self.estimates[str(msg["tag"])] = msg
        elif kind == "path":
            self.path = msg
        elif kind == "params":
            self.geofence_m = float(msg.get("values", {}).get("geofence_m", self.geofence_m))
        elif kind == "status" and "mode" in msg:
            mode = (str(msg["mode"]), str(msg.get("reason", "")))
            if mode != self._mode:
                self._mode = mode
                out.append((LOG_TOPIC, LOG_SCHEMA, log_message(msg, stamp_ns)))
        else:
            return out
        self.fed = True
        return out

    @staticmethod
    def plate_transform(robot: str, stamp_ns: int) -> dict:
        """``robot`` → its plate: the plate's centre PLATE_MOUNT_X_M ahead of the robot's."""
        return {"timestamp": foxglove_time(stamp_ns), "parent_frame_id": robot, "child_frame_id": plate_frame(robot),
                "translation": {"x": PLATE_MOUNT_X_M, "y": 0.0, "z": 0.0}, "rotation": yaw_quaternion(0.0)}

    def scene_update(self, stamp_ns: int) -> dict:
        """Every entity as it stands, as one `foxglove.SceneUpdate` (each entity replaces the one
        of the same id; a body not yet seen is not drawn)."""
        entities = [
            _entity("workspace", WORLD_FRAME, stamp_ns, lines=[_line(rectangle(WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M),
                                                                       "workspace", loop=True)]),
            _entity("geofence", WORLD_FRAME, stamp_ns, lines=[_line(rectangle(WORKSPACE_HALF_X_M + self.geofence_m,
                                                                              WORKSPACE_HALF_Y_M + self.geofence_m),
                                                                    "geofence", loop=True, thickness=0.02)]),
        ]
        line = path_line(self.path) if self.path else None
        if line is not None:
            entities.append(_entity("path", WORLD_FRAME, stamp_ns, lines=[line]))
        for frame in sorted(self.poses):
            truth = frame.startswith("truth/")
            body = frame.split("/")[-1]
            color = "truth" if truth else body if body in _COLOR else "truth"
            if body == "box":
                cube = _cube(BOX_DEPTH_M, BOX_LENGTH_M, 0.5, color)  # the box's long side along its y axis
            elif body in ROBOTS:
                cube = _cube(ROBOT_LENGTH_M, ROBOT_WIDTH_M, 0.28, color)
            else:
                continue
            entities.append(_entity(frame, frame, stamp_ns, frame_locked=True, cubes=[cube]))
        for robot in ROBOTS:
            if robot in self.poses:
                arrows = [force_arrow(self.forces[robot])] if robot in self.forces else []
                entities.append(_entity(plate_frame(robot), plate_frame(robot), stamp_ns, frame_locked=True, arrows=arrows,
                                        cubes=[_cube(PLATE_THICKNESS_M, PLATE_WIDTH_M, 0.32, "plate")]))
        for tag in sorted(set(self.raw) | set(self.estimates)):
            fixes = [f for f in self.raw.get(tag, ()) if f[0] >= stamp_ns - RAW_FIX_WINDOW_NS]
            spheres = [_sphere(x, y, 0.06, "raw") for _, x, y in fixes]
            est = self.estimates.get(tag)
            if est is not None:
                spheres.append(_sphere(float(est["x_m"]), float(est["y_m"]), 0.12, "estimate"))
            entities.append(_entity(f"tag/{tag}", WORLD_FRAME, stamp_ns, spheres=spheres))
        return {"deletions": [], "entities": entities}


# --- schema texts ----------------------------------------------------------------------------

def _obj(title: str, props: dict, required: list[str] | None = None) -> dict:
    return {"type": "object", "title": title, "properties": props, "required": required or list(props)}


_NUM = {"type": "number"}
_TIME = _obj("time", {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
_DURATION = _obj("duration", {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
_VEC3 = _obj("foxglove.Vector3", {c: _NUM for c in "xyz"})
_POINT3 = _obj("foxglove.Point3", {c: _NUM for c in "xyz"})
_COLOR_SCHEMA = _obj("foxglove.Color", {c: _NUM for c in "rgba"})
_QUATERNION = _obj("foxglove.Quaternion", {c: _NUM for c in "xyzw"})
_POSE_SCHEMA = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUATERNION})
_SHAPE = {"pose": _POSE_SCHEMA, "size": _VEC3, "color": _COLOR_SCHEMA}


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"},
    "metadata": _array(_obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
    "arrows": _array(_obj("foxglove.ArrowPrimitive", {"pose": _POSE_SCHEMA, "shaft_length": _NUM, "shaft_diameter": _NUM,
                                                      "head_length": _NUM, "head_diameter": _NUM, "color": _COLOR_SCHEMA})),
    "cubes": _array(_obj("foxglove.CubePrimitive", _SHAPE)),
    "spheres": _array(_obj("foxglove.SpherePrimitive", _SHAPE)),
    "cylinders": _array({"type": "object"}),  # not drawn by the lab: left open
    "lines": _array(_obj("foxglove.LinePrimitive", {
        "type": {"type": "integer", "enum": [0, 1, 2]}, "pose": _POSE_SCHEMA, "thickness": _NUM,
        "scale_invariant": {"type": "boolean"}, "points": _array(_POINT3), "color": _COLOR_SCHEMA,
        "colors": _array(_COLOR_SCHEMA), "indices": _array({"type": "integer", "minimum": 0})})),
    "triangles": _array({"type": "object"}),
    "texts": _array({"type": "object"}),
    "models": _array({"type": "object"}),
})

SCHEMAS: dict[str, str] = {
    POSE_SCHEMA: json.dumps({
        "title": POSE_SCHEMA, "description": "A timestamped pose for an object or reference frame in 3D space",
        **_obj(POSE_SCHEMA, {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE_SCHEMA}),
    }, indent=2),
    TRANSFORM_SCHEMA: json.dumps({
        "title": TRANSFORM_SCHEMA, "description": "A transform between two reference frames in 3D space",
        **_obj(TRANSFORM_SCHEMA, {"timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                                  "translation": _VEC3, "rotation": _QUATERNION}),
    }, indent=2),
    SCENE_SCHEMA: json.dumps({
        "title": SCENE_SCHEMA, "description": "An update to the entities displayed in a 3D scene",
        **_obj(SCENE_SCHEMA, {
            "deletions": _array(_obj("foxglove.SceneEntityDeletion", {"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]},
                                                                      "id": {"type": "string"}})),
            "entities": _array(_ENTITY)}),
    }, indent=2),
    LOG_SCHEMA: json.dumps({
        "title": LOG_SCHEMA, "description": "A log message",
        **_obj(LOG_SCHEMA, {"timestamp": _TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
                            "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
                            "line": {"type": "integer", "minimum": 0}}),
    }, indent=2),
}
