"""Runs a zenoh session in router mode: a full zenoh router (clients route through it, routers
link to each other), not a relay of ours. Config from router.json5 beside this file unless ZENOH_CONFIG names
another; ZENOH_LISTEN overrides the listen endpoints and ZENOH_CONNECT links other routers.

The router's liveliness token and status queryable live on a second, client session connected
to the router itself: a client that has just connected does not see a router's own declarations
for about half a second (measured with eclipse-zenoh 1.10.2), while other clients' declarations
reach it at once. So the router shows up like every other service."""

from __future__ import annotations

import dataclasses
import json
import os
from importlib import resources
from pathlib import Path

import zenoh

from services.bus import BusSettings, Node, SettingsError, exit_on_bad_settings, run_service

DEFAULT_CONFIG = Path(str(resources.files("services.router") / "router.json5"))


def router_settings(env) -> BusSettings:
    """Bus settings for the router: mode router whatever ZENOH_MODE says (it is meant for the
    services), the router's own certificate whatever LAB_IDENTITY says, and the lab's router
    config unless ZENOH_CONFIG names another."""
    bus = BusSettings.from_env({**env, "ZENOH_MODE": "router"})
    bus = dataclasses.replace(bus, identity="router")  # its certificate names the addresses clients dial
    if bus.config_file is None:
        bus = dataclasses.replace(bus, config_file=DEFAULT_CONFIG)
    return bus


def lab_access_control(bus: BusSettings) -> dict:
    """Deny by default, the rest from topics.toml (services/router/acl.py), for the services and
    for the people whose valid certificates (their keys need not be here) are in the lab's
    directory when the router starts (a person issued later is let in by a router restart)."""
    from schemas import services, tools, topics
    from services.identity import list_identities
    from services.router.acl import access_control

    people = [p for p in list_identities(bus.certs_dir, need_keys=False) if p.problem is None]
    return access_control(topics(), services=services(), tools=tools(), prefix=bus.prefix,
                          operators=[p.name for p in people if p.role == "operator"],
                          viewers=[p.name for p in people if p.role == "viewer"])


def loopback_endpoint(conf: zenoh.Config) -> str:
    """Where a local client reaches this router: its first TCP listen endpoint, with a wildcard
    address replaced by loopback."""
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # per-mode form: {router: [...], peer: [...]}
        endpoints = endpoints.get("router", [])
    for e in endpoints:
        if e.startswith(("tcp/", "tls/")):
            host, port = e[4:].split("#")[0].rsplit(":", 1)
            host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host, host)
            return f"{e[:3]}/{host}:{port}"
    raise SettingsError("ZENOH_LISTEN: the router needs at least one tcp/ (or, with LAB_TRANSPORT=tls, tls/) listen endpoint")


def main(env=None) -> int:
    env = os.environ if env is None else env
    with exit_on_bad_settings("router"):
        router_bus = router_settings(env)
        router_bus.check_identity("router")
        conf = router_bus.zenoh_config(name="router")
        if router_bus.secure:
            conf.insert_json5("access_control", json.dumps(lab_access_control(router_bus)))
        local = loopback_endpoint(conf)
    router = zenoh.open(conf)
    try:
        def serve(node: Node, _config: None) -> None:
            node.detail["listen"] = json.loads(conf.get_json("listen/endpoints"))
            node.detail["connect"] = list(router_bus.connect)

            def tick() -> None:  # the routers this one is linked to, for the fault tests
                node.detail["linked_routers"] = len(list(router.info.routers_zid()))

            node.spin(1.0, tick)

        announcer = dataclasses.replace(router_bus, mode="client", connect=(local,), listen=(), config_file=None)
        return run_service("router", None, serve, env, bus=announcer)
    finally:
        router.close()
