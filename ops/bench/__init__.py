"""`lab bench NAME`: benchmarks that print their figures, with their baseline measured in the
same run. Each module under ops/bench/ defines `add_arguments(parser)` and `run(args) -> dict`
and finishes within 30 s by default (`--long` for a steadier figure). `lab bench all` runs every
one with its defaults; `--write-docs` makes docs/benchmarks.md of the results (ops/bench/docs.py)."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

BENCHMARKS = {
    "bus": ("ops.bench.bus", "typed JSON bus layer vs bare zenoh: latency at 100 Hz, flat-out rate"),
    "experiments": ("ops.bench.experiments", "the scenarios headless over seeds for every law, sensing variants, real-time factor"),
    "sim_live": ("ops.bench.sim_live", "an experiment live through the bus vs headless in-process"),
    "pipeline": ("ops.bench.pipeline", "hub line -> uwb -> controller -> radio -> frame, end to end, vs bare zenoh over 3 hops"),
    "tracker": ("ops.bench.tracker", "uwb filters vs raw tag midpoints on simulated runs: pose/heading RMS, update cost"),
    "control": ("ops.bench.control", "controller tick cost (vs a numpy J⁻¹) and closed loop on sim physics: thesis vs best law"),
    "estop": ("ops.bench.estop", "e-stop put -> each robot's stop off a 9600-baud wire, lab load and 2x, vs the frame's wire time"),
    "recorder": ("ops.bench.recorder", "200-byte fixes at rising rates: highest lossless rate, peak RSS, vs a bare zenoh subscriber"),
    "foxglove": ("ops.bench.foxglove", "the lab's keys at their rates to a WebSocket client: frame latency p99 vs bare zenoh, bridge CPU"),
    "console": ("ops.bench.console", "two pages on the lab's keys at their rates: page load, pose to page p99 vs bare zenoh, CPU, memory"),
    "overload": ("ops.bench.overload", "telemetry flooded at 2x, 5x, 10x the bus layer's capacity: command p99 vs quiet, recovery, loss"),
}


def progress(bench: str, done: int, total: int, started: float, unit: str = "runs") -> None:
    """One line on stderr for a finished step of a long benchmark ("experiments: 12/80 runs,
    1 min 40 s"): stdout stays the figures alone, one JSON object with --json. ``started`` is
    a time.monotonic() stamp."""
    s = int(time.monotonic() - started)
    elapsed = f"{s} s" if s < 60 else f"{s // 60} min {s % 60:02d} s"
    print(f"{bench}: {done}/{total} {unit}, {elapsed}", file=sys.stderr, flush=True)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    names = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, (module, text) in BENCHMARKS.items():
        bp = names.add_parser(name, help=text)
        bp.add_argument("--json", action="store_true", help="print one JSON object only")
        bp.add_argument("--long", action="store_true", help="run longer for steadier figures")
        importlib.import_module(module).add_arguments(bp)
        bp.set_defaults(func=lambda args, module=module: _run(module, args))
    ap = names.add_parser("all", help="every benchmark above with its defaults, one after another")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    ap.add_argument("--long", action="store_true", help="each with --long")
    ap.add_argument("--write-docs", action="store_true", help="write docs/benchmarks.md from the results")
    ap.set_defaults(func=_run_all)


def _defaults(module: str, long: bool) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--long", action="store_true")
    importlib.import_module(module).add_arguments(parser)
    return parser.parse_args(["--json", "--long"] if long else ["--json"])


def _run_all(args: argparse.Namespace) -> int:
    import datetime

    from ops.bench import docs

    results = {}
    started = time.monotonic()
    for i, (name, (module, _text)) in enumerate(BENCHMARKS.items()):
        results[name] = importlib.import_module(module).run(_defaults(module, args.long))
        progress("all", i + 1, len(BENCHMARKS), started, unit=f"benchmarks ({name} done)")
    if args.write_docs:
        page = docs.render(results, {n: text for n, (_m, text) in BENCHMARKS.items()}, long=args.long,
                           when=datetime.date.today())
        docs.PAGE.write_text(page)
        print(f"wrote {docs.PAGE}", file=sys.stderr)
    if args.json:
        print(json.dumps(results))
    else:
        for name, result in results.items():
            print(f"{name}: targets_met={result.get('targets_met', '-')}")
    return 0


def _run(module: str, args: argparse.Namespace) -> int:
    result = importlib.import_module(module).run(args)
    if args.json:
        print(json.dumps(result))
    else:
        width = max(len(k) for k in result)
        for k, v in result.items():
            print(f"{k:<{width}}  {v}")
    return 0
