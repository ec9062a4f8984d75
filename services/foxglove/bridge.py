"""What the foxglove bridge shows, and on which channel: every key of schemas/topics.toml that
carries data (streams and puts, not queryables or liveliness tokens) as its own JSON channel,
topic = the full key (`lab/pose/box`, as in a recording), schema = the message's JSON Schema
from schemas/; and the scene of services/scene.py on `foxglove/...` channels.

A channel is made the first time its key has a message (a Foxglove client sees exactly the keys
that have data). The payload goes on as it came off the bus, byte for byte. ``Bridge`` holds no
I/O of its own: the caller hands it samples and the clock, and a ``make_channel`` that opens a
channel (the SDK's, in the service); ``log`` on a channel must never wait for a client.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Protocol

import orjson

from schemas import Topic, key_matches, schema_text
from services.scene import SCENE_SCHEMA, SCENE_TOPIC, SCHEMAS, Scene

DATA_KINDS = ("stream", "put")
# the keys the scene is drawn from (relative); the rest only pass through
SCENE_KEYS = ("pose/*", "sim/truth/*", "force/*", "uwb/tag/*/raw", "uwb/tag/*/est", "control/path", "control/params",
              "control/status")


class Channel(Protocol):
    def log(self, msg: bytes, *, log_time: int | None = None) -> None: ...

    def has_sinks(self) -> bool: ...


# (topic, schema name, schema text) -> a channel
MakeChannel = Callable[[str, str, str], Channel]


def bridged_topics(topics: Iterable[Topic]) -> tuple[Topic, ...]:
    """The topics a Foxglove client may see: every one that carries messages."""
    return tuple(t for t in topics if t.kind in DATA_KINDS and t.schema)


class Bridge:
    """Samples in (relative key, payload, receive time), channel messages out."""

    def __init__(self, topics: Iterable[Topic], prefix: str, make_channel: MakeChannel) -> None:
        self.topics = bridged_topics(topics)
        self.prefix = prefix
        self._make = make_channel
        self._channels: dict[str, Channel | None] = {}  # topic -> channel; None: a key no topic names
        self._route: dict[str, tuple[str, str, bool] | None] = {}  # relative key -> (topic, schema, drawn); None: not bridged
        self.scene = Scene()
        self.counts = {"bridged": 0, "unknown_key": 0, "bad_payload": 0, "scene_updates": 0}
        self.scene_wanted()  # the scene's channel is advertised from the start

    def route(self, rel_key: str) -> tuple[str, str, bool] | None:
        """(channel topic, schema, whether the scene is drawn from it) of ``rel_key``, worked
        out once per key: this runs for every sample."""
        if rel_key not in self._route:
            matches = [t for t in self.topics if key_matches(t.key, rel_key)]
            # a key with fewer wildcards names the key more closely
            best = min(matches, key=lambda t: (t.key.count("*"), -len(t.key)), default=None)
            self._route[rel_key] = None if best is None else (
                f"{self.prefix}/{rel_key}", best.schema, any(key_matches(k, rel_key) for k in SCENE_KEYS))
        return self._route[rel_key]

    def channel(self, topic: str, schema: str, text: str) -> Channel:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._make(topic, schema, text)
        return ch

    def on_sample(self, rel_key: str, payload: bytes, now_ns: int) -> None:
        """One message off the bus: onto its key's channel, and into the scene (whose derived
        messages, a pose's frames, go out at once)."""
        route = self.route(rel_key)
        if route is None:
            self.counts["unknown_key"] += 1
            return
        topic, schema, drawn = route
        self.channel(topic, schema, schema_text(schema)).log(payload, log_time=now_ns)
        self.counts["bridged"] += 1
        if drawn:
            try:
                msg = orjson.loads(payload)
                derived = self.scene.update(rel_key, msg, now_ns) if isinstance(msg, dict) else None
            except (orjson.JSONDecodeError, KeyError, TypeError, ValueError):
                derived = None
            if derived is None:
                self.counts["bad_payload"] += 1
                return
            for topic, name, out in derived:
                ch = self.channel(topic, name, SCHEMAS[name])
                if ch.has_sinks():  # encoding for nobody is the idle bridge's biggest cost
                    ch.log(orjson.dumps(out), log_time=now_ns)

    def scene_wanted(self) -> bool:
        """Whether a client subscribes to `foxglove/scene` (else drawing it is wasted work)."""
        return self.channel(SCENE_TOPIC, SCENE_SCHEMA, SCHEMAS[SCENE_SCHEMA]).has_sinks()

    def draw(self, update: dict, now_ns: int) -> None:
        """A `Scene.scene_update` onto `foxglove/scene`."""
        self.channel(SCENE_TOPIC, SCENE_SCHEMA, SCHEMAS[SCENE_SCHEMA]).log(orjson.dumps(update), log_time=now_ns)
        self.counts["scene_updates"] += 1

    def channels(self) -> list[str]:
        return sorted(self._channels)
