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
import socket
import threading
from importlib import resources
from pathlib import Path

import zenoh

from services.bus import BusSettings, Node, SettingsError, exit_on_bad_settings, run_service
from services.router.peers import endpoint_host, peer_health

DEFAULT_CONFIG = Path(str(resources.files("services.router") / "router.json5"))
RESOLVE_EVERY_S = 10.0  # a peer's name that appears later (DNS, /etc/hosts) is noticed this soon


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
    """Deny by default, the rest from topics.toml (services/acl.py), for the services and
    for the people whose valid certificates (their keys need not be here) are in the lab's
    directory when the router starts (a person issued later is let in by a router restart)."""
    from schemas import services, tools, topics
    from services.acl import access_control
    from services.identity import list_identities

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


class PeerNames:
    """The configured peers' host names that do not resolve, refreshed by a thread of its own:
    a lookup can take seconds, and the status must never wait for one."""

    def __init__(self, endpoints: tuple[str, ...], stop: threading.Event) -> None:
        self.unresolved: frozenset[str] = frozenset()
        self._hosts = sorted({endpoint_host(e) for e in endpoints})
        self._stop = stop
        if self._hosts:
            threading.Thread(target=self._run, name="router-peer-names", daemon=True).start()

    def _run(self) -> None:
        while True:
            self.unresolved = frozenset(h for h in self._hosts if not _resolves(h))
            if self._stop.wait(RESOLVE_EVERY_S):
                return


def _resolves(host: str) -> bool:
    try:
        socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError):
        return False
    return True


def main(env=None) -> int:
    env = os.environ if env is None else env
    zenoh.init_log_from_env_or("warn")  # as run_service does, before the router's own session opens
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
            names = PeerNames(router_bus.connect, node.stop_event)
            node.log.info("routing: listening on %s, linking to %s", ", ".join(map(str, node.detail["listen"])),
                          ", ".join(router_bus.connect) or "no other router")

            def tick() -> None:
                linked = len(list(router.info.routers_zid()))
                node.detail["linked_routers"] = linked
                node.health, why = peer_health(router_bus.connect, linked, names.unresolved)
                if why is None:
                    node.detail.pop("peers", None)
                else:
                    node.detail["peers"] = why

            node.spin(1.0, tick)

        announcer = dataclasses.replace(router_bus, mode="client", connect=(local,), listen=(), config_file=None)
        return run_service("router", None, serve, env, bus=announcer)
    finally:
        router.close()
