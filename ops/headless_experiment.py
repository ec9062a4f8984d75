"""`lab experiment line|circle|NAME|FILE.toml`: one closed-loop run of the simulated lab, headless and
faster than real time (`sim.experiment`), deterministic for a seed. Prints one JSON line of
metrics (settle time, RMS crosstrack overall / after settling / as measured, maximum force,
completed, real-time factor, ...) and writes the thesis's figures (overhead paths, crosstrack,
plate forces) as PNG files into --out.

The flags that change the scenario are ops/scenario_flags.py's, shared with `lab up --sim`. A
bad scenario file or flag is one line naming the field, exit status 1. The live counterpart,
through the bus and the real services, is ops/live_experiment.py; the engine is sim/experiment.py.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ops.scenario_flags import add_scenario_flags, build_scenario, check_scenario


def cmd_experiment(args: argparse.Namespace) -> int:
    from sim.experiment import run_experiment, write_figures

    scenario = build_scenario(args)
    check_scenario(scenario)
    result = run_experiment(scenario, radio_protocol=args.radio_protocol or "basicx", use_contact=args.contact)
    metrics = dict(result.metrics)
    if not args.no_figures:
        out = Path(args.out or f"out/experiments/{scenario.name}-{scenario.controller}-seed{scenario.seed}")
        metrics["figures"] = write_figures(result, out)
    print(json.dumps(metrics), flush=True)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="run a simulated experiment headless (line, circle, sim/scenarios/NAME or a .toml)")
    p.add_argument("scenario", help="line (thesis §4.1), circle (§4.2), a name in sim/scenarios/ (dogleg, scurve, fetch, …) or a FILE.toml")
    add_scenario_flags(p)
    p.add_argument("--out", help="directory for the PNG figures (default out/experiments/NAME-CONTROLLER-seedN)")
    p.add_argument("--no-figures", action="store_true", help="print the metrics only")
    p.set_defaults(func=cmd_experiment)
