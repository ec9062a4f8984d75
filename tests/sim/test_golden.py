"""A headless run's metrics, for a seed, are the ones recorded from the code before it was made
faster (issue 17: the tag filter on floats, the loop's own costs): a change meant to speed
things up must not move a single figure. Recorded on 2026-12-17 from commit b1f9336; a change
that means to alter the run records them anew, saying why in its commit. The travel, work,
contact and collision figures were added on 2026-12-17 from the same runs (reading them moved
none of the others). The best law's line was recorded anew on 2026-12-17 after its contact
points began to move along the box (services/controller, `contact_points`), and again after it
began to push faster far from the path (`v_capture_m_s`). `contact_lost` was recorded anew on
2026-12-18 once a plate that had not yet reached the box (at the start, after a re-forming) no
longer counted as one that lost it: none of these runs' plates loses the box once on it."""

from __future__ import annotations

import pytest

from sim.experiment import run_experiment
from sim.scenario import builtin

GOLDEN = {
    ("line", "best", 1): {
        "completed": True, "controller": "best", "done_at_s": 52.4, "duration_s": 53.408, "final_mode": "done",
        "final_reason": "the box passed the end of the path", "force_tracking_rms_n": 10.9093, "formation_breaks": 0,
        "geofence_stop_s": None, "laps": None, "left_workspace": False, "max_force_n": 35.51,
        "max_force_true_n": 54.35, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 0.0, "rms_crosstrack_m": 0.8436, "rms_crosstrack_measured_m": 0.8363,
        "rms_crosstrack_settled_m": 0.0686, "scenario": "line", "seed": 1, "settle_time_s": 14.3,
        "stopped_after_push_s": 0.0, "tracker_gated": 78,
        "collisions_robot_box": 0, "collisions_robot_robot": 0, "robot1_travel_m": 11.521, "robot2_travel_m": 11.713,
        "box_travel_m": 11.605, "plate_work_j": 601.9, "chassis_work_j": 35.4, "max_crosstrack_captured_m": 0.2927,
        "force_tracking_rms_pushing_n": 10.345, "contact_lost": 0,
    },
    ("circle", "thesis", 1): {
        "completed": True, "controller": "thesis", "done_at_s": None, "duration_s": 150.0, "final_mode": "pushing",
        "final_reason": "pushing around the circle", "force_tracking_rms_n": 13.0041, "formation_breaks": 3,
        "geofence_stop_s": None, "laps": 1.611, "left_workspace": False, "max_force_n": 37.8,
        "max_force_true_n": 60.13, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 22.0, "rms_crosstrack_m": 0.6726, "rms_crosstrack_measured_m": 0.6816,
        "rms_crosstrack_settled_m": None, "scenario": "circle", "seed": 1, "settle_time_s": None,
        "stopped_after_push_s": 0.0, "tracker_gated": 218,
        "collisions_robot_box": 10, "collisions_robot_robot": 0, "robot1_travel_m": 22.126, "robot2_travel_m": 42.754,
        "box_travel_m": 31.967, "plate_work_j": 1633.6, "chassis_work_j": 120.9, "max_crosstrack_captured_m": 1.1815,
        "force_tracking_rms_pushing_n": 10.567, "contact_lost": 0,
    },
}
TIMING = {"wall_s", "realtime_factor", "realtime_factor_cpu"}  # the machine's, not the run's


@pytest.mark.parametrize("name, law, seed", sorted(GOLDEN))
def test_a_seed_s_metrics_are_the_recorded_ones(name, law, seed):
    metrics = run_experiment(builtin(name).with_overrides(seed=seed, controller=law), keep_series=False).metrics
    assert {k: v for k, v in metrics.items() if k not in TIMING} == GOLDEN[(name, law, seed)]
