"""`lab sim`: the simulator service in the foreground — the simulated lab behind its device
ports (UWB hub 5117, force modem 5118, radio link 5119 by default), ground truth on the bus —
for running the real uwb, force, controller and radio services against it by hand
(`UWB_SERIAL_URL=socket://127.0.0.1:5117 lab run uwb`, ...). `--rate` scales simulated time
(2 = twice as fast as the wall clock), `--replay FILE.mcap` plays a recording's raw device lines
instead of simulating. The flags only set the service's SIM_* variables; `lab run sim` reads the
same variables from the environment.
"""

from __future__ import annotations

import argparse
import os

from ops.scenario_flags import add_world_flags


def cmd_sim(args: argparse.Namespace) -> int:
    from services.sim.service import main

    env = dict(os.environ)
    for flag, var in (("scenario", "SIM_SCENARIO"), ("seed", "SIM_SEED"), ("rate", "SIM_RATE"), ("noise", "SIM_NOISE"),
                      ("outliers", "SIM_OUTLIERS"), ("mass", "SIM_MASS"), ("friction", "SIM_FRICTION"),
                      ("start", "SIM_START"), ("uwb_port", "SIM_UWB_PORT"), ("force_port", "SIM_FORCE_PORT"),
                      ("radio_port", "SIM_RADIO_PORT"), ("radio_protocol", "SIM_RADIO_PROTOCOL"), ("host", "SIM_HOST"),
                      ("replay", "SIM_REPLAY")):
        value = getattr(args, flag)
        if value is not None:
            env[var] = str(value)
    if args.loop:
        env["SIM_REPLAY_LOOP"] = "true"
    return main(env)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulated lab (device ports + ground truth) in real time, or replay a recording")
    p.add_argument("--scenario", help="line (default), circle, a name in sim/scenarios/ or FILE.toml: what is on the floor")
    add_world_flags(p)
    p.add_argument("--rate", type=float, help="simulated seconds per wall second (default 1)")
    p.add_argument("--host", help="address the device ports listen on (default 127.0.0.1)")
    p.add_argument("--uwb-port", type=int)
    p.add_argument("--force-port", type=int)
    p.add_argument("--radio-port", type=int)
    p.add_argument("--replay", help="an MCAP recording: replay its raw uwb and force lines instead of simulating")
    p.add_argument("--loop", action="store_true", help="with --replay: start over at the end")
    p.set_defaults(func=cmd_sim)
