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
        "completed": True, "controller": "best", "done_at_s": 51.875, "duration_s": 52.883, "final_mode": "done",
        "final_reason": "the box passed the end of the path", "force_tracking_rms_n": 10.4381, "formation_breaks": 0,
        "geofence_stop_s": None, "laps": None, "left_workspace": False, "max_force_n": 36.57,
        "max_force_true_n": 54.46, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 0.0, "rms_crosstrack_m": 0.8473, "rms_crosstrack_measured_m": 0.8405,
        "rms_crosstrack_settled_m": 0.0657, "scenario": "line", "seed": 1, "settle_time_s": 14.1,
        "stopped_after_push_s": 0.0, "tracker_gated": 78,
        "collisions_robot_box": 0, "collisions_robot_robot": 0, "robot1_travel_m": 11.547, "robot2_travel_m": 11.653,
        "box_travel_m": 11.606, "plate_work_j": 607.2, "chassis_work_j": 29.4, "max_crosstrack_captured_m": 0.2971,
        "force_tracking_rms_pushing_n": 9.946, "contact_lost": 0,
    },
    ("circle", "thesis", 1): {
        "completed": True, "controller": "thesis", "done_at_s": None, "duration_s": 150.0, "final_mode": "pushing",
        "final_reason": "pushing around the circle", "force_tracking_rms_n": 12.2949, "formation_breaks": 3,
        "geofence_stop_s": None, "laps": 1.692, "left_workspace": False, "max_force_n": 36.72,
        "max_force_true_n": 61.27, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 21.0, "rms_crosstrack_m": 0.5758, "rms_crosstrack_measured_m": 0.5843,
        "rms_crosstrack_settled_m": None, "scenario": "circle", "seed": 1, "settle_time_s": None,
        "stopped_after_push_s": 0.0, "tracker_gated": 219,
        "collisions_robot_box": 10, "collisions_robot_robot": 0, "robot1_travel_m": 22.301, "robot2_travel_m": 43.939,
        "box_travel_m": 32.604, "plate_work_j": 1682.8, "chassis_work_j": 104.8, "max_crosstrack_captured_m": 1.1399,
        "force_tracking_rms_pushing_n": 9.751, "contact_lost": 0,
    },
}
TIMING = {"wall_s", "realtime_factor", "realtime_factor_cpu"}  # the machine's, not the run's


@pytest.mark.parametrize("name, law, seed", sorted(GOLDEN))
def test_a_seed_s_metrics_are_the_recorded_ones(name, law, seed):
    metrics = run_experiment(builtin(name).with_overrides(seed=seed, controller=law), keep_series=False).metrics
    assert {k: v for k, v in metrics.items() if k not in TIMING} == GOLDEN[(name, law, seed)]
