"""The flags every simulated run takes and the scenario they describe: `lab experiment`
(ops/headless_experiment.py), `lab up --sim` (ops/live_experiment.py), `lab sim`
(ops/sim_devices.py) and the benchmarks share them, so one flag means one thing everywhere.

--seed, --duration, --noise (UWB σ, m), --outliers (fraction), --mass (box, kg), --friction
(floor μ), --start X,Y,THETA (box pose; robots start behind it), --radio-protocol basicx|aria
(the robots' link; aria carries their odometry back), --contact (the uwb tracker ties the box
to the robots while both plates push: `UWB_CONTACT=on`), --controller thesis|best|hybrid;
--set NAME=VALUE overrides a controller parameter (repeatable; the same names as
`lab/control/params`). A bad scenario file or flag is a CommandError naming the field. Nothing
here runs a simulation.
"""

from __future__ import annotations

import argparse

from ops import CommandError
from services.radio.encoders import PROTOCOLS as RADIO_PROTOCOLS
from sim.scenario import CONTROLLERS, ScenarioError, resolve
from sim.scenario import parse_start as scenario_start  # ValueError -> CommandError here


def parse_start(text: str) -> tuple[float, float, float]:
    try:
        return scenario_start(text)
    except ValueError as exc:
        raise CommandError(f"--start {exc}") from None


def parse_sets(items: list[str] | None) -> dict[str, float | str | bool]:
    """--set k=v pairs: numbers, true/false, or words (law=thesis)."""
    out: dict[str, float | str | bool] = {}
    for item in items or []:
        if "=" not in item:
            raise CommandError(f"--set {item!r}: give NAME=VALUE")
        name, raw = (s.strip() for s in item.split("=", 1))
        if raw.lower() in ("true", "false"):
            out[name] = raw.lower() == "true"
        else:
            try:
                out[name] = float(raw)
            except ValueError:
                out[name] = raw
    return out


def add_world_flags(p: argparse.ArgumentParser) -> None:
    """What is on the floor and how the sensors see it: the flags every simulated run takes."""
    p.add_argument("--seed", type=int, help="random seed (sensor noise, device timing)")
    p.add_argument("--noise", type=float, help="UWB noise σ per axis, metres (default 0.15)")
    p.add_argument("--outliers", type=float, help="UWB outlier fraction (default 0.02)")
    p.add_argument("--mass", type=float, help="box mass, kg (default 13.6)")
    p.add_argument("--friction", type=float, help="box floor friction coefficient μ (default 0.41)")
    p.add_argument("--start", help="box start pose X,Y,THETA (m, m, rad); the robots start behind it")
    p.add_argument("--radio-protocol", choices=RADIO_PROTOCOLS,
                   help="the robots' link: basicx boards on one modem (default) or aria, one link per Pioneer, "
                        "which sends its odometry back")


def add_scenario_flags(p: argparse.ArgumentParser) -> None:
    """The world's flags, and the run's: its length and the controller."""
    add_world_flags(p)
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--controller", choices=CONTROLLERS, help="line-control law (default: the scenario's, best)")
    p.add_argument("--contact", action="store_true",
                   help="the uwb tracker ties the box to the robots while both plates push (UWB_CONTACT=on)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="controller parameter override (repeatable)")


def build_scenario(args: argparse.Namespace):
    """The scenario the flags describe; CommandError naming the field or flag on a problem."""
    try:
        scenario = resolve(args.scenario).with_overrides(
            seed=args.seed, duration_s=args.duration, noise=args.noise, outliers=args.outliers, mass_kg=args.mass,
            mu_floor=args.friction, start=parse_start(args.start) if args.start else None, controller=args.controller,
            controller_params=parse_sets(args.set),
        )
    except ScenarioError as exc:
        raise CommandError(str(exc)) from None
    return scenario


def check_scenario(scenario) -> None:
    """CommandError if the controller parameters or the start poses would not run."""
    from services.controller.params import ControllerParams, ParamError
    from sim.world import check_start

    try:
        params = ControllerParams(law=scenario.controller).replace(dict(scenario.controller_params))
    except ParamError as exc:
        raise CommandError(f"controller parameters: {exc}") from None
    try:
        check_start(scenario, params.formation_d_m)
    except ScenarioError as exc:
        raise CommandError(str(exc)) from None
