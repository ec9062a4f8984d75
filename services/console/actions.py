"""What the page's forms become on the bus: a path (line, circle or a scenario file's), gains, a tare, a recording's
start or stop, each checked with the `lab` command's own parsing (ops/pathcmd.py, ops/params.py)
so that a mistake gets the same one-line error on the page as at the CLI.

Pure: a request body (a dict, from JSON) and the time in, a message out, or ActionError with the
sentence to show; nothing is put here.
"""

from __future__ import annotations

import argparse
import dataclasses
import re

from ops import CommandError
from ops.params import parse_assignments
from ops.pathcmd import build_path
from schemas.messages import ControlParams, EStop, ForceTare, Path, RecorderControl
from services.scene import ROBOTS

MAX_TEXT = 2000  # characters of a form field: a path of a few hundred points
MAX_SCENARIO = 32 * 1024  # a scenario file (sim/scenario.py): a few hundred lines of TOML
SESSION_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")  # the recorder's own rule (services/recorder/naming.py)


class ActionError(ValueError):
    """A request that cannot be acted on; the message is one line for the page."""


def _text(body: dict, field: str, default: str | None = None) -> str:
    value = body.get(field, default)
    if not isinstance(value, str) or len(value) > MAX_TEXT:
        raise ActionError(f"{field}: give text of at most {MAX_TEXT} characters")
    return value.strip()


def path_message(body: dict, now: float) -> Path:
    """``{"kind": "line", "points": "-6,-5 6,-5"}``, ``{"kind": "circle", "radius": "2.5",
    "center": "0,0", "cw": false}`` or ``{"kind": "scenario", "name": "dogleg.toml", "text":
    "<the file>"}``, checked as `lab path` checks it."""
    kind = body.get("kind")
    if kind == "line":
        args = argparse.Namespace(kind="line", points=_text(body, "points", "").split())
    elif kind == "circle":
        args = argparse.Namespace(kind="circle", radius=_text(body, "radius", ""), center=_text(body, "center", "0,0") or "0,0",
                                  cw=body.get("cw") is True)
    elif kind == "scenario":
        text = body.get("text")
        if not isinstance(text, str) or len(text) > MAX_SCENARIO:
            raise ActionError(f"path: give a scenario file of at most {MAX_SCENARIO // 1024} KiB")
        args = argparse.Namespace(kind="text", text=text, name=_text(body, "name", "scenario") or "scenario")
    else:
        raise ActionError("path: kind must be line, circle or scenario")
    try:
        msg = build_path(args)
    except CommandError as exc:
        raise ActionError(str(exc)) from None
    return dataclasses.replace(msg, t=now)


def params_values(body: dict) -> dict:
    """``{"assignments": "k_ct=0.5 lookahead_m=0.6"}`` as `lab params set` reads its words."""
    words = _text(body, "assignments", "").split()
    if not words:
        raise ActionError("params set: give at least one NAME=VALUE")
    try:
        return parse_assignments(words, "params set")
    except CommandError as exc:
        raise ActionError(str(exc)) from None


def params_message(values: dict, known: list[str], now: float) -> ControlParams:
    """The put of ``values``, refused like `lab params set` when a name is not the controller's."""
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ActionError(f"unknown parameter {', '.join(unknown)}; the controller has: {', '.join(sorted(known))}")
    return ControlParams(t=now, values=values)


def tare_message(body: dict, now: float) -> tuple[str, ForceTare]:
    robot = body.get("robot")
    if robot not in ROBOTS:
        raise ActionError(f"tare: robot must be one of {', '.join(ROBOTS)}")
    return f"force/{robot}/tare", ForceTare(t=now)


def record_message(body: dict, source: str, now: float) -> RecorderControl:
    action = body.get("action")
    if action not in ("start", "stop"):
        raise ActionError("record: action must be start or stop")
    name = _text(body, "name", "") if action == "start" else ""
    if name and not SESSION_NAME.match(name):
        raise ActionError(f"session name {name!r}: 1-64 letters, digits, '_', '-' or '.', starting with a letter or digit")
    return RecorderControl(t=now, action=action, name=name or None, source=source)


def engage_message(who: str, address: str, engage_id: str, now: float) -> EStop:
    return EStop(t=now, engaged=True, reason=f"e-stop pressed on the console by {who} at {address}"[:256],
                 source="console", id=engage_id)


def source(who: str) -> str:
    """What the console's puts carry as their source: the console and the person it acts for."""
    return f"console:{who}"[:64]
