"""`lab certs init [--dir D] [--host NAME ...]`, `lab certs issue NAME --role operator|viewer`,
`lab certs list [--json]`, `lab certs check NAME`: the lab's certificate authority and the
identities it signs (services.identity does the work). The directory is LAB_CERTS_DIR (default
`<state dir>/certs`). It prints names, roles, dates and paths — never a key.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
from pathlib import Path

from ops import CommandError
from ops.registry import SERVICES
from services import identity
from services.identity import IdentityError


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
    if args.name in SERVICES:
        raise CommandError(f"{args.name!r} is a service's identity; `lab certs init` makes it")
    if identity.lab_identities(()).get(args.name, args.role) != args.role:
        raise CommandError(f"{args.name!r} is the lab's shared {args.name} identity; it keeps role {args.name}")
    try:
        found = identity.issue(directory, args.name, args.role, days=args.days, replace=args.replace)
    except IdentityError as exc:
        raise CommandError(str(exc)) from None
    print(f"issued {found.name} (role {found.role}, expires {found.not_after:%Y-%m-%d}): "
          f"{found.cert_path} and {found.key_path} — hand both to {found.name}, with {identity.cert_path(directory, 'ca')}")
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
    listing = verbs.add_parser("list", help="each identity, its role and expiry, and whether it is usable")
    listing.add_argument("--json", action="store_true", help="print the list as JSON")
    check = verbs.add_parser("check", help="the check a service makes of its identity at start")
    check.add_argument("name", help="the identity to check")
    for q in (init, issue, listing, check):
        q.add_argument("--dir", help="the certificates directory (default LAB_CERTS_DIR, or <state dir>/certs)")
    init.set_defaults(func=cmd_init)
    issue.set_defaults(func=cmd_issue)
    listing.set_defaults(func=cmd_list)
    check.set_defaults(func=cmd_check)
