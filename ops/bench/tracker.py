"""Tracker benchmark: the uwb service's filters (`services.uwb.tracker`) on simulated runs,
against the thesis's way of doing it — the raw tag midpoint and the atan2 heading of the
latest fix of each tag (appendix A.3, droneHeadingConditioner) — measured in the same run on
the same fixes.

The runs are generated here, pure and seeded (no simulator, no bus): two robots driven by
piecewise-constant commands at 0.1–0.3 m/s with turns, following them imperfectly (a first-
order lag, per-segment speed and turn-rate scale errors and a turn-rate bias — see the
constants below — so the filter's motion model is not the truth's); a box gliding at 0.1–0.3
m/s along a gently turning course (the same model, turns 0.3x); every tag fixed at 12 Hz
with σ = 0.15 m Gaussian noise per axis and 2 % outliers displaced 1–5 m. Errors are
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
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from services.radio.sip import RobotOdometry
from services.scalar import wrap_angle
from services.uwb.bodies import DEFAULT_BODY_MAP, BodyMap
from services.uwb.tracker import TagState, TagTrack, Tracker, TrackerConfig
from sim.odometry import OdometryParams, SkidSteerOdometry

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


@dataclass
class Run:
    """One simulated run: true poses at SIM_HZ, commands, and the fix stream (time-sorted)."""

    t: np.ndarray  # (n,)
    truth: dict[str, np.ndarray]  # body -> (n, 3) x, y, theta
    commands: list[tuple[float, str, float, float]]  # (t, robot, v, omega)
    fixes: list[tuple[float, str, float, float, bool]]  # (t, tag, x, y, is_outlier)
    odometry: list[tuple[float, str, float, float, float, int]]  # (t, robot, x, y, θ, segment) as decoded


def simulate(seed: int, duration_s: float, body_map: BodyMap = DEFAULT_BODY_MAP) -> Run:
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
    fixes: list[tuple[float, str, float, float, bool]] = []
    for body in body_map.bodies:
        for mount in body.mounts:
            phase = rng.uniform(0.0, 1.0 / FIX_HZ)
            for tf in np.arange(phase, duration_s, 1.0 / FIX_HZ):
                i = min(int(round(tf * SIM_HZ)), n - 1)
                px, py, pth = truth[body.name][i]
                gx, gy = body.tag_positions(px, py, pth)[mount.tag]
                outlier = rng.random() < OUTLIER_RATE
                if outlier:
                    r, a = rng.uniform(1.0, 5.0), rng.uniform(-math.pi, math.pi)
                    gx, gy = gx + r * math.cos(a), gy + r * math.sin(a)
                else:
                    gx, gy = gx + rng.normal(0.0, SIGMA_M), gy + rng.normal(0.0, SIGMA_M)
                fixes.append((float(tf), mount.tag, float(gx), float(gy), outlier))
    fixes.sort(key=lambda f: f[0])
    commands.sort(key=lambda c: c[0])
    odometry.sort(key=lambda o: o[0])
    return Run(t, truth, commands, fixes, odometry)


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
             track_cls: type[TagTrack] = TagTrack, odometry: bool = False) -> dict:
    """Errors against the truth at every fix, and what each `on_fix` (and, with ``odometry``,
    each `on_odometry`) cost."""
    tracker = Tracker(body_map, cfg or TrackerConfig(sigma_m=SIGMA_M))
    tracker.tracks = {tag: track_cls(tag, tracker.cfg) for tag in tracker.tracks}
    err = {b.name: {"pos": [], "head": [], "raw_pos": [], "raw_head": [], "raw_pos_inlier": []} for b in body_map.bodies}
    latest: dict[str, tuple[float, float]] = {}
    latest_outlier: dict[str, bool] = {}
    costs_ns: list[int] = []
    odometry_costs_ns: list[int] = []
    samples = run.odometry if odometry else []
    ci = oi = 0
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
        sim = simulate(seed, seconds)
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
    out["wall_s"] = round(time.perf_counter() - wall0, 1)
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
    out["fused_targets_met"] = bool(
        out["fused_robot_pos_rms_m"] <= 0.02
        and out["fused_robot_heading_rms_deg"] <= 1.5
        and out["fused_box_pos_rms_m"] <= 0.035
        and out["fused_box_heading_rms_deg"] <= 0.8
        and out["fused_update_ratio"] <= 1.5
    )
    return out
