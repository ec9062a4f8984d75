"""The filters against closed-form and simple cases: a static tag converges to the mean of its
fixes, a 3 m jump is gated (and a real jump re-seeds), a silent tag coasts then goes stale,
a robot's heading follows a commanded turn that its two tags alone cannot show, the box's
heading comes from its 4 m baseline, commands run out after their TTL, and the body filters'
written-out float arithmetic is the numpy EKF of the same equations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from services.scalar import wrap_angle
from services.uwb.bodies import DEFAULT_BODY_MAP as BODIES
from services.uwb.tracker import (
    ACCEPTED,
    GATED,
    REINIT,
    SEEDED,
    Command,
    TagTrack,
    Tracker,
    TrackerConfig,
    rigid_fit,
)

DT = 1 / 12  # 12 Hz per tag
R1_LEFT, R1_RIGHT = BODIES.body("robot1").tags
BOX_LEFT, BOX_RIGHT = BODIES.body("box").tags


def test_static_tag_converges_to_the_least_squares_line_through_its_fixes():
    """With no process noise the constant-velocity KF is the least-squares line through the
    fixes (the seed counts as the first fix; the seed's speed σ is a prior on v), predicted to
    the time asked for — its closed form."""
    cfg = TrackerConfig(tag_q=1e-9)
    track = TagTrack("0021A101", cfg)
    rng = np.random.default_rng(1)
    fixes = rng.normal([1.0, -2.0], 0.15, size=(240, 2))
    times = np.arange(len(fixes)) * DT
    verdicts = [track.offer(x, y, t) for t, (x, y) in zip(times, fixes)]
    assert verdicts[0] == SEEDED and verdicts.count(ACCEPTED) >= 238
    t_end = len(fixes) * DT
    est = track.state(t_end)
    A = np.column_stack([np.ones_like(times), times]) / cfg.sigma_m
    prior = np.array([[0.0, 1.0 / cfg.seed_speed_sigma_m_s]])  # v ~ N(0, 0.5²)
    lhs = np.vstack([A, prior])
    for axis, value in ((0, est.x_m), (1, est.y_m)):
        rhs = np.concatenate([fixes[:, axis] / cfg.sigma_m, [0.0]])
        a, v = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        assert value == pytest.approx(a + v * t_end, abs=1e-3)
    assert math.hypot(est.x_m - 1.0, est.y_m + 2.0) < 0.06  # within ~3σ of a 20 s line fit
    assert est.cov[0] < 0.15**2 / 50 and abs(est.vx_m_s) < 0.02 and not est.stale


def _converged_track(cfg=None):
    track = TagTrack("0021A101", cfg or TrackerConfig())
    rng = np.random.default_rng(2)
    t = 0.0
    for _ in range(60):
        x, y = rng.normal([0.0, 0.0], 0.15)
        track.offer(x, y, t)
        t += DT
    return track, t


def test_a_3m_jump_is_gated_and_leaves_the_estimate_alone():
    track, t = _converged_track()
    before = track.state(t)
    assert track.offer(3.0, 0.0, t) == GATED
    after = track.state(t)
    assert math.hypot(after.x_m - before.x_m, after.y_m - before.y_m) < 1e-9
    assert track.offer(0.05, -0.02, t + DT) == ACCEPTED  # the next good fix is taken


def test_the_gate_s_closed_form_prediction_is_the_predicted_track_s():
    rng = np.random.default_rng(3)
    track, t = _converged_track()
    for k in range(50):
        t += rng.uniform(0.01, 0.6)  # fix gaps, a dropout or two among them
        x, y = rng.normal(0.0, 0.3, size=2)
        closed = track._gate_distance2(x, y, t)
        track.predict_to(t)
        P, m = track.P, track.x
        S = P[:2, :2] + np.eye(2) * track.cfg.sigma_m**2
        d = np.array([x - m[0], y - m[1]])
        assert closed == pytest.approx(float(d @ np.linalg.solve(S, d)), rel=1e-9)
        if k % 3 == 0:
            track.update(x, y, t)


def test_the_tag_filter_on_floats_is_filterpy_s_kalman_filter():
    """The written-out predict and update are filterpy's KalmanFilter (Joseph form) with the
    same F, Q, H and R, through fixes at irregular gaps."""
    cfg = TrackerConfig()
    track = TagTrack("0021A101", cfg)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    kf.R = np.eye(2) * cfg.sigma_m**2
    rng = np.random.default_rng(4)
    t = 0.0
    track.seed(0.5, -1.0, t)
    kf.x = np.array([0.5, -1.0, 0.0, 0.0])
    kf.P = np.diag([cfg.sigma_m**2] * 2 + [cfg.seed_speed_sigma_m_s**2] * 2)
    for _ in range(200):
        dt = rng.uniform(0.02, 0.4)
        t += dt
        x, y = 0.5 + 0.2 * t + rng.normal(0.0, 0.15), -1.0 + rng.normal(0.0, 0.15)
        track.update(x, y, t)
        q = cfg.tag_q
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        block = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        Q = np.zeros((4, 4))
        for axis in (0, 1):
            Q[np.ix_([axis, axis + 2], [axis, axis + 2])] = block
        kf.predict(F=F, Q=Q)
        kf.update(np.array([x, y]))
        assert track.x == pytest.approx(kf.x.tolist(), abs=1e-12)
        np.testing.assert_allclose(track.P, kf.P, atol=1e-12)


def test_a_tag_that_really_moved_is_reseeded_after_a_run_of_gated_fixes():
    cfg = TrackerConfig(reinit_after=4)
    track, t = _converged_track(cfg)
    verdicts = [track.offer(3.0, 0.0, t + i * DT) for i in range(4)]
    assert verdicts == [GATED, GATED, GATED, REINIT]
    assert track.state(t + 4 * DT).x_m == pytest.approx(3.0)


def test_a_silent_tag_coasts_then_goes_stale_then_reseeds():
    cfg = TrackerConfig(coast_s=1.0)
    track = TagTrack("0021A101", cfg)
    t = 0.0
    for i in range(48):  # 4 s moving at +0.2 m/s in x, no noise
        track.offer(0.2 * t, 1.0, t)
        t += DT
    last = t - DT
    coast = track.state(last + 0.5)
    assert coast.x_m == pytest.approx(0.2 * (last + 0.5), abs=0.02)  # carried on at its speed
    assert coast.age_s == pytest.approx(0.5) and not coast.stale
    assert coast.cov[0] > cfg.sigma_m**2 / 10  # and grew less sure
    stale = track.state(last + 1.01)
    assert stale.stale and stale.age_s > 1.0
    assert track.offer(5.0, 5.0, last + 1.5) == SEEDED  # no gate for a stale track


def _drive(tracker, v, omega, seconds, x0=(0.0, 0.0, 0.0), sigma=0.15, seed=3, commands=True, body="robot1"):
    """Drive ``body`` along the exact unicycle path; tag fixes at 12 Hz each with noise;
    commands at 10 Hz. Returns the true final pose and the (estimate, truth) pairs."""
    rng = np.random.default_rng(seed)
    b = BODIES.body(body)
    x, y, th = x0
    t, step, next_fix, next_cmd = 0.0, 0.01, 0.0, 0.0
    pairs = []
    while t < seconds:
        if commands and t >= next_cmd - 1e-9:
            tracker.on_command(body, v, omega, 0.5, t)
            next_cmd += 0.1
        if t >= next_fix - 1e-9:
            for tag, (gx, gy) in b.tag_positions(x, y, th).items():
                nx, ny = rng.normal(0.0, sigma, 2)
                tracker.on_fix(tag, gx + nx, gy + ny, t)
            est = tracker.body_state(body, t)
            if est is not None:
                pairs.append((est, (x, y, th)))
            next_fix += DT
        x += v * math.cos(th + omega * step / 2) * step
        y += v * math.sin(th + omega * step / 2) * step
        th = wrap_angle(th + omega * step)
        t += step
    return (x, y, th), pairs


def test_robot_heading_follows_a_commanded_turn():
    tracker = Tracker(BODIES)
    truth, pairs = _drive(tracker, v=0.2, omega=0.2, seconds=15.0)
    est = pairs[-1][0]
    assert abs(math.degrees(wrap_angle(est.theta_rad - truth[2]))) < 5.0
    assert math.hypot(est.x_m - truth[0], est.y_m - truth[1]) < 0.1
    assert est.omega_rad_s == pytest.approx(0.2, abs=0.03)
    assert math.hypot(est.vx_m_s, est.vy_m_s) == pytest.approx(0.2, abs=0.03)
    # the heading turned through 3 rad, and was right all along after the first seconds
    late = [abs(wrap_angle(e.theta_rad - tr[2])) for e, tr in pairs if e.age_s < 0.2][60:]
    assert math.degrees(math.sqrt(np.mean(np.square(late)))) < 5.0
    # the thesis's heading from the two tags alone is far worse at this noise
    assert math.degrees(math.sqrt(8 * 0.15**2)) > 20.0  # σθ of atan2 over a 0.5 m baseline


def test_a_reversed_turn_follows_the_firmware_s_ramp_not_the_lag_alone():
    """Spinning in place at +1.2 rad/s, then commanded −1.2: the model's ω falls at the robot's
    RotAccel (1.4 s to the new rate), and the heading it turns meanwhile is the ramp's."""
    cfg = TrackerConfig()
    bf = Tracker(BODIES, cfg).bodies["robot1"]
    bf.seed(BODIES.body("robot1").tag_positions(0.0, 0.0, 0.0), 0.01, 0.0)
    bf.predict_to(5.0, Command(0.0, 1.2, math.inf))
    assert bf.x[4] == pytest.approx(1.2, abs=1e-3)
    theta0, omega0, accel = bf.x[2], bf.x[4], cfg.robot_rot_accel_rad_s2
    bf.predict_to(5.5, Command(0.0, -1.2, math.inf))
    assert bf.x[4] == pytest.approx(omega0 - 0.5 * accel, abs=1e-12)  # on the ramp all the way
    assert wrap_angle(bf.x[2] - theta0) == pytest.approx(omega0 * 0.5 - 0.5 * accel * 0.5**2, abs=1e-12)
    bf.predict_to(8.0, Command(0.0, -1.2, math.inf))
    assert bf.x[4] == pytest.approx(-1.2, abs=1e-3)


def test_heading_from_motion_beats_the_tags_alone_without_commands_too():
    """No commands: the robot model expects a stop, loosely; moving tags still pull the pose
    along, and the estimate is told it is less sure."""
    with_cmd, without = Tracker(BODIES), Tracker(BODIES)
    _, pairs_cmd = _drive(with_cmd, 0.2, 0.0, 10.0, seed=5)
    _, pairs_none = _drive(without, 0.2, 0.0, 10.0, seed=5, commands=False)
    err = lambda pairs: math.sqrt(np.mean([wrap_angle(e.theta_rad - tr[2]) ** 2 for e, tr in pairs[40:]]))
    assert err(pairs_cmd) < err(pairs_none)
    assert pairs_cmd[-1][0].cov[8] < pairs_none[-1][0].cov[8]


def test_box_heading_from_its_two_end_tags():
    tracker = Tracker(BODIES)
    truth, pairs = _drive(tracker, 0.0, 0.0, 5.0, x0=(1.0, -5.0, math.radians(30)), body="box", commands=False)
    est = pairs[-1][0]
    assert abs(math.degrees(wrap_angle(est.theta_rad - truth[2]))) < 1.5
    assert math.hypot(est.x_m - 1.0, est.y_m + 5.0) < 0.1  # σ ≈ 0.05 m per axis for the CV model
    # ~3° a pair of fixes, averaged over as many as the angular noise (box_alpha_q) lets it keep
    assert math.sqrt(est.cov[8]) < math.radians(2.0)


def test_rigid_fit_is_exact_for_two_tags():
    box = BODIES.body("box")
    for theta in (0.0, 1.0, -2.5, math.pi):
        points = box.tag_positions(3.0, -4.0, theta)
        x, y, th, spread2 = rigid_fit(box.mounts, points)
        assert (x, y) == pytest.approx((3.0, -4.0)) and wrap_angle(th - theta) == pytest.approx(0.0, abs=1e-12)
        assert spread2 == pytest.approx(8.0)


def test_a_body_waits_for_all_its_tags_then_goes_stale():
    tracker = Tracker(BODIES, TrackerConfig(coast_s=1.0))
    out = tracker.on_fix(BOX_LEFT, 0.0, 2.0, 0.0)
    assert out.body is None and tracker.body_state("box", 0.0) is None  # one end is not a box
    out = tracker.on_fix(BOX_RIGHT, 0.0, -2.0, 0.01)
    assert out.body is not None and out.body_verdict == SEEDED
    assert out.body.theta_rad == pytest.approx(0.0, abs=1e-9) and not out.body.stale
    assert tracker.body_state("box", 0.9).stale is False
    assert tracker.body_state("box", 1.2).stale is True


def test_a_body_seeded_from_an_outlier_recovers_though_its_other_tag_fits():
    """A standing robot whose left tag's first fix is an outlier 1.1 m off: the seed is ~150°
    wrong, and the right tag's fixes fit that wrong pose, so they keep being accepted while the
    left tag's are refused (a sim run found this). A run of one tag's gated fixes re-seeds the
    body from the tags' tracks, which by then follow the tags again."""
    robot = BODIES.body("robot1")
    truth = robot.tag_positions(-4.964, -8.5, 0.0)
    tracker = Tracker(BODIES)
    rng = np.random.default_rng(3)
    tracker.on_fix(R1_RIGHT, *truth[R1_RIGHT], 0.0)
    first = tracker.on_fix(R1_LEFT, truth[R1_LEFT][0] + 0.38, truth[R1_LEFT][1] - 1.07, 0.01)
    assert first.body_verdict == SEEDED and abs(wrap_angle(first.body.theta_rad)) > math.radians(90)
    verdicts = []
    for k in range(1, 37):  # 3 s at 12 Hz a tag
        for tag, dt in ((R1_RIGHT, 0.0), (R1_LEFT, 0.01)):
            x, y = np.array(truth[tag]) + rng.normal(0.0, 0.05, 2)
            out = tracker.on_fix(tag, float(x), float(y), k * DT + dt)
            verdicts.append(out.body_verdict)
    est = tracker.body_state("robot1", 3.0)
    assert REINIT in verdicts  # re-seeded from the tracks, not coaxed back by the motion model
    assert abs(math.degrees(wrap_angle(est.theta_rad))) < 10.0
    assert math.hypot(est.x_m + 4.964, est.y_m + 8.5) < 0.05


def test_a_command_runs_out_after_its_ttl():
    tracker = Tracker(BODIES)
    _, pairs = _drive(tracker, 0.3, 0.0, 6.0, commands=True)
    est = pairs[-1][0]
    t_last = 6.0
    # no more fixes and no more commands: the last command (ttl 0.5 s) runs out and the model
    # expects the radio to stop the robot, so the coasting pose stops advancing: within the
    # TTL's travel, the firmware's deceleration's and the lag's tail
    cfg = tracker.cfg
    later = tracker.body_state("robot1", t_last + 3.0)
    travelled = math.hypot(later.x_m - est.x_m, later.y_m - est.y_m)
    assert 0.1 < travelled < 0.3 * 0.5 + 0.3**2 / (2 * cfg.robot_accel_m_s2) + 0.3 * cfg.robot_tau_s
    assert later.stale
    still = tracker.body_state("robot1", t_last + 4.0)
    assert math.hypot(still.x_m - later.x_m, still.y_m - later.y_m) < 1e-3


def test_bad_input_is_refused():
    tracker = Tracker(BODIES)
    with pytest.raises(KeyError):
        tracker.on_fix("DEADBEEF", 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        tracker.on_fix(R1_LEFT, math.nan, 0.0, 0.0)
    assert not tracker.on_command("box", 0.1, 0.0, 0.5, 0.0)  # not a robot
    assert not tracker.on_command("robot1", math.inf, 0.0, 0.5, 0.0)
    assert not tracker.on_command("robot1", 0.1, 0.0, 0.0, 0.0)
    assert tracker.counts["commands_refused"] == 3
    with pytest.raises(ValueError, match="gate_sigma"):
        TrackerConfig(gate_sigma=-1)


# --- the body filters against the numpy EKF they are written out from -------------------------


def _ref_robot_step(x, P, dt, command, cfg):
    """`RobotFilter._step` with F and Q as full matrices."""
    px, py, th, v, w, bias = x
    if command is not None:
        v_c, w_c, k_b = command.v_m_s, command.omega_rad_s + bias, 1.0
        sv, sw = cfg.robot_v_sigma_m_s, cfg.robot_omega_sigma_rad_s
    else:
        v_c = w_c = k_b = 0.0
        sv, sw = cfg.robot_idle_v_sigma_m_s, cfg.robot_idle_omega_sigma_rad_s
    a, beta = math.exp(-dt / cfg.robot_tau_s), math.exp(-dt / cfg.robot_bias_tau_s)

    def follow(rate, target, accel):  # the lag, at most the firmware's ramp: (new rate, ∂/∂rate)
        move = (1.0 - a) * (target - rate)
        return (rate + np.clip(move, -accel * dt, accel * dt), a if abs(move) <= accel * dt else 1.0)

    (v1, av), (w1, aw) = follow(v, v_c, cfg.robot_accel_m_s2), follow(w, w_c, cfg.robot_rot_accel_rad_s2)
    bv, bw, g = 0.5 * (1.0 + av), 0.5 * (1.0 + aw), 0.5 * (1.0 - aw) * k_b
    v_bar, w_bar = 0.5 * (v + v1), 0.5 * (w + w1)
    c, s = math.cos(th + 0.5 * w_bar * dt), math.sin(th + 0.5 * w_bar * dt)
    x = np.array([px + v_bar * c * dt, py + v_bar * s * dt, wrap_angle(th + w_bar * dt), v1, w1, beta * bias])
    F = np.eye(6)
    F[:2, 2] = -v_bar * s * dt, v_bar * c * dt
    F[:2, 3] = bv * c * dt, bv * s * dt
    F[:2, 4] = F[:2, 2] * 0.5 * bw * dt
    F[:2, 5] = F[:2, 2] * 0.5 * g * dt
    F[2, 4], F[2, 5] = bw * dt, g * dt
    F[3, 3], F[4, 4] = av, aw
    F[4, 5], F[5, 5] = (1.0 - aw) * k_b, beta
    Q = np.diag([cfg.robot_slip_q * dt, cfg.robot_slip_q * dt, cfg.robot_turn_slip_q * dt, sv**2 * (1.0 - a * a),
                 sw**2 * (1.0 - a * a), cfg.robot_bias_sigma_rad_s**2 * (1.0 - beta * beta)])
    return x, F @ P @ F.T + Q


def _ref_rigid_predict(x, P, dt, cfg):
    """`RigidFilter.predict_to` with F and Q as full matrices."""
    F = np.eye(6)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    Q = np.zeros((6, 6))
    for i, q in enumerate((cfg.box_q, cfg.box_q, cfg.box_alpha_q)):
        Q[i, i], Q[i, i + 3], Q[i + 3, i], Q[i + 3, i + 3] = q * dt**3 / 3, q * dt**2 / 2, q * dt**2 / 2, q * dt
    x = F @ x
    x[2] = wrap_angle(x[2])
    return x, F @ P @ F.T + Q


def _ref_update(x, P, mount, zx, zy, cfg):
    """`BodyFilter.update` with H as a full matrix: the new (x, P), or None if the fix is gated."""
    c, s = math.cos(x[2]), math.sin(x[2])
    ox, oy = mount.x_m, mount.y_m
    innovation = np.array([zx - (x[0] + c * ox - s * oy), zy - (x[1] + s * ox + c * oy)])
    H = np.zeros((2, 6))
    H[0, 0] = H[1, 1] = 1.0
    H[:, 2] = -s * ox - c * oy, c * ox - s * oy
    PHt = P @ H.T
    S = H @ PHt + np.eye(2) * cfg.sigma_m**2
    if innovation @ np.linalg.solve(S, innovation) > cfg.gate_d2:
        return None
    K = PHt @ np.linalg.inv(S)
    x = x + K @ innovation
    x[2] = wrap_angle(x[2])
    P = P - K @ PHt.T
    return x, 0.5 * (P + P.T)


def _assert_same_filter(bf, x, P):
    assert wrap_angle(bf.x[2] - x[2]) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(np.delete(bf.x, 2), np.delete(x, 2), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(bf.P, P, rtol=0.0, atol=1e-9 * np.abs(P).max())


@pytest.mark.parametrize("body", ["robot1", "box"])
def test_the_body_filters_are_the_numpy_ekf_written_out(body):
    """Random time steps (robot: with and without a command), fixes and outliers: the same
    verdicts, states and covariances as the matrix form of the same equations."""
    cfg = TrackerConfig(reinit_after=3)
    bf = Tracker(BODIES, cfg).bodies[body]
    mounts = BODIES.body(body).mounts
    rng = np.random.default_rng(11)
    bf.seed(BODIES.body(body).tag_positions(1.0, -2.0, 3.0), 0.02, 0.0)  # heading near ±π: it wraps
    x, P = np.array(bf.x), bf.P
    gated_runs, verdicts = {m.tag: 0 for m in mounts}, []  # per tag: a run of one tag re-seeds
    for i in range(300):
        dt = rng.uniform(0.001, 0.1)
        if body == "robot1":
            command = None if rng.random() < 0.3 else Command(rng.uniform(-0.3, 0.3), rng.uniform(-0.8, 0.8), math.inf)
            bf._step(dt, command)
            x, P = _ref_robot_step(x, P, dt, command, cfg)
        else:
            now = bf.t_state + dt
            dt = now - bf.t_state
            bf.predict_to(now)
            x, P = _ref_rigid_predict(x, P, dt, cfg)
        _assert_same_filter(bf, x, P)
        mount = mounts[rng.integers(len(mounts))]
        zx, zy = np.array(BODIES.body(body).tag_positions(x[0], x[1], x[2])[mount.tag]) + rng.normal(0.0, 0.15, 2)
        if rng.random() < 0.1 or 150 <= i < 153:  # an outlier, 1-5 m off; a run of them re-seeds
            heading, distance = rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 5.0)
            zx, zy = zx + distance * math.cos(heading), zy + distance * math.sin(heading)
        expected = _ref_update(x, P, mount, zx, zy, cfg)
        if expected is None:
            gated_runs[mount.tag] += 1
            verdict = REINIT if gated_runs[mount.tag] >= cfg.reinit_after else GATED
        else:
            (x, P), verdict = expected, ACCEPTED
            gated_runs[mount.tag] = 0
        verdicts.append(bf.update(mount, float(zx), float(zy), 0.0))
        assert verdicts[-1] == verdict
        _assert_same_filter(bf, x, P)
        assert (bf.P == bf.P.T).all()
    assert verdicts.count(ACCEPTED) > 200 and verdicts.count(GATED) > 10 and REINIT in verdicts
    state = bf.state(0.0)
    np.testing.assert_allclose(state.cov, P[:3, :3].ravel(), rtol=0.0, atol=1e-9 * np.abs(P).max())
