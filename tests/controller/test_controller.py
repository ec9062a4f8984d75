"""The whole controller object: mode machine, safety stops with reasons and resumption, signs of
experiment 1, rejection of bad paths and gains, rate limits, determinism, no NaN."""

from __future__ import annotations

import dataclasses
import math

import pytest

from schemas.messages import Path
from services.controller import laws
from services.controller.controller import Controller, ControllerInputs, ForceInput, PoseInput
from services.controller.kinematics import inverse_position
from services.controller.laws import formation_from_box
from services.controller.params import LAWS, ControllerParams, ParamError
from services.controller.paths import PathError, polyline

LINE = Path(t=0.0, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]])  # experiment 1


def in_formation(now: float, box=(-5.0, -7.5, 0.0), force=(27.0, 27.0), offset=(0.0, 0.0)) -> ControllerInputs:
    p = ControllerParams()
    slots = inverse_position(formation_from_box(*box, p.formation_r_m, p.formation_d_m))
    return ControllerInputs(
        box=PoseInput(*box, now, 0.0, 0.0, 0.0),
        robot1=PoseInput(slots.x1 + offset[0], slots.y1 + offset[1], slots.theta1, now, 0.0, 0.0, 0.0),
        robot2=PoseInput(slots.x2 + offset[0], slots.y2 + offset[1], slots.theta2, now, 0.0, 0.0, 0.0),
        force1=ForceInput(force[0], now),
        force2=ForceInput(force[1], now),
    )


def run(ctl: Controller, t0: float, seconds: float, make=in_formation, rate_hz=10.0, **kw):
    outs = []
    n = int(seconds * rate_hz)
    for k in range(n):
        now = t0 + k / rate_hz
        outs.append(ctl.step(now, make(now, **kw)))
    return outs


def stopped(out) -> bool:
    return out.robot1.v_m_s == 0.0 and out.robot1.omega_rad_s == 0.0 and out.robot2.v_m_s == 0.0 and out.robot2.omega_rad_s == 0.0


def test_idle_without_a_path_commands_nothing():
    out = Controller().step(0.0, in_formation(0.0))
    assert out.mode == "idle" and out.reason == "no path" and stopped(out)


@pytest.mark.parametrize("law", ["thesis", "best"])
def test_experiment_one_pushing_turns_the_box_toward_the_line(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    outs = run(ctl, 0.0, 3.0)
    out = outs[-1]
    assert out.mode == "pushing" and out.law == law
    assert out.crosstrack_m == pytest.approx(-2.5)  # right of the path
    assert out.theta_d_rad > 0.5  # desired heading turned left, toward y = -5
    assert out.torque_nm > 0  # counter-clockwise
    assert out.force_desired_n[0] > out.force_desired_n[1]  # robot 1, on the far side, pushes harder
    assert out.robot1.v_m_s > out.robot2.v_m_s >= 0  # ... by driving faster than robot 2 (never backing off)
    assert out.selection.v == 1.0 and out.selection.omega == 0.0  # v from force, ω from position
    assert out.robot1.v_m_s == min(out.loops[0].v_force_m_s, ctl.params.v_max_m_s)  # 2.5 m off: pushed fast
    assert out.robot1.omega_rad_s == out.loops[0].omega_position_rad_s
    assert out.desired.x == pytest.approx(-5.0 - ctl.params.formation_r_m)
    assert out.measured.d == pytest.approx(1.0)


@pytest.mark.parametrize("law", ["best", "hybrid"])
def test_a_sharper_box_pose_aims_nearer_and_turns_harder_toward_the_line(law):
    """0.2 m right of experiment 1's line: ψ = atan(e/Δ), Δ = σ/lookahead_noise_rad within
    [lookahead_min_m, lookahead_m] — the far aim for the UWB alone (σ 0.05 m) or no covariance,
    the near one for a pose sharpened by the plates' contact (σ 0.02 m)."""
    p = ControllerParams(law=law)

    def last(cov_xy):
        def make(now):
            inputs = in_formation(now, box=(-5.0, -5.2, 0.0))
            inputs.box = dataclasses.replace(inputs.box, cov_xy=cov_xy)
            return inputs
        return run(Controller(p, LINE), 0.0, 0.3, make=make)[-1]

    far, noisy, sharp = last(None), last((0.0025, 0.0, 0.0025)), last((0.0004, 0.0, 0.0004))
    assert far.psi_rad == pytest.approx(-math.atan(0.2 / p.lookahead_m), abs=0.01)
    assert noisy.psi_rad == pytest.approx(far.psi_rad, abs=1e-12)
    assert sharp.psi_rad == pytest.approx(-math.atan(0.2 / p.lookahead_min_m), abs=0.01)
    assert sharp.psi_rad < far.psi_rad - 0.05
    # the lookahead point shown (console, Foxglove) is where the law aims: Δ ahead of the box on the line
    for out, aim in ((far, p.lookahead_m), (sharp, p.lookahead_min_m)):
        assert out.lookahead_xy == pytest.approx((-5.0 + aim, -5.0))


def test_hybrid_law_takes_both_robots_v_and_omega_from_both_loops():
    # fixed slots: the box here stands still while the law turns it, and moving contacts feed the
    # formation sideways with the box's own turn, which sends robot 2's loops' headings to opposite
    # edges of its steering cone, where no blend lies between them
    ctl = Controller(ControllerParams(law="hybrid", contact_points="fixed"), LINE)
    out = run(ctl, 0.0, 3.0, box=(-5.0, -7.5, 0.2))[-1]  # right of the line and turned a little left
    p = ctl.params
    assert out.mode == "pushing" and out.law == "hybrid"
    assert (out.selection.v, out.selection.omega) == (p.hybrid_s_push, p.hybrid_s_turn)
    assert out.torque_nm > 0 and out.force_desired_n[0] > out.force_desired_n[1]
    assert out.robot1.v_m_s > out.robot2.v_m_s >= 0  # robot 1, on the outside of the turn, faster
    for k, cmd in enumerate((out.robot1, out.robot2)):
        loop = out.loops[k]
        assert loop.v_force_m_s != pytest.approx(loop.v_position_m_s)  # the loops disagree ...
        assert loop.omega_force_rad_s != pytest.approx(loop.omega_position_rad_s)
        # ... and the command lies between them on both axes: a blend, not a pick
        assert min(loop.v_force_m_s, loop.v_position_m_s) <= cmd.v_m_s <= max(loop.v_force_m_s, loop.v_position_m_s)
        lo, hi = sorted((loop.omega_force_rad_s, loop.omega_position_rad_s))
        assert lo - 1e-9 <= cmd.omega_rad_s <= hi + 1e-9
    pure = Controller(ControllerParams(law="hybrid", hybrid_s_push=0.0, hybrid_s_turn=0.0), LINE)
    out = run(pure, 0.0, 3.0, box=(-5.0, -7.5, 0.2))[-1]
    assert out.robot1.omega_rad_s == pytest.approx(out.loops[0].omega_position_rad_s)  # S = 0: the position loop


def test_on_the_line_both_robots_push_alike_at_v_fwd():
    ctl = Controller(ControllerParams(), LINE)
    out = run(ctl, 0.0, 5.0, box=(-3.0, -5.0, 0.0))[-1]
    assert out.crosstrack_m == pytest.approx(0.0) and abs(out.torque_nm) < 1e-9
    assert out.force_desired_n == pytest.approx((27.5, 27.5))
    assert out.robot1.v_m_s == pytest.approx(out.robot2.v_m_s)
    assert out.robot1.v_m_s == pytest.approx(ctl.params.v_fwd_m_s, abs=0.01)  # 27 N measured vs 27.5 wanted


@pytest.mark.parametrize("law", LAWS)  # every law goes through the same limits and stops
def test_rate_limit_bounds_every_change_of_v(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    outs = run(ctl, 0.0, 4.0, rate_hz=12.0)
    step = ctl.params.accel_max_m_s2 / 12.0
    for a, b in zip(outs, outs[1:]):
        assert abs(b.robot1.v_m_s - a.robot1.v_m_s) <= step + 1e-12
        assert abs(b.robot2.v_m_s - a.robot2.v_m_s) <= step + 1e-12
    assert outs[0].robot1.v_m_s == 0.0  # no time has passed at the first tick


def test_approaching_until_the_robots_are_in_their_slots():
    ctl = Controller(ControllerParams(contact_points="fixed"), LINE)
    out = run(ctl, 0.0, 1.0, offset=(-1.0, 0.0))[-1]  # both 1 m behind their slots
    assert out.mode == "approaching" and "from its slot" in out.reason
    assert out.selection.v == 0.0
    assert out.robot1.v_m_s > 0 and out.robot2.v_m_s > 0  # driving forward to the slots
    assert out.integrators["force1_m_s"] == 0.0
    out = run(ctl, 1.0, 0.5)[-1]
    assert out.mode == "pushing"
    out = run(ctl, 1.5, 0.2, offset=(0.0, 0.5))[-1]  # 0.5 m off: within the exit band, still pushing
    assert out.mode == "pushing"
    out = run(ctl, 1.7, 0.2, offset=(0.0, 0.8))[-1]  # 0.8 m off: re-form
    assert out.mode == "approaching"


def test_engaging_a_robot_whose_plate_feels_the_box_stands_without_turning():
    """Turning in place with its plate on the face would swing a chassis corner into the box
    (its heading at rest is the UWB's, several degrees out): a robot in contact stands still;
    the other, square and not yet in contact, creeps on."""
    ctl = Controller(ControllerParams(), LINE)
    assert run(ctl, 0.0, 1.0, offset=(-0.6, 0.0), force=(0.0, 0.0))[-1].mode == "approaching"

    def robot2_in_contact_and_turned(now: float) -> ControllerInputs:
        inputs = in_formation(now, force=(0.0, 12.0))
        turned = dataclasses.replace(inputs.robot2, theta_rad=inputs.robot2.theta_rad + math.radians(4.0))
        return dataclasses.replace(inputs, robot2=turned)

    out = run(ctl, 1.0, 1.0, make=robot2_in_contact_and_turned)[-1]
    assert out.mode == "engaging"
    assert (out.robot2.v_m_s, out.robot2.omega_rad_s) == (0.0, 0.0)
    assert out.robot1.v_m_s == pytest.approx(ControllerParams().push_v_min_m_s)


@pytest.mark.parametrize("law", ["best", "hybrid"])
def test_moving_contacts_keep_pushing_while_the_robots_slide_along_the_face_within_its_band(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    out = run(ctl, 0.0, 1.0, offset=(-1.0, 0.0))[-1]  # the task's approach: to the slots at ±d
    assert out.mode == "approaching"
    assert out.desired.d == pytest.approx(ctl.params.formation_d_m)
    assert run(ctl, 1.0, 0.5)[-1].mode == "pushing"
    # 0.72 m toward robot 1's end: past formation_exit_m from a fixed slot, inside the band
    out = run(ctl, 1.5, 0.5, offset=(0.0, -0.72))[-1]
    assert out.mode == "pushing"
    assert out.lever_m == pytest.approx((-1.72, 0.28))
    slots = inverse_position(out.desired)  # the slots follow the robots, within contact_lead_m
    assert abs(slots.y1 - (-8.5 - 0.72)) <= ctl.params.contact_lead_m + 1e-9
    # robot 1's plate past the band (within 0.25 m of the box's end): the formation breaks
    out = run(ctl, 2.0, 0.2, offset=(0.0, -0.8))[-1]
    assert out.mode == "approaching"
    assert out.desired.d == pytest.approx(ctl.params.formation_d_m)  # re-forming at the preferred levers (±d on a line)


@pytest.mark.parametrize("contact_points", ["fixed", "moving"])
def test_the_thesis_law_keeps_its_fixed_slots(contact_points):
    ctl = Controller(ControllerParams(law="thesis", contact_points=contact_points), LINE)
    assert run(ctl, 0.0, 0.5)[-1].mode == "pushing"
    out = run(ctl, 0.5, 0.2, offset=(0.0, -0.72))[-1]
    assert out.mode == "approaching"
    assert out.desired == pytest.approx(formation_from_box(-5.0, -7.5, 0.0, ctl.params.formation_r_m, ctl.params.formation_d_m))


def test_moving_contacts_slide_toward_the_turns_preferred_levers_on_a_circle():
    # clockwise circle of radius 2.5 m about the origin, the box at its top heading +x
    circle = Path(t=0.0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=True)
    ctl = Controller(ControllerParams(), circle)
    outs = run(ctl, 0.0, 5.0, box=(0.0, 2.5, 0.0))
    p = ctl.params
    assert all(o.mode == "pushing" for o in outs)
    slots = inverse_position(outs[-1].desired)
    levers = (laws.lever_arm(slots.x1, slots.y1, 0.0, 2.5, 0.0), laws.lever_arm(slots.x2, slots.y2, 0.0, 2.5, 0.0))
    # toward the turn's outside (left, +) at contact_slide_m_s, never more than contact_lead_m ahead of the robots
    assert levers[0] > -p.formation_d_m and levers[1] > p.formation_d_m
    assert levers[0] + p.formation_d_m <= min(p.contact_lead_m, p.contact_slide_m_s * 5.0) + 1e-9
    # the turn's right-hand limit comes from robot 1, the inner robot: (V_fwd − v_min)/|l1|
    assert outs[-1].lever_m[0] == pytest.approx(-p.formation_d_m)


@pytest.mark.parametrize("corner_ahead_m, sign", [(3.0, -1.0), (1.0, 0.0)])
def test_a_corner_ahead_slides_the_contacts_toward_its_outside(corner_ahead_m, sign):
    # a 90° left corner 2.5 m ahead of the box: within corner_ahead_m its outside (right, −) is
    # where the contacts slide to, as on a circle of radius turn_in_radius_m
    p = ControllerParams(corner_ahead_m=corner_ahead_m)
    ctl = Controller(p, polyline([[-6.0, -7.5], [-2.5, -7.5], [-2.5, 0.0]]))
    outs = run(ctl, 0.0, 5.0, box=(-5.0, -7.5, 0.0))
    assert all(o.mode == "pushing" and o.segment == 0 for o in outs)
    slots = inverse_position(outs[-1].desired)
    centre = 0.5 * (laws.lever_arm(slots.x1, slots.y1, -5.0, -7.5, 0.0) + laws.lever_arm(slots.x2, slots.y2, -5.0, -7.5, 0.0))
    assert centre == pytest.approx(sign * min(p.contact_lead_m, p.contact_slide_m_s * 5.0), abs=0.01)


@pytest.mark.parametrize("law", LAWS)  # every law goes through the same limits and stops
def test_estop_stops_at_once_with_the_reason_and_resumes_when_released(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    assert run(ctl, 0.0, 2.0)[-1].robot1.v_m_s > 0
    inp = in_formation(2.0)
    inp.estop_engaged, inp.estop_reason = True, "operator"
    out = ctl.step(2.0, inp)
    assert out.mode == "stopped" and "e-stop" in out.reason and "operator" in out.reason and stopped(out)
    assert out.integrators["force1_m_s"] == 0.0
    out = run(ctl, 2.1, 0.5)[-1]
    assert out.mode == "pushing" and 0 < out.robot1.v_m_s <= 0.3 * 0.5 + 1e-9  # ramps up again from 0


@pytest.mark.parametrize("law", LAWS)  # every law goes through the same limits and stops
def test_stale_pose_stops_and_fresh_pose_resumes(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    run(ctl, 0.0, 1.0)
    inp = in_formation(1.0)
    inp.box = dataclasses.replace(inp.box, received_s=0.4)  # 0.6 s old at 1.0
    out = ctl.step(1.0, inp)
    assert out.mode == "stopped" and "stale pose: box is 0.60 s old" in out.reason and stopped(out)
    inp.box = dataclasses.replace(inp.box, received_s=0.55)  # 0.45 s: fresh enough
    assert ctl.step(1.0, inp).mode == "pushing"
    inp = in_formation(1.1)
    inp.robot2 = dataclasses.replace(inp.robot2, stale=True)
    out = ctl.step(1.1, inp)
    assert out.mode == "stopped" and "robot2" in out.reason and "stale" in out.reason


@pytest.mark.parametrize("law", LAWS)  # every law goes through the same limits and stops
def test_stale_force_stops_and_fresh_force_resumes(law):
    ctl = Controller(ControllerParams(law=law), LINE)
    run(ctl, 0.0, 1.0)
    inp = in_formation(3.0)
    inp.force1 = ForceInput(27.0, 1.4)  # 1.6 s old
    out = ctl.step(3.0, inp)
    assert out.mode == "stopped" and "stale force: robot1" in out.reason and stopped(out)
    inp.force1 = ForceInput(27.0, 1.6)  # 1.4 s old: the plate reports every 0.5 s, this is fine
    assert ctl.step(3.0, inp).mode == "pushing"
    inp.force2 = ForceInput(27.0, 3.0, stale=True)
    assert "flagged stale" in ctl.step(3.1, inp).reason


@pytest.mark.parametrize("law", LAWS)  # every law goes through the same limits and stops
def test_force_over_the_limit_stops_until_a_reading_under_it(law):
    ctl = Controller(ControllerParams(force_limit_n=200.0, law=law), LINE)
    run(ctl, 0.0, 1.0)
    out = ctl.step(1.0, in_formation(1.0, force=(260.0, 27.0)))
    assert out.mode == "stopped" and "force over limit: robot1 reads 260 N" in out.reason and stopped(out)
    assert ctl.step(1.5, in_formation(1.5, force=(260.0, 27.0))).mode == "stopped"
    assert ctl.step(2.0, in_formation(2.0, force=(150.0, 27.0))).mode == "pushing"


def test_missing_data_degenerate_cluster_and_nan_stop_with_reasons_never_nan():
    ctl = Controller(ControllerParams(), LINE)
    assert "no pose of box yet" in ctl.step(0.0, ControllerInputs()).reason
    inp = in_formation(0.1)
    inp.force2 = None
    assert "no force reading from robot2" in ctl.step(0.1, inp).reason
    inp = in_formation(0.2)
    inp.robot2 = dataclasses.replace(inp.robot1)  # on top of robot 1
    out = ctl.step(0.2, inp)
    assert out.mode == "stopped" and "degenerate cluster" in out.reason and stopped(out)
    inp = in_formation(0.3)
    inp.box = dataclasses.replace(inp.box, x_m=float("nan"))
    out = ctl.step(0.3, inp)
    assert out.mode == "stopped" and "not finite" in out.reason and stopped(out)


@pytest.mark.parametrize("body", ["box", "robot1", "robot2"])
@pytest.mark.parametrize("field", ["x_m", "y_m", "theta_rad", "received_s", "vx_m_s", "vy_m_s", "omega_rad_s"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_any_non_finite_number_of_any_pose_stops(body, field, bad):
    ctl = Controller(ControllerParams(), LINE)
    run(ctl, 0.0, 1.0)
    inp = in_formation(1.0)
    setattr(inp, body, dataclasses.replace(getattr(inp, body), **{field: bad}))
    out = ctl.step(1.0, inp)
    assert out.mode == "stopped" and f"pose of {body} is not finite" in out.reason and stopped(out)


def test_done_at_the_end_of_the_path_latched_until_a_new_path():
    ctl = Controller(ControllerParams(), LINE)
    run(ctl, 0.0, 1.0)
    out = ctl.step(1.0, in_formation(1.0, box=(6.2, -5.0, 0.0)))
    assert out.mode == "done" and stopped(out)
    assert ctl.step(1.1, in_formation(1.1, box=(5.0, -5.0, 0.0))).mode == "done"
    ctl.set_path(Path(t=0.0, kind="polyline", points=[[6.0, -5.0], [6.0, 5.0], [0.0, 5.0]]))
    out = run(ctl, 1.2, 1.0, box=(6.0, -6.0, math.pi / 2))[-1]
    assert out.mode == "pushing" and out.segment == 0


def test_a_body_past_the_geofence_stops_the_cluster_until_a_new_path():
    ctl = Controller(ControllerParams(), LINE)
    assert run(ctl, 0.0, 1.0)[-1].mode == "pushing"
    # the box at x = -6.9 is inside the 0.5 m margin; its robots, 0.41 m behind it, are not
    assert ctl.step(1.0, in_formation(1.0, box=(-6.4, -7.5, 0.0))).mode == "pushing"
    out = ctl.step(1.1, in_formation(1.1, box=(-6.9, -7.5, 0.0)))
    assert out.mode == "stopped" and stopped(out)
    assert out.reason.startswith("geofence: robot1 at (-7.31, -8.50) m is more than 0.5 m past the 13 × 19 m")
    assert ctl.step(1.2, in_formation(1.2)).mode == "stopped"  # latched: the cluster would push on outward
    ctl.set_path(LINE)
    assert run(ctl, 1.3, 0.5)[-1].mode == "pushing"
    for box in ((0.0, 9.9, 0.0), (0.0, -10.1, math.pi / 2), (-7.1, -5.0, math.pi)):
        ctl.set_path(LINE)
        out = ctl.step(2.0, in_formation(2.0, box=box))
        assert out.mode == "stopped" and "geofence" in out.reason and stopped(out), box
    ctl = Controller(ControllerParams(geofence_m=2.0), LINE)  # a wider margin lets it go on
    assert ctl.step(0.0, in_formation(0.0, box=(-6.9, -7.5, 0.0))).mode == "pushing"


def test_polyline_segments_advance_in_the_outputs():
    ctl = Controller(ControllerParams(), polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    assert run(ctl, 0.0, 0.3, box=(2.0, 0.0, 0.0))[-1].segment == 0
    out = run(ctl, 0.3, 0.3, box=(4.3, 1.0, math.pi / 2))[-1]
    assert out.segment == 1 and out.bearing_rad == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("law", LAWS)
def test_the_box_turns_in_before_a_corner_with_every_law_but_the_thesiss(law):
    p = ControllerParams(law=law)
    early = p.turn_in_radius_m * math.sin(math.pi / 4)  # a 90° left corner at x = 4
    ctl = Controller(p, polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    outs = run(ctl, 0.0, 2.0, box=(4.0 - early + 0.1, 0.0, 0.0))
    if law == "thesis":
        assert outs[-1].segment == 0 and outs[-1].theta_d_rad == pytest.approx(0.0, abs=1e-9)
    else:  # steering for the next segment already, the right-hand robot (1) faster: turning left
        assert outs[-1].segment == 1 and outs[-1].theta_d_rad > 0.3
        assert outs[-1].robot1.v_m_s > outs[-1].robot2.v_m_s


def test_round_a_corner_the_box_is_pushed_at_the_capture_speed_until_it_heads_along():
    """Past the turn-in of a 90° left corner at (4, 0), 0.1 m from the new leg (within the
    capture band: `capture_speed` alone would push at v_fwd) but still heading along the old
    one: v_capture, whose slack above push_v_min is what lets the inner robot turn the box."""
    leg = polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
    p = ControllerParams()

    def mean_push_after_the_corner(box_after):
        ctl = Controller(p, leg)
        run(ctl, 0.0, 1.0, box=(1.5, 0.0, 0.0))  # the corner within corner_ahead_m: cornering
        out = run(ctl, 1.0, 3.0, box=box_after)[-1]
        assert out.segment == 1 and out.mode == "pushing"
        return 0.5 * (out.robot1.v_m_s + out.robot2.v_m_s)

    assert mean_push_after_the_corner((3.9, 0.0, 0.0)) == pytest.approx(p.v_capture_m_s, abs=0.02)
    assert mean_push_after_the_corner((3.9, 0.5, 1.4)) == pytest.approx(p.v_fwd_m_s, abs=0.02)  # heading along


def test_bad_path_and_bad_params_are_rejected_and_the_old_ones_kept():
    ctl = Controller(ControllerParams(), LINE)
    old_path = ctl.path
    with pytest.raises(PathError, match="zero length"):
        ctl.set_path(Path(t=0.0, kind="polyline", points=[[1.0, 1.0], [1.0, 1.0]]))
    assert ctl.path is old_path
    old = ctl.params
    with pytest.raises(ParamError, match="k_h"):
        ctl.set_params({"k_h": -1.0})
    with pytest.raises(ParamError, match="unknown parameter 'k_nope'"):
        ctl.set_params({"k_nope": 1.0, "k_h": 30.0})
    assert ctl.params is old and ctl.params.k_h == old.k_h
    assert ctl.set_params({"k_h": 30.0, "law": "thesis"}).k_h == 30.0 and ctl.params.law == "thesis"


def test_the_controller_is_deterministic():
    a, b = Controller(ControllerParams(), LINE), Controller(ControllerParams(), LINE)
    assert run(a, 0.0, 3.0) == run(b, 0.0, 3.0)


def test_box_rates_are_estimated_when_the_pose_carries_none():
    ctl = Controller(ControllerParams(), LINE)

    def turning(now):
        inp = in_formation(now, box=(-5.0, -7.5, 0.05 * now))
        inp.box = dataclasses.replace(inp.box, vx_m_s=None, vy_m_s=None, omega_rad_s=None)
        return inp
    outs = run(ctl, 0.0, 4.0, make=turning)
    # the yaw-rate damping sees the estimated 0.05 rad/s as if the pose had carried it
    ref = Controller(ControllerParams(), LINE)
    def told(now):
        inp = in_formation(now, box=(-5.0, -7.5, 0.05 * now))
        inp.box = dataclasses.replace(inp.box, omega_rad_s=0.05)
        return inp
    outs_ref = run(ref, 0.0, 4.0, make=told)
    assert outs[-1].torque_nm == pytest.approx(outs_ref[-1].torque_nm, abs=0.3)
    assert outs[-1].torque_nm < run(Controller(ControllerParams(), LINE), 0.0, 4.0,
                                     make=lambda now: in_formation(now, box=(-5.0, -7.5, 0.05 * now)))[-1].torque_nm - 2
