"""Odometry in the tracker, against closed forms and synthetic runs: increments compose exactly
on SE(2), the odometry step's written-out covariance is the numpy EKF's, the track
interpolates and extrapolates on the line through its samples and gives up when stale or at a
new segment; on a drifting robot the fused heading beats UWB and commands alone while the fixes
hold the drift; a reset of the odometry (a new segment) does not move the estimate, odometry
that stops hands over to the commands exactly as a tracker that never had any, and odometry
that comes back is used again."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from services.scalar import wrap_angle
from services.uwb.bodies import DEFAULT_BODY_MAP as BODIES
from services.uwb.odometry import OdometryTrack, OdomPose, relative_pose
from services.uwb.tracker import RobotFilter, Tracker, TrackerConfig

ROBOT = BODIES.body("robot1")
SIM_HZ = 100
FIX_DT = 1 / 12  # per tag
SIP_DT = 0.1
CMD_DT = 0.1


def _compose(world: tuple[float, float, float], inc: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, th = world
    fwd, left, turn = inc
    return x + math.cos(th) * fwd - math.sin(th) * left, y + math.sin(th) * fwd + math.cos(th) * left, th + turn


def _robot_filter(x=1.0, y=-2.0, th=0.3) -> RobotFilter:
    bf = RobotFilter(ROBOT, TrackerConfig())
    bf.seed(dict(zip(ROBOT.tags, ROBOT.tag_positions(x, y, th).values())), 0.01, 0.0)
    return bf


# --- the pure parts ---------------------------------------------------------------------------


def test_increments_compose_exactly_to_the_whole_motion():
    """Applying rel(a, b) then rel(b, c) from a world pose is applying rel(a, c): the filter's
    mean after many small odometry steps is the world pose composed with a⁻¹∘c, whatever the
    offset between the odometry frame and the world."""
    rng = np.random.default_rng(3)
    odo = [OdomPose(0.1 * i, *rng.normal(0, 2, 2), rng.normal(0, 3)) for i in range(30)]
    bf = _robot_filter()
    bf.x[5] = 0.0  # no turn-scale error: the increments as they are
    start = tuple(bf.x[:3])
    for a, b in zip(odo, odo[1:]):
        bf._odometry_step(*relative_pose(a, b), 0.1, (0.0, 0.0))
    ex, ey, eth = _compose(start, relative_pose(odo[0], odo[-1]))
    assert bf.x[0] == pytest.approx(ex, abs=1e-9) and bf.x[1] == pytest.approx(ey, abs=1e-9)
    assert wrap_angle(bf.x[2] - eth) == pytest.approx(0.0, abs=1e-9)


def test_the_odometry_step_is_the_numpy_ekf():
    """F P Fᵀ + Q with F = I but ∂x'/∂θ = −Δy, ∂y'/∂θ = Δx, ∂θ'/∂k = Δθ, v and ω replaced;
    Q the body-frame increment noise rotated into the world."""
    cfg = TrackerConfig()
    rng = np.random.default_rng(5)
    bf = _robot_filter()
    for _ in range(50):
        A = rng.normal(size=(6, 6))
        P = A @ A.T * 0.01
        bf.P_upper = tuple(P[np.triu_indices(6)])
        bf.x = list(rng.normal(size=6))
        fwd, left, turn, dt = rng.normal(0, 0.05), rng.normal(0, 0.005), rng.normal(0, 0.05), 0.08
        th = bf.x[2]
        c, s = math.cos(th), math.sin(th)
        dx, dy = c * fwd - s * left, s * fwd + c * left
        F = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 1.0])
        F[0, 2], F[1, 2], F[2, 5] = -dy, dx, turn
        var_f = cfg.odom_distance_var_m2_per_m * abs(fwd) + cfg.odom_pos_q_m2_s * dt
        var_l = cfg.odom_lateral_var_m2_per_m * abs(fwd) + cfg.odom_pos_q_m2_s * dt
        var_th = (cfg.odom_turn_var_rad2_per_rad * abs(turn) + cfg.odom_heading_var_rad2_per_m * abs(fwd)
                  + cfg.odom_heading_q_rad2_s * dt)
        R = np.array([[c, -s], [s, c]])
        Q = np.zeros((6, 6))
        Q[:2, :2] = R @ np.diag([var_f, var_l]) @ R.T
        Q[2, 2], Q[3, 3], Q[4, 4] = var_th, cfg.robot_v_sigma_m_s**2, cfg.robot_omega_sigma_rad_s**2
        Q[5, 5] = cfg.odom_turn_scale_q_per_s * dt
        x0 = list(bf.x)
        bf._odometry_step(fwd, left, turn, dt, (0.25, -0.1))
        np.testing.assert_allclose(bf.P, F @ P @ F.T + Q, atol=1e-12)
        assert bf.x[:2] == pytest.approx([x0[0] + dx, x0[1] + dy], abs=1e-12)
        assert wrap_angle(bf.x[2] - x0[2] - (1.0 + x0[5]) * turn) == pytest.approx(0.0, abs=1e-12)
        assert bf.x[3:] == pytest.approx([0.25, -0.1, x0[5]], abs=1e-12)


def test_the_track_interpolates_extrapolates_and_gives_up():
    track = OdometryTrack(stale_s=0.5)
    assert track.add(OdomPose(1.0, 0.0, 0.0, 0.0), segment=0) is False  # a segment's first sample
    assert not track.usable(1.0)  # no rate yet
    assert track.add(OdomPose(1.1, 0.03, 0.0, 0.02), segment=0) is True
    assert track.usable(1.1) and track.usable(1.6) and not track.usable(1.61)
    assert track.pose_at(1.05) == pytest.approx((1.05, 0.015, 0.0, 0.01))
    assert track.pose_at(1.15) == pytest.approx((1.15, 0.045, 0.0, 0.03))  # on at the last rate
    v, w = track.rates()
    assert v == pytest.approx(0.3) and w == pytest.approx(0.2)
    track.add(OdomPose(1.1, 0.04, 0.0, 0.02), segment=0)  # read in the same burst: the newer holds
    assert track.pose_at(1.1).x_m == pytest.approx(0.04) and track.previous.t_s == 1.0
    assert track.add(OdomPose(1.2, 5.0, 5.0, 1.0), segment=1) is False  # new segment: no rate
    assert not track.usable(1.2) and track.previous is None
    track.add(OdomPose(1.3, 5.0, 5.1, 1.0), segment=1)
    assert track.usable(1.3)
    track.add(OdomPose(2.0, 5.0, 5.2, 1.0), segment=1)  # after a silence: no rate over it
    assert not track.usable(2.0)


# --- synthetic runs ---------------------------------------------------------------------------


def drive(seed: int, seconds: float, reset_at: float | None = None, silent: tuple[float, float] | None = None):
    """A robot that disobeys its commands (turns 15 % more, drifts 0.6°/s), fixed at 12 Hz a
    tag with σ = 0.15 m, and its odometry, 2 % long and with a 5 % track error, in a frame
    turned and shifted from the world's. ``reset_at``: the odometry zeroes itself (a new
    segment); ``silent``: no SIPs in that interval. Returns (events, truth(t))."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SIM_HZ) + 1
    dt = 1 / SIM_HZ
    truth = np.zeros((n, 3))
    x, y, th = -2.0, -5.0, 0.4
    ox = oy = oth = 0.0  # odometry pose
    events = []
    segment = 0
    for i in range(n):
        t = i * dt
        v_cmd = 0.25
        w_cmd = 0.3 * math.sin(2 * math.pi * t / 12.0) if t > 3 else 0.0
        v, w = v_cmd, w_cmd * 1.15 + 0.01
        truth[i] = (x, y, th)
        if i % round(CMD_DT * SIM_HZ) == 0:
            events.append((t, "cmd", (v_cmd, w_cmd)))
        if i % round(SIP_DT * SIM_HZ) == 0 and not (silent and silent[0] <= t < silent[1]):
            if reset_at is not None and abs(t - reset_at) < dt / 2:
                ox = oy = oth = 0.0
                segment += 1
            events.append((t, "odom", (ox, oy, oth, segment)))
        x += v * math.cos(th) * dt
        y += v * math.sin(th) * dt
        th += w * dt
        d_odo, t_odo = v * dt * 1.02, w * dt * 1.05 + rng.normal(0, 1e-4)
        ox += d_odo * math.cos(oth + t_odo / 2)
        oy += d_odo * math.sin(oth + t_odo / 2)
        oth += t_odo
    for k, tag in enumerate(ROBOT.tags):
        for tf in np.arange(0.5 * k * FIX_DT, seconds, FIX_DT):
            i = int(round(tf * SIM_HZ))
            gx, gy = ROBOT.tag_positions(*truth[i])[tag]
            events.append((float(tf), "fix", (tag, gx + rng.normal(0, 0.15), gy + rng.normal(0, 0.15))))
    events.sort(key=lambda e: (e[0], e[1]))
    return events, lambda t: truth[min(int(round(t * SIM_HZ)), n - 1)]


def feed(tracker: Tracker, event, odometry: bool = True) -> None:
    t, kind, data = event
    if kind == "cmd":
        tracker.on_command("robot1", *data, 0.5, t)
    elif kind == "odom":
        if odometry:
            tracker.on_odometry("robot1", *data, t)
    else:
        tracker.on_fix(data[0], data[1], data[2], t)


def errors(events, truth, tracker: Tracker, odometry: bool = True, warmup_s: float = 5.0, after=None):
    """(position error m, heading error rad, normalised heading error) at every fix from the
    warm-up on."""
    out = []
    for e in events:
        feed(tracker, e, odometry)
        if e[1] == "fix" and e[0] >= warmup_s and (after is None or e[0] >= after):
            est = tracker.body_state("robot1", e[0])
            tx, ty, tth = truth(e[0])
            dth = wrap_angle(est.theta_rad - tth)
            out.append((math.hypot(est.x_m - tx, est.y_m - ty), dth, dth / math.sqrt(est.cov[8])))
    return np.asarray(out)


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def test_odometry_sharpens_the_heading_and_the_fixes_hold_its_drift():
    events, truth = drive(seed=1, seconds=60.0)
    alone = errors(events, truth, Tracker(BODIES), odometry=False)
    fused = errors(events, truth, Tracker(BODIES))
    assert _rms(fused[:, 1]) < 0.5 * _rms(alone[:, 1])  # 6.4° → 1.5° (seed 1)
    assert math.degrees(_rms(fused[:, 1])) < 2.0
    assert _rms(fused[:, 0]) < _rms(alone[:, 0])
    # the odometry alone drifts (5 % of every turn, 2 % of every metre); the fused estimate
    # does not: its last 10 s are no worse than its first
    late = fused[-240:]
    assert math.degrees(np.max(np.abs(late[:, 1]))) < 4.0 and np.max(late[:, 0]) < 0.1
    # and it says how sure it is: the heading error in its own σ has a spread near 1
    assert 0.3 < _rms(fused[:, 2]) < 2.0


def test_an_odometry_reset_does_not_move_the_estimate_and_is_used_again():
    events, truth = drive(seed=2, seconds=40.0, reset_at=20.0)
    tracker = Tracker(BODIES)
    before = [e for e in events if e[0] < 20.0]
    errors(before, truth, tracker)
    s0 = tracker.body_state("robot1", 19.99)
    errors([e for e in events if 20.0 <= e[0] < 20.21], truth, tracker)
    s1 = tracker.body_state("robot1", 20.21)
    fused = errors([e for e in events if e[0] >= 20.21], truth, tracker)
    assert tracker.counts["odometry_segments"] == 2  # the start and the reset
    # over the reset the estimate moved on with the robot, not to the odometry's origin
    (x0, y0, th0), (x1, y1, th1) = truth(19.99), truth(20.21)
    assert math.hypot(s1.x_m - s0.x_m - (x1 - x0), s1.y_m - s0.y_m - (y1 - y0)) < 0.02
    assert abs(math.degrees(wrap_angle(s1.theta_rad - s0.theta_rad - (th1 - th0)))) < 1.0
    assert tracker.bodies["robot1"].odo_ref is not None and tracker.bodies["robot1"].odo_ref[0] == 1
    assert math.degrees(_rms(fused[:, 1])) < 2.0 and _rms(fused[:, 0]) < 0.06


def test_odometry_that_stops_hands_over_to_the_commands_and_comes_back():
    """No SIPs from 20 s to 30 s: 0.5 s after the last one the filter moves exactly as a
    tracker that never had odometry (a copy of it, fed the same), stays sane on the commands,
    and takes the odometry again from the second SIP after the silence."""
    events, truth = drive(seed=3, seconds=45.0, silent=(20.0, 30.0))
    tracker = Tracker(BODIES)
    errors([e for e in events if e[0] < 20.6], truth, tracker)
    shadow = copy.deepcopy(tracker)
    shadow.odometry.clear()
    shadow.bodies["robot1"].odo_ref = None
    gap = [e for e in events if 20.6 <= e[0] < 30.0]
    on_commands = errors(gap, truth, tracker, after=20.6)
    errors(gap, truth, shadow, odometry=False)
    assert tracker.bodies["robot1"].x == shadow.bodies["robot1"].x
    assert tracker.bodies["robot1"].P_upper == shadow.bodies["robot1"].P_upper
    assert np.max(on_commands[:, 0]) < 0.25 and math.degrees(np.max(np.abs(on_commands[:, 1]))) < 15.0
    back = errors([e for e in events if e[0] >= 30.0], truth, tracker, after=33.0)
    assert tracker.bodies["robot1"].odo_ref is not None
    assert math.degrees(_rms(back[:, 1])) < 2.0


def test_odometry_of_no_robot_or_not_finite_is_refused():
    tracker = Tracker(BODIES)
    assert not tracker.on_odometry("box", 0.0, 0.0, 0.0, 0, 1.0)
    assert not tracker.on_odometry("robot1", math.nan, 0.0, 0.0, 0, 1.0)
    assert not tracker.on_odometry("robot1", 0.0, 0.0, math.inf, 0, 1.0)
    assert tracker.counts["odometry_refused"] == 3 and "robot1" not in tracker.odometry
    assert tracker.on_odometry("robot1", 0.0, 0.0, 0.0, 0, 1.0)  # before any fix: kept for later


def test_in_the_headless_loop_the_odometry_sharpens_the_robots_and_basicx_has_none():
    """A short ARIA run of the line: the SIPs go through the radio's decoder into the
    controller's tracker; the UWB-alone tracker beside it, on the same fixes, is worse on the
    robots' poses and the same on the box (odometry tells nothing about it)."""
    from sim.experiment import run_experiment
    from sim.scenario import builtin

    scenario = builtin("line").with_overrides(seed=2, duration_s=20.0)
    m = run_experiment(scenario, radio_protocol="aria", keep_series=False, compare_trackers=True).metrics
    assert m["odometry_samples"] > 300
    assert m["fused_robot_heading_rms_deg"] < 0.7 * m["uwb_alone_robot_heading_rms_deg"]
    assert m["fused_robot_pos_rms_m"] < m["uwb_alone_robot_pos_rms_m"]
    assert m["fused_box_pos_rms_m"] == pytest.approx(m["uwb_alone_box_pos_rms_m"], rel=0.1)
    basicx = run_experiment(scenario, keep_series=False, compare_trackers=True).metrics
    assert basicx["odometry_samples"] == 0
    assert basicx["fused_robot_pos_rms_m"] == basicx["uwb_alone_robot_pos_rms_m"]  # no SIPs: the same tracker
