"""The controller closing the loop on the simulator's physics (sim.physics, pymunk) through the
benchmark's harness: truth poses at 12 Hz, plate forces averaged over 500 ms and delivered every
500 ms as the plates do. Loose
behavioural checks — the experiment runner measures the real figures against their targets:
experiment 1 turns toward the line with robot 1 pushing harder and settles; on the 2.5 m circle
the best law beats the thesis law."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.metrics import rms, settle_time
from ops.bench.control import EXPERIMENT_1, EXPERIMENT_2, closed_loop
from sim.physics import BodyPose

CONTROL_HZ = 12.0


@pytest.mark.parametrize("law", ["thesis", "best", "hybrid"])
def test_experiment_one_turns_toward_the_line_robot_one_pushing_harder(law):
    t, e, outs, _ = closed_loop(law, *EXPERIMENT_1, 12.0)
    assert all(o.mode == "pushing" for o in outs[1:])
    early = outs[int(2 * CONTROL_HZ):int(6 * CONTROL_HZ)]
    assert np.mean([o.force_desired_n[0] - o.force_desired_n[1] for o in early]) > 5.0
    assert np.mean([o.robot1.v_m_s - o.robot2.v_m_s for o in early]) > 0.02
    assert math.radians(10) < outs[-1].measured.theta < math.radians(80)  # turned left, toward the line
    assert e[-1] > e[0] + 0.3  # closer to the line


@pytest.mark.parametrize("law", ["best", "hybrid"])
def test_experiment_one_settles_within_40_s(law):
    t, e, outs, _ = closed_loop(law, *EXPERIMENT_1, 45.0)
    settle = settle_time(t, e)
    assert settle is not None and settle <= 40.0
    assert rms(e[t >= settle]) < 0.15


@pytest.mark.parametrize("law", ["best", "hybrid"])
def test_on_the_circle_the_law_beats_the_thesis_law(law):
    # the 2.5 m circle, clockwise, the box starting on it heading along it
    _, e_thesis, _, _ = closed_loop("thesis", *EXPERIMENT_2, 40.0)
    _, e_best, outs, _ = closed_loop(law, *EXPERIMENT_2, 40.0)
    assert rms(e_best) < 0.25  # the experiment's target; the thesis measured 1.6 m
    assert rms(e_best) < 0.5 * rms(e_thesis)
    assert outs[-1].curvature_1_m == pytest.approx(-0.4)


def test_robots_out_of_formation_line_up_close_in_and_start_pushing():
    path, box = EXPERIMENT_1
    robots = {"robot1": BodyPose(-6.5, -8.9, 0.6), "robot2": BodyPose(-6.2, -6.0, -0.4)}  # askew, 1-1.5 m off
    t, e, outs, _ = closed_loop("best", path, box, 40.0, robots=robots)
    modes = [o.mode for o in outs]
    assert modes[1] == "approaching" and "pushing" in modes
    first_push = t[modes.index("pushing")]
    assert first_push < 25.0
    assert any("lining up" in o.reason for o in outs) and any("closing in" in o.reason for o in outs)
    # never spinning in place: bounded turn rates, and the box waited for them
    assert max(abs(o.robot1.omega_rad_s) for o in outs) <= 1.2 + 1e-9
    assert e[-1] > e[0]  # then it pushed toward the line
