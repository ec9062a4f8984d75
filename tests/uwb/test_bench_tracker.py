"""The tracker bench's pushing runs keep the contact geometry the tracker ties by: while a plate
feels force its centre sits on the box's back face (`contact.py`'s residual is zero), the
readings are the firmware's 500 ms averages, a robot that backs off reads nothing while the
gap is open, and the robots move the way a skid-steer robot can (forward, little sideways).
Every run's fixes carry the UWB's wandering bias, the simulator's, and without it are the same."""

from __future__ import annotations

import math

import numpy as np

from ops.bench.tracker import FIX_HZ, PLATE_PERIOD_S, SIM_HZ, UWB, simulate, simulate_pushing
from services.uwb.contact import contact_residual
from services.uwb.tracker import TrackerConfig


def test_the_pushing_runs_keep_the_plates_on_the_back_face_and_read_nothing_off_it():
    run = simulate_pushing(3, 60.0)
    stiffness = TrackerConfig().contact_stiffness_n_m
    readings = {r: [(t, f) for t, robot, f in run.forces if robot == r] for r in ("robot1", "robot2")}
    on_face, apart = [], []
    for robot, series in readings.items():
        assert len(series) in (int(60.0 / PLATE_PERIOD_S) - 1, int(60.0 / PLATE_PERIOD_S))
        for t, force in series[2:]:
            i = int(round((t - 0.04) * SIM_HZ)) - 1  # the reading's last sample
            g = contact_residual(tuple(run.truth["box"][i]), tuple(run.truth[robot][i]), max(force, 0.0), stiffness).g_m
            if force > 5.0:
                on_face.append(abs(g))
            elif force < 0.5:
                apart.append(g)
    # on the face but for the force's change over the 500 ms window (a few newtons: a millimetre
    # or two) — and the few windows a back-off began in, which read force with a gap opening
    assert len(on_face) > 150 and np.mean(np.asarray(on_face) < 0.005) > 0.9
    assert apart and max(apart) < 0.0  # somebody backed off in a minute: the plate behind the face
    for robot in ("robot1", "robot2"):
        pose = run.truth[robot]
        d = np.diff(pose[:, :2], axis=0)
        sideways = -np.sin(pose[:-1, 2]) * d[:, 0] + np.cos(pose[:-1, 2]) * d[:, 1]
        # m/s: the skid of a robot on a turning box (0.08 rad/s at 0.4 m: 0.03), no crabbing
        assert float(np.sqrt(np.mean(np.square(sideways * SIM_HZ)))) < 0.04
        assert math.isfinite(float(pose.sum()))


def test_the_fixes_carry_the_wandering_bias_and_are_the_same_without_it():
    for make in (simulate, simulate_pushing):
        biased, plain = make(3, 60.0), make(3, 60.0, uwb_bias=False)
        assert [f[:2] + f[4:] for f in biased.fixes] == [f[:2] + f[4:] for f in plain.fixes]  # times, tags, outliers
        by_tag: dict[str, list] = {}
        for a, b in zip(biased.fixes, plain.fixes):
            by_tag.setdefault(a[1], []).append((a[2] - b[2], a[3] - b[3]))
        spreads, steps = [], []
        for d in by_tag.values():
            d = np.asarray(d)
            spreads.append(float(np.std(d)))
            steps.append(float(np.std(np.diff(d, axis=0))))
        # σ 0.03 m each tag and axis, and slow: a fix moves it by σ·√(2/(rate·τ)) ≈ 5 mm
        assert 0.015 < np.sqrt(np.mean(np.square(spreads))) < 0.045
        step = UWB.bias_sigma_m * math.sqrt(2.0 / (FIX_HZ * UWB.bias_tau_s))
        assert 0.8 * step < np.mean(steps) < 1.2 * step
