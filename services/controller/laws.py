"""The control laws of the cluster-space box pusher (thesis §2.3, Figs. 2.3–2.6, appendix A.3),
each a small pure function (or a small state holder with an explicit `step(dt)`), testable
alone against closed-form answers.

Signs, once for all: angles and yaw rates counter-clockwise positive; crosstrack e_CT negative
to the right of the path; a positive box torque T_O turns the box left (CCW). Lever arms are
measured along the box from its centre, positive toward the box's left end: robot 1 (on the
right) has a negative lever arm, so pushing harder with robot 1 turns the box left —
T_O = −(l1·F1 + l2·F2), which is d·(F1 − F2) for the symmetric formation l1 = −d, l2 = +d.

Decoupled, as in the thesis: each robot's forward velocity comes from the force loop and its
angular velocity from the cluster position loop. `LoopOutputs` keeps both loops' answers for
both axes and `Selection` picks per axis (1 = force loop, 0 = position loop). The hybrid law
(thesis §5.1, after Neumann and Kitts 2016) selects earlier, on the cluster's rates in the box
frame (`HybridSelection`, `hybrid_cluster_rates`), so that through J⁻¹ each robot's v and ω
come from both loops.

No I/O, no clock: time steps are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.controller.kinematics import ClusterVars, inverse_velocity
from services.scalar import clamp, wrap_angle

HALF_PI = 0.5 * math.pi


# --- formation ---------------------------------------------------------------------------------


def formation_from_box(box_x: float, box_y: float, box_theta: float, r_m: float, d_m: float) -> ClusterVars:
    """Desired cluster from the box pose (Fig. 2.5, A.3 `descluster`): the cluster centre r_m
    behind the box centre along its pushing normal, θc = the box heading, d from configuration,
    φ1 = φ2 = 0 (both robots square to the box)."""
    return ClusterVars(box_x - r_m * math.cos(box_theta), box_y - r_m * math.sin(box_theta), box_theta, d_m, 0.0, 0.0)


def lever_arm(x: float, y: float, box_x: float, box_y: float, box_theta: float) -> float:
    """Where a robot at (x, y) pushes along the box: its offset from the box centre along the box's
    long axis, + toward the box's left end (robot 1 is negative), metres."""
    return -(x - box_x) * math.sin(box_theta) + (y - box_y) * math.cos(box_theta)


# --- contact points that move (thesis §5.1: "altering the robots' contact positions") ------------
#
# Beyond the thesis's fixed slots at ±d, each robot's contact point is a lever l_i along the
# box's back face that the controller chooses (`ControllerParams.contact_points = "moving"`):
#
# * a safe band: |l_i| ≤ L/2 − margin (the plate stays on the face), robot 1 right of robot 2
#   with l2 − l1 ≥ s_min (the separation guard's distance and a margin);
# * the slot follows where the robot touches: never more than a lead from the robot's own lever,
#   and within that it slides toward the preferred lever at a slow rate, so that a shift along
#   the face is a planned slide while pushing; only the distance from the face, the heading and
#   leaving the band count as formation errors (a robot out of its band re-forms, at the
#   preferred levers);
# * the preferred levers come from the turn: a box turning at ω about a point 1/|κ| to its side
#   carries a robot r behind its face sideways at r·|ω|, so the robot keeps its contact only by
#   heading off the box normal by its crab angle α_i = atan(r/(1/|κ| + λ_i)), λ_i its lever toward
#   the turn's outside: the inner robot needs the most. Within ±α_max that needs
#   λ_in ≥ r/tan α_max − 1/|κ|, so the pair shifts outward by max(0, r/tan α_max − 1/|κ| + d)
#   (at most a limit), which also gives the inner robot more speed: v_i = V − l_i·ω.


def formation_from_contacts(box_x: float, box_y: float, box_theta: float, r_m: float, lever1_m: float,
                            lever2_m: float) -> ClusterVars:
    """Desired cluster for contact levers l1 < l2 (`formation_from_box` is l1 = −d, l2 = +d): the
    centre r_m behind the box centre along its normal and (l1 + l2)/2 along its face, d =
    (l2 − l1)/2, θc = the box heading, φ1 = φ2 = 0."""
    lc = 0.5 * (lever1_m + lever2_m)
    c, s = math.cos(box_theta), math.sin(box_theta)
    return ClusterVars(box_x - r_m * c - lc * s, box_y - r_m * s + lc * c, box_theta, 0.5 * (lever2_m - lever1_m), 0.0, 0.0)


def contact_band(half_length_m: float, margin_m: float, separation_m: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Each robot's band of levers, ((lo1, hi1), (lo2, hi2)): on the face within ``margin_m`` of
    its ends, and room for the other robot ``separation_m`` away on its own side."""
    edge = half_length_m - margin_m
    return (-edge, edge - separation_m), (-edge + separation_m, edge)


def turn_shift(curvature_1_m: float, r_m: float, d_m: float, crab_max_rad: float, shift_max_m: float) -> float:
    """How far the pair's contacts shift along the face toward the turn's outside (signed lever,
    + toward the box's left end) so that the inner robot's crab angle atan(r/(1/|κ| + λ_in))
    stays within ``crab_max_rad``: max(0, r/tan α_max − 1/|κ| + d), at most ``shift_max_m``. A
    left turn (κ > 0) has its outside on the right (−), a right turn on the left (+)."""
    if curvature_1_m == 0.0 or crab_max_rad <= 0.0:
        return 0.0
    need = r_m / math.tan(crab_max_rad) - 1.0 / abs(curvature_1_m) + d_m
    return -math.copysign(clamp(need, 0.0, shift_max_m), curvature_1_m)


def preferred_contacts(d_m: float, shift_m: float, band: tuple[tuple[float, float], tuple[float, float]]) -> tuple[float, float]:
    """The levers the slots slide toward: ∓d plus the turn's shift, each within its band."""
    return clamp(-d_m + shift_m, *band[0]), clamp(d_m + shift_m, *band[1])


def slide_contact(slot_m: float, lever_m: float, preferred_m: float, band: tuple[float, float], slide_m_s: float,
                 lead_m: float, dt_s: float) -> float:
    """One robot's slot lever after ``dt_s``: toward ``preferred_m`` at ``slide_m_s``, then kept
    within ``lead_m`` of where the robot touches (``lever_m``: the slot follows it) and within
    its band."""
    slot = rate_limit(slot_m, preferred_m, slide_m_s * dt_s)
    return clamp(clamp(slot, lever_m - lead_m, lever_m + lead_m), *band)


def crab_angle(r_m: float, omega_rad_s: float, v_forward_m_s: float, crab_max_rad: float) -> float:
    """The heading off the box normal that keeps a robot r_m behind the box face on its contact
    while the box turns at ω: its contact point moves at (v, −r·ω) in (normal, face) axes, so
    α = atan2(−r·ω, v), limited to ±crab_max_rad (v at least 1 cm/s)."""
    return clamp(math.atan2(-r_m * omega_rad_s, max(v_forward_m_s, 0.01)), -crab_max_rad, crab_max_rad)


def steering_window(crab_rad: float, cone_rad: float, limit_rad: float) -> tuple[float, float]:
    """The headings (off the box normal) a pusher may steer within, as (centre, half-width): the
    cone ±cone_rad around its crab angle, cut to ±limit_rad (the plate's turn)."""
    limit = max(limit_rad, cone_rad)
    lo, hi = max(crab_rad - cone_rad, -limit), min(crab_rad + cone_rad, limit)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def contact_error(normal_m: float, lever_m: float, r_m: float, band: tuple[float, float], exit_m: float) -> float:
    """What counts as out of formation for a moving contact, m: the distance from the contact
    line r_m behind the box centre (``normal_m`` the robot's coordinate along the box normal
    from the box centre); a lever outside its band counts as ``exit_m`` plus how far outside."""
    outside = max(band[0] - lever_m, 0.0, lever_m - band[1])
    return exit_m + outside if outside > 0.0 else abs(normal_m + r_m)


# --- cluster position loop (Fig. 2.3, A.3 heading blocks) --------------------------------------


def deadband(x: float, width: float) -> float:
    """``x`` moved toward zero by ``width`` (zero inside ±width)."""
    return x - width if x > width else x + width if x < -width else 0.0


def cluster_velocity_command(
    desired: ClusterVars,
    measured: ClusterVars,
    feedforward: ClusterVars,
    k_xy: float,
    k_theta: float,
    k_d: float,
    lateral_axis: tuple[float, float] | None = None,
    deadband_m: float = 0.0,
) -> ClusterVars:
    """Cluster errors → cluster velocity command, Ċ = Ċ_ff + K·(C_des − C) (Fig. 2.3), angle
    errors conditioned into (−π, π]. With ``lateral_axis`` (a unit vector) only the part of the
    position error along it is fed back, less ``deadband_m`` (and the spacing error d likewise):
    while pushing, the distance to the box along its normal belongs to the force loop, and a
    plate gripping the box (contact friction) only slides along it for a large correction — a
    small one would drag the box sideways instead."""
    ex, ey = desired.x - measured.x, desired.y - measured.y
    ed = desired.d - measured.d
    if lateral_axis is not None:
        ax, ay = lateral_axis
        along = deadband(ex * ax + ey * ay, deadband_m)
        ex, ey = along * ax, along * ay
        ed = deadband(ed, deadband_m)
    return ClusterVars(
        feedforward.x + k_xy * ex,
        feedforward.y + k_xy * ey,
        feedforward.theta + k_theta * wrap_angle(desired.theta - measured.theta),
        feedforward.d + k_d * ed,
        feedforward.phi1 + k_theta * wrap_angle(desired.phi1 - measured.phi1),
        feedforward.phi2 + k_theta * wrap_angle(desired.phi2 - measured.phi2),
    )


def heading_from_velocity(vx: float, vy: float, threshold_m_s: float, fallback_rad: float) -> tuple[float, bool]:
    """Desired heading of a differential-drive robot from its desired velocity (A.3
    `get_heading_angle_from_vel`): atan2(vy, vx) above the speed threshold. Below it the thesis
    returns 0 (global +x, which only suited its +x path); here the fallback, the formation heading
    θc + φi, so a robot standing in its slot faces the box. Returns (heading, moving)."""
    if vx * vx + vy * vy <= threshold_m_s * threshold_m_s:
        return fallback_rad, False
    return math.atan2(vy, vx), True


def heading_rate(theta_des: float, theta: float, k_heading: float, omega_max: float, omega_ff: float = 0.0) -> float:
    """Heading controller: ω = ω_ff + k·cond(θ_des − θ), the error conditioned into (−π, π]
    (A.3 `heading error conditioner`), limited to ±omega_max."""
    return clamp(omega_ff + k_heading * wrap_angle(theta_des - theta), -omega_max, omega_max)


@dataclass(frozen=True, slots=True)
class RobotMotion:
    """What the position loop asks of one robot."""

    v_m_s: float  # forward speed along the robot's heading (used while approaching)
    omega_rad_s: float
    heading_target_rad: float


def drive_velocity(
    vx: float,
    vy: float,
    theta: float,
    fallback_rad: float,
    k_heading: float,
    omega_max: float,
    threshold_m_s: float,
    v_max: float,
    *,
    reverse: bool = True,
    clamp_center_rad: float | None = None,
    clamp_rad: float = HALF_PI,
    omega_ff: float = 0.0,
) -> RobotMotion:
    """A differential-drive robot's (v, ω) for a desired velocity vector (vx, vy): head along the
    vector (or backwards along it when it points behind the robot and ``reverse``), drive at its
    projection on the heading, limited to ±v_max. ``clamp_center_rad``/``clamp_rad`` keep the
    heading target within a cone (while pushing: around the box normal)."""
    target, moving = heading_from_velocity(vx, vy, threshold_m_s, fallback_rad)
    speed = math.hypot(vx, vy) if moving else 0.0
    if moving and reverse and abs(wrap_angle(target - theta)) > HALF_PI:
        target = wrap_angle(target + math.pi)
        speed = -speed
    if clamp_center_rad is not None:
        target = wrap_angle(clamp_center_rad + clamp(wrap_angle(target - clamp_center_rad), -clamp_rad, clamp_rad))
    v = clamp(speed * max(0.0, math.cos(wrap_angle(target - theta))), -v_max, v_max)
    return RobotMotion(v, heading_rate(target, theta, k_heading, omega_max, omega_ff), target)


@dataclass(frozen=True, slots=True)
class ApproachGains:
    k_m_s_per_m: float  # speed per metre of distance to go, 1/s
    v_max_m_s: float
    k_heading: float
    omega_max_rad_s: float
    stage_m: float  # staging point this far behind the slot along the box normal
    arrive_m: float  # within this of the staging point (or lined up behind the slot): close in
    lateral_ok_m: float  # lined up: lateral offset from the slot's line below this


def approach_motion(
    x: float,
    y: float,
    theta: float,
    slot_x: float,
    slot_y: float,
    box_theta: float,
    closing: bool,
    g: ApproachGains,
) -> tuple[RobotMotion, bool]:
    """One robot's way into its slot behind the box, in two phases, so that it arrives square to
    the box instead of chasing a point (a go-to-point law spins in place near its goal, where
    the direction to the goal is all position noise):

    * staging (``closing`` False): drive to the point ``stage_m`` behind the slot along the box
      normal — forward or, when it lies behind the robot, backward;
    * closing in: face the box (heading = box heading, with a bounded lateral correction) and
      drive along the normal until the slot is reached.

    Staging turns into closing in within ``arrive_m`` of the staging point, or when the robot is
    already lined up behind the slot; closing in falls back to staging when the robot is more
    than twice ``lateral_ok_m`` off the slot's line or past the slot. Returns (motion, closing)."""
    c, s = math.cos(box_theta), math.sin(box_theta)
    ex, ey = slot_x - x, slot_y - y
    e_n = ex * c + ey * s  # > 0: the slot is ahead along the box normal
    e_l = -ex * s + ey * c  # > 0: the slot is to the box's left of the robot
    if closing and (abs(e_l) > 2.0 * g.lateral_ok_m or e_n < -g.arrive_m):
        closing = False
    if not closing:
        px, py = slot_x - g.stage_m * c - x, slot_y - g.stage_m * s - y
        dist = math.hypot(px, py)
        if dist <= g.arrive_m or (abs(e_l) <= g.lateral_ok_m and -0.5 * g.arrive_m <= e_n <= g.stage_m + g.arrive_m):
            closing = True
        else:
            target = math.atan2(py, px)
            speed = min(g.k_m_s_per_m * dist, g.v_max_m_s)
            if abs(wrap_angle(target - theta)) > HALF_PI:  # behind: back up to it
                target = wrap_angle(target + math.pi)
                speed = -speed
            v = speed * max(0.0, math.cos(wrap_angle(target - theta)))
            return RobotMotion(v, heading_rate(target, theta, g.k_heading, g.omega_max_rad_s), target), False
    # closing in: square to the box, a lateral correction of at most ~17°, forward to the slot
    target = wrap_angle(box_theta + clamp(math.atan2(g.k_m_s_per_m * e_l, max(g.v_max_m_s, 1e-3)), -0.3, 0.3))
    aligned = max(0.0, math.cos(wrap_angle(target - theta)))
    v = clamp(g.k_m_s_per_m * e_n, -g.v_max_m_s, g.v_max_m_s) * aligned * aligned
    return RobotMotion(v, heading_rate(target, theta, g.k_heading, g.omega_max_rad_s), target), True


def waypoint_motion(x: float, y: float, theta: float, target_x: float, target_y: float, g: ApproachGains) -> RobotMotion:
    """Forward to a waypoint on the way round the box: head for it, speed k·distance within
    v_max, scaled by cos² of the heading error (a robot facing away turns in place first, so
    it never sweeps sideways toward the box)."""
    dx, dy = target_x - x, target_y - y
    target = math.atan2(dy, dx)
    aligned = max(0.0, math.cos(wrap_angle(target - theta)))
    v = min(g.k_m_s_per_m * math.hypot(dx, dy), g.v_max_m_s) * aligned * aligned
    return RobotMotion(v, heading_rate(target, theta, g.k_heading, g.omega_max_rad_s), target)


def robot_velocities(measured: ClusterVars, cluster_cmd: ClusterVars) -> tuple[float, float, float, float]:
    """Cluster velocity command → each robot's desired planar velocity through the inverse
    Jacobian (eq. 2.28, corrected): (vx1, vy1, vx2, vy2)."""
    r = inverse_velocity(measured, cluster_cmd)
    return r.x1, r.y1, r.x2, r.y2


# --- line controller, thesis (eqs. 2.29–2.31) --------------------------------------------------


def thesis_line_heading(bearing_rad: float, crosstrack_m: float, k_ct: float, psi_max_rad: float) -> tuple[float, float]:
    """θ_D = φ_B − ψ (eq. 2.29), ψ = k_CT·e_CT limited to ±psi_max (eq. 2.30, ±90°). Returns
    (θ_D, ψ). Box right of the path (e_CT < 0) → ψ < 0 → θ_D turned left, toward the path."""
    psi = clamp(k_ct * crosstrack_m, -psi_max_rad, psi_max_rad)
    return wrap_angle(bearing_rad - psi), psi


def heading_torque(theta_d_rad: float, theta_o_rad: float, k_h: float) -> float:
    """T_O = k_H·(θ_D − θ_O) (eq. 2.31), the heading error conditioned into (−π, π], N·m."""
    return k_h * wrap_angle(theta_d_rad - theta_o_rad)


# --- line controller, best law -----------------------------------------------------------------


class CrosstrackIntegral:
    """∫e_CT dt for the best law, clamped so that k_i·∫e stays within ±i_max_m, and integrated
    only while |e_CT| < i_band_m (a 2.5 m step must not wind it up). State: ``value_m_s``."""

    def __init__(self) -> None:
        self.value_m_s = 0.0

    def reset(self) -> None:
        self.value_m_s = 0.0

    def step(self, crosstrack_m: float, dt_s: float, k_i: float, i_max_m: float, i_band_m: float) -> float:
        """Integrate over ``dt_s`` and return the contribution k_i·∫e, metres."""
        if k_i <= 0.0:
            return 0.0
        if dt_s > 0.0 and abs(crosstrack_m) < i_band_m:
            limit = i_max_m / k_i
            self.value_m_s = clamp(self.value_m_s + crosstrack_m * dt_s, -limit, limit)
        return k_i * self.value_m_s


def lookahead_distance(bearing_rad: float, cov_xy: tuple[float, float, float] | None, far_m: float, near_m: float,
                       noise_rad: float) -> float:
    """How far ahead the best law aims, Δ: far enough that the box's crosstrack uncertainty σ
    (its position's covariance (xx, xy, yy) across the path's bearing φ, along (−sin φ, cos φ))
    turns the aim by at most ``noise_rad`` — Δ = σ / noise_rad —, within [``near_m``,
    ``far_m``]; ``far_m`` without a usable covariance. Nearer converges sooner after a capture;
    a noisy pose aimed at that near would steer the box on its noise."""
    if cov_xy is None:
        return far_m
    s, c = math.sin(bearing_rad), math.cos(bearing_rad)
    var = s * s * cov_xy[0] - 2.0 * s * c * cov_xy[1] + c * c * cov_xy[2]
    if not var >= 0.0:  # NaN or not a covariance: the far aim
        return far_m
    return min(max(math.sqrt(var) / noise_rad, min(near_m, far_m)), far_m)


def best_line_heading(bearing_rad: float, crosstrack_eff_m: float, lookahead_m: float, psi_max_rad: float) -> tuple[float, float]:
    """Lookahead (line-of-sight) heading: θ_D = φ_B − ψ with ψ = atan(e/Δ) — the direction from
    the box to the point Δ ahead of its projection on the path's tangent. Like eq. 2.30 with
    k_CT = 1/Δ near the path, but it bends smoothly into ±90° instead of clipping. ``e`` is the
    crosstrack plus the integral's contribution. Returns (θ_D, ψ)."""
    psi = clamp(math.atan(crosstrack_eff_m / lookahead_m), -psi_max_rad, psi_max_rad)
    return wrap_angle(bearing_rad - psi), psi


def capture_speed(crosstrack_m: float, v_fwd_m_s: float, v_capture_m_s: float, band_m: float) -> float:
    """The best law's push speed: V_fwd within ``band_m`` of the path, rising linearly to
    V_capture at twice that. Far from the path a faster push closes it sooner (at V·sin ψ) and
    turns tighter: the inner robot may not slow below push_v_min, so the turn rate is at most
    (V − v_min)/lever and the radius V·lever/(V − v_min) shrinks as V grows."""
    if v_capture_m_s <= v_fwd_m_s or band_m <= 0.0:
        return v_fwd_m_s
    return v_fwd_m_s + (v_capture_m_s - v_fwd_m_s) * clamp(abs(crosstrack_m) / band_m - 1.0, 0.0, 1.0)


def best_torque(theta_d_rad: float, theta_o_rad: float, omega_ref_rad_s: float, omega_o_rad_s: float, k_h: float, k_omega: float) -> float:
    """T_O = k_H·(θ_D − θ_O) + k_ω·(ω_ref − ω_O): eq. 2.31 plus yaw-rate damping around the
    path's own turn rate ω_ref = κ·V (zero on a line), N·m."""
    return k_h * wrap_angle(theta_d_rad - theta_o_rad) + k_omega * (omega_ref_rad_s - omega_o_rad_s)


def turn_rate_command(theta_d_rad: float, theta_o_rad: float, omega_ref_rad_s: float, k_yaw: float, max_rad_s: float) -> float:
    """Best law: the box turn rate to command, ω_cmd = ω_ref + k_yaw·(θ_D − θ_O), limited. The
    box moves with its pushers (Coulomb floor friction takes whatever force is left over), so a
    turn is made by the robots' speed difference; the thesis reaches the same speeds only through
    the force PI's response to a torque the floor never resists, which lags by seconds."""
    return clamp(omega_ref_rad_s + k_yaw * wrap_angle(theta_d_rad - theta_o_rad), -max_rad_s, max_rad_s)


def turn_speed_offsets(omega_rad_s: float, lever1_m: float, lever2_m: float) -> tuple[float, float]:
    """The forward-speed offsets that turn the box at ω while it moves (a point at lever l on a
    box turning at ω moves forward at V − l·ω): (−l1·ω, −l2·ω). Turning right (ω < 0, e.g. on
    a clockwise circle) robot 1 (inner, l1 < 0) slows and robot 2 speeds up."""
    return -lever1_m * omega_rad_s, -lever2_m * omega_rad_s


# --- force allocation (Fig. 2.4) ---------------------------------------------------------------


def allocate_forces(
    torque_nm: float,
    total_n: float,
    lever1_m: float,
    lever2_m: float,
    f_min_n: float,
    f_max_n: float,
    lever_min_m: float = 0.2,
) -> tuple[float, float]:
    """Desired plate forces (F1, F2) for torque T_O around a nominal total push (the box's floor
    friction), from F1 + F2 = total and −(l1·F1 + l2·F2) = T_O with each robot's lever arm
    (l1 ≤ −lever_min, l2 ≥ +lever_min enforced so the split stays well posed). A force below
    f_min is raised to f_min and the other recomputed to keep the torque (contact first); then
    both are limited to [f_min, f_max], which may give up torque."""
    l1 = min(lever1_m, -lever_min_m)
    l2 = max(lever2_m, lever_min_m)
    span = l2 - l1
    f1 = (torque_nm + l2 * total_n) / span
    f2 = (-torque_nm - l1 * total_n) / span
    if f2 < f_min_n:
        f2 = f_min_n
        f1 = (torque_nm + l2 * f2) / -l1
    elif f1 < f_min_n:
        f1 = f_min_n
        f2 = (-torque_nm - l1 * f1) / l2
    return clamp(f1, f_min_n, f_max_n), clamp(f2, f_min_n, f_max_n)


def allocation_torque(f1_n: float, f2_n: float, lever1_m: float, lever2_m: float) -> float:
    """The torque a pair of plate forces puts on the box, −(l1·F1 + l2·F2), N·m."""
    return -(lever1_m * f1_n + lever2_m * f2_n)


# --- force loop ---------------------------------------------------------------------------------


class ForcePI:
    """One robot's force PI: (F_des − F_meas) → forward velocity trim added to V_fwd,cmd.

    ``u = kp·e_p + I``, ``I += ki·e_i·dt``; the integrator is clamped to ±u_max and ``u`` too
    (anti-windup), and the integrator is held — not integrated — while the final command is
    limited (speed bounds or rate limit) in the direction the error pushes. The force plates
    report every 500 ms, so the error is piecewise constant between readings; the gains are
    small enough that the loop's bandwidth stays well below the 1 Hz Nyquist rate of that."""

    def __init__(self) -> None:
        self.integrator_m_s = 0.0

    def reset(self) -> None:
        self.integrator_m_s = 0.0

    def step(
        self,
        error_p_n: float,
        error_i_n: float,
        dt_s: float,
        kp: float,
        ki: float,
        u_max_m_s: float,
        saturated_high: bool = False,
        saturated_low: bool = False,
    ) -> float:
        """The velocity trim for this tick, m/s. ``saturated_high/low``: the last command was
        limited from above/below, so the integrator must not push further that way."""
        if dt_s > 0.0 and ki > 0.0:
            rate = ki * error_i_n
            if not ((rate > 0.0 and saturated_high) or (rate < 0.0 and saturated_low)):
                self.integrator_m_s = clamp(self.integrator_m_s + rate * dt_s, -u_max_m_s, u_max_m_s)
        return clamp(kp * error_p_n + self.integrator_m_s, -u_max_m_s, u_max_m_s)


def rate_limit(previous: float, target: float, max_step: float) -> float:
    """``target`` moved at most ``max_step`` away from ``previous``."""
    return previous + clamp(target - previous, -max_step, max_step)


# --- combining the loops -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LoopOutputs:
    """Both loops' requests for one robot, before selection."""

    v_position_m_s: float
    omega_position_rad_s: float
    v_force_m_s: float
    omega_force_rad_s: float = 0.0  # the thesis's force loop does not steer


@dataclass(frozen=True, slots=True)
class Selection:
    """Per-axis selection between the loops: 1 = force loop, 0 = position loop; in between is a
    hybrid blend. The thesis's decoupled law is Selection(v=1, omega=0) while pushing."""

    v: float
    omega: float


PUSHING = Selection(v=1.0, omega=0.0)
POSITIONING = Selection(v=0.0, omega=0.0)


def select(loops: LoopOutputs, s: Selection) -> tuple[float, float]:
    """(v, ω) for one robot."""
    v = s.v * loops.v_force_m_s + (1.0 - s.v) * loops.v_position_m_s
    w = s.omega * loops.omega_force_rad_s + (1.0 - s.omega) * loops.omega_position_rad_s
    return v, w


# --- hybrid position/force law (thesis §5.1, after Neumann and Kitts 2016) --------------------


@dataclass(frozen=True, slots=True)
class HybridSelection:
    """The diagonal selection matrix S of the hybrid law over the cluster rates in the box frame
    (push along the box normal n̂, slide along the box â, turn θ̇c, spread ḋ, φ̇1, φ̇2):
    S = diag(push, 0, turn, 0, 0, 0); 1 = force loop, 0 = position loop, between = a blend. The
    plates measure only the normal push, so the force loop has no say in slide, spread or φ."""

    push: float
    turn: float


def rates_in_box_frame(rates: ClusterVars, box_theta_rad: float) -> ClusterVars:
    """Cluster rates with (ẋc, ẏc) turned into the box frame: x along n̂, y along â."""
    c, s = math.cos(box_theta_rad), math.sin(box_theta_rad)
    return ClusterVars(c * rates.x + s * rates.y, -s * rates.x + c * rates.y, rates.theta, rates.d, rates.phi1, rates.phi2)


def rates_in_global_frame(rates: ClusterVars, box_theta_rad: float) -> ClusterVars:
    """The inverse of `rates_in_box_frame`."""
    c, s = math.cos(box_theta_rad), math.sin(box_theta_rad)
    return ClusterVars(c * rates.x - s * rates.y, s * rates.x + c * rates.y, rates.theta, rates.d, rates.phi1, rates.phi2)


def force_cluster_rates(v_fwd_m_s: float, omega_cmd_rad_s: float, trim1_m_s: float, trim2_m_s: float, d_m: float,
                        centre_lever_m: float = 0.0) -> tuple[float, float]:
    """What the force loop asks of the cluster, (V_F, θ̇_F): the box pushed at V_fwd and turned
    at ω_cmd, plus the plate-force PI trims u1, u2 as one push and one turn,

        V_F = V_fwd − l_c·ω_cmd + (u1 + u2)/2        θ̇_F = ω_cmd + (u1 − u2)/(2d)

    with l_c the cluster centre's lever along the box (the box turns about its own centre).
    Through J⁻¹ (robot i at l_c ∓ d) robot i pushes at V_fwd + u_i − l_i·ω_cmd, the best law's v_i."""
    v_f = v_fwd_m_s - centre_lever_m * omega_cmd_rad_s + 0.5 * (trim1_m_s + trim2_m_s)
    return v_f, omega_cmd_rad_s + (trim1_m_s - trim2_m_s) / (2.0 * d_m)


def hybrid_cluster_rates(position_box: ClusterVars, force_push_m_s: float, force_turn_rad_s: float, s: HybridSelection) -> ClusterVars:
    """Ċ = S·Ċ_F + (I − S)·Ċ_P in the box frame: the push and the turn blended between the force
    loop's (V_F, θ̇_F) and the position loop's, slide, spread and φ from the position loop."""
    return ClusterVars(
        s.push * force_push_m_s + (1.0 - s.push) * position_box.x,
        position_box.y,
        s.turn * force_turn_rad_s + (1.0 - s.turn) * position_box.theta,
        position_box.d,
        position_box.phi1,
        position_box.phi2,
    )


def pusher_motion(vx: float, vy: float, theta: float, box_theta: float, omega_ff: float, k_heading: float, omega_max: float,
                  threshold_m_s: float, v_max: float, cone_rad: float, cone_centre_rad: float = 0.0) -> RobotMotion:
    """A pusher's (v, ω) for a desired velocity (vx, vy): v = its component along the box normal,
    v = vx·cos θ_B + vy·sin θ_B, which is what pushes; the part along the box only steers it,
    ω = ω_ff + k·(target − θ) toward the velocity's direction, kept within ±cone_rad of the
    normal (driven at full speed, that part would also push, and a slow inner robot steering to
    keep its slot would turn the box); with moving contact points the cone is centred
    ``cone_centre_rad`` off the normal (`steering_window`)."""
    motion = drive_velocity(vx, vy, theta, box_theta, k_heading, omega_max, threshold_m_s, v_max, reverse=False,
                            clamp_center_rad=box_theta + cone_centre_rad, clamp_rad=cone_rad, omega_ff=omega_ff)
    v = clamp(vx * math.cos(box_theta) + vy * math.sin(box_theta), -v_max, v_max)
    return RobotMotion(v, motion.omega_rad_s, motion.heading_target_rad)
