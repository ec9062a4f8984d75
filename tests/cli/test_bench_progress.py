"""`lab bench experiments` says how far it is on stderr, one line per finished run, and keeps
stdout for the figures. The runs themselves are stand-ins here: no benchmark runs."""

from __future__ import annotations

import argparse
import json
import re
import time
from concurrent.futures import ThreadPoolExecutor

import ops.bench
import ops.bench.experiments as experiments
from ops.bench import progress


def test_progress_line(capsys):
    progress("experiments", 12, 80, time.monotonic() - 100.4)
    progress("experiments", 1, 80, time.monotonic() - 5)
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err.splitlines() == ["experiments: 12/80 runs, 1 min 40 s", "experiments: 1/80 runs, 5 s"]


def _stand_in(job):
    name, law, seed, _sets, _noise_free, sensing, _timings = job
    run = {field: 0 for field in experiments.RUN_FIELDS}
    run.update({"scenario": name, "controller": law, "seed": seed, "sensing": sensing, "settle_time_s": 10.0 + seed,
                "rms_crosstrack_m": 0.1, "rms_crosstrack_settled_m": 0.02, "completed": True,
                "realtime_factor_cpu": 80.0, "max_force_n": 50.0, "pushing_from_s": 0.5,
                "world_alone_realtime_factor_cpu": 100.0})
    return run | {field: 0.01 for field in experiments.ESTIMATE_FIELDS}


class _Threads(ThreadPoolExecutor):
    def __init__(self, max_workers=None, mp_context=None):
        super().__init__(max_workers=max_workers)


def test_experiments_bench_prints_a_line_per_run_on_stderr(monkeypatch, capsys):
    monkeypatch.setattr(experiments, "ProcessPoolExecutor", _Threads)
    monkeypatch.setattr(experiments, "_one", _stand_in)
    monkeypatch.setattr(experiments, "_fixed_command_rtf", lambda seconds=30.0: 100.0)
    args = argparse.Namespace(seeds=3, long=False, laws="thesis,best", beyond_laws="best", scenarios="line,circle,dogleg",
                              set=None, noise_free=False, sensing="uwb", jobs=2, json=True)
    ops.bench._run("ops.bench.experiments", args)
    out = capsys.readouterr()
    result = json.loads(out.out)  # stdout: one JSON object, nothing else
    # line and circle with both laws, the dog-leg with the best, and the line's three other sensing
    # variants with the best; every scenario in the laws table, the variants only in the sensing one
    assert result["runs"] == 24 and [r["seed"] for r in result["per_run"]][:3] == [1, 2, 3]  # in job order
    assert [(r["scenario"], r["law"]) for r in result["laws"]] == [
        ("line", "thesis"), ("line", "best"), ("circle", "thesis"), ("circle", "best"), ("dogleg", "best")]
    assert {r["sensing"]: r["runs"] for r in result["sensing"]} == {
        "uwb": 3, "uwb_odometry": 3, "uwb_contact": 3, "uwb_contact_odometry": 3}
    assert result["realtime_factor_to_world_mean"] == 0.8  # each run against the world alone in its process
    lines = out.err.splitlines()
    assert len(lines) == 24
    assert all(re.fullmatch(rf"experiments: {i}/24 runs, \d+ s", line) for i, line in enumerate(lines, 1)), lines


def _args(**changes):
    args = dict(seeds=None, long=False, laws="thesis,best,hybrid", beyond_laws="best", scenarios=None, set=None,
                noise_free=False, sensing="uwb")
    return argparse.Namespace(**(args | changes))


def test_the_default_run_is_small_and_the_long_one_has_every_scenario_and_sensing_variant():
    default = experiments.plan(_args())
    assert sorted((n, law, s) for n, law, _seed, _sets, _nf, s, _timings in default) == sorted(
        [("circle", "best", "uwb")] + [("line", law, "uwb") for law in ("thesis", "best", "hybrid")]
        + [("line", "best", s) for s in ("uwb_odometry", "uwb_contact", "uwb_contact_odometry")])
    assert default[0][0] == "circle"  # the longest first
    long = experiments.plan(_args(long=True))
    assert len(long) == 20 * (3 + 3 + 4 + 3)
    assert {(n, law) for n, law, *_ in long if n not in ("line", "circle")} == {
        (n, "best") for n in ("dogleg", "scurve", "fetch", "heavy")}
    # the thesis experiments' laws-table runs are timed: three times in the small run, once each
    # over --long's 20 seeds; the sensing variants and the other scenarios not at all
    def timings(runs):
        return {(n in ("line", "circle") and s == "uwb", t) for n, _law, _seed, _sets, _nf, s, t in runs}
    assert timings(default) == {(True, experiments.TIMING_RUNS), (False, 0)}
    assert timings(long) == {(True, 1), (False, 0)}
    heavy = experiments.job_scenario("heavy", "best", 4, {})
    assert (heavy.name, heavy.physics.box.mass_kg, heavy.physics.box.mu_floor, heavy.seed) == ("heavy", 17.0, 0.5, 4)
    assert experiments.job_scenario("fetch", "hybrid", 1, {}).robots_start == "random"


def test_sensing_runs_the_laws_table_on_a_variant_and_the_line_compares_the_others():
    runs = experiments.plan(_args(sensing="uwb_contact_odometry"))
    table = [(n, law, s) for n, law, _seed, _sets, _nf, s, timings in runs if timings]
    assert {s for _n, _law, s in table} == {"uwb_contact_odometry"} and ("circle", "best", "uwb_contact_odometry") in table
    others = sorted(s for n, law, _seed, _sets, _nf, s, timings in runs if not timings)
    assert others == ["uwb", "uwb_contact", "uwb_odometry"]


def _runs(name, law, n, **fields):
    base = {f: 0 for f in experiments.RUN_FIELDS} | {"scenario": name, "controller": law, "completed": True}
    return [base | fields for _ in range(n)]


def test_a_target_is_met_by_the_best_of_the_laws_and_says_no_when_none_meets_it():
    groups = {
        ("circle", "best"): _runs("circle", "best", 20, reforming_s=30.0, formation_breaks=3, rms_crosstrack_m=0.08),
        ("circle", "hybrid"): _runs("circle", "hybrid", 20, reforming_s=1.5, formation_breaks=0, rms_crosstrack_m=0.12),
        ("heavy", "best"): _runs("heavy", "best", 19) + _runs("heavy", "best", 1, completed=False),
    }
    out = experiments._flat(groups) | {"realtime_factor_cpu_min": 60.0, "realtime_factor_to_world_mean": 0.45}
    def variant(name, rms_worst, box_pos):
        return {"sensing": name, "rms_settled_m_mean": 0.04, "rms_settled_m_worst": rms_worst, "robot_pos_rms_m": 0.03,
                "robot_heading_rms_deg": 1.0, "box_pos_rms_m": box_pos, "box_heading_rms_deg": 0.5}

    sensing = [variant("uwb", 0.01, 0.01), variant("uwb_odometry", 0.055, 0.06),
               variant("uwb_contact_odometry", 0.07, 0.03)]
    rows = {row["target"]: row for row in experiments.targets(groups, sensing, out)}
    # the line's with odometry: the better variant that has it (BasicX's better figure is not it)
    assert rows["line_rms_settled_m_worst_odometry"] == {
        "target": "line_rms_settled_m_worst_odometry", "goal": "≤ 0.06", "by": "uwb_odometry", "value": 0.055,
        "met": True}
    assert rows["box_pos_rms_m"]["by"] == "uwb_contact_odometry" and rows["box_pos_rms_m"]["met"]
    assert not rows["robot_pos_rms_m"]["met"]  # 0.03 > 0.02
    assert rows["circle_reforming_s"] == {"target": "circle_reforming_s", "goal": "≤ 2", "by": "hybrid",
                                          "value": 1.5, "met": True}
    assert rows["circle_formation_breaks_per_20_runs"]["value"] == 0 and rows["circle_formation_breaks_per_20_runs"]["met"]
    assert rows["circle_rms_m_mean"]["by"] == "best" and not rows["circle_rms_m_mean"]["met"]  # 0.08 > 0.06
    assert rows["heavy_completed"]["value"] == "19/20" and not rows["heavy_completed"]["met"]
    assert not rows["realtime_factor_to_world"]["met"] and "realtime_factor" not in rows  # the machine's, no target
    assert "line_settle_s" not in rows and "fetch_approach_s" not in rows  # not run: not listed
