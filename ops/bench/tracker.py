"""Tracker benchmark: the uwb service's filters (`services.uwb.tracker`) on simulated runs,
against the thesis's way of doing it — the raw tag midpoint and the atan2 heading of the
latest fix of each tag (appendix A.3, droneHeadingConditioner) — measured in the same run on
the same fixes.

The runs are generated here, pure and seeded (no simulator, no bus): two robots driven by
piecewise-constant commands at 0.1–0.3 m/s with turns, following them imperfectly (a first-
order lag, per-segment speed and turn-rate scale errors and a turn-rate bias — see the
constants below — so the filter's motion model is not the truth's); a box gliding at 0.1–0.3
m/s along a gently turning course (the same model, turns 0.3x); every tag fixed at 12 Hz
with σ = 0.15 m Gaussian noise per axis, 2 % outliers displaced 1–5 m, and the simulator's
wandering bias on top (`sim.uwb_model.UwbParams`: Gauss–Markov, σ 0.03 m and 5 s, each tag and
axis on its own; issue #21's specified UWB has it, and no filter can average it away); with
``--no-bias`` the fixes are the same but for the bias. Errors are
taken at every fix after a 5 s warm-up: position error is the distance of the body's estimated
centre from the true one; heading errors are wrapped. The update cost is the wall time of one
`Tracker.on_fix` call (tag filter + body filter), p50 over every fix; its baseline is the same
tracker with the tag filter it had before (`FilterpyTagTrack`: filterpy's KalmanFilter), run on
the same fixes in the same run, whose estimates it must reproduce.

The same runs again with the robots' odometry (issue #21): each robot's encoders and ARCOS's
dead reckoning as the simulator models them (`sim.odometry`: scale, mismatch and track errors,
slip at PUSH_FORCE_N, random walks; its own seeded stream, so the fixes are the same), a SIP
every 100 ms, reaching the tracker SIP_LATENCY_S later through the radio's decoder and
unwrapper (`services.radio.sip.RobotOdometry`). The `fused_*` figures are that tracker's, on the
same fixes as the UWB-alone figures above it; `fused_update_ratio` is its `on_fix` p50 over the
UWB-alone tracker's, measured in the same run.

And the contact scenario (`simulate_pushing`, PUSH_SECONDS a run, the same seeds): the two
robots pushing the box on its back face — the plates creeping and now and then sliding along
it, a robot now and then backing off — with the plates' 2 Hz readings, the same fix model, the
commands and the SIPs. Each run goes through three trackers on the same inputs: UWB and commands
alone (`contact_alone_*`, the baseline), with the plates' contact (`contact_basicx_*`: no
odometry, as the thesis's boards) and with contact and odometry (`contact_*`);
`contact_update_ratio` is the last one's `on_fix` p50 over the first's, and `contact_counts`
its velocity ties (tied, lost) and position ties (applied, gated). `fused_targets_met`
holds issue #21's targets: the robots' from the odometry runs, the box's from the pushing runs.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

from services.radio.sip import RobotOdometry
from services.scalar import wrap_angle
from services.scene import PLATE_MOUNT_X_M
from services.uwb.bodies import DEFAULT_BODY_MAP, BodyMap
from services.uwb.contact import CONTACT_OFFSET_M
from services.uwb.tracker import TagState, TagTrack, Tracker, TrackerConfig
from sim.odometry import OdometryParams, SkidSteerOdometry
from sim.uwb_model import UwbParams

FIX_HZ = 12.0  # per tag, as the thesis's hub
CMD_HZ = 10.0
CMD_TTL_S = 0.5
SIM_HZ = 100.0
SIGMA_M = 0.15
OUTLIER_RATE = 0.02
WARMUP_S = 5.0
# How the simulated robots (and box) disobey their commands, per 3–8 s segment:
V_SCALE_SIGMA = 0.05  # speed 5 % off
OMEGA_SCALE_SIGMA = 0.10  # turn rate 10 % off (a skid-steered Pioneer 3-AT turns inexactly)
OMEGA_BIAS_SIGMA_RAD_S = 0.015  # and drifts ~0.9°/s even when told to go straight
ROBOT_LAG_S = 0.25  # first-order response to a new command
V_WOBBLE_M_S = 0.01  # fast random speed wobble (bumps, wheel slip), stationary 1σ
OMEGA_WOBBLE_RAD_S = 0.015  # fast random turn-rate wobble: heading random walk ≈ 0.6°/√s
PUSH_FORCE_N = 50.0  # the plate load the odometry's wheel slip sees (the robots push all the time)
SIP_LATENCY_S = 0.07  # a SIP's 30 ms radio latency and its ~40 ms on a 9600-baud wire
ODOMETRY = OdometryParams()
UWB = UwbParams()  # the wandering bias's σ and time constant, the simulator's


@dataclass
class Run:
    """One simulated run: true poses at SIM_HZ, commands, and the fix stream (time-sorted)."""

    t: np.ndarray  # (n,)
    truth: dict[str, np.ndarray]  # body -> (n, 3) x, y, theta
    commands: list[tuple[float, str, float, float]]  # (t, robot, v, omega)
    fixes: list[tuple[float, str, float, float, bool]]  # (t, tag, x, y, is_outlier)
    odometry: list[tuple[float, str, float, float, float, int]]  # (t, robot, x, y, θ, segment) as decoded
    forces: list[tuple[float, str, float]] = field(default_factory=list)  # (t, robot, N) plate readings as received


def simulate(seed: int, duration_s: float, body_map: BodyMap = DEFAULT_BODY_MAP, uwb_bias: bool = True) -> Run:
    rng = np.random.default_rng(seed)
    n = int(duration_s * SIM_HZ) + 1
    t = np.arange(n) / SIM_HZ
    dt = 1.0 / SIM_HZ
    truth: dict[str, np.ndarray] = {}
    commands: list[tuple[float, str, float, float]] = []
    odometry: list[tuple[float, str, float, float, float, int]] = []
    odo_rng = np.random.default_rng([seed, 21])  # a stream of its own: the fixes stay those of the seed
    starts = {"robot1": (-3.0, -5.6, 0.0), "robot2": (-3.0, -4.4, 0.0), "box": (-1.0, -5.0, 0.0)}
    for body in body_map.bodies:
        x, y, th = starts.get(body.name, (rng.uniform(-4, 4), rng.uniform(-6, 6), rng.uniform(-math.pi, math.pi)))
        pose = np.zeros((n, 3))
        v = w = 0.0
        seg_end = 0.0
        v_cmd = w_cmd = v_scale = w_scale = bias = 0.0
        next_cmd = 0.0
        lag = math.exp(-dt / ROBOT_LAG_S)
        wobble = math.sqrt(1.0 - lag * lag)  # so the wobble's stationary spread is its constant
        encoders = SkidSteerOdometry(ODOMETRY, odo_rng) if body.kind == "robot" else None
        decoder = RobotOdometry()
        sip_every = round(ODOMETRY.sip_period_s * SIM_HZ)
        for i in range(n):
            ti = t[i]
            if ti >= seg_end:  # a new segment: straight or turning, 3–8 s
                seg_end = ti + rng.uniform(3.0, 8.0)
                v_cmd = rng.uniform(0.1, 0.3)
                w_cmd = 0.0 if rng.random() < 0.4 else rng.uniform(-0.35, 0.35)
                if body.kind != "robot":
                    w_cmd *= 0.3  # a 4 m box turns gently
                # wheels do not do quite what they are told: per segment, a speed error, a
                # turn-rate scale error (skid steering) and a turn-rate bias
                v_scale = 1.0 + rng.normal(0.0, V_SCALE_SIGMA)
                w_scale = 1.0 + rng.normal(0.0, OMEGA_SCALE_SIGMA)
                bias = rng.normal(0.0, OMEGA_BIAS_SIGMA_RAD_S)
            if body.kind == "robot" and ti >= next_cmd - 1e-9:
                commands.append((float(ti), body.name, v_cmd, w_cmd))
                next_cmd += 1.0 / CMD_HZ
            v = lag * v + (1 - lag) * (v_cmd * v_scale) + rng.normal(0.0, V_WOBBLE_M_S * wobble)
            w = lag * w + (1 - lag) * (w_cmd * w_scale + bias) + rng.normal(0.0, OMEGA_WOBBLE_RAD_S * wobble)
            pose[i] = (x, y, th)
            if encoders is not None:
                encoders.advance(dt, v, w, PUSH_FORCE_N)
                if i % sip_every == sip_every - 1:
                    for _, sample in decoder.feed(encoders.sip(), ti + dt + SIP_LATENCY_S):
                        odometry.append((sample.t_s, body.name, sample.x_m, sample.y_m, sample.theta_rad, sample.segment))
            x += v * math.cos(th) * dt
            y += v * math.sin(th) * dt
            th = wrap_angle(th + w * dt)
        truth[body.name] = pose
    fixes = _fixes(t, truth, body_map, rng, np.random.default_rng([seed, 24]) if uwb_bias else None)
    commands.sort(key=lambda c: c[0])
    odometry.sort(key=lambda o: o[0])
    return Run(t, truth, commands, fixes, odometry)


# The pushing runs (the contact scenario): the box driven along a gently turning course, both
# robots behind it with their plates on its back face, each plate creeping along the face
# (mostly it sticks), now and then sliding, and a robot now and then backing off the box.
PUSH_V_M_S = (0.08, 0.2)  # the box's speed, per 4–10 s segment
PUSH_OMEGA_RAD_S = 0.08  # its turn rate, at most (a 4 m box pushed by two robots turns slowly)
PUSH_FORCE_MEAN_N, PUSH_FORCE_SIGMA_N, PUSH_FORCE_TAU_S = 30.0, 8.0, 1.0  # each plate's load
PUSH_CREEP_M_S, PUSH_CREEP_TAU_S = 0.005, 2.0  # the plate's speed along the face while it sticks, 1σ
PUSH_SLIDE_RATE_HZ, PUSH_SLIDE_M_S, PUSH_SLIDE_S = 1 / 30, (0.02, 0.05), (1.0, 3.0)  # a plate sliding along
PUSH_BACKOFF_RATE_HZ, PUSH_BACKOFF_M_S, PUSH_BACKOFF_S = 1 / 45, 0.1, (1.0, 2.0)  # a robot backing off
PUSH_SLIDE_TAU_S = 0.5  # how smoothly a slide starts and stops
PUSH_TURN_TAU_S, PUSH_TURN_MAX_RAD_S = 0.3, 0.3  # a robot's heading follows its plate's direction of travel
PLATE_PERIOD_S, PLATE_NOISE_N, PLATE_LATENCY_S = 0.5, 0.5, 0.04  # the firmware's 500 ms average, the modem
PUSH_SECONDS, PUSH_SECONDS_LONG = 60.0, 300.0  # each pushing run (three trackers each: the bench's 30 s)


def simulate_pushing(seed: int, duration_s: float, body_map: BodyMap = DEFAULT_BODY_MAP, uwb_bias: bool = True) -> Run:
    """A pushing run: fixes, commands and SIPs as `simulate` makes them, of a box pushed by the
    two robots, and the plates' readings (``forces``). While a plate touches the box the truth
    keeps `services.uwb.contact`'s geometry (the plate's centre half a plate behind the back
    face, the mount compressed by the force); the plate's position along the face creeps and
    slides; a robot drives where its plate goes (its heading lags the plate's direction of
    travel, so it is off square by a few degrees); a robot backing off opens a gap at
    PUSH_BACKOFF_M_S and comes back, its force zero meanwhile."""
    rng = np.random.default_rng([seed, 22])
    n = int(duration_s * SIM_HZ) + 1
    t = np.arange(n) / SIM_HZ
    dt = 1.0 / SIM_HZ
    box, box_v = np.zeros((n, 3)), np.zeros((n, 3))  # pose; (vx, vy, ω)
    x, y, th, v, w = -2.0, -5.0, 0.3, 0.0, 0.0
    seg_end = v_cmd = w_cmd = 0.0
    lag = math.exp(-dt / ROBOT_LAG_S)
    for i in range(n):
        if t[i] >= seg_end:
            seg_end = t[i] + rng.uniform(4.0, 10.0)
            v_cmd = rng.uniform(*PUSH_V_M_S)
            w_cmd = 0.0 if rng.random() < 0.4 else rng.uniform(-PUSH_OMEGA_RAD_S, PUSH_OMEGA_RAD_S)
        v, w = lag * v + (1 - lag) * v_cmd, lag * w + (1 - lag) * w_cmd
        box[i], box_v[i] = (x, y, th), (v * math.cos(th), v * math.sin(th), w)
        x, y, th = x + v * math.cos(th) * dt, y + v * math.sin(th) * dt, wrap_angle(th + w * dt)
    truth = {"box": box}
    forces_true: dict[str, np.ndarray] = {}
    stiffness = TrackerConfig().contact_stiffness_n_m
    a_f, a_c, a_h, a_s = (math.exp(-dt / tau) for tau in (PUSH_FORCE_TAU_S, PUSH_CREEP_TAU_S, PUSH_TURN_TAU_S,
                                                          PUSH_SLIDE_TAU_S))
    for name, side in (("robot1", -1.0), ("robot2", 1.0)):
        along, creep, sliding, gap, force = side * 1.0, 0.0, 0.0, 0.0, PUSH_FORCE_MEAN_N
        slide_until = backoff_until = -1.0
        slide_v = 0.0
        rth = box[0, 2]
        pose, f_true = np.zeros((n, 3)), np.zeros(n)
        for i in range(n):
            ti = t[i]
            if ti > WARMUP_S and ti >= max(slide_until, backoff_until):
                if rng.random() < PUSH_SLIDE_RATE_HZ * dt:
                    slide_until = ti + rng.uniform(*PUSH_SLIDE_S)
                    slide_v = rng.choice((-1.0, 1.0)) * rng.uniform(*PUSH_SLIDE_M_S)
                elif rng.random() < PUSH_BACKOFF_RATE_HZ * dt:
                    backoff_until = ti + rng.uniform(*PUSH_BACKOFF_S)
            creep = a_c * creep + rng.normal(0.0, PUSH_CREEP_M_S * math.sqrt(1 - a_c * a_c))
            sliding = a_s * sliding + (1 - a_s) * (slide_v if ti < slide_until else 0.0)  # it starts and stops smoothly
            along_v = creep + sliding
            if not 0.6 <= side * (along + along_v * dt) <= 1.4:  # the formation keeps its plates on the box
                along_v = 0.0
            along += along_v * dt
            force = a_f * force + (1 - a_f) * PUSH_FORCE_MEAN_N + rng.normal(0.0, PUSH_FORCE_SIGMA_N * math.sqrt(1 - a_f * a_f))
            gap = gap + PUSH_BACKOFF_M_S * dt if ti < backoff_until else max(0.0, gap - PUSH_BACKOFF_M_S * dt)
            f = 0.0 if gap > 0.0 else max(force, 0.0)
            bx, by, bth = box[i]
            c, s = math.cos(bth), math.sin(bth)
            back = -(CONTACT_OFFSET_M + gap)
            px, py = bx + c * back - s * along, by + s * back + c * along
            # where the plate's contact point goes along with the box and the face: the heading's aim
            vx, vy, om = box_v[i]
            travel = math.atan2(vy + om * (c * back - s * along) + c * along_v, vx - om * (s * back + c * along) - s * along_v)
            turn = (1 - a_h) * wrap_angle(travel - rth)
            rth = wrap_angle(rth + max(-PUSH_TURN_MAX_RAD_S * dt, min(PUSH_TURN_MAX_RAD_S * dt, turn)))
            reach = PLATE_MOUNT_X_M - f / stiffness
            pose[i] = (px - reach * math.cos(rth), py - reach * math.sin(rth), rth)
            f_true[i] = f
        truth[name], forces_true[name] = pose, f_true
    commands, odometry, forces = _pushing_inputs(t, truth, forces_true, rng, seed)
    order = ("robot1", "robot2", "box")
    fixes = _fixes(t, truth, body_map, rng, np.random.default_rng([seed, 25]) if uwb_bias else None)
    return Run(t, {b: truth[b] for b in order}, commands, fixes, odometry, forces)


def _pushing_inputs(t, truth, forces_true, rng, seed):
    """The robots' commands (their true motion, disobeyed as in `simulate`), SIPs and plate readings."""
    dt = 1.0 / SIM_HZ
    commands, odometry, forces = [], [], []
    odo_rng = np.random.default_rng([seed, 23])
    sip_every = round(ODOMETRY.sip_period_s * SIM_HZ)
    plate_every = round(PLATE_PERIOD_S * SIM_HZ)
    for name in ("robot1", "robot2"):
        pose, f_true = truth[name], forces_true[name]
        encoders, decoder = SkidSteerOdometry(ODOMETRY, odo_rng), RobotOdometry()
        v_scale = w_scale = 1.0
        bias = 0.0
        for i in range(len(t) - 1):
            d = pose[i + 1] - pose[i]
            c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
            v, w = (c * d[0] + s * d[1]) / dt, wrap_angle(d[2]) / dt
            if i % round(5.0 * SIM_HZ) == 0:  # the commands disobeyed afresh every 5 s
                v_scale, w_scale = 1 + rng.normal(0, V_SCALE_SIGMA), 1 + rng.normal(0, OMEGA_SCALE_SIGMA)
                bias = rng.normal(0.0, OMEGA_BIAS_SIGMA_RAD_S)
            if i % round(SIM_HZ / CMD_HZ) == 0:
                commands.append((float(t[i]), name, v / v_scale, (w - bias) / w_scale))
            encoders.advance(dt, v, w, f_true[i])
            if i % sip_every == sip_every - 1:
                for _, sample in decoder.feed(encoders.sip(), t[i] + dt + SIP_LATENCY_S):
                    odometry.append((sample.t_s, name, sample.x_m, sample.y_m, sample.theta_rad, sample.segment))
            if i % plate_every == plate_every - 1:
                reading = float(np.mean(f_true[i + 1 - plate_every:i + 1])) + rng.normal(0.0, PLATE_NOISE_N)
                forces.append((float(t[i]) + dt + PLATE_LATENCY_S, name, reading))
    return sorted(commands), sorted(odometry), sorted(forces)


def _fixes(t, truth, body_map, rng, bias_rng=None) -> list[tuple[float, str, float, float, bool]]:
    """Every tag fixed at FIX_HZ, σ SIGMA_M per axis, OUTLIER_RATE outliers 1–5 m off; with
    ``bias_rng`` each tag's wandering bias added (its own stream: the fixes are otherwise the
    same)."""
    n, duration_s = len(t), t[-1]
    fixes: list[tuple[float, str, float, float, bool]] = []
    decay = math.exp(-1.0 / (FIX_HZ * UWB.bias_tau_s))
    kick = UWB.bias_sigma_m * math.sqrt(1.0 - decay * decay)
    for body in body_map.bodies:
        for mount in body.mounts:
            phase = rng.uniform(0.0, 1.0 / FIX_HZ)
            times = np.arange(phase, duration_s, 1.0 / FIX_HZ)
            biases = np.zeros((len(times), 2))
            if bias_rng is not None and len(times):
                steps = bias_rng.normal(0.0, 1.0, (len(times), 2))
                biases[0] = UWB.bias_sigma_m * steps[0]  # from the stationary spread
                for k in range(1, len(times)):
                    biases[k] = decay * biases[k - 1] + kick * steps[k]
            for tf, (bx, by) in zip(times, biases):
                i = min(int(round(tf * SIM_HZ)), n - 1)
                px, py, pth = truth[body.name][i]
                gx, gy = body.tag_positions(px, py, pth)[mount.tag]
                outlier = rng.random() < OUTLIER_RATE
                if outlier:
                    r, a = rng.uniform(1.0, 5.0), rng.uniform(-math.pi, math.pi)
                    gx, gy = gx + r * math.cos(a), gy + r * math.sin(a)
                else:
                    gx, gy = gx + rng.normal(0.0, SIGMA_M), gy + rng.normal(0.0, SIGMA_M)
                fixes.append((float(tf), mount.tag, float(gx + bx), float(gy + by), outlier))  # an outlier's too
    fixes.sort(key=lambda f: f[0])
    return fixes


class FilterpyTagTrack(TagTrack):
    """The tag filter as it was until it was written out on floats: filterpy's KalmanFilter,
    its F and Q filled in place, a closed-form 2x2 inverse. The update cost's baseline."""

    _H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])

    def __init__(self, tag: str, cfg: TrackerConfig) -> None:  # not TagTrack's: x and P_upper are the filter's
        self.tag, self.cfg, self._fix_var = tag, cfg, cfg.sigma_m**2
        self.kf = KalmanFilter(dim_x=4, dim_z=2)
        self.kf.H = self._H.copy()
        self.kf.R = np.eye(2) * cfg.sigma_m**2
        self.kf.inv = _inv2
        self.kf.F = self._F = np.eye(4)
        self.kf.Q = self._Q = np.zeros((4, 4))
        self.t_state = self.t_fix = None
        self.gated_run = 0

    @property
    def x(self) -> list[float]:
        return self.kf.x.tolist()

    @property
    def P_upper(self) -> tuple[float, ...]:
        P = self.kf.P
        return tuple(P[i, j] for i in range(4) for j in range(i, 4))

    def seed(self, x: float, y: float, now: float) -> None:
        self.kf.x = np.array([x, y, 0.0, 0.0])
        v2 = self.cfg.seed_speed_sigma_m_s**2
        self.kf.P = np.diag([self.cfg.sigma_m**2, self.cfg.sigma_m**2, v2, v2])
        self.t_state = self.t_fix = now
        self.gated_run = 0

    def predict_to(self, now: float) -> None:
        if self.t_state is None or now - self.t_state <= 0.0:
            return
        dt = now - self.t_state
        F, Q, q = self._F, self._Q, self.cfg.tag_q
        F[0, 2] = F[1, 3] = dt
        Q[0, 0] = Q[1, 1] = q * dt**3 / 3.0
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = q * dt**2 / 2.0
        Q[2, 2] = Q[3, 3] = q * dt
        self.kf.predict()
        self.t_state = now

    def _gate_distance2(self, x: float, y: float, now: float) -> float:
        xs = self.kf.x.tolist()
        P = self.kf.P.ravel().tolist()
        dt = max(0.0, now - self.t_state) if self.t_state is not None else 0.0
        qp = self.cfg.tag_q * dt**3 / 3.0
        dt2, r2 = dt * dt, self._fix_var
        s00 = P[0] + dt * (P[2] + P[8]) + dt2 * P[10] + qp + r2
        s01 = P[1] + dt * (P[3] + P[9]) + dt2 * P[11]
        s11 = P[5] + dt * (P[7] + P[13]) + dt2 * P[15] + qp + r2
        dx, dy = x - (xs[0] + dt * xs[2]), y - (xs[1] + dt * xs[3])
        det = s00 * s11 - s01 * s01
        return (s11 * dx * dx - 2.0 * s01 * dx * dy + s00 * dy * dy) / det if det > 0.0 else math.inf

    def update(self, x: float, y: float, now: float) -> None:
        self.predict_to(now)
        self.kf.update(np.array([x, y]), H=self.kf.H)
        self.t_fix = now
        self.gated_run = 0

    def state(self, now: float) -> TagState:
        self.predict_to(now)
        x = self.kf.x.tolist()
        age = now - self.t_fix if self.t_fix is not None else math.inf
        return TagState(self.tag, x[0], x[1], x[2], x[3], tuple(self.kf.P.ravel().tolist()), max(0.0, age),
                        age > self.cfg.coast_s)


def _inv2(S: np.ndarray) -> np.ndarray:
    a, b, c, d = S.ravel().tolist()
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


def raw_pose(body, latest: dict[str, tuple[float, float]]) -> tuple[float, float, float] | None:
    """The thesis's pose: midpoint of the latest fix of each of two tags, heading the normal
    of the line through them (droneHeadingConditioner, with our body-frame convention)."""
    a, b = body.mounts[0], body.mounts[1]
    if a.tag not in latest or b.tag not in latest:
        return None
    (ax, ay), (bx, by) = latest[a.tag], latest[b.tag]
    heading = math.atan2(by - ay, bx - ax) - math.atan2(b.y_m - a.y_m, b.x_m - a.x_m)
    mx, my = (ax + bx) / 2, (ay + by) / 2
    c, s = math.cos(heading), math.sin(heading)
    ox, oy = (a.x_m + b.x_m) / 2, (a.y_m + b.y_m) / 2
    return mx - (c * ox - s * oy), my - (s * ox + c * oy), wrap_angle(heading)


def evaluate(run: Run, cfg: TrackerConfig | None = None, body_map: BodyMap = DEFAULT_BODY_MAP,
             track_cls: type[TagTrack] = TagTrack, odometry: bool = False, contact: bool = False) -> dict:
    """Errors against the truth at every fix, and what each `on_fix` (and, with ``odometry``,
    each `on_odometry`) cost; with ``contact`` the plates' readings go in too."""
    tracker = Tracker(body_map, cfg or TrackerConfig(sigma_m=SIGMA_M))
    tracker.tracks = {tag: track_cls(tag, tracker.cfg) for tag in tracker.tracks}
    err = {b.name: {"pos": [], "head": [], "raw_pos": [], "raw_head": [], "raw_pos_inlier": []} for b in body_map.bodies}
    latest: dict[str, tuple[float, float]] = {}
    latest_outlier: dict[str, bool] = {}
    costs_ns: list[int] = []
    odometry_costs_ns: list[int] = []
    samples = run.odometry if odometry else []
    readings = run.forces if contact else []
    ci = oi = fi = 0
    for tf, tag, gx, gy, outlier in run.fixes:
        while ci < len(run.commands) and run.commands[ci][0] <= tf:
            tc, robot, v, w = run.commands[ci]
            tracker.on_command(robot, v, w, CMD_TTL_S, tc)
            ci += 1
        while oi < len(samples) and samples[oi][0] <= tf:
            to, robot, ox, oy, oth, segment = samples[oi]
            t0 = time.perf_counter_ns()
            tracker.on_odometry(robot, ox, oy, oth, segment, to)
            odometry_costs_ns.append(time.perf_counter_ns() - t0)
            oi += 1
        while fi < len(readings) and readings[fi][0] <= tf:
            tr, robot, force = readings[fi]
            tracker.on_force(robot, force, tr)
            fi += 1
        t0 = time.perf_counter_ns()
        tracker.on_fix(tag, gx, gy, tf)
        costs_ns.append(time.perf_counter_ns() - t0)
        latest[tag] = (gx, gy)
        latest_outlier[tag] = outlier
        owner = body_map.owner(tag)
        if owner is None or owner[0] is None or tf < WARMUP_S:
            continue
        body = owner[0]
        i = min(int(round(tf * SIM_HZ)), len(run.t) - 1)
        tx, ty, tth = run.truth[body.name][i]
        est = tracker.body_state(body.name, tf)
        raw = raw_pose(body, latest)
        if est is None or raw is None:
            continue
        e = err[body.name]
        e["pos"].append(math.hypot(est.x_m - tx, est.y_m - ty))
        e["head"].append(wrap_angle(est.theta_rad - tth))
        e["raw_pos"].append(math.hypot(raw[0] - tx, raw[1] - ty))
        e["raw_head"].append(wrap_angle(raw[2] - tth))
        if not any(latest_outlier.get(m.tag, False) for m in body.mounts):
            e["raw_pos_inlier"].append(e["raw_pos"][-1])
    return {"errors": err, "costs_ns": costs_ns, "odometry_costs_ns": odometry_costs_ns, "counts": dict(tracker.counts)}


def _rms(values) -> float:
    a = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=None, help="runs (default 4, --long 20)")
    p.add_argument("--seconds", type=float, default=None, help="length of each run (default 90, --long 300)")
    p.add_argument("--seed", type=int, default=1, help="first seed (default 1)")
    p.add_argument("--no-bias", action="store_true",
                   help="the fixes without the UWB's wandering bias (white noise and outliers only)")


def run(args: argparse.Namespace) -> dict:
    seeds = args.seeds or (20 if args.long else 4)
    seconds = args.seconds or (300.0 if args.long else 90.0)
    wall0 = time.perf_counter()
    pooled = {k: [] for k in ("robot_pos", "robot_head", "robot_raw_pos", "robot_raw_head", "robot_raw_pos_inlier",
                              "box_pos", "box_head", "box_raw_pos", "box_raw_head", "box_raw_pos_inlier")}
    fused_pooled = {k: [] for k in ("robot_pos", "robot_head", "box_pos", "box_head")}
    costs: list[int] = []
    fused_costs: list[int] = []
    odometry_costs: list[int] = []
    reference_costs: list[int] = []
    differs_m = 0.0  # the most a position error differs from the reference filter's
    counts: dict[str, int] = {}
    fixes = outliers = 0
    for seed in range(args.seed, args.seed + seeds):
        sim = simulate(seed, seconds, uwb_bias=not args.no_bias)
        fixes += len(sim.fixes)
        outliers += sum(1 for f in sim.fixes if f[4])
        reference = evaluate(sim, track_cls=FilterpyTagTrack)
        result = evaluate(sim)
        # the fixes here arrive without the hub's latency: a SIP is SIP_LATENCY_S older than they are
        fused = evaluate(sim, TrackerConfig(sigma_m=SIGMA_M, odom_latency_s=SIP_LATENCY_S), odometry=True)
        costs += result["costs_ns"]
        fused_costs += fused["costs_ns"]
        odometry_costs += fused["odometry_costs_ns"]
        for body, e in fused["errors"].items():
            kind = "box" if body == "box" else "robot"
            fused_pooled[f"{kind}_pos"] += e["pos"]
            fused_pooled[f"{kind}_head"] += e["head"]
        reference_costs += reference["costs_ns"]
        for body, e in result["errors"].items():
            pos, ref = np.asarray(e["pos"]), np.asarray(reference["errors"][body]["pos"])
            differs_m = max(differs_m, float(np.max(np.abs(pos - ref))) if pos.shape == ref.shape else math.inf)
        for k, v in result["counts"].items():
            counts[k] = counts.get(k, 0) + v
        for body, e in result["errors"].items():
            kind = "box" if body == "box" else "robot"
            pooled[f"{kind}_pos"] += e["pos"]
            pooled[f"{kind}_head"] += e["head"]
            pooled[f"{kind}_raw_pos"] += e["raw_pos"]
            pooled[f"{kind}_raw_head"] += e["raw_head"]
            pooled[f"{kind}_raw_pos_inlier"] += e["raw_pos_inlier"]
    us = np.asarray(costs) / 1e3
    out = {
        "runs": seeds,
        "uwb_bias_sigma_m": 0.0 if args.no_bias else UWB.bias_sigma_m,
        "seconds_each": seconds,
        "fixes": fixes,
        "outliers_injected": outliers,
        "outliers_gated": counts.get("gated", 0),
        "robot_pos_rms_m": round(_rms(pooled["robot_pos"]), 4),
        "robot_pos_raw_rms_m": round(_rms(pooled["robot_raw_pos"]), 4),
        "robot_pos_raw_inlier_rms_m": round(_rms(pooled["robot_raw_pos_inlier"]), 4),
        "robot_heading_rms_deg": round(math.degrees(_rms(pooled["robot_head"])), 2),
        "robot_heading_raw_rms_deg": round(math.degrees(_rms(pooled["robot_raw_head"])), 2),
        "box_pos_rms_m": round(_rms(pooled["box_pos"]), 4),
        "box_pos_raw_rms_m": round(_rms(pooled["box_raw_pos"]), 4),
        "box_pos_raw_inlier_rms_m": round(_rms(pooled["box_raw_pos_inlier"]), 4),
        "box_heading_rms_deg": round(math.degrees(_rms(pooled["box_head"])), 2),
        "box_heading_raw_rms_deg": round(math.degrees(_rms(pooled["box_raw_head"])), 2),
        "update_p50_us": round(float(np.percentile(us, 50)), 1),
        "update_p99_us": round(float(np.percentile(us, 99)), 1),
        "reference_update_p50_us": round(float(np.percentile(np.asarray(reference_costs) / 1e3, 50)), 1),
        "reference_max_pos_diff_m": differs_m,
    }
    out["update_ratio"] = round(out["update_p50_us"] / out["reference_update_p50_us"], 3)
    out["robot_pos_ratio"] = round(out["robot_pos_rms_m"] / out["robot_pos_raw_rms_m"], 3)
    out["box_pos_ratio"] = round(out["box_pos_rms_m"] / out["box_pos_raw_rms_m"], 3)
    out["targets_met"] = bool(
        out["robot_pos_ratio"] <= 0.5
        and out["box_pos_ratio"] <= 0.5
        and out["robot_heading_rms_deg"] <= 5.0
        and out["box_heading_rms_deg"] <= 2.0
        and out["update_p50_us"] <= 100.0
        and out["update_ratio"] <= 0.5
        and out["reference_max_pos_diff_m"] <= 1e-9
    )
    out.update(_fused_figures(fused_pooled, fused_costs, odometry_costs, out["update_p50_us"]))
    out.update(_contact_figures(args.seed, seeds, PUSH_SECONDS_LONG if args.long else PUSH_SECONDS, not args.no_bias))
    out["fused_targets_met"] = bool(
        out["fused_robot_pos_rms_m"] <= 0.02
        and out["fused_robot_heading_rms_deg"] <= 1.5
        and out["contact_box_pos_rms_m"] <= 0.035
        and out["contact_box_heading_rms_deg"] <= 0.8
        and out["fused_update_ratio"] <= 1.5
        and out["contact_update_ratio"] <= 1.5
    )
    out["wall_s"] = round(time.perf_counter() - wall0, 1)
    return out


CONTACT_VARIANTS = {  # name: evaluate()'s switches
    "contact_alone": {},  # UWB and commands: the same run's baseline
    "contact_basicx": {"contact": True},  # no odometry: the thesis's boards send none
    "contact": {"contact": True, "odometry": True},
}


def _contact_figures(first_seed: int, seeds: int, seconds: float, uwb_bias: bool = True) -> dict:
    """The pushing runs (`simulate_pushing`), each through the UWB-alone tracker, the tracker
    with the plates' contact and no odometry, and with both: the box's and the robots' RMS
    errors, and the contact tracker's `on_fix` p50 over the UWB-alone one's."""
    pooled = {v: {k: [] for k in ("robot_pos", "robot_head", "box_pos", "box_head")} for v in CONTACT_VARIANTS}
    costs: dict[str, list[int]] = {v: [] for v in CONTACT_VARIANTS}
    counts: dict[str, int] = {}
    for seed in range(first_seed, first_seed + seeds):
        sim = simulate_pushing(seed, seconds, uwb_bias=uwb_bias)
        for variant, switches in CONTACT_VARIANTS.items():
            result = evaluate(sim, TrackerConfig(sigma_m=SIGMA_M, odom_latency_s=SIP_LATENCY_S), **switches)
            costs[variant] += result["costs_ns"]
            for body, e in result["errors"].items():
                kind = "box" if body == "box" else "robot"
                pooled[variant][f"{kind}_pos"] += e["pos"]
                pooled[variant][f"{kind}_head"] += e["head"]
            if variant == "contact":
                for k, v in result["counts"].items():
                    if k.startswith("contact_"):
                        counts[k] = counts.get(k, 0) + v
    out: dict = {}
    for variant, p in pooled.items():
        out[f"{variant}_box_pos_rms_m"] = round(_rms(p["box_pos"]), 4)
        out[f"{variant}_box_heading_rms_deg"] = round(math.degrees(_rms(p["box_head"])), 2)
        out[f"{variant}_robot_pos_rms_m"] = round(_rms(p["robot_pos"]), 4)
        out[f"{variant}_robot_heading_rms_deg"] = round(math.degrees(_rms(p["robot_head"])), 2)
    p50 = {v: float(np.percentile(np.asarray(c) / 1e3, 50)) for v, c in costs.items()}
    out["contact_update_p50_us"] = round(p50["contact"], 1)
    out["contact_alone_update_p50_us"] = round(p50["contact_alone"], 1)
    out["contact_update_ratio"] = round(p50["contact"] / p50["contact_alone"], 3)
    out["contact_update_mean_ratio"] = round(float(np.mean(costs["contact"]) / np.mean(costs["contact_alone"])), 3)
    out["contact_counts"] = {k.removeprefix("contact_"): v for k, v in sorted(counts.items())}
    return out


def _fused_figures(pooled: dict[str, list[float]], costs_ns: list[int], odometry_costs_ns: list[int],
                   alone_p50_us: float) -> dict:
    """The UWB + odometry tracker's figures, and issue #21's targets for them."""
    p50 = round(float(np.percentile(np.asarray(costs_ns) / 1e3, 50)), 1)
    out = {
        "fused_robot_pos_rms_m": round(_rms(pooled["robot_pos"]), 4),
        "fused_robot_heading_rms_deg": round(math.degrees(_rms(pooled["robot_head"])), 2),
        "fused_box_pos_rms_m": round(_rms(pooled["box_pos"]), 4),
        "fused_box_heading_rms_deg": round(math.degrees(_rms(pooled["box_head"])), 2),
        "fused_update_p50_us": p50,
        "fused_update_ratio": round(p50 / alone_p50_us, 3),
        "odometry_update_p50_us": round(float(np.percentile(np.asarray(odometry_costs_ns) / 1e3, 50)), 1),
    }
    return out
