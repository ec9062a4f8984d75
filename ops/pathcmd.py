"""`lab path line X1,Y1 X2,Y2 [...]`, `lab path circle R [--center X,Y] [--cw]`, `lab path
file SCENARIO.toml` (a scenario file's path) and `lab path` (show): set or read the path the
box is to follow. The path is checked here first with the controller's own validation
(`services.controller.paths`), so a typo is refused before it reaches the bus; then it is put
on `lab/control/path` and read back with a get, so "done" means the controller holds this path.
It never moves anything itself: the controller decides what to do with a path.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import time
import tomllib
from pathlib import Path as FilePath

from ops import CommandError
from ops.client import check_allowed, cli_node
from ops.params import controller_reason
from schemas import codec
from schemas.messages import Path
from services.bus import QueryError
from services.controller.paths import PathError, path_from_message

CONFIRM_S = 2.0


def parse_point(text: str, what: str) -> list[float]:
    """``X,Y`` in metres."""
    parts = text.split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise CommandError(f"{what} {text!r}: write X,Y in metres, e.g. -6,-5") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise CommandError(f"{what} {text!r}: not finite numbers")
    return [x, y]


def scenario_path(text: str, name: str) -> Path:
    """The path of a scenario file's text (sim/scenario.py's format; ``base = "line"`` counts),
    refused naming the file and the field as `lab experiment` refuses it."""
    # the simulator's format (and its physics' imports) loaded only for a file: the console
    # imports this module and otherwise never loads the simulator
    from sim.scenario import ScenarioError, parse_scenario

    try:
        return parse_scenario(tomllib.loads(text), default_name=name).path
    except tomllib.TOMLDecodeError as exc:
        raise CommandError(f"{name}: not valid TOML: {exc}") from None
    except ScenarioError as exc:
        raise CommandError(f"{name}: {exc}") from None


def read_scenario_path(file: str) -> Path:
    try:
        text = FilePath(file).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CommandError(f"path file {file}: cannot read it: {exc}") from None
    return scenario_path(text, file)


def build_path(args: argparse.Namespace) -> Path:
    """The path the arguments describe, with the controller's own checks; CommandError if not."""
    if args.kind == "file":
        msg = read_scenario_path(args.file)
    elif args.kind == "text":  # a scenario file's text (the console's upload)
        msg = scenario_path(args.text, args.name)
    elif args.kind == "line":
        points = args.points
        if len(points) < 2:
            raise CommandError("path line: give at least two points, e.g. `lab path line -6,-5 6,-5`")
        msg = Path(t=0.0, kind="polyline", points=[parse_point(p, "point") for p in points])
    else:
        try:
            radius = float(args.radius)
        except ValueError:
            raise CommandError(f"path circle: radius {args.radius!r} is not a number of metres") from None
        centre = parse_point(args.center, "--center")
        msg = Path(t=0.0, kind="circle", center=centre, radius_m=radius, clockwise=bool(args.cw))
    msg = dataclasses.replace(msg, t=time.time())  # the time it is put, not the file's
    try:
        path_from_message(msg)  # the controller's own check: same rules, same words
    except PathError as exc:
        raise CommandError(f"path refused: {exc}") from None
    try:
        codec.encode(msg)
        codec.from_dict(Path, codec.to_dict(msg))
    except codec.MessageError as exc:
        raise CommandError(f"path refused: {exc}") from None
    return msg


def same_path(a: Path, b: Path) -> bool:
    """Equal geometry, ignoring the time stamp."""
    def close(u, v) -> bool:
        if u is None or v is None:
            return u is v
        return len(u) == len(v) and all(
            close(x, y) if isinstance(x, list) else math.isclose(x, y, abs_tol=1e-9) for x, y in zip(u, v)
        )
    if a.kind != b.kind:
        return False
    if a.kind == "polyline":
        return close(a.points, b.points)
    return close(a.center, b.center) and math.isclose(a.radius_m, b.radius_m) and a.clockwise == b.clockwise


def current_path(node, timeout: float) -> Path | None:
    try:
        answers = node.get("control/path", Path, timeout=timeout)
    except QueryError as exc:
        msg = str(exc)
        if "no path" in msg.lower():
            return None
        raise CommandError(f"the controller answered with an error: {exc}") from None
    if not answers:
        raise CommandError(f"no controller answered on {node.key('control/path')} (is it running? `lab status`)")
    return answers[0][1]


def describe(path: Path | None) -> str:
    if path is None:
        return "no path set"
    if path.kind == "polyline":
        return "line " + " ".join(f"{x:g},{y:g}" for x, y in path.points)
    direction = "clockwise" if path.clockwise else "counter-clockwise"
    return f"circle radius {path.radius_m:g} m about {path.center[0]:g},{path.center[1]:g}, {direction}"


def cmd_path(args: argparse.Namespace) -> int:
    if args.kind is None:
        with cli_node() as node:
            path = current_path(node, args.timeout)
        print(json.dumps(codec.to_dict(path)) if args.json and path else describe(path))
        return 0
    wanted = build_path(args)
    with cli_node() as node:
        check_allowed(node, "control/path", "set the path")
        current_path(node, args.timeout)  # somebody must be there to take it
        node.put("control/path", wanted)
        deadline = time.monotonic() + CONFIRM_S
        while True:
            held = current_path(node, args.timeout)
            if held is not None and same_path(held, wanted):
                break
            if time.monotonic() > deadline:
                reason = controller_reason(node, "path")
                raise CommandError(f"the controller kept {describe(held)}" + (f": {reason}" if reason else ""))
            time.sleep(0.1)
    print(f"path set: {describe(wanted)}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("path", help="set the path (line X1,Y1 X2,Y2 ... | circle R | file SCENARIO.toml) or show it")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the controller (default 2)")
    p.add_argument("--json", action="store_true", help="show: print the path message as JSON")
    p.set_defaults(func=cmd_path, kind=None)
    kinds = p.add_subparsers(dest="kind", metavar="KIND")
    line = kinds.add_parser("line", help="a polyline through the points, metres, global frame")
    line.add_argument("points", nargs="+", metavar="X,Y")
    circle = kinds.add_parser("circle", help="a circle of radius R metres")
    circle.add_argument("radius", metavar="R")
    circle.add_argument("--center", default="0,0", metavar="X,Y", help="centre, metres (default 0,0)")
    circle.add_argument("--cw", action="store_true", help="clockwise seen from above (default counter-clockwise)")
    file = kinds.add_parser("file", help="the path of a scenario file (docs/simulator.md)")
    file.add_argument("file", metavar="SCENARIO.toml")
    for q in (line, circle, file):
        # argparse takes "-6,-5" for an option: only "-6" or "-.5" count as negative numbers.
        # Points start with a minus sign all the time here, so anything "-<digit or .>" is a value.
        q._negative_number_matcher = re.compile(r"^-[\d.]")
        q.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the controller (default 2)")
        q.set_defaults(func=cmd_path)
