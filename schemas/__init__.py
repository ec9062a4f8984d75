"""The bus contract as data: JSON Schemas (one file per message type) and the topic list.

`load_schema(name)` returns a schema exactly as stored (the recorder registers it unchanged in
MCAP); `topics()` returns the parsed `topics.toml`, the only list of key expressions, with who
may write and who may answer each (`services()` names the services those lists may hold). This
module reads files shipped with the package and nothing else; it never touches the bus.
"""

from __future__ import annotations

import functools
import json
import tomllib
from dataclasses import dataclass
from importlib import resources

TOPIC_KINDS = ("stream", "put", "queryable", "liveliness")
OPERATOR = "operator"  # a person at the CLI: paths, params, tares, recordings, e-stop release
EVERYONE = "*"  # every lab identity, viewers included (the e-stop engage)
SELF = "self"  # the service the key's `*` names (service/<name>/status, alive/<name>)


@dataclass(frozen=True)
class Topic:
    """One entry of topics.toml. `key` is relative to the prefix and may hold `*` chunks.
    `writers` may put/delete it (for a liveliness key: declare the token); `answered_by` may
    answer gets on it. Each holds service names, OPERATOR, EVERYONE or SELF."""

    key: str
    kind: str
    rate_hz: float
    record: bool
    description: str
    schema: str | None = None
    writers: tuple[str, ...] = ()
    answered_by: tuple[str, ...] = ()
    asked_by: tuple[str, ...] = ()  # () = everyone may ask; else a get on it acts, and only these may
    rate_max_hz: float | None = None  # a stream whose rate varies: at most this (rate_hz its floor)


def _files():
    return resources.files(__name__)


@functools.cache
def schema_names() -> tuple[str, ...]:
    """Names of every stored schema, e.g. ``clusterbus.Pose2D.v1``."""
    return tuple(
        sorted(p.name[: -len(".json")] for p in _files().iterdir() if p.name.endswith(".json"))
    )


@functools.cache
def schema_text(name: str) -> str:
    """The schema file's text, byte for byte (what MCAP stores)."""
    path = _files() / f"{name}.json"
    if not path.is_file():
        raise KeyError(f"no schema named {name!r}; known: {', '.join(schema_names())}")
    return path.read_text(encoding="utf-8")


def load_schema(name: str) -> dict:
    """The parsed schema ``name`` (a fresh dict each call; callers may modify it)."""
    return json.loads(schema_text(name))


@functools.cache
def _topic_file() -> dict:
    return tomllib.loads((_files() / "topics.toml").read_text(encoding="utf-8"))


def services() -> tuple[str, ...]:
    """Every service's name (its identity on the bus), as topics.toml lists them."""
    return tuple(_topic_file().get("services", ()))


def tools() -> tuple[str, ...]:
    """The identities of programs that write data keys but are not services (`lab replay`)."""
    return tuple(_topic_file().get("tools", ()))


@functools.cache
def topics() -> tuple[Topic, ...]:
    """Every key expression of the bus, in file order."""
    return parse_topics(_topic_file())


def parse_topics(data: dict) -> tuple[Topic, ...]:
    """The topics of a parsed topics.toml; ValueError naming the entry on anything wrong."""
    known = (*data.get("services", ()), *data.get("tools", ()), OPERATOR, EVERYONE, SELF)
    out = []
    for i, entry in enumerate(data.get("topic", [])):
        where = f"topics.toml entry {i} ({entry.get('key', '?')})"
        if "writers" not in entry:
            raise ValueError(f"{where}: no writers (who may put it: a service, {OPERATOR!r}, {EVERYONE!r}, "
                             f"or [] for a key only answered)")
        lists = {f: entry.get(f, []) for f in ("writers", "answered_by", "asked_by")}
        for field, names in lists.items():
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"{where}: {field} must be a list of names")
            unknown = [n for n in names if n not in known]
            if unknown:
                raise ValueError(f"{where}: unknown {field[:-1] if field == 'writers' else field} "
                                 f"{', '.join(map(repr, unknown))}; known: {', '.join(known)}")
        try:
            topic = Topic(**{**entry, **{f: tuple(v) for f, v in lists.items()}})
        except TypeError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if topic.kind not in TOPIC_KINDS:
            raise ValueError(f"{where}: kind {topic.kind!r} not in {TOPIC_KINDS}")
        if (topic.schema is None) != (topic.kind == "liveliness"):
            raise ValueError(f"{where}: only liveliness keys have no schema")
        if topic.kind in ("stream", "put", "liveliness") and not topic.writers:
            raise ValueError(f"{where}: a {topic.kind} key needs writers")
        if topic.kind == "queryable" and (topic.writers or not topic.answered_by):
            raise ValueError(f"{where}: a queryable has no writers and needs answered_by")
        if topic.rate_max_hz is not None and not topic.rate_hz < topic.rate_max_hz:
            raise ValueError(f"{where}: rate_max_hz {topic.rate_max_hz:g} must be above rate_hz {topic.rate_hz:g}")
        if topic.kind == "liveliness" and topic.answered_by:
            raise ValueError(f"{where}: a liveliness key is not answered")
        if topic.asked_by and ("*" in topic.key or EVERYONE in topic.asked_by or not topic.answered_by):
            raise ValueError(f"{where}: asked_by needs a key without wildcards, answered, and not {EVERYONE!r}")
        if SELF in topic.writers + topic.answered_by and topic.key.count("*") != 1:
            raise ValueError(f"{where}: {SELF!r} needs exactly one `*` in the key (the service's name)")
        out.append(topic)
    return tuple(out)


def key_matches(pattern: str, key: str) -> bool:
    """True when ``key`` (concrete, no wildcards) matches ``pattern`` (``*`` = one chunk,
    ``**`` = any number of chunks), as zenoh key expressions do."""
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head != "*" and head != key[0]:
        return False
    return _match(pat[1:], key[1:])


def topic_for_key(key: str) -> Topic | None:
    """The topic-list entry a concrete relative key belongs to (most specific first), or None."""
    matches = [t for t in topics() if key_matches(t.key, key)]
    if not matches:
        return None
    # Prefer the entry with the fewest wildcards: `sim/truth/contact/*` over `sim/truth/*`.
    return min(matches, key=lambda t: t.key.count("*"))
