"""A Foxglove WebSocket client for the tests, on the `websockets` package: the protocol's
subprotocol `foxglove.sdk.v1`, its JSON control messages and its binary message frames
(opcode 0x01, u32 subscription id, u64 log time, payload), trusting the lab's CA for wss://."""

from __future__ import annotations

import json
import ssl
import struct
import time
from pathlib import Path

from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


def open_client(url: str, ca_file: Path | None = None, *, open_timeout: float = 5.0, **kwargs) -> ClientConnection:
    context = None
    if url.startswith("wss://"):
        context = ssl.create_default_context(cafile=str(ca_file))
    return connect(url, subprotocols=[SUBPROTOCOL], ssl=context, open_timeout=open_timeout, max_size=None, **kwargs)


class FoxgloveClient:
    """Reads a connection: the server's info, every advertised channel, and message frames."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.frames: dict[int, list[tuple[int, bytes, float]]] = {}  # subscription -> (log time, payload, received)
        self._subs: dict[int, str] = {}

    def read_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                raw = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            self.handle(raw)

    def read_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                self.handle(self.ws.recv(timeout=left))
            except TimeoutError:
                return bool(done())
        return True

    def handle(self, raw: str | bytes) -> None:
        if isinstance(raw, bytes):
            assert raw[0] == MESSAGE_DATA, raw[:1]
            sub_id, log_time = struct.unpack_from("<IQ", raw, 1)
            self.frames.setdefault(sub_id, []).append((log_time, raw[13:], time.monotonic()))
            return
        msg = json.loads(raw)
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for channel in msg["channels"]:
                self.channels[channel["topic"]] = channel
        elif msg["op"] == "unadvertise":
            for topic in [t for t, c in self.channels.items() if c["id"] in msg["channelIds"]]:
                del self.channels[topic]

    def subscribe(self, *topics: str) -> dict[str, int]:
        subs = {}
        for topic in topics:
            sub_id = len(self._subs) + 1
            self._subs[sub_id] = topic
            subs[topic] = sub_id
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub_id, "channelId": self.channels[topic]["id"]} for topic, sub_id in subs.items()]}))
        return subs

    def frames_of(self, topic: str) -> list[tuple[int, bytes, float]]:
        """(log time, payload, received) of every frame of the subscription to ``topic``."""
        return next((self.frames.get(i, []) for i, t in self._subs.items() if t == topic), [])

    def messages(self, sub_id: int) -> list[dict]:
        return [json.loads(payload) for _t, payload, _r in self.frames.get(sub_id, [])]
