"""`lab record start [--name N] [--param k=v ...]`, `lab record stop`, `lab record list`: drive
the recorder's sessions through `lab/recorder/control` (a get carrying a
`clusterbus.RecorderControl.v1`, so the answer says which file, or why not) and list them from
`lab/recorder/sessions`. It only asks the recorder; it never writes a file itself.
"""

from __future__ import annotations

import argparse
import json
import socket
import time

from ops import CommandError
from ops.client import check_allowed, cli_node
from ops.params import parse_assignments
from schemas import codec
from schemas.messages import RecorderControl, RecorderSessions
from services.bus import QueryError
from services.recorder.naming import check_name


def _ask(node, msg: RecorderControl | None, timeout: float) -> RecorderSessions:
    if msg is not None:
        check_allowed(node, "recorder/control", f"{msg.action} a recording", ask=True)
    try:
        answers = node.get("recorder/control", RecorderSessions, timeout=timeout, payload=msg)
    except QueryError as exc:
        raise CommandError(f"the recorder refused: {exc}") from None
    if not answers:
        raise CommandError(f"no recorder answered on {node.key('recorder/control')} (is it running? `lab status`)")
    return answers[0][1]


def _source() -> str:
    return f"lab-cli@{socket.gethostname()}"[:64]


def render_sessions(sessions: list[dict]) -> str:
    head = ("session", "state", "messages", "lost", "MB", "started", "files")
    rows = [head]
    for s in sessions:
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(s["started_t"]))
        rows.append((s["name"], s["state"] + (f" ({s['reason']})" if s["state"] in ("failed", "waiting") else ""),
                     str(s["messages"]), str(s["lost"]), f"{s['bytes'] / 1e6:.2f}", started, ", ".join(s["files"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head) - 1)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:-1], widths)) + "  " + r[-1] for r in rows)


def cmd_start(args: argparse.Namespace) -> int:
    if args.name is not None:
        try:
            check_name(args.name)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    params = parse_assignments(args.param or [], "--param")
    msg = RecorderControl(t=time.time(), action="start", name=args.name, params=params or None, source=_source())
    with cli_node() as node:
        reply = _ask(node, msg, args.timeout)
    session = reply.sessions[0]
    note = f" (a session named {args.name} exists)" if args.name and session["name"] != args.name else ""
    print(f"recording {session['name']} to {session['files'][-1]}{note}")
    return 0


def cmd_stop(args: argparse.Namespace) -> int:
    with cli_node() as node:
        reply = _ask(node, RecorderControl(t=time.time(), action="stop", source=_source()), args.timeout)
    s = reply.sessions[0]
    print(f"stopped {s['name']}: {s['messages']} messages, {s['lost']} lost by sequence gaps, "
          f"{s['bytes'] / 1e6:.2f} MB in {', '.join(s['files'])}")
    for what in ("gaps", "late", "restarts", "duplicates", "rejected"):
        if s.get(what):  # sessions of an older recorder have only the gaps
            print(f"{what}: " + ", ".join(f"{k}={v}" for k, v in s[what].items()))
    if s.get("replayed"):
        print(f"replayed: {s['replayed']} messages, filed apart (replay/<key>)")
    if s.get("write_errors"):
        print(f"write errors: {s['write_errors']}; {s.get('unwritten', 0)} messages arrived but are in no file "
              f"(the counts above are what the files hold)" + (f": {s['reason']}" if s["state"] == "failed" else ""))
    if s.get("arrival_logged"):
        print(f"logged at arrival: {s['arrival_logged']} messages carried no router timestamp")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    with cli_node() as node:
        try:
            answers = node.get("recorder/sessions", RecorderSessions, timeout=args.timeout)
        except QueryError as exc:
            raise CommandError(f"the recorder answered with an error: {exc}") from None
    if not answers:
        raise CommandError("no recorder answered on lab/recorder/sessions (is it running? `lab status`)")
    reply = answers[0][1]
    if args.json:
        print(json.dumps(codec.to_dict(reply), indent=2))
    else:
        if reply.sessions:
            print(render_sessions(reply.sessions))
        else:
            print(f"no sessions since the recorder started (recordings go to {reply.directory})")
        listed = {f for s in reply.sessions for f in s["files"]}
        older = [f for f in reply.on_disk or [] if f["file"] not in listed]
        if older:
            print(f"\nother files in {reply.directory}:")
            for f in older:
                stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(f["modified_t"]))
                print(f"  {f['file']}  {f['bytes'] / 1e6:.2f} MB  {stamp}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="start, stop and list recording sessions (MCAP)")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    start = verbs.add_parser("start", help="start a session")
    start.add_argument("--name", help="session name (default: the start time); files are NAME.mcap, NAME.part2.mcap …")
    start.add_argument("--param", action="append", metavar="K=V", help="a parameter kept in the session's metadata (repeatable)")
    stop = verbs.add_parser("stop", help="stop the session and finalize its file")
    listing = verbs.add_parser("list", help="the recorder's sessions, newest first")
    listing.add_argument("--json", action="store_true", help="print the answer as JSON")
    for q in (start, stop, listing):
        q.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the recorder (default 3)")
    start.set_defaults(func=cmd_start)
    stop.set_defaults(func=cmd_stop)
    listing.set_defaults(func=cmd_list)
