"""The bus as a command-line tool sees it: a client session that announces nothing and fails
within a few seconds when no router answers (instead of waiting, as services do)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

from ops import CommandError
from services.bus import BusSettings, Node

CLI_CONNECT_TIMEOUT_S = 3.0
DEFAULT_IDENTITY = "operator"  # a person at the CLI; LAB_IDENTITY names another (viewer, a person)


def person_bus(env: Mapping[str, str]) -> BusSettings:
    """Bus settings for a person's tool (a `lab` command, the launcher): from ZENOH_* / LAB_*
    like the services, presenting the operator's certificate unless LAB_IDENTITY names another."""
    bus = BusSettings.from_env(env)
    return dataclasses.replace(bus, identity=DEFAULT_IDENTITY) if bus.secure and bus.identity is None else bus


def cli_node(name: str = "lab-cli", env=None) -> Node:
    """A Node for a `lab` subcommand; a bad certificate is a one-line SettingsError."""
    bus = person_bus(os.environ if env is None else env)
    bus.check_identity(name)
    return Node(name, bus, announce=False, handle_signals=False, connect_timeout_s=CLI_CONNECT_TIMEOUT_S)


def check_allowed(node: Node, key: str, doing: str, *, ask: bool = False) -> None:
    """CommandError "refused: identity viewer may not …" when the lab's access control will drop
    this node's put on (``ask``: get of) the relative ``key``; zenoh itself drops it without a word."""
    why = refusal(node.settings, key, ask=ask)
    if why:
        raise CommandError(f"refused: identity {node.settings.identity} may not {doing}: {why} "
                           "(LAB_IDENTITY names the certificate to present)")


def refusal(bus: BusSettings, key: str, *, ask: bool = False) -> str | None:
    """Why the access control drops a put on (``ask``: a get of) the relative ``key`` by the
    identity ``bus`` presents, or None when it passes (or the bus is plain)."""
    import schemas
    from services.acl import may_ask, may_put, writers_of
    from services.identity import check_identity

    if not bus.secure:
        return None
    topics = schemas.topics()
    role = check_identity(bus.certs_dir, bus.identity).role
    if (may_ask if ask else may_put)(topics, key, bus.identity, role):
        return None
    who = [n for t in topics if t.key == key for n in t.asked_by] if ask else writers_of(topics, key)
    return f"role {role}; only {' or '.join(who) or 'nobody'} may"
