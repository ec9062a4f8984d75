"""The foxglove bridge: a read-only client of the bus that serves Foxglove's WebSocket protocol
(foxglove-sdk), so Foxglove (or Lichtblick) watches the lab live: every data key of the topic
list as JSON with its schema, and the scene of services/scene.py (services/foxglove/bridge.py
says which channel carries what).

It never hurts the lab. Samples come off raw zenoh callbacks (no node lock, no schema check: the
bytes go on as published) and are handed to the SDK, whose `log` queues them for each client
and returns at once; a client that stops reading loses its own oldest messages once its queue
(FOXGLOVE_BACKLOG messages) is full, and nobody else waits for it. It publishes nothing on the
bus: its identity may read everything and engage the e-stop, like a viewer, and holds only its
own liveliness token and status. Bound to 127.0.0.1 unless FOXGLOVE_HOST says otherwise; wss://
with its own lab certificate when the bus is secure.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Mapping

import foxglove
import zenoh

from schemas import topics
from services.bus import Node, run_service
from services.bus.settings import env_float, env_int, env_web_server
from services.foxglove.bridge import Bridge
from services.identity import cert_path, key_path

NAME = "foxglove"
# Put-only keys whose owners answer a get: asked at start, so a path set before the bridge
# started is drawn.
ASK_AT_START = ("control/path", "control/params")
BIND_RETRY_S = 5.0


@dataclass(frozen=True)
class FoxgloveConfig:
    host: str = "127.0.0.1"
    port: int = 8765
    tls: str = "auto"
    backlog: int = 256  # ~1 s of every channel; at most 256 × ~20 kB (a scene update) held per client
    scene_hz: float = 10.0

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "FoxgloveConfig":
        host, port, tls = env_web_server(env, "FOXGLOVE", 8765, "the WebSocket server", "ws")
        return cls(
            host=host, port=port, tls=tls,
            backlog=env_int(env, "FOXGLOVE_BACKLOG", 256, lo=16, hi=100_000,
                            doc="messages queued per client; a client that does not read loses its oldest beyond this"),
            scene_hz=env_float(env, "FOXGLOVE_SCENE_HZ", 10.0, lo=0.5, hi=50.0, doc="how often the 3D scene is sent"),
        )


def _json_channel(topic: str, schema: str, text: str) -> foxglove.Channel:
    return foxglove.Channel(topic, message_encoding="json",
                            schema=foxglove.Schema(name=schema, encoding="jsonschema", data=text.encode()))


def _tls(node: Node, config: FoxgloveConfig) -> dict:
    bus = node.settings
    if config.tls == "off" or not bus.secure:
        return {}
    name = bus.identity or node.name
    return {"tls_cert": cert_path(bus.certs_dir, name).read_bytes(), "tls_key": key_path(bus.certs_dir, name).read_bytes()}


def serve(node: Node, config: FoxgloveConfig) -> None:
    bridge = Bridge(topics(), node.settings.prefix, _json_channel)
    lock = threading.Lock()  # the bridge's tables and scene: the sample thread and the tick
    prefix_len = len(node.settings.prefix) + 1
    put = zenoh.SampleKind.PUT

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != put:
            return
        payload = sample.payload.to_bytes()
        with lock:
            bridge.on_sample(str(sample.key_expr)[prefix_len:], payload, time.time_ns())

    tls = _tls(node, config)
    scheme = "wss" if tls else "ws"
    server: foxglove.WebSocketServer | None = None
    tried_at = -math.inf

    def bind() -> None:
        """Start the WebSocket server; a port in use leaves the bridge degraded, trying again
        every BIND_RETRY_S, never dead: under `lab up` a dead child stops the whole lab."""
        nonlocal server, tried_at
        tried_at = time.monotonic()
        try:
            server = foxglove.start_server(name=f"clusterbus {node.settings.prefix}", host=config.host, port=config.port,
                                           message_backlog_size=config.backlog, **tls)
        except Exception as exc:  # the SDK's own error type: a port in use, an address not ours
            node.health = "degraded"
            node.detail["problem"] = f"cannot serve on {config.host}:{config.port} (FOXGLOVE_HOST, FOXGLOVE_PORT): {exc}"
            node.throttled.warning("bind", node.detail["problem"])
            return
        node.health = "ok"
        node.detail.pop("problem", None)
        node.detail["url"] = f"{scheme}://{config.host}:{server.port}"
        node.log.info("serving Foxglove on %s", node.detail["url"])

    subscriber = node.session.declare_subscriber(node.key("**"), on_sample)
    try:
        for rel in ASK_AT_START:
            for reply in node.session.get(node.key(rel), timeout=1.0):
                if reply.ok is not None:
                    on_sample(reply.ok)
        node.detail["backlog"] = config.backlog
        bind()

        def tick() -> None:
            if server is None:
                if time.monotonic() - tried_at >= BIND_RETRY_S:
                    bind()
                return
            with lock:
                update = bridge.scene.scene_update(time.time_ns()) if bridge.scene_wanted() else None
            if update is not None:
                bridge.draw(update, time.time_ns())

        def refresh() -> None:
            with lock:
                node.detail.update(channels=len(bridge.channels()), **bridge.counts)

        node.on_status(refresh)
        node.ready()  # degraded or not: the bus side runs, and `lab up` goes on
        node.spin(1.0 / config.scene_hz, tick)
    finally:
        subscriber.undeclare()
        if server is not None:
            server.stop()


def main(env=None) -> int:
    env = os.environ if env is None else env
    return run_service(NAME, FoxgloveConfig.from_env, serve, env)
