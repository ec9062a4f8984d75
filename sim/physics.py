"""Top-down rigid-body physics of the lab (pymunk, SI units): the 4 m box on the floor, two
Pioneer 3-AT robots with compliant force plates, the 13 × 19 m workspace.

What is modelled, and why (see docs/simulator.md):

- **Box floor friction** is Coulomb friction spread along the box's length: ``n_friction_points``
  pivot joints from the static floor to points evenly spaced along the box, each a velocity
  constraint (``max_bias = 0``) whose impulse is capped at ``mu·m·g/n`` per step. Every point
  resists its own sliding, so pure translation needs ``mu·m·g`` and pure rotation about the
  centre ``mu·m·g·L/4`` (the midpoint rule is exact for that), and combined motion gets the
  proper coupled limit, not two independent caps.
- **Robots** follow commanded (v, ω) the way the Pioneer firmware does: the command is clamped
  to 0.7 m/s and 140°/s, the setpoint ramps with the firmware's acceleration limits, and the
  wheels drive the chassis towards it through a constraint to a kinematic "setpoint" body whose
  force is capped by wheel traction (``mu_wheel·m·g``) and yaw torque by traction × half track:
  a robot pushing harder than its wheels can grip stalls or slides, it is never a perfect
  velocity source. The robot's own 2 s watchdog stops it when commands stop arriving.
- **Force plates** are separate bodies on a groove (travel along the robot's forward axis only)
  held out by a spring and damper, with a limited rotation about z (the thesis's mount). The
  plate reading is the load through that mount, so it is physical, and with compliance the
  split of the push between the two robots is determinate (rigid pushers make it depend on
  the time step). Plates slide along the box face with Coulomb contact friction.

This module is pure: no clock, no I/O, no randomness. Time advances only through ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import pymunk
from pymunk._chipmunk_cffi import ffi as _ffi
from pymunk._chipmunk_cffi import lib as _cp  # private: used by _body_state and _plate_contacts alone

from services.scalar import clamp, wrap_angle
from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M

G = 9.81  # m/s²
ROBOTS = ("robot1", "robot2")
BODIES = ("robot1", "robot2", "box")

# collision types (for anyone adding handlers; contacts are read from the box's arbiters)
_BOX, _CHASSIS, _PLATE = 1, 2, 3


@dataclass(frozen=True)
class BoxParams:
    """The thesis's cardboard box (§3.2): 4.0 m long, 0.21 m deep, 13.6 kg."""

    length_m: float = 4.0
    depth_m: float = 0.21
    mass_kg: float = 13.6
    # 0.41 · 13.6 kg · 9.81 m/s² ≈ 54.7 N to slide it.
    mu_floor: float = 0.41
    n_friction_points: int = 8

    def slide_force_n(self) -> float:
        return self.mu_floor * self.mass_kg * G

    def turn_torque_nm(self) -> float:
        return self.mu_floor * self.mass_kg * G * self.length_m / 4.0


@dataclass(frozen=True)
class PlateParams:
    """Vernier FP-BTA plate (28 × 32 × 5 cm) on a compliant mount at the robot's front."""

    width_m: float = 0.28
    thickness_m: float = 0.05
    mass_kg: float = 1.0
    mount_x_m: float = 0.284  # plate centre at rest, robot frame (front face 0.254 + mount 0.03)
    # The contact's compliance: the mount in series with the box's cardboard wall (a box of
    # paper and Styrofoam gives a few millimetres under a push). 27 N, half the box's friction,
    # compresses it 9 mm; the measured force is this spring's (and damper's) load.
    stiffness_n_m: float = 3_000.0
    damping_n_s_m: float = 60.0
    travel_m: float = 0.08  # hard stop: beyond 240 N the mount bottoms out
    rotation_limit_rad: float = math.radians(15.0)
    rot_stiffness_nm_rad: float = 2.0  # weak centring: the plate aligns flush with the box face
    rot_damping_nm_s: float = 0.05
    mu_contact: float = 0.4  # plate face on cardboard: the robots can slide along the box

    @property
    def face_x_m(self) -> float:
        """Robot-frame x of the plate's front face at rest (where it touches the box)."""
        return self.mount_x_m + self.thickness_m / 2.0


@dataclass(frozen=True)
class RobotParams:
    """Pioneer 3-AT with equipment (its manual and ARIA's p3at.p)."""

    length_m: float = 0.508
    width_m: float = 0.497
    mass_kg: float = 12.0
    v_max_m_s: float = 0.7
    omega_max_rad_s: float = math.radians(140.0)
    accel_m_s2: float = 0.3  # ARIA TransAccel / TransDecel 300 mm/s²
    rot_accel_rad_s2: float = math.radians(100.0)  # ARIA RotAccel / RotDecel 100°/s²
    mu_wheel: float = 0.6  # rubber tyres on the lab floor
    track_m: float = 0.59  # effective skid-steer track
    watchdog_s: float = 2.0  # the robot halts after 2 s without a command, resumes on the next
    plate: PlateParams = field(default_factory=PlateParams)

    def traction_n(self) -> float:
        return self.mu_wheel * self.mass_kg * G

    def yaw_torque_nm(self) -> float:
        return self.traction_n() * self.track_m / 2.0


@dataclass(frozen=True)
class WorkspaceParams:
    """The 13 × 19 m test area (the UWB receivers' coverage), origin at its centre: the size the
    controller's geofence and path checks use. It has no walls: the box starting at y = −7.5
    already spans y −9.5 … −5.5. ``contains`` tells an experiment whether a body has left the
    tracked area."""

    size_x_m: float = 2 * WORKSPACE_HALF_X_M
    size_y_m: float = 2 * WORKSPACE_HALF_Y_M

    def contains(self, x_m: float, y_m: float) -> bool:
        return abs(x_m) <= self.size_x_m / 2.0 and abs(y_m) <= self.size_y_m / 2.0

    def overrun_m(self, x_m: float, y_m: float) -> float:
        """How far (x, y) lies past the nearest edge, metres (0 inside)."""
        return max(abs(x_m) - self.size_x_m / 2.0, abs(y_m) - self.size_y_m / 2.0, 0.0)


@dataclass(frozen=True)
class PhysicsParams:
    box: BoxParams = field(default_factory=BoxParams)
    robot: RobotParams = field(default_factory=RobotParams)
    workspace: WorkspaceParams = field(default_factory=WorkspaceParams)
    # 120 Hz: steps four and eight times finer give the same push (tests/sim/test_physics.py)
    # and the same closed-loop figures within their seed-to-seed spread (docs/simulator.md)
    dt_s: float = 1.0 / 120.0
    iterations: int = 20


@dataclass(frozen=True)
class BodyPose:
    """A body's planar pose and rates in the global frame (theta: its forward direction)."""

    x_m: float
    y_m: float
    theta_rad: float
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    omega_rad_s: float = 0.0

    def local_to_world(self, fwd_m: float, left_m: float) -> tuple[float, float]:
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return self.x_m + c * fwd_m - s * left_m, self.y_m + s * fwd_m + c * left_m


@dataclass(frozen=True)
class ContactTruth:
    """Ground truth of one plate's contact with the box over the last step."""

    in_contact: bool
    force_n: float  # normal contact force on the plate face, N
    lever_m: float | None  # contact point along the box from its centre, + toward its left end
    # the rate the plate does work on the box, W: its whole contact force on the box (normal and
    # friction) times the box's velocity at the contact point; negative when the box drags it
    power_w: float = 0.0
    chassis_power_w: float = 0.0  # the same for the robot's chassis, when a corner touches the box


@dataclass
class _Robot:
    name: str
    params: RobotParams
    body: pymunk.Body
    setpoint: pymunk.Body  # kinematic: the velocity the wheels drive towards
    plate: pymunk.Body
    plate_shape: pymunk.Shape
    spring: pymunk.DampedSpring
    cmd_v: float = 0.0
    cmd_omega: float = 0.0
    last_cmd_s: float | None = None
    v_set: float = 0.0  # ramped setpoint, robot frame
    omega_set: float = 0.0
    commands: int = 0
    drive_key: tuple[float, float, float] | None = None  # (v_set, ω_set, heading) last applied


class LabPhysics:
    """The simulated lab floor. Place the bodies with ``start``, send ``command``s, ``step``."""

    def __init__(self, params: PhysicsParams, box: BodyPose, robot1: BodyPose, robot2: BodyPose) -> None:
        self.params = params
        self.time_s = 0.0
        space = pymunk.Space()
        space.iterations = params.iterations
        space.collision_slop = 0.001  # metres: pymunk's default 0.1 is meant for pixels
        space.damping = 1.0  # top-down: no air drag; the floor is the friction joints
        self.space = space
        self.box = self._add_box(params.box, box)
        self.robots = {
            "robot1": self._add_robot("robot1", params.robot, robot1, group=1),
            "robot2": self._add_robot("robot2", params.robot, robot2, group=2),
        }
        self._contacts: dict[str, ContactTruth] | None = None
        self._arbiter_sums = {name: [0.0, 0.0, 0.0, 0.0] for name in self.robots}
        self._visit_arbiter = self._arbiter_visitor()

    # --- building ------------------------------------------------------------------------------

    def _add_box(self, bp: BoxParams, pose: BodyPose) -> pymunk.Body:
        # Box frame: x along the pushing normal (its depth), y along its length.
        size = (bp.depth_m, bp.length_m)
        body = pymunk.Body(bp.mass_kg, pymunk.moment_for_box(bp.mass_kg, size))
        _set_pose(body, pose)
        shape = pymunk.Poly.create_box(body, size)
        shape.collision_type = _BOX
        shape.friction = 1.0  # the pair's friction is the product; plates and chassis set theirs
        self.space.add(body, shape)
        n = bp.n_friction_points
        cap = bp.mass_kg * G * bp.mu_floor / n
        for i in range(n):
            s = (i + 0.5) * bp.length_m / n - bp.length_m / 2.0
            joint = pymunk.PivotJoint(self.space.static_body, body, (0.0, 0.0), (0.0, s))
            joint.max_bias = 0.0  # velocity-only: friction never pulls the box back to a place
            joint.max_force = cap
            self.space.add(joint)
        return body

    def _add_robot(self, name: str, rp: RobotParams, pose: BodyPose, group: int) -> _Robot:
        pp = rp.plate
        size = (rp.length_m, rp.width_m)
        body = pymunk.Body(rp.mass_kg, pymunk.moment_for_box(rp.mass_kg, size))
        _set_pose(body, pose)
        chassis = pymunk.Poly.create_box(body, size)
        chassis.collision_type = _CHASSIS
        chassis.friction = 0.5
        chassis.filter = pymunk.ShapeFilter(group=group)
        setpoint = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        _set_pose(setpoint, pose)
        drive = pymunk.PivotJoint(setpoint, body, (0.0, 0.0), (0.0, 0.0))
        drive.max_bias = 0.0
        drive.max_force = rp.traction_n()
        yaw = pymunk.GearJoint(setpoint, body, 0.0, 1.0)
        yaw.max_bias = 0.0
        yaw.max_force = rp.yaw_torque_nm()

        plate_size = (pp.thickness_m, pp.width_m)
        plate = pymunk.Body(pp.mass_kg, pymunk.moment_for_box(pp.mass_kg, plate_size))
        px, py = pose.local_to_world(pp.mount_x_m, 0.0)
        plate.position = (px, py)
        plate.angle = pose.theta_rad
        plate.velocity = body.velocity_at_local_point((pp.mount_x_m, 0.0))
        plate.angular_velocity = body.angular_velocity
        plate_shape = pymunk.Poly.create_box(plate, plate_size)
        plate_shape.collision_type = _PLATE
        plate_shape.friction = pp.mu_contact
        plate_shape.filter = pymunk.ShapeFilter(group=group)
        # The plate slides back along the robot's x axis (up to the travel), never forward of rest.
        groove = pymunk.GrooveJoint(body, plate, (pp.mount_x_m - pp.travel_m, 0.0), (pp.mount_x_m, 0.0), (0.0, 0.0))
        spring = pymunk.DampedSpring(
            body, plate, (pp.mount_x_m - 0.2, 0.0), (0.0, 0.0), 0.2, pp.stiffness_n_m, pp.damping_n_s_m
        )
        turn_limit = pymunk.RotaryLimitJoint(body, plate, -pp.rotation_limit_rad, pp.rotation_limit_rad)
        centring = pymunk.DampedRotarySpring(body, plate, 0.0, pp.rot_stiffness_nm_rad, pp.rot_damping_nm_s)
        self.space.add(body, chassis, setpoint, drive, yaw, plate, plate_shape, groove, spring, turn_limit, centring)
        robot = _Robot(name, rp, body, setpoint, plate, plate_shape, spring)
        robot.v_set = pose.vx_m_s * math.cos(pose.theta_rad) + pose.vy_m_s * math.sin(pose.theta_rad)
        robot.omega_set = pose.omega_rad_s
        self._drive_setpoint(robot)
        return robot

    # --- commands and stepping -----------------------------------------------------------------

    def command(self, robot: str, v_m_s: float, omega_rad_s: float) -> None:
        """A (v, ω) command arriving at the robot now; clamped to the robot's limits. A
        non-finite value is ignored (the firmware would reject the packet)."""
        r = self.robots[robot]
        if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
            return
        rp = r.params
        r.cmd_v = min(max(v_m_s, -rp.v_max_m_s), rp.v_max_m_s)
        r.cmd_omega = min(max(omega_rad_s, -rp.omega_max_rad_s), rp.omega_max_rad_s)
        r.last_cmd_s = self.time_s
        r.commands += 1

    def watchdog_tripped(self, robot: str) -> bool:
        r = self.robots[robot]
        return r.last_cmd_s is None or self.time_s - r.last_cmd_s > r.params.watchdog_s

    def step(self) -> None:
        """Advance one time step (``params.dt_s``)."""
        dt = self.params.dt_s
        now = self.time_s
        for r in self.robots.values():
            rp = r.params
            if r.last_cmd_s is None or now - r.last_cmd_s > rp.watchdog_s:
                target_v, target_w = 0.0, 0.0
            else:
                target_v, target_w = r.cmd_v, r.cmd_omega
            if target_v != r.v_set:
                dv = rp.accel_m_s2 * dt
                r.v_set += clamp(target_v - r.v_set, -dv, dv)
            if target_w != r.omega_set:
                dw = rp.rot_accel_rad_s2 * dt
                r.omega_set += clamp(target_w - r.omega_set, -dw, dw)
            self._drive_setpoint(r)
        self.space.step(dt)
        self.time_s += dt
        self._contacts = None

    def advance(self, duration_s: float) -> None:
        """Step until ``duration_s`` more has passed (whole steps; never overshoots by one)."""
        end = self.time_s + duration_s - 1e-9
        while self.time_s < end:
            self.step()

    def _drive_setpoint(self, r: _Robot) -> None:
        # The setpoint body moves the way the wheels want the chassis to. Both joints act on
        # velocities only (max_bias 0, anchors at the centres), so where the setpoint body
        # drifts to does not matter; only its velocity, along the chassis's heading.
        # Skipped while nothing changed: a heading change under 1e-4 rad moves the drive
        # direction by at most 0.07 mm/s at 0.7 m/s.
        angle = _body_state(r.body)[2]
        key = r.drive_key
        if key is not None and key[0] == r.v_set and key[1] == r.omega_set and abs(key[2] - angle) < 1e-4:
            return
        r.drive_key = (r.v_set, r.omega_set, angle)
        r.setpoint.velocity = (r.v_set * math.cos(angle), r.v_set * math.sin(angle))
        r.setpoint.angular_velocity = r.omega_set

    def _plate_contacts(self) -> dict[str, ContactTruth]:
        """Each plate's contact with the box over the last step, from the box's arbiters: the
        normal impulse only (the friction part slides the plate along the box, not into it)."""
        if self._contacts is None:
            sums = self._arbiter_sums
            for totals in sums.values():
                totals[:] = (0.0, 0.0, 0.0, 0.0)
            _cp.cpBodyEachArbiter(self.box._body, self._visit_arbiter, _ffi.NULL)
            dt = self.params.dt_s
            self._contacts = {
                name: ContactTruth(impulse > 0.0, impulse / dt, moment / impulse if impulse > 0 else None, work / dt,
                                   chassis_work / dt)
                for name, (impulse, moment, work, chassis_work) in sums.items()
            }
        return self._contacts

    def _arbiter_visitor(self):
        """The C callback for `_plate_contacts`: one box arbiter into its robot's sums (impulse,
        moment, work, chassis work). Through chipmunk's own calls, not pymunk's Arbiter: the
        same numbers without a Python object per arbiter, shape and vector."""
        box = self.box._body
        plates = {r.plate_shape._shape: self._arbiter_sums[r.name] for r in self.robots.values()}
        chassis = {shape._shape: self._arbiter_sums[r.name] for r in self.robots.values() for shape in r.body.shapes}
        shape_a, shape_b = _ffi.new("cpShape *[1]"), _ffi.new("cpShape *[1]")

        @_ffi.callback("void(cpBody *, cpArbiter *, void *)")
        def visit(_body, arbiter, _data) -> None:
            _cp.cpArbiterGetShapes(arbiter, shape_a, shape_b)
            a, b = shape_a[0], shape_b[0]
            totals = plates.get(a) or plates.get(b)
            j = _cp.cpArbiterTotalImpulse(arbiter)
            if totals is None:
                totals = chassis.get(a) or chassis.get(b)
                point = _midpoint(_cp.cpArbiterGetContactPointSet(arbiter)) if totals is not None else None
                if point is not None:
                    v = _cp.cpBodyGetVelocityAtWorldPoint(box, point)
                    totals[3] += j.x * v.x + j.y * v.y
                return
            n = _cp.cpArbiterGetNormal(arbiter)
            jn = abs(j.x * n.x + j.y * n.y)
            if jn <= 0.0:
                return
            point = _midpoint(_cp.cpArbiterGetContactPointSet(arbiter))
            if point is not None:
                totals[1] += jn * _cp.cpBodyWorldToLocal(box, point).y
                # the box's arbiters list the box's shape first; the impulse is the one on it
                v = _cp.cpBodyGetVelocityAtWorldPoint(box, point)
                totals[2] += j.x * v.x + j.y * v.y
            totals[0] += jn

        return visit

    # --- reading --------------------------------------------------------------------------------

    def pose(self, name: str) -> BodyPose:
        x, y, angle, vx, vy, omega = _body_state(self.box if name == "box" else self.robots[name].body)
        return BodyPose(x, y, wrap_angle(angle), vx, vy, omega)

    def poses(self) -> dict[str, BodyPose]:
        return {name: self.pose(name) for name in BODIES}

    def plate_compression_m(self, robot: str) -> float:
        r = self.robots[robot]
        local = r.body.world_to_local(r.plate.position)
        return r.params.plate.mount_x_m - local.x

    def plate_force_n(self, robot: str) -> float:
        """What the plate's load cell carries: the spring and damper force through the mount,
        along the robot's forward axis (compression positive, as the Vernier plate reports)."""
        r = self.robots[robot]
        pp = r.params.plate
        bx, by, angle, bvx, bvy, w = _body_state(r.body)
        px, py, _angle, pvx, pvy, _omega = _body_state(r.plate)
        c, s = math.cos(angle), math.sin(angle)
        dx, dy = px - bx, py - by
        compression = pp.mount_x_m - (c * dx + s * dy)
        # plate velocity relative to the chassis point under it (v + ω × r), along robot x
        rel_x, rel_y = pvx - (bvx - w * dy), pvy - (bvy + w * dx)
        compression_rate = -(rel_x * c + rel_y * s)
        return pp.stiffness_n_m * compression + pp.damping_n_s_m * compression_rate

    def contact(self, robot: str) -> ContactTruth:
        """Ground truth of ``robot``'s plate against the box during the last step."""
        return self._plate_contacts()[robot]

    def touching(self) -> set[tuple[str, str]]:
        """The pairs of parts in contact after the last step, as ("robot1 chassis", "box"),
        ("robot1 plate", "box") or ("robot1 …", "robot2 …"): what a collision count reads."""
        part = {self.box.shapes.__iter__().__next__(): "box"}
        for r in self.robots.values():
            part[r.plate_shape] = f"{r.name} plate"
            part.update({shape: f"{r.name} chassis" for shape in r.body.shapes})
        pairs: set[tuple[str, str]] = set()

        def visit(arbiter: pymunk.Arbiter) -> None:
            a, b = (part.get(shape) for shape in arbiter.shapes)
            if a and b and arbiter.contact_point_set.points:
                pairs.add(tuple(sorted((a, b))))  # type: ignore[arg-type]

        for body in (self.box, *(r.body for r in self.robots.values()), *(r.plate for r in self.robots.values())):
            body.each_arbiter(visit)
        return pairs

    def setpoint(self, robot: str) -> tuple[float, float]:
        """The robot firmware's ramped (v, ω) setpoint."""
        r = self.robots[robot]
        return r.v_set, r.omega_set


def _midpoint(point_set) -> tuple[float, float] | None:
    """The mean of a chipmunk contact point set's points, each halfway between the two shapes'
    surfaces; None for a set of none."""
    points = point_set.points[0:point_set.count]
    if not points:
        return None
    n = 2 * len(points)
    return sum(p.pointA.x + p.pointB.x for p in points) / n, sum(p.pointA.y + p.pointB.y for p in points) / n


def _set_pose(body: pymunk.Body, pose: BodyPose) -> None:
    body.position = (pose.x_m, pose.y_m)
    body.angle = pose.theta_rad
    body.velocity = (pose.vx_m_s, pose.vy_m_s)
    body.angular_velocity = pose.omega_rad_s


def _body_state(body: pymunk.Body) -> tuple[float, float, float, float, float, float]:
    """(x, y, angle, vx, vy, ω) of ``body``, the numbers its pymunk properties give, read from
    chipmunk through pymunk's own cffi binding. The properties cost a Python property call and
    a Vec2d each, and the physics reads bodies several times a step. Pymunk's private API is used
    here and by `_plate_contacts` alone (pinned in constraints.txt; tests/sim/test_physics.py
    fails when an upgrade changes it)."""
    b = body._body
    p, v = _cp.cpBodyGetPosition(b), _cp.cpBodyGetVelocity(b)
    return p.x, p.y, _cp.cpBodyGetAngle(b), v.x, v.y, _cp.cpBodyGetAngularVelocity(b)


def formation_poses(
    box: BodyPose, d_m: float, params: PhysicsParams | None = None, *, gap_m: float = 0.0
) -> dict[str, BodyPose]:
    """Robots square behind the box, plates touching its back face (``gap_m`` short of it),
    robot 1 on the right of the pushing direction and robot 2 on the left, each ``d_m`` from
    the cluster centre (thesis Fig. 2.4/4.2; the controller's formation puts them there too)."""
    params = params or PhysicsParams()
    back = params.box.depth_m / 2.0 + params.robot.plate.face_x_m + gap_m
    out = {}
    for name, side in (("robot1", -1.0), ("robot2", 1.0)):  # box-frame y: + is the box's left
        x, y = box.local_to_world(-back, side * d_m)
        out[name] = BodyPose(x, y, box.theta_rad)
    return out


def with_params(params: PhysicsParams, **changes: float) -> PhysicsParams:
    """Convenience for experiment flags: ``mass_kg``, ``mu_floor`` change the box."""
    box_changes = {k: v for k, v in changes.items() if k in ("mass_kg", "mu_floor", "length_m")}
    return replace(params, box=replace(params.box, **box_changes))
