"""Quality of service per key: the congestion control, priority and express flag a sample goes
out with, chosen in `schemas/topics.toml`'s `[qos]` table by what a late or lost sample costs,
so that a slow or stalled consumer hurts only itself (zenoh's router holds a BLOCK sample, and
with it the publisher's whole link, while the queue toward a full consumer stays full; a DROP
sample is shed there instead).

`parse_qos` checks a parsed topics.toml (every key of the topic list but liveliness tokens has
exactly one entry, and nothing else does); `qos_for` picks a key's entry the way
`schemas.topic_for_key` picks its topic (the most specific pattern first), and `UNLISTED` for a
key the list does not name (a test's or a tool's own key: zenoh's publisher defaults, lossless).
Pure: it reads the shipped topics.toml once and never touches the bus.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from importlib import resources

import zenoh

from schemas import key_matches, parse_topics

# highest first, as zenoh orders them; the router serves a link's higher queues first
PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")
CONGESTION = ("block", "drop")
_ZENOH_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
_ZENOH_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}


@dataclass(frozen=True)
class Qos:
    """How one key's samples travel. ``congestion``: "block" (the sender waits for room in the
    queue toward every subscriber, a stalled one included) or "drop" (shed toward a queue that
    stays full); ``priority``: one of PRIORITIES; ``express``: sent at once, not batched."""

    congestion: str
    priority: str
    express: bool

    def __post_init__(self) -> None:
        if self.congestion not in CONGESTION:
            raise ValueError(f"congestion {self.congestion!r} not in {CONGESTION}")
        if self.priority not in PRIORITIES:
            raise ValueError(f"priority {self.priority!r} not in {PRIORITIES}")
        if not isinstance(self.express, bool):
            raise ValueError(f"express must be true or false, not {self.express!r}")

    def zenoh_options(self) -> dict:
        """Keyword arguments of zenoh's declare_publisher, put and reply."""
        return {"congestion_control": _ZENOH_CONGESTION[self.congestion], "priority": _ZENOH_PRIORITY[self.priority],
                "express": self.express}

    def text(self) -> str:
        """As `lab topics` prints it: ``drop interactive_high express``."""
        return f"{self.congestion} {self.priority}{' express' if self.express else ''}"


# A key the topic list does not name: what zenoh's declare_publisher defaults to, but lossless
# for session puts too (zenoh's put defaults to drop).
UNLISTED = Qos("block", "data", False)


def parse_qos(data: dict) -> dict[str, Qos]:
    """The `[qos]` table of a parsed topics.toml, keyed like the topic list; ValueError naming
    the key on anything wrong, a topic without an entry, or an entry without a topic."""
    table = data.get("qos")
    if not isinstance(table, dict):
        raise ValueError("topics.toml has no [qos] table (congestion, priority and express of every key)")
    topics = parse_topics(data)
    listed = {t.key for t in topics if t.kind != "liveliness"}  # a liveliness token has no samples to send
    out = {}
    for key, entry in table.items():
        if key not in listed:
            raise ValueError(f"[qos] {key!r}: not a key of the topic list (liveliness keys have no QoS)")
        if not isinstance(entry, dict) or set(entry) != {"congestion", "priority", "express"}:
            raise ValueError(f"[qos] {key!r}: give exactly congestion, priority and express")
        try:
            out[key] = Qos(entry["congestion"], entry["priority"], entry["express"])
        except ValueError as exc:
            raise ValueError(f"[qos] {key!r}: {exc}") from None
    missing = sorted(listed - set(out))
    if missing:
        raise ValueError(f"[qos] has no entry for {', '.join(missing)}")
    return out


def qos_for(rel_key: str, table: dict[str, Qos]) -> Qos:
    """The QoS of a key relative to the prefix (concrete, or a pattern written as in the topic
    list): the matching entry with the fewest wildcards, as `schemas.topic_for_key` picks a
    topic (`sim/truth/contact/*` over `sim/truth/*`), else UNLISTED."""
    if rel_key in table:
        return table[rel_key]
    matches = [k for k in table if key_matches(k, rel_key)]
    if not matches:
        return UNLISTED
    return table[min(matches, key=lambda k: k.count("*"))]


@functools.cache
def lab_qos() -> dict[str, Qos]:
    """The shipped topics.toml's table."""
    text = (resources.files("schemas") / "topics.toml").read_text(encoding="utf-8")
    return parse_qos(tomllib.loads(text))


@functools.lru_cache(maxsize=1024)
def key_qos(rel_key: str) -> Qos:
    """``qos_for`` against the shipped table, cached: a one-off put looks its key up each time."""
    return qos_for(rel_key, lab_qos())
