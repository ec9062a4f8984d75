"""A robot's own odometry (`odom/<robot>`) as the tracker's motion input: where the robot's
dead reckoning says it has moved, in its own body frame, between any two moments.

`OdometryTrack` keeps the last two samples of the current segment (a sample of a new segment
drops the old ones: increments mean something only within one) and answers `pose_at(t)`, the
odometry-frame pose at ``t``: interpolated between the two samples, or extrapolated from the
newer one at their rate — fixes arrive between SIPs. It is usable from the second sample of a
segment until ``stale_s`` after the newest one; then the tracker falls back to the commands.
`relative_pose(a, b)` is b in a's frame (a⁻¹ ∘ b on SE(2)), so a filter that adds the
increments of successive moments composes them exactly to the whole motion.

Pure: time is passed in; no I/O, no clock, nothing raises on a bad number (the tracker refuses
non-finite samples before they get here).
"""

from __future__ import annotations

import math
from typing import NamedTuple


class OdomPose(NamedTuple):
    t_s: float  # when the robot was there, on the tracker's clock (arrival less the link's latency)
    x_m: float  # odometry frame
    y_m: float
    theta_rad: float  # continuous within a segment


def relative_pose(a: OdomPose, b: OdomPose) -> tuple[float, float, float]:
    """(forward, left, turn) taking pose ``a`` to pose ``b``, in ``a``'s body frame."""
    dx, dy = b.x_m - a.x_m, b.y_m - a.y_m
    c, s = math.cos(a.theta_rad), math.sin(a.theta_rad)
    return c * dx + s * dy, -s * dx + c * dy, b.theta_rad - a.theta_rad


class OdometryTrack:
    """One robot's latest odometry samples of one segment."""

    __slots__ = ("stale_s", "segment", "last", "previous")

    def __init__(self, stale_s: float) -> None:
        self.stale_s = stale_s
        self.segment: int | None = None
        self.last: OdomPose | None = None
        self.previous: OdomPose | None = None

    def add(self, sample: OdomPose, segment: int) -> bool:
        """Take a sample; False if it starts a new segment (the old one's increments end)."""
        if segment != self.segment or self.last is None:
            self.segment, self.previous, self.last = segment, None, sample
            return False
        if sample.t_s <= self.last.t_s:  # read together with the last (a burst): the newer pose holds
            self.last = sample._replace(t_s=self.last.t_s)
        elif sample.t_s - self.last.t_s > self.stale_s:  # after a silence: no rate to extrapolate with yet
            self.previous, self.last = None, sample
        else:
            self.previous, self.last = self.last, sample
        return True

    def usable(self, now: float) -> bool:
        """Two samples of the segment, the newer one younger than ``stale_s``."""
        return self.previous is not None and self.last is not None and now - self.last.t_s <= self.stale_s

    def pose_at(self, t: float) -> OdomPose:
        """The odometry pose at ``t`` (call only when `usable`): on the line through the two
        samples, beyond the newer one at their rate (a constant twist, linearised)."""
        a, b = self.previous, self.last
        span = b.t_s - a.t_s
        k = (t - a.t_s) / span
        return OdomPose(t, a.x_m + k * (b.x_m - a.x_m), a.y_m + k * (b.y_m - a.y_m),
                        a.theta_rad + k * (b.theta_rad - a.theta_rad))

    def rates(self) -> tuple[float, float]:
        """Forward speed and turn rate between the two samples (m/s, rad/s)."""
        a, b = self.previous, self.last
        forward, _, turn = relative_pose(a, b)
        span = b.t_s - a.t_s
        return forward / span, turn / span

    def reset(self) -> None:
        self.segment = self.last = self.previous = None
