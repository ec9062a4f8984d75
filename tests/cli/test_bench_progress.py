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
    name, law, seed, _sets, _noise_free = job
    return {"scenario": name, "controller": law, "seed": seed, "settle_time_s": 10.0 + seed,
            "rms_crosstrack_m": 0.1, "rms_crosstrack_settled_m": 0.02, "completed": True,
            "realtime_factor_cpu": 80.0, "max_force_n": 50.0, "pushing_from_s": 0.5, "formation_breaks": 0,
            "reforming_s": 0.0, "world_only_realtime_factor_cpu": 100.0}


class _Threads(ThreadPoolExecutor):
    def __init__(self, max_workers=None, mp_context=None):
        super().__init__(max_workers=max_workers)


def test_experiments_bench_prints_a_line_per_run_on_stderr(monkeypatch, capsys):
    monkeypatch.setattr(experiments, "ProcessPoolExecutor", _Threads)
    monkeypatch.setattr(experiments, "_one", _stand_in)
    monkeypatch.setattr(experiments, "_world_only_rtf", lambda seconds=30.0: 100.0)
    args = argparse.Namespace(seeds=3, long=False, laws="thesis,best", set=None, noise_free=False, jobs=2, json=True)
    ops.bench._run("ops.bench.experiments", args)
    out = capsys.readouterr()
    result = json.loads(out.out)  # stdout: one JSON object, nothing else
    assert result["runs"] == 12 and [r["seed"] for r in result["per_run"]][:3] == [1, 2, 3]  # in job order
    assert result["realtime_factor_to_world_mean"] == 0.8  # each run against the world alone in its process
    lines = out.err.splitlines()
    assert len(lines) == 12
    assert all(re.fullmatch(rf"experiments: {i}/12 runs, \d+ s", line) for i, line in enumerate(lines, 1)), lines
