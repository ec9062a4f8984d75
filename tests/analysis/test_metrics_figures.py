"""analysis.metrics against hand-computed answers; analysis.figures writes real PNGs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import figures
from analysis.metrics import rms, run_metrics, settle_time


def test_rms_closed_form_and_ignores_nan():
    assert rms([3.0, -4.0]) == pytest.approx(math.sqrt(12.5))
    assert rms([1.0, float("nan"), -1.0]) == pytest.approx(1.0)
    assert math.isnan(rms([]))


def test_settle_time_is_the_start_of_the_final_stay_in_the_band():
    t = np.arange(10.0)
    e = np.array([-2.5, -1.0, -0.2, 0.4, 0.1, -0.29, 0.0, 0.05, -0.1, 0.2])
    assert settle_time(t, e) == 4.0  # touched the band at t=2, left at t=3, in for good from t=4
    assert settle_time(t, np.zeros(10)) == 0.0
    assert settle_time(t, np.r_[np.zeros(9), 0.5]) is None  # ends outside
    assert settle_time(t, np.r_[np.zeros(5), np.nan, np.zeros(4)]) == 6.0  # a gap counts as outside
    with pytest.raises(ValueError):
        settle_time(t, e[:5])


def test_run_metrics():
    t = np.arange(0.0, 10.0, 1.0)
    e = np.array([-2.0, -1.0, -0.5, 0.1, -0.1, 0.1, -0.1, 0.1, -0.1, 0.1])
    fd = np.full((10, 2), 60.0)
    fm = fd + np.array([[3.0, -4.0]] * 10)
    fm[2, 0] = 200.0
    m = run_metrics(t, e, crosstrack_measured_m=e + 0.2, force_desired_n=fd, force_measured_n=fm)
    assert m["settle_time_s"] == 3.0
    assert m["rms_crosstrack_settled_m"] == pytest.approx(0.1)
    assert m["rms_crosstrack_m"] == pytest.approx(rms(e), abs=1e-4)
    assert m["max_force_n"] == 200.0
    assert m["force_tracking_rms_n"] > 3.5
    never = run_metrics(t, np.full(10, 1.0))
    assert never["settle_time_s"] is None and never["rms_crosstrack_settled_m"] is None


def test_figures_write_pngs(tmp_path):
    n = 50
    s = np.linspace(0, 1, n)
    box = np.c_[-6 + 12 * s, -7.5 + 2.5 * s]
    path = np.array([[-6.0, -5.0], [6.0, -5.0]])
    outs = [
        figures.overhead_figure(path, box, box + [0, -1.0], box + [0, 1.0], tmp_path / "o.png", "exp 1"),
        figures.overhead_figure([path, path + 1], box, box, box, tmp_path / "o2.png"),
        figures.crosstrack_figure(s * 100, box[:, 1] + 5, tmp_path / "c.png"),
        figures.force_figure(s * 100, np.full((n, 2), 55.0), np.random.default_rng(1).normal(55, 5, (n, 2)), tmp_path / "f.png"),
    ]
    for png in outs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    with pytest.raises(ValueError):
        figures.force_figure(s, np.zeros((n, 3)), np.zeros((n, 2)), tmp_path / "bad.png")
