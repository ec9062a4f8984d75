"""`lab bench experiments`: the thesis's two experiments, headless, over several seeds, for both
control laws in the same run — the thesis law is the baseline the targets are measured against
— plus the headless real-time factor on one core, each run's against the simulated world alone
(physics and devices, a fixed command, no services) measured right after it in its process.

Per experiment and law it reports the mean and the worst over the seeds of the settle time
(experiment 1), the RMS crosstrack after settling (experiment 1) and over the whole run
(experiment 2), and how many runs completed (the path's end reached / a full lap). A run that
never settles counts as the worst. The seeds run in parallel processes (one per core, each
single-threaded, so each run's CPU-time real-time factor is one core's). Default 3 seeds
(about 30 s on 2 cores); `--long` 20 seeds. No per-seed tuning: every run uses the same
parameters (the controller's defaults, or `--set` overrides for all of them). `--noise-free`
runs the same with exact UWB fixes (no noise, outliers, bias or dropouts; the 12 Hz rate and the
hub's latency stay): what a law could do with perfect tags, to tell control from sensing. Each
finished run prints a progress line on stderr ("experiments: 12/80 runs, 1 min 40 s").
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

from ops.bench import progress

# the thesis's published results (Chin 2017, §4.1–4.2) and this project's targets
THESIS = {"line_settle_s": 100.0, "line_rms_settled_m": 0.3, "circle_rms_m": 1.6}
TARGETS = {"line_settle_s": 40.0, "line_rms_settled_m": 0.05, "circle_rms_m": 0.25, "realtime_factor": 50.0,
           "realtime_factor_to_world": 0.5}  # issue 17: the closed loop at least half the world's speed
# UwbParams fields that `--noise-free` zeroes
NOISE_FREE_UWB = {"sigma_m": 0.0, "sigma_z_m": 0.0, "outlier_prob": 0.0, "dropout_prob": 0.0,
                  "burst_rate_hz": 0.0, "bias_sigma_m": 0.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, help="seeds per experiment and law (default 3, --long 20)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: the cores)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="controller parameter for every run")
    p.add_argument("--laws", default="thesis,best", help="comma-separated laws: thesis, best, hybrid (default thesis,best)")
    p.add_argument("--noise-free", action="store_true",
                   help="exact UWB fixes: no noise, outliers, bias or dropouts (control apart from sensing)")


def job_scenario(name: str, law: str, seed: int, sets: dict, noise_free: bool = False):
    """The scenario one benchmark run uses."""
    from dataclasses import replace

    from sim.scenario import builtin

    scenario = builtin(name).with_overrides(seed=seed, controller=law, controller_params=sets)
    if noise_free:
        scenario = replace(scenario, uwb=replace(scenario.uwb, **NOISE_FREE_UWB))
    return scenario


def _one(job: tuple[str, str, int, dict, bool]) -> dict:
    from sim.experiment import run_experiment

    m = run_experiment(job_scenario(*job), keep_series=False).metrics
    out = {k: m[k] for k in ("scenario", "controller", "seed", "settle_time_s", "rms_crosstrack_m",
                             "rms_crosstrack_settled_m", "completed", "realtime_factor_cpu", "max_force_n",
                             "pushing_from_s", "formation_breaks", "reforming_s")}
    # the baseline in the same process, just after: the machine's speed varies between them less
    out["world_only_realtime_factor_cpu"] = _world_only_rtf(15.0)
    return out


def _world_only_rtf(seconds: float = 30.0) -> float:
    """Baseline for the real-time factor, in this process: the simulated lab alone (physics,
    hub, plate firmware, modem, robot-side radio) driven by a fixed command, no filters and
    no controller — what the closed loop adds shows against it."""
    from services.radio.encoders import BasicxEncoder
    from sim.scenario import builtin
    from sim.world import SimWorld

    world = SimWorld(builtin("line"))
    encoders = [BasicxEncoder("robot1", 1), BasicxEncoder("robot2", 2)]
    cpu0 = time.process_time()
    while world.time_s < seconds:
        for enc in encoders:
            world.receive_radio("modem", enc.encode(0.2, 0.0, "drive").data)
        world.advance(0.1)
    return round(seconds / (time.process_time() - cpu0), 1)


def _stats(values: list[float | None], worst_is_max: bool = True) -> tuple[float | None, float | None]:
    """Mean and worst; a None (never settled) makes the worst None and is left out of the mean."""
    real = [v for v in values if v is not None and math.isfinite(v)]
    mean = round(statistics.fmean(real), 4) if real else None
    if len(real) < len(values):
        return mean, None
    worst = (max(real) if worst_is_max else min(real)) if real else None
    return mean, None if worst is None else round(worst, 4)


def run(args: argparse.Namespace) -> dict:
    from ops.scenario_flags import parse_sets

    seeds = args.seeds or (20 if args.long else 3)
    laws = [law.strip() for law in args.laws.split(",") if law.strip()]
    sets = parse_sets(args.set)
    jobs = [(name, law, seed, sets, args.noise_free)
            for name in ("line", "circle") for law in laws for seed in range(1, seeds + 1)]
    started = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_one, job) for job in jobs]
        for done, future in enumerate(as_completed(futures), 1):
            future.result()  # a failed run's error ends the bench, as pool.map's did
            progress("experiments", done, len(jobs), started)
        results = [future.result() for future in futures]  # in job order
    out: dict = {"seeds": seeds, "runs": len(results), "uwb": "noise-free" if args.noise_free else "default"}
    for law in laws:
        line = [r for r in results if r["scenario"] == "line" and r["controller"] == law]
        circle = [r for r in results if r["scenario"] == "circle" and r["controller"] == law]
        for key, rows, field in (("line_settle_s", line, "settle_time_s"),
                                 ("line_rms_settled_m", line, "rms_crosstrack_settled_m"),
                                 ("line_rms_m", line, "rms_crosstrack_m"),
                                 ("circle_rms_m", circle, "rms_crosstrack_m")):
            mean, worst = _stats([r[field] for r in rows])
            out[f"{law}_{key}_mean"] = mean
            out[f"{law}_{key}_worst"] = worst
        out[f"{law}_line_completed"] = f"{sum(r['completed'] for r in line)}/{len(line)}"
        out[f"{law}_circle_completed"] = f"{sum(r['completed'] for r in circle)}/{len(circle)}"
        out[f"{law}_max_force_n"] = max((r["max_force_n"] or 0.0) for r in results if r["controller"] == law)
        # the robots start in formation, so pushing should begin at once: a late start means
        # something (a pose estimate, the formation check) held the controller in approaching
        starts = [r["pushing_from_s"] for r in line + circle]
        out[f"{law}_pushing_from_s_worst"] = None if None in starts else max(starts)
        # time the robots spent re-forming behind the box once the push had begun (the box waits)
        for name, rows in (("line", line), ("circle", circle)):
            out[f"{law}_{name}_reforming_s_mean"], out[f"{law}_{name}_reforming_s_worst"] = _stats([r["reforming_s"] for r in rows])
            out[f"{law}_{name}_formation_breaks"] = sum(r["formation_breaks"] for r in rows)
    out["world_only_realtime_factor_cpu"] = _world_only_rtf()
    rtf = [r["realtime_factor_cpu"] for r in results if r["realtime_factor_cpu"]]
    out["realtime_factor_cpu_mean"] = round(statistics.fmean(rtf), 1) if rtf else None
    out["realtime_factor_cpu_min"] = round(min(rtf), 1) if rtf else None
    # each run's real-time factor against the world alone, measured right after it in its process
    to_world = [r["realtime_factor_cpu"] / r["world_only_realtime_factor_cpu"] for r in results
                if r["realtime_factor_cpu"] and r["world_only_realtime_factor_cpu"]]
    out["realtime_factor_to_world_mean"] = round(statistics.fmean(to_world), 3) if to_world else None
    out["realtime_factor_to_world_min"] = round(min(to_world), 3) if to_world else None
    out.update({f"thesis_published_{k}": v for k, v in THESIS.items()})
    if "best" in laws and not args.noise_free:  # the targets are for the specified sensors
        def le(value, target):
            return value is not None and value <= target

        out["targets_met"] = {
            "line_settle_s": le(out["best_line_settle_s_worst"], TARGETS["line_settle_s"]),
            "line_rms_settled_m": le(out["best_line_rms_settled_m_worst"], TARGETS["line_rms_settled_m"]),
            "circle_rms_m": le(out["best_circle_rms_m_worst"], TARGETS["circle_rms_m"]),
            "realtime_factor": (out["realtime_factor_cpu_min"] or 0) >= TARGETS["realtime_factor"],
            "realtime_factor_to_world": (out["realtime_factor_to_world_mean"] or 0) >= TARGETS["realtime_factor_to_world"],
        }
    out["per_run"] = results if args.json else len(results)
    return out
