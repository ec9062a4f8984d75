"""`lab status [SERVICE]`: the live services (by liveliness token) and what each says of itself.

Without SERVICE it prints one line per service that fits 100 columns: name, health, uptime and
the one or two facts that tell whether the service does its job — the controller's mode and
reason, the radio's links and e-stop, the device links' line rate, whether the recorder
records — and the last error, if any. `lab status SERVICE` lays that service's whole status out
as indented `key: value` lines; `--json` prints the raw statuses for scripts. It only reads: a
get on `service/*/status` and the `alive/*` tokens.

The bus is imported inside the functions that use it, so that `lab status --help` costs an
interpreter start and argparse, not zenoh and the schemas.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

from ops import CommandError

WIDTH = 100  # columns of a `lab status` line


def collect(node, timeout: float = 2.0) -> list[dict]:
    """One row per live service: its status, or health 'no answer' when it did not reply."""
    from schemas import codec
    from schemas.messages import ServiceStatus
    from services.bus import QueryError

    try:
        answers = [s for _k, s in node.get("service/*/status", ServiceStatus, timeout=timeout, every_answer=True)]
    except QueryError:
        answers = []
    # After the statuses: a service declares its token before it says "ok", so one that said so
    # is seen alive too, not "ok, no token" while it starts.
    alive = node.alive(timeout=timeout)
    rows = []
    for name in sorted(set(alive) | {s.service for s in answers}):
        mine = sorted((s for s in answers if s.service == name), key=lambda s: str(s.detail.get("host", "")))
        for status in mine or [None]:
            row = codec.to_dict(status) if status else {"service": name, "health": "no answer"}
            row["alive"] = name in alive
            if len(mine) > 1:  # one router per lab computer: each says which it is
                row["label"] = f"{name}@{status.detail.get('host', '?')}"
            rows.append(row)
    return rows


# --- one line per service ----------------------------------------------------------------------


def uptime(seconds: float | None) -> str:
    """42 s, 12 min, 3 h 05 min, 2 d 04 h."""
    if seconds is None:
        return "-"
    s = int(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min"
    if s < 86400:
        return f"{s // 3600} h {s % 3600 // 60:02d} min"
    return f"{s // 86400} d {s % 86400 // 3600:02d} h"


def _rate(count: object, uptime_s: object) -> str | None:
    """A counter as a mean rate since the service started."""
    if not isinstance(count, (int, float)) or not isinstance(uptime_s, (int, float)) or uptime_s <= 0:
        return None
    hz = count / uptime_s
    return f"{hz:.0f}" if hz >= 10 else f"{hz:.1f}"


def _estop(estop: object) -> str | None:
    if not isinstance(estop, dict):
        return None
    return f"E-STOP ENGAGED: {estop.get('reason')}" if estop.get("engaged") else "e-stop released"


def _controller(d: dict, row: dict) -> list[str]:
    facts = []  # an engaged e-stop shows in the mode's reason ("e-stop engaged: ...")
    mode, reason = d.get("mode"), d.get("reason")
    if mode:
        facts.append(f"{mode}: {reason}" if reason and reason != mode else str(mode))
    if d.get("law"):
        facts.append(f"law {d['law']}")
    return facts


def _radio(d: dict, row: dict) -> list[str]:
    facts = []
    links = d.get("links")
    if isinstance(links, dict) and links:
        up = sum(1 for link in links.values() if isinstance(link, dict) and link.get("connected"))
        robots = d.get("robots") if isinstance(d.get("robots"), dict) else {}
        cut = [name for name, robot in robots.items() if isinstance(robot, dict) and robot.get("link") != "connected"]
        facts.append(f"links {up}/{len(links)} up" + (f" (down: {', '.join(cut)})" if cut else ""))
    estop = _estop(d.get("estop"))
    if estop:
        facts.append(estop)
    return facts


def _device(d: dict, row: dict) -> list[str]:
    """uwb and force: is the serial link up, how fast do its lines come, what went stale."""
    facts = []
    link = d.get("link")
    if isinstance(link, dict):
        if link.get("connected"):
            rate = _rate(link.get("lines_in"), row.get("uptime_s"))
            facts.append("link up" + (f", {rate} lines/s" if rate else ""))
        else:
            facts.append("link down")
    stale = [name for group in ("bodies", "plates") if isinstance(d.get(group), dict)
             for name, body in d[group].items() if isinstance(body, dict) and body.get("stale")]
    if stale:
        facts.append(f"stale: {', '.join(stale)}")
    return facts


def _recorder(d: dict, row: dict) -> list[str]:
    if "recording" not in d:
        return []
    lost = d.get("lost") or 0
    if d["recording"]:
        facts = [f"recording {d['recording']}", f"{d.get('session_messages', 0):,} msgs"]
    else:
        facts = ["not recording"]
    if lost:
        facts.append(f"{lost:,} lost")
    return facts


def _router(d: dict, row: dict) -> list[str]:
    facts = []
    if d.get("listen"):
        facts.append("listening " + ", ".join(map(str, d["listen"])))
    if "linked_routers" in d:
        facts.append(f"{d['linked_routers']} routers linked")
    if d.get("peers"):
        facts.append(str(d["peers"]))
    return facts


def _sim(d: dict, row: dict) -> list[str]:
    if d.get("mode") == "replay":
        facts = [f"replaying {os.path.basename(str(d.get('replay')))}"]
        if isinstance(d.get("replay_time_s"), (int, float)):
            facts.append(f"at {d['replay_time_s']:.0f} s" + (", done" if d.get("done") else ""))
    elif d.get("mode") == "simulate":
        facts = [f"simulating {d.get('scenario')} seed {d.get('seed')}"]
        if isinstance(d.get("sim_time_s"), (int, float)):
            rate = d.get("rate")
            facts.append(f"sim time {d['sim_time_s']:.0f} s" + (f" at {rate:g}x" if rate not in (None, 1, 1.0) else ""))
    else:
        facts = []
    if d.get("waiting_for"):
        facts.append(f"waiting for {', '.join(d['waiting_for'])}")
    return facts


def _foxglove(d: dict, row: dict) -> list[str]:
    if d.get("url"):
        return [f"serving {d['url']}", f"{d['channels']} channels" if "channels" in d else ""]
    return [d["problem"]] if d.get("problem") else []  # a port in use: where it cannot serve


# service -> the facts of its status detail that `lab status` shows on its line
FACTS: dict[str, Callable[[dict, dict], list[str]]] = {
    "controller": _controller,
    "radio": _radio,
    "uwb": _device,
    "force": _device,
    "foxglove": _foxglove,
    "recorder": _recorder,
    "router": _router,
    "sim": _sim,
}


def last_error(row: dict) -> str | None:
    """The error a service reports now (or last), wherever in its detail it keeps it."""
    d = row.get("detail") or {}
    links = [d.get("link")] + (list(d["links"].values()) if isinstance(d.get("links"), dict) else [])
    candidates = [d.get("error"), d.get("path_error"), d.get("params_error"), d.get("last_rejection"),
                  *(link.get("last_error") for link in links if isinstance(link, dict)),
                  (d.get("estop") or {}).get("problem") if isinstance(d.get("estop"), dict) else None,
                  (d.get("state_file") or {}).get("error") if isinstance(d.get("state_file"), dict) else None,
                  d.get("status_refresh")]
    for text in candidates:
        if text:
            return " ".join(str(text).split())  # one line
    errors = (row.get("counters") or {}).get("errors")
    return f"{errors} errors counted" if errors else None


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: max(0, width - 1)] + "…"


def summary(row: dict, width: int) -> str:
    """The facts of ``row`` in at most ``width`` characters; an error keeps at least half."""
    facts = "; ".join(f for f in FACTS.get(row["service"], lambda _d, _r: [])(row.get("detail") or {}, row) if f)
    error = last_error(row)
    if not error:
        return _clip(facts, width)
    error = "error: " + error
    if not facts:
        return _clip(error, width)
    room = width - 2  # "; " between them
    if len(facts) + len(error) <= room:
        return f"{facts}; {error}"
    keep = max(room - len(error), room // 2)
    return f"{_clip(facts, keep)}; {_clip(error, room - min(len(facts), keep))}"


def render(rows: list[dict], width: int = WIDTH) -> str:
    """The table `lab status` prints: a header and one line per row, none wider than ``width``."""
    table = [("service", "health", "uptime")]
    for r in rows:
        health = r["health"] if r.get("alive", True) else f"{r['health']}, no token"
        table.append((r.get("label", r["service"]), health, uptime(r.get("uptime_s"))))
    widths = [max(len(line[i]) for line in table) for i in range(3)]
    lead = [f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c:>{widths[2]}}" for a, b, c in table]
    lines = [_clip(lead[0] + "  what", width).rstrip()]
    for head, r in zip(lead[1:], rows):
        room = width - len(head) - 2
        lines.append(_clip(head, width) if room < 10 else f"{head}  {summary(r, room)}".rstrip())
    versions = mixed_versions(rows)
    if versions:
        lines.append(_clip("versions differ: " + versions, width))
    return "\n".join(lines)


def mixed_versions(rows: list[dict]) -> str | None:
    """'0.1.0+gaaa (radio); 0.1.0+gbbb (controller, uwb)' when the services run more than one
    version (a computer not yet upgraded, or rolled back), None when they agree."""
    by_version: dict[str, list[str]] = {}
    for r in rows:
        if r.get("version"):
            by_version.setdefault(r["version"], []).append(r.get("label", r["service"]))
    if len(by_version) < 2:
        return None
    return "; ".join(f"{v} ({', '.join(names)})" for v, names in sorted(by_version.items(), key=lambda kv: len(kv[1])))


# --- one service in full -----------------------------------------------------------------------


def _scalar(value: object) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}" if abs(value) < 1e6 else f"{value:.1f}"  # gains to 6 digits; stamps whole
    return str(value)


def _layout(value: object, indent: int) -> list[str]:
    """``value`` as `key: value` lines, nested dicts (and lists of dicts) indented further;
    a list of plain values (or of lists) stays on its key's line."""
    pad = "  " * indent
    lines = []
    if isinstance(value, dict):
        for k, v in value.items():
            if isinstance(v, dict) and v:
                lines.append(f"{pad}{k}:")
                lines.extend(_layout(v, indent + 1))
            elif isinstance(v, list) and any(isinstance(x, dict) for x in v):
                lines.append(f"{pad}{k}:")
                lines.extend(_layout(v, indent + 1))
            else:
                lines.append(f"{pad}{k}: {_inline(v)}")
    elif isinstance(value, list):
        for item in value:
            if isinstance(item, dict) and item:
                sub = _layout(item, indent + 1)
                lines.append(f"{pad}- {sub[0].lstrip()}")
                lines.extend(sub[1:])
            else:
                lines.append(f"{pad}- {_inline(item)}")
    else:
        lines.append(f"{pad}{_inline(value)}")
    return lines


def _inline(value: object) -> str:
    if isinstance(value, dict):
        return "{}" if not value else ", ".join(f"{k}={_inline(v)}" for k, v in value.items())
    if isinstance(value, list):
        return "[" + ", ".join(_inline(v) for v in value) + "]"
    return _scalar(value)


def render_detail(row: dict) -> str:
    """`lab status SERVICE`: a heading line, then counters, detail and config laid out."""
    health = row["health"] if row.get("alive", True) else f"{row['health']} (no liveliness token)"
    head = f"{row.get('label', row['service'])}: {health}"
    if "uptime_s" in row:
        head += f", up {uptime(row['uptime_s'])}"
    if row.get("version"):
        head += f", version {row['version']}"
    lines = [head]
    error = last_error(row)
    if error:
        lines.append(f"error: {error}")
    for section in ("counters", "detail", "config"):
        if row.get(section):
            lines.append(f"{section}:")
            lines.extend(_layout(row[section], 1))
    return "\n".join(lines)


# --- the command -------------------------------------------------------------------------------


def cmd_status(args: argparse.Namespace) -> int:
    import json

    from ops.client import cli_node

    with cli_node() as node:
        rows = collect(node, timeout=args.timeout)
        prefix = node.settings.prefix
    if not rows:
        raise CommandError(f"no live services under '{prefix}/alive/*' (is `lab up` running?)")
    if args.service:
        chosen = [r for r in rows if args.service in (r["service"], r.get("label"))]
        if not chosen:
            raise CommandError(f"no service {args.service!r} answered; live: {', '.join(r.get('label', r['service']) for r in rows)}")
        if args.json:
            print(json.dumps(chosen[0] if len(chosen) == 1 else chosen, indent=2))
        else:
            print("\n\n".join(render_detail(r) for r in chosen))
        return 0 if all(r["health"] == "ok" for r in chosen) else 1
    print(json.dumps(rows, indent=2) if args.json else render(rows))
    return 0 if all(r["health"] == "ok" for r in rows) else 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="one line per live service (health, uptime, what it is doing); SERVICE for its detail")
    p.add_argument("service", nargs="?", help="show this service's whole status, laid out")
    p.add_argument("--json", action="store_true", help="print the raw statuses as JSON (with SERVICE: that one)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers (default 2)")
    p.set_defaults(func=cmd_status)
