"""The `lab` command. Each subcommand lives in its own module under ops/ and registers itself
through `add_parser(subparsers)`; this file only lists them and maps failures to exit codes."""

from __future__ import annotations

import argparse
import importlib
import re
import signal
import sys

from ops import CommandError
from services.bus import BusUnavailable, SettingsError

# command -> the module whose add_parser(subparsers) defines it (a module may define several).
# Only the module of the command being run is imported: `lab health`, run by every container's
# healthcheck, must not pay for numpy, scipy and matplotlib.
COMMANDS = {
    "up": "ops.launcher",
    "router": "ops.launcher",
    "run": "ops.launcher",
    "status": "ops.status",
    "health": "ops.health",
    "bench": "ops.bench",
    "experiment": "ops.headless_experiment",
    "sim": "ops.sim_devices",
    "record": "ops.record",
    "history": "ops.history",
    "replay": "ops.replay",
    "topics": "ops.topics",
    "echo": "ops.topics",
    "hz": "ops.topics",
    "path": "ops.pathcmd",
    "params": "ops.params",
    "estop": "ops.estop",
    "report": "ops.report",
}


class LabParser(argparse.ArgumentParser):
    """argparse that takes "-4.5,-7.5,0" (a point, a pose) as a value, not an unknown option:
    the lab's coordinates are negative half the time. Subcommand parsers inherit the class."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\d*\.?\d+([eE][-+]?\d+)?(,[-+]?\d*\.?\d+([eE][-+]?\d+)?)*$")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: just the named command's module, or every module for help."""
    parser = LabParser(prog="lab", description="clusterbus: run, watch and measure the robot lab")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    first = next((a for a in (argv or []) if not a.startswith("-")), None)
    modules = [COMMANDS[first]] if first in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for module in modules:
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # A command started as a script's background job inherits SIGINT ignored, and Python keeps
    # that: `lab replay --loop &` would then never stop on kill -INT. Ctrl-C stops every lab
    # command, as it stops the services (which install their own handlers).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CommandError, BusUnavailable, SettingsError) as exc:
        print(f"lab {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
