"""The uwb service's logic between the hub line and the bus messages, without the bus.

`UwbCore.on_line` takes one raw hub line (bytes) with the receiver's clocks and returns what
to publish: the raw fix (clusterbus.TagFix.v1, global frame, with the line for replay), the
tag's Kalman estimate (TagEstimate.v1) and, when the fix moved a body, its pose (Pose2D.v1) —
or the reason the line was rejected. `begin_line` gives the pose first and the rest on
`finish()`, for the service to send the pose before doing the rest. The chain: the hub
format's parser → the frame transform → the workspace bounds → the body map (unknown tags are
rejected) → the tracker.
`on_command` feeds a robot's `cmd/<robot>`, `on_odometry` its `odom/<robot>` and `on_force`
its plate's `force/<robot>` (the contact with the box); `on_tick` returns coasting estimates and poses for
tags and bodies that got no fix lately (stale ones once a second). `detail` is the status.

Pure: the clocks are arguments (``now`` monotonic seconds for the filters and staleness,
``wall`` Unix seconds for the messages' ``t``), no I/O, and no input — however bad — raises.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from schemas.messages import Force, Odometry, Pose2D, TagEstimate, TagFix, VelocityCommand
from services.uwb.bodies import BodyMap
from services.uwb.frames import FrameTransform
from services.uwb.hub import HubFix, HubParser, Ignored
from services.uwb.tracker import BodyState, TagState, Tracker, TrackerConfig

UNKNOWN_TAG = "unknown_tag"
OUTSIDE_BOUNDS = "outside_bounds"
UNUSABLE_HEADER = "unusable_header"  # a fix record the tracker does not take (an O fix's kin)
MAX_UNKNOWN_TAGS_SHOWN = 16
STALE_REPEAT_S = 1.0  # a stale estimate or pose is repeated this often, not at the tick rate


@dataclass(frozen=True)
class Bounds:
    """Where a fix may lie in the global frame, metres (the 13 m x 19 m workspace and a margin)."""

    x_min: float = -11.5
    x_max: float = 11.5
    y_min: float = -14.5
    y_max: float = 14.5

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError("bounds need x_min < x_max and y_min < y_max")

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max


@dataclass(frozen=True)
class LineOutcome:
    fix: TagFix | None = None
    estimate: TagEstimate | None = None
    pose: Pose2D | None = None
    rejected: str | None = None  # the reason, when the line was bad
    ignored: str | None = None  # the record header, when the line was a record we do not use
    verdict: str | None = None  # the tag filter's verdict on a fix (accepted, gated, ...)
    text: str = ""  # a short description for a log line


class PendingLine:
    """A hub line whose pose (if any) is known and whose outcome ``finish()`` completes."""

    __slots__ = ("pose", "_finish", "_outcome")

    def __init__(self, pose: Pose2D | None, finish: Callable[[], LineOutcome]) -> None:
        self.pose = pose
        self._finish: Callable[[], LineOutcome] | None = finish
        self._outcome: LineOutcome | None = None

    @classmethod
    def done(cls, outcome: LineOutcome) -> "PendingLine":
        return cls(None, lambda: outcome)

    def finish(self) -> LineOutcome:
        """The line's outcome; the remaining work runs on the first call only."""
        if self._finish is not None:
            self._outcome, self._finish = self._finish(), None
        assert self._outcome is not None
        return self._outcome


def tag_estimate(state: TagState, wall: float) -> TagEstimate:
    return TagEstimate(t=wall, tag=state.tag, x_m=state.x_m, y_m=state.y_m, vx_m_s=state.vx_m_s,
                       vy_m_s=state.vy_m_s, cov=list(state.cov), age_s=state.age_s, stale=state.stale)


def pose_message(state: BodyState, wall: float) -> Pose2D:
    return Pose2D(t=wall, body=state.body, x_m=state.x_m, y_m=state.y_m, theta_rad=state.theta_rad,
                  vx_m_s=state.vx_m_s, vy_m_s=state.vy_m_s, omega_rad_s=state.omega_rad_s,
                  cov=list(state.cov), stale=state.stale)


class UwbCore:
    def __init__(
        self,
        parser: HubParser,
        frame: FrameTransform,
        body_map: BodyMap,
        tracker_config: TrackerConfig | None = None,
        bounds: Bounds = Bounds(),
        coast_publish_s: float = 0.1,
        fix_headers: tuple[str, ...] = ("R", "T"),
    ) -> None:
        self.parser = parser
        self.frame = frame
        self.body_map = body_map
        self.bounds = bounds
        self.coast_publish_s = coast_publish_s
        self.fix_headers = fix_headers
        self.tracker = Tracker(body_map, tracker_config)
        self.counts: Counter[str] = Counter()
        self.unknown_tags: OrderedDict[str, int] = OrderedDict()  # most recent last, bounded
        self._last_pub: dict[str, float] = {}  # "tag:<id>" / "body:<name>" -> monotonic time

    # --- input --------------------------------------------------------------------------------

    def on_line(self, raw: bytes, now: float, wall: float) -> LineOutcome:
        """One hub line (terminator stripped or not) received at ``now`` / ``wall``."""
        return self.begin_line(raw, now, wall).finish()

    def begin_line(self, raw: bytes, now: float, wall: float) -> "PendingLine":
        """`on_line` in two halves: the body pose the line makes (``.pose``) at once, the rest
        (the tag's own Kalman update, the fix and estimate messages) in ``.finish()``, which
        must come before the core takes anything else. The service sends the pose between the
        two: the controller acts on it."""
        self.counts["lines"] += 1
        result = self.parser.parse(raw)
        if isinstance(result, Ignored):
            self.counts[f"ignored_{result.header}"] += 1
            return PendingLine.done(LineOutcome(ignored=result.header))
        if not isinstance(result, HubFix):
            return PendingLine.done(self._reject(result.reason, result.detail))
        if result.header not in self.fix_headers:
            return PendingLine.done(self._reject(UNUSABLE_HEADER, result.header))
        x, y, z = self.frame.apply(result.x, result.y, result.z)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) or not self.bounds.contains(x, y):
            return PendingLine.done(self._reject(OUTSIDE_BOUNDS, f"{result.tag} at ({x:.2f}, {y:.2f}) m"))
        if not self.body_map.is_known(result.tag):
            self.unknown_tags[result.tag] = self.unknown_tags.pop(result.tag, 0) + 1
            while len(self.unknown_tags) > MAX_UNKNOWN_TAGS_SHOWN:
                self.unknown_tags.popitem(last=False)
            return PendingLine.done(self._reject(UNKNOWN_TAG, result.tag))
        self.counts["fixes"] += 1
        fix = self.tracker.begin_fix(result.tag, x, y, now)
        self.counts[fix.verdict] += 1
        self._last_pub[f"tag:{result.tag}"] = now
        pose = pose_message(fix.body, wall) if fix.body is not None else None
        if pose is not None:
            self._last_pub[f"body:{pose.body}"] = now

        def finish() -> LineOutcome:
            outcome = fix.finish()
            return LineOutcome(
                fix=TagFix(t=wall, tag=result.tag, x_m=x, y_m=y, z_m=z, header=result.header,
                           hub_time_s=result.hub_time_s, line=result.line),
                estimate=tag_estimate(outcome.tag, wall), pose=pose, verdict=outcome.verdict,
                text=f"{result.tag} {outcome.verdict}")

        return PendingLine(pose, finish)

    def _reject(self, reason: str, detail: str = "") -> LineOutcome:
        self.counts["rejected"] += 1
        self.counts[f"reject_{reason}"] += 1
        return LineOutcome(rejected=reason, text=detail)

    def on_command(self, robot: str, msg: VelocityCommand, now: float) -> bool:
        """A command received on ``cmd/<robot>`` at ``now``; its TTL counts from receipt."""
        if msg.robot != robot:
            self.counts["commands_mismatched"] += 1
            return False
        return self.tracker.on_command(robot, msg.v_m_s, msg.omega_rad_s, msg.ttl_s, now)

    def on_odometry(self, robot: str, msg: Odometry, now: float) -> bool:
        """A sample received on ``odom/<robot>`` at ``now``: the robot's motion between fixes."""
        if msg.robot != robot:
            self.counts["odometry_mismatched"] += 1
            return False
        return self.tracker.on_odometry(robot, msg.x_m, msg.y_m, msg.theta_rad, msg.segment, now)

    def on_force(self, robot: str, msg: Force, now: float) -> bool:
        """A plate reading received on ``force/<robot>`` at ``now``: True if its contact moved the box."""
        if msg.robot != robot:
            self.counts["force_mismatched"] += 1
            return False
        return self.tracker.on_force(robot, msg.force_n, now, msg.stale)

    # --- coasting -----------------------------------------------------------------------------

    def on_tick(self, now: float, wall: float) -> list[TagEstimate | Pose2D]:
        """Estimates and poses of tags and bodies without a fix for ``coast_publish_s``,
        predicted to ``now`` (stale ones at most once per STALE_REPEAT_S)."""
        out: list[TagEstimate | Pose2D] = []
        for tag in self.body_map.tags:
            key = f"tag:{tag}"
            if self._due(key, now):
                state = self.tracker.tag_state(tag, now)
                if state is not None and (not state.stale or now - self._last_pub[key] >= STALE_REPEAT_S):
                    out.append(tag_estimate(state, wall))
                    self._last_pub[key] = now
        for body in self.body_map.bodies:
            key = f"body:{body.name}"
            if self._due(key, now):
                pose = self.tracker.body_state(body.name, now)
                if pose is not None and (not pose.stale or now - self._last_pub[key] >= STALE_REPEAT_S):
                    out.append(pose_message(pose, wall))
                    self._last_pub[key] = now
        return out

    def _due(self, key: str, now: float) -> bool:
        last = self._last_pub.get(key)
        # 0.75: a tick every coast_publish_s must not skip every other one on timing jitter
        return last is not None and now - last >= 0.75 * self.coast_publish_s

    # --- status -------------------------------------------------------------------------------

    def bodies_fresh(self, now: float) -> bool:
        """Every body has a pose that is not stale."""
        for body in self.body_map.bodies:
            state = self.tracker.body_state(body.name, now)
            if state is None or state.stale:
                return False
        return True

    def _odometry_detail(self, name: str, now: float) -> dict:
        """For a robot that ever sent odometry: whether it moves the filter now, its age."""
        track = self.tracker.odometry.get(name)
        if track is None or track.last is None:
            return {}
        return {"odometry": "used" if track.usable(now) else "unused", "odometry_age_s": round(now - track.last.t_s, 3)}

    def detail(self, now: float) -> dict:
        bodies = {}
        for body in self.body_map.bodies:
            s = self.tracker.body_state(body.name, now)
            bodies[body.name] = None if s is None else {
                "x_m": round(s.x_m, 3), "y_m": round(s.y_m, 3), "theta_deg": round(math.degrees(s.theta_rad), 1),
                "sigma_xy_m": round(math.sqrt(max(s.cov[0], s.cov[4])), 3),
                "sigma_theta_deg": round(math.degrees(math.sqrt(s.cov[8])), 2),
                "age_s": round(s.age_s, 3), "stale": s.stale,
                **self._odometry_detail(body.name, now),
            }
        tags = {}
        for tag in self.body_map.tags:
            s = self.tracker.tag_state(tag, now)
            tags[tag] = None if s is None else {"age_s": round(s.age_s, 3), "stale": s.stale}
        references = {}
        for tag, (rx, ry) in self.body_map.reference_positions().items():
            s = self.tracker.tag_state(tag, now)
            # a reference tag far from where it is configured means a wrong UWB_* frame setting
            references[tag] = None if s is None else round(math.hypot(s.x_m - rx, s.y_m - ry), 3)
        return {
            "lines": dict(self.counts),
            "tracker": dict(self.tracker.counts),
            "bodies": bodies,
            "tags": tags,
            "reference_error_m": references,
            "unknown_tags": dict(self.unknown_tags),
        }
