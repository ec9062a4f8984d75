"""What the console's page shows of the lab, live: the overhead map (box, robots, plates with
their forces, the path, the last second of raw UWB fixes and the tag estimates, the workspace
and the geofence, each body's trail, and in simulation the truth beside the estimate), the
strip charts of the last CHART_WINDOW_S (crosstrack, desired and measured force per robot,
commanded v and ω), the controller's mode and reason, and the e-stop as the latch holders
report it.

The map's state is services/scene.py's `Scene`, the same one the Foxglove bridge draws, so the
two views never disagree. Pure: decoded messages in with the caller's receive time (Unix
seconds), JSON-ready dicts out; no I/O, no clock, no threads.
"""

from __future__ import annotations

import math
from collections import deque

from services.scene import (
    BOX_DEPTH_M,
    BOX_LENGTH_M,
    PLATE_MOUNT_X_M,
    PLATE_WIDTH_M,
    ROBOT_LENGTH_M,
    ROBOT_WIDTH_M,
    ROBOTS,
    Scene,
    path_line,
)
from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M

CHART_WINDOW_S = 60.0
TRAIL_WINDOW_S = 30.0
TRAIL_SPACING_S = 0.25  # one trail point a quarter second: 120 per body
# Chart series, in the order their index is sent (a point is [t, index, value]).
SERIES = ("crosstrack_m",
          "force_desired_n/robot1", "force_measured_n/robot1", "force_desired_n/robot2", "force_measured_n/robot2",
          "v_m_s/robot1", "v_m_s/robot2", "omega_rad_s/robot1", "omega_rad_s/robot2")
_INDEX = {name: i for i, name in enumerate(SERIES)}
GEOMETRY = {"box_m": [BOX_DEPTH_M, BOX_LENGTH_M], "robot_m": [ROBOT_LENGTH_M, ROBOT_WIDTH_M], "plate_width_m": PLATE_WIDTH_M,
            "workspace_half_m": [WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M]}


def _finite(x: object) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


class Charts:
    """The last ``window_s`` of every series, each point numbered, so that each page asks for
    what came after the last point it has (``since``) and a page that falls behind gets the whole
    window again instead of a silent gap."""

    def __init__(self, window_s: float = CHART_WINDOW_S) -> None:
        self.window_s = window_s
        self.points: deque[tuple[int, float, int, float]] = deque()  # (number, t, series index, value)
        self.last = 0  # the number of the newest point

    def add(self, t: float, series: str, value: object) -> None:
        v = _finite(value)
        if v is None:
            return
        self.last += 1
        self.points.append((self.last, t, _INDEX[series], v))
        while self.points and self.points[0][1] < t - self.window_s:
            self.points.popleft()

    def since(self, cursor: int | None) -> dict:
        """``{"reset", "last", "points"}``: the points numbered after ``cursor``, or (``reset``)
        the whole window when ``cursor`` is None or older than the oldest point kept."""
        first = self.points[0][0] if self.points else self.last + 1
        reset = cursor is None or cursor < first - 1 or cursor > self.last
        out = [[round(t, 3), s, round(v, 4)] for n, t, s, v in self.points if reset or n > cursor]
        return {"reset": reset, "last": self.last, "points": out}


class LiveView:
    """The latest of everything the page shows, from the messages fed to ``update``."""

    def __init__(self) -> None:
        self.scene = Scene()
        self.charts = Charts()
        self.trails: dict[str, deque[tuple[float, float, float]]] = {}  # frame -> (t, x, y)
        self.control: dict = {}
        self.estop: dict = {"engaged": None, "reason": "no latch holder has answered", "holders": {}}
        self.counts = {"messages": 0, "bad_messages": 0}

    def update(self, rel_key: str, msg: dict, t: float) -> None:
        """One message on ``rel_key`` (relative to the prefix), received at ``t`` (Unix s)."""
        self.counts["messages"] += 1
        try:
            self.scene.update(rel_key, msg, int(t * 1e9))
            if rel_key.startswith(("pose/", "sim/truth/")) and rel_key.count("/") <= 2 and "x_m" in msg:
                self._trail(rel_key.replace("pose/", "").replace("sim/", ""), t, float(msg["x_m"]), float(msg["y_m"]))
            elif rel_key == "control/status":
                self._status(msg, t)
            elif rel_key == "estop" and msg.get("engaged"):
                # an engage shows at once; the holders' next answers say the rest
                self.estop = {**self.estop, "engaged": True, "reason": f"{msg.get('reason')} ({msg.get('source')})"}
        except (KeyError, TypeError, ValueError):
            self.counts["bad_messages"] += 1

    def _trail(self, frame: str, t: float, x: float, y: float) -> None:
        trail = self.trails.setdefault(frame, deque())
        if trail and t - trail[-1][0] < TRAIL_SPACING_S:
            return
        trail.append((t, round(x, 2), round(y, 2)))  # rounded once, not at every push
        while trail and trail[0][0] < t - TRAIL_WINDOW_S:
            trail.popleft()

    def _status(self, msg: dict, t: float) -> None:
        self.control = {k: msg.get(k) for k in ("mode", "reason", "law", "crosstrack_m")}
        self.charts.add(t, "crosstrack_m", msg.get("crosstrack_m"))
        for what in ("force_desired_n", "force_measured_n"):
            for robot, value in zip(ROBOTS, msg.get(what) or ()):
                self.charts.add(t, f"{what}/{robot}", value)
        for what, field in (("v_m_s", "command_v_m_s"), ("omega_rad_s", "command_omega_rad_s")):
            for robot, value in zip(ROBOTS, msg.get(field) or ()):
                self.charts.add(t, f"{what}/{robot}", value)

    def holders(self, answers: dict[str, dict]) -> None:
        """The latch holders' answers to a get on `estop` (holder -> EStop as a dict)."""
        if not answers:
            self.estop = {"engaged": None, "reason": "no latch holder (radio, controller) answers", "holders": {}}
            return
        engaged = [h for h, a in answers.items() if a.get("engaged")]
        first = answers[engaged[0]] if engaged else next(iter(answers.values()))
        self.estop = {"engaged": bool(engaged), "reason": str(first.get("reason", "")),
                      "holders": {h: bool(a.get("engaged")) for h, a in sorted(answers.items())}}

    def map(self, now: float) -> dict:
        """The overhead map as it stands: bodies (estimate, and truth in simulation), plates, the
        path as points, raw fixes with their age, tag estimates, trails, the geofence."""
        bodies = {frame: {"x": round(p["x_m"], 3), "y": round(p["y_m"], 3), "theta": round(p["theta_rad"], 4),
                          "stale": bool(p.get("stale", False)), "t": round(float(p.get("t", 0.0)), 3)}
                  for frame, p in self.scene.poses.items()}
        plates = {}
        for robot in ROBOTS:
            pose = self.scene.poses.get(robot)
            if pose is not None:
                th = float(pose["theta_rad"])
                plates[robot] = {"x": round(pose["x_m"] + PLATE_MOUNT_X_M * math.cos(th), 3),
                                 "y": round(pose["y_m"] + PLATE_MOUNT_X_M * math.sin(th), 3), "theta": round(th, 4),
                                 "force_n": self.scene.forces.get(robot)}
        line = path_line(self.scene.path) if self.scene.path else None
        path = None if line is None else {"points": [[round(p["x"], 3), round(p["y"], 3)] for p in line["points"]],
                                          "closed": line["type"] == 1}
        now_ns = int(now * 1e9)
        fixes = [[round(x, 3), round(y, 3), round((now_ns - ns) / 1e9, 2)]
                 for tag in sorted(self.scene.raw) for ns, x, y in self.scene.raw[tag] if now_ns - ns <= 1_000_000_000]
        estimates = [[round(e["x_m"], 3), round(e["y_m"], 3)] for _tag, e in sorted(self.scene.estimates.items())]
        trails = {frame: [(x, y) for _t, x, y in trail] for frame, trail in sorted(self.trails.items())}
        return {"bodies": bodies, "plates": plates, "path": path, "fixes": fixes, "estimates": estimates,
                "trails": trails, "geofence_m": self.scene.geofence_m}

    def frame(self, now: float) -> dict:
        """What every page gets each push, but the charts (``charts.since``, per page)."""
        return {"type": "frame", "t": round(now, 3), "map": self.map(now), "control": self.control, "estop": self.estop}
