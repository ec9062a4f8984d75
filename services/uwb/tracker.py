"""Filters behind the uwb service: a Kalman filter per tag, and a pose filter per body.

Per tag (`TagTrack`): constant velocity on (x, y, vx, vy), continuous
white-acceleration noise; a fix whose Mahalanobis distance from the prediction exceeds the
gate is rejected (counted); the filter coasts through dropouts and is stale once no fix was
accepted for `coast_s`; a stale track is re-seeded by its next fix, and a track that gated
`reinit_after` fixes in a row (it lost the tag) is re-seeded at the latest one.

Per body, an EKF whose measurements are the tag fixes themselves, h = p + R(θ)·offset:
- a robot (`RobotFilter`): state (x, y, θ, v, ω) with the non-holonomic unicycle model
  ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω, and v, ω relaxing to the commanded v, ω of `cmd/<robot>`
  (time constant `robot_tau_s`, no faster than the robot's firmware ramps them,
  `robot_accel_m_s2` / `robot_rot_accel_rad_s2`; spread `robot_v_sigma_m_s` /
  `robot_omega_sigma_rad_s`; wider when no command is in force, when the radio will have
  stopped the robot). Two tags 0.5 m apart at σ = 0.15 m give a heading of σ ≈ 24° per pair;
  the motion model is what makes the heading usable.
- a rigid body (`RigidFilter`, the box): constant velocity on (x, y, θ, vx, vy, ω); its 4 m
  baseline alone gives the heading to about 3° per pair of fixes. While both plates push, the
  robots tie it (`contact.py`): each plate reading says where its plate is on the box's back
  face, and every `contact_period_s` each plate's velocity across the face is the box's there
  (gated: a plate leaving the face ties nothing). The plates' velocity along the face says
  nothing (they slide along it: the controller moves its contact points), but the box pushed
  across its face does not slide along it: its own speed along the face is tied to 0 — until
  its fixes say it slides after all (SLIP_TRIP_M).
A body is seeded from its tags' estimates once every tag of it has a live track, gates fixes
on its own innovation too, and is stale after `coast_s` without an accepted fix. It is
re-seeded from the tags' tracks once `reinit_after` fixes of any one of its tags gated in a
row, whatever its other tags do: a seed from an outlier can fit one tag and refuse the other
for good. Its products are written out on plain floats for the structure of F (the identity
but for a few entries) and H (nonzero only on x, y, θ), keeping the upper triangle of the
symmetric P: numpy's per-call overhead would cost several times the arithmetic on the way
from a fix to its pose.

Pure: time is passed in (seconds on one monotonic clock), nothing here reads a clock, a port
or the bus, and nothing raises on a bad number — non-finite input is refused and counted.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from services.scalar import wrap_angle
from services.scene import PLATE_MOUNT_X_M
from services.uwb.bodies import ROBOT, Body, BodyMap, Mount
from services.uwb.contact import contact_residual
from services.uwb.odometry import OdometryTrack, OdomPose, relative_pose

# Verdicts of one fix at a tag track / a body filter.
ACCEPTED = "accepted"
GATED = "gated"
SEEDED = "seeded"  # first fix, or first after the track went stale
REINIT = "reinit"  # re-seeded after reinit_after gated fixes in a row
BODY_COUNTS = {v: f"body_{v}" for v in (ACCEPTED, GATED, SEEDED, REINIT)}  # a body's verdicts, as counted
MAX_PREDICT_STEP_S = 0.1  # the unicycle model is integrated in steps no longer than this
# A box that slides along its face after all (pushed off square, dragged) leaves its fixes on
# one side of the estimate that the no-slip tie holds back. Their along-face innovation,
# averaged over SLIP_TAU_S, turns the tie off beyond SLIP_TRIP_M; it comes back once that
# average is under SLIP_CLEAR_M and the box's own speed along its face under SLIP_SPEED_M_S.
# (Headless runs slide at ≤ 0.05 m/s and trip it 0–5 times in 160–380 ties, line and circle.)
SLIP_TAU_S = 1.0
SLIP_TRIP_M = 0.08
SLIP_CLEAR_M = 0.03
SLIP_SPEED_M_S = 0.05
_UPPER6 = np.triu_indices(6)  # P_upper's order, built once (numpy builds it slowly)
_PAIRS6 = tuple((i, j) for i in range(6) for j in range(i, 6))  # (row, column) of each entry of P_upper
_AT6 = tuple(tuple(_PAIRS6.index((min(i, k), max(i, k))) for k in range(6)) for i in range(6))  # P[i, k] in P_upper


@dataclass(frozen=True)
class TrackerConfig:
    sigma_m: float = 0.15  # UWB fix noise, 1σ per axis, metres
    gate_sigma: float = 4.0  # Mahalanobis distance beyond which a fix is an outlier
    coast_s: float = 1.0  # without an accepted fix for this long: stale
    reinit_after: int = 6  # this many gated fixes in a row re-seed a track (~0.5 s at 12 Hz)
    tag_q: float = 0.05  # tag acceleration noise spectral density, m²/s³
    seed_speed_sigma_m_s: float = 0.5  # velocity uncertainty of a freshly seeded tag
    robot_tau_s: float = 0.3  # how fast a Pioneer's v, ω follow a new command
    # ... but no faster than its firmware's ramps (ARIA's TransAccel and RotAccel, p3at.p): the
    # lag alone reverses a spin in place twice as fast as the robot, and the heading runs ahead
    robot_accel_m_s2: float = 0.3
    robot_rot_accel_rad_s2: float = math.radians(100.0)
    robot_v_sigma_m_s: float = 0.05  # spread of actual v around the commanded v
    robot_omega_sigma_rad_s: float = 0.03  # fast spread of actual ω around the commanded ω
    robot_bias_sigma_rad_s: float = 0.02  # spread of the slowly varying turn-rate bias
    robot_bias_tau_s: float = 5.0  # how long a turn-rate bias persists
    robot_idle_v_sigma_m_s: float = 0.3  # spread when no command is in force
    robot_idle_omega_sigma_rad_s: float = 0.5
    robot_slip_q: float = 0.0005  # position noise from skid and bumps, m²/s
    robot_turn_slip_q: float = 0.0001  # heading noise, rad²/s
    box_q: float = 0.02  # box acceleration noise spectral density, m²/s³
    # box angular acceleration noise spectral density, rad²/s³: enough to follow the turn rate
    # the pushers change within a second or two (on the circle, 0.002 lagged it)
    box_alpha_q: float = 0.01
    # A robot's own odometry (odom/<robot>) as its motion between fixes: the variance each
    # increment adds, in proportion to the motion (a random walk: the scale and track errors
    # of a skid-steer robot, which the fixes then correct) and to the time (what the encoders
    # never see: pushes off axis, the extrapolation between SIPs).
    odom_stale_s: float = 0.5  # without a SIP for this long: back to the commands
    # how much older a SIP is on arrival than a fix arriving with it: its 25 bytes at 9600 baud
    # (26 ms) and the radio's 30 ms against the hub's 50 ms
    odom_latency_s: float = 0.01
    odom_distance_var_m2_per_m: float = 1e-4  # along the robot, per metre driven (1 % scale: ~1e-4)
    odom_lateral_var_m2_per_m: float = 1e-4  # across it: lateral skid the encoders cannot see
    odom_turn_var_rad2_per_rad: float = 1e-4  # heading, per radian turned (skid varies from turn to turn)
    odom_turn_scale_sigma: float = 0.05  # prior on the turn-scale error k (the track's: 3 % a robot)
    odom_turn_scale_q_per_s: float = 1e-6  # k's random walk, per second (load, floor)
    odom_heading_var_rad2_per_m: float = 2e-5  # heading, per metre driven (left/right mismatch)
    odom_pos_q_m2_s: float = 2e-5  # position, per second
    odom_heading_q_rad2_s: float = 2e-5  # heading, per second
    # Each tag's fixes wander around the truth by a bias of their own, per axis (the UWB's
    # specification: a first-order Gauss-Markov process, sim/uwb_model.py's UwbParams). While
    # the odometry drives a robot, its increments over a few seconds are far better than the
    # fixes, which makes each tag's bias observable: the robot's filter carries it as a state.
    tag_bias_sigma_m: float = 0.03  # stationary 1σ, per axis
    tag_bias_tau_s: float = 5.0  # correlation time
    # While both plates feel force, each plate's face on the box's back face ties the box to
    # the robot (`contact.py`): where the plate is (a scalar across the box, at each force
    # reading, 2 Hz), and how it moves across the face (the plate's velocity there is the
    # box's, at most every contact_period_s). Along the face the plates slide: nothing tied.
    contact_sigma_m: float = 0.02  # the plate on the box, and the fixes' bias the robots' σ lacks
    contact_min_force_n: float = 5.0  # a plate feels the box from this force on
    contact_stale_s: float = 1.0  # a force reading older than this says nothing
    contact_stiffness_n_m: float = 3000.0  # the plate's mount and the box wall: the compression
    # the velocity tie at most this often (on a box fix): the robots' rate errors last longer
    # than a fix interval (0.1 s and 0.2 s gave the box 0.040 and 0.035 m in the pushing runs)
    contact_period_s: float = 0.3
    contact_normal_sigma_m_s: float = 0.02  # across the face: the mount's compression changing
    contact_rate_sigma_m_s: float = 0.005  # the odometry's forward speed (scale, slip, the mm of a SIP)
    contact_turn_sigma_rad_s: float = 0.01  # and its turn rate
    contact_slip_sigma_m_s: float = 0.02  # the box's own sideways speed while pushed across its face

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"tracker setting {name}={value!r} must be a positive finite number")

    @property
    def gate_d2(self) -> float:
        return self.gate_sigma**2


class TagState(NamedTuple):
    """A tag's estimate, ready for clusterbus.TagEstimate.v1. Immutable; a NamedTuple, built in a
    third of a frozen dataclass's time (one per fix, on the way to the pose)."""

    tag: str
    x_m: float
    y_m: float
    vx_m_s: float
    vy_m_s: float
    cov: tuple[float, ...]  # 4x4 over (x, y, vx, vy), row-major
    age_s: float
    stale: bool


class BodyState(NamedTuple):
    """A body's pose, ready for clusterbus.Pose2D.v1. Immutable; a NamedTuple, built in a
    third of a frozen dataclass's time (one per fix, on the way to the pose)."""

    body: str
    x_m: float
    y_m: float
    theta_rad: float
    vx_m_s: float
    vy_m_s: float
    omega_rad_s: float
    cov: tuple[float, ...]  # 3x3 over (x, y, θ), row-major
    age_s: float
    stale: bool


class FixOutcome(NamedTuple):
    verdict: str  # of the tag track: ACCEPTED, GATED, SEEDED or REINIT
    tag: TagState
    body: BodyState | None = None  # the body's pose after this fix, if the fix moved it
    body_verdict: str | None = None


@dataclass(slots=True)
class PendingFix:
    """A fix whose body pose is known (``body``) and whose tag update may still be due."""

    track: "TagTrack"
    verdict: str
    x_m: float
    y_m: float
    now: float
    pending: bool  # the tag's Kalman update has yet to run
    body: BodyState | None = None
    body_verdict: str | None = None

    def update_track(self) -> None:
        if self.pending:
            self.pending = False
            self.track.update(self.x_m, self.y_m, self.now)

    def finish(self) -> FixOutcome:
        self.update_track()
        return FixOutcome(self.verdict, self.track.state(self.now), self.body, self.body_verdict)


@dataclass(slots=True)
class Command:
    v_m_s: float
    omega_rad_s: float
    until: float  # the command may be acted on until this time (now + ttl at receipt)


def _follow(rate: float, target: float, a: float, step_max: float) -> tuple[float, float]:
    """A robot's v or ω one step on: the lag's move toward ``target``, ``(1 − a)·(target −
    rate)``, at most ``step_max`` (the firmware's ramp). Returns (new rate, its ∂/∂rate)."""
    move = (1.0 - a) * (target - rate)
    if abs(move) > step_max:
        return rate + math.copysign(step_max, move), 1.0
    return rate + move, a


def _mahalanobis2(dx: float, dy: float, s00: float, s01: float, s11: float) -> float:
    det = s00 * s11 - s01 * s01
    if det <= 0.0:
        return math.inf
    return (s11 * dx * dx - 2.0 * s01 * dx * dy + s00 * dy * dy) / det


def _inverse_upper(s00: float, s01: float, s11: float) -> tuple[float, float, float]:
    """The upper triangle of a 2×2 innovation covariance's inverse."""
    det = s00 * s11 - s01 * s01
    if not det > 0.0:  # only a NaN S gets past the gate: refuse it loudly, not into the state
        raise np.linalg.LinAlgError("innovation covariance is not positive definite")
    return s11 / det, -s01 / det, s00 / det


# --- per tag ---------------------------------------------------------------------------------


class TagTrack:
    """Constant-velocity Kalman filter of one tag, with gating and staleness. ``x`` is
    (x, y, vx, vy) as four floats, ``P_upper`` the upper triangle of the covariance, row-major
    (p00, p01, p02, p03, p11, p12, p13, p22, p23, p33). Written out on floats for the structure
    of F = [[I, dt I], [0, I]] and H = [I, 0]: filterpy's KalmanFilter, which this replaced,
    spent ~4x the time in numpy's per-call overhead on 4x4 matrices (ops/bench/tracker.py keeps
    it as the reference and measures both)."""

    def __init__(self, tag: str, cfg: TrackerConfig) -> None:
        self.tag = tag
        self.cfg = cfg
        self.x = [0.0] * 4
        self.P_upper = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
        self._fix_var = cfg.sigma_m**2
        self.t_state: float | None = None  # time the filter state refers to
        self.t_fix: float | None = None  # time of the last accepted fix
        self.gated_run = 0

    @property
    def P(self) -> np.ndarray:
        """The covariance as a symmetric 4x4 array, built on demand (for checks, not the filter)."""
        return np.array(_full4(self.P_upper)).reshape(4, 4)

    @property
    def seeded(self) -> bool:
        return self.t_fix is not None

    def live(self, now: float) -> bool:
        return self.t_fix is not None and now - self.t_fix <= self.cfg.coast_s

    def seed(self, x: float, y: float, now: float) -> None:
        self.x = [x, y, 0.0, 0.0]
        r, v2 = self._fix_var, self.cfg.seed_speed_sigma_m_s**2
        self.P_upper = (r, 0.0, 0.0, 0.0, r, 0.0, 0.0, v2, 0.0, v2)
        self.t_state = self.t_fix = now
        self.gated_run = 0

    def predict_to(self, now: float) -> None:
        if self.t_state is None:
            return
        dt = now - self.t_state
        if dt <= 0.0:
            return
        x0, x1, x2, x3 = self.x
        self.x = [x0 + dt * x2, x1 + dt * x3, x2, x3]
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.P_upper
        # With P = [[A, B], [Bᵀ, C]] over (position, velocity): F P Fᵀ = [[A + dt (Bᵀ + B'), B'],
        # [B'ᵀ, C]] where B' = B + dt C; plus continuous white acceleration, per axis
        # q·[[dt³/3, dt²/2], [dt²/2, dt]] (composes exactly: coasting in many small steps
        # equals one long step)
        b02, b03, b12, b13 = p02 + dt * p22, p03 + dt * p23, p12 + dt * p23, p13 + dt * p33
        q = self.cfg.tag_q
        n3, n2 = q * dt**3 / 3.0, q * dt**2 / 2.0
        self.P_upper = (
            p00 + dt * (p02 + b02) + n3, p01 + dt * (p12 + b03), b02 + n2, b03,
            p11 + dt * (p13 + b13) + n3, b12, b13 + n2,
            p22 + q * dt, p23,
            p33 + q * dt,
        )
        self.t_state = now

    def offer(self, x: float, y: float, now: float) -> str:
        """Take one fix at time ``now``: SEEDED, ACCEPTED, GATED or REINIT."""
        verdict = self.gate(x, y, now)
        if verdict == ACCEPTED:
            self.update(x, y, now)
        return verdict

    def gate(self, x: float, y: float, now: float) -> str:
        """The first half of `offer`: SEEDED or REINIT (the track is re-seeded at the fix),
        GATED, or ACCEPTED — the fix passed the gate and `update` must follow."""
        if not self.live(now):
            self.seed(x, y, now)
            return SEEDED
        d2 = self._gate_distance2(x, y, now)
        if d2 > self.cfg.gate_d2:
            self.gated_run += 1
            if self.gated_run >= self.cfg.reinit_after:
                self.seed(x, y, now)
                return REINIT
            return GATED
        return ACCEPTED

    def _gate_distance2(self, x: float, y: float, now: float) -> float:
        """Mahalanobis distance² of a fix from the track predicted to ``now``: the position
        block of `predict_to`, leaving the filter as it is (the filter is predicted in
        `update`, after the pose has gone out; predictions compose)."""
        xs, P = self.x, self.P_upper
        dt = max(0.0, now - self.t_state) if self.t_state is not None else 0.0
        qp = self.cfg.tag_q * dt**3 / 3.0
        dt2 = dt * dt
        r2 = self._fix_var
        s00 = P[0] + 2.0 * dt * P[2] + dt2 * P[7] + qp + r2
        s01 = P[1] + dt * (P[3] + P[5]) + dt2 * P[8]
        s11 = P[4] + 2.0 * dt * P[6] + dt2 * P[9] + qp + r2
        return _mahalanobis2(x - (xs[0] + dt * xs[2]), y - (xs[1] + dt * xs[3]), s00, s01, s11)

    def update(self, x: float, y: float, now: float) -> None:
        """The second half of `offer`: the Kalman update with a fix `gate` accepted."""
        self.predict_to(now)
        x0, x1, x2, x3 = self.x
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.P_upper
        r = self._fix_var
        s00, s01, s11 = p00 + r, p01, p11 + r  # S = H P Hᵀ + R
        det = s00 * s11 - s01 * s01  # > 0: the position block of P plus R > 0
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det  # S⁻¹
        # P Hᵀ is P's first two columns, row i: (u_i, w_i); K = P Hᵀ S⁻¹, row i: (ka_i, kb_i)
        u0, w0, u1, w1, u2, w2, u3, w3 = p00, p01, p01, p11, p02, p12, p03, p13
        ka0, kb0 = u0 * i00 + w0 * i01, u0 * i01 + w0 * i11
        ka1, kb1 = u1 * i00 + w1 * i01, u1 * i01 + w1 * i11
        ka2, kb2 = u2 * i00 + w2 * i01, u2 * i01 + w2 * i11
        ka3, kb3 = u3 * i00 + w3 * i01, u3 * i01 + w3 * i11
        dx, dy = x - x0, y - x1
        self.x = [x0 + (ka0 * dx + kb0 * dy), x1 + (ka1 * dx + kb1 * dy),
                  x2 + (ka2 * dx + kb2 * dy), x3 + (ka3 * dx + kb3 * dy)]
        # P − K (P Hᵀ)ᵀ (= P − K S Kᵀ): its upper triangle, so P stays exactly symmetric
        self.P_upper = (
            p00 - (ka0 * u0 + kb0 * w0), p01 - (ka0 * u1 + kb0 * w1), p02 - (ka0 * u2 + kb0 * w2),
            p03 - (ka0 * u3 + kb0 * w3),
            p11 - (ka1 * u1 + kb1 * w1), p12 - (ka1 * u2 + kb1 * w2), p13 - (ka1 * u3 + kb1 * w3),
            p22 - (ka2 * u2 + kb2 * w2), p23 - (ka2 * u3 + kb2 * w3),
            p33 - (ka3 * u3 + kb3 * w3),
        )
        self.t_fix = now
        self.gated_run = 0

    def state(self, now: float) -> TagState:
        """The estimate predicted to ``now`` (coasting if no fix came since)."""
        self.predict_to(now)
        x = self.x
        age = now - self.t_fix if self.t_fix is not None else math.inf
        return TagState(
            tag=self.tag,
            x_m=x[0],
            y_m=x[1],
            vx_m_s=x[2],
            vy_m_s=x[3],
            cov=_full4(self.P_upper),
            age_s=max(0.0, age),
            stale=age > self.cfg.coast_s,
        )


def _full4(P: tuple[float, ...]) -> tuple[float, ...]:
    """The symmetric 4x4, row-major, of `TagTrack.P_upper`."""
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    return (p00, p01, p02, p03, p01, p11, p12, p13, p02, p12, p22, p23, p03, p13, p23, p33)


# --- per body --------------------------------------------------------------------------------


class BodyFilter:
    """EKF of one body on (x, y, θ and three rates); tag fixes are its measurements. ``x`` is a
    list of six floats, ``P_upper`` the upper triangle of the covariance, row-major
    (p00, p01, …, p05, p11, …, p55)."""

    def __init__(self, body: Body, cfg: TrackerConfig) -> None:
        self.body = body
        self.cfg = cfg
        self.x = [0.0] * 6
        self.P_upper = _upper_of_diagonal([1.0] * 6)
        self.t_state: float | None = None
        self.t_fix: float | None = None
        self.gated_runs = {m.tag: 0 for m in body.mounts}  # per tag: its fixes gated in a row
        self._fix_var = cfg.sigma_m**2

    @property
    def P(self) -> np.ndarray:
        """The covariance as a symmetric 6x6 array, built on demand (for checks, not the filter)."""
        P = np.zeros((6, 6))
        P[_UPPER6] = self.P_upper
        return P + np.triu(P, 1).T

    def live(self, now: float) -> bool:
        return self.t_fix is not None and now - self.t_fix <= self.cfg.coast_s

    def seed(self, points: dict[str, tuple[float, float]], var_m2: float, now: float) -> None:
        """Start from every tag's position (a least-squares rigid fit; exact for two tags)."""
        x, y, theta, spread2 = rigid_fit(self.body.mounts, points)
        self.x = [x, y, theta, 0.0, 0.0, 0.0]
        self.P_upper = _upper_of_diagonal(self._seed_variances(var_m2 / len(self.body.mounts), var_m2 / spread2))
        self.t_state = self.t_fix = now
        self.gated_runs = dict.fromkeys(self.gated_runs, 0)

    def _seed_variances(self, pos_var: float, theta_var: float) -> list[float]:
        raise NotImplementedError

    def predict_to(self, now: float, command: Command | None = None, odometry: OdometryTrack | None = None) -> None:
        raise NotImplementedError

    def update(self, mount: Mount, zx: float, zy: float, now: float) -> str:
        """One tag fix (global metres): ACCEPTED, GATED or REINIT (the caller re-seeds)."""
        x0, x1, x2, x3, x4, x5 = self.x
        c, s = math.cos(x2), math.sin(x2)
        ox, oy = mount.x_m, mount.y_m
        dx = zx - (x0 + c * ox - s * oy)
        dy = zy - (x1 + s * ox + c * oy)
        jx, jy = -s * ox - c * oy, c * ox - s * oy  # ∂h/∂θ; H = [[1, 0, jx, 0, 0, 0], [0, 1, jy, 0, 0, 0]]
        (p00, p01, p02, p03, p04, p05,
              p11, p12, p13, p14, p15,
                   p22, p23, p24, p25,
                        p33, p34, p35,
                             p44, p45,
                                  p55) = self.P_upper
        # P Hᵀ, row i: (u_i, w_i)
        u0, w0 = p00 + jx * p02, p01 + jy * p02
        u1, w1 = p01 + jx * p12, p11 + jy * p12
        u2, w2 = p02 + jx * p22, p12 + jy * p22
        u3, w3 = p03 + jx * p23, p13 + jy * p23
        u4, w4 = p04 + jx * p24, p14 + jy * p24
        u5, w5 = p05 + jx * p25, p15 + jy * p25
        s00, s01, s11 = u0 + jx * u2 + self._fix_var, w0 + jx * w2, w1 + jy * w2 + self._fix_var  # S = H P Hᵀ + R
        verdict = self._gate(mount.tag, dx, dy, s00, s01, s11)
        if verdict is not None:
            return verdict
        self._accepted_innovation(c, s, dx, dy, now)
        i00, i01, i11 = _inverse_upper(s00, s01, s11)
        # K = P Hᵀ S⁻¹, row i: (ka_i, kb_i)
        ka0, kb0 = u0 * i00 + w0 * i01, u0 * i01 + w0 * i11
        ka1, kb1 = u1 * i00 + w1 * i01, u1 * i01 + w1 * i11
        ka2, kb2 = u2 * i00 + w2 * i01, u2 * i01 + w2 * i11
        ka3, kb3 = u3 * i00 + w3 * i01, u3 * i01 + w3 * i11
        ka4, kb4 = u4 * i00 + w4 * i01, u4 * i01 + w4 * i11
        ka5, kb5 = u5 * i00 + w5 * i01, u5 * i01 + w5 * i11
        self.x = [
            x0 + (ka0 * dx + kb0 * dy), x1 + (ka1 * dx + kb1 * dy), wrap_angle(x2 + (ka2 * dx + kb2 * dy)),
            x3 + (ka3 * dx + kb3 * dy), x4 + (ka4 * dx + kb4 * dy), x5 + (ka5 * dx + kb5 * dy),
        ]
        # P − K (P Hᵀ)ᵀ (= P − K S Kᵀ): its upper triangle, so P stays exactly symmetric
        self.P_upper = (
            p00 - (ka0 * u0 + kb0 * w0), p01 - (ka0 * u1 + kb0 * w1), p02 - (ka0 * u2 + kb0 * w2),
            p03 - (ka0 * u3 + kb0 * w3), p04 - (ka0 * u4 + kb0 * w4), p05 - (ka0 * u5 + kb0 * w5),
            p11 - (ka1 * u1 + kb1 * w1), p12 - (ka1 * u2 + kb1 * w2), p13 - (ka1 * u3 + kb1 * w3),
            p14 - (ka1 * u4 + kb1 * w4), p15 - (ka1 * u5 + kb1 * w5),
            p22 - (ka2 * u2 + kb2 * w2), p23 - (ka2 * u3 + kb2 * w3),
            p24 - (ka2 * u4 + kb2 * w4), p25 - (ka2 * u5 + kb2 * w5),
            p33 - (ka3 * u3 + kb3 * w3), p34 - (ka3 * u4 + kb3 * w4), p35 - (ka3 * u5 + kb3 * w5),
            p44 - (ka4 * u4 + kb4 * w4), p45 - (ka4 * u5 + kb4 * w5),
            p55 - (ka5 * u5 + kb5 * w5),
        )
        self.t_fix = now
        self.gated_runs[mount.tag] = 0
        return ACCEPTED

    def velocity(self) -> tuple[float, float, float]:
        raise NotImplementedError

    def _accepted_innovation(self, c: float, s: float, dx: float, dy: float, now: float) -> None:
        """A fix's innovation (dx, dy) that passed the gate, the heading's cos and sin: for
        filters that watch their innovations (the box's slip)."""

    def _gate(self, tag: str, dx: float, dy: float, s00: float, s01: float, s11: float) -> str | None:
        """The verdict on a fix whose innovation (dx, dy), of covariance S, is beyond the gate
        (GATED, or REINIT after too many in a row); None for one that passes."""
        if _mahalanobis2(dx, dy, s00, s01, s11) > self.cfg.gate_d2:
            run = self.gated_runs[tag] = self.gated_runs[tag] + 1
            return REINIT if run >= self.cfg.reinit_after else GATED
        return None

    def update_scalar(self, residual: float, h_pose: tuple[float, float, float], var: float) -> bool:
        """A scalar measurement z − h(x) = ``residual`` with ∂h/∂(x, y, θ) = ``h_pose`` and
        variance ``var``; False if it is beyond the gate (and left out)."""
        ph, hph = self._project([*h_pose, 0.0, 0.0, 0.0])
        s = hph + var
        if residual * residual / s > self.cfg.gate_d2:
            return False
        self._apply(ph, s, residual)
        return True

    def _project(self, h: list[float]) -> tuple[list[float], float]:
        """P hᵀ and h P hᵀ for one measurement row ``h`` over the six states."""
        P = self.P_upper
        nz = [(k, hk) for k, hk in enumerate(h) if hk != 0.0]
        ph = [sum(P[at[k]] * hk for k, hk in nz) for at in _AT6]
        return ph, sum(hk * ph[k] for k, hk in nz)

    def _apply(self, ph: list[float], s: float, residual: float) -> None:
        """The Kalman update of one scalar measurement: K = P hᵀ / s, x += K·residual, P −= K (P hᵀ)ᵀ."""
        k = [v / s for v in ph]
        self.x = [xi + ki * residual for xi, ki in zip(self.x, k)]
        self.x[2] = wrap_angle(self.x[2])
        P = self.P_upper
        self.P_upper = tuple(P[n] - k[i] * ph[j] for n, (i, j) in enumerate(_PAIRS6))

    def state(self, now: float) -> BodyState:
        x = self.x
        P = self.P_upper
        vx, vy, omega = self.velocity()
        age = now - self.t_fix if self.t_fix is not None else math.inf
        return BodyState(
            body=self.body.name,
            x_m=x[0],
            y_m=x[1],
            theta_rad=wrap_angle(x[2]),
            vx_m_s=vx,
            vy_m_s=vy,
            omega_rad_s=omega,
            cov=(P[0], P[1], P[2], P[1], P[6], P[7], P[2], P[7], P[11]),  # p00 p01 p02 / p11 p12 / p22
            age_s=max(0.0, age),
            stale=age > self.cfg.coast_s,
        )


class RobotFilter(BodyFilter):
    """Unicycle EKF on (x, y, θ, v, ω, b), driven by the commanded (v, ω): v and ω relax to
    the command (time constant `robot_tau_s`, each step's change at most the firmware's ramp,
    `robot_accel_m_s2` / `robot_rot_accel_rad_s2`), ω to the commanded ω plus a slowly varying
    turn-rate bias b (skid in turns, uneven wheels; `robot_bias_tau_s`). While the robot's
    odometry is usable, its increments drive (x, y, θ) instead (`_odometry_step`), and the
    sixth state is the odometry's turn-scale error k in b's place: b waits aside, k is kept
    aside while the commands drive (a robot's track error stays with it).

    While the odometry drives, the state grows by each tag's bias (x, y; `bias`, in mount
    order): a fix is h = p + R(θ)·offset + b_tag, and each b relaxes to zero as a first-order
    Gauss-Markov process, b' = β·b, β = exp(−Δt/`tag_bias_tau_s`), with the stationary spread
    `tag_bias_sigma_m`. The increments pin the pose from one second to the next, so what the
    fixes of one tag keep saying against them is that tag's bias. On the commands alone the
    pose wanders as fast as a bias does: there is none (the fixes are white, as before)."""

    def __init__(self, body: Body, cfg: TrackerConfig) -> None:
        super().__init__(body, cfg)
        self.odo_ref: tuple[int, OdomPose] | None = None  # (segment, odometry pose at t_state)
        self.aside = (0.0, cfg.odom_turn_scale_sigma**2)  # the sixth state not in use: k, or b
        self.bias: list[float] | None = None  # (b_x, b_y) of each tag in mount order, while the odometry drives
        self._pxb: list[float] = []  # covariance of (x, y, θ, k) with the biases, 4 × 4, row-major
        self._pbb: list[float] = []  # the biases' covariance, 4 × 4, row-major
        self._bias_at = {m.tag: 2 * i for i, m in enumerate(body.mounts)}  # a tag's b_x in `bias`

    def seed(self, points: dict[str, tuple[float, float]], var_m2: float, now: float) -> None:
        turn_scale = (self.x[5], self.P_upper[20]) if self.odo_ref is not None else self.aside
        super().seed(points, var_m2, now)
        self.odo_ref, self.aside = None, turn_scale  # seeded on the commands; k is the robot's still
        self.bias = None

    def _start_biases(self) -> None:
        """The biases at zero, with their stationary spread, uncorrelated with the rest (a
        robot of two tags: one with more goes without)."""
        if len(self.body.mounts) == 2:
            var = self.cfg.tag_bias_sigma_m**2
            self.bias, self._pxb = [0.0] * 4, [0.0] * 16
            self._pbb = [var if i % 5 == 0 else 0.0 for i in range(16)]

    def _seed_variances(self, pos_var: float, theta_var: float) -> list[float]:
        c = self.cfg
        return [pos_var, pos_var, theta_var, c.robot_idle_v_sigma_m_s**2, c.robot_idle_omega_sigma_rad_s**2,
                c.robot_bias_sigma_rad_s**2]

    def predict_to(self, now: float, command: Command | None = None, odometry: OdometryTrack | None = None) -> None:
        """To ``now`` on the odometry's increments while it is usable (and the correction of
        the last extrapolation when a new sample came), else on the commands."""
        if self.t_state is None:
            return
        usable = odometry is not None and odometry.usable(now)
        if self.odo_ref is not None and (not usable or self.odo_ref[0] != odometry.segment):
            self.odo_ref = None  # the increments end here: back to b, and no biases
            self.aside = self._swap_sixth(self.aside)
            self.bias = None
        if not usable:
            self._predict_on_commands(now, command)
            return
        t = max(now, self.t_state)
        target = odometry.pose_at(t)
        if self.odo_ref is None:  # the first moment of a segment: no increment yet
            self._predict_on_commands(t, command)
            self.aside = self._swap_sixth(self.aside)
        else:
            if self.bias is None:  # the first increment: it leaves v and ω uncorrelated, as the biases need
                self._start_biases()
            forward, left, turn = relative_pose(self.odo_ref[1], target)
            self._odometry_step(forward, left, turn, t - self.t_state, odometry.rates())
            self.t_state = t
        self.odo_ref = (odometry.segment, target)

    def _swap_sixth(self, value_var: tuple[float, float]) -> tuple[float, float]:
        """Put (value, variance) in the sixth state, uncorrelated with the rest; return what was there."""
        p = list(self.P_upper)
        out = (self.x[5], p[20])
        self.x[5] = value_var[0]
        for i in (5, 10, 14, 17, 19):  # p05, p15, p25, p35, p45
            p[i] = 0.0
        p[20] = value_var[1]
        self.P_upper = tuple(p)
        return out

    def _predict_on_commands(self, now: float, command: Command | None) -> None:
        while now - self.t_state > 1e-9:
            t0 = self.t_state
            end = min(now, t0 + MAX_PREDICT_STEP_S)
            if command is not None and t0 < command.until < end:
                end = command.until  # the command runs out inside this step
            active = command is not None and t0 < command.until
            self._step(end - t0, command if active else None)
            self.t_state = end

    def _step(self, dt: float, command: Command | None) -> None:
        cfg = self.cfg
        x, y, th, v, w, bias = self.x
        if command is not None:
            v_c, w_c, k_b = command.v_m_s, command.omega_rad_s + bias, 1.0
            sv, sw = cfg.robot_v_sigma_m_s, cfg.robot_omega_sigma_rad_s
        else:  # no command in force: the radio stops the robot; expect it to, loosely
            v_c = w_c = k_b = 0.0
            sv, sw = cfg.robot_idle_v_sigma_m_s, cfg.robot_idle_omega_sigma_rad_s
        a = math.exp(-dt / cfg.robot_tau_s)
        beta = math.exp(-dt / cfg.robot_bias_tau_s)
        # each rate's ∂(rate at the end)/∂(rate at the start): a, or 1 while its ramp limits it
        v1, av = _follow(v, v_c, a, cfg.robot_accel_m_s2 * dt)
        w1, aw = _follow(w, w_c, a, cfg.robot_rot_accel_rad_s2 * dt)
        bv, bw = 0.5 * (1.0 + av), 0.5 * (1.0 + aw)  # ∂(mean rate over the step)/∂(rate at its start)
        g = 0.5 * (1.0 - aw) * k_b  # ∂(mean turn rate over the step)/∂bias (0 on the ramp)
        v_bar, w_bar = 0.5 * (v + v1), 0.5 * (w + w1)
        th_mid = th + 0.5 * w_bar * dt
        c, s = math.cos(th_mid), math.sin(th_mid)
        self.x = [x + v_bar * c * dt, y + v_bar * s * dt, wrap_angle(th + w_bar * dt), v1, w1, beta * bias]
        # The Jacobian F is upper triangular: the identity but for these entries, and
        # F33 = av, F44 = aw, F55 = beta.
        f02, f12 = -v_bar * s * dt, v_bar * c * dt  # ∂(x', y')/∂θ_mid
        f03, f13 = bv * c * dt, bv * s * dt
        f04, f14 = f02 * 0.5 * bw * dt, f12 * 0.5 * bw * dt
        f05, f15 = f02 * 0.5 * g * dt, f12 * 0.5 * g * dt
        f24, f25 = bw * dt, g * dt
        f45 = (1.0 - aw) * k_b
        (p00, p01, p02, p03, p04, p05,
              p11, p12, p13, p14, p15,
                   p22, p23, p24, p25,
                        p33, p34, p35,
                             p44, p45,
                                  p55) = self.P_upper
        # F P, row by row of F: the entries (i, k ≥ i) that the upper triangle of F P Fᵀ uses
        fp00 = p00 + f02 * p02 + f03 * p03 + f04 * p04 + f05 * p05
        fp01 = p01 + f02 * p12 + f03 * p13 + f04 * p14 + f05 * p15
        fp02 = p02 + f02 * p22 + f03 * p23 + f04 * p24 + f05 * p25
        fp03 = p03 + f02 * p23 + f03 * p33 + f04 * p34 + f05 * p35
        fp04 = p04 + f02 * p24 + f03 * p34 + f04 * p44 + f05 * p45
        fp05 = p05 + f02 * p25 + f03 * p35 + f04 * p45 + f05 * p55
        fp11 = p11 + f12 * p12 + f13 * p13 + f14 * p14 + f15 * p15
        fp12 = p12 + f12 * p22 + f13 * p23 + f14 * p24 + f15 * p25
        fp13 = p13 + f12 * p23 + f13 * p33 + f14 * p34 + f15 * p35
        fp14 = p14 + f12 * p24 + f13 * p34 + f14 * p44 + f15 * p45
        fp15 = p15 + f12 * p25 + f13 * p35 + f14 * p45 + f15 * p55
        fp22, fp23 = p22 + f24 * p24 + f25 * p25, p23 + f24 * p34 + f25 * p35
        fp24, fp25 = p24 + f24 * p44 + f25 * p45, p25 + f24 * p45 + f25 * p55
        fp33, fp34, fp35 = av * p33, av * p34, av * p35
        fp44, fp45 = aw * p44 + f45 * p45, aw * p45 + f45 * p55
        fp55 = beta * p55
        one_a2 = 1.0 - a * a  # Ornstein-Uhlenbeck: stationary spread sv, sw around the command
        slip = cfg.robot_slip_q * dt
        # (F P) Fᵀ, upper triangle, plus the process noise on the diagonal
        self.P_upper = (
            fp00 + f02 * fp02 + f03 * fp03 + f04 * fp04 + f05 * fp05 + slip,
            fp01 + f12 * fp02 + f13 * fp03 + f14 * fp04 + f15 * fp05,
            fp02 + f24 * fp04 + f25 * fp05, av * fp03, aw * fp04 + f45 * fp05, beta * fp05,
            fp11 + f12 * fp12 + f13 * fp13 + f14 * fp14 + f15 * fp15 + slip,
            fp12 + f24 * fp14 + f25 * fp15, av * fp13, aw * fp14 + f45 * fp15, beta * fp15,
            fp22 + f24 * fp24 + f25 * fp25 + cfg.robot_turn_slip_q * dt, av * fp23, aw * fp24 + f45 * fp25, beta * fp25,
            av * fp33 + sv * sv * one_a2, aw * fp34 + f45 * fp35, beta * fp35,
            aw * fp44 + f45 * fp45 + sw * sw * one_a2, beta * fp45,
            beta * fp55 + cfg.robot_bias_sigma_rad_s**2 * (1.0 - beta * beta),
        )

    def _odometry_step(self, forward: float, left: float, turn: float, dt: float, rates: tuple[float, float]) -> None:
        """The odometry motion model: the increment (forward, left, turn) in the robot's frame
        at the start, rotated into the world by the heading estimate θ, its turn corrected by
        the turn-scale error k (the sixth state here):
            x' = x + c·f − s·l,  y' = y + s·f + c·l,  θ' = θ + (1 + k)·Δθ   (c, s = cos θ, sin θ)
        F is the identity on (x, y, θ, k) but for ∂x'/∂θ = −(y' − y), ∂y'/∂θ = x' − x,
        ∂θ'/∂k = Δθ; the increment's noise is diag(σ_f², σ_l², σ_θ²) in the robot's frame, each
        growing with the motion and the time (`odom_*` settings), so the fixes correct the
        drift. The rates are the odometry's (v, ω), uncorrelated with the pose: they drive
        nothing here."""
        cfg = self.cfg
        x, y, th, _, _, k = self.x
        c, s = math.cos(th), math.sin(th)
        dx, dy = c * forward - s * left, s * forward + c * left
        self.x = [x + dx, y + dy, wrap_angle(th + (1.0 + k) * turn), rates[0], rates[1], k]
        dist = abs(forward)
        var_f = cfg.odom_distance_var_m2_per_m * dist + cfg.odom_pos_q_m2_s * dt
        var_l = cfg.odom_lateral_var_m2_per_m * dist + cfg.odom_pos_q_m2_s * dt
        var_th = (cfg.odom_turn_var_rad2_per_rad * abs(turn) + cfg.odom_heading_var_rad2_per_m * dist
                  + cfg.odom_heading_q_rad2_s * dt)
        f02, f12, f25 = -dy, dx, turn
        p = self.P_upper
        p00, p01, p02, p05, p11, p12, p15, p22, p25, p55 = (p[0], p[1], p[2], p[5], p[6], p[7], p[10], p[11],
                                                            p[14], p[20])
        # F P on rows x, y, θ, k (the rows of v and ω are zero: the odometry's replace them)
        fp00, fp01, fp02, fp05 = p00 + f02 * p02, p01 + f02 * p12, p02 + f02 * p22, p05 + f02 * p25
        fp11, fp12, fp15 = p11 + f12 * p12, p12 + f12 * p22, p15 + f12 * p25
        fp22, fp25 = p22 + f25 * p25, p25 + f25 * p55
        # (F P) Fᵀ + Q, upper triangle; v and ω get the command model's spreads
        self.P_upper = (
            fp00 + f02 * fp02 + c * c * var_f + s * s * var_l,
            fp01 + f12 * fp02 + c * s * (var_f - var_l),
            fp02 + f25 * fp05, 0.0, 0.0, fp05,
            fp11 + f12 * fp12 + s * s * var_f + c * c * var_l,
            fp12 + f25 * fp15, 0.0, 0.0, fp15,
            fp22 + f25 * fp25 + var_th, 0.0, 0.0, fp25,
            cfg.robot_v_sigma_m_s**2, 0.0, 0.0,
            cfg.robot_omega_sigma_rad_s**2, 0.0,
            p55 + cfg.odom_turn_scale_q_per_s * dt,
        )
        if self.bias is not None:
            self._decay_biases(f02, f12, f25, dt)

    def _decay_biases(self, f02: float, f12: float, f25: float, dt: float) -> None:
        """The biases through one odometry step: b' = β·b; their covariance β²·P_bb plus
        σ²(1 − β²) on the diagonal; their covariance with (x, y, θ, k) β·F·P_xb, F being
        `_odometry_step`'s."""
        beta = math.exp(-dt / self.cfg.tag_bias_tau_s)
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, r12, r13, r14, r15 = self._pxb
        self._pxb = [beta * (r0 + f02 * r8), beta * (r1 + f02 * r9), beta * (r2 + f02 * r10), beta * (r3 + f02 * r11),
                     beta * (r4 + f12 * r8), beta * (r5 + f12 * r9), beta * (r6 + f12 * r10), beta * (r7 + f12 * r11),
                     beta * (r8 + f25 * r12), beta * (r9 + f25 * r13), beta * (r10 + f25 * r14), beta * (r11 + f25 * r15),
                     beta * r12, beta * r13, beta * r14, beta * r15]
        b2, q, d = beta * beta, self.cfg.tag_bias_sigma_m**2 * (1.0 - beta * beta), self._pbb
        self._pbb = [b2 * d[0] + q, b2 * d[1], b2 * d[2], b2 * d[3],
                     b2 * d[4], b2 * d[5] + q, b2 * d[6], b2 * d[7],
                     b2 * d[8], b2 * d[9], b2 * d[10] + q, b2 * d[11],
                     b2 * d[12], b2 * d[13], b2 * d[14], b2 * d[15] + q]
        b = self.bias
        self.bias = [beta * b[0], beta * b[1], beta * b[2], beta * b[3]]

    def update(self, mount: Mount, zx: float, zy: float, now: float) -> str:
        """`BodyFilter.update`, with the tag's bias in h while the odometry drives: the EKF on
        (x, y, θ, k, b) (v and ω are the odometry's, uncorrelated with the rest, and stay),
        written out as `BodyFilter.update` is, with this tag's bias first and the other's next."""
        if self.bias is None:
            return super().update(mount, zx, zy, now)
        x0, x1, x2 = self.x[0], self.x[1], self.x[2]
        c, s = math.cos(x2), math.sin(x2)
        ox, oy = mount.x_m, mount.y_m
        b = self.bias
        a = self._bias_at[mount.tag]
        o = 2 - a
        dx = zx - (x0 + c * ox - s * oy) - b[a]
        dy = zy - (x1 + s * ox + c * oy) - b[a + 1]
        jx, jy = -s * ox - c * oy, c * ox - s * oy  # ∂h/∂θ; ∂h/∂(this tag's b) = I
        P, r, d = self.P_upper, self._pxb, self._pbb
        m_xx, m_xy, m_xt, m_xk, m_yy, m_yt, m_yk, m_tt, m_tk, m_kk = (P[0], P[1], P[2], P[5], P[6], P[7], P[10],
                                                                      P[11], P[14], P[20])
        m_xax, m_xay, m_xox, m_xoy = r[a], r[a + 1], r[o], r[o + 1]
        m_yax, m_yay, m_yox, m_yoy = r[4 + a], r[5 + a], r[4 + o], r[5 + o]
        m_tax, m_tay, m_tox, m_toy = r[8 + a], r[9 + a], r[8 + o], r[9 + o]
        m_kax, m_kay, m_kox, m_koy = r[12 + a], r[13 + a], r[12 + o], r[13 + o]
        m_axax, m_axay, m_axox, m_axoy = d[5 * a], d[5 * a + 1], d[4 * a + o], d[4 * a + o + 1]
        m_ayay, m_ayox, m_ayoy = d[5 * a + 5], d[4 * a + 4 + o], d[4 * a + 5 + o]
        m_oxox, m_oxoy, m_oyoy = d[5 * o], d[5 * o + 1], d[5 * o + 5]
        # P Hᵀ, row i: (u_i, w_i), over (x, y, θ, k, this tag's bias, the other's)
        u0, w0 = m_xx + jx * m_xt + m_xax, m_xy + jy * m_xt + m_xay
        u1, w1 = m_xy + jx * m_yt + m_yax, m_yy + jy * m_yt + m_yay
        u2, w2 = m_xt + jx * m_tt + m_tax, m_yt + jy * m_tt + m_tay
        u3, w3 = m_xk + jx * m_tk + m_kax, m_yk + jy * m_tk + m_kay
        u4, w4 = m_xax + jx * m_tax + m_axax, m_yax + jy * m_tax + m_axay
        u5, w5 = m_xay + jx * m_tay + m_axay, m_yay + jy * m_tay + m_ayay
        u6, w6 = m_xox + jx * m_tox + m_axox, m_yox + jy * m_tox + m_ayox
        u7, w7 = m_xoy + jx * m_toy + m_axoy, m_yoy + jy * m_toy + m_ayoy
        s00, s01, s11 = u0 + jx * u2 + u4 + self._fix_var, w0 + jx * w2 + w4, w1 + jy * w2 + w5 + self._fix_var
        verdict = self._gate(mount.tag, dx, dy, s00, s01, s11)
        if verdict is not None:
            return verdict
        i00, i01, i11 = _inverse_upper(s00, s01, s11)
        ka0, kb0 = u0 * i00 + w0 * i01, u0 * i01 + w0 * i11
        ka1, kb1 = u1 * i00 + w1 * i01, u1 * i01 + w1 * i11
        ka2, kb2 = u2 * i00 + w2 * i01, u2 * i01 + w2 * i11
        ka3, kb3 = u3 * i00 + w3 * i01, u3 * i01 + w3 * i11
        ka4, kb4 = u4 * i00 + w4 * i01, u4 * i01 + w4 * i11
        ka5, kb5 = u5 * i00 + w5 * i01, u5 * i01 + w5 * i11
        ka6, kb6 = u6 * i00 + w6 * i01, u6 * i01 + w6 * i11
        ka7, kb7 = u7 * i00 + w7 * i01, u7 * i01 + w7 * i11
        x = self.x
        self.x = [x[0] + (ka0 * dx + kb0 * dy), x[1] + (ka1 * dx + kb1 * dy), wrap_angle(x[2] + (ka2 * dx + kb2 * dy)),
                  x[3], x[4], x[5] + (ka3 * dx + kb3 * dy)]
        own = [b[a] + (ka4 * dx + kb4 * dy), b[a + 1] + (ka5 * dx + kb5 * dy)]
        other = [b[o] + (ka6 * dx + kb6 * dy), b[o + 1] + (ka7 * dx + kb7 * dy)]
        # P − K (P Hᵀ)ᵀ, upper triangle
        m_xx, m_xy, m_xt = m_xx - (ka0 * u0 + kb0 * w0), m_xy - (ka0 * u1 + kb0 * w1), m_xt - (ka0 * u2 + kb0 * w2)
        m_xk, m_xax, m_xay = m_xk - (ka0 * u3 + kb0 * w3), m_xax - (ka0 * u4 + kb0 * w4), m_xay - (ka0 * u5 + kb0 * w5)
        m_xox, m_xoy, m_yy = m_xox - (ka0 * u6 + kb0 * w6), m_xoy - (ka0 * u7 + kb0 * w7), m_yy - (ka1 * u1 + kb1 * w1)
        m_yt, m_yk, m_yax = m_yt - (ka1 * u2 + kb1 * w2), m_yk - (ka1 * u3 + kb1 * w3), m_yax - (ka1 * u4 + kb1 * w4)
        m_yay, m_yox, m_yoy = m_yay - (ka1 * u5 + kb1 * w5), m_yox - (ka1 * u6 + kb1 * w6), m_yoy - (ka1 * u7 + kb1 * w7)
        m_tt, m_tk, m_tax = m_tt - (ka2 * u2 + kb2 * w2), m_tk - (ka2 * u3 + kb2 * w3), m_tax - (ka2 * u4 + kb2 * w4)
        m_tay, m_tox, m_toy = m_tay - (ka2 * u5 + kb2 * w5), m_tox - (ka2 * u6 + kb2 * w6), m_toy - (ka2 * u7 + kb2 * w7)
        m_kk, m_kax, m_kay = m_kk - (ka3 * u3 + kb3 * w3), m_kax - (ka3 * u4 + kb3 * w4), m_kay - (ka3 * u5 + kb3 * w5)
        m_kox, m_koy, m_axax = m_kox - (ka3 * u6 + kb3 * w6), m_koy - (ka3 * u7 + kb3 * w7), m_axax - (ka4 * u4 + kb4 * w4)
        m_axay, m_axox, m_axoy = m_axay - (ka4 * u5 + kb4 * w5), m_axox - (ka4 * u6 + kb4 * w6), m_axoy - (ka4 * u7 + kb4 * w7)
        m_ayay, m_ayox, m_ayoy = m_ayay - (ka5 * u5 + kb5 * w5), m_ayox - (ka5 * u6 + kb5 * w6), m_ayoy - (ka5 * u7 + kb5 * w7)
        m_oxox, m_oxoy, m_oyoy = m_oxox - (ka6 * u6 + kb6 * w6), m_oxoy - (ka6 * u7 + kb6 * w7), m_oyoy - (ka7 * u7 + kb7 * w7)
        self.P_upper = (m_xx, m_xy, m_xt, P[3], P[4], m_xk, m_yy, m_yt, P[8], P[9], m_yk, m_tt, P[12], P[13], m_tk,
                        P[15], P[16], P[17], P[18], P[19], m_kk)
        if a == 0:
            self.bias = own + other
            self._pxb = [m_xax, m_xay, m_xox, m_xoy, m_yax, m_yay, m_yox, m_yoy,
                         m_tax, m_tay, m_tox, m_toy, m_kax, m_kay, m_kox, m_koy]
            self._pbb = [m_axax, m_axay, m_axox, m_axoy, m_axay, m_ayay, m_ayox, m_ayoy,
                         m_axox, m_ayox, m_oxox, m_oxoy, m_axoy, m_ayoy, m_oxoy, m_oyoy]
        else:
            self.bias = other + own
            self._pxb = [m_xox, m_xoy, m_xax, m_xay, m_yox, m_yoy, m_yax, m_yay,
                         m_tox, m_toy, m_tax, m_tay, m_kox, m_koy, m_kax, m_kay]
            self._pbb = [m_oxox, m_oxoy, m_axox, m_ayox, m_oxoy, m_oyoy, m_axoy, m_ayoy,
                         m_axox, m_axoy, m_axax, m_axay, m_ayox, m_ayoy, m_axay, m_ayay]
        self.t_fix = now
        self.gated_runs[mount.tag] = 0
        return ACCEPTED

    def velocity(self) -> tuple[float, float, float]:
        _, _, th, v, w, _ = self.x
        return v * math.cos(th), v * math.sin(th), w


class RigidFilter(BodyFilter):
    """Constant-velocity EKF on (x, y, θ, vx, vy, ω) for a body nobody commands (the box).
    ``sliding``: its fixes say it slides along its face (SLIP_TRIP_M), so the no-slip tie is off."""

    def __init__(self, body: Body, cfg: TrackerConfig) -> None:
        super().__init__(body, cfg)
        self.slip_m = 0.0  # the fixes' along-face innovation, averaged over SLIP_TAU_S
        self.sliding = False

    def seed(self, points: dict[str, tuple[float, float]], var_m2: float, now: float) -> None:
        super().seed(points, var_m2, now)
        self.slip_m, self.sliding = 0.0, False

    def _accepted_innovation(self, c: float, s: float, dx: float, dy: float, now: float) -> None:
        dt = now - self.t_fix if self.t_fix is not None else 0.0
        self.slip_m += dt / (SLIP_TAU_S + dt) * (c * dy - s * dx - self.slip_m)

    def _seed_variances(self, pos_var: float, theta_var: float) -> list[float]:
        return [pos_var, pos_var, theta_var, 0.1, 0.1, 0.05]  # (0.3 m/s)², (0.22 rad/s)²

    def predict_to(self, now: float, command: Command | None = None, odometry: OdometryTrack | None = None) -> None:
        if self.t_state is None:
            return
        dt = now - self.t_state
        if dt <= 0.0:
            return
        x0, x1, x2, x3, x4, x5 = self.x
        self.x = [x0 + dt * x3, x1 + dt * x4, wrap_angle(x2 + dt * x5), x3, x4, x5]
        (p00, p01, p02, p03, p04, p05,
              p11, p12, p13, p14, p15,
                   p22, p23, p24, p25,
                        p33, p34, p35,
                             p44, p45,
                                  p55) = self.P_upper
        # F = [[I, dt I], [0, I]] over (pose, rates); with P = [[A, B], [Bᵀ, C]] in those blocks,
        # F P Fᵀ = [[A + dt (Bᵀ + B'), B'], [B'ᵀ, C]] where B' = B + dt C
        b03, b04, b05 = p03 + dt * p33, p04 + dt * p34, p05 + dt * p35
        b13, b14, b15 = p13 + dt * p34, p14 + dt * p44, p15 + dt * p45
        b23, b24, b25 = p23 + dt * p35, p24 + dt * p45, p25 + dt * p55
        # continuous white acceleration per axis q·[[dt³/3, dt²/2], [dt²/2, dt]], as for a tag
        q, qa = self.cfg.box_q, self.cfg.box_alpha_q
        n3, n2 = dt**3 / 3.0, dt**2 / 2.0
        self.P_upper = (
            p00 + dt * (p03 + b03) + q * n3, p01 + dt * (p13 + b04), p02 + dt * (p23 + b05), b03 + q * n2, b04, b05,
            p11 + dt * (p14 + b14) + q * n3, p12 + dt * (p24 + b15), b13, b14 + q * n2, b15,
            p22 + dt * (p25 + b25) + qa * n3, b23, b24, b25 + qa * n2,
            p33 + q * dt, p34, p35,
            p44 + q * dt, p45,
            p55 + qa * dt,
        )
        self.t_state = now

    def velocity(self) -> tuple[float, float, float]:
        return self.x[3], self.x[4], self.x[5]

    def update_contact_velocity(self, point: tuple[float, float], u: tuple[float, float],
                                cov_u: tuple[float, float, float], cfg: TrackerConfig) -> str:
        """The box's velocity at ``point`` across its back face (n = (cos θ, sin θ)) is that of
        ``u`` (covariance ``cov_u``: xx, xy, yy): h = n·(vx − ω·r_y, vy + ω·r_x), r = point − p,
        with `contact_normal_sigma_m_s`² added. Only across: along the face a plate slides.
        "tied" if it passed the gate, else "lost" (the plate leaves the face) and nothing is
        taken."""
        x0, x1, th, vx, vy, w = self.x
        rx, ry = point[0] - x0, point[1] - x1
        c, s = math.cos(th), math.sin(th)
        e_n = c * (u[0] - (vx - w * ry)) + s * (u[1] - (vy + w * rx))
        h_n = [-s * w, c * w, 0.0, c, s, -c * ry + s * rx]  # ∂h/∂(x, y, θ, vx, vy, ω), θ through r only
        u00, u01, u11 = cov_u
        ph, hph = self._project(h_n)
        s_nn = hph + c * c * u00 + 2 * c * s * u01 + s * s * u11 + cfg.contact_normal_sigma_m_s**2
        if e_n * e_n / s_nn > cfg.gate_d2:
            return "lost"
        self._apply(ph, s_nn, e_n)
        return "tied"

    def update_no_slip(self, sigma_m_s: float) -> bool:
        """Pushed across its back face, the box does not slide along it: its velocity along the
        face, h = −sin θ·vx + cos θ·vy, is 0 within ``sigma_m_s``. False while its fixes say it
        slides after all (``sliding``, with hysteresis) or the speed is beyond the gate: nothing
        taken."""
        th, vx, vy = self.x[2], self.x[3], self.x[4]
        c, s = math.cos(th), math.sin(th)
        lateral = -s * vx + c * vy
        if self.sliding:
            self.sliding = abs(self.slip_m) >= SLIP_CLEAR_M or abs(lateral) >= SLIP_SPEED_M_S
        else:
            self.sliding = abs(self.slip_m) > SLIP_TRIP_M
        if self.sliding:
            return False
        ph, hph = self._project([0.0, 0.0, -(c * vx + s * vy), -s, c, 0.0])
        var = hph + sigma_m_s**2
        if lateral * lateral / var > self.cfg.gate_d2:
            return False
        self._apply(ph, var, -lateral)
        return True


def _upper_of_diagonal(d: list[float]) -> tuple[float, ...]:
    """`BodyFilter.P_upper` of diag(d)."""
    return tuple(d[i] if i == j else 0.0 for i in range(6) for j in range(i, 6))


def rigid_fit(mounts: tuple[Mount, ...], points: dict[str, tuple[float, float]]) -> tuple[float, float, float, float]:
    """Least-squares pose (x, y, θ) putting ``mounts`` (body frame) onto ``points`` (global),
    and Σ|offset − mean offset|² (m², how well the tags pin the heading). Exact for two tags:
    θ = angle(g2 − g1) − angle(o2 − o1), p = ḡ − R(θ)·ō."""
    n = len(mounts)
    obx = sum(m.x_m for m in mounts) / n
    oby = sum(m.y_m for m in mounts) / n
    gbx = sum(points[m.tag][0] for m in mounts) / n
    gby = sum(points[m.tag][1] for m in mounts) / n
    cross = dot = spread2 = 0.0
    for m in mounts:
        ox, oy = m.x_m - obx, m.y_m - oby
        gx, gy = points[m.tag][0] - gbx, points[m.tag][1] - gby
        cross += ox * gy - oy * gx
        dot += ox * gx + oy * gy
        spread2 += ox * ox + oy * oy
    theta = math.atan2(cross, dot)
    c, s = math.cos(theta), math.sin(theta)
    return gbx - (c * obx - s * oby), gby - (s * obx + c * oby), wrap_angle(theta), spread2


# --- the whole tracker -----------------------------------------------------------------------


class Tracker:
    """Every tag track and body filter of one body map; feed it fixes, commands and the
    robots' odometry (without odometry it is the UWB-and-commands tracker it always was)."""

    def __init__(self, body_map: BodyMap, cfg: TrackerConfig | None = None) -> None:
        self.body_map = body_map
        self.cfg = cfg or TrackerConfig()
        self.tracks = {tag: TagTrack(tag, self.cfg) for tag in body_map.tags}
        self.bodies: dict[str, BodyFilter] = {
            b.name: (RobotFilter if b.kind == ROBOT else RigidFilter)(b, self.cfg) for b in body_map.bodies
        }
        self.commands: dict[str, Command] = {}
        self.odometry: dict[str, OdometryTrack] = {}
        self.forces: dict[str, tuple[float, float]] = {}  # robot -> (plate force N, when)
        self.holding: dict[str, bool] = {}  # robot -> its plate's velocity agreed across the face when last tied
        self._tied_at = -math.inf  # the last velocity tie
        self.counts: Counter[str] = Counter()

    def _predict(self, bf: BodyFilter, now: float) -> None:
        name = bf.body.name
        bf.predict_to(now, self.commands.get(name), self.odometry.get(name))

    # --- input --------------------------------------------------------------------------------

    def on_command(self, robot: str, v_m_s: float, omega_rad_s: float, ttl_s: float, now: float) -> bool:
        """A velocity command for ``robot``, in force for ``ttl_s`` from ``now``. False if it is
        not a robot of the body map or its numbers are not finite."""
        bf = self.bodies.get(robot)
        finite = math.isfinite(v_m_s) and math.isfinite(omega_rad_s) and math.isfinite(ttl_s)
        if not isinstance(bf, RobotFilter) or not finite or ttl_s <= 0:
            self.counts["commands_refused"] += 1
            return False
        now = float(now)  # the body filters compute on floats: a numpy scalar would make every product a numpy call
        if bf.t_state is not None:
            self._predict(bf, now)  # the old command ran until now
        self.commands[robot] = Command(float(v_m_s), float(omega_rad_s), now + float(ttl_s))
        self.counts["commands"] += 1
        return True

    def on_odometry(self, robot: str, x_m: float, y_m: float, theta_rad: float, segment: int, now: float) -> bool:
        """One odometry sample of ``robot`` (its odometry frame, continuous within ``segment``)
        received at ``now``. The robot's filter is moved on to ``now`` by the increment since
        the last moment it was predicted to. False if not a robot or not finite."""
        bf = self.bodies.get(robot)
        if not isinstance(bf, RobotFilter) or not all(map(math.isfinite, (x_m, y_m, theta_rad, now))):
            self.counts["odometry_refused"] += 1
            return False
        track = self.odometry.get(robot)
        if track is None:
            track = self.odometry[robot] = OdometryTrack(self.cfg.odom_stale_s)
        now = float(now)  # as in on_command
        sampled = now - self.cfg.odom_latency_s  # on the fixes' time line: extrapolated to now below
        if not track.add(OdomPose(sampled, float(x_m), float(y_m), float(theta_rad)), int(segment)):
            self.counts["odometry_segments"] += 1
        self.counts["odometry"] += 1
        if bf.t_state is not None:
            self._predict(bf, now)
        return True

    def on_force(self, robot: str, force_n: float, now: float, stale: bool = False) -> bool:
        """A plate force reading of ``robot`` at ``now``. While both plates feel force, the
        reading ties the box's pose to this robot's (`contact.py`): a scalar measurement of the
        box, its variance `contact_sigma_m`² plus the robot's pose variance through the
        geometry. True if it was applied."""
        if stale or not math.isfinite(force_n) or not isinstance(self.bodies.get(robot), RobotFilter):
            self.forces.pop(robot, None)
            return False
        now = float(now)
        self.forces[robot] = (float(force_n), now)
        if not self._in_contact(now):
            return False
        box = self.bodies.get("box")
        return box is not None and self._tie_position(box, robot, now)

    def _tie_position(self, box: "BodyFilter", robot: str, now: float) -> bool:
        """The plate of ``robot`` on the box's back face (`contact.py`), its variance
        `contact_sigma_m`² plus the robot's pose covariance through the geometry."""
        bf = self.bodies[robot]
        if not (box.live(now) and bf.live(now)) or not self.holding.get(robot, True):
            return False
        self._predict(box, now)
        self._predict(bf, now)
        r = contact_residual(tuple(box.x[:3]), tuple(bf.x[:3]), self.forces[robot][0], self.cfg.contact_stiffness_n_m)
        p = bf.P_upper
        dx, dy, dth = r.d_robot
        var = (self.cfg.contact_sigma_m**2 + dx * dx * p[0] + dy * dy * p[6] + dth * dth * p[11]
               + 2.0 * (dx * dy * p[1] + dx * dth * p[2] + dy * dth * p[7]))
        applied = box.update_scalar(-r.g_m, r.d_box, var)
        self.counts["contact_applied" if applied else "contact_gated"] += 1
        return applied

    def _tie_velocities(self, box: "BodyFilter", now: float) -> None:
        """While both plates push, at most every `contact_period_s`: each plate's velocity (its
        robot's pose and rates: the odometry's while usable) across the back face is the box's
        at the plate's centre (``contact_tied``). One that disagrees has left the face
        (``contact_lost``), and its position tie waits for an agreement again."""
        cfg = self.cfg
        if now - self._tied_at < cfg.contact_period_s or not self._in_contact(now) or not box.live(now):
            return
        self._tied_at = now
        self._predict(box, now)
        for robot in self.body_map.robots:
            bf = self.bodies[robot]
            if not bf.live(now):
                continue
            self._predict(bf, now)
            verdict = box.update_contact_velocity(*self._plate_motion(robot, bf, now), cfg)
            self.holding[robot] = verdict != "lost"
            self.counts[f"contact_{verdict}"] += 1
        self.counts["contact_no_slip" if box.update_no_slip(cfg.contact_slip_sigma_m_s) else "contact_slip"] += 1

    def _plate_motion(self, robot: str, bf: "BodyFilter", now: float):
        """The plate's centre, its velocity and that velocity's covariance (2x2, from the robot's
        heading and rates and their covariance), in the world frame."""
        cfg = self.cfg
        p = bf.P_upper
        track = self.odometry.get(robot)
        if track is not None and track.usable(now):
            v, w = track.rates()
            cov = ((p[11], 0.0, 0.0), (0.0, cfg.contact_rate_sigma_m_s**2, 0.0), (0.0, 0.0, cfg.contact_turn_sigma_rad_s**2))
        else:
            v, w = bf.x[3], bf.x[4]
            cov = ((p[11], p[12], p[13]), (p[12], p[15], p[16]), (p[13], p[16], p[18]))  # over θ, v, ω
        reach = PLATE_MOUNT_X_M - max(self.forces[robot][0], 0.0) / cfg.contact_stiffness_n_m
        th = bf.x[2]
        c, s = math.cos(th), math.sin(th)
        centre = (bf.x[0] + reach * c, bf.x[1] + reach * s)
        u = (v * c - w * reach * s, v * s + w * reach * c)
        jx = (-v * s - w * reach * c, c, -reach * s)  # ∂u/∂(θ, v, ω)
        jy = (v * c - w * reach * s, s, reach * c)
        cjx = [sum(row[k] * jx[k] for k in range(3)) for row in cov]
        cjy = [sum(row[k] * jy[k] for k in range(3)) for row in cov]
        return centre, u, (sum(a * b for a, b in zip(jx, cjx)), sum(a * b for a, b in zip(jx, cjy)),
                           sum(a * b for a, b in zip(jy, cjy)))

    def _in_contact(self, now: float) -> bool:
        robots = [b.name for b in self.body_map.bodies if b.kind == ROBOT]
        cfg = self.cfg
        return len(robots) == 2 and all(
            r in self.forces and self.forces[r][0] >= cfg.contact_min_force_n
            and now - self.forces[r][1] <= cfg.contact_stale_s for r in robots)

    def on_fix(self, tag: str, x_m: float, y_m: float, now: float) -> FixOutcome:
        """One fix of a known tag (global metres) at ``now``. KeyError for an unknown tag,
        ValueError for a non-finite position."""
        return self.begin_fix(tag, x_m, y_m, now).finish()

    def begin_fix(self, tag: str, x_m: float, y_m: float, now: float) -> "PendingFix":
        """`on_fix` in two halves: the body's new pose (``.body``, None if the fix moved no
        body) now, and the tag's own Kalman update, the costlier half, in ``.finish()`` — so a
        service can send the pose first. The outcome is the same as `on_fix`'s; ``finish``
        must come before the tracker takes anything else."""
        track = self.tracks[tag]
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            raise ValueError(f"fix of {tag} is not finite: ({x_m}, {y_m})")
        x_m, y_m, now = float(x_m), float(y_m), float(now)  # plain floats for the body filter, as in on_command
        verdict = track.gate(x_m, y_m, now)
        self.counts[verdict] += 1
        fix = PendingFix(track, verdict, x_m, y_m, now, pending=verdict == ACCEPTED)  # the body filter uses the fix itself
        owner = self.body_map.owner(tag)
        body = owner[0] if owner else None
        if body is None or verdict == GATED:
            return fix
        bf = self.bodies[body.name]
        if not bf.live(now):
            fix.update_track()  # seeding reads every track
            if not self._seed(bf, now):
                return fix
            body_verdict = SEEDED
        else:
            if isinstance(bf, RigidFilter) and self.forces:
                self._tie_velocities(bf, now)
            self._predict(bf, now)
            body_verdict = bf.update(owner[1], x_m, y_m, now)
            if body_verdict == REINIT:
                fix.update_track()
                if not self._seed(bf, now):
                    body_verdict = GATED
        self.counts[BODY_COUNTS[body_verdict]] += 1
        fix.body_verdict = body_verdict
        if body_verdict != GATED:
            fix.body = bf.state(now)
        return fix

    def _seed(self, bf: BodyFilter, now: float) -> bool:
        """Seed a body from its tags' tracks, if every one of them is live."""
        tracks = [self.tracks[m.tag] for m in bf.body.mounts]
        if not all(t.live(now) for t in tracks):
            return False
        points, var = {}, 0.0
        for t in tracks:
            t.predict_to(now)
            points[t.tag] = (t.x[0], t.x[1])
            var = max(var, t.P_upper[0], t.P_upper[4])
        bf.seed(points, var, now)
        if isinstance(bf, RobotFilter) and bf.body.name in self.commands:
            cmd = self.commands[bf.body.name]
            if now < cmd.until:
                bf.x[3], bf.x[4] = cmd.v_m_s, cmd.omega_rad_s
        return True

    # --- output -------------------------------------------------------------------------------

    def tag_state(self, tag: str, now: float) -> TagState | None:
        """The tag's estimate predicted to ``now``; None before its first fix."""
        track = self.tracks[tag]
        return track.state(now) if track.seeded else None

    def body_state(self, name: str, now: float) -> BodyState | None:
        """The body's pose predicted to ``now`` (coasting on its motion model); None before
        it was first seeded."""
        bf = self.bodies[name]
        if bf.t_state is None:
            return None
        now = float(now)  # as in on_command
        self._predict(bf, now)
        return bf.state(now)
