"""`lab params` prints the controller's gains and limits (a get on `lab/control/params`);
`lab params set k=v ...` puts the changed ones and reads them back, so a value the controller
refused is an error naming its reason (from the controller's status), not a silent no-op. The
controller owns the parameters and their validation; this only asks and reports.
"""

from __future__ import annotations

import argparse
import json
import math
import time

from ops import CommandError
from ops.client import check_allowed, cli_node
from schemas.messages import ControlParams, ServiceStatus
from services.bus import QueryError

CONFIRM_S = 2.0  # how long to wait for a put to show in the controller's answer


def parse_assignments(items: list[str], what: str) -> dict[str, float | str | bool]:
    """``k=v`` words as a dict: true/false → bool, numbers → float, anything else a string."""
    values: dict[str, float | str | bool] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name, text = name.strip(), text.strip()
        if not sep or not name:
            raise CommandError(f"{what} {item!r}: write NAME=VALUE, e.g. k_ct=0.5")
        low = text.lower()
        if low in ("true", "false"):
            values[name] = low == "true"
            continue
        try:
            number = float(text)
        except ValueError:
            values[name] = text
            continue
        if not math.isfinite(number):
            raise CommandError(f"{what} {item!r}: {text} is not a finite number")
        values[name] = number
    return values


def get_params(node, timeout: float) -> ControlParams:
    try:
        answers = node.get("control/params", ControlParams, timeout=timeout)
    except QueryError as exc:
        raise CommandError(f"the controller answered with an error: {exc}") from None
    if not answers:
        raise CommandError(f"no controller answered on {node.key('control/params')} (is it running? `lab status`)")
    return answers[0][1]


def controller_reason(node, what: str, timeout: float = 1.0) -> str:
    """Why the controller refused the last ``what`` ("path" or "params"): its status shows
    `<what>_error` until a good one arrives, and `last_rejection`."""
    try:
        answers = node.get("service/controller/status", ServiceStatus, timeout=timeout)
    except QueryError:
        return ""
    for _key, status in answers:
        detail = status.detail
        for k in (f"{what}_error", "last_rejection"):
            if detail.get(k):
                return str(detail[k])
    return ""


def _same(a: object, b: object) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return a == b


def _show(values: dict) -> str:
    width = max((len(k) for k in values), default=0)
    return "\n".join(f"{k:<{width}}  {json.dumps(v)}" for k, v in sorted(values.items()))


def cmd_params(args: argparse.Namespace) -> int:
    if args.verb is None:
        with cli_node() as node:
            params = get_params(node, args.timeout)
        print(json.dumps(params.values, indent=2, sort_keys=True) if args.json else _show(params.values))
        return 0
    if not args.assignments:
        raise CommandError("params set: give at least one NAME=VALUE")
    wanted = parse_assignments(args.assignments, "params set")
    with cli_node() as node:
        check_allowed(node, "control/params", "change the controller's parameters")
        before = get_params(node, args.timeout)
        unknown = sorted(set(wanted) - set(before.values))
        if unknown:
            raise CommandError(f"unknown parameter {', '.join(unknown)}; the controller has: {', '.join(sorted(before.values))}")
        node.put("control/params", ControlParams(t=time.time(), values=wanted))
        deadline = time.monotonic() + CONFIRM_S
        while True:
            now = get_params(node, args.timeout).values
            differ = {k: now.get(k) for k, v in wanted.items() if not _same(now.get(k), v)}
            if not differ:
                break
            if time.monotonic() > deadline:
                reason = controller_reason(node, "params")
                kept = ", ".join(f"{k}={json.dumps(v)}" for k, v in differ.items())
                raise CommandError(f"the controller kept {kept}" + (f": {reason}" if reason else " (it refused the change)"))
            time.sleep(0.1)
    print(_show({k: now[k] for k in wanted}))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="show the controller's parameters, or `params set k=v ...`")
    p.add_argument("verb", nargs="?", choices=["set"], help="set: change parameters")
    p.add_argument("assignments", nargs="*", metavar="NAME=VALUE")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the controller (default 2)")
    p.set_defaults(func=cmd_params)
