"""Path geometry for the line controller: multi-segment polylines and circles, validated from a
`clusterbus.Path.v1` message, and a tracker that turns the box centre into the line
controller's inputs (thesis §2.3 Fig. 2.6 and the circle "path generator" of §4.2).

For a point p the tracker gives the path bearing φ_B (the direction of travel at the closest
point), the signed crosstrack e_CT — the distance from the path, **negative when p is to the
right of the path** (thesis Fig. 4.3), positive to the left — the signed curvature κ (1/m,
positive turning left / counter-clockwise), and the lookahead point a given arc length ahead.

Polylines: segment i runs from point i to point i+1; crosstrack and bearing are those of the
infinite line through the current segment (the thesis's line controller). The tracker advances
to the next segment when the box passes the end of the current one (its projection goes beyond
the segment's end point) and reports `done` when it passes the end of the last one; done is
latched. With a turn-in radius R it advances at each corner R·sin(|Δφ|/2) early (Δφ the corner's
turn): a box that cannot turn on the spot starts its turn there and, turning at radius R,
crosses the corner's bisector halfway round, as far inside the corner as it then runs past the
next segment's line, R·(1 − cos(Δφ/2)) each way, instead of overshooting by R. Circles (centre,
radius, direction) are closed: the closest point on the circle gives the tangent bearing in the
direction of travel, and they are never done.

Pure geometry: no I/O, no clock. Validation raises `PathError` with the reason, never returns a
path that could produce a NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from schemas.messages import Path
from services.scalar import wrap_angle
from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M

# A path may run a little past the workspace's edges (e.g. a line drawn edge to edge), but a
# point 20 m outside is a typo or a unit error (millimetres), not a plan.
WORKSPACE_MARGIN_M = 20.0
MIN_SEGMENT_M = 0.01
MIN_RADIUS_M = 0.25  # below the UWB's ±0.3 m a circle is noise
MAX_POINTS = 1000


class PathError(ValueError):
    """A path that cannot be followed; the message says why."""


@dataclass(frozen=True, slots=True)
class Polyline:
    points: tuple[tuple[float, float], ...]
    lengths: tuple[float, ...]  # of each segment, m
    tangents: tuple[tuple[float, float], ...]  # unit direction of each segment
    bearings: tuple[float, ...]  # atan2 of each tangent, rad

    kind = "polyline"


@dataclass(frozen=True, slots=True)
class Circle:
    cx: float
    cy: float
    radius_m: float
    clockwise: bool

    kind = "circle"


@dataclass(frozen=True, slots=True)
class PathPoint:
    """What the line controller needs about the path at the box centre."""

    bearing_rad: float  # φ_B: direction of travel of the path at the closest point
    crosstrack_m: float  # e_CT: negative right of the path, positive left
    curvature_1_m: float  # κ: + turning left (CCW), − turning right; 0 on a straight segment
    closest_xy: tuple[float, float]  # the closest point of the (current segment's) line
    lookahead_xy: tuple[float, float]  # the point `lookahead_m` further along the path
    lookahead_bearing_rad: float  # φ_B at the lookahead point
    lookahead_curvature_1_m: float  # κ at the lookahead point
    segment: int  # active segment (0 for a circle)
    done: bool  # the box has passed the end of an open path


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def _in_bounds(x: float, y: float, margin: float = WORKSPACE_MARGIN_M) -> bool:
    return abs(x) <= WORKSPACE_HALF_X_M + margin and abs(y) <= WORKSPACE_HALF_Y_M + margin


def polyline(points: list[list[float]] | tuple) -> Polyline:
    """A validated polyline from [[x, y], ...] in metres."""
    if points is None or len(points) < 2:
        raise PathError(f"a polyline needs at least 2 points, got {0 if points is None else len(points)}")
    if len(points) > MAX_POINTS:
        raise PathError(f"a polyline has at most {MAX_POINTS} points, got {len(points)}")
    pts: list[tuple[float, float]] = []
    for i, p in enumerate(points):
        if len(p) != 2 or not _finite(*p):
            raise PathError(f"point {i} {p!r} is not two finite numbers [x, y]")
        if not _in_bounds(*p):
            raise PathError(
                f"point {i} ({p[0]:g}, {p[1]:g}) m is more than {WORKSPACE_MARGIN_M:g} m outside the "
                f"{2 * WORKSPACE_HALF_X_M:g} x {2 * WORKSPACE_HALF_Y_M:g} m workspace (metres, not millimetres?)"
            )
        pts.append((float(p[0]), float(p[1])))
    lengths, tangents, bearings = [], [], []
    for i in range(len(pts) - 1):
        dx, dy = pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1]
        length = math.hypot(dx, dy)
        if length < MIN_SEGMENT_M:
            raise PathError(f"segment {i} (point {i} to {i + 1}) has zero length ({length:.4f} m < {MIN_SEGMENT_M} m)")
        lengths.append(length)
        tangents.append((dx / length, dy / length))
        bearings.append(wrap_angle(math.atan2(dy, dx)))  # atan2 may give −π
    return Polyline(tuple(pts), tuple(lengths), tuple(tangents), tuple(bearings))


def circle(center: list[float] | tuple, radius_m: float, clockwise: bool) -> Circle:
    """A validated circle: centre [x, y] in metres, radius in metres, direction seen from above."""
    if center is None or len(center) != 2 or not _finite(*center):
        raise PathError(f"a circle needs center [x, y] of two finite numbers, got {center!r}")
    if radius_m is None or not _finite(radius_m):
        raise PathError(f"a circle needs a finite radius_m, got {radius_m!r}")
    if radius_m <= 0:
        raise PathError(f"radius_m must be > 0, got {radius_m:g}")
    if radius_m < MIN_RADIUS_M:
        raise PathError(f"radius_m {radius_m:g} m is below {MIN_RADIUS_M} m, inside the UWB's position noise")
    if not isinstance(clockwise, bool):
        raise PathError("a circle needs clockwise true or false (its direction seen from above)")
    cx, cy = float(center[0]), float(center[1])
    for x, y in ((cx - radius_m, cy - radius_m), (cx + radius_m, cy + radius_m)):
        if not _in_bounds(x, y):
            raise PathError(
                f"circle centre ({cx:g}, {cy:g}) radius {radius_m:g} m reaches more than {WORKSPACE_MARGIN_M:g} m "
                f"outside the workspace"
            )
    return Circle(cx, cy, float(radius_m), clockwise)


def path_from_message(msg: Path) -> Polyline | Circle:
    """Validate a `clusterbus.Path.v1` message into geometry; raises PathError with the reason."""
    if msg.kind == "polyline":
        extra = [n for n in ("center", "radius_m", "clockwise") if getattr(msg, n) is not None]
        if extra:
            raise PathError(f"a polyline takes points only, not {', '.join(extra)}")
        return polyline(msg.points)
    if msg.kind == "circle":
        if msg.points is not None:
            raise PathError("a circle takes center, radius_m and clockwise, not points")
        return circle(msg.center, msg.radius_m, msg.clockwise)
    raise PathError(f"unknown path kind {msg.kind!r}: use polyline or circle")


def path_to_message(path: Polyline | Circle, t: float) -> Path:
    """The message form of a validated path (what a get on control/path returns)."""
    if isinstance(path, Polyline):
        return Path(t=t, kind="polyline", points=[list(p) for p in path.points])
    return Path(t=t, kind="circle", center=[path.cx, path.cy], radius_m=path.radius_m, clockwise=path.clockwise)


def distance_to_path(path: Polyline | Circle, x: float, y: float) -> float:
    """The signed distance from (x, y) to the nearest point of the path, + to the left of the
    direction of travel: what a run's crosstrack against the truth is. A polyline's first and
    last segments run on past its ends (off the start or past the end is off the line, not
    away from an end point); at a corner, the nearer leg counts — unlike `PathTracker`'s
    crosstrack, which is to the segment being steered along, so a box turning inside a corner
    early is off the old leg's line but close to the new one."""
    if isinstance(path, Circle):
        return (-1.0 if path.clockwise else 1.0) * (path.radius_m - math.hypot(x - path.cx, y - path.cy))
    best = math.inf
    last = len(path.lengths) - 1
    for i, ((ax, ay), (tx, ty), length) in enumerate(zip(path.points, path.tangents, path.lengths)):
        along = (x - ax) * tx + (y - ay) * ty
        if i > 0:
            along = max(along, 0.0)
        if i < last:
            along = min(along, length)
        distance = math.hypot(x - (ax + along * tx), y - (ay + along * ty))
        if distance < abs(best):
            best = math.copysign(distance, -(x - ax) * ty + (y - ay) * tx)
    return best


class PathTracker:
    """Follows one path: keeps the active segment of a polyline (advancing past segment ends,
    latching done at the end) and evaluates the path at the box centre."""

    def __init__(self, path: Polyline | Circle) -> None:
        self.path = path
        self.segment = 0
        self.done = False
        self._radial = (1.0, 0.0)  # last radial direction, for a box exactly at a circle's centre

    def update(self, x: float, y: float, lookahead_m: float, turn_in_radius_m: float = 0.0) -> PathPoint:
        """The path at box centre (x, y), as `ahead`; first it may advance the segment (at a
        corner R·sin(|Δφ|/2) early for a turn-in radius R) or latch done."""
        if isinstance(self.path, Polyline):
            self._advance(x, y, turn_in_radius_m)
        return self.ahead(x, y, lookahead_m)

    def ahead(self, x: float, y: float, lookahead_m: float) -> PathPoint:
        """The path at box centre (x, y) on the active segment, its lookahead point
        ``lookahead_m`` further along; advances nothing."""
        if isinstance(self.path, Circle):
            return self._circle(x, y, lookahead_m)
        return self._polyline(x, y, lookahead_m)

    def _advance(self, x: float, y: float, turn_in_radius_m: float) -> None:
        p = self.path
        last = len(p.lengths) - 1
        while not self.done:
            i = self.segment
            ex, ey = p.points[i + 1]
            tx, ty = p.tangents[i]
            early = turn_in_radius_m * abs(math.sin(0.5 * wrap_angle(p.bearings[i + 1] - p.bearings[i]))) if i < last else 0.0
            if (x - ex) * tx + (y - ey) * ty <= -early:  # not yet past the end of segment i (less the turn-in)
                break
            if i == last:
                self.done = True
            else:
                self.segment += 1

    def _polyline(self, x: float, y: float, lookahead_m: float) -> PathPoint:
        p = self.path
        i = self.segment
        ax, ay = p.points[i]
        tx, ty = p.tangents[i]
        along = (x - ax) * tx + (y - ay) * ty
        crosstrack = -(x - ax) * ty + (y - ay) * tx  # onto the left normal (−ty, tx)
        closest = (ax + along * tx, ay + along * ty)
        j, s = self._walk(i, along, lookahead_m)
        jx, jy = p.points[j]
        jtx, jty = p.tangents[j]
        look = (jx + s * jtx, jy + s * jty)
        return PathPoint(p.bearings[i], crosstrack, 0.0, closest, look, p.bearings[j], 0.0, i, self.done)

    def _walk(self, i: int, along: float, distance_m: float) -> tuple[int, float]:
        """From ``along`` on segment i, ``distance_m`` further along the path, clamped at its end:
        (segment, along it)."""
        p = self.path
        last = len(p.lengths) - 1
        j, s, remaining = i, along, distance_m
        while remaining > p.lengths[j] - s and j < last:
            remaining -= p.lengths[j] - s
            j, s = j + 1, 0.0
        return j, min(s + remaining, p.lengths[j]) if j == last else s + remaining

    def bearing_ahead(self, x: float, y: float, distance_m: float) -> float:
        """The path's bearing ``distance_m`` along it from the box centre's closest point on the
        active segment (a circle's tangent there); advances nothing."""
        return self.ahead(x, y, distance_m).lookahead_bearing_rad

    def _circle(self, x: float, y: float, lookahead_m: float) -> PathPoint:
        c = self.path
        rx, ry = x - c.cx, y - c.cy
        rho = math.hypot(rx, ry)
        if rho > 1e-9:
            self._radial = (rx / rho, ry / rho)
        ux, uy = self._radial
        sign = -1.0 if c.clockwise else 1.0  # CCW travel turns left: κ > 0
        tx, ty = -sign * uy, sign * ux  # tangent in the direction of travel
        # left normal of the travel direction is −sign·radial: inside is left for CCW travel
        crosstrack = sign * (c.radius_m - rho)
        closest = (c.cx + c.radius_m * ux, c.cy + c.radius_m * uy)
        ang = math.atan2(uy, ux) + sign * lookahead_m / c.radius_m
        look = (c.cx + c.radius_m * math.cos(ang), c.cy + c.radius_m * math.sin(ang))
        kappa = sign / c.radius_m
        bearing = wrap_angle(math.atan2(ty, tx))
        look_bearing = wrap_angle(math.atan2(math.cos(ang) * sign, -math.sin(ang) * sign))
        return PathPoint(bearing, crosstrack, kappa, closest, look, look_bearing, kappa, 0, False)
