"""`lab config [SERVICE ...]` lists every setting of every service — variable, default, what it
allows, what it means — read from the services' config classes (`<Name>Config.from_env`, run on
an environment that records what it is asked: `SettingsRecorder`), so the list cannot drift from
the code. `--json` for scripts; `--write-docs` writes docs/settings.md, which a test holds to the
code. It starts nothing and reads no real environment.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from dataclasses import asdict
from pathlib import Path

from ops import CommandError
from ops.registry import SERVICES
from services.bus.settings import BusSettings, Setting, SettingsRecorder, env_log_level
from services.bus.watchdog import LivenessSettings

DOCS_PAGE = Path(__file__).resolve().parent.parent / "docs" / "settings.md"
EVERY_SERVICE = "every service"
# shown instead of this machine's home directory, so the page is the same everywhere
STATE_HOME = {"XDG_STATE_HOME": "$XDG_STATE_HOME"}


def settings_of(service: str) -> list[Setting]:
    """What ``service``'s config class reads (EVERY_SERVICE: the bus and logging settings)."""
    recorder = SettingsRecorder(STATE_HOME)
    if service == EVERY_SERVICE:
        recorder = SettingsRecorder({**STATE_HOME, "LAB_TRANSPORT": "tls"})  # so the tls settings show too
        BusSettings.from_env(recorder)
        env_log_level(recorder)
        LivenessSettings.from_env(recorder)
    else:
        config_class = getattr(importlib.import_module(SERVICES[service]), service.capitalize() + "Config", None)
        if config_class is None:
            return []
        config_class.from_env(recorder)
    return list(recorder.seen.values())


def all_settings(services: list[str] | None = None) -> dict[str, list[Setting]]:
    names = services or [EVERY_SERVICE, *SERVICES]
    for name in names:
        if name != EVERY_SERVICE and name not in SERVICES:
            raise CommandError(f"no service named {name!r}; known: {', '.join(SERVICES)}")
    return {name: settings for name in names if (settings := settings_of(name))}


def _default(s: Setting) -> str:
    if s.default is None:
        return "(unset)"
    if isinstance(s.default, (dict, list)):
        return json.dumps(s.default)
    return str(s.default).lower() if isinstance(s.default, bool) else str(s.default)


def render_markdown(table: dict[str, list[Setting]]) -> str:
    out = ["# Settings", "",
           "Every variable each service reads at start, generated from the services' config classes by",
           "`lab config --write-docs` (a test fails when this page and the code differ). A bad value stops",
           "the service at start with a message naming the variable (exit status 2).", ""]
    for service, settings in table.items():
        out += [f"## {service}", "", "| variable | default | allowed | meaning |", "|---|---|---|---|"]
        for s in settings:
            allowed = s.allowed.replace("|", "\\|") or s.kind
            out.append(f"| `{s.name}` | `{_default(s)}` | {allowed} | {s.doc.replace('|', chr(92) + '|')} |")
        out.append("")
    return "\n".join(out)


def _print_text(table: dict[str, list[Setting]]) -> None:
    for service, settings in table.items():
        print(f"{service}:")
        width = max(len(s.name) for s in settings)
        for s in settings:
            allowed = f" [{s.allowed}]" if s.allowed else ""
            print(f"  {s.name:<{width}}  = {_default(s)}{allowed}  {s.doc}")


def cmd_config(args: argparse.Namespace) -> int:
    if args.write_docs:
        DOCS_PAGE.write_text(render_markdown(all_settings()))
        print(f"wrote {DOCS_PAGE}", file=sys.stderr)
        return 0
    table = all_settings(args.service or None)
    if args.json:
        print(json.dumps({service: [asdict(s) for s in settings] for service, settings in table.items()}))
    else:
        _print_text(table)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="every setting of every service: default, range, meaning")
    p.add_argument("service", nargs="*", help=f"only these ({', '.join(SERVICES)})")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--write-docs", action="store_true", help=f"write {DOCS_PAGE.relative_to(DOCS_PAGE.parent.parent)}")
    p.set_defaults(func=cmd_config)
