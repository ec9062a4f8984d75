"""`lab certs init [--dir D] [--host NAME ...]`, `lab certs issue NAME --role operator|viewer`,
`lab certs renew NAME`,
`lab certs list [--json]`, `lab certs check NAME`, `lab certs bundle WHAT... --out DIR`: the
lab's certificate authority and the identities it signs (services.identity does the work). The
directory is LAB_CERTS_DIR (default `<state dir>/certs`). It prints names, roles, dates and
paths — never a key. A bundle is what one lab computer (ops/deploy/computerN.yaml) or container
needs: the CA's certificate, never its key, and the identities it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from ops import CommandError
from ops.registry import SERVICES
from services import identity
from services.identity import IdentityError

CONNECT_TIMEOUT_S = 3.0  # a config for a person's tool: a missing router is an error within seconds

DEPLOY = Path(__file__).resolve().parent / "deploy"
COMPUTER = re.compile(r"^computer[0-9]+$")
PEOPLE = ("operator", "viewer")  # in every computer's bundle: its router admits only the people it holds
EVERY = "all"  # every usable identity of the CA's directory (the one machine in compose.yaml)
# a service a lab computer runs: `extends: {file: services.yaml, service: NAME}` in its file
_EXTENDS = re.compile(r"extends:\s*\{\s*file:\s*services\.yaml\s*,\s*service:\s*([a-z][a-z0-9_-]*)\s*\}")


def computer_services(compose_text: str, services: Iterable[str]) -> list[str]:
    """The services a lab computer's compose file runs, in the file's order: the ones it extends
    from services.yaml that have an identity (one-shots such as `recordings` have none)."""
    known = set(services)
    return list(dict.fromkeys(n for n in _EXTENDS.findall(compose_text) if n in known))


def lab_computers(deploy: Path = DEPLOY) -> dict[str, list[str]]:
    """computerN -> the services ops/deploy/computerN.yaml runs."""
    return {f.stem: computer_services(f.read_text(), SERVICES) for f in sorted(deploy.glob("computer*.yaml"))
            if COMPUTER.match(f.stem)}


def bundle_names(what: Sequence[str], computers: Mapping[str, Sequence[str]],
                 every: Sequence[str] = ()) -> tuple[list[str], str | None]:
    """The identities a bundle of ``what`` holds, and the computer it is for (None: names only).
    A computer stands for its services and the shared people (operator, viewer); `all` for
    ``every`` (the usable identities of the CA's directory); any other word is an identity's
    name. One computer per bundle, since its router's certificate names that computer."""
    named = [w for w in what if COMPUTER.match(w)]
    unknown = [w for w in named if w not in computers]
    if unknown:
        raise CommandError(f"{unknown[0]}: no such lab computer (ops/deploy has {', '.join(sorted(computers)) or 'none'})")
    if len(set(named)) > 1:
        raise CommandError(f"one computer per bundle, not {', '.join(dict.fromkeys(named))}: "
                           "each router's certificate names its own computer")
    names: list[str] = []
    for w in what:
        names += [*computers[w], *PEOPLE] if w in computers else list(every) if w == EVERY else [w]
    if not names:
        raise CommandError("nothing to bundle: name a computer, identities, or all")
    return list(dict.fromkeys(names)), (named[0] if named else None)


def _dir(args: argparse.Namespace) -> Path:
    return Path(args.dir).expanduser() if args.dir else identity.certs_dir(os.environ)


def cmd_init(args: argparse.Namespace) -> int:
    directory = _dir(args)
    try:
        made_ca, issued = identity.init(directory, SERVICES, hostname=socket.gethostname(), hosts=args.host or ())
        router = identity.check_identity(directory, "router")
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"{'made the lab CA' if made_ca else 'kept the lab CA'} in {directory}")
    print(f"issued: {', '.join(issued)}" if issued else "every identity exists; nothing issued")
    names = set(router.dns_names) | set(router.ip_addresses)
    absent = [h for h in identity.router_hosts(socket.gethostname(), args.host or ()) if h not in names]
    if absent:
        print(f"note: the router's certificate does not name {', '.join(absent)}; to add them, move "
              f"{router.cert_path.name} and {router.key_path.name} away and run `lab certs init` again with --host")
    return 0


def cmd_issue(args: argparse.Namespace) -> int:
    directory = _dir(args)
    if identity.lab_identities(SERVICES).get(args.name) == "service":
        raise CommandError(f"{args.name!r} is a service's or tool's identity; `lab certs init` makes it")
    if identity.lab_identities(()).get(args.name, args.role) != args.role:
        raise CommandError(f"{args.name!r} is the lab's shared {args.name} identity; it keeps role {args.name}")
    try:
        found = identity.issue(directory, args.name, args.role, days=args.days, replace=args.replace)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"issued {found.name} (role {found.role}, expires {found.not_after:%Y-%m-%d}): "
          f"{found.cert_path} and {found.key_path} — hand both to {found.name}, with {identity.cert_path(directory, 'ca')}")
    return 0


def cmd_renew(args: argparse.Namespace) -> int:
    directory = _dir(args)
    try:
        found = identity.renew(directory, args.name, days=args.days)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"renewed {found.name} (role {found.role}, expires {found.not_after:%Y-%m-%d}) with a new key: "
          f"{found.cert_path}; restart what presents it (a person's: hand both files over again)")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    directory = _dir(args)
    listed = identity.list_identities(directory)
    if args.json:
        print(json.dumps([{"name": i.name, "role": i.role, "expires": i.not_after.isoformat() if i.not_after else None,
                           "ok": i.problem is None, "problem": i.problem} for i in listed], indent=2))
        return 0
    if not listed:
        print(f"no identities in {directory} (`lab certs init` makes them)")
        return 0
    width = max(len(i.name) for i in listed)
    for i in listed:
        expires = f"{i.not_after:%Y-%m-%d}" if i.not_after else "?"
        print(f"{i.name:<{width}}  {i.role or '?':<8}  expires {expires}  {i.problem or 'ok'}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    try:
        found = identity.check_identity(_dir(args), args.name)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"{found.name}: ok (role {found.role}, expires {found.not_after:%Y-%m-%d})")
    return 0


def cmd_bundle(args: argparse.Namespace) -> int:
    directory = _dir(args)
    every = [i.name for i in identity.list_identities(directory) if i.problem is None] if EVERY in args.what else []
    names, computer = bundle_names(args.what, lab_computers(), every)
    hosts = args.host or []
    if computer and "router" in names and not hosts:
        raise CommandError(f"{computer}'s router is dialled by its host name: give it with --host "
                           f"(the {computer.upper()}_HOST of the env files)")
    if hosts and "router" not in names:
        raise CommandError("--host names the router's host, but the bundle has no router")
    out = Path(args.out).expanduser()
    try:
        identity.bundle(directory, out, names, hosts=hosts)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"bundled {', '.join(names)} and the lab CA's certificate (not its key) in {out}")
    if hosts:
        print(f"router: a certificate of its own for this bundle, naming {', '.join(hosts)}")
    print(f"copy {out} to {computer or 'the machine that runs them'} over a channel others cannot read; "
          "there it belongs to the user the services run as (uid 1000 in the image), keys 0600")
    return 0


def cmd_zenoh_config(args: argparse.Namespace) -> int:
    """A zenoh config file presenting NAME's certificate, for the zenoh CLI or any zenoh program."""
    from services.bus import BusSettings

    directory = _dir(args).resolve()  # the file names the certificates wherever it is used from
    try:
        identity.check_identity(directory, args.name)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    bus = BusSettings.from_env({"ZENOH_CONNECT": args.connect, "LAB_CERTS_DIR": str(directory), "LAB_IDENTITY": args.name})
    text = str(bus.zenoh_config(int(CONNECT_TIMEOUT_S * 1000), name=args.name)) + "\n"  # paths to the files, no key
    if args.out is None:
        print(text, end="")
        return 0
    Path(args.out).expanduser().write_text(text)
    print(f"wrote {args.out}: {args.name}'s certificate to {bus.describe()['connect'][0]} (zenoh --config {args.out} ...)")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="the lab's certificate authority and identities")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    init = verbs.add_parser("init", help="make the lab CA if absent and every missing identity (never overwrites)")
    init.add_argument("--host", action="append", metavar="NAME",
                      help="another name or address clients dial the router by (repeatable)")
    issue = verbs.add_parser("issue", help="issue an identity for a person")
    issue.add_argument("name", help="the person's identity name (the certificate's CN)")
    issue.add_argument("--role", choices=identity.PERSON_ROLES, required=True, help="what the person may do")
    issue.add_argument("--days", type=int, default=identity.IDENTITY_DAYS,
                       help=f"validity in days (default {identity.IDENTITY_DAYS})")
    issue.add_argument("--replace", action="store_true", help="replace an existing identity of that name (a new key)")
    renewing = verbs.add_parser("renew", help="issue an identity again (new key, same role and names), e.g. before it expires")
    renewing.add_argument("name", help="the identity to renew: a service, a tool or a person")
    renewing.add_argument("--days", type=int, default=identity.IDENTITY_DAYS,
                          help=f"validity in days (default {identity.IDENTITY_DAYS})")
    listing = verbs.add_parser("list", help="each identity, its role and expiry, and whether it is usable")
    listing.add_argument("--json", action="store_true", help="print the list as JSON")
    check = verbs.add_parser("check", help="the check a service makes of its identity at start")
    check.add_argument("name", help="the identity to check")
    bundled = verbs.add_parser("bundle", help="copy what a lab computer needs (the CA's certificate, its identities) to a directory")
    bundled.add_argument("what", nargs="+", metavar="WHAT",
                         help="a lab computer (computer1: the services of ops/deploy/computer1.yaml, and operator, "
                              "viewer), identity names, or all")
    bundled.add_argument("--out", required=True, metavar="DIR", help="the bundle's directory (made 0700 if absent)")
    bundled.add_argument("--host", action="append", metavar="NAME",
                         help="the computer's host name or address, for its router's certificate (repeatable)")
    zconf = verbs.add_parser("zenoh-config", help="a zenoh config file presenting an identity (for the zenoh CLI)")
    zconf.add_argument("name", help="the identity to present, e.g. viewer")
    zconf.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the router (default tcp/127.0.0.1:7447; carried over TLS)")
    zconf.add_argument("--out", metavar="FILE", help="write it here (name it .json5) instead of printing it")
    for q in (init, issue, renewing, listing, check, bundled, zconf):
        q.add_argument("--dir", help="the certificates directory (default LAB_CERTS_DIR, or <state dir>/certs)")
    init.set_defaults(func=cmd_init)
    issue.set_defaults(func=cmd_issue)
    renewing.set_defaults(func=cmd_renew)
    listing.set_defaults(func=cmd_list)
    check.set_defaults(func=cmd_check)
    bundled.set_defaults(func=cmd_bundle)
    zconf.set_defaults(func=cmd_zenoh_config)
