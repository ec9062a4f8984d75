"""The `lab` command. Each subcommand lives in its own module under ops/ and registers itself
through `add_parser(subparsers)`; this file only lists them and maps failures to exit codes.

It must import no command module to print `lab --help` or `lab --version`, and only the named
command's module to run or explain one: some pull in numpy, scipy, matplotlib or zenoh, and
`lab --help` would otherwise take seconds. So the top-level help comes from the COMMANDS table,
and failures the bus layer raises are named only once a command module has loaded it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import signal
import sys

from ops import CommandError

# command -> (the module whose add_parser(subparsers) defines it, its one-line help). A module
# may define several commands. The help is what `lab --help` lists, written here so that
# listing it imports nothing; tests/cli/test_help.py checks it against each module's own.
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("ops.launcher", "start the router and every service on loopback (no Docker)"),
    "router": ("ops.launcher", "run the zenoh router (ZENOH_LISTEN overrides tcp/0.0.0.0:7447)"),
    "run": ("ops.launcher", "run one service in the foreground (what a container runs)"),
    "status": ("ops.status", "one line per live service (health, uptime, what it is doing); SERVICE for its detail"),
    "health": ("ops.health", "exit 0 if SERVICE answers its status query with health ok"),
    "config": ("ops.config", "every setting of every service: default, range, meaning"),
    "bench": ("ops.bench", "run a benchmark and print its figures"),
    "experiment": ("ops.headless_experiment", "run a simulated experiment headless (line, circle, sim/scenarios/NAME or a .toml)"),
    "sim": ("ops.sim_devices", "run the simulated lab (device ports + ground truth) in real time, or replay a recording"),
    "record": ("ops.record", "start, stop and list recording sessions (MCAP)"),
    "history": ("ops.history", "a key's recent samples from the recorder's ring buffer"),
    "replay": ("ops.replay", "publish a recording again (log-time order, original spacing / --rate)"),
    "topics": ("ops.topics", "keys seen on the bus with their rates, beside the topic list's"),
    "echo": ("ops.topics", "print the messages on a key (wildcards allowed)"),
    "hz": ("ops.topics", "measure a key's rate (arrivals and t stamps), jitter and loss"),
    "path": ("ops.pathcmd", "set the path (line X1,Y1 X2,Y2 ... | circle R | file SCENARIO.toml) or show it"),
    "params": ("ops.params", "show the controller's parameters, or `params set k=v ...`"),
    "estop": ("ops.estop", "engage the emergency stop (or --release it); confirms with every latch holder"),
    "certs": ("ops.certs", "the lab's certificate authority and identities"),
    "report": ("ops.report", "metrics and thesis-style figures of a recorded run (PNG + one HTML page)"),
}


class LabParser(argparse.ArgumentParser):
    """argparse that takes "-4.5,-7.5,0" (a point, a pose) as a value, not an unknown option:
    the lab's coordinates are negative half the time. Subcommand parsers inherit the class."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\d*\.?\d+([eE][-+]?\d+)?(,[-+]?\d*\.?\d+([eE][-+]?\d+)?)*$")


class _Version(argparse.Action):
    """`--version`: services.__version__, imported only when asked (it reads the installed
    package's metadata, which `lab --help` need not pay for)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from services import __version__

        print(f"clusterbus {__version__}")
        parser.exit()


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: the named command's module defines its commands; the others
    are stubs that only list their help from COMMANDS, made only when the top-level help or an
    unknown command's error will list them (each argparse parser costs a few translation look-ups)."""
    argv = argv or []
    parser = LabParser(prog="lab", description="clusterbus: run, watch and measure the robot lab")
    parser.add_argument("--version", action=_Version, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    at = next((i for i, a in enumerate(argv) if not a.startswith("-")), len(argv))
    wanted = COMMANDS[argv[at]][0] if at < len(argv) and argv[at] in COMMANDS else None
    listed = wanted is None or any(a in ("-h", "--help") for a in argv[:at])
    for name, (module, text) in COMMANDS.items():
        if name in sub.choices:  # defined with its module's other commands
            continue
        if module == wanted:
            importlib.import_module(module).add_parser(sub)
            for defined, (mod, one_line) in COMMANDS.items():
                if mod == module and defined in sub.choices and sub.choices[defined].description is None:
                    sub.choices[defined].description = one_line  # heads `lab VERB --help`
        elif listed:
            sub.add_parser(name, help=text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # A command started as a script's background job inherits SIGINT ignored, and Python keeps
    # that: `lab replay --loop &` would then never stop on kill -INT. Ctrl-C stops every lab
    # command, as it stops the services (which install their own handlers).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    parser = build_parser(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        if args.command == "estop" and not args.release:  # a stop always stops: the rest is its reason
            args.words = [*args.words, *unknown]
        else:
            parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    from services.bus import BusUnavailable, SettingsError  # loaded by most commands' modules anyway

    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that has gone (`lab config | head`) shows here, not at exit
        return code
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's flush stays quiet
        return 141  # as a shell reports a command stopped by SIGPIPE
    except (CommandError, BusUnavailable, SettingsError) as exc:
        print(f"lab {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
