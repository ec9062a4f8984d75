"""`lab bench sim_live`: the same experiment live through the bus (`lab up --sim`: router, sim,
uwb, force, controller, radio as separate processes, devices on loopback TCP) and headless in
one process (`lab experiment`), in the same run, compared. Target: the live run's metrics within
20 % of the in-process ones.

Default: the first 18 s of experiment 1 (the approach to the line, where most of the crosstrack
is; the benchmark stays within 30 s), seed 1, best law; `--long` runs the whole of experiment 1. The two runs share the seed but
not the noise draw at each instant (the live simulator starts before the path is put), so some
difference is the noise itself: headless, the same seed with the path given 2, 5 or 8 s after
the sensors came up settles in 16.4, 15.0 and 15.7 s. The target is on the RMS crosstrack over
the run; settle time, settled RMS and the time until the push began (a fetch's approach and
engage) are shown beside it. `--scenario all` compares every scenario file in sim/scenarios/, each
run whole (about ten minutes); `--radio-protocol aria` runs both on the Pioneers' own links, with
their odometry; `--contact` ties the box to the plates in both runs' uwb tracker.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ops.launcher import free_port
from services.controller.params import LAWS
from services.radio.encoders import PROTOCOLS as RADIO_PROTOCOLS

SCENARIOS = Path(__file__).resolve().parents[2] / "sim" / "scenarios"
COMPARED = ("rms_crosstrack_m", "settle_time_s", "rms_crosstrack_settled_m", "max_force_n", "pushing_from_s", "completed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="line",
                   help="line (default), circle, FILE.toml, or all: every file in sim/scenarios/, each run whole (minutes)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--controller", choices=LAWS, default="best")
    p.add_argument("--duration", type=float, help="seconds (default 18, --long the whole scenario)")
    p.add_argument("--radio-protocol", choices=RADIO_PROTOCOLS, default="basicx",
                   help="the robots' link in both runs (aria: with their odometry)")
    p.add_argument("--contact", action="store_true", help="the plates' contact in both runs' uwb tracker")


def _namespace(args: argparse.Namespace, scenario: str, duration: float | None) -> argparse.Namespace:
    return argparse.Namespace(
        scenario=scenario, seed=args.seed, duration=duration, noise=None, outliers=None, mass=None,
        friction=None, start=None, radio_protocol=args.radio_protocol, contact=args.contact, controller=args.controller,
        set=None, out=None,
        no_figures=True,
        forever=False, quiet=True, port=free_port(), prefix="lab",
    )


def run(args: argparse.Namespace) -> dict:
    if args.scenario != "all":
        return _compare(args, args.scenario)
    runs = [_compare(args, str(f)) for f in sorted(SCENARIOS.glob("*.toml"))]
    return {"scenarios": len(runs), "radio_protocol": args.radio_protocol, "per_scenario": runs,
            "targets_met": f"{sum(r['target_met'] for r in runs)}/{len(runs)}"}


def _compare(args: argparse.Namespace, scenario: str) -> dict:
    from ops.live_experiment import live_metrics
    from ops.scenario_flags import build_scenario
    from sim.experiment import run_experiment

    duration = args.duration if args.duration is not None else (None if args.long or args.scenario == "all" else 18.0)
    ns = _namespace(args, scenario, duration)
    headless = run_experiment(build_scenario(ns), radio_protocol=args.radio_protocol, use_contact=args.contact,
                              keep_series=False).metrics
    with open(os.devnull, "w") as quiet:
        live, status = live_metrics(ns, out=quiet)
    if live is None:
        raise RuntimeError(f"the live run of {scenario} failed (status {status})")

    def rel(a, b):
        if a is None or b is None:
            return None
        return round(abs(a - b) / max(abs(b), 1e-9), 3)

    out = {"scenario": scenario, "controller": args.controller, "seed": args.seed,
           "radio_protocol": args.radio_protocol, "contact": args.contact, "duration_s": live["duration_s"]}
    for k in COMPARED:
        out[f"live_{k}"] = live.get(k)
        out[f"inprocess_{k}"] = headless.get(k)
    out["rms_crosstrack_rel_diff"] = rel(live["rms_crosstrack_m"], headless["rms_crosstrack_m"])
    out["settle_time_rel_diff"] = rel(live.get("settle_time_s"), headless.get("settle_time_s"))
    out["inprocess_realtime_factor_cpu"] = headless.get("realtime_factor_cpu")
    out["target_met"] = out["rms_crosstrack_rel_diff"] is not None and out["rms_crosstrack_rel_diff"] <= 0.2
    return out
