"""`lab bench experiments`: the thesis's two experiments and the scenarios beyond them, headless,
over several seeds, for every control law in the same run — the thesis law is the baseline —
with the sensing variants on the line, and the headless real-time factor on one core, each
run's against its simulated world alone (physics and devices given the run's own commands
again, no services) measured right after it in its process — in the default run three times,
the fastest of each kept (one timing on a shared machine can be 10-30 % slow).

The laws table has a row per scenario and law, each figure the mean / the worst over the seeds:
settle time, RMS crosstrack after settling and over the run, the worst crosstrack once the box
was first within the settle band (`max_crosstrack_captured_m`), force tracking while pushing
(desired − measured), contacts lost while pushing, formation breaks and the time re-forming,
each robot's travel and the work done on the box (plates and chassis), approach + engage time
(path given → pushing) and collisions while coming to the box, and how many runs completed (the
path's end reached / a full lap). A run that never settles counts as the worst. The scenarios:
`line` and `circle` (thesis §4.1–4.2), `dogleg`, `scurve` and `fetch` (sim/scenarios/), and
`heavy`, the line with a 17 kg box on a μ 0.5 floor. The sensing table (issue 21) runs the line
with the best law four ways — UWB alone on BasicX links, UWB with the Pioneers' odometry over
ARIA, UWB with the plates' contact, and all three — and reports the settled RMS crosstrack
(truth) and the controller's tracker's robot and box position and heading RMS against the
truth. No per-seed tuning: every run uses the same parameters (the controller's defaults, or
`--set` overrides for all of them; a scenario file's own task settings, fetch's back-off, stay).

Default: one seed of the line with every law, the circle with the best law and the line's
sensing variants (7 runs); `--long` 20 seeds of every scenario, the thesis's experiments with
every law and the others with `--beyond-laws` (default the best law): 260 runs; it prints its
wall time. The runs go to parallel processes, one per core, each single-threaded, so
each run's CPU-time real-time factor is one core's. `--noise-free` runs the same with exact UWB
fixes (no noise, outliers, bias or dropouts; the 12 Hz rate and the hub's latency stay): what a
law could do with perfect tags, to tell control from sensing; no targets then. `--sensing`
runs the laws table on one of the sensing variants instead of the UWB alone on BasicX (the lab's
default). Each finished run prints a progress line on stderr ("experiments: 12/80 runs, 1 min 40 s").

The targets (`targets`, `targets_met`) are issue 20's, met by the best of the laws, issue 21's
for the sensing variants, and issue 17's real-time factor against the world alone.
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

LAWS = ("thesis", "best", "hybrid")
# the scenarios: a built-in or a file of sim/scenarios/ by its name (sim.scenario.resolve), and the flags' overrides
SCENARIOS = {
    "line": ("line", {}),
    "circle": ("circle", {}),
    "dogleg": ("dogleg", {}),
    "scurve": ("scurve", {}),
    "fetch": ("fetch", {}),
    "heavy": ("line", {"mass_kg": 17.0, "mu_floor": 0.5}),
}
THESIS_EXPERIMENTS = ("line", "circle")
# the sensing variants on the line, best law: (radio protocol, odometry fused, plates' contact)
SENSING = {
    "uwb": ("basicx", False, False),  # the laws table's line run with the best law
    "uwb_odometry": ("aria", True, False),
    "uwb_contact": ("basicx", False, True),
    "uwb_contact_odometry": ("aria", True, True),
}
SENSING_LAW = "best"
TIMING_RUNS = 3  # the default bench's timings of a run (`_one`); --long's many seeds are timed once each
# the thesis's published results (Chin 2017, §4.1–4.2)
THESIS = {"line_settle_s": 100.0, "line_rms_settled_m": 0.3, "circle_rms_m": 1.6}
# UwbParams fields that `--noise-free` zeroes
NOISE_FREE_UWB = {"sigma_m": 0.0, "sigma_z_m": 0.0, "outlier_prob": 0.0, "dropout_prob": 0.0,
                  "burst_rate_hz": 0.0, "bias_sigma_m": 0.0}
# the figures each run sends back (run_experiment's metrics of the same names)
RUN_FIELDS = ("scenario", "controller", "seed", "settle_time_s", "rms_crosstrack_m", "rms_crosstrack_settled_m",
              "completed", "realtime_factor_cpu", "max_force_n", "pushing_from_s", "formation_breaks", "reforming_s",
              "robot1_travel_m", "robot2_travel_m", "box_travel_m", "plate_work_j", "chassis_work_j",
              "max_crosstrack_captured_m", "force_tracking_rms_pushing_n", "contact_lost", "collisions_robot_box",
              "collisions_robot_robot")
ESTIMATE_FIELDS = ("estimate_robot_pos_rms_m", "estimate_robot_heading_rms_deg", "estimate_box_pos_rms_m",
                   "estimate_box_heading_rms_deg")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int,
                   help="seeds per scenario and law (default 1 and the circle with the best law alone; --long 20)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: the cores)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="controller parameter for every run")
    p.add_argument("--laws", default=",".join(LAWS), help="laws on the line and the circle (default thesis,best,hybrid)")
    p.add_argument("--beyond-laws", default=SENSING_LAW,
                   help="laws on dogleg, scurve, fetch and heavy (--long; default best)")
    p.add_argument("--scenarios", help=f"comma-separated, of {', '.join(SCENARIOS)} (default line,circle; --long all)")
    p.add_argument("--noise-free", action="store_true",
                   help="exact UWB fixes: no noise, outliers, bias or dropouts (control apart from sensing)")
    p.add_argument("--sensing", choices=SENSING, default="uwb",
                   help="the laws table's sensing (default uwb: the UWB alone on BasicX, the lab's default)")


def job_scenario(name: str, law: str, seed: int, sets: dict, noise_free: bool = False):
    """The scenario one benchmark run uses (``name`` one of SCENARIOS)."""
    from dataclasses import replace

    from sim.scenario import resolve

    spec, overrides = SCENARIOS[name]
    scenario = resolve(spec).with_overrides(seed=seed, controller=law, controller_params=sets, **overrides)
    if name != spec:
        scenario = replace(scenario, name=name)
    if noise_free:
        scenario = replace(scenario, uwb=replace(scenario.uwb, **NOISE_FREE_UWB))
    return scenario


def _one(job: tuple[str, str, int, dict, bool, str, int]) -> dict:
    """One run, timed ``timings`` times (0: a run the real-time factor leaves out), each timing
    followed by its world's replay alone (the factor's baseline); the fastest of each is kept,
    as a shared machine's stolen time makes a single timing 10-30 % slow."""
    from sim.experiment import run_experiment

    name, law, seed, sets, noise_free, sensing, timings = job
    radio, odometry, contact = SENSING[sensing]
    in_sensing_table = name == "line" and law == SENSING_LAW
    scenario = job_scenario(name, law, seed, sets, noise_free)
    runs = [run_experiment(scenario, keep_series=False, radio_protocol=radio, use_odometry=odometry,
                           use_contact=contact, pose_errors=in_sensing_table, world_alone=timings > 0).metrics
            for _ in range(max(timings, 1))]
    m = runs[0]
    out = {k: m[k] for k in RUN_FIELDS} | {"scenario": name, "sensing": sensing}
    out.update({k: m[k] for k in ESTIMATE_FIELDS if in_sensing_table})
    if timings:
        out["realtime_factor_cpu"] = max(r["realtime_factor_cpu"] for r in runs)
        out["world_alone_realtime_factor_cpu"] = max(r["world_alone_realtime_factor_cpu"] for r in runs)
    return out


def _fixed_command_rtf(seconds: float = 30.0) -> float:
    """The machine's speed, for comparing sessions: the line's world alone (physics, hub, plate
    firmware, modem, robot-side radio) driven straight on by a fixed command, no services."""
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


def _cell(values: list[float | None], digits: int = 3) -> str:
    """"mean / worst" for a table; "—" for a worst that never happened (never settled)."""
    mean, worst = _stats(values)
    if mean is None and worst is None:
        return "—"
    return f"{'—' if mean is None else round(mean, digits)} / {'—' if worst is None else round(worst, digits)}"


def _names(text: str | None, known: tuple[str, ...] | dict, what: str) -> list[str]:
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        from ops import CommandError

        raise CommandError(f"--{what}: unknown {', '.join(unknown)}; known: {', '.join(known)}")
    return names


def plan(args: argparse.Namespace) -> list[tuple[str, str, int, dict, bool, str, int]]:
    """The runs, longest first (the circle's 150 s), so the pool's last runs are short ones; the
    thesis experiments' runs of the laws table are timed (`_one`)."""
    from ops.scenario_flags import parse_sets

    seeds = args.seeds or (20 if args.long else 1)
    laws = _names(args.laws, LAWS, "laws")
    beyond = _names(args.beyond_laws, LAWS, "beyond-laws")
    default = ["line", "circle", *([n for n in SCENARIOS if n not in THESIS_EXPERIMENTS] if args.long else [])]
    scenarios = _names(args.scenarios, SCENARIOS, "scenarios") if args.scenarios else default
    sets = parse_sets(args.set)
    runs = []
    for name in sorted(scenarios, key=lambda n: n != "circle"):
        if name in THESIS_EXPERIMENTS:
            # the default run keeps under 30 s: the circle with the best law alone
            name_laws = laws if args.long or args.seeds or name == "line" else [law for law in laws if law == SENSING_LAW]
        else:
            name_laws = beyond
        timings = (TIMING_RUNS if seeds == 1 else 1) if name in THESIS_EXPERIMENTS else 0
        runs += [(name, law, seed, sets, args.noise_free, args.sensing, timings)
                 for law in name_laws for seed in range(1, seeds + 1)]
    if "line" in scenarios and SENSING_LAW in laws:
        runs += [("line", SENSING_LAW, seed, sets, args.noise_free, sensing, 0)
                 for sensing in SENSING if sensing != args.sensing for seed in range(1, seeds + 1)]
    return runs


def run(args: argparse.Namespace) -> dict:
    jobs = plan(args)
    started = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_one, job) for job in jobs]
        for done, future in enumerate(as_completed(futures), 1):
            future.result()  # a failed run's error ends the bench, as pool.map's did
            progress("experiments", done, len(jobs), started)
        results = [future.result() for future in futures]  # in job order
    seeds = max(job[2] for job in jobs)
    out: dict = {"seeds": seeds, "runs": len(results), "uwb": "noise-free" if args.noise_free else "default",
                 "laws_sensing": args.sensing, "wall_s": round(time.monotonic() - started, 1)}
    table = [r for r in results if r["sensing"] == args.sensing]  # the laws table's (not the line's other variants)
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in table:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    order = sorted(groups, key=lambda key: (list(SCENARIOS).index(key[0]), LAWS.index(key[1])))
    out["laws"] = [_law_row(name, law, groups[(name, law)]) for name, law in order]
    out.update(_flat(groups))
    sensing = [r for r in results if r["scenario"] == "line" and r["controller"] == SENSING_LAW]
    out["sensing"] = [_sensing_row(variant, [r for r in sensing if r["sensing"] == variant])
                      for variant in SENSING if any(r["sensing"] == variant for r in sensing)]
    out.update(_realtime(results))
    out.update({f"thesis_published_{k}": v for k, v in THESIS.items()})
    if not args.noise_free:  # the targets are for the specified sensors
        out["targets"] = targets(groups, out["sensing"], out)
        out["targets_met"] = {t["target"]: t["met"] for t in out["targets"]}
    out["per_run"] = results if args.json else len(results)
    return out


def _law_row(name: str, law: str, rows: list[dict]) -> dict:
    """One scenario and law: each figure "mean / worst" over the seeds, counts summed."""
    def col(field: str) -> list:
        return [r[field] for r in rows]

    travel = [max(r["robot1_travel_m"], r["robot2_travel_m"]) for r in rows]
    work = [r["plate_work_j"] + r["chassis_work_j"] for r in rows]
    return {
        "scenario": name, "law": law, "completed": f"{sum(r['completed'] for r in rows)}/{len(rows)}",
        "settle_s": _cell(col("settle_time_s"), 1), "rms_settled_m": _cell(col("rms_crosstrack_settled_m")),
        "rms_m": _cell(col("rms_crosstrack_m")), "max_captured_m": _cell(col("max_crosstrack_captured_m")),
        "force_rms_pushing_n": _cell(col("force_tracking_rms_pushing_n"), 1),
        "contact_lost": sum(col("contact_lost")), "breaks": sum(col("formation_breaks")),
        "reforming_s": _cell(col("reforming_s"), 1), "approach_s": _cell(col("pushing_from_s"), 1),
        "collisions": sum(r["collisions_robot_box"] + r["collisions_robot_robot"] for r in rows),
        "robot_travel_m": _cell(travel, 1), "work_j": _cell(work, 0),
    }


def _flat(groups: dict[tuple[str, str], list[dict]]) -> dict:
    """The figures the targets read, as numbers: ``LAW_SCENARIO_FIGURE_mean`` / ``_worst``."""
    out: dict = {}
    for (name, law), rows in groups.items():
        for key, field in (("settle_s", "settle_time_s"), ("rms_settled_m", "rms_crosstrack_settled_m"),
                           ("rms_m", "rms_crosstrack_m"), ("max_captured_m", "max_crosstrack_captured_m"),
                           ("force_rms_pushing_n", "force_tracking_rms_pushing_n"), ("reforming_s", "reforming_s"),
                           ("approach_s", "pushing_from_s")):
            out[f"{law}_{name}_{key}_mean"], out[f"{law}_{name}_{key}_worst"] = _stats([r[field] for r in rows])
        out[f"{law}_{name}_completed"] = f"{sum(r['completed'] for r in rows)}/{len(rows)}"
        out[f"{law}_{name}_formation_breaks"] = sum(r["formation_breaks"] for r in rows)
        out[f"{law}_{name}_contact_lost"] = sum(r["contact_lost"] for r in rows)
        out[f"{law}_{name}_collisions"] = sum(r["collisions_robot_box"] + r["collisions_robot_robot"] for r in rows)
        out[f"{law}_{name}_max_force_n"] = max((r["max_force_n"] or 0.0) for r in rows)
    return out


def _pooled(values: list[float]) -> float | None:
    """The RMS over every run's samples, each run's RMS weighted alike."""
    real = [v for v in values if v is not None and math.isfinite(v)]
    return round(math.sqrt(statistics.fmean(v * v for v in real)), 4) if real else None


def _sensing_row(variant: str, rows: list[dict]) -> dict:
    radio, odometry, contact = SENSING[variant]
    mean, worst = _stats([r["rms_crosstrack_settled_m"] for r in rows])
    return {
        "sensing": variant, "radio": radio, "odometry": odometry, "contact": contact, "runs": len(rows),
        "rms_settled_m_mean": mean, "rms_settled_m_worst": worst,
        **{f"{k.removeprefix('estimate_')}": _pooled([r[k] for r in rows]) for k in ESTIMATE_FIELDS},
    }


def _realtime(results: list[dict]) -> dict:
    out: dict = {"fixed_command_realtime_factor_cpu": _fixed_command_rtf()}
    rtf = [r["realtime_factor_cpu"] for r in results if r["realtime_factor_cpu"]]
    out["realtime_factor_cpu_mean"] = round(statistics.fmean(rtf), 1) if rtf else None
    out["realtime_factor_cpu_min"] = round(min(rtf), 1) if rtf else None
    # each thesis run's real-time factor against its own world's alone, run right after it in its process
    to_world = [r["realtime_factor_cpu"] / r["world_alone_realtime_factor_cpu"] for r in results
                if r["realtime_factor_cpu"] and r.get("world_alone_realtime_factor_cpu")]
    out["realtime_factor_to_world_mean"] = round(statistics.fmean(to_world), 3) if to_world else None
    out["realtime_factor_to_world_min"] = round(min(to_world), 3) if to_world else None
    return out


def _at_most(limit: float):
    return lambda value: value is not None and value <= limit


# issue 20's table, each met by the best of the laws: (target, scenario, figure, "mean"/"worst"/"sum", goal)
LAW_TARGETS = (
    ("circle_reforming_s", "circle", "reforming_s", "worst", 2.0),
    ("circle_formation_breaks_per_20_runs", "circle", "formation_breaks", "per_20", 4.0),
    ("circle_rms_m_mean", "circle", "rms_m", "mean", 0.06),
    ("circle_rms_m_worst", "circle", "rms_m", "worst", 0.10),
    ("line_settle_s", "line", "settle_s", "worst", 15.0),
    ("line_rms_settled_m", "line", "rms_settled_m", "worst", 0.05),
    ("line_force_rms_pushing_n", "line", "force_rms_pushing_n", "worst", 3.0),
    ("circle_force_rms_pushing_n", "circle", "force_rms_pushing_n", "worst", 3.0),
    ("line_contact_lost", "line", "contact_lost", "sum", 0.0),
    ("circle_contact_lost", "circle", "contact_lost", "sum", 0.0),
    ("dogleg_max_captured_m", "dogleg", "max_captured_m", "worst", 0.5),
    ("scurve_max_captured_m", "scurve", "max_captured_m", "worst", 0.5),
    ("fetch_approach_s", "fetch", "approach_s", "worst", 30.0),
    ("fetch_collisions", "fetch", "collisions", "sum", 0.0),
)
# issue 21's: the line's with odometry (the better of the two variants that have it; BasicX's
# reported beside them), the poses' with everything fused
ODOMETRY = ("uwb_odometry", "uwb_contact_odometry")
FUSED = ("uwb_contact_odometry",)
SENSING_TARGETS = (
    ("line_rms_settled_m_mean_odometry", ODOMETRY, "rms_settled_m_mean", 0.05),
    ("line_rms_settled_m_worst_odometry", ODOMETRY, "rms_settled_m_worst", 0.06),
    ("robot_pos_rms_m", FUSED, "robot_pos_rms_m", 0.02),
    ("robot_heading_rms_deg", FUSED, "robot_heading_rms_deg", 1.5),
    ("box_pos_rms_m", FUSED, "box_pos_rms_m", 0.035),
    ("box_heading_rms_deg", FUSED, "box_heading_rms_deg", 0.8),
)
# issue 17: the headless run against its world alone. The factor itself is the machine's (issue
# 5's ≥ 50× held on one machine and not on a 2x slower one): it is shown beside the machine's own
# reference, fixed_command_realtime_factor_cpu, and is no target.
REALTIME_TO_WORLD_TARGET = 0.5


def targets(groups: dict[tuple[str, str], list[dict]], sensing: list[dict], out: dict) -> list[dict]:
    """Each target with the law (or sensing variant) that comes nearest, its figure, and met;
    a target whose runs were not in this bench is not listed."""
    rows = []
    for target, name, figure, how, goal in LAW_TARGETS:
        candidates = []
        for (scenario, law), runs in groups.items():
            if scenario != name:
                continue
            if how in ("sum", "per_20"):
                total = out[f"{law}_{name}_{figure}"]
                value = round(total * 20 / len(runs), 2) if how == "per_20" else total
            else:
                value = out[f"{law}_{name}_{figure}_{how}"]
            candidates.append((math.inf if value is None else value, law, value))
        if candidates:
            _key, law, value = min(candidates)
            rows.append({"target": target, "goal": f"≤ {goal:g}", "by": law, "value": value,
                         "met": _at_most(goal)(value)})
    heavy = [(sum(r["completed"] for r in runs) / len(runs), law, f"{sum(r['completed'] for r in runs)}/{len(runs)}")
             for (scenario, law), runs in groups.items() if scenario == "heavy"]
    if heavy:
        share, law, value = max(heavy)
        rows.append({"target": "heavy_completed", "goal": "all", "by": law, "value": value, "met": share == 1.0})
    for target, variants, figure, goal in SENSING_TARGETS:
        candidates = [(math.inf if row[figure] is None else row[figure], row["sensing"], row[figure])
                      for row in sensing if row["sensing"] in variants]
        if candidates:
            _key, variant, value = min(candidates)
            rows.append({"target": target, "goal": f"≤ {goal:g}", "by": variant, "value": value,
                         "met": _at_most(goal)(value)})
    to_world = out["realtime_factor_to_world_mean"]
    rows.append({"target": "realtime_factor_to_world", "goal": f"≥ {REALTIME_TO_WORLD_TARGET:g}", "by": "mean",
                 "value": to_world, "met": (to_world or 0) >= REALTIME_TO_WORLD_TARGET})
    return rows
