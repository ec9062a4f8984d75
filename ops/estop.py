"""`lab estop [REASON…]` engages the emergency stop; `lab estop --release` releases it.

A stop always stops: the reason may be given as words or with --reason, and whatever else is on
the line (a mistyped flag) joins the reason instead of refusing the engage (ops/cli.py).

An engage is a `clusterbus.EStop.v1` put on `lab/estop` with a fresh id, three times 50 ms apart
so that a single lost sample cannot swallow it. A release first asks every latch holder (radio,
controller) which engages are in force and puts one release naming each on `lab/estop/release`. Either way the command
then asks every holder until each says the state took, and exits 1 naming any that did not (or
when no holder is alive at all). It never sends motion commands itself.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
import uuid

from ops import CommandError
from ops.client import check_allowed, cli_node
from schemas.messages import EStop
from services.estop import MAX_AHEAD_S

HOLDERS = ("radio", "controller")  # services that hold the latch and stop the robots
REPEATS = 3
REPEAT_GAP_S = 0.05
CONFIRM_S = 3.0  # a holder that missed the put catches up at its next re-sync (1 s)
ASK_TIMEOUT_S = 0.5


def cmd_estop(args: argparse.Namespace) -> int:
    source = f"lab-cli@{socket.gethostname()}"[:64]
    reason = " ".join(filter(None, [args.reason, *args.words]))
    with cli_node() as node:
        if args.release:
            check_allowed(node, "estop/release", "release the e-stop")
            return _release(node, (reason or "released from the command line")[:256], source)
        return _engage(node, (reason or "operator e-stop from the command line")[:256], source)


def _engage(node, reason: str, source: str) -> int:
    engage_id = uuid.uuid4().hex[:16]
    _put_repeated(node, [EStop(t=time.time(), engaged=True, reason=reason, source=source, id=engage_id)])
    expected = set(node.alive(timeout=1.0)) & set(HOLDERS)
    answers = _confirm(node, expected, lambda a: any(e["id"] == engage_id for e in a.active or ()))
    return _report(node, "E-STOP ENGAGED", reason, expected, answers, lambda a: a.engaged)


def _release(node, reason: str, source: str) -> int:
    expected = set(node.alive(timeout=1.0)) & set(HOLDERS)
    answered = set(release_all(node, reason, source, repeats=REPEATS))
    answers = _confirm(node, expected | answered, lambda a: not a.engaged)
    return _report(node, "e-stop released", reason, expected | set(answers), answers, lambda a: not a.engaged)


def release_all(node, reason: str, source: str, *, t: float | None = None, repeats: int = 1) -> dict[str, EStop]:
    """Put one release on `estop/release` for every engage any holder says is in force
    (``repeats`` times, REPEAT_GAP_S apart); returns the holders' answers it went by."""
    answers = holders(node)
    keys = dict.fromkeys(e["key"] for a in answers.values() for e in a.active or ())
    t = time.time() if t is None else t
    _put_repeated(node, [EStop(t=t, engaged=False, reason=reason, source=source, clears=k) for k in keys], repeats)
    return answers


def _put_repeated(node, msgs: list[EStop], repeats: int = REPEATS) -> None:
    for i in range(repeats if msgs else 0):
        if i:
            time.sleep(REPEAT_GAP_S)
        for msg in msgs:
            node.put("estop" if msg.engaged else "estop/release", msg)


def holders(node) -> dict[str, EStop]:
    """Every latch holder's answer to a get on `estop`, by holder."""
    return {m.holder: m for _k, m in node.get("estop", EStop, timeout=ASK_TIMEOUT_S, every_answer=True) if m.holder}


def _confirm(node, expected: set[str], took) -> dict[str, EStop]:
    """The holders' latest answers, asked until every expected holder's satisfies ``took`` or
    CONFIRM_S passes."""
    deadline = time.monotonic() + CONFIRM_S
    answers: dict[str, EStop] = {}
    while True:
        answers.update(holders(node))
        if all(h in answers and took(answers[h]) for h in expected | set(answers)) or time.monotonic() >= deadline:
            return answers
        time.sleep(0.1)


def _report(node, what: str, reason: str, expected: set[str], answers: dict[str, EStop], took) -> int:
    holders = sorted(expected | set(answers))
    if not holders:
        raise CommandError(f"{what} on {node.key('estop')}, but no {' or '.join(HOLDERS)} service is alive to act on it")
    missing = [h for h in holders if h not in answers or not took(answers[h])]
    if not missing:
        print(f"{what} ({reason}); confirmed by {', '.join(holders)}", file=sys.stdout)
        return 0
    problems = []
    for h in missing:
        a = answers.get(h)
        if a is None:
            problems.append(f"{h}: no answer")
            continue
        ahead = time.time() - a.t
        hint = f"; this computer's clock is {ahead:.0f} s ahead of {h}'s, and it refuses releases stamped " \
               f"more than {MAX_AHEAD_S:g} s ahead" if ahead > MAX_AHEAD_S else ""
        state = f"still engaged: {a.reason} ({a.source})" if a.engaged else "released"
        problems.append(f"{h}: {state}{hint}")
    raise CommandError(f"{what}? NOT confirmed by {'; '.join(problems)}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estop", help="engage the emergency stop (or --release it); confirms with every latch holder")
    p.add_argument("--release", action="store_true", help="release every engage in force")
    p.add_argument("--reason", help="why (kept in the e-stop message and the recording)")
    p.add_argument("words", nargs="*", metavar="REASON", help="why, as plain words (the same as --reason)")
    p.set_defaults(func=cmd_estop)
