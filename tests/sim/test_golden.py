"""A headless run's metrics, for a seed, are the ones recorded from the code before it was made
faster (issue 17: the tag filter on floats, the loop's own costs): a change meant to speed
things up must not move a single figure. Recorded on 2026-12-17 from commit b1f9336; a change
that means to alter the run records them anew, saying why in its commit. The travel, work,
contact and collision figures were added on 2026-12-17 from the same runs (reading them moved
none of the others). The best law's line was recorded anew on 2026-12-17 after its contact
points began to move along the box (services/controller, `contact_points`), and again after it
began to push faster far from the path (`v_capture_m_s`). `contact_lost` was recorded anew on
2026-12-18 once a plate that had not yet reached the box (at the start, after a re-forming) no
longer counted as one that lost it: none of these runs' plates loses the box once on it. Both
were recorded anew on 2026-12-18 once the radio's pacer kept a robot's place in the queue when its
waiting frame was replaced (services/radio/pacer.py): the robot commanded second no longer waits
behind the other's newer frame; and again on 2026-12-18 once the tracker's robots changed v and ω
no faster than their firmware's ramps (services/uwb/tracker.py, `robot_rot_accel_rad_s2`)."""

from __future__ import annotations

import pytest

from sim.experiment import run_experiment
from sim.scenario import builtin

GOLDEN = {
    ("line", "best", 1): {
        "completed": True, "controller": "best", "done_at_s": 52.2, "duration_s": 53.208, "final_mode": "done",
        "final_reason": "the box passed the end of the path", "force_tracking_rms_n": 10.4631, "formation_breaks": 0,
        "geofence_stop_s": None, "laps": None, "left_workspace": False, "max_force_n": 36.16,
        "max_force_true_n": 54.53, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 0.0, "rms_crosstrack_m": 0.844, "rms_crosstrack_measured_m": 0.837,
        "rms_crosstrack_settled_m": 0.0628, "scenario": "line", "seed": 1, "settle_time_s": 14.1,
        "stopped_after_push_s": 0.0, "tracker_gated": 78,
        "collisions_robot_box": 0, "collisions_robot_robot": 0, "robot1_travel_m": 11.506, "robot2_travel_m": 11.675,
        "box_travel_m": 11.599, "plate_work_j": 608.0, "chassis_work_j": 27.5, "max_crosstrack_captured_m": 0.293,
        "force_tracking_rms_pushing_n": 9.888, "contact_lost": 0,
    },
    ("circle", "thesis", 1): {
        "completed": True, "controller": "thesis", "done_at_s": None, "duration_s": 150.0, "final_mode": "pushing",
        "final_reason": "pushing around the circle", "force_tracking_rms_n": 12.8563, "formation_breaks": 3,
        "geofence_stop_s": None, "laps": 1.652, "left_workspace": False, "max_force_n": 37.09,
        "max_force_true_n": 58.75, "outside_workspace_max_m": 0.0, "pushing_from_s": 0.0, "radio_rejected": 0,
        "reforming_s": 22.4, "rms_crosstrack_m": 0.6167, "rms_crosstrack_measured_m": 0.6242,
        "rms_crosstrack_settled_m": None, "scenario": "circle", "seed": 1, "settle_time_s": None,
        "stopped_after_push_s": 0.0, "tracker_gated": 219,
        "collisions_robot_box": 11, "collisions_robot_robot": 0, "robot1_travel_m": 21.804, "robot2_travel_m": 42.943,
        "box_travel_m": 31.968, "plate_work_j": 1639.7, "chassis_work_j": 114.0, "max_crosstrack_captured_m": 1.1429,
        "force_tracking_rms_pushing_n": 9.988, "contact_lost": 0,
    },
}
TIMING = {"wall_s", "realtime_factor", "realtime_factor_cpu"}  # the machine's, not the run's


@pytest.mark.parametrize("name, law, seed", sorted(GOLDEN))
def test_a_seed_s_metrics_are_the_recorded_ones(name, law, seed):
    metrics = run_experiment(builtin(name).with_overrides(seed=seed, controller=law), keep_series=False).metrics
    assert {k: v for k, v in metrics.items() if k not in TIMING} == GOLDEN[(name, law, seed)]
