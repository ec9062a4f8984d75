"""`lab health [SERVICE]`: is this one service up on the bus? For people and scripts; a
container's healthcheck reads the health file its service keeps with the same meaning, for the
price of a `stat` instead of a Python start (services/bus/watchdog.py, docs/deploy.md).

It asks the service's status queryable `lab/service/<name>/status` through the router named by
ZENOH_CONNECT (as every service does) and exits 0 when the service answers with health "ok"
(or "degraded" with `--degraded-ok`), 1 otherwise, printing one line either way (the line the
health file holds too). SERVICE defaults to `$LAB_SERVICE`, which the image's
containers set. Beside a router (ZENOH_LISTEN set, as in the router's container) it asks that
router on loopback rather than listening itself or asking the routers it links to; with several
answers (every lab computer runs a "router") the one from this host (container) wins. Over TLS
it presents the certificate of `$LAB_SERVICE` (the container's own service, whose certificate is
the one the container holds) unless LAB_IDENTITY names another; without LAB_SERVICE, a person's
(the operator's), like every `lab` command. Reading a status is open to every identity. It only
reads: it never puts, declares or changes anything on the bus, and it gives up within its
timeout instead of waiting for a router, so a hung bus cannot hang its caller.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import sys
import time

from ops import CommandError
from ops.client import cli_node
from schemas.messages import ServiceStatus
from services.bus import BusUnavailable, QueryError, SettingsError
from services.bus.watchdog import status_line


def check(node, service: str, timeout_s: float, degraded_ok: bool) -> tuple[bool, str]:
    """(healthy, one line saying why) for ``service``, from its status queryable."""
    key = f"service/{service}/status"
    try:
        answers = [s for _k, s in node.get(key, ServiceStatus, timeout=timeout_s) if s.service == service]
    except QueryError as exc:
        return False, f"{service}: {node.key(key)} answered with an error: {exc}"
    if not answers:
        return False, f"{service}: no answer on {node.key(key)} within {timeout_s:.1f} s"
    here = [s for s in answers if s.detail.get("host") == socket.gethostname()]
    status = (here or answers)[0]
    line = status_line(status)
    healthy = status.health == "ok" or (degraded_ok and status.health == "degraded")
    return healthy, line


def probe_env(env, connect: str | None = None) -> dict[str, str]:
    """The bus settings of the probe: a client that never listens, connected to ``connect``, or
    beside a router (ZENOH_LISTEN set) to that router's first TCP listener on loopback; in a
    service's container, presenting that service's certificate."""
    probe = {k: v for k, v in env.items() if k not in ("ZENOH_LISTEN", "ZENOH_MODE")}
    if not env.get("LAB_IDENTITY", "").strip() and env.get("LAB_SERVICE", "").strip():
        probe["LAB_IDENTITY"] = env["LAB_SERVICE"].strip()
    listen = env.get("ZENOH_LISTEN", "").split(",")[0].strip()
    if connect:
        probe["ZENOH_CONNECT"] = connect
    elif listen.startswith("tcp/"):
        host, port = listen[4:].split("#")[0].rsplit(":", 1)
        host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host, host)
        probe["ZENOH_CONNECT"] = f"tcp/{host}:{port}"
    return probe


def cmd_health(args: argparse.Namespace) -> int:
    service = args.service or os.environ.get("LAB_SERVICE", "")
    if not service:
        raise CommandError("name the service (lab health SERVICE) or set LAB_SERVICE")
    if not re.fullmatch(r"[A-Za-z0-9_-]+", service):
        raise CommandError(f"{service!r} is not a service name (letters, digits, '_' and '-')")
    started = time.monotonic()
    with cli_node("lab-health", env=probe_env(os.environ, args.connect)) as node:
        remaining = max(0.2, args.timeout - (time.monotonic() - started))
        healthy, line = check(node, service, remaining, args.degraded_ok)
    print(line)
    return 0 if healthy else 1


def _arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("service", nargs="?", help="service name (default: $LAB_SERVICE)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the answer (default 3)")
    p.add_argument("--connect", help="router endpoint to ask (default: ZENOH_CONNECT, or the local router's listener)")
    p.add_argument("--degraded-ok", action="store_true", help="count health 'degraded' as healthy too")
    p.set_defaults(func=cmd_health)
    return p


def add_parser(sub: argparse._SubParsersAction) -> None:
    _arguments(sub.add_parser("health", help="exit 0 if SERVICE answers its status query with health ok"))


def main(argv: list[str] | None = None) -> int:
    """`python -m ops.health` — the same command without loading every other `lab` subcommand
    (some import the filters and scipy: 1.5 s of CPU per probe instead of 0.3-0.4 s)."""
    args = _arguments(argparse.ArgumentParser(prog="lab health", description=__doc__.split("\n")[0])).parse_args(argv)
    try:
        return cmd_health(args)
    except (CommandError, BusUnavailable, SettingsError) as exc:
        print(f"lab health: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
