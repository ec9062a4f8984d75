"""Physics against closed-form answers: Coulomb floor friction of the box (translation and
rotation), the robot's ramped velocity tracking, clamps and watchdog, the plate spring law and
a determinate force split, traction limits, and plates sliding along the box."""

from __future__ import annotations

import math

import pymunk
import pytest

from sim.physics import BodyPose, BoxParams, G, LabPhysics, PhysicsParams, _body_state, formation_poses

COMMAND_EVERY = round(0.1 / PhysicsParams().dt_s)  # steps between 10 Hz commands
FAR = {"robot1": BodyPose(-5.0, 6.0, 0.0), "robot2": BodyPose(5.0, 6.0, 0.0)}


def lab_with_box_alone(box: BoxParams | None = None) -> LabPhysics:
    params = PhysicsParams(box=box or BoxParams())
    return LabPhysics(params, BodyPose(0.0, 0.0, 0.0), FAR["robot1"], FAR["robot2"])


def push_box(lab: LabPhysics, force_n: float, seconds: float) -> None:
    for _ in range(round(seconds / lab.params.dt_s)):
        lab.box.apply_force_at_local_point((force_n, 0.0), (0.0, 0.0))
        lab.step()


def twist_box(lab: LabPhysics, torque_nm: float, seconds: float) -> None:
    # a pure couple: equal and opposite forces at the ends
    half = lab.params.box.length_m / 2.0
    f = torque_nm / (2 * half)
    for _ in range(round(seconds / lab.params.dt_s)):
        lab.box.apply_force_at_local_point((-f, 0.0), (0.0, half))
        lab.box.apply_force_at_local_point((f, 0.0), (0.0, -half))
        lab.step()


def test_default_box_takes_50_to_60_newtons_to_slide():
    assert 50.0 <= BoxParams().slide_force_n() <= 60.0


def test_box_stays_below_mu_m_g_and_accelerates_above_it():
    box = BoxParams()
    lab = lab_with_box_alone()
    push_box(lab, 0.95 * box.slide_force_n(), 2.0)
    assert abs(lab.pose("box").x_m) < 1e-3
    lab = lab_with_box_alone()
    force = 1.3 * box.slide_force_n()
    push_box(lab, force, 2.0)
    expected_v = (force - box.slide_force_n()) / box.mass_kg * 2.0
    assert lab.pose("box").vx_m_s == pytest.approx(expected_v, rel=0.02)


def test_sliding_force_scales_with_mu_and_mass():
    box = BoxParams(mass_kg=20.0, mu_floor=0.3)
    lab = lab_with_box_alone(box)
    force = 80.0  # > 0.3 · 20 · 9.81 = 58.9 N
    push_box(lab, force, 1.5)
    assert lab.pose("box").vx_m_s == pytest.approx((force - 0.3 * 20.0 * G) / 20.0 * 1.5, rel=0.02)


def test_box_turns_only_above_mu_m_g_l_over_4():
    box = BoxParams()
    lab = lab_with_box_alone()
    twist_box(lab, 0.9 * box.turn_torque_nm(), 2.0)
    assert abs(lab.pose("box").theta_rad) < 1e-3
    lab = lab_with_box_alone()
    torque = 1.5 * box.turn_torque_nm()
    twist_box(lab, torque, 1.0)
    inertia = box.mass_kg * (box.length_m**2 + box.depth_m**2) / 12.0
    assert lab.pose("box").omega_rad_s == pytest.approx((torque - box.turn_torque_nm()) / inertia, rel=0.03)
    assert math.hypot(lab.pose("box").x_m, lab.pose("box").y_m) < 1e-3  # a couple does not translate it


def robot_alone() -> LabPhysics:
    return LabPhysics(PhysicsParams(), BodyPose(0.0, 8.0, 0.0), BodyPose(-3.0, 0.0, 0.0), BodyPose(3.0, -5.0, 0.0))


def test_robot_reaches_commanded_speed_within_the_acceleration_limit():
    lab = robot_alone()
    accel = lab.params.robot.accel_m_s2
    v = 0.5
    for i in range(round(3.0 / lab.params.dt_s)):
        if i % COMMAND_EVERY == 0:  # 10 Hz commands
            lab.command("robot1", v, 0.0)
        lab.step()
        if abs(lab.time_s - 1.0) < 1e-9:
            assert lab.pose("robot1").vx_m_s == pytest.approx(accel * 1.0, rel=0.01)
    ramp_s = v / accel
    expected_x = -3.0 + v * ramp_s / 2 + v * (3.0 - ramp_s)
    pose = lab.pose("robot1")
    assert pose.vx_m_s == pytest.approx(v, abs=1e-3)
    assert pose.x_m == pytest.approx(expected_x, abs=0.01)
    assert abs(pose.y_m) < 1e-3 and abs(pose.theta_rad) < 1e-3


def test_robot_turn_rate_and_speed_are_clamped_to_the_pioneer_limits():
    lab = robot_alone()
    for i in range(round(4.0 / lab.params.dt_s)):
        if i % COMMAND_EVERY == 0:
            lab.command("robot1", 3.0, 9.0)
            lab.command("robot2", -3.0, -9.0)
        lab.step()
    assert lab.setpoint("robot1") == pytest.approx((0.7, math.radians(140.0)))
    assert lab.setpoint("robot2") == pytest.approx((-0.7, -math.radians(140.0)))
    p = lab.pose("robot1")
    assert math.hypot(p.vx_m_s, p.vy_m_s) == pytest.approx(0.7, abs=0.01)
    assert p.omega_rad_s == pytest.approx(math.radians(140.0), rel=0.01)


def test_watchdog_stops_the_robot_two_seconds_after_the_last_command():
    lab = robot_alone()
    lab.command("robot1", 0.4, 0.0)
    lab.advance(1.999)
    assert not lab.watchdog_tripped("robot1")
    assert lab.pose("robot1").vx_m_s == pytest.approx(0.4, abs=1e-3)
    lab.advance(0.01)
    assert lab.watchdog_tripped("robot1")
    lab.advance(0.4 / lab.params.robot.accel_m_s2 + 0.05)  # decelerating at the firmware's limit
    assert abs(lab.pose("robot1").vx_m_s) < 1e-6
    x_stopped = lab.pose("robot1").x_m
    lab.advance(1.0)
    assert lab.pose("robot1").x_m == pytest.approx(x_stopped, abs=1e-6)
    lab.command("robot1", 0.2, 0.0)  # resumes by itself on the next command
    lab.advance(1.0)
    assert lab.pose("robot1").vx_m_s == pytest.approx(0.2, abs=1e-3)


def test_non_finite_command_is_ignored():
    lab = robot_alone()
    lab.command("robot1", 0.3, 0.0)
    lab.command("robot1", math.nan, 0.0)
    lab.advance(2.0)
    assert lab.setpoint("robot1")[0] == pytest.approx(0.3)


def pushing_lab(v: float = 0.2, seconds: float = 6.0, **box_changes) -> LabPhysics:
    params = PhysicsParams(box=BoxParams(**box_changes))
    box = BodyPose(-2.0, -5.0, 0.0)
    robots = formation_poses(box, 1.0, params, gap_m=0.02)
    lab = LabPhysics(params, box, robots["robot1"], robots["robot2"])
    for i in range(round(seconds / params.dt_s)):
        if i % COMMAND_EVERY == 0:
            for r in ("robot1", "robot2"):
                lab.command(r, v, 0.0)
        lab.step()
    return lab


def test_plate_reading_is_the_spring_law_and_the_split_is_even_and_sums_to_mu_m_g():
    lab = pushing_lab()
    pp = lab.params.robot.plate
    box = lab.params.box
    forces = {}
    for r in ("robot1", "robot2"):
        compression = lab.plate_compression_m(r)
        forces[r] = lab.plate_force_n(r)
        assert forces[r] == pytest.approx(pp.stiffness_n_m * compression, rel=1e-3)  # steady: no damper force
        truth = lab.contact(r)
        assert truth.in_contact
        assert truth.force_n == pytest.approx(forces[r], rel=0.01)
    assert forces["robot1"] + forces["robot2"] == pytest.approx(box.slide_force_n(), rel=0.01)
    assert forces["robot1"] == pytest.approx(forces["robot2"], rel=0.02)
    assert lab.contact("robot1").lever_m == pytest.approx(-1.0, abs=0.01)  # robot 1 on the right
    assert lab.contact("robot2").lever_m == pytest.approx(1.0, abs=0.01)
    assert lab.pose("box").vx_m_s == pytest.approx(0.2, abs=1e-3)


def _uneven_push(dt_s: float, seconds: float = 3.0) -> LabPhysics:
    params = PhysicsParams(dt_s=dt_s)
    box = BodyPose(-2.0, -5.0, 0.0)
    robots = formation_poses(box, 1.0, params, gap_m=0.0)
    r2 = robots["robot2"]
    robots["robot2"] = BodyPose(r2.x_m - 0.01, r2.y_m, 0.0)  # 1 cm further back
    lab = LabPhysics(params, box, robots["robot1"], robots["robot2"])
    every = round(0.1 / dt_s)
    for i in range(round(seconds / dt_s)):
        if i % every == 0:
            lab.command("robot1", 0.2, 0.0)
            lab.command("robot2", 0.2, 0.0)
        lab.step()
    return lab


@pytest.mark.parametrize("finer_hz", [480, 960])
def test_the_force_split_does_not_depend_on_the_time_step(finer_hz):
    # compliant plates make the split a physical quantity (rigid velocity-driven pushers would not);
    # and the default step is fine enough: four and eight times finer give the same push
    coarse, fine = _uneven_push(PhysicsParams().dt_s), _uneven_push(1 / finer_hz)
    for r in ("robot1", "robot2"):
        assert coarse.plate_force_n(r) == pytest.approx(fine.plate_force_n(r), rel=0.01, abs=0.2)
        assert coarse.contact(r).force_n == pytest.approx(fine.contact(r).force_n, rel=0.01, abs=0.2)
    assert coarse.pose("box").theta_rad == pytest.approx(fine.pose("box").theta_rad, abs=5e-4)
    assert coarse.pose("box").x_m == pytest.approx(fine.pose("box").x_m, abs=2e-3)


def _turning_push(dt_s: float, seconds: float = 8.0) -> list[tuple[float, ...]]:
    """Straight, then robot 1 ahead (the box turns left), then robot 2 slower too: the box's
    pose and both plate forces every 0.1 s."""
    params = PhysicsParams(dt_s=dt_s)
    box = BodyPose(-2.0, -5.0, 0.0)
    robots = formation_poses(box, 1.0, params, gap_m=0.02)
    lab = LabPhysics(params, box, robots["robot1"], robots["robot2"])
    every = round(0.1 / dt_s)
    out = []
    for i in range(round(seconds / dt_s)):
        t = i * dt_s
        if i % every == 0:
            lab.command("robot1", 0.2 if t < 2.0 else 0.25, 0.0)
            lab.command("robot2", 0.2 if t < 5.0 else 0.15, 0.0)
        lab.step()
        if (i + 1) % every == 0:
            b = lab.pose("box")
            out.append((b.theta_rad, b.x_m, b.y_m, lab.plate_force_n("robot1"), lab.plate_force_n("robot2")))
    return out


def test_the_default_step_follows_a_much_finer_one_through_a_turning_push():
    coarse, fine = _turning_push(PhysicsParams().dt_s), _turning_push(1 / 960)
    assert len(coarse) == len(fine) == 80
    assert fine[-1][0] > 0.15  # the box did turn
    assert max(abs(a[0] - b[0]) for a, b in zip(coarse, fine)) < 1e-3
    assert max(math.hypot(a[1] - b[1], a[2] - b[2]) for a, b in zip(coarse, fine)) < 4e-3
    force_err = [abs(a[k] - b[k]) for a, b in zip(coarse, fine) for k in (3, 4)]
    assert sum(force_err) / len(force_err) < 0.5  # newtons, against ~25 N a plate
    assert sum(b[3] + b[4] for b in fine) / len(fine) > 40.0


def test_the_robot_on_the_right_pushing_ahead_turns_the_box_left():
    # robot 1 (right of the pushing direction) a little faster: counter-clockwise, as in §4.1
    lab = pushing_lab(v=0.2, seconds=3.0)
    theta0 = lab.pose("box").theta_rad
    for i in range(round(3.0 / lab.params.dt_s)):
        if i % COMMAND_EVERY == 0:
            lab.command("robot1", 0.25, 0.0)
            lab.command("robot2", 0.2, 0.0)
        lab.step()
    assert lab.pose("box").theta_rad > theta0 + math.radians(1.0)
    total = lab.plate_force_n("robot1") + lab.plate_force_n("robot2")
    assert total == pytest.approx(lab.params.box.slide_force_n(), rel=0.15)


def test_traction_limits_the_push():
    # 40 kg at mu 0.41 needs 161 N; two robots grip at most 2 · 0.6 · 12 · 9.81 = 141 N
    lab = pushing_lab(v=0.3, seconds=4.0, mass_kg=40.0)
    assert abs(lab.pose("box").x_m - (-2.0)) < 0.02
    total = lab.plate_force_n("robot1") + lab.plate_force_n("robot2")
    traction = 2 * lab.params.robot.traction_n()
    assert total == pytest.approx(traction, rel=0.05)


def test_a_robot_slides_along_the_box_face():
    # a box that cannot move, a robot pushing into it at 10° off its normal: the plate (free to
    # turn within its limit) lies flush and the robot slides sideways along the box
    params = PhysicsParams(box=BoxParams(mu_floor=5.0))
    box = BodyPose(0.0, 0.0, 0.0)
    robots = formation_poses(box, 1.0, params, gap_m=0.01)
    r2 = robots["robot2"]
    lab = LabPhysics(params, box, BodyPose(-4.0, -6.0, 0.0), BodyPose(r2.x_m, r2.y_m, math.radians(10.0)))
    lever0 = None
    for i in range(round(5.0 / params.dt_s)):
        if i % COMMAND_EVERY == 0:
            lab.command("robot2", 0.15, 0.0)
        lab.step()
        if lever0 is None and lab.contact("robot2").in_contact:
            lever0 = lab.contact("robot2").lever_m
    assert lever0 is not None
    assert lab.contact("robot2").in_contact
    assert lab.contact("robot2").lever_m > lever0 + 0.05  # it moved toward the box's left end
    assert abs(lab.pose("box").x_m) < 1e-3


def test_the_private_chipmunk_reading_is_pymunk_s_own():
    """`_body_state` reads through pymunk's private cffi binding: a pymunk upgrade that moves
    or changes it fails here (or at the import above), not quietly inside a run."""
    body = pymunk.Body(2.0, 3.0)
    body.position, body.angle = (1.25, -3.5), 7.0  # an angle past 2π: read back unwrapped
    body.velocity, body.angular_velocity = (0.3, -0.4), -1.5
    assert _body_state(body) == (1.25, -3.5, 7.0, 0.3, -0.4, -1.5)


def _contacts_through_pymunk(lab: LabPhysics) -> dict[str, tuple]:
    """The plates' contact truth from pymunk's own Arbiter objects: (impulse, moment, work,
    chassis work) per robot, as `_plate_contacts` sums them through chipmunk directly."""
    sums = {name: [0.0, 0.0, 0.0, 0.0] for name in lab.robots}
    plates = {r.plate_shape: r.name for r in lab.robots.values()}
    chassis = {shape: r.name for r in lab.robots.values() for shape in r.body.shapes}

    def midpoint(points):
        n = 2 * len(points)
        return sum(p.point_a.x + p.point_b.x for p in points) / n, sum(p.point_a.y + p.point_b.y for p in points) / n

    def visit(arbiter):
        a, b = arbiter.shapes
        j, robot = arbiter.total_impulse, plates.get(a) or plates.get(b)
        if robot is None:
            robot = chassis.get(a) or chassis.get(b)
            if robot is not None:
                sums[robot][3] += j.dot(lab.box.velocity_at_world_point(midpoint(arbiter.contact_point_set.points)))
            return
        jn = abs(j.dot(arbiter.normal))
        if jn > 0.0:
            point = midpoint(arbiter.contact_point_set.points)
            sums[robot][0] += jn
            sums[robot][1] += jn * lab.box.world_to_local(point).y
            sums[robot][2] += j.dot(lab.box.velocity_at_world_point(point))

    lab.box.each_arbiter(visit)
    return {name: tuple(v) for name, v in sums.items()}


def test_the_direct_contact_walk_equals_pymunk_s_arbiters():
    """`_plate_contacts` walks the box's arbiters through chipmunk directly: its figures must be
    those pymunk's Arbiter objects give, plates and a chassis corner alike."""
    box = BodyPose(0.0, 0.0, 0.0)
    robot1, robot2 = formation_poses(box, 1.0).values()
    lab = LabPhysics(PhysicsParams(), box, robot1, BodyPose(robot2.x_m + 0.05, robot2.y_m, 0.5))
    seen = set()
    for _ in range(240):
        lab.command("robot1", 0.3, 0.0)
        lab.command("robot2", 0.3, 0.0)
        lab.step()
        dt = lab.params.dt_s
        for name, (impulse, moment, work, chassis_work) in _contacts_through_pymunk(lab).items():
            c = lab.contact(name)
            assert (c.in_contact, c.force_n, c.power_w, c.chassis_power_w) == (impulse > 0, impulse / dt, work / dt,
                                                                               chassis_work / dt)
            assert c.lever_m == (moment / impulse if impulse > 0 else None)
            seen.update({f"{name} plate"} if impulse > 0 else set(), {f"{name} chassis"} if chassis_work else set())
    assert {"robot1 plate", "robot2 chassis"} <= seen  # both kinds of arbiter were walked


def test_the_direct_chipmunk_readings_equal_pymunk_s_properties():
    """physics.py reads bodies through chipmunk directly on its per-step path; the numbers must
    be pymunk's own."""
    box = BodyPose(0.0, 0.0, 0.3)
    lab = LabPhysics(PhysicsParams(), box, *formation_poses(box, 1.0).values())
    for k in range(300):
        lab.command("robot1", 0.3, 0.2 if k < 150 else -0.1)
        lab.command("robot2", 0.25, 0.2)
        lab.step()
    for name in ("box", "robot1", "robot2"):
        body = lab.box if name == "box" else lab.robots[name].body
        v = body.velocity
        expected = (body.position.x, body.position.y, math.remainder(body.angle, math.tau), v.x, v.y, body.angular_velocity)
        p = lab.pose(name)
        assert (p.x_m, p.y_m, p.theta_rad, p.vx_m_s, p.vy_m_s, p.omega_rad_s) == pytest.approx(expected, abs=1e-12)
    for name, r in lab.robots.items():
        angle = r.body.angle
        assert tuple(r.setpoint.velocity) == pytest.approx((r.v_set * math.cos(angle), r.v_set * math.sin(angle)), abs=1e-3)
        assert r.setpoint.angular_velocity == r.omega_set
        bp, pp = r.body.position, r.plate.position
        c, s = math.cos(angle), math.sin(angle)
        rel = pp - bp
        compression = r.params.plate.mount_x_m - (c * rel.x + s * rel.y)
        pv, bv, w = r.plate.velocity, r.body.velocity, r.body.angular_velocity
        rate = -((pv.x - (bv.x - w * rel.y)) * c + (pv.y - (bv.y + w * rel.x)) * s)
        assert lab.plate_force_n(name) == pytest.approx(
            r.params.plate.stiffness_n_m * compression + r.params.plate.damping_n_s_m * rate, abs=1e-9)
