"""analysis.holes against hand-counted answers."""

from __future__ import annotations

import pytest

from analysis.holes import Hole, holes, incomplete_metrics


def test_a_silence_longer_than_three_periods_is_a_hole_and_shorter_is_not():
    t = [i / 10 for i in range(50)] + [4.9 + 0.29]  # 10 Hz, then one 0.29 s after the last (< 0.3 s): no hole
    assert holes("force/robot1", t, 10.0, end_s=5.3) == []
    t = [i / 10 for i in range(50)] + [8.0]  # 3.1 s of nothing
    [hole] = holes("force/robot1", t, 10.0, end_s=8.0)
    assert (hole.start_s, hole.end_s, hole.to_end) == (4.9, 8.0, False) and hole.length_s == pytest.approx(3.1)


def test_a_key_that_never_comes_back_has_a_hole_to_the_end_and_order_does_not_matter():
    t = [0.3, 0.1, 0.2, 0.0]
    [hole] = holes("pose/box", t, 12.0, end_s=10.0)
    assert (hole.start_s, hole.end_s, hole.to_end) == (0.3, 10.0, True)
    assert holes("control/path", [0.0, 50.0], 0.0, end_s=60.0) == []  # no rate, no holes


def test_metrics_over_a_key_with_a_hole_after_the_run_began_are_incomplete():
    before_run = Hole("pose/box", 1.0, 3.0)  # while setting up: no metric uses it
    during = Hole("control/status", 20.0, 25.0)
    out = incomplete_metrics([before_run, during], "pose/box", run_start_s=10.0, lossy_keys=["sim/truth/box"])
    assert set(out) == {"force_tracking_rms_n", "max_force_n"}
    assert out["max_force_n"] == ["control/status: 5.0 s without a message from 20.0 s"]
    truth = incomplete_metrics([], "sim/truth/box", 0.0, lossy_keys=["sim/truth/box"])
    assert set(truth) == {"settle_time_s", "rms_crosstrack_m", "rms_crosstrack_settled_m"}
