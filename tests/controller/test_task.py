"""The task state machine, the approach's way round the box and the separation guard, directly
(services.controller.task), then through the Controller: every abort commands zero motion with
its reason, the approach goes round the box, and disengage backs off to the stand-off."""

from __future__ import annotations

import math

import pytest

from schemas.messages import Path
from services.controller.controller import Controller, ControllerInputs, ForceInput, PoseInput
from services.controller.params import ControllerParams
from services.controller.task import (
    BoxShape,
    TaskLimits,
    TaskMachine,
    TaskView,
    approach_waypoint,
    separation_guard,
)
from tests.controller.test_controller import LINE, in_formation, run, stopped

LIMITS = TaskLimits(contact_n=10.0, engage_hold_s=0.3, contact_lost_n=2.0, contact_grace_s=2.0, disengage_m=0.5)
SHAPE = BoxShape(half_depth_m=0.105, half_length_m=2.0, clearance_m=0.8)


def view(formed=True, forces=(27.0, 27.0), backed_off=False) -> TaskView:
    return TaskView(formed, forces, backed_off)


def test_in_formation_at_the_first_tick_starts_in_transport():
    task = TaskMachine()
    assert task.step(0.0, view(forces=(0.0, 0.0)), LIMITS) == "transport"
    assert task.mode == "pushing"


def test_approach_engage_transport_disengage_done():
    task = TaskMachine()
    assert task.step(0.0, view(formed=False), LIMITS) == "approach"
    assert task.step(1.0, view(forces=(12.0, 0.0)), LIMITS) == "engage"  # one plate only
    assert task.step(1.5, view(forces=(12.0, 11.0)), LIMITS) == "engage"  # both: the hold starts
    assert task.step(1.7, view(forces=(12.0, 11.0)), LIMITS) == "engage"
    assert task.step(1.8, view(forces=(12.0, 11.0)), LIMITS) == "transport"
    task.finish_path(LIMITS)
    assert task.state == "disengage" and task.mode == "disengaging"
    assert task.step(2.0, view(backed_off=False), LIMITS) == "disengage"
    assert task.step(2.1, view(backed_off=True), LIMITS) == "done"
    task.step(3.0, view(formed=False), LIMITS)
    assert task.state == "done"  # latched until reset


def test_without_a_stand_off_the_path_end_is_done_at_once():
    task = TaskMachine()
    task.step(0.0, view(), LIMITS)
    task.finish_path(TaskLimits(10.0, 0.3, 2.0, 2.0, 0.0))
    assert task.state == "done" and task.reason == "the box passed the end of the path"


def test_a_contact_dip_in_the_engage_hold_restarts_it_and_a_broken_formation_goes_back():
    task = TaskMachine()
    task.step(0.0, view(formed=False), LIMITS)
    task.step(1.0, view(), LIMITS)
    task.step(1.2, view(forces=(12.0, 3.0)), LIMITS)  # dip: the hold restarts
    assert task.step(1.4, view(), LIMITS) == "engage"
    assert task.step(1.7, view(), LIMITS) == "transport"
    other = TaskMachine()
    other.step(0.0, view(formed=False), LIMITS)
    other.step(1.0, view(forces=(0.0, 0.0)), LIMITS)
    assert other.step(1.1, view(formed=False), LIMITS) == "approach"


def test_contact_lost_beyond_the_grace_time_aborts_and_latches():
    task = TaskMachine()
    task.step(0.0, view(forces=(0.0, 0.0)), LIMITS)  # at the box from the start: not armed yet
    task.step(5.0, view(forces=(0.0, 0.0)), LIMITS)
    assert task.state == "transport"  # never felt the box: nothing to lose
    task.step(6.0, view(), LIMITS)  # contact felt: armed
    task.step(7.0, view(forces=(27.0, 1.0)), LIMITS)
    assert task.step(9.0, view(forces=(27.0, 1.0)), LIMITS) == "transport"  # 2.0 s: within the grace
    assert task.step(9.1, view(forces=(27.0, 1.0)), LIMITS) == "aborted"
    assert task.mode == "stopped" and task.reason.startswith("contact lost: robot2")
    assert task.step(10.0, view(), LIMITS) == "aborted"
    task.reset()
    assert task.state == "approach"


def test_a_stop_that_resumes_disarms_the_contact_check():
    task = TaskMachine()
    task.step(0.0, view(), LIMITS)  # in formation at the start: transport
    task.step(0.5, view(), LIMITS)  # contact felt: armed
    task.step(1.0, view(forces=(27.0, 1.0)), LIMITS)  # a plate goes light ...
    task.pause()  # ... while a stale input holds the robots
    assert task.step(10.0, view(forces=(27.0, 1.0)), LIMITS) == "transport"  # resumed: not armed yet
    task.step(11.0, view(), LIMITS)  # contact felt again: armed
    task.step(12.0, view(forces=(27.0, 1.0)), LIMITS)
    assert task.step(12.0 + LIMITS.contact_grace_s + 0.1, view(forces=(27.0, 1.0)), LIMITS) == "aborted"


def test_re_forming_disarms_the_contact_check():
    task = TaskMachine()
    task.step(0.0, view(), LIMITS)
    task.step(0.1, view(), LIMITS)  # armed
    task.step(1.0, view(formed=False, forces=(0.0, 0.0)), LIMITS)
    task.step(5.0, view(formed=False, forces=(0.0, 0.0)), LIMITS)
    assert task.step(5.1, view(forces=(0.0, 0.0)), LIMITS) == "transport"  # back in formation, not felt yet
    assert task.step(9.0, view(forces=(0.0, 0.0)), LIMITS) == "transport"


def _box_frame(point, box=(0.0, 0.0, 0.0)):
    bx, by, th = box
    dx, dy = point[0] - bx, point[1] - by
    return dx * math.cos(th) + dy * math.sin(th), -dx * math.sin(th) + dy * math.cos(th)


@pytest.mark.parametrize("theta", [0.0, 1.0, -2.5])
def test_the_way_round_the_box_keeps_to_the_robots_own_end(theta):
    box = (1.0, -2.0, theta)

    def at(u, w):
        return (box[0] + u * math.cos(theta) - w * math.sin(theta), box[1] + u * math.sin(theta) + w * math.cos(theta))

    def waypoint(u, w, side):
        wp = approach_waypoint(*at(u, w), *box, side, SHAPE)
        return None if wp is None else tuple(round(v, 6) for v in _box_frame(wp, box))

    e, f = 0.105 + 0.8, 2.0 + 0.8
    assert waypoint(-2.0, 1.0, -1.0) is None  # behind: the staged approach takes over
    assert waypoint(-0.3, 0.5, -1.0) is None  # at the back face
    assert waypoint(3.0, 0.0, -1.0) == pytest.approx((e, -f))  # in front: robot 1's own front corner
    assert waypoint(3.0, 0.0, 1.0) == pytest.approx((e, f))
    assert waypoint(0.5, -3.5, -1.0) == pytest.approx((-e, -f))  # beyond its own end: the rear corner
    assert waypoint(0.0, 3.5, -1.0) == pytest.approx((e, f))  # beyond the other end: that end's front corner
    assert waypoint(0.3, 1.0, 1.0) == pytest.approx((e, 1.0))  # at the front face: straight out


def test_following_the_waypoints_never_enters_the_box_and_ends_behind_it():
    for start in [(3.0, 0.5), (0.5, 4.0), (-0.5, -4.0), (2.0, -3.5), (0.6, 0.3)]:
        for side in (-1.0, 1.0):
            x, y = start
            for _ in range(200):
                wp = approach_waypoint(x, y, 0.0, 0.0, 0.0, side, SHAPE)
                if wp is None:
                    break
                dx, dy = wp[0] - x, wp[1] - y
                step = min(0.05, math.hypot(dx, dy))
                x, y = x + step * dx / math.hypot(dx, dy), y + step * dy / math.hypot(dx, dy)
                assert not (abs(x) < 0.105 + 0.4 - 1e-9 and abs(y) < 2.0 + 0.4 - 1e-9), (start, side, x, y)
            assert wp is None and x < 0.0, (start, side)


def test_the_separation_guard_stops_only_the_speeds_that_close_the_gap():
    facing = ((0.0, 0.0, 0.0), (0.8, 0.0, math.pi))  # 0.8 m apart, face to face
    assert separation_guard(facing, (0.3, 0.3), 1.0) == (0.0, 0.0)
    assert separation_guard(facing, (-0.3, -0.2), 1.0) == (-0.3, -0.2)  # backing apart
    assert separation_guard(facing, (0.3, 0.3), 0.5) == (0.3, 0.3)  # far enough
    side_by_side = ((0.0, 0.0, math.pi / 2), (0.8, 0.0, math.pi / 2))
    assert separation_guard(side_by_side, (0.3, 0.3), 1.0) == (0.3, 0.3)  # parallel: neither closes


# --- through the Controller -----------------------------------------------------------------------

def _abort_inputs(kind: str, now: float) -> ControllerInputs:
    if kind == "geofence":
        return in_formation(now, box=(-6.9, -7.5, 0.0))
    inp = in_formation(now, force=(300.0, 27.0) if kind == "force overload" else (27.0, 27.0))
    if kind == "e-stop":
        inp.estop_engaged, inp.estop_reason = True, "operator"
    elif kind == "stale input":
        inp.box = PoseInput(-5.0, -7.5, 0.0, now - 1.0, 0.0, 0.0, 0.0)
    return inp


@pytest.mark.parametrize("kind, reason", [("e-stop", "e-stop engaged"), ("stale input", "stale pose: box"),
                                          ("force overload", "force over limit"), ("geofence", "geofence"),
                                          ("contact lost", "contact lost: robot1")])
def test_every_abort_stops_the_robots_with_its_reason(kind, reason):
    ctl = Controller(ControllerParams(), LINE)
    assert run(ctl, 0.0, 2.0)[-1].robot1.v_m_s > 0  # pushing
    if kind == "contact lost":
        outs = run(ctl, 2.0, ctl.params.contact_grace_s + 1.0, force=(0.5, 27.0))
        assert outs[0].mode == "pushing" and outs[-1].mode == "stopped"
        out = outs[-1]
    else:
        out = ctl.step(2.0, _abort_inputs(kind, 2.0))
    assert out.mode == "stopped" and out.reason.startswith(reason) and stopped(out)


def _robot_pose(x, y, theta, now):
    return PoseInput(x, y, theta, now, 0.0, 0.0, 0.0)


def test_robots_in_front_of_the_box_go_round_it_at_approach_speed():
    ctl = Controller(ControllerParams(), LINE)
    ctl.step(0.0, in_formation(0.0, offset=(-1.0, 0.0)))  # away from the slots at the first tick
    outs = []
    for k in range(30):
        now = 1.0 + 0.1 * k
        inp = in_formation(now, force=(0.0, 0.0))  # the box at (-5, -7.5) heading +x; the robots 3 m ahead of it
        inp.robot1, inp.robot2 = _robot_pose(-2.0, -8.5, math.pi, now), _robot_pose(-2.0, -6.5, math.pi, now)
        outs.append(ctl.step(now, inp))
    assert all(o.mode == "approaching" and o.task_state == "approach" for o in outs)
    assert "robot1 going round the box, to (-4.09, -10.30)" in outs[-1].reason  # its own (right) front corner
    assert all(abs(o.robot1.v_m_s) <= ctl.params.approach_v_max_m_s + 1e-9 for o in outs)


def test_engage_creeps_in_and_stands_on_contact_then_transport():
    ctl = Controller(ControllerParams(), LINE)
    ctl.step(0.0, in_formation(0.0, offset=(-1.0, 0.0)))
    out = run(ctl, 0.1, 0.5, force=(15.0, 0.0))[-1]
    p = ctl.params
    assert out.mode == "engaging" and out.robot1.v_m_s == 0.0 and 0.0 < out.robot2.v_m_s <= p.push_v_min_m_s
    out = run(ctl, 0.6, 0.5)[-1]
    assert out.mode == "pushing" and out.task_state == "transport"


def test_disengage_backs_off_square_to_the_stand_off_then_done():
    short = Path(t=0.0, kind="polyline", points=[[-6.0, -7.5], [-4.8, -7.5]])  # the box at -5.0: 0.2 m to go
    ctl = Controller(ControllerParams(disengage_m=0.5), short)
    run(ctl, 0.0, 1.0)
    out = ctl.step(1.0, in_formation(1.0, box=(-4.7, -7.5, 0.0)))
    assert out.mode == "disengaging" and out.robot1.v_m_s < 0.2  # decelerating from the push
    backing = run(ctl, 1.1, 3.0, box=(-4.7, -7.5, 0.0))
    assert all(o.robot1.v_m_s < 0.0 and o.robot2.v_m_s < 0.0 for o in backing[5:])  # backing off, not pushing
    ok = in_formation(5.0, box=(-4.7, -7.5, 0.0), offset=(-0.52, 0.0))  # plates 0.52 m off the box
    out = ctl.step(5.0, ok)
    assert out.mode == "done" and "backed off 0.5 m" in out.reason and stopped(out)


def test_force_inputs_are_required_while_disengaging_too():
    short = Path(t=0.0, kind="polyline", points=[[-6.0, -7.5], [-4.8, -7.5]])
    ctl = Controller(ControllerParams(disengage_m=0.5), short)
    run(ctl, 0.0, 1.0)
    ctl.step(1.0, in_formation(1.0, box=(-4.7, -7.5, 0.0)))
    inp = in_formation(1.1, box=(-4.7, -7.5, 0.0))
    inp.force1 = ForceInput(27.0, -5.0)
    out = ctl.step(1.1, inp)
    assert out.mode == "stopped" and out.reason.startswith("stale force") and stopped(out)


@pytest.mark.parametrize("min_m, robot1_moves", [(1.0, False), (0.0, True)])
def test_the_controller_keeps_the_robots_apart_whatever_the_approach_asks(min_m, robot1_moves):
    ctl = Controller(ControllerParams(min_separation_m=min_m), LINE)
    ctl.step(0.0, in_formation(0.0, offset=(-1.0, 0.0)))
    outs = []
    for k in range(20):  # robot 1 heading straight for its staging point; robot 2 0.7 m ahead, in its way
        now = 0.1 + 0.1 * k
        inp = in_formation(now, box=(-3.0, -7.5, 0.0), force=(0.0, 0.0))
        inp.robot1, inp.robot2 = _robot_pose(-5.3, -8.5, 0.0, now), _robot_pose(-4.6, -8.5, math.pi / 2, now)
        outs.append(ctl.step(now, inp))
    assert all(o.mode == "approaching" for o in outs)
    assert (max(o.robot1.v_m_s for o in outs) > 0.0) == robot1_moves  # the guard, and without it


def test_a_waypoint_is_driven_to_forward_and_a_robot_facing_away_turns_in_place_first():
    from services.controller.laws import ApproachGains, waypoint_motion

    g = ApproachGains(k_m_s_per_m=0.8, v_max_m_s=0.6, k_heading=2.0, omega_max_rad_s=1.2, stage_m=0.5,
                      arrive_m=0.12, lateral_ok_m=0.1)
    far = waypoint_motion(0.0, 0.0, 0.0, 3.0, 0.0, g)
    assert far.v_m_s == pytest.approx(0.6) and far.omega_rad_s == 0.0  # min(0.8 · 3 m, 0.6)
    near = waypoint_motion(0.0, 0.0, 0.0, 0.5, 0.0, g)
    assert near.v_m_s == pytest.approx(0.4)  # 0.8 · 0.5 m
    askew = waypoint_motion(0.0, 0.0, 0.0, 2.0, 2.0, g)  # 45° off: cos² = 0.5
    assert askew.v_m_s == pytest.approx(0.3) and askew.omega_rad_s == pytest.approx(min(2.0 * math.pi / 4, 1.2))
    away = waypoint_motion(0.0, 0.0, math.pi, 3.0, 0.1, g)
    assert away.v_m_s == 0.0 and abs(away.omega_rad_s) == pytest.approx(1.2)
