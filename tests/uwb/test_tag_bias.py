"""Each tag's bias as a state of its robot's filter while the odometry drives: the written-out
update and decay are the numpy EKF's on (x, y, θ, v, ω, k, b), a constant offset on one tag of
a robot standing still goes into that tag's bias and not into the pose, white fixes leave the
biases near zero, without odometry there are none, and on biased fixes they sharpen the
heading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.uwb.bodies import DEFAULT_BODY_MAP as BODIES
from services.uwb.tracker import ACCEPTED, RobotFilter, Tracker, TrackerConfig
from tests.uwb.test_odometry import drive, errors

ROBOT = BODIES.body("robot1")
FIX_DT = 1 / 12  # per tag
SIP_DT = 0.1


def _biased_filter(rng: np.random.Generator) -> tuple[RobotFilter, np.ndarray, np.ndarray]:
    """A robot filter carrying biases, in a random state with a random covariance over
    (x, y, θ, v, ω, k, b0x, b0y, b1x, b1y) in which v and ω are uncorrelated, as the odometry
    leaves them; and that state and covariance as numpy arrays."""
    bf = RobotFilter(ROBOT, TrackerConfig())
    bf.seed(dict(zip(ROBOT.tags, ROBOT.tag_positions(1.0, -2.0, 0.3).values())), 0.01, 0.0)
    bf._start_biases()
    A = rng.normal(size=(10, 10))
    P = A @ A.T * 1e-3
    P[3:5, :] = P[:, 3:5] = 0.0
    P[3, 3], P[4, 4] = 0.0025, 0.0009
    bf.x = list(rng.normal(size=6))
    bf.bias = list(rng.normal(0, 0.03, 4))
    bf.P_upper = tuple(P[:6, :6][np.triu_indices(6)])
    pose = [0, 1, 2, 5]
    bf._pxb = list(P[np.ix_(pose, range(6, 10))].ravel())
    bf._pbb = list(P[6:, 6:].ravel())
    return bf, np.array(bf.x + bf.bias), P


def _filter_arrays(bf: RobotFilter) -> tuple[np.ndarray, np.ndarray]:
    P = np.zeros((10, 10))
    P[:6, :6] = bf.P
    pose = [0, 1, 2, 5]
    P[np.ix_(pose, range(6, 10))] = np.reshape(bf._pxb, (4, 4))
    P[6:, :6] = P[:6, 6:].T
    P[6:, 6:] = np.reshape(bf._pbb, (4, 4))
    return np.array(bf.x + bf.bias), P


def test_the_biased_fix_update_is_the_numpy_ekf():
    rng = np.random.default_rng(11)
    for trial in range(40):
        bf, x, P = _biased_filter(rng)
        j = trial % 2
        mount = ROBOT.mounts[j]
        c, s = math.cos(x[2]), math.sin(x[2])
        h = np.array([x[0] + c * mount.x_m - s * mount.y_m + x[6 + 2 * j],
                      x[1] + s * mount.x_m + c * mount.y_m + x[7 + 2 * j]])
        H = np.zeros((2, 10))
        H[0, 0] = H[1, 1] = H[0, 6 + 2 * j] = H[1, 7 + 2 * j] = 1.0
        H[:, 2] = (-s * mount.x_m - c * mount.y_m, c * mount.x_m - s * mount.y_m)
        z = h + rng.normal(0, 0.05, 2)
        S = H @ P @ H.T + np.eye(2) * TrackerConfig().sigma_m**2
        K = P @ H.T @ np.linalg.inv(S)
        assert bf.update(mount, z[0], z[1], 1.0) == ACCEPTED
        got_x, got_P = _filter_arrays(bf)
        np.testing.assert_allclose(got_x, x + K @ (z - h), atol=1e-12)
        np.testing.assert_allclose(got_P, P - K @ S @ K.T, atol=1e-12)


def test_the_biases_decay_through_an_odometry_step_as_the_numpy_ekf():
    """b' = β·b; F as `_odometry_step`'s, β on the biases; Q adds σ²(1 − β²) to each bias."""
    cfg = TrackerConfig()
    rng = np.random.default_rng(12)
    bf, x, P = _biased_filter(rng)
    fwd, left, turn, dt = 0.02, 0.001, 0.03, 0.08
    c, s = math.cos(x[2]), math.sin(x[2])
    F = np.eye(10)
    F[3, 3] = F[4, 4] = 0.0
    F[0, 2], F[1, 2], F[2, 5] = -(s * fwd + c * left), c * fwd - s * left, turn
    beta = math.exp(-dt / cfg.tag_bias_tau_s)
    F[6:, 6:] *= beta
    expected = F @ P @ F.T
    bf._odometry_step(fwd, left, turn, dt, (0.25, 0.0))
    got_x, got_P = _filter_arrays(bf)
    np.testing.assert_allclose(got_x[6:], beta * x[6:], atol=1e-15)
    np.testing.assert_allclose(got_P[6:, :], expected[6:, :] + np.hstack(
        [np.zeros((4, 6)), np.eye(4) * cfg.tag_bias_sigma_m**2 * (1 - beta**2)]), atol=1e-12)


def _standing(tracker: Tracker, seconds: float, offset: tuple[float, float], rng, t0: float = 0.0,
              odometry: bool = True, sigma_m: float = 0.0) -> list[float]:
    """robot1 standing still at (1, −2), heading 0.3, its fixes exact (or with ``sigma_m``) but
    for ``offset`` on its first tag, its odometry reporting no motion; returns the times of
    the first tag's fixes."""
    truth = ROBOT.tag_positions(1.0, -2.0, 0.3)
    first, second = ROBOT.tags
    events = [(t, "odom") for t in np.arange(t0, t0 + seconds, SIP_DT)] if odometry else []
    events += [(t, first) for t in np.arange(t0, t0 + seconds, FIX_DT)]
    events += [(t + FIX_DT / 2, second) for t in np.arange(t0, t0 + seconds, FIX_DT)]
    times = []
    for t, kind in sorted(events):
        if kind == "odom":
            tracker.on_odometry("robot1", 3.0, 4.0, 1.0, 0, t)
            continue
        gx, gy = truth[kind]
        if kind == first:
            gx, gy = gx + offset[0], gy + offset[1]
            times.append(t)
        tracker.on_fix(kind, gx + rng.normal(0, sigma_m), gy + rng.normal(0, sigma_m), t)
    return times


def test_with_the_pose_pinned_a_constant_offset_meets_the_gauss_markov_closed_form():
    """The pose known exactly and odometry that adds nothing: each tag's bias is a scalar
    Gauss-Markov filter of its own. A constant offset d on one tag's fixes then settles at the
    steady state b = K·d / (1 − β + K·β), K the steady Kalman gain of b' = β·b + w (spread σ_b),
    z = b + v (σ of a fix) at 12 Hz — not all of d: the filter cannot tell an offset that stays
    from noise and a bias that wanders. The pose does not move; the other tag's bias stays 0."""
    cfg = TrackerConfig(odom_pos_q_m2_s=1e-12, odom_heading_q_rad2_s=1e-12, odom_turn_scale_q_per_s=1e-12)
    bf = RobotFilter(ROBOT, cfg)
    truth = ROBOT.tag_positions(1.0, -2.0, 0.3)
    bf.seed(truth, 1e-12, 0.0)
    bf._start_biases()
    first, second = ROBOT.mounts
    d = (0.03, -0.02)
    for i in range(600):  # 50 s
        gx, gy = truth[first.tag]
        assert bf.update(first, gx + d[0], gy + d[1], i * FIX_DT) == ACCEPTED
        bf._odometry_step(0.0, 0.0, 0.0, FIX_DT / 2, (0.0, 0.0))
        bf.update(second, *truth[second.tag], (i + 0.5) * FIX_DT)
        bf._odometry_step(0.0, 0.0, 0.0, FIX_DT / 2, (0.0, 0.0))
    beta = math.exp(-FIX_DT / cfg.tag_bias_tau_s)
    p = cfg.tag_bias_sigma_m**2
    for _ in range(2000):  # the scalar Riccati recursion, to its fixed point
        prior = beta * beta * p + cfg.tag_bias_sigma_m**2 * (1 - beta * beta)
        k = prior / (prior + cfg.sigma_m**2)
        p = (1 - k) * prior
    settled = k / (1 - beta + k * beta)  # 0.59
    b = [v / beta for v in bf.bias]  # a fix interval after the first tag's last: back to just after it
    assert b[0] == pytest.approx(settled * d[0], rel=1e-3) and b[1] == pytest.approx(settled * d[1], rel=1e-3)
    assert b[2:] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert bf.x[:3] == pytest.approx([1.0, -2.0, 0.3], abs=1e-5)


def test_a_constant_offset_on_one_tag_goes_into_its_bias_not_into_the_pose():
    """The same through the tracker, the pose learnt from two minutes of exact fixes (the
    biases averaged out of it, to σ_b·√(2τ/T) ≈ 0.006 m) and odometry that pins it: the offset
    goes into the tag's bias, toward the closed form's 0.59·d, and the pose moves by a fraction
    of what it moves without odometry (and so without biases): about d/2."""
    cfg = TrackerConfig(odom_pos_q_m2_s=1e-9, odom_heading_q_rad2_s=1e-9)
    rng = np.random.default_rng(1)
    moved = {}
    for odometry in (True, False):
        tracker = Tracker(BODIES, cfg)
        _standing(tracker, 120.0, (0.0, 0.0), rng, odometry=odometry)
        before = tracker.body_state("robot1", 120.0)
        _standing(tracker, 15.0, (0.03, -0.02), rng, t0=120.0, odometry=odometry)
        after = tracker.body_state("robot1", 135.0)
        moved[odometry] = math.hypot(after.x_m - before.x_m, after.y_m - before.y_m)
        bf = tracker.bodies["robot1"]
        if odometry:
            assert 0.45 * 0.03 < bf.bias[0] < 0.6 * 0.03 and 0.45 * -0.02 > bf.bias[1] > 0.6 * -0.02
            assert bf.bias[2:] == pytest.approx([0.0, 0.0], abs=0.002)
        else:
            assert bf.bias is None  # on the commands alone the pose wanders as a bias does: none
    assert moved[False] > 0.012 and moved[True] < 0.2 * moved[False]


def test_white_fixes_leave_the_biases_near_zero_and_bounded():
    """Two minutes of a robot standing still, fixes with σ = 0.15 m and no bias: each bias
    estimate is the fixes' noise through the filter, b⁺ = (1 − K)·β·b⁺ + K·v, of spread
    K·σ / √(1 − ((1 − K)·β)²) ≈ 0.0125 m (K ≈ 0.023, the closed form's above); nothing runs
    away."""
    rng = np.random.default_rng(2)
    tracker = Tracker(BODIES)
    seen = []
    on_fix = tracker.on_fix

    def watched(tag, x, y, t):
        out = on_fix(tag, x, y, t)
        bias = tracker.bodies["robot1"].bias
        if t > 10.0 and bias is not None:
            seen.append(bias)
        return out

    tracker.on_fix = watched
    _standing(tracker, 120.0, (0.0, 0.0), rng, sigma_m=0.15)
    seen = np.asarray(seen)
    assert len(seen) > 2500
    assert 0.008 < np.sqrt(np.mean(seen**2)) < 0.016 and np.max(np.abs(seen)) < 5 * 0.0125
    pose = tracker.body_state("robot1", 120.0)
    assert math.hypot(pose.x_m - 1.0, pose.y_m + 2.0) < 0.05


def _with_biases(events, seed: int, sigma_m: float = 0.03, tau_s: float = 5.0):
    """The fixes of ``events`` plus each tag's own Gauss-Markov bias per axis, as the
    specified UWB's (sim.uwb_model's process, drawn here from its own stream)."""
    rng = np.random.default_rng(seed)
    state: dict[str, list[float]] = {}
    out = []
    for t, kind, data in events:
        if kind == "fix":
            tag, x, y = data
            b = state.setdefault(tag, [rng.normal(0, sigma_m), rng.normal(0, sigma_m), t])
            decay = math.exp(-(t - b[2]) / tau_s)
            kick = sigma_m * math.sqrt(1 - decay * decay)
            b[:] = [decay * b[0] + kick * rng.normal(), decay * b[1] + kick * rng.normal(), t]
            data = (tag, x + b[0], y + b[1])
        out.append((t, kind, data))
    return out


def test_on_biased_fixes_the_bias_states_sharpen_the_heading():
    """A robot driving curves for 90 s with good odometry (2 % long, 5 % track error), its
    fixes carrying the specified bias: a filter with the biases' states holds its heading
    better than one that takes the fixes for white (σ_b → 0), and its position a little."""
    rms = {}
    for name, cfg in (("biases", TrackerConfig()), ("white", TrackerConfig(tag_bias_sigma_m=1e-6))):
        pos, head = [], []
        for seed in (1, 2, 3):
            events, truth = drive(seed=seed, seconds=90.0)
            e = errors(_with_biases(events, seed + 100), truth, Tracker(BODIES, cfg), warmup_s=10.0)
            pos += list(e[:, 0])
            head += list(e[:, 1])
        rms[name] = (float(np.sqrt(np.mean(np.square(pos)))), math.degrees(float(np.sqrt(np.mean(np.square(head))))))
    # 1.51° against 1.71°, 0.032 m against 0.034 m (seeds 1-3)
    assert rms["biases"][1] < 0.92 * rms["white"][1]
    assert rms["biases"][0] < 0.97 * rms["white"][0]
