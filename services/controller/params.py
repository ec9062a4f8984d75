"""The controller's gains and limits as one frozen, validated value (`ControllerParams`).

Every number the control laws use lives here, with its unit and the range it may take; a change
(a put on lab/control/params, an env override, an experiment flag) goes through
`ControllerParams.replace(values)`, which either returns a new, fully checked value or raises
`ParamError` naming every bad entry — the caller keeps the old value. Nothing here does I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

LAWS = ("thesis", "best", "hybrid")
CONTACT_POINTS = ("fixed", "moving")
P3AT_V_MAX_M_S = 0.7  # Pioneer 3-AT manual
P3AT_OMEGA_MAX_RAD_S = math.radians(140.0)


class ParamError(ValueError):
    """A parameter change that was refused; the message lists why."""


@dataclass(frozen=True)
class ControllerParams:
    """Gains and limits. Units in the names; equation numbers are the thesis's."""

    law: str = "best"  # line-control law: thesis (eqs. 2.29–2.31 as printed) | best | hybrid

    # formation behind the box (Fig. 2.5, the descluster block)
    formation_r_m: float = 0.414  # box centre → cluster centre along the pushing normal: box half
    # depth 0.105 + plate face 0.309 in front of the robot centre (sim.physics geometry)
    formation_d_m: float = 1.0  # half the robot separation: robots at ±1 m along the 4 m box

    # cluster position loop (Fig. 2.3): cluster errors → cluster velocities, 1/s
    k_cluster_xy: float = 0.8
    k_cluster_theta: float = 0.8
    k_cluster_d: float = 0.8
    k_heading: float = 2.0  # robot heading P gain, (rad/s)/rad
    speed_threshold_m_s: float = 0.02  # below this a velocity vector has no heading (A.3)
    omega_max_rad_s: float = 1.2  # ≤ 140°/s (2.44 rad/s), the Pioneer's limit
    push_heading_max_rad: float = 0.12  # while pushing, a robot steers at most this far off the box
    # normal (the plate mount turns ±15°; beyond that it pushes with an edge)
    slot_deadband_m: float = 0.1  # while pushing, slot errors along the box below this are left alone
    approach_v_max_m_s: float = 0.2
    k_approach: float = 0.8  # approach speed per metre to go, 1/s
    approach_stage_m: float = 0.5  # robots line up this far behind their slots, then close in
    approach_arrive_m: float = 0.12
    approach_lateral_ok_m: float = 0.1
    formation_tol_m: float = 0.25  # approaching → pushing when every robot is this close to its slot
    formation_heading_tol_rad: float = 0.35  # ... and this well aligned with the box
    formation_exit_m: float = 0.7  # pushing → approaching when a robot strays this far (hysteresis)

    # contact points along the box face (laws.py, "contact points that move"; the best and hybrid
    # laws — the thesis law keeps its fixed slots): fixed at ±formation_d_m, or moving — each slot
    # follows where its robot touches within a safe band and slides toward levers chosen from the
    # turn, and only the distance from the face, the band and the heading count as formation errors
    contact_points: str = "moving"
    contact_margin_m: float = 0.25  # a slot's centre stays this far from the box's ends (plate 0.28 wide)
    contact_separation_m: float = 1.2  # slots at least this far apart along the face (min_separation_m + margin)
    contact_slide_m_s: float = 0.03  # a slot slides toward its preferred lever at most this fast
    contact_lead_m: float = 0.2  # ... and stays within this of its robot's own lever
    crab_max_rad: float = 0.12  # a pusher heads at most this far off the box normal to keep its contact
    # while the box turns (the plate mount turns ±15°); its steering cone is centred there
    contact_shift_max_m: float = 0.3  # the turn shifts the pair's slots toward its outside at most this far
    corner_ahead_m: float = 5.0  # polylines: a corner this far ahead shifts the slots as a turn of radius
    # turn_in_radius_m would (0: only circles shift them)

    # the task (services.controller.task): the approach round the box, engage, disengage
    box_length_m: float = 4.0  # the box the approach goes round (sim.physics geometry)
    box_depth_m: float = 0.21
    approach_clearance_m: float = 0.8  # going round the box, a robot's centre keeps half this from it
    contact_n: float = 10.0  # contact felt: both plates at least this ...
    engage_hold_s: float = 0.3  # ... for this long (engage → transport)
    contact_lost_n: float = 2.0  # while pushing, a plate under this for longer than contact_grace_s
    contact_grace_s: float = 8.0  # has lost the box: abort. On the circle a plate reads under 2 N for
    # up to 5.1 s while the formation holds (20 seeds, each law: the robots slide along the box)
    disengage_m: float = 0.0  # at the path's end, back off this far from the box, then done; 0: stop there
    min_separation_m: float = 1.0  # robot centres nearer than this: no speed that closes the gap

    # line controller, thesis law (eqs. 2.29–2.31)
    k_ct: float = 0.6  # ψ = k_CT·e_CT, rad/m
    psi_max_rad: float = math.pi / 2  # ψ limited to ±90°
    k_h: float = 40.0  # T_O = k_H·(θ_D − θ_O), N·m/rad

    # line controller, best law (adds to k_h above)
    lookahead_m: float = 0.8  # ψ = atan((e_CT + k_i·∫e_CT)/Δ): aim at most this far ahead on the path
    # ... and nearer, down to lookahead_min_m, as the box's crosstrack σ falls: Δ = σ/lookahead_noise_rad
    # (laws.lookahead_distance); the UWB alone gives σ ≈ 0.05 m (Δ = 0.8 m), with contact ≈ 0.024 m
    lookahead_min_m: float = 0.6
    lookahead_noise_rad: float = 0.06
    k_i_ct: float = 0.04  # crosstrack integral gain, 1/s
    i_max_m: float = 0.8  # clamp of the integral's contribution, metres of crosstrack
    # integrate only while |e_CT| is below this: the integral is for the steady offsets on the
    # line, and what it gathers on the approach overshoots the line and takes ~20 s to unwind
    i_band_m: float = 0.2
    turn_in_radius_m: float = 1.9  # polylines: start each corner's turn R·sin(|Δφ|/2) before it, R about
    # the box's turning radius pushed at v_capture round the corner (0: turn at the corner; docs/control.md)
    k_omega: float = 60.0  # yaw-rate damping T += k_ω·(ω_ref − ω_O), N·m·s/rad
    k_yaw: float = 1.5  # box turn rate commanded per radian of heading error, 1/s, applied as the
    # robots' speed difference (the box follows its pushers' speeds, not their forces)
    yaw_rate_max_rad_s: float = 0.3  # limit of that commanded turn rate; also at most
    # (v_fwd − push_v_min)/lever, so that neither robot slows below push_v_min and loses the box
    push_v_min_m_s: float = 0.05
    curvature_ff: bool = True  # the path's own turn rate κ·V added to it

    # hybrid law (the best law's line controller): the selection S = diag(push, 0, turn, 0, 0, 0)
    # over the cluster rates in the box frame, 1 = force loop, 0 = position loop
    hybrid_s_push: float = 0.8  # the push along the box normal: plate-force PI vs keeping r behind the box
    hybrid_s_turn: float = 0.5  # the cluster's turn: the plates' force difference vs keeping square to the box

    # force allocation T_O → F1, F2 (Fig. 2.4)
    force_nominal_n: float = 55.0  # total push, ≈ the box's floor friction μ·m·g (13.6 kg, μ ≈ 0.41)
    force_min_n: float = 5.0  # per robot: never ask for less (keep the plate in contact)
    force_max_n: float = 120.0  # per robot
    lever_min_m: float = 0.2  # a robot's lever arm along the box is taken as at least this

    # force loop: per-robot PI (F_des − F_meas) → forward velocity, added to V_fwd,cmd
    v_fwd_m_s: float = 0.2  # V_fwd,cmd: the pushing speed the force loop trims
    v_capture_m_s: float = 0.3  # best and hybrid laws: the push speed far from the path (and round a corner), from
    capture_band_m: float = 0.8  # twice this crosstrack down to v_fwd_m_s within this (laws.capture_speed)
    force_kp: float = 0.008  # (m/s)/N
    force_ki: float = 0.0008  # (m/s)/(N·s)
    force_pi_v_max_m_s: float = 0.15  # anti-windup: the PI's contribution stays within ±this
    force_common_i: float = 0.0  # best law: weight of the common-mode error in the integrators
    # (1 = plain per-robot PI as the thesis; 0 = integrate only the differential, torque-making part)
    accel_max_m_s2: float = 0.3  # rate limit of the commanded forward velocity
    v_max_m_s: float = 0.6  # ≤ 0.7 m/s, the Pioneer's limit

    # safety
    force_limit_n: float = 250.0  # a plate reading above this stops the controller
    pose_stale_s: float = 0.5
    force_stale_s: float = 1.5
    geofence_m: float = 0.5  # a body estimated this far past the 13 × 19 m workspace's edge stops
    # the cluster until a new path is put (the UWB covers the workspace; beyond it are walls)

    def replace(self, values: Mapping[str, Any]) -> "ControllerParams":
        """A copy with ``values`` changed, fully validated; raises ParamError (listing every
        problem) and leaves this value as it was."""
        if not isinstance(values, Mapping):
            raise ParamError(f"parameters must be a name → value mapping, got {type(values).__name__}")
        problems = []
        changes: dict[str, Any] = {}
        for name, value in values.items():
            if name not in _SPECS:
                problems.append(f"unknown parameter {name!r}")
                continue
            try:
                changes[name] = _coerce(name, value)
            except ParamError as exc:
                problems.append(str(exc))
        if problems:
            raise ParamError("; ".join(problems))
        new = dataclasses.replace(self, **changes)
        new.validate()
        return new

    def validate(self) -> None:
        problems = []
        for name in _SPECS:
            try:
                _coerce(name, getattr(self, name))
            except ParamError as exc:
                problems.append(str(exc))
        if not problems:
            if not self.force_min_n <= self.force_nominal_n / 2 <= self.force_max_n:
                problems.append(
                    f"force_nominal_n/2 = {self.force_nominal_n / 2:g} N must lie within "
                    f"[force_min_n {self.force_min_n:g}, force_max_n {self.force_max_n:g}]"
                )
            if self.force_max_n >= self.force_limit_n:
                problems.append(f"force_max_n {self.force_max_n:g} N must be below force_limit_n {self.force_limit_n:g} N")
            if self.formation_tol_m >= self.formation_exit_m:
                problems.append(f"formation_tol_m {self.formation_tol_m:g} must be below formation_exit_m {self.formation_exit_m:g}")
            if self.contact_lost_n >= self.contact_n:
                problems.append(f"contact_lost_n {self.contact_lost_n:g} N must be below contact_n {self.contact_n:g} N")
            if self.contact_separation_m < self.min_separation_m:
                problems.append(f"contact_separation_m {self.contact_separation_m:g} must be at least "
                                f"min_separation_m {self.min_separation_m:g}")
            if self.box_length_m / 2.0 - self.contact_margin_m < self.contact_separation_m / 2.0:
                problems.append(f"no room on the face: box_length_m/2 − contact_margin_m = "
                                f"{self.box_length_m / 2.0 - self.contact_margin_m:g} m must be at least "
                                f"contact_separation_m/2 = {self.contact_separation_m / 2.0:g} m")
            if self.push_v_min_m_s > self.v_fwd_m_s:
                problems.append(f"push_v_min_m_s {self.push_v_min_m_s:g} exceeds v_fwd_m_s {self.v_fwd_m_s:g}")
            if self.v_fwd_m_s > self.v_max_m_s:
                problems.append(f"v_fwd_m_s {self.v_fwd_m_s:g} exceeds v_max_m_s {self.v_max_m_s:g}")
            if self.v_capture_m_s > self.v_max_m_s:
                problems.append(f"v_capture_m_s {self.v_capture_m_s:g} exceeds v_max_m_s {self.v_max_m_s:g}")
        if problems:
            raise ParamError("; ".join(problems))

    def to_values(self) -> dict[str, float | str | bool]:
        """Every parameter by name (the payload of a get on lab/control/params)."""
        return {name: getattr(self, name) for name in _SPECS}

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "ControllerParams":
        return cls().replace(values)


# name → (lo, hi) for numbers (inclusive; lo_open excludes lo), or a type for bool/str
_NUMBER_RANGES: dict[str, tuple[float, float, bool]] = {
    "formation_r_m": (0.0, 3.0, True),
    "formation_d_m": (0.3, 2.0, False),
    "k_cluster_xy": (0.0, 10.0, False),
    "k_cluster_theta": (0.0, 10.0, False),
    "k_cluster_d": (0.0, 10.0, False),
    "k_heading": (0.0, 20.0, False),
    "speed_threshold_m_s": (0.0, 0.5, False),
    "omega_max_rad_s": (0.0, P3AT_OMEGA_MAX_RAD_S, True),
    "push_heading_max_rad": (0.0, math.pi / 2, False),
    "slot_deadband_m": (0.0, 2.0, False),
    "approach_v_max_m_s": (0.0, P3AT_V_MAX_M_S, False),
    "k_approach": (0.0, 10.0, False),
    "approach_stage_m": (0.0, 3.0, False),
    "approach_arrive_m": (0.01, 1.0, False),
    "approach_lateral_ok_m": (0.01, 1.0, False),
    "formation_tol_m": (0.0, 2.0, True),
    "formation_heading_tol_rad": (0.0, math.pi, True),
    "formation_exit_m": (0.0, 5.0, True),
    "contact_margin_m": (0.0, 2.0, False),
    "contact_separation_m": (0.3, 4.0, False),
    "contact_slide_m_s": (0.0, 0.5, False),
    "contact_lead_m": (0.0, 2.0, False),
    "crab_max_rad": (0.0, math.radians(15.0), False),
    "contact_shift_max_m": (0.0, 2.0, False),
    "corner_ahead_m": (0.0, 20.0, False),
    "box_length_m": (0.2, 10.0, False),
    "box_depth_m": (0.01, 2.0, False),
    "approach_clearance_m": (0.3, 3.0, False),
    "contact_n": (0.0, 100.0, True),
    "engage_hold_s": (0.0, 5.0, False),
    "contact_lost_n": (0.0, 100.0, False),
    "contact_grace_s": (0.0, 30.0, False),
    "disengage_m": (0.0, 3.0, False),
    "min_separation_m": (0.0, 3.0, False),
    "k_ct": (0.0, 10.0, False),
    "psi_max_rad": (0.0, math.pi / 2, True),
    "k_h": (0.0, 1000.0, False),
    "lookahead_m": (0.1, 20.0, False),
    "lookahead_min_m": (0.1, 20.0, False),
    "lookahead_noise_rad": (0.001, 1.0, False),
    "k_i_ct": (0.0, 2.0, False),
    "i_max_m": (0.0, 5.0, False),
    "i_band_m": (0.0, 10.0, False),
    "turn_in_radius_m": (0.0, 10.0, False),
    "k_omega": (0.0, 1000.0, False),
    "k_yaw": (0.0, 10.0, False),
    "yaw_rate_max_rad_s": (0.0, P3AT_OMEGA_MAX_RAD_S, False),
    "push_v_min_m_s": (0.0, P3AT_V_MAX_M_S, False),
    "hybrid_s_push": (0.0, 1.0, False),
    "hybrid_s_turn": (0.0, 1.0, False),
    "force_nominal_n": (0.0, 500.0, True),
    "force_min_n": (0.0, 200.0, False),
    "force_max_n": (0.0, 500.0, True),
    "lever_min_m": (0.01, 2.0, False),
    "v_fwd_m_s": (0.0, P3AT_V_MAX_M_S, False),
    "v_capture_m_s": (0.0, P3AT_V_MAX_M_S, False),
    "capture_band_m": (0.0, 10.0, False),
    "force_kp": (0.0, 0.1, False),
    "force_ki": (0.0, 0.1, False),
    "force_pi_v_max_m_s": (0.0, P3AT_V_MAX_M_S, False),
    "force_common_i": (0.0, 1.0, False),
    "accel_max_m_s2": (0.0, 5.0, True),
    "v_max_m_s": (0.0, P3AT_V_MAX_M_S, True),
    "force_limit_n": (0.0, 850.0, True),  # the plate reads up to 850 N
    "pose_stale_s": (0.05, 5.0, False),
    "force_stale_s": (0.1, 10.0, False),
    "geofence_m": (0.0, 5.0, False),
}
_SPECS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(ControllerParams))


def _coerce(name: str, value: Any) -> Any:
    if name == "law":
        if value not in LAWS:
            raise ParamError(f"law must be one of {', '.join(LAWS)}, got {value!r}")
        return value
    if name == "contact_points":
        if value not in CONTACT_POINTS:
            raise ParamError(f"contact_points must be one of {', '.join(CONTACT_POINTS)}, got {value!r}")
        return value
    if name == "curvature_ff":
        if not isinstance(value, bool):
            raise ParamError(f"curvature_ff must be true or false, got {value!r}")
        return value
    lo, hi, lo_open = _NUMBER_RANGES[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParamError(f"{name} must be finite, got {value!r}")
    if value < lo or (lo_open and value == lo) or value > hi:
        raise ParamError(f"{name} = {value:g} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return value


assert set(_NUMBER_RANGES) | {"law", "contact_points", "curvature_ff"} == set(_SPECS), "every parameter needs a range"
