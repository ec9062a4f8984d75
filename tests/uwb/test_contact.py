"""The plates' contact with the box as a measurement of the box: zero in the simulator's
formation, its gradients those of finite differences, it pulls a box estimate that is off
across the box back onto the plates and leaves it alone along the box, it needs both plates
pushing and fresh readings, and in the headless loop it sharpens the box."""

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
    assert m["contact_applied"] > 50  # 2 Hz a robot while both push
    assert m["fused_box_pos_rms_m"] < 0.95 * m["uwb_alone_box_pos_rms_m"]
    assert m["fused_box_heading_rms_deg"] < 0.95 * m["uwb_alone_box_heading_rms_deg"]
