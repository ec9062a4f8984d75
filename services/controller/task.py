"""The box-pushing task as a state machine, and the approach's way around the box.

`TaskMachine.step` takes what the controller saw in one active tick (in formation or not, the
plate forces, whether the robots have backed off) and moves through approach → engage →
transport, then (`finish_path`, once the box passed the path's end) disengage → done, or to
aborted when a plate loses the box while pushing. `approach_waypoint` is the approach's
planner: the point a robot drives to next so that it reaches its side's staging point behind
the box without crossing the box; `separation_guard` keeps the robots apart whatever the law
asks. The controller turns states and waypoints into commands and publishes mode and reason;
the stops it makes on its own (e-stop, stale input, plate overload, geofence) leave the state
as it is. Pure: no I/O, no clock (time is the caller's `now_s`), never commands anything itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

TASK_STATES = ("approach", "engage", "transport", "disengage", "done", "aborted")
MODE_OF_STATE = {"approach": "approaching", "engage": "engaging", "transport": "pushing",
                 "disengage": "disengaging", "done": "done", "aborted": "stopped"}
ROBOT_SIDE = (-1.0, 1.0)  # box-frame side of each robot's slot: robot 1 on the right (−), robot 2 left


@dataclass(frozen=True, slots=True)
class TaskLimits:
    contact_n: float  # both plates at least this: contact felt (engage → transport; arms the loss check)
    engage_hold_s: float  # ... for this long
    contact_lost_n: float  # while pushing, a plate under this ...
    contact_grace_s: float  # ... for longer than this has lost the box: abort
    disengage_m: float  # stand-off to back off to at the path's end; 0: stop there at once


@dataclass(frozen=True, slots=True)
class TaskView:
    formed: bool  # every robot in its slot (the controller's formation check, with hysteresis)
    forces_n: tuple[float, float]  # measured plate forces, N
    backed_off: bool  # both robots at least disengage_m behind the box's back face


class TaskMachine:
    """approach → engage → transport → disengage → done; transport → aborted on a lost contact.

    A cluster already in formation at its first active tick starts in transport (approach and
    engage complete at once: the robots stand at the box, and the push closes the plates' gap).
    Done and aborted hold until `reset` (a new path)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.state = "approach"
        self.reason = "approach: robots to their slots behind the box"
        self._first = True
        self._contact_since: float | None = None  # engage: both plates loaded since
        self._armed = False  # transport: contact felt since the formation last (re)formed
        self._low_since: list[float | None] = [None, None]  # transport: plate under contact_lost_n since

    def pause(self) -> None:
        """A stop that resumes by itself (e-stop, stale input, overload) held the robots: the
        plates going light meanwhile is no lost contact, so the check waits to be armed again."""
        self._armed, self._low_since = False, [None, None]

    @property
    def mode(self) -> str:
        return MODE_OF_STATE[self.state]

    def step(self, now_s: float, view: TaskView, limits: TaskLimits) -> str:
        """Advance on one active tick; returns the state."""
        first, self._first = self._first, False
        if self.state == "approach" and view.formed:
            if first:
                self._go("transport", "in formation at the box from the start")
            else:
                self._go("engage", "engage: in the slots, closing on the box")
                self._engage(now_s, view, limits)
        elif self.state == "engage":
            self._engage(now_s, view, limits)
        elif self.state == "transport":
            self._transport(now_s, view, limits)
        elif self.state == "disengage" and view.backed_off:
            self._go("done", f"the box passed the end of the path; robots backed off {limits.disengage_m:g} m")
        return self.state

    def finish_path(self, limits: TaskLimits) -> None:
        """The box passed the end of an open path: disengage (or done at once without a stand-off)."""
        if self.state in ("disengage", "done", "aborted"):
            return
        if limits.disengage_m > 0.0:
            self._go("disengage", f"disengaging: the box passed the end of the path; backing off {limits.disengage_m:g} m")
        else:
            self._go("done", "the box passed the end of the path")

    def _go(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason
        self._contact_since, self._armed, self._low_since = None, False, [None, None]

    def _engage(self, now_s: float, view: TaskView, limits: TaskLimits) -> None:
        if not view.formed:
            self._go("approach", "approach: the formation broke while engaging")
        elif min(view.forces_n) >= limits.contact_n:
            self._contact_since = now_s if self._contact_since is None else self._contact_since
            if now_s - self._contact_since >= limits.engage_hold_s:
                self._go("transport", "contact felt on both plates")
        else:
            self._contact_since = None

    def _transport(self, now_s: float, view: TaskView, limits: TaskLimits) -> None:
        if not view.formed:  # re-forming behind the box: the plates may well be off it
            self._armed, self._low_since = False, [None, None]
            return
        if not self._armed:
            self._armed = min(view.forces_n) >= limits.contact_n
            return
        for k, force in enumerate(view.forces_n):
            if force >= limits.contact_lost_n:
                self._low_since[k] = None
                continue
            since = self._low_since[k] = now_s if self._low_since[k] is None else self._low_since[k]
            if now_s - since > limits.contact_grace_s:
                self._go("aborted", f"contact lost: robot{k + 1}'s plate under {limits.contact_lost_n:g} N for "
                                    f"{now_s - since:.1f} s while pushing; stopped until a new path")
                return


@dataclass(frozen=True, slots=True)
class BoxShape:
    half_depth_m: float  # along the box normal (the pushing direction)
    half_length_m: float  # along the box face
    clearance_m: float  # a robot's centre keeps at least half this from the box while going round


def approach_waypoint(x: float, y: float, box_x: float, box_y: float, box_theta: float, side: float,
                      shape: BoxShape) -> tuple[float, float] | None:
    """Where a robot at (x, y) drives next on its way round the box to its side's staging
    point, or None once it is behind the box (the staged approach law takes it from there).

    In the box frame (u along the normal, w along the face, side −1 for robot 1's right end,
    +1 for robot 2's left end), the robot keeps to a ring of corners at u = ±(h + c),
    w = ±(l + c): beyond its own end it goes to the rear corner; in front, to its own front
    corner; beyond the other end, to that end's front corner; near the front face, straight out
    to the ring. Each leg lies in a half-plane at least c/2 clear of the box, and each target
    lies c/2 inside the next region, so the choice does not chatter at a boundary."""
    h, half_len, c = shape.half_depth_m, shape.half_length_m, shape.clearance_m
    cos_b, sin_b = math.cos(box_theta), math.sin(box_theta)
    dx, dy = x - box_x, y - box_y
    u, w = dx * cos_b + dy * sin_b, -dx * sin_b + dy * cos_b
    if u <= -(h + 0.5 * c) or (u < 0.0 and abs(w) < half_len):
        return None
    if side * w >= half_len + 0.5 * c:
        target = (-(h + c), side * (half_len + c))
    elif u >= h + 0.5 * c:
        target = (h + c, side * (half_len + c))
    elif -side * w >= half_len + 0.5 * c:
        target = (h + c, -side * (half_len + c))
    else:
        target = (h + c, w)
    tu, tw = target
    return box_x + tu * cos_b - tw * sin_b, box_y + tu * sin_b + tw * cos_b


def separation_guard(poses: tuple[tuple[float, float, float], tuple[float, float, float]],
                     speeds: tuple[float, float], min_m: float) -> tuple[float, float]:
    """Forward speeds with any that closes on the other robot zeroed while the two centres are
    nearer than ``min_m`` (poses (x, y, θ) each); speeds that open the gap pass."""
    (x1, y1, th1), (x2, y2, th2) = poses
    if math.hypot(x2 - x1, y2 - y1) >= min_m:
        return speeds
    to_2 = math.atan2(y2 - y1, x2 - x1)
    # a heading within ~90° of the other robot closes on it (1e-9: exactly sideways does not)
    closing = (speeds[0] * math.cos(th1 - to_2) > 1e-9, speeds[1] * math.cos(th2 - to_2 - math.pi) > 1e-9)
    return tuple(0.0 if closes else v for v, closes in zip(speeds, closing))  # type: ignore[return-value]
