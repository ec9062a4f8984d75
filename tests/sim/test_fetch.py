"""The fetch scenario (#20): the robots start at seeded random poses away from the box, go
round it to their slots, engage, push it along the path and back off. The random starts are
checked against their rules; one headless run (about a second) against the issue's targets."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim.experiment import run_experiment
from sim.scenario import ScenarioError, load_scenario
from sim.world import RANDOM_START_CLEARANCE_M, RANDOM_START_SEPARATION_M, start_poses

FETCH = Path(__file__).resolve().parents[2] / "sim" / "scenarios" / "fetch.toml"


@pytest.mark.parametrize("seed", range(1, 21))
def test_random_starts_are_seeded_on_their_own_sides_and_clear_of_the_box(seed):
    scenario = load_scenario(FETCH).with_overrides(seed=seed)
    poses = start_poses(scenario, 1.0)
    assert poses == start_poses(scenario, 1.0)  # the seed's, every time
    box = scenario.box_start
    for name, side in (("robot1", -1.0), ("robot2", 1.0)):
        p = poses[name]
        dx, dy = p.x_m - box.x_m, p.y_m - box.y_m
        u = dx * math.cos(box.theta_rad) + dy * math.sin(box.theta_rad)
        w = -dx * math.sin(box.theta_rad) + dy * math.cos(box.theta_rad)
        assert side * w > 0.0 and math.hypot(dx, dy) <= scenario.robots_within_m
        assert abs(u) >= 0.105 + RANDOM_START_CLEARANCE_M or abs(w) >= 2.0 + RANDOM_START_CLEARANCE_M
    gap = math.hypot(poses["robot1"].x_m - poses["robot2"].x_m, poses["robot1"].y_m - poses["robot2"].y_m)
    assert gap >= RANDOM_START_SEPARATION_M
    other = start_poses(scenario.with_overrides(seed=seed + 100), 1.0)
    assert other["robot1"] != poses["robot1"]


def test_no_room_for_random_starts_is_a_clear_error():
    scenario = load_scenario(FETCH)
    from dataclasses import replace
    with pytest.raises(ScenarioError, match="robots_within_m"):
        start_poses(replace(scenario, robots_within_m=1.0), 1.0)


def test_a_fetch_run_approaches_engages_pushes_and_backs_off():
    result = run_experiment(load_scenario(FETCH).with_overrides(seed=8))  # the slowest of seeds 1-8
    m, s = result.metrics, result.series
    assert m["completed"] and m["final_mode"] == "done" and "backed off 0.5 m" in m["final_reason"]
    assert m["pushing_from_s"] <= 30.0  # approach + engage, the target
    modes = s.mode
    assert modes[0] == "approaching" and "engaging" in modes and "disengaging" in modes
    box = np.asarray(s.box_xy)
    engaging = modes.index("engaging")
    assert np.max(np.hypot(*(box[:engaging] - box[0]).T)) < 0.01  # the box untouched while they come
    gap = np.hypot(*(np.asarray(s.robot1_xy) - np.asarray(s.robot2_xy)).T)
    assert gap.min() > 1.0  # the robots never near each other
    assert m["formation_breaks"] == 0


def test_listed_robot_starts_are_where_the_world_puts_them():
    from dataclasses import replace

    from sim.physics import BodyPose
    from sim.world import SimWorld

    one, two = BodyPose(-1.0, -6.0, 0.3), BodyPose(2.0, 1.0, -2.0)
    world = SimWorld(replace(load_scenario(FETCH), robots_start=(one, two)))
    for name, want in (("robot1", one), ("robot2", two)):
        got = world.truth(name)
        assert (got.x_m, got.y_m, got.theta_rad) == pytest.approx((want.x_m, want.y_m, want.theta_rad))
    with pytest.raises(ScenarioError, match="robot2 would start at"):
        SimWorld(replace(load_scenario(FETCH), robots_start=(one, BodyPose(9.0, 0.0, 0.0))))
