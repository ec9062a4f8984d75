"""The whole controller as one pure, deterministic object: `Controller.step(now_s, inputs)`.

The service calls it with what arrived on the bus; the simulator's experiment runner calls it
with simulated poses and forces, faster than real time. It never does I/O, never reads a clock
(time is `now_s`, the caller's monotonic seconds, the same clock as every `received_s`), never
returns a NaN, and commands zero motion whenever it cannot be sure of the box and robots.

Inputs (`ControllerInputs`, plain dataclasses of floats):

* `box`, `robot1`, `robot2`: `PoseInput(x_m, y_m, theta_rad, received_s, vx_m_s, vy_m_s,
  omega_rad_s, stale, cov_xy)` in the global frame (conventions in `kinematics`); rates may be
  None (the box's are then estimated from successive poses); `stale` is the estimator's own
  flag; `cov_xy`, the position's covariance (xx, xy, yy), may be None (the box's sets how far
  ahead the best law aims: `laws.lookahead_distance`).
* `force1`, `force2`: `ForceInput(force_n, received_s, stale)`, plate compression positive.
* `estop_engaged`, `estop_reason`: the latched e-stop.

Outputs (`ControllerOutputs`): mode and reason, the command per robot (`RobotCommand(v_m_s,
omega_rad_s)`), both loops' requests and the selection between them, desired and measured
cluster, θ_D, ψ, e_CT, bearing, curvature, lookahead point, T_O, levers, desired and measured
forces, integrator states.

Modes, from the task's states (`task.TaskMachine`): **idle** (no path) → **approaching**
(robots go round the box to their slots behind it; v and ω from the position loop; also a
re-forming while transporting) → **engaging** (creep onto the box until both plates feel it) →
**pushing** (v from the force loop, ω from the position loop; with the hybrid law both from
both, through the selection over the cluster's rates) → **disengaging** (back off to
`disengage_m`, when it is set) → **done** (the box passed the end of an open path; latched until
a new path). A cluster in formation at its first tick starts pushing. **stopped**: e-stop
engaged, a pose older than `pose_stale_s` (0.5 s) or flagged stale, a force older than
`force_stale_s` (1.5 s) or flagged stale, a non-finite input, a degenerate cluster, or a plate
force over `force_limit_n`, or a body estimated more than `geofence_m` (0.5 m) past the
workspace's edge, or a plate that lost the box while pushing (`contact_lost_n` for longer than
`contact_grace_s`). Whatever the law asks, no speed closes on the other robot within
`min_separation_m`. Stopped and idle/done command v = ω = 0 at once (no ramp), reset the force
integrators, hold the crosstrack integral, and say why in `reason`; stopped resumes by itself
only when the cause clears (e-stop released, fresh data, force back under the limit) — except
the geofence, which holds until a new path is put (the cluster would push on outward), and a
lost contact, which does too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from schemas.messages import Path as PathMessage
from services.controller import laws, task
from services.controller.kinematics import (
    ClusterVars,
    DegenerateClusterError,
    RobotPair,
    forward_position,
    forward_velocity,
    inverse_position,
)
from services.controller.params import ControllerParams
from services.controller.paths import Circle, PathPoint, PathTracker, Polyline, path_from_message
from services.scalar import wrap_angle
from services.workspace import WORKSPACE_HALF_X_M, WORKSPACE_HALF_Y_M

MODES = ("idle", "approaching", "engaging", "pushing", "disengaging", "done", "stopped")
DT_MAX_S = 0.5  # a longer gap between steps is integrated as this (no jump after a pause)
BOX_RATE_TAU_S = 0.3  # low-pass of the box's yaw rate when the pose carries none
APPROACH_GAP_M = 0.05  # the task's approach ends with the plates this short of the box
ENGAGE_SQUARE_RAD = 0.1  # engaging: creep onto the box only this square to it (6°)
DISENGAGE_TOL_M = 0.02  # backed off: within this of the stand-off
DISENGAGE_V_MIN_M_S = 0.05  # backing off never slower than this, so it arrives
CORNER_MIN_RAD = 0.35  # a polyline's turn ahead smaller than this (20°) moves no contact points


@dataclass(frozen=True, slots=True)
class PoseInput:
    x_m: float
    y_m: float
    theta_rad: float
    received_s: float  # caller's monotonic clock at receipt
    vx_m_s: float | None = None
    vy_m_s: float | None = None
    omega_rad_s: float | None = None
    stale: bool = False
    cov_xy: tuple[float, float, float] | None = None  # the position's covariance (xx, xy, yy), m²


def position_cov(cov) -> tuple[float, float, float] | None:
    """`PoseInput.cov_xy` of a pose's row-major 3x3 covariance over (x, y, θ); None unless it has
    nine entries."""
    return (cov[0], cov[1], cov[4]) if len(cov) == 9 else None


@dataclass(frozen=True, slots=True)
class ForceInput:
    force_n: float
    received_s: float
    stale: bool = False


@dataclass(slots=True)
class ControllerInputs:
    box: PoseInput | None = None
    robot1: PoseInput | None = None
    robot2: PoseInput | None = None
    force1: ForceInput | None = None
    force2: ForceInput | None = None
    estop_engaged: bool = False
    estop_reason: str = ""


@dataclass(frozen=True, slots=True)
class RobotCommand:
    v_m_s: float
    omega_rad_s: float


STOP = RobotCommand(0.0, 0.0)


@dataclass(slots=True)  # not frozen: one is built every tick, and frozen costs 4x (5 µs) to build
class ControllerOutputs:
    t_s: float
    mode: str
    reason: str
    law: str
    robot1: RobotCommand
    robot2: RobotCommand
    loops: tuple[laws.LoopOutputs, laws.LoopOutputs] | None = None
    selection: laws.Selection | None = None
    desired: ClusterVars | None = None
    measured: ClusterVars | None = None
    measured_rates: ClusterVars | None = None
    theta_d_rad: float | None = None
    psi_rad: float | None = None
    crosstrack_m: float | None = None
    bearing_rad: float | None = None
    curvature_1_m: float | None = None
    lookahead_xy: tuple[float, float] | None = None
    torque_nm: float | None = None
    segment: int = 0
    lever_m: tuple[float, float] | None = None
    force_desired_n: tuple[float, float] = (0.0, 0.0)
    force_measured_n: tuple[float, float] = (0.0, 0.0)  # 0.0 where no reading has arrived
    integrators: dict[str, float] = field(default_factory=dict)
    task_state: str = ""  # services.controller.task's state ("" while idle)


def _finite_pose(p: PoseInput) -> bool:
    # One sum: NaN and ±inf carry through it (one that overflows is refused too: no pose is
    # 1e308 m away), and `v or 0.0` is 0.0 only for a missing rate (or a zero one). A third of
    # the cost of a check per number, six times a tick.
    return math.isfinite(p.x_m + p.y_m + p.theta_rad + p.received_s
                         + (p.vx_m_s or 0.0) + (p.vy_m_s or 0.0) + (p.omega_rad_s or 0.0))


class Controller:
    """The cluster-space box-pushing controller. Not thread-safe (the service serializes it)."""

    def __init__(self, params: ControllerParams | None = None, path: Polyline | Circle | PathMessage | None = None) -> None:
        self._params = params if params is not None else ControllerParams()
        self._params.validate()
        self._tracker: PathTracker | None = None
        self._crosstrack_i = laws.CrosstrackIntegral()
        self._force_pi = (laws.ForcePI(), laws.ForcePI())
        self._saturated = [(False, False), (False, False)]  # (high, low) of the last command
        self._v_prev = [0.0, 0.0]
        self._last_now: float | None = None
        self._formed = False  # hysteresis: in formation (pushing) or not (approaching)
        self._closing = [False, False]  # approach phase per robot: staging (False) or closing in
        self._box_prev: PoseInput | None = None
        self._box_omega_est = 0.0
        self._fenced: str | None = None  # why the geofence stopped the cluster, until a new path
        self._task = task.TaskMachine()
        self._waypoints: list[tuple[float, float] | None] = [None, None]  # approach: each robot's next waypoint
        self._contacts: tuple[float, float] | None = None  # moving contact points: each slot's lever while pushing
        self._v_fwd = self._params.v_fwd_m_s  # this tick's push speed (laws.capture_speed)
        self._cornering = False  # a polyline's corner ahead or being turned (_contact_curvature) ...
        self._corner_sign = 0.0  # ... and its way, + left
        self.mode = "idle"
        self.reason = "no path"
        if path is not None:
            self.set_path(path)

    # --- configuration --------------------------------------------------------------------------

    @property
    def params(self) -> ControllerParams:
        return self._params

    def set_params(self, values: Mapping[str, Any] | ControllerParams) -> ControllerParams:
        """Change parameters (validated as a whole); raises ParamError and keeps the old ones."""
        new = values if isinstance(values, ControllerParams) else self._params.replace(values)
        new.validate()
        if new.law != self._params.law:
            self._crosstrack_i.reset()  # the two laws' integrals mean different things
        self._params = new
        return new

    @property
    def path(self) -> Polyline | Circle | None:
        return self._tracker.path if self._tracker is not None else None

    @property
    def geofence_reason(self) -> str | None:
        """Why the geofence holds the cluster stopped (until a new path), or None."""
        return self._fenced

    @property
    def segment(self) -> int:
        return self._tracker.segment if self._tracker is not None else 0

    def set_path(self, path: Polyline | Circle | PathMessage | None) -> None:
        """Follow a new path from its first segment (validated; raises PathError and keeps the
        old one). None clears it (idle)."""
        if isinstance(path, PathMessage):
            path = path_from_message(path)
        self._tracker = PathTracker(path) if path is not None else None
        self._crosstrack_i.reset()
        self._fenced = None
        self._task.reset()
        self._contacts = None
        self._corner_sign = 0.0

    # --- the tick ---------------------------------------------------------------------------------

    def step(self, now_s: float, inputs: ControllerInputs) -> ControllerOutputs:
        """One control tick at ``now_s`` (the caller's monotonic seconds)."""
        p = self._params
        dt = 0.0 if self._last_now is None else min(max(now_s - self._last_now, 0.0), DT_MAX_S)
        self._last_now = now_s
        box, r1, r2 = inputs.box, inputs.robot1, inputs.robot2
        forces = (inputs.force1, inputs.force2)
        f_meas = tuple(f.force_n if f is not None and math.isfinite(f.force_n) else 0.0 for f in forces)

        problem = self._data_problem(now_s, inputs)
        box_ok = box is not None and _finite_pose(box) and not box.stale and now_s - box.received_s <= p.pose_stale_s
        box_omega = self._box_omega(box) if box_ok else None

        measured = measured_rates = None
        if r1 is not None and r2 is not None and _finite_pose(r1) and _finite_pose(r2):
            robots = RobotPair(r1.x_m, r1.y_m, r1.theta_rad, r2.x_m, r2.y_m, r2.theta_rad)
            try:
                measured = forward_position(robots)
                if None not in (r1.vx_m_s, r1.vy_m_s, r1.omega_rad_s, r2.vx_m_s, r2.vy_m_s, r2.omega_rad_s):
                    measured_rates = forward_velocity(
                        robots, RobotPair(r1.vx_m_s, r1.vy_m_s, r1.omega_rad_s, r2.vx_m_s, r2.vy_m_s, r2.omega_rad_s)
                    )
            except DegenerateClusterError as exc:
                problem = problem or str(exc)

        if inputs.estop_engaged:
            reason = f"e-stop engaged: {inputs.estop_reason or 'no reason given'}"
            self._task.pause()
            return self._halt(now_s, "stopped", reason, measured, measured_rates, f_meas)
        if self._tracker is None:
            return self._halt(now_s, "idle", "no path", measured, measured_rates, f_meas)
        turn_in = p.turn_in_radius_m if p.law != "thesis" else 0.0
        point = self._tracker.update(box.x_m, box.y_m, p.lookahead_m, turn_in) if box_ok and not self._tracker.done else None
        aim_m = p.lookahead_m
        if point is not None and p.law != "thesis":
            aim_m = laws.lookahead_distance(point.bearing_rad, box.cov_xy, p.lookahead_m, p.lookahead_min_m,
                                            p.lookahead_noise_rad)
            if aim_m != p.lookahead_m:  # its lookahead point at the aim (for the display)
                point = self._tracker.ahead(box.x_m, box.y_m, aim_m)
        if self._tracker.done:
            self._task.finish_path(self._task_limits())
        if self._task.state in ("done", "aborted"):
            return self._halt(now_s, self._task.mode, self._task.reason, measured, measured_rates, f_meas, point)
        if self._fenced is None:
            self._fenced = self._outside_fence(inputs)
        if self._fenced is not None:
            return self._halt(now_s, "stopped", self._fenced, measured, measured_rates, f_meas, point)
        if problem is not None:
            self._task.pause()
            return self._halt(now_s, "stopped", problem, measured, measured_rates, f_meas, point)
        assert box is not None and r1 is not None and r2 is not None and measured is not None
        if self._task.state == "disengage":
            return self._disengage(now_s, dt, box, r1, r2, measured, measured_rates, f_meas)
        assert point is not None
        return self._active(now_s, dt, box, box_omega, r1, r2, measured, measured_rates, f_meas, point, aim_m)

    # --- pieces of the tick -------------------------------------------------------------------------

    def _data_problem(self, now_s: float, inputs: ControllerInputs) -> str | None:
        """Why the controller may not command motion, or None."""
        p = self._params
        for name, pose in (("box", inputs.box), ("robot1", inputs.robot1), ("robot2", inputs.robot2)):
            if pose is None:
                return f"no pose of {name} yet"
            if not _finite_pose(pose):
                return f"pose of {name} is not finite"
            if pose.stale:
                return f"pose of {name} is flagged stale by its estimator"
            age = now_s - pose.received_s
            if age > p.pose_stale_s:
                return f"stale pose: {name} is {age:.2f} s old (limit {p.pose_stale_s:g} s)"
        for name, force in (("robot1", inputs.force1), ("robot2", inputs.force2)):
            if force is None:
                return f"no force reading from {name} yet"
            if not (math.isfinite(force.force_n) and math.isfinite(force.received_s)):
                return f"force of {name} is not finite"
            if force.stale:
                return f"force plate of {name} is flagged stale"
            age = now_s - force.received_s
            if age > p.force_stale_s:
                return f"stale force: {name} is {age:.2f} s old (limit {p.force_stale_s:g} s)"
            if abs(force.force_n) > p.force_limit_n:
                return f"force over limit: {name} reads {force.force_n:.0f} N (limit {p.force_limit_n:g} N)"
        return None

    def _outside_fence(self, inputs: ControllerInputs) -> str | None:
        """Why the geofence stops the cluster (a finite pose past the workspace's edge by more
        than geofence_m), or None."""
        margin = self._params.geofence_m
        hx, hy = WORKSPACE_HALF_X_M + margin, WORKSPACE_HALF_Y_M + margin
        for name, pose in (("box", inputs.box), ("robot1", inputs.robot1), ("robot2", inputs.robot2)):
            if pose is not None and _finite_pose(pose) and (abs(pose.x_m) > hx or abs(pose.y_m) > hy):
                return (f"geofence: {name} at ({pose.x_m:.2f}, {pose.y_m:.2f}) m is more than {margin:g} m past "
                        f"the {2 * WORKSPACE_HALF_X_M:g} × {2 * WORKSPACE_HALF_Y_M:g} m workspace's edge; "
                        f"stopped until a new path is put")
        return None

    def _box_omega(self, box: PoseInput) -> float:
        """The box's yaw rate: from the pose, or estimated from successive headings."""
        if box.omega_rad_s is not None:
            self._box_prev = box
            return box.omega_rad_s
        prev = self._box_prev
        if prev is not None and box.received_s > prev.received_s:
            dt = box.received_s - prev.received_s
            raw = wrap_angle(box.theta_rad - prev.theta_rad) / dt
            alpha = dt / (BOX_RATE_TAU_S + dt)
            self._box_omega_est += alpha * (raw - self._box_omega_est)
        if prev is None or box.received_s > prev.received_s:
            self._box_prev = box
        return self._box_omega_est

    def _halt(
        self,
        now_s: float,
        mode: str,
        reason: str,
        measured: ClusterVars | None,
        measured_rates: ClusterVars | None,
        f_meas: tuple[float, ...],
        point: PathPoint | None = None,
    ) -> ControllerOutputs:
        """Zero commands at once; force loop reset; crosstrack integral held."""
        for pi in self._force_pi:
            pi.reset()
        self._v_prev = [0.0, 0.0]
        self._saturated = [(False, False), (False, False)]
        self.mode, self.reason = mode, reason
        return ControllerOutputs(
            t_s=now_s, mode=mode, reason=reason, law=self._params.law, robot1=STOP, robot2=STOP,
            measured=measured, measured_rates=measured_rates,
            crosstrack_m=point.crosstrack_m if point else None,
            bearing_rad=point.bearing_rad if point else None,
            curvature_1_m=point.curvature_1_m if point else None,
            lookahead_xy=point.lookahead_xy if point else None,
            segment=self.segment, force_measured_n=(f_meas[0], f_meas[1]), integrators=self._integrators(),
            task_state=self._task.state if self._tracker is not None else "",
        )

    def _integrators(self) -> dict[str, float]:
        return {
            "crosstrack_m_s": self._crosstrack_i.value_m_s,
            "force1_m_s": self._force_pi[0].integrator_m_s,
            "force2_m_s": self._force_pi[1].integrator_m_s,
        }

    def _active(
        self,
        now_s: float,
        dt: float,
        box: PoseInput,
        box_omega: float,
        r1: PoseInput,
        r2: PoseInput,
        measured: ClusterVars,
        measured_rates: ClusterVars | None,
        f_meas: tuple[float, ...],
        point: PathPoint,
        aim_m: float,
    ) -> ControllerOutputs:
        """Approaching or pushing: measure the robots against their slots behind the box, choose
        the mode, run the line controller (aiming ``aim_m`` ahead), the position loop and
        (pushing) the force loop, and turn the selected requests into rate-limited commands."""
        p = self._params
        bx, by, bth = box.x_m, box.y_m, box.theta_rad
        lever1 = laws.lever_arm(r1.x_m, r1.y_m, bx, by, bth)
        lever2 = laws.lever_arm(r2.x_m, r2.y_m, bx, by, bth)
        moving = self._moving_contacts()
        self._cornering = False
        if moving:
            band = self._contact_band()
            if self._formed:  # in formation while on the contact line, within the band, square enough
                errors, head_errors = _contact_errors(box, r1, r2, (lever1, lever2), band, p.formation_r_m,
                                                      p.formation_exit_m)
            else:  # into formation only at the slots being approached (hysteresis)
                targets = self._contacts if self._contacts is not None and self._task.state != "approach" else \
                    (-p.formation_d_m, p.formation_d_m)
                errors, head_errors = _slot_errors(
                    inverse_position(laws.formation_from_contacts(bx, by, bth, p.formation_r_m, *targets)), bth, r1, r2)
        else:
            desired = laws.formation_from_box(bx, by, bth, p.formation_r_m, p.formation_d_m)
            slots = inverse_position(desired)
            errors, head_errors = _slot_errors(slots, bth, r1, r2)
        formed = self._choose_mode(errors, head_errors)
        state = self._task.step(now_s, task.TaskView(formed, (f_meas[0], f_meas[1]), False), self._task_limits())
        if state == "aborted":
            return self._halt(now_s, "stopped", self._task.reason, measured, measured_rates, f_meas, point)
        pushing = formed and state in ("engage", "transport")  # engaging drives the push law into the box
        if moving:
            contacts = self._contact_slots(pushing, state, (lever1, lever2), band, self._contact_curvature(point, box), dt)
            desired = laws.formation_from_contacts(bx, by, bth, p.formation_r_m, *contacts)
            slots = inverse_position(desired)
        v_ref = max(0.0, 0.5 * (self._v_prev[0] + self._v_prev[1]))  # what the box is being pushed at
        self._v_fwd = p.v_fwd_m_s if p.law == "thesis" else self._push_speed(point, bth, pushing)
        theta_d, psi, omega_cmd, torque = self._line_control(point, dt, pushing, bth, box_omega, v_ref, lever1, lever2,
                                                             aim_m)
        f_des = laws.allocate_forces(torque, p.force_nominal_n, lever1, lever2, p.force_min_n, p.force_max_n, p.lever_min_m)

        if pushing and p.law == "hybrid":
            loops, requests, selection = self._hybrid_push(desired, measured, bth, omega_cmd, f_des, f_meas, dt, r1, r2,
                                                           box_omega)
        else:
            if pushing:
                motions = self._push_motions(desired, measured, bth, omega_cmd if p.law == "best" else box_omega, v_ref, r1, r2,
                                             box_omega)
                v_force = self._force_loop(f_des, f_meas, omega_cmd, lever1, lever2, dt)
                selection = laws.PUSHING
            else:
                motions = self._approach_motions(slots, box, r1, r2, plan=state == "approach")
                for pi in self._force_pi:
                    pi.reset()
                v_force = [0.0, 0.0]
                selection = laws.POSITIONING
            loops = (
                laws.LoopOutputs(motions[0].v_m_s, motions[0].omega_rad_s, v_force[0]),
                laws.LoopOutputs(motions[1].v_m_s, motions[1].omega_rad_s, v_force[1]),
            )
            requests = [laws.select(loops[0], selection), laws.select(loops[1], selection)]
        if pushing and state == "engage":
            requests = self._engage_requests(f_meas, bth, r1, r2)
        commands = self._commands(requests, pushing, dt, r1, r2)

        if pushing:
            self.mode = "pushing" if state == "transport" else "engaging"
            reason = self._push_reason(point) if state == "transport" else self._engage_reason(f_meas)
        else:
            self.mode, reason = "approaching", self._approach_reason(errors, head_errors)
        self.reason = reason
        return ControllerOutputs(
            t_s=now_s, mode=self.mode, reason=reason, law=p.law, robot1=commands[0], robot2=commands[1],
            loops=loops, selection=selection, desired=desired, measured=measured, measured_rates=measured_rates,
            theta_d_rad=theta_d, psi_rad=psi, crosstrack_m=point.crosstrack_m, bearing_rad=point.bearing_rad,
            curvature_1_m=point.curvature_1_m, lookahead_xy=point.lookahead_xy, torque_nm=torque, segment=point.segment,
            lever_m=(lever1, lever2), force_desired_n=f_des, force_measured_n=(f_meas[0], f_meas[1]),
            integrators=self._integrators(), task_state=state,
        )

    def _moving_contacts(self) -> bool:
        """Whether the slots move (laws.py's contact points that move): not for the thesis law."""
        return self._params.contact_points == "moving" and self._params.law != "thesis"

    def _contact_band(self) -> tuple[tuple[float, float], tuple[float, float]]:
        p = self._params
        return laws.contact_band(p.box_length_m / 2.0, p.contact_margin_m, p.contact_separation_m)

    def _contact_slots(self, pushing: bool, state: str, levers: tuple[float, float],
                       band: tuple[tuple[float, float], tuple[float, float]], curvature_1_m: float,
                       dt: float) -> tuple[float, float]:
        """The slots' levers this tick. The task's approach: at ±d. Pushing: they start where the
        robots touch and slide toward the levers the turn prefers, never more than
        contact_lead_m from the robots; re-forming (a robot left its band): at the preferred levers."""
        p = self._params
        if not pushing:
            if state == "approach" or self._contacts is None:
                self._contacts = None
                return -p.formation_d_m, p.formation_d_m
            self._contacts = self._preferred_contacts(band, curvature_1_m)  # re-forming: where the turn wants them
            return self._contacts
        if self._contacts is None:
            self._contacts = (laws.clamp(levers[0], *band[0]), laws.clamp(levers[1], *band[1]))
        preferred = self._preferred_contacts(band, curvature_1_m)
        self._contacts = tuple(
            laws.slide_contact(self._contacts[k], levers[k], preferred[k], band[k], p.contact_slide_m_s, p.contact_lead_m, dt)
            for k in (0, 1))
        return self._contacts

    def _contact_curvature(self, point: PathPoint, box: PoseInput) -> float:
        """The turn the contacts prepare for: a circle's curvature; on a polyline, from when a
        corner of more than CORNER_MIN_RAD comes within corner_ahead_m until the box heads within
        that of the path ahead, a turn of radius turn_in_radius_m its way."""
        p = self._params
        if point.curvature_1_m != 0.0 or p.corner_ahead_m <= 0.0 or p.turn_in_radius_m <= 0.0:
            return point.curvature_1_m
        assert self._tracker is not None
        ahead = self._tracker.bearing_ahead(box.x_m, box.y_m, p.corner_ahead_m)
        turn = wrap_angle(ahead - point.bearing_rad)
        if abs(turn) > CORNER_MIN_RAD:
            self._corner_sign = math.copysign(1.0, turn)
        elif abs(wrap_angle(ahead - box.theta_rad)) < CORNER_MIN_RAD:
            self._corner_sign = 0.0
        self._cornering = self._corner_sign != 0.0
        return self._corner_sign / p.turn_in_radius_m

    def _push_speed(self, point: PathPoint, bth: float, pushing: bool) -> float:
        """V_fwd of the best and hybrid laws: up to v_capture far from the path
        (`laws.capture_speed`), and v_capture while pushing round a corner until the box heads
        within CORNER_MIN_RAD of its new segment: the box turns by its inner robot slowing toward
        push_v_min, so the faster the push, the faster it can turn."""
        p = self._params
        if pushing and self._cornering and abs(wrap_angle(point.bearing_rad - bth)) > CORNER_MIN_RAD:
            return p.v_capture_m_s
        return laws.capture_speed(point.crosstrack_m, p.v_fwd_m_s, p.v_capture_m_s, p.capture_band_m)

    def _preferred_contacts(self, band: tuple[tuple[float, float], tuple[float, float]],
                            curvature_1_m: float) -> tuple[float, float]:
        p = self._params
        shift = laws.turn_shift(curvature_1_m, p.formation_r_m, p.formation_d_m, p.crab_max_rad, p.contact_shift_max_m)
        return laws.preferred_contacts(p.formation_d_m, shift, band)

    def _slots_centre_lever(self) -> float:
        """The slots' centre along the box (0 for fixed slots at ±d)."""
        if not self._moving_contacts() or self._contacts is None:
            return 0.0
        return 0.5 * (self._contacts[0] + self._contacts[1])

    def _steering_windows(self, desired: ClusterVars, omega: float,
                          v_push: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Each pusher's steering window off the box normal, (centre, half-width): around the
        crab angle that keeps its slot while the box turns at ω; ±push_heading_max_rad around
        the normal with fixed contact points."""
        p = self._params
        if not self._moving_contacts():
            return (0.0, p.push_heading_max_rad), (0.0, p.push_heading_max_rad)
        lc = self._slots_centre_lever()
        return tuple(laws.steering_window(laws.crab_angle(p.formation_r_m, omega, v_push - lever * omega, p.crab_max_rad),
                                          p.push_heading_max_rad, p.crab_max_rad)
                     for lever in (lc - desired.d, lc + desired.d))

    def _task_limits(self) -> task.TaskLimits:
        p = self._params
        return task.TaskLimits(p.contact_n, p.engage_hold_s, p.contact_lost_n, p.contact_grace_s, p.disengage_m)

    def _disengage(
        self, now_s: float, dt: float, box: PoseInput, r1: PoseInput, r2: PoseInput, measured: ClusterVars,
        measured_rates: ClusterVars | None, f_meas: tuple[float, ...],
    ) -> ControllerOutputs:
        """Disengaging: each robot backs straight off the box, square to it, until its plate is
        disengage_m from the back face; then done (zero commands)."""
        p = self._params
        requests, left = [], []
        for pose in (r1, r2):
            u = (pose.x_m - box.x_m) * math.cos(box.theta_rad) + (pose.y_m - box.y_m) * math.sin(box.theta_rad)
            to_go = p.disengage_m - (-u - p.formation_r_m)  # the plate's stand-off still to gain, m
            left.append(to_go)
            v = 0.0 if to_go <= DISENGAGE_TOL_M else -min(p.approach_v_max_m_s, max(DISENGAGE_V_MIN_M_S, p.k_approach * to_go))
            requests.append((v, laws.heading_rate(box.theta_rad, pose.theta_rad, p.k_heading, p.omega_max_rad_s)))
        view = task.TaskView(False, (f_meas[0], f_meas[1]), max(left) <= DISENGAGE_TOL_M)
        if self._task.step(now_s, view, self._task_limits()) == "done":
            return self._halt(now_s, "done", self._task.reason, measured, measured_rates, f_meas)
        for pi in self._force_pi:
            pi.reset()
        commands = self._commands(requests, False, dt, r1, r2)
        self.mode = "disengaging"
        self.reason = f"disengaging: {max(left[0], 0.0):.2f} / {max(left[1], 0.0):.2f} m still to back off"
        return ControllerOutputs(
            t_s=now_s, mode=self.mode, reason=self.reason, law=p.law, robot1=commands[0], robot2=commands[1],
            measured=measured, measured_rates=measured_rates, segment=self.segment,
            force_measured_n=(f_meas[0], f_meas[1]), integrators=self._integrators(), task_state="disengage",
        )

    # --- the steps of an active tick --------------------------------------------------------------

    def _choose_mode(self, errors: tuple[float, float], head_errors: tuple[float, float]) -> bool:
        """Pushing (True) or approaching, with hysteresis: into formation within formation_tol_m
        and formation_heading_tol_rad, out of it past formation_exit_m or twice the heading
        tolerance."""
        p = self._params
        if self._formed:
            if max(errors) > p.formation_exit_m or max(head_errors) > min(2 * p.formation_heading_tol_rad, math.pi):
                self._formed = False
        elif max(errors) <= p.formation_tol_m and max(head_errors) <= p.formation_heading_tol_rad:
            self._formed = True
        return self._formed

    def _line_control(
        self, point: PathPoint, dt: float, pushing: bool, bth: float, box_omega: float, v_ref: float,
        lever1: float, lever2: float, lookahead_m: float,
    ) -> tuple[float, float, float, float]:
        """The line controller: desired box heading θ_D, ψ, the cluster's turn-rate command
        (0 for the thesis law) and the torque on the box T_O."""
        p = self._params
        if p.law in ("best", "hybrid"):  # the hybrid law shares the best law's line controller
            contribution = self._crosstrack_i.step(point.crosstrack_m, dt if pushing else 0.0, p.k_i_ct, p.i_max_m, p.i_band_m)
            theta_d, psi = laws.best_line_heading(point.bearing_rad, point.crosstrack_m + contribution, lookahead_m, p.psi_max_rad)
            omega_ref = point.curvature_1_m * v_ref if p.curvature_ff else 0.0
            torque = laws.best_torque(theta_d, bth, omega_ref, box_omega, p.k_h, p.k_omega)
            slack = self._v_fwd - p.push_v_min_m_s
            if self._moving_contacts():  # each way, the robot that slows is the one on the turn's inside
                right = min(p.yaw_rate_max_rad_s, slack / max(-lever1, p.lever_min_m))
                left = min(p.yaw_rate_max_rad_s, slack / max(lever2, p.lever_min_m))
            else:
                right = left = min(p.yaw_rate_max_rad_s, slack / max(abs(lever1), abs(lever2), p.lever_min_m))
            omega_cmd = laws.clamp(laws.turn_rate_command(theta_d, bth, omega_ref, p.k_yaw, p.yaw_rate_max_rad_s), -right, left)
        else:
            theta_d, psi = laws.thesis_line_heading(point.bearing_rad, point.crosstrack_m, p.k_ct, p.psi_max_rad)
            omega_cmd = 0.0
            torque = laws.heading_torque(theta_d, bth, p.k_h)
        return theta_d, psi, omega_cmd, torque

    def _push_motions(
        self, desired: ClusterVars, measured: ClusterVars, bth: float, w_ff: float, v_ref: float,
        r1: PoseInput, r2: PoseInput, box_omega: float,
    ) -> list[laws.RobotMotion]:
        """The position loop while pushing: cluster errors → cluster velocities → J⁻¹ → each
        robot's heading and ω, the formation moving with the box."""
        cmd = self._push_cluster_rates(desired, measured, bth, w_ff, v_ref, box_omega)
        self._closing = [True, True]  # if the formation breaks, start from lined-up
        windows = self._steering_windows(desired, box_omega, max(v_ref, self._v_fwd))
        return self._drive_pushers(measured, cmd, bth, w_ff, r1, r2, windows)

    def _push_cluster_rates(self, desired: ClusterVars, measured: ClusterVars, bth: float, w_ff: float, v_ref: float,
                            box_omega: float) -> ClusterVars:
        """The cluster position loop's rates while pushing (global frame): the formation moving
        with the box, and only the errors along the box fed back."""
        p = self._params
        c, s = math.cos(bth), math.sin(bth)
        # the formation moves with the box: centre velocity V·n̂ + ω × (c − b) = V·n̂ − r·ω·â
        v_push = max(v_ref, self._v_fwd)
        # with moving contacts, V·n̂ − l_c·ω·n̂ − r·ω_O·â: the slots' centre l_c along the box, and the
        # box's own turn ω_O carrying them sideways (the command's ω is the turn asked for, noisier)
        w_side = box_omega if self._moving_contacts() else w_ff
        v_c = v_push - self._slots_centre_lever() * w_ff
        ff = ClusterVars(v_c * c + p.formation_r_m * w_side * s, v_c * s - p.formation_r_m * w_side * c, w_ff, 0.0, 0.0, 0.0)
        # before and round a corner the slots slide to where the turn wants them: no deadband to hold them
        deadband = 0.0 if self._cornering else p.slot_deadband_m
        return laws.cluster_velocity_command(desired, measured, ff, p.k_cluster_xy, p.k_cluster_theta, p.k_cluster_d, (-s, c),
                                             deadband)

    def _drive_pushers(self, measured: ClusterVars, cmd: ClusterVars, bth: float, omega_ff: float,
                       r1: PoseInput, r2: PoseInput,
                       windows: tuple[tuple[float, float], tuple[float, float]]) -> list[laws.RobotMotion]:
        """Cluster rates → J⁻¹ → each pusher's (v, ω), steering within its cone around the box
        normal turned by its crab angle."""
        p = self._params
        vx1, vy1, vx2, vy2 = laws.robot_velocities(measured, cmd)
        return [
            laws.drive_velocity(
                vx, vy, pose.theta_rad, bth, p.k_heading, p.omega_max_rad_s, p.speed_threshold_m_s, p.v_max_m_s,
                reverse=False, clamp_center_rad=bth + window[0], clamp_rad=window[1], omega_ff=omega_ff,
            )
            for (vx, vy), pose, window in (((vx1, vy1), r1, windows[0]), ((vx2, vy2), r2, windows[1]))
        ]

    def _hybrid_push(
        self, desired: ClusterVars, measured: ClusterVars, bth: float, omega_cmd: float,
        f_des: tuple[float, float], f_meas: tuple[float, ...], dt: float, r1: PoseInput, r2: PoseInput,
        box_omega: float,
    ) -> tuple[tuple[laws.LoopOutputs, laws.LoopOutputs], list[tuple[float, float]], laws.Selection]:
        """The hybrid law while pushing: both loops' cluster rates in the box frame, blended by
        the selection S, then J⁻¹ → every robot's v and ω from both. Each loop alone (S = 0, and
        S = 1 on push and turn) goes through the same map for the outputs' `loops`."""
        p = self._params
        # the push reference is V_fwd, not the last command: fed back through the push axis, that
        # would hold any speed the robots reached
        position = laws.rates_in_box_frame(self._push_cluster_rates(desired, measured, bth, omega_cmd, self._v_fwd, box_omega),
                                           bth)
        c, s = math.cos(bth), math.sin(bth)
        # the push axis's own position error (the cluster r behind the box centre: in contact), and
        # the box's turn about its centre seen at the cluster's, l_c along the box from it
        e_push = (desired.x - measured.x) * c + (desired.y - measured.y) * s
        centre_lever = -(measured.x - desired.x) * s + (measured.y - desired.y) * c
        position = position._replace(x=position.x + p.k_cluster_xy * e_push - centre_lever * omega_cmd)
        trims = self._force_trims(f_des, f_meas, dt)
        v_f, w_f = laws.force_cluster_rates(self._v_fwd, omega_cmd, trims[0], trims[1], measured.d,
                                            centre_lever + self._slots_centre_lever())
        windows = self._steering_windows(desired, box_omega, self._v_fwd)
        selection = laws.HybridSelection(p.hybrid_s_push, p.hybrid_s_turn)
        motions = {}
        for name, choice in (("hybrid", selection), ("position", laws.HybridSelection(0.0, 0.0)),
                             ("force", laws.HybridSelection(1.0, 1.0))):
            rates = laws.rates_in_global_frame(laws.hybrid_cluster_rates(position, v_f, w_f, choice), bth)
            vx1, vy1, vx2, vy2 = laws.robot_velocities(measured, rates)
            motions[name] = [
                laws.pusher_motion(vx, vy, pose.theta_rad, bth, rates.theta, p.k_heading, p.omega_max_rad_s,
                                   p.speed_threshold_m_s, p.v_max_m_s, window[1], window[0])
                for (vx, vy), pose, window in (((vx1, vy1), r1, windows[0]), ((vx2, vy2), r2, windows[1]))
            ]
        self._closing = [True, True]  # if the formation breaks, start from lined-up
        loops = tuple(laws.LoopOutputs(pm.v_m_s, pm.omega_rad_s, fm.v_m_s, fm.omega_rad_s)
                      for pm, fm in zip(motions["position"], motions["force"]))
        requests = [(m.v_m_s, m.omega_rad_s) for m in motions["hybrid"]]
        return loops, requests, laws.Selection(v=selection.push, omega=selection.turn)

    def _approach_motions(self, slots: RobotPair, box: PoseInput, r1: PoseInput, r2: PoseInput, plan: bool) -> list[laws.RobotMotion]:
        """The position loop while approaching: each robot's staged way into its slot (v and ω);
        with ``plan`` (the task's approach, not a re-forming), first round the box to behind it."""
        p = self._params
        bth = box.theta_rad
        gains = laws.ApproachGains(p.k_approach, p.approach_v_max_m_s, p.k_heading, p.omega_max_rad_s,
                                   p.approach_stage_m, p.approach_arrive_m, p.approach_lateral_ok_m)
        shape = task.BoxShape(p.box_depth_m / 2.0, p.box_length_m / 2.0, p.approach_clearance_m)
        motions = []
        self._waypoints = [None, None]
        if plan:  # stop the plates short of the box: engaging closes the gap with both robots there
            c, s = math.cos(bth), math.sin(bth)
            slots = slots._replace(x1=slots.x1 - APPROACH_GAP_M * c, y1=slots.y1 - APPROACH_GAP_M * s,
                                   x2=slots.x2 - APPROACH_GAP_M * c, y2=slots.y2 - APPROACH_GAP_M * s)
        for k, (pose, sx, sy) in enumerate(((r1, slots.x1, slots.y1), (r2, slots.x2, slots.y2))):
            waypoint = task.approach_waypoint(pose.x_m, pose.y_m, box.x_m, box.y_m, bth, task.ROBOT_SIDE[k], shape) if plan else None
            if waypoint is not None:
                self._waypoints[k], self._closing[k] = waypoint, False
                motions.append(laws.waypoint_motion(pose.x_m, pose.y_m, pose.theta_rad, *waypoint, gains))
                continue
            motion, self._closing[k] = laws.approach_motion(pose.x_m, pose.y_m, pose.theta_rad, sx, sy, bth, self._closing[k], gains)
            motions.append(motion)
        return motions

    def _force_loop(
        self, f_des: tuple[float, float], f_meas: tuple[float, ...], omega_cmd: float, lever1: float, lever2: float,
        dt: float,
    ) -> list[float]:
        """The force loop while pushing: each robot's v, the push speed plus its turn offset
        (best law) plus its plate-force PI's trim."""
        p = self._params
        offsets = laws.turn_speed_offsets(omega_cmd, lever1, lever2) if p.law == "best" else (0.0, 0.0)
        trims = self._force_trims(f_des, f_meas, dt)
        return [self._v_fwd + offsets[k] + trims[k] for k in (0, 1)]

    def _force_trims(self, f_des: tuple[float, float], f_meas: tuple[float, ...], dt: float) -> list[float]:
        """Each robot's plate-force PI trim, m/s; beyond the thesis law the integrators take
        only the differential (torque-making) error."""
        p = self._params
        e = (f_des[0] - f_meas[0], f_des[1] - f_meas[1])
        if p.law != "thesis":
            common = 0.5 * (e[0] + e[1]) * (1.0 - p.force_common_i)
            e_i = (e[0] - common, e[1] - common)
        else:
            e_i = e
        trims = []
        for k in (0, 1):
            high, low = self._saturated[k]
            trims.append(self._force_pi[k].step(e[k], e_i[k], dt, p.force_kp, p.force_ki, p.force_pi_v_max_m_s, high, low))
        return trims

    def _commands(self, requests: list[tuple[float, float]], pushing: bool, dt: float, r1: PoseInput,
                  r2: PoseInput) -> list[RobotCommand]:
        """The selected (v, ω) requests, clamped (a pusher never backs away from the box),
        rate-limited and guarded (no speed that closes on the other robot within
        min_separation_m, whatever the law asked); notes which way each saturated for the force
        PI's anti-windup."""
        p = self._params
        limited = [laws.rate_limit(self._v_prev[k], laws.clamp(requests[k][0], 0.0 if pushing else -p.v_max_m_s, p.v_max_m_s),
                                   p.accel_max_m_s2 * dt) for k in (0, 1)]
        guarded = task.separation_guard(((r1.x_m, r1.y_m, r1.theta_rad), (r2.x_m, r2.y_m, r2.theta_rad)),
                                        (limited[0], limited[1]), p.min_separation_m)
        commands = []
        for k in (0, 1):
            v_req, w = requests[k]
            v = guarded[k]
            self._saturated[k] = (v < v_req - 1e-9, v > v_req + 1e-9)
            self._v_prev[k] = v
            commands.append(RobotCommand(v, w))
        return commands

    def _push_reason(self, point: PathPoint) -> str:
        if isinstance(self.path, Polyline):
            return f"pushing along segment {point.segment}"
        return "pushing around the circle"

    def _engage_requests(self, f_meas: tuple[float, ...], bth: float, r1: PoseInput, r2: PoseInput) -> list[tuple[float, float]]:
        """Engaging: turn square to the box, creep onto it at push_v_min once square within
        ENGAGE_SQUARE_RAD (a robot turned further meets the face with a chassis corner before its
        plate), and stand once the plate feels it, so the first robot in contact does not push
        the box round before the other arrives; standing, it turns no more, as turning with the
        plate on the face swings a chassis corner into it."""
        p = self._params
        requests = []
        for force, pose in zip(f_meas, (r1, r2)):
            if force >= p.contact_n:
                requests.append((0.0, 0.0))
                continue
            square = abs(wrap_angle(bth - pose.theta_rad)) <= ENGAGE_SQUARE_RAD
            v = p.push_v_min_m_s if square else 0.0
            requests.append((v, laws.heading_rate(bth, pose.theta_rad, p.k_heading, p.omega_max_rad_s)))
        return requests

    def _engage_reason(self, f_meas: tuple[float, ...]) -> str:
        return (f"engaging: plates at {f_meas[0]:.0f} / {f_meas[1]:.0f} N, contact at "
                f"{self._params.contact_n:g} N on both for {self._params.engage_hold_s:g} s")

    def _approach_reason(self, errors: tuple[float, float], head_errors: tuple[float, float]) -> str:
        """A robot going round the box and where to, or the robot farther from its slot
        (distance plus heading error) and its phase."""
        for k, waypoint in enumerate(self._waypoints):
            if waypoint is not None:
                return f"approaching: robot{k + 1} going round the box, to ({waypoint[0]:.2f}, {waypoint[1]:.2f})"
        worst = 0 if errors[0] + head_errors[0] >= errors[1] + head_errors[1] else 1
        phase = "closing in" if self._closing[worst] else "lining up"
        return (f"approaching: robot{worst + 1} {phase}, {errors[worst]:.2f} m from its slot, "
                f"{math.degrees(head_errors[worst]):.0f}° off the box heading")


def _contact_errors(
    box: PoseInput, r1: PoseInput, r2: PoseInput, levers: tuple[float, float],
    band: tuple[tuple[float, float], tuple[float, float]], r_m: float, exit_m: float,
) -> tuple[tuple[float, float], tuple[float, float]]:
    """With moving contact points: each robot's distance from the box's contact line combined
    with how far it lies outside its band (m), and its heading's from the box's (rad, ≥ 0)."""
    c, s = math.cos(box.theta_rad), math.sin(box.theta_rad)
    errors = tuple(laws.contact_error((pose.x_m - box.x_m) * c + (pose.y_m - box.y_m) * s, levers[k], r_m, band[k], exit_m)
                   for k, pose in enumerate((r1, r2)))
    head_errors = (abs(wrap_angle(box.theta_rad - r1.theta_rad)), abs(wrap_angle(box.theta_rad - r2.theta_rad)))
    return errors, head_errors


def _slot_errors(
    slots: RobotPair, bth: float, r1: PoseInput, r2: PoseInput,
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Each robot's distance from its slot (m) and its heading's from the box's (rad, ≥ 0)."""
    errors = (math.hypot(slots.x1 - r1.x_m, slots.y1 - r1.y_m), math.hypot(slots.x2 - r2.x_m, slots.y2 - r2.y_m))
    head_errors = (abs(wrap_angle(bth - r1.theta_rad)), abs(wrap_angle(bth - r2.theta_rad)))
    return errors, head_errors
