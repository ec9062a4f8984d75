"""The plates' contact with the box as a measurement of the box: zero in the simulator's
formation, its gradients those of finite differences, it pulls a box estimate that is off
across the box back onto the plates and leaves it alone along the box, it holds the box from
sliding along its face until its fixes say it slides, it needs both plates pushing and fresh
readings, and in the headless loop it sharpens the box."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.uwb.bodies import DEFAULT_BODY_MAP as BODIES
from services.uwb.contact import contact_residual
from services.uwb.tracker import Tracker, TrackerConfig
from sim.physics import BodyPose, formation_poses

STIFFNESS = TrackerConfig().contact_stiffness_n_m
BOX = BodyPose(1.0, -5.0, 0.3)


def test_the_formation_is_in_contact_and_the_gradients_are_the_finite_differences():
    robots = formation_poses(BOX, 1.0)
    for r in robots.values():
        g = contact_residual((BOX.x_m, BOX.y_m, BOX.theta_rad), (r.x_m, r.y_m, r.theta_rad), 0.0, STIFFNESS)
        assert g.g_m == pytest.approx(0.0, abs=1e-12)
    # 30 N compresses the mount 1 cm: the plate's centre 1 cm nearer the robot, g = −1 cm
    r1 = robots["robot1"]
    assert contact_residual((BOX.x_m, BOX.y_m, BOX.theta_rad), (r1.x_m, r1.y_m, r1.theta_rad), 30.0,
                            STIFFNESS).g_m == pytest.approx(-0.01, abs=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(20):
        box, robot = tuple(rng.normal(0, 1, 3)), tuple(rng.normal(0, 1, 3))
        r = contact_residual(box, robot, 20.0, STIFFNESS)
        for which, grad in ((0, r.d_box), (1, r.d_robot)):
            for i in range(3):
                e = np.zeros(3)
                e[i] = 1e-6
                a, b = (np.add(box, e), robot) if which == 0 else (box, np.add(robot, e))
                fd = (contact_residual(tuple(a), tuple(b), 20.0, STIFFNESS).g_m - r.g_m) / 1e-6
                assert grad[i] == pytest.approx(fd, abs=1e-5)


def _tracker_in_formation(box_offset=(0.0, 0.0), seconds=3.0):
    """Robots pushing in formation behind a box (their plates 1 cm in: 30 N) whose tags read
    ``box_offset`` (box frame: across, along) away from the truth, noise-free at 12 Hz. Returns
    the tracker, the time, and ``fixes_until(t)``, which goes on fixing every tag until t."""
    tracker = Tracker(BODIES)
    robots = formation_poses(BOX, 1.0, gap_m=-0.01)
    c, s = math.cos(BOX.theta_rad), math.sin(BOX.theta_rad)
    ox, oy = c * box_offset[0] - s * box_offset[1], s * box_offset[0] + c * box_offset[1]
    poses = {"box": (BOX.x_m + ox, BOX.y_m + oy, BOX.theta_rad),
             **{n: (r.x_m, r.y_m, r.theta_rad) for n, r in robots.items()}}
    clock = [0.0]

    def fixes_until(t_end: float) -> None:
        while clock[0] + 1 / 12 <= t_end:
            clock[0] += 1 / 12
            for body, pose in poses.items():
                for tag, (x, y) in BODIES.tag_positions(body, *pose).items():
                    tracker.on_fix(tag, x, y, clock[0])

    fixes_until(seconds)
    return tracker, clock[0], fixes_until


def test_contact_pulls_the_box_across_onto_the_plates_and_not_along():
    tracker, t, fixes_until = _tracker_in_formation(box_offset=(0.04, 0.04))
    before = tracker.body_state("box", t)
    c, s = math.cos(BOX.theta_rad), math.sin(BOX.theta_rad)

    def across_along(state):
        dx, dy = state.x_m - BOX.x_m, state.y_m - BOX.y_m
        return c * dx + s * dy, -s * dx + c * dy

    a0, l0 = across_along(before)
    tracker.on_force("robot2", 30.0, t)  # robot1's first reading finds robot2's
    for k in range(10):  # 2 Hz, 5 s
        fixes_until(t + 0.5 * k)
        for robot in ("robot1", "robot2"):
            assert tracker.on_force(robot, 30.0, t + 0.5 * k)
    a1, l1 = across_along(tracker.body_state("box", t + 4.5))
    assert a0 == pytest.approx(0.04, abs=0.01) and abs(a1) < 0.5 * abs(a0)
    assert l1 == pytest.approx(l0, abs=0.005)  # the plates slide along the box: nothing said there
    assert tracker.counts["contact_applied"] == 20


def test_contact_needs_both_plates_pushing_fresh_and_a_plausible_geometry():
    tracker, t, _ = _tracker_in_formation()
    assert not tracker.on_force("robot1", 30.0, t)  # robot2 has said nothing yet
    assert not tracker.on_force("robot2", 2.0, t)  # robot2 does not push
    assert tracker.on_force("robot2", 30.0, t)
    assert not tracker.on_force("robot1", 30.0, t + 1.5)  # robot2's reading is too old now
    assert not tracker.on_force("robot2", 30.0, t + 1.5, stale=True)
    assert not tracker.on_force("box", 30.0, t) and not tracker.on_force("robot1", math.nan, t)
    far, t, _ = _tracker_in_formation(box_offset=(0.6, 0.0))  # the fixes put the box 0.6 m off the plates
    far.on_force("robot1", 30.0, t)
    assert not far.on_force("robot2", 30.0, t) and far.counts["contact_gated"] == 1


def test_in_the_headless_loop_contact_sharpens_the_box():
    from sim.experiment import run_experiment
    from sim.scenario import builtin

    scenario = builtin("line").with_overrides(seed=2, duration_s=25.0)
    m = run_experiment(scenario, keep_series=False, use_contact=True, compare_trackers=True).metrics
    assert m["contact_applied"] > 20  # 2 Hz a robot while both push (the last 10 s or more of the 25)
    assert m["fused_box_pos_rms_m"] < 0.95 * m["uwb_alone_box_pos_rms_m"]
    assert m["fused_box_heading_rms_deg"] < 0.95 * m["uwb_alone_box_heading_rms_deg"]


# --- the velocity tie ------------------------------------------------------------------------


def _box_filter(theta: float, P_diag=(0.01, 0.02, 0.003, 0.04, 0.05, 0.006), rates=(0.1, -0.05, 0.02)):
    from services.uwb.tracker import RigidFilter, _upper_of_diagonal

    f = RigidFilter(BODIES.body("box"), TrackerConfig())
    f.x = [1.0, -5.0, theta, *rates]
    P = np.diag(P_diag)
    P[3, 0] = P[0, 3] = 0.004  # a correlation between position and rate: the update must carry it
    f.P_upper = tuple(P[np.triu_indices(6)].tolist())
    assert _upper_of_diagonal([1.0] * 6)  # the helper the filter seeds with, still there
    return f, P


def _kalman(x, P, H, R, e):
    """The textbook update, x + K e and (I − K H) P with K = P Hᵀ (H P Hᵀ + R)⁻¹."""
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return x + K @ e, (np.eye(6) - K @ H) @ P


def test_the_velocity_tie_is_the_kalman_update_of_the_plate_velocity_across_the_face():
    cfg = TrackerConfig()
    for theta in (0.0, 0.7, -2.5):
        f, P = _box_filter(theta)
        x0 = np.array(f.x)
        point, u = (0.6, -4.2), (0.13, -0.02)
        cov_u = (4e-4, 1e-4, 2e-4)  # correlated in the world frame: projected onto the face's normal
        assert f.update_contact_velocity(point, u, cov_u, cfg) == "tied"
        _, _, th, vx, vy, w = x0
        rx, ry = point[0] - x0[0], point[1] - x0[1]
        n = np.array([math.cos(th), math.sin(th)])
        H = n @ np.array([[0, w, 0, 1, 0, -ry], [-w, 0, 0, 0, 1, rx]])
        R = n @ np.array([[cov_u[0], cov_u[1]], [cov_u[1], cov_u[2]]]) @ n + cfg.contact_normal_sigma_m_s**2
        e = n @ np.array([u[0] - (vx - w * ry), u[1] - (vy + w * rx)])
        x1, P1 = _kalman(x0, P, H[None, :], np.array([[R]]), np.array([e]))
        assert f.x == pytest.approx(list(x1), abs=1e-12)
        assert f.P == pytest.approx(P1, abs=1e-12)


def test_the_position_tie_is_the_kalman_update_of_the_scalar():
    f, P = _box_filter(0.4)
    x0 = np.array(f.x)
    h = np.array([0.9, 0.4, -0.7, 0.0, 0.0, 0.0])
    assert f.update_scalar(0.03, tuple(h[:3]), 4e-4)
    x1, P1 = _kalman(x0, P, h[None, :], np.array([[4e-4]]), np.array([0.03]))
    assert f.x == pytest.approx(list(x1), abs=1e-12) and f.P == pytest.approx(P1, abs=1e-12)
    assert not f.update_scalar(5.0, tuple(h[:3]), 4e-4)  # far beyond the gate: left out
    assert f.x == pytest.approx(list(x1), abs=1e-12)


def test_a_sliding_plate_ties_only_across_and_one_leaving_ties_nothing():
    cfg = TrackerConfig()
    f, _ = _box_filter(0.0, P_diag=(0.01, 0.01, 0.001, 1e-4, 1e-4, 1e-4), rates=(0.1, 0.0, 0.0))
    before = list(f.x)
    # the box pushed along +x at 0.1 m/s, slower than the plate pushes it (0.12 m/s across); the
    # plate also slides along the face (+y) at 0.1 m/s, as the controller's contact points do
    assert f.update_contact_velocity((0.6, -4.0), (0.12, 0.1), (1e-6, 0.0, 1e-6), cfg) == "tied"
    assert f.x[3] > before[3] + 0.002  # across the face: toward the plate's speed
    assert f.x[4] == pytest.approx(before[4], abs=1e-9)  # along the face: nothing taken
    # a plate backing off the face at 0.1 m/s says nothing about the box
    f, _ = _box_filter(0.0, P_diag=(0.01, 0.01, 0.001, 1e-4, 1e-4, 1e-4), rates=(0.1, 0.0, 0.0))
    before, P_before = list(f.x), f.P_upper
    assert f.update_contact_velocity((0.6, -4.0), (0.0, 0.0), (1e-6, 0.0, 1e-6), cfg) == "lost"
    assert f.x == before and f.P_upper == P_before


def _pushed(tracker, seconds, t0=0.0, v=0.1, forces=True, slide=0.0, sliding="box"):
    """The formation pushing the box along +x at ``v`` for ``seconds`` from ``t0``: noise-free
    fixes at 12 Hz, the robots' commands and (``forces``) both plates' 30 N at 2 Hz; with
    ``slide`` (m/s) the ``sliding`` ("box" or "plates") slides along the face (+y) past the
    other from ``t0`` on."""
    dt = 1 / 12
    k0 = round(t0 / dt)
    for k in range(k0, k0 + round(seconds / dt)):
        t = k * dt
        box = BodyPose(BOX.x_m + v * t, BOX.y_m, 0.0)
        shift = slide * (t - t0)
        robots = {n: BodyPose(r.x_m, r.y_m + shift * (sliding == "plates"), r.theta_rad)
                  for n, r in formation_poses(box, 1.0, gap_m=-0.01).items()}
        poses = {"box": BodyPose(box.x_m, box.y_m + shift * (sliding == "box"), 0.0), **robots}
        for robot in ("robot1", "robot2"):
            tracker.on_command(robot, v, 0.0, 0.5, t)
        if forces and k % 6 == 0:
            for robot in ("robot1", "robot2"):
                tracker.on_force(robot, 30.0, t)
        for body, p in poses.items():
            for tag, (x, y) in BODIES.tag_positions(body, p.x_m, p.y_m, p.theta_rad).items():
                tracker.on_fix(tag, x, y, t)
    return poses


def test_the_velocity_tie_follows_the_pushing_robots_and_stale_contact_falls_back_then_recovers():
    tracker = Tracker(BODIES)
    _pushed(tracker, 6.0)
    tied = tracker.counts["contact_tied"]
    assert tied >= 30  # 2 robots, every contact_period_s from the first reading on
    assert tracker.body_state("box", 6.0).vx_m_s == pytest.approx(0.1, abs=0.01)
    # the plates go silent: once their readings are contact_stale_s old, nothing is tied ...
    _pushed(tracker, 3.0, t0=6.0, forces=False)
    quiet = tracker.counts["contact_tied"]
    cfg = TrackerConfig()
    assert quiet - tied <= 2 * math.ceil(cfg.contact_stale_s / cfg.contact_period_s) + 2
    _pushed(tracker, 2.0, t0=9.0, forces=False)
    assert tracker.counts["contact_tied"] == quiet  # UWB alone: the box still tracked
    assert tracker.body_state("box", 11.0).x_m == pytest.approx(BOX.x_m + 0.1 * 11.0, abs=0.02)
    _pushed(tracker, 2.0, t0=11.0)  # ... and readings again: tied again
    assert tracker.counts["contact_tied"] > quiet


def _slide_lags(forces: bool, sliding: str = "box") -> tuple[list[float], Tracker]:
    """The box estimate's error along its face while ``sliding`` (the box or the plates) slides
    along it at 0.1 m/s for 6 s, after 5 s of pushing, at each fix of one box tag; ``forces``:
    the plates' readings (contact) or none (UWB alone)."""
    tracker = Tracker(BODIES)
    _pushed(tracker, 5.0, forces=forces)
    lags = []
    on_fix = tracker.on_fix

    def watched(tag, x, y, t):
        out = on_fix(tag, x, y, t)
        if tag == BODIES.body("box").mounts[0].tag:
            true_y = BOX.y_m + 0.1 * (t - 5.0) * (sliding == "box")
            lags.append(abs(tracker.body_state("box", t).y_m - true_y))
        return out

    tracker.on_fix = watched
    _pushed(tracker, 6.0, t0=5.0, forces=forces, slide=0.1, sliding=sliding)
    return lags, tracker


def test_plates_sliding_along_the_box_do_not_drag_it_with_them():
    """The controller moves its contact points (up to 0.03 m/s): the robots slide along the face
    while the box goes straight on; the contact must not carry the box along with them."""
    lags, tracker = _slide_lags(forces=True, sliding="plates")
    alone, _ = _slide_lags(forces=False, sliding="plates")
    assert tracker.counts["contact_tied"] >= 30 and tracker.counts["contact_no_slip"] >= 15
    assert tracker.counts["contact_slip"] == 0 and tracker.counts["body_reinit"] == 0
    assert max(lags) <= max(alone) + 0.005 and lags[-1] < 0.01


def test_a_box_that_slides_after_all_is_let_go_by_the_no_slip_tie_and_caught_up():
    """Pushed off square or dragged, the box slides along its face at 0.1 m/s: its fixes soon
    disagree with the no-slip tie, which stops (`contact_slip`) until they agree again, so the
    estimate lags for a moment (SLIP_TRIP_M and the averaging) and then follows as without it."""
    lags, tracker = _slide_lags(forces=True)
    alone, _ = _slide_lags(forces=False)
    assert tracker.counts["contact_tied"] >= 30 and tracker.counts["body_reinit"] == 0
    assert tracker.counts["contact_slip"] >= 5
    assert max(lags) < 0.15 and max(alone) < 0.03
    assert lags[-1] <= alone[-1] + 0.005 and lags[-1] < 0.02  # caught up


def test_the_no_slip_tie_is_the_kalman_update_of_zero_speed_along_the_face():
    for theta in (0.0, 0.7, -2.5):
        f, P = _box_filter(theta, rates=(0.1, 0.02, 0.01))
        x0 = np.array(f.x)
        assert f.update_no_slip(0.02)
        _, _, th, vx, vy, _w = x0
        c, s = math.cos(th), math.sin(th)
        H = np.array([[0.0, 0.0, -(c * vx + s * vy), -s, c, 0.0]])
        x1, P1 = _kalman(x0, P, H, np.array([[0.02**2]]), np.array([-(-s * vx + c * vy)]))
        assert f.x == pytest.approx(list(x1), abs=1e-12)
        assert f.P == pytest.approx(P1, abs=1e-12)
    f, _ = _box_filter(0.0, P_diag=(0.01, 0.01, 0.001, 1e-6, 1e-6, 1e-6), rates=(0.1, 0.5, 0.0))
    before = list(f.x)
    assert not f.update_no_slip(0.02) and f.x == before  # 0.5 m/s along the face: beyond the gate
    f.slip_m = 0.1  # the fixes lag on one side: sliding, until they agree and it slows again
    f.x[4] = 0.0
    assert not f.update_no_slip(0.02) and f.sliding
    f.slip_m = 0.0
    assert f.update_no_slip(0.02) and not f.sliding
