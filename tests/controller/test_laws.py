"""Each control law alone, against closed-form answers and the signs of the thesis's experiment 1
(box right of the line → θ_D turned left → T_O > 0 → robot 1, on the right, pushes harder)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller import laws
from services.controller.kinematics import ClusterVars, inverse_position

R, D = 0.414, 1.0


def test_formation_puts_the_cluster_r_behind_the_box_and_robot_one_on_the_right():
    c = laws.formation_from_box(-5.0, -7.5, 0.0, R, D)
    assert c == pytest.approx(ClusterVars(-5.0 - R, -7.5, 0.0, D, 0.0, 0.0))
    slots = inverse_position(c)
    assert (slots.x1, slots.y1) == pytest.approx((-5.0 - R, -8.5))  # robot 1 below: right of +x
    assert laws.lever_arm(slots.x1, slots.y1, -5.0, -7.5, 0.0) == pytest.approx(-D)
    assert laws.lever_arm(slots.x2, slots.y2, -5.0, -7.5, 0.0) == pytest.approx(D)
    c = laws.formation_from_box(1.0, 2.0, math.pi / 2, R, D)  # pushing +y: the cluster is below the box
    assert (c.x, c.y, c.theta) == pytest.approx((1.0, 2.0 - R, math.pi / 2))


def test_thesis_line_heading_turns_toward_the_path_and_saturates_at_90_degrees():
    theta_d, psi = laws.thesis_line_heading(0.0, -2.5, 0.5, math.pi / 2)  # experiment 1
    assert psi == pytest.approx(-1.25) and theta_d == pytest.approx(1.25)  # left, toward y = -5
    theta_d, psi = laws.thesis_line_heading(0.0, 0.4, 0.5, math.pi / 2)  # left of the path: turn right
    assert theta_d == pytest.approx(-0.2)
    for e in (-2.5, -10.0, -1e6):
        theta_d, psi = laws.thesis_line_heading(0.0, e, 1.0, math.pi / 2)
        assert psi == pytest.approx(-math.pi / 2) and theta_d == pytest.approx(math.pi / 2)
    theta_d, _ = laws.thesis_line_heading(math.pi, 3.0, 1.0, math.pi / 2)  # wrapped into (-π, π]
    assert theta_d == pytest.approx(math.pi / 2)


def test_heading_torque_conditions_the_error():
    assert laws.heading_torque(1.25, 0.0, 40.0) == pytest.approx(50.0)  # eq. 2.31
    # θ_D = 3.0, θ_O = -3.0: the short way round is -0.283 rad, not +6 rad
    assert laws.heading_torque(3.0, -3.0, 10.0) == pytest.approx(10.0 * (6.0 - 2 * math.pi))


def test_experiment_one_robot_one_pushes_harder_and_that_turns_the_box_left():
    theta_d, _ = laws.thesis_line_heading(0.0, -2.5, 0.5, math.pi / 2)
    torque = laws.heading_torque(theta_d, 0.0, 20.0)
    assert torque > 0  # counter-clockwise: toward the line
    f1, f2 = laws.allocate_forces(torque, 55.0, -D, D, 5.0, 120.0)
    assert f1 > f2
    assert f1 + f2 == pytest.approx(55.0)
    assert laws.allocation_torque(f1, f2, -D, D) == pytest.approx(torque)
    assert f1 == pytest.approx(27.5 + torque / 2) and f2 == pytest.approx(27.5 - torque / 2)


def test_allocation_with_uneven_levers_is_the_torque_free_split_at_zero_torque():
    f1, f2 = laws.allocate_forces(0.0, 55.0, -0.9, 1.1, 5.0, 120.0)
    assert (f1, f2) == pytest.approx((55.0 * 1.1 / 2.0, 55.0 * 0.9 / 2.0))  # the closer robot carries more
    assert laws.allocation_torque(f1, f2, -0.9, 1.1) == pytest.approx(0.0, abs=1e-12)


def test_allocation_keeps_the_contact_force_and_the_torque_then_limits():
    f1, f2 = laws.allocate_forces(60.0, 55.0, -D, D, 5.0, 120.0)  # would need F2 = -2.5 N
    assert f2 == pytest.approx(5.0) and f1 == pytest.approx(65.0)
    assert laws.allocation_torque(f1, f2, -D, D) == pytest.approx(60.0)  # torque kept, total raised
    f1, f2 = laws.allocate_forces(-500.0, 55.0, -D, D, 5.0, 120.0)
    assert (f1, f2) == pytest.approx((5.0, 120.0))  # both limits hold, torque given up
    f1, f2 = laws.allocate_forces(0.0, 55.0, 0.3, 1.0, 5.0, 120.0)  # robot 1 slid past the centre
    assert math.isfinite(f1) and math.isfinite(f2) and 5.0 <= min(f1, f2)


def test_force_pi_anti_windup_holds_the_integrator_and_clamps():
    pi = laws.ForcePI()
    for _ in range(100):
        pi.step(20.0, 20.0, 0.1, 0.01, 0.01, 0.15)
    assert pi.integrator_m_s == pytest.approx(0.15)  # clamped, not 2.0
    assert pi.step(20.0, 20.0, 0.1, 0.01, 0.01, 0.15) == pytest.approx(0.15)
    pi.reset()
    pi.step(10.0, 10.0, 0.1, 0.0, 0.01, 0.15)
    held = pi.integrator_m_s
    assert held == pytest.approx(0.01)
    for _ in range(20):  # the command is limited from above: a positive error must not wind it up
        pi.step(10.0, 10.0, 0.1, 0.0, 0.01, 0.15, saturated_high=True)
    assert pi.integrator_m_s == held
    pi.step(-10.0, -10.0, 0.1, 0.0, 0.01, 0.15, saturated_high=True)  # unwinding is allowed
    assert pi.integrator_m_s < held
    assert pi.step(5.0, 5.0, 0.0, 0.01, 0.01, 0.15) == pytest.approx(0.05 + pi.integrator_m_s)  # dt 0: P only


def test_rate_limit_bounds_the_step():
    assert laws.rate_limit(0.0, 0.5, 0.03) == pytest.approx(0.03)
    assert laws.rate_limit(0.2, -0.5, 0.03) == pytest.approx(0.17)
    assert laws.rate_limit(0.2, 0.21, 0.03) == pytest.approx(0.21)


def test_crosstrack_integral_is_clamped_and_banded():
    ci = laws.CrosstrackIntegral()
    assert ci.step(-2.5, 1.0, 0.05, 0.5, 0.6) == 0.0  # outside the band: a step does not wind it up
    for _ in range(1000):
        out = ci.step(-0.5, 1.0, 0.05, 0.5, 0.6)
    assert out == pytest.approx(-0.5)  # k_i·∫e held at -i_max
    assert ci.value_m_s == pytest.approx(-10.0)
    assert laws.CrosstrackIntegral().step(-0.5, 1.0, 0.0, 0.5, 0.6) == 0.0


def test_best_line_heading_is_line_of_sight_and_bounded():
    theta_d, psi = laws.best_line_heading(0.0, -0.8, 0.8, math.pi / 2)
    assert psi == pytest.approx(-math.pi / 4) and theta_d == pytest.approx(math.pi / 4)
    theta_d, psi = laws.best_line_heading(0.0, -1e6, 0.8, math.pi / 2)
    assert -math.pi / 2 <= psi < -1.5
    theta_d, _ = laws.best_line_heading(0.3, 0.0, 0.8, math.pi / 2)
    assert theta_d == pytest.approx(0.3)  # on the path: the path's bearing


def test_the_aim_comes_nearer_as_the_box_s_crosstrack_uncertainty_falls():
    far, near, noise = 0.8, 0.6, 0.06
    assert laws.lookahead_distance(0.0, None, far, near, noise) == far  # no covariance: the far aim
    # along +x the crosstrack is y: only yy counts; σ = 0.042 m aims 0.7 m ahead
    assert laws.lookahead_distance(0.0, (9.0, 0.0, 0.042**2), far, near, noise) == pytest.approx(0.7)
    assert laws.lookahead_distance(0.0, (9.0, 0.0, 0.1**2), far, near, noise) == far  # noisy: at most far
    assert laws.lookahead_distance(0.0, (9.0, 0.0, 0.01**2), far, near, noise) == near  # sharp: at least near
    # heading φ: the variance along (−sin φ, cos φ), correlations included
    phi, cov = 0.7, (0.003, 0.001, 0.002)
    n = np.array([-math.sin(phi), math.cos(phi)])
    sigma = math.sqrt(n @ np.array([[cov[0], cov[1]], [cov[1], cov[2]]]) @ n)
    assert laws.lookahead_distance(phi, cov, far, near, noise) == pytest.approx(sigma / noise)
    for broken in ((math.nan, 0.0, 0.0), (-1.0, 0.0, -1.0)):
        assert laws.lookahead_distance(0.3, broken, far, near, noise) == far
    assert laws.lookahead_distance(0.0, (0.0, 0.0, 0.0), 0.5, 0.6, noise) == 0.5  # near above far: far wins


def test_turn_rate_and_speed_offsets_turn_the_box_with_its_pushers():
    w = laws.turn_rate_command(0.5, 0.0, 0.0, 1.5, 0.15)
    assert w == pytest.approx(0.15)  # limited
    assert laws.turn_rate_command(0.05, 0.0, -0.08, 1.5, 0.3) == pytest.approx(-0.005)  # around the path's rate
    dv1, dv2 = laws.turn_speed_offsets(0.1, -D, D)  # turning left: robot 1 (right, outside) faster
    assert (dv1, dv2) == pytest.approx((0.1, -0.1))
    # a clockwise circle of 2.5 m at 0.2 m/s: ω = -0.08, inner robot 1 slower by d·|ω|
    dv1, dv2 = laws.turn_speed_offsets(-0.08, -D, D)
    assert (dv1, dv2) == pytest.approx((-0.08, 0.08))


def test_capture_speed_pushes_faster_only_far_from_the_path():
    assert laws.capture_speed(0.3, 0.2, 0.3, 0.5) == 0.2  # within the band: V_fwd
    assert laws.capture_speed(-0.75, 0.2, 0.3, 0.5) == pytest.approx(0.25)  # halfway up the ramp, either side
    assert laws.capture_speed(2.5, 0.2, 0.3, 0.5) == pytest.approx(0.3)  # past twice the band: V_capture
    assert laws.capture_speed(2.5, 0.2, 0.15, 0.5) == 0.2  # never slower than V_fwd
    assert laws.capture_speed(2.5, 0.2, 0.3, 0.0) == 0.2  # no band: off


def test_best_torque_adds_yaw_damping():
    assert laws.best_torque(0.1, 0.0, 0.0, 0.0, 40.0, 60.0) == pytest.approx(4.0)
    assert laws.best_torque(0.0, 0.0, -0.08, -0.08, 40.0, 60.0) == pytest.approx(0.0)  # turning as asked
    assert laws.best_torque(0.0, 0.0, 0.0, 0.1, 40.0, 60.0) == pytest.approx(-6.0)  # spinning left: brake


def test_heading_from_velocity_threshold_and_fallback():
    assert laws.heading_from_velocity(0.0, 0.1, 0.02, 1.0) == (pytest.approx(math.pi / 2), True)
    assert laws.heading_from_velocity(0.01, 0.01, 0.02, 1.0) == (1.0, False)  # thesis returns 0 here


def test_heading_rate_conditions_and_limits():
    assert laws.heading_rate(3.0, -3.0, 2.0, 1.2) == pytest.approx(2.0 * (6.0 - 2 * math.pi))
    assert laws.heading_rate(1.0, 0.0, 2.0, 1.2) == pytest.approx(1.2)
    assert laws.heading_rate(0.0, 0.0, 2.0, 1.2, omega_ff=-0.08) == pytest.approx(-0.08)


def test_drive_velocity_heads_along_the_vector_reverses_and_clamps():
    m = laws.drive_velocity(0.0, 0.1, 0.0, 0.0, 2.0, 1.2, 0.02, 0.2)
    assert m.heading_target_rad == pytest.approx(math.pi / 2) and m.omega_rad_s > 0
    assert m.v_m_s == pytest.approx(0.0, abs=1e-12)  # 90° off: turn first, do not drive sideways
    m = laws.drive_velocity(-0.1, 0.0, 0.0, 0.0, 2.0, 1.2, 0.02, 0.2)  # target behind: back up
    assert m.v_m_s == pytest.approx(-0.1) and m.heading_target_rad == pytest.approx(0.0, abs=1e-12)
    m = laws.drive_velocity(0.1, 0.1, 0.0, 0.0, 2.0, 1.2, 0.02, 0.2, reverse=False, clamp_center_rad=0.0, clamp_rad=0.12)
    assert m.heading_target_rad == pytest.approx(0.12)
    m = laws.drive_velocity(0.0, 0.0, 0.3, 0.0, 2.0, 1.2, 0.02, 0.2)  # standing: face the fallback
    assert m.v_m_s == 0.0 and m.omega_rad_s == pytest.approx(-0.6)


def test_cluster_velocity_command_lateral_projection_and_deadband():
    desired = ClusterVars(0.0, 0.3, 0.1, 1.2, 0.0, 0.0)
    measured = ClusterVars(0.5, 0.0, 0.0, 1.0, 0.1, -0.1)
    full = laws.cluster_velocity_command(desired, measured, ClusterVars(0.2, 0, 0, 0, 0, 0), 1.0, 2.0, 0.5)
    assert full == pytest.approx(ClusterVars(0.2 - 0.5, 0.3, 0.2, 0.1, -0.2, 0.2))
    lateral = laws.cluster_velocity_command(desired, measured, ClusterVars(0.2, 0, 0, 0, 0, 0), 1.0, 2.0, 0.5, (0.0, 1.0), 0.1)
    assert lateral.x == pytest.approx(0.2) and lateral.y == pytest.approx(0.2)  # x error dropped, y less 0.1
    assert lateral.d == pytest.approx(0.5 * 0.1)
    assert laws.deadband(0.05, 0.1) == 0.0 and laws.deadband(-0.3, 0.1) == pytest.approx(-0.2)


def test_selection_takes_v_from_the_force_loop_and_omega_from_the_position_loop():
    loops = laws.LoopOutputs(v_position_m_s=0.1, omega_position_rad_s=0.3, v_force_m_s=0.25)
    assert laws.select(loops, laws.PUSHING) == (0.25, 0.3)
    assert laws.select(loops, laws.POSITIONING) == (0.1, 0.3)
    assert laws.select(loops, laws.Selection(v=0.5, omega=0.0)) == pytest.approx((0.175, 0.3))


def test_approach_lines_up_behind_the_slot_then_closes_in_square_to_the_box():
    g = laws.ApproachGains(0.8, 0.2, 2.0, 1.2, stage_m=0.5, arrive_m=0.12, lateral_ok_m=0.1)
    # slot at (0, 0), box heading +x; robot 1 m to the side: stage at (-0.5, 0) first
    m, closing = laws.approach_motion(-0.5, -1.0, 0.0, 0.0, 0.0, 0.0, False, g)
    assert not closing and m.heading_target_rad == pytest.approx(math.pi / 2)
    # the staging point behind the robot: back up to it rather than turn around
    m, closing = laws.approach_motion(-0.2, -0.3, 0.3, 0.0, 0.0, 0.0, False, g)
    assert not closing and m.v_m_s < 0
    # lined up 0.4 m behind: close in, facing the box, forward
    m, closing = laws.approach_motion(-0.4, 0.02, 0.1, 0.0, 0.0, 0.0, False, g)
    assert closing and m.v_m_s > 0 and abs(m.heading_target_rad) < 0.3 and m.omega_rad_s < 0
    # at the slot: stop
    m, closing = laws.approach_motion(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True, g)
    assert closing and m.v_m_s == pytest.approx(0.0) and m.omega_rad_s == pytest.approx(0.0)
    # closing in but knocked 0.3 m sideways: line up again
    _, closing = laws.approach_motion(-0.2, 0.3, 0.0, 0.0, 0.0, 0.0, True, g)
    assert not closing


# --- hybrid position/force law --------------------------------------------------------------------


def test_box_frame_rates_turn_the_centre_velocity_and_back():
    rates = ClusterVars(0.3, 0.1, 0.05, 0.01, 0.02, -0.02)
    box = laws.rates_in_box_frame(rates, math.pi / 2)  # pushing +y: ẏ is the push, −ẋ the slide left
    assert box == pytest.approx(ClusterVars(0.1, -0.3, 0.05, 0.01, 0.02, -0.02))
    assert laws.rates_in_global_frame(box, math.pi / 2) == pytest.approx(rates)


def test_force_cluster_rates_give_each_robot_the_best_laws_push():
    v_fwd, omega, u1, u2, d, lc = 0.2, -0.08, 0.03, -0.01, 1.1, -0.2
    v_f, w_f = laws.force_cluster_rates(v_fwd, omega, u1, u2, d, lc)
    assert v_f == pytest.approx(v_fwd - lc * omega + 0.01) and w_f == pytest.approx(omega + 0.04 / 2.2)
    levers = (lc - d, lc + d)  # robot 1 on the right of the cluster centre
    for k, (u, lever) in enumerate(((u1, levers[0]), (u2, levers[1]))):
        # a point at lever l on the cluster turning at θ̇_F about its centre pushes at V_F − (l − l_c)·θ̇_F
        assert v_f - (lever - lc) * w_f == pytest.approx(v_fwd + u - lever * omega), k


def test_hybrid_selection_blends_push_and_turn_and_keeps_the_rest_from_position():
    position = ClusterVars(0.25, 0.04, -0.02, 0.01, 0.03, -0.03)
    s = laws.HybridSelection(push=0.8, turn=0.5)
    out = laws.hybrid_cluster_rates(position, 0.2, -0.1, s)
    assert out == pytest.approx(ClusterVars(0.8 * 0.2 + 0.2 * 0.25, 0.04, 0.5 * -0.1 + 0.5 * -0.02, 0.01, 0.03, -0.03))
    assert laws.hybrid_cluster_rates(position, 0.2, -0.1, laws.HybridSelection(0.0, 0.0)) == position
    pure_force = laws.hybrid_cluster_rates(position, 0.2, -0.1, laws.HybridSelection(1.0, 1.0))
    assert (pure_force.x, pure_force.theta) == (0.2, -0.1) and pure_force[1:2] + pure_force[3:] == position[1:2] + position[3:]


def test_a_pusher_pushes_at_its_velocitys_component_along_the_box_normal_and_steers_with_the_rest():
    # heading 0.1 rad off the box normal (+x), asked for 0.2 m/s forward and 0.05 m/s to the left
    m = laws.pusher_motion(0.2, 0.05, 0.1, 0.0, -0.08, 2.0, 1.2, 0.02, 0.6, 0.12)
    assert m.v_m_s == pytest.approx(0.2)
    assert m.heading_target_rad == pytest.approx(0.12)  # atan(0.25) = 0.245 rad, kept within the cone
    assert m.omega_rad_s == pytest.approx(-0.08 + 2.0 * (0.12 - 0.1))
    m = laws.pusher_motion(0.0, 0.2, 0.0, math.pi / 2, 0.0, 2.0, 1.2, 0.02, 0.6, 0.12)  # pushing +y
    assert m.v_m_s == pytest.approx(0.2) and m.omega_rad_s == pytest.approx(1.2)  # 90° to turn: ω limited
    assert laws.pusher_motion(5.0, 0.0, 0.0, 0.0, 0.0, 2.0, 1.2, 0.02, 0.6, 0.12).v_m_s == 0.6  # limited
    # a request along the box alone does not push: it turns the robot (within the cone)
    m = laws.pusher_motion(0.0, 0.3, 0.0, 0.0, 0.0, 2.0, 1.2, 0.02, 0.6, 0.12)
    assert m.v_m_s == pytest.approx(0.0) and m.omega_rad_s == pytest.approx(2.0 * 0.12)


# --- contact points that move ------------------------------------------------------------------


def test_formation_from_contacts_is_formation_from_box_at_minus_and_plus_d_and_shifts_along_the_face():
    assert laws.formation_from_contacts(-5.0, -7.5, 0.3, R, -D, D) == pytest.approx(laws.formation_from_box(-5.0, -7.5, 0.3, R, D))
    c = laws.formation_from_contacts(0.0, 0.0, math.pi / 2, R, -0.2, 1.4)  # pushing +y: + levers lie toward −x
    assert (c.x, c.y, c.d) == pytest.approx((-0.6, -R, 0.8))
    slots = inverse_position(c)
    assert laws.lever_arm(slots.x1, slots.y1, 0.0, 0.0, math.pi / 2) == pytest.approx(-0.2)
    assert laws.lever_arm(slots.x2, slots.y2, 0.0, 0.0, math.pi / 2) == pytest.approx(1.4)


def test_contact_band_keeps_the_plates_on_the_face_and_the_robots_apart():
    (lo1, hi1), (lo2, hi2) = laws.contact_band(2.0, 0.25, 1.2)
    assert (lo1, hi1, lo2, hi2) == pytest.approx((-1.75, 0.55, -0.55, 1.75))


def test_turn_shift_puts_the_inner_robot_where_its_crab_angle_is_the_limit():
    alpha = 0.12
    radius = 2.5 / 0.8  # a turn loose enough that the shift is not clamped
    shift = laws.turn_shift(-1.0 / radius, R, D, alpha, 5.0)  # turning right: outside on the left (+)
    inner = -D + shift  # robot 1's lever, toward the turn's outside
    assert shift > 0 and math.atan(R / (radius + inner)) == pytest.approx(alpha)
    assert laws.turn_shift(1.0 / radius, R, D, alpha, 5.0) == pytest.approx(-shift)  # left turn: mirrored
    assert laws.turn_shift(-0.4, R, D, alpha, 0.3) == pytest.approx(0.3)  # clamped
    assert laws.turn_shift(0.0, R, D, alpha, 0.3) == 0.0  # straight: none
    assert laws.turn_shift(-0.01, R, D, alpha, 0.3) == 0.0  # a wide turn needs none (crab within the limit)


def test_preferred_contacts_shift_both_and_stay_in_their_bands():
    band = laws.contact_band(2.0, 0.25, 1.2)
    assert laws.preferred_contacts(D, 0.3, band) == pytest.approx((-0.7, 1.3))
    assert laws.preferred_contacts(D, 1.0, band) == pytest.approx((0.0, 1.75))  # robot 2 held at the box's end


def test_slide_contact_moves_at_the_slide_rate_follows_the_robot_and_keeps_to_its_band():
    band = (-1.75, 0.55)
    assert laws.slide_contact(-1.0, -1.0, -0.7, band, 0.03, 0.2, 1.0) == pytest.approx(-0.97)  # slides 3 cm/s
    assert laws.slide_contact(-1.0, -1.0, -1.0, band, 0.03, 0.2, 1.0) == pytest.approx(-1.0)
    assert laws.slide_contact(-1.0, -1.5, -0.7, band, 0.03, 0.2, 1.0) == pytest.approx(-1.3)  # within 0.2 m of the robot
    assert laws.slide_contact(-1.7, -2.1, -0.7, band, 0.03, 0.2, 1.0) == pytest.approx(-1.75)  # never off the band


def test_crab_angle_keeps_pace_with_the_face_moving_sideways():
    # a box turning right (ω < 0) carries a robot r behind it to the left at r·|ω|
    assert laws.crab_angle(R, -0.08, 0.12, 1.0) == pytest.approx(math.atan2(R * 0.08, 0.12))
    assert laws.crab_angle(R, 0.08, 0.12, 1.0) == pytest.approx(-math.atan2(R * 0.08, 0.12))
    assert laws.crab_angle(R, -0.08, 0.12, 0.12) == pytest.approx(0.12)  # limited
    assert laws.crab_angle(R, 0.0, 0.2, 0.12) == 0.0


def test_steering_window_is_the_cone_round_the_crab_angle_cut_to_the_limit():
    assert laws.steering_window(0.0, 0.12, 0.12) == pytest.approx((0.0, 0.12))  # fixed contacts' cone
    centre, half = laws.steering_window(0.1, 0.12, 0.12)
    assert (centre - half, centre + half) == pytest.approx((-0.02, 0.12))
    centre, half = laws.steering_window(-0.05, 0.12, 0.3)
    assert (centre - half, centre + half) == pytest.approx((-0.17, 0.07))


def test_contact_error_counts_the_distance_from_the_face_and_leaving_the_band():
    band = (-1.75, 0.55)
    assert laws.contact_error(-R - 0.05, -1.2, R, band, 0.7) == pytest.approx(0.05)  # anywhere in the band
    assert laws.contact_error(-R, -1.2, R, band, 0.7) == 0.0
    assert laws.contact_error(-R, -1.8, R, band, 0.7) == pytest.approx(0.75)  # out of it: past the exit
