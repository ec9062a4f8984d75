"""What a run cost and how well it held on (`sim.experiment.transport_metrics` and the physics'
readings under it): a robot's travel against a drive of known length, the plates' work on the
box against Coulomb friction's closed form, contacts lost and collisions counted from real
contacts, and the controller's tracker held against the truth."""

from __future__ import annotations

import math

import pytest

from sim.experiment import Series, count_collisions, lost_contacts, path_length_m, run_experiment, transport_metrics
from sim.physics import ROBOTS, BodyPose, LabPhysics, PhysicsParams, formation_poses
from sim.scenario import builtin

PARAMS = PhysicsParams()
DT = PARAMS.dt_s
COMMAND_EVERY = round(0.1 / DT)  # the radio's 10 Hz
FAR = {"robot1": BodyPose(-5.0, 6.0, 0.0), "robot2": BodyPose(5.0, 6.0, 0.0)}


def drive(lab: LabPhysics, commands: dict[str, tuple[float, float]], seconds: float, each_step=None) -> list[dict]:
    """Commands at 10 Hz for ``seconds``; the poses at every command (10 Hz, as the runner
    samples)."""
    samples = []
    for i in range(round(seconds / DT)):
        if i % COMMAND_EVERY == 0:
            for robot, (v, w) in commands.items():
                lab.command(robot, v, w)
            samples.append(lab.poses())
        lab.step()
        if each_step is not None:
            each_step(lab)
    return samples


def test_travel_is_the_length_driven_not_the_displacement():
    # 0.3 m/s after the 0.3 m/s² ramp (1 s, 0.15 m short of v·t); then a lap of a 1 m circle
    lab = LabPhysics(PARAMS, BodyPose(0.0, -8.0, math.pi), FAR["robot1"], FAR["robot2"])
    straight = drive(lab, {"robot1": (0.3, 0.0)}, 10.0)
    xy = [(p["robot1"].x_m, p["robot1"].y_m) for p in straight]
    assert path_length_m(xy) == pytest.approx(0.3 * 9.9 - 0.15, abs=0.02)  # the last sample is 9.9 s in
    lap = drive(lab, {"robot1": (0.3, 0.3)}, 2 * math.pi / 0.3)
    xy = [(p["robot1"].x_m, p["robot1"].y_m) for p in lap]
    assert path_length_m(xy) == pytest.approx(2 * math.pi * 1.0, rel=0.03)
    assert math.dist(xy[0], xy[-1]) < 0.3  # back near where the lap began
    assert path_length_m([(1.0, 2.0)]) == 0.0 and path_length_m([]) == 0.0


def test_the_plates_work_on_a_box_pushed_straight_is_the_floor_s_friction_times_the_distance():
    box = BodyPose(-2.0, -5.0, 0.0)
    robots = formation_poses(box, 1.0, PARAMS, gap_m=0.02)
    lab = LabPhysics(PARAMS, box, robots["robot1"], robots["robot2"])
    work = {"plates": 0.0, "chassis": 0.0}

    def add(lab: LabPhysics) -> None:
        for r in ROBOTS:
            c = lab.contact(r)
            work["plates"] += c.power_w * DT
            work["chassis"] += c.chassis_power_w * DT

    drive(lab, {r: (0.2, 0.0) for r in ROBOTS}, 8.0, add)
    moved = lab.pose("box").x_m - box.x_m
    assert moved > 1.0
    kinetic = 0.5 * PARAMS.box.mass_kg * lab.pose("box").vx_m_s ** 2
    assert work["plates"] == pytest.approx(PARAMS.box.slide_force_n() * moved + kinetic, rel=0.01)
    assert work["chassis"] == 0.0  # square behind the box, only the plates touch it
    for r in ROBOTS:  # each plate pushes its half at the box's 0.2 m/s
        assert lab.contact(r).power_w == pytest.approx(0.5 * PARAMS.box.slide_force_n() * 0.2, rel=0.02)


def test_a_box_dragging_a_plate_gets_negative_work_from_it():
    # the box slides into standing robots' plates: they take work out of it (their springs
    # give a little back as it stops)
    robots = formation_poses(BodyPose(0.0, 0.0, 0.0), 1.0, PARAMS, gap_m=0.0)
    lab = LabPhysics(PARAMS, BodyPose(0.0, 0.0, 0.0, vx_m_s=-0.5), robots["robot1"], robots["robot2"])
    powers = []
    for _ in range(60):
        lab.step()
        powers.append(lab.contact("robot1").power_w + lab.contact("robot2").power_w)
    assert powers[0] < -10.0 and sum(powers) * DT < -0.2


def test_lost_contacts_count_runs_of_two_samples_off_the_box_while_transporting():
    on, off = True, False
    contact = [on, off, on, off, off, on, off, off, off, on, off, off]
    assert lost_contacts(contact, [True] * 12) == 3  # the single sample off is a bounce
    assert lost_contacts(contact, [True] * 6 + [False] * 6) == 1  # not transporting: not lost
    assert lost_contacts(contact, [True] * 12, min_samples=1) == 4
    # not yet touched (the start, or after a re-forming): nothing to lose
    assert lost_contacts([off, off, off, on, off, off], [True] * 6) == 1
    assert lost_contacts([on, off, off, off, off, on], [True, True, False, True, True, True]) == 0


def test_transport_metrics_of_a_known_series():
    s = Series()
    s.crosstrack_true_m = [-2.0, -1.0, -0.2, 0.45, 0.1, -0.25]
    s.robot1_xy = [(0.0, 0.0), (3.0, 0.0), (3.0, 4.0)]
    s.robot2_xy = [(0.0, 0.0)] * 3
    s.box_xy = [(0.0, 0.0), (0.0, 1.0)]
    s.plate_power_w = [10.0, 20.0, 30.0]
    s.chassis_power_w = [0.0, 5.0, 0.0]
    s.mode = ["approaching", "pushing", "pushing", "pushing", "pushing", "stopped"]
    s.force_desired_n = [(28.0, 28.0)] * 6
    s.force_measured_n = [(0.0, 0.0), (25.0, 31.0), (28.0, 28.0), (24.0, 32.0), (28.0, 28.0), (0.0, 0.0)]
    s.force_true_n = [(0.0, 0.0), (30.0, 30.0), (30.0, 0.0), (30.0, 0.0), (0.0, 30.0), (0.0, 0.0)]
    m = transport_metrics(s)
    assert m["robot1_travel_m"] == 7.0 and m["robot2_travel_m"] == 0.0 and m["box_travel_m"] == 1.0
    assert m["plate_work_j"] == pytest.approx(6.0) and m["chassis_work_j"] == pytest.approx(0.5)  # 0.1 s samples
    assert m["max_crosstrack_captured_m"] == 0.45  # from the first sample within 0.3 m on
    assert m["force_tracking_rms_pushing_n"] == pytest.approx(math.sqrt((9 + 9 + 16 + 16) / 8), abs=1e-3)
    assert m["contact_lost"] == 1  # robot 2's plate, on the box, then two samples off while pushing
    s.crosstrack_true_m = [-2.0] * 6
    assert transport_metrics(s)["max_crosstrack_captured_m"] is None  # never captured


def test_collisions_are_chassis_on_the_box_and_robot_on_robot_each_counted_once():
    # robot 1 backs into the box's end, robot 2 backs into robot 1's side
    box = BodyPose(0.0, 0.0, 0.0)
    one, two = BodyPose(0.0, -2.6, -math.pi / 2), BodyPose(0.75, -2.3, 0.0)
    lab = LabPhysics(PARAMS, box, one, two)
    counts = {"robot_box": 0, "robot_robot": 0}
    before: set = set()
    seen: set = set()
    for _ in range(30):  # 3 s at 10 Hz
        drive(lab, {"robot1": (-0.3, 0.0), "robot2": (-0.3, 0.0)}, 0.1)
        before = count_collisions(before, lab.touching(), counts)
        seen |= before
    assert seen == {("box", "robot1 chassis"), ("robot1 chassis", "robot2 chassis")}
    assert counts == {"robot_box": 1, "robot_robot": 1}  # each held for a second or more
    # a plate on the box is no collision
    pushing = formation_poses(box, 1.0, PARAMS, gap_m=0.0)
    lab = LabPhysics(PARAMS, box, pushing["robot1"], pushing["robot2"])
    drive(lab, {r: (0.2, 0.0) for r in ROBOTS}, 2.0)
    counts = {"robot_box": 0, "robot_robot": 0}
    assert ("box", "robot1 plate") in lab.touching()
    assert count_collisions(set(), lab.touching(), counts) == set() and counts == {"robot_box": 0, "robot_robot": 0}


def test_a_run_s_work_on_the_box_covers_the_floor_s_friction_and_travel_is_the_robots():
    m = run_experiment(builtin("line").with_overrides(seed=2, duration_s=30.0), keep_series=False).metrics
    friction = PARAMS.box.slide_force_n() * m["box_travel_m"]  # a lower bound: turning costs more
    assert friction <= 0.99 * (m["plate_work_j"] + m["chassis_work_j"]) <= 1.2 * friction
    assert 0.0 <= m["chassis_work_j"] < 0.2 * m["plate_work_j"]
    for r in ROBOTS:  # they push the box along, 0.4 m/s at most, and turn it onto the line
        assert m["box_travel_m"] - 1.0 < m[f"{r}_travel_m"] < 0.4 * 30.0
    assert m["contact_lost"] >= 0 and m["force_tracking_rms_pushing_n"] > 0.0
    assert m["collisions_robot_box"] == m["collisions_robot_robot"] == 0  # in formation from the start


def test_the_controller_s_tracker_alone_against_the_truth_is_the_fused_one_of_a_comparison():
    scenario = builtin("line").with_overrides(seed=1, duration_s=12.0)
    alone = run_experiment(scenario, keep_series=False, pose_errors=True).metrics
    compared = run_experiment(scenario, keep_series=False, compare_trackers=True).metrics
    for kind in ("robot", "box"):
        assert alone[f"estimate_{kind}_pos_rms_m"] == compared[f"fused_{kind}_pos_rms_m"]
        assert alone[f"estimate_{kind}_heading_rms_deg"] == compared[f"fused_{kind}_heading_rms_deg"]
        assert 0.005 < alone[f"estimate_{kind}_pos_rms_m"] < 0.2
    plain = run_experiment(scenario, keep_series=False).metrics
    assert not any(k.startswith("estimate_") for k in plain)
    assert {k: v for k, v in plain.items() if k in ("box_travel_m", "plate_work_j", "settle_time_s")} == \
        {k: alone[k] for k in ("box_travel_m", "plate_work_j", "settle_time_s")}  # looking changes nothing
