"""The bus as a command-line tool sees it: a client session that announces nothing and fails
within a few seconds when no router answers (instead of waiting, as services do)."""

from __future__ import annotations

import dataclasses
import os

from services.bus import BusSettings, Node

CLI_CONNECT_TIMEOUT_S = 3.0
DEFAULT_IDENTITY = "operator"  # a person at the CLI; LAB_IDENTITY names another (viewer, a person)


def cli_node(name: str = "lab-cli", env=None) -> Node:
    """A Node for a `lab` subcommand, configured from ZENOH_* / LAB_PREFIX like the services."""
    bus = BusSettings.from_env(os.environ if env is None else env)
    if bus.secure and bus.identity is None:
        bus = dataclasses.replace(bus, identity=DEFAULT_IDENTITY)
    bus.check_identity(name)
    return Node(name, bus, announce=False, handle_signals=False, connect_timeout_s=CLI_CONNECT_TIMEOUT_S)
