"""`lab history KEY [--since -30 | --start T0 --end T1] [--json]`: a key's recent samples from
the recorder's ring buffer (a get on `lab/history/<key>?since=-30`), printed oldest first, one
line each with the time the recorder received it. Long answers come in pages (the recorder cuts
a reply below the payload limit and says where to go on); this follows them. It only asks.
"""

from __future__ import annotations

import argparse
import json
import time

from ops import CommandError
from ops.client import cli_node
from ops.topics import relative_key
from schemas.messages import History
from services.bus import QueryError

MAX_PAGES = 1000


def selector(key: str, since: float | None, start: str | None, end: str | None) -> str:
    params = []
    if since is not None:
        if since > 0:
            since = -since  # `--since 30` means the same as `--since -30`
        params.append(f"since={since:g}")
    if start is not None:
        params.append(f"start={start}")
    if end is not None:
        params.append(f"end={end}")
    return f"history/{key}" + ("?" + ";".join(params) if params else "")


def fetch(node, key: str, since: float | None, start: str | None, end: str | None, timeout: float) -> dict[str, list[dict]]:
    """Samples per key, oldest first, following truncated replies page by page."""
    out: dict[str, list[dict]] = {}
    pending = [(key, since, start)]
    pages = 0
    while pending:
        k, s, st = pending.pop(0)
        try:
            answers = node.get(selector(k, s, st, end), History, timeout=timeout)
        except QueryError as exc:
            raise CommandError(f"the recorder refused: {exc}") from None
        if not answers:
            raise CommandError(f"no recorder answered on {node.key('history/' + k)} (is it running? `lab status`)")
        for _rel, reply in answers:
            samples = out.setdefault(reply.key, [])
            if samples and reply.samples and reply.samples[0]["received_t"] <= samples[-1]["received_t"]:
                reply.samples[:] = [x for x in reply.samples if x["received_t"] > samples[-1]["received_t"]]
            samples.extend(reply.samples)
            if reply.truncated and reply.next_start_t is not None:
                pending.append((reply.key, None, repr(reply.next_start_t)))
        pages += 1
        if pages > MAX_PAGES:
            raise CommandError(f"more than {MAX_PAGES} pages of history; ask for a shorter window")
    return out


def _stamp(t: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int((t % 1) * 1000):03d}"


def cmd_history(args: argparse.Namespace) -> int:
    if args.since is not None and args.start is not None:
        raise CommandError("give --since or --start, not both")
    since = args.since if (args.since is not None or args.start is not None) else -30.0
    with cli_node() as node:
        key = relative_key(args.key, node.settings.prefix)
        by_key = fetch(node, key, since, args.start, args.end, args.timeout)
        prefix = node.settings.prefix
    if args.json:
        print(json.dumps(by_key, indent=2))
        return 0
    total = 0
    for k in sorted(by_key):
        for sample in by_key[k]:
            label = f"{prefix}/{k} " if len(by_key) > 1 or "*" in key else ""
            print(f"{_stamp(sample['received_t'])} {label}{json.dumps(sample['message'], separators=(',', ':'))}")
            total += 1
    if total == 0:
        print(f"no samples of {prefix}/{key} in that window", flush=True)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("history", help="a key's recent samples from the recorder's ring buffer")
    p.add_argument("key", help="e.g. pose/box (wildcards allowed)")
    p.add_argument("--since", type=float, default=None, help="seconds back from now, e.g. -30 (the default)")
    p.add_argument("--start", help="window start: Unix seconds (from 2001 on), ISO 8601 (the recorder's local time "
                                   "without an offset), or negative seconds back from now")
    p.add_argument("--end", help="window end (exclusive), same forms")
    p.add_argument("--json", action="store_true", help="print {key: [samples]} as JSON")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the recorder (default 3)")
    p.set_defaults(func=cmd_history)
