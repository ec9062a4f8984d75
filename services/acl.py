"""The routers' access control, generated from the topic list: zenoh's `access_control` object
(deny by default, subjects by certificate common name) from `schemas/topics.toml`'s `writers`
and `answered_by`, so what may write a key is said once and cannot drift.

What it grants, under the prefix only:
- every identity (services, operators, viewers): subscribe to and query everything (reading is
  open to lab members), receive what it asked for, see liveliness tokens, and put what a
  topic's writers grant `*` (the e-stop engage);
- a key's writers: put and delete it (for a liveliness key: declare the token);
- a key's answerers: declare the queryable and reply on it (a query reaches only declared
  queryables, so asking is not restricted) — except a key with `asked_by` (a get that acts, the
  recorder's control), whose query is denied to everyone else: zenoh's deny wins over the
  read-in allow for a query on that very key, and the answerer ignores wildcard asks;
- the routers' own certificates: everything, both ways, so linked routers pass traffic on
  (with deny by default a router link that matches no subject is denied every message,
  rmw_zenoh#468).
Publishers also get `declare_subscriber` on egress, without which a declared publisher never
learns of its subscribers and delivers nothing.

Pure: topics and names in, a dict out (sorted, the same every run). It never reads files,
certificates or the environment, and never touches the bus.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence

from schemas import EVERYONE, OPERATOR, SELF, Topic, key_matches

VIEWER = "viewer"
ROUTERS = "routers"  # the subject of the routers' own certificates
EVERY_IDENTITY = "everyone"  # the rules every subject gets
# Services that write an operator's keys on behalf of a person logged in to them as an operator
# (topics.toml lists them beside `operator`); docs/services/console.md says why.
OPERATOR_AGENTS = ("console",)

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
READ_INGRESS = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
# what an identity receives: data, replies, tokens, and the subscribers its publishers need to know of
READ_EGRESS = ("put", "delete", "query", "reply", "declare_subscriber", "liveliness_token")


def access_control(
    topics: Iterable[Topic],
    *,
    services: Sequence[str],
    tools: Sequence[str] = (),
    prefix: str = "lab",
    operators: Sequence[str] = (OPERATOR,),
    viewers: Sequence[str] = (VIEWER,),
    routers: Sequence[str] = ("router",),
) -> dict:
    """zenoh's `access_control` object for ``topics`` under ``prefix``. ``services`` are the
    service names (each its certificate's CN), ``tools`` other programs' (`replay`);
    ``operators`` and ``viewers`` the CNs holding those roles; ``routers`` the CNs of the
    routers' own certificates (a router may also be the service named "router"). A role with
    no CN gets no subject: zenoh would match an empty one against every link."""
    topics = tuple(topics)
    _check_names((*services, *tools), operators, viewers, routers)
    writes: dict[str, set[str]] = defaultdict(set)  # subject -> relative keys it may put/delete
    tokens: dict[str, set[str]] = defaultdict(set)  # subject -> liveliness keys it may declare
    answers: dict[str, set[str]] = defaultdict(set)  # subject -> keys it may answer
    for topic in topics:
        for grant, names in ((tokens if topic.kind == "liveliness" else writes, topic.writers),
                             (answers, topic.answered_by)):
            for name in names:
                for subject, key in _expand(name, topic.key, services):
                    grant[subject].add(key)

    def full(keys: Iterable[str]) -> list[str]:
        return sorted(f"{prefix}/{k}" for k in keys)

    everything = [f"{prefix}/**"]
    rules = [
        _rule("read-in", READ_INGRESS, ["ingress"], everything),
        _rule("read-out", READ_EGRESS, ["egress"], everything),
    ]
    every_rules = ["read-in", "read-out"]
    if writes.get(EVERY_IDENTITY):
        rules.append(_rule("everyone-put", ("put", "delete"), ["ingress"], full(writes.pop(EVERY_IDENTITY))))
        every_rules.append("everyone-put")

    cns = {name: [name] for name in (*services, *tools)}
    cns[OPERATOR] = list(operators)
    cns[VIEWER] = list(viewers)
    cns[ROUTERS] = list(routers)
    subjects = sorted(s for s, names in cns.items() if names)
    policies = [{"id": EVERY_IDENTITY, "rules": every_rules, "subjects": subjects}]
    if routers:
        rules.append(_rule("routers-link", MESSAGES, ["egress", "ingress"], everything))
        policies.append({"id": ROUTERS, "rules": ["routers-link"], "subjects": [ROUTERS]})
    for subject in subjects:
        own = []
        for suffix, grant, messages in (("put", writes, ("put", "delete")),
                                        ("answer", answers, ("declare_queryable", "reply")),
                                        ("token", tokens, ("liveliness_token",))):
            if grant.get(subject):
                rules.append(_rule(f"{subject}-{suffix}", messages, ["ingress"], full(grant[subject])))
                own.append(f"{subject}-{suffix}")
        if own:
            policies.append({"id": subject, "rules": own, "subjects": [subject]})
    for topic in topics:  # a get that acts: denied (deny wins over the read-in allow) to all but its askers
        if topic.asked_by:
            # never a router's own CN: a deny there would stop the routers passing an operator's ask on
            barred = [s for s in subjects if s not in topic.asked_by and not set(cns[s]) & set(routers)]
            rule_id = f"ask-{topic.key}"
            rules.append({**_rule(rule_id, ("query",), ["ingress"], full([topic.key])), "permission": "deny"})
            policies.append({"id": rule_id, "rules": [rule_id], "subjects": barred})
    unknown = (set(writes) | set(answers) | set(tokens)) - set(cns)
    if unknown:
        raise ValueError(f"writers or answerers {', '.join(sorted(unknown))} are not services or roles")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": s, "cert_common_names": sorted(cns[s])} for s in subjects],
        "policies": policies,
    }


def _rule(rule_id: str, messages: Iterable[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": list(messages), "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def _expand(name: str, key: str, services: Sequence[str]) -> list[tuple[str, str]]:
    """(subject, relative key) pairs a writers/answered_by name stands for."""
    if name == SELF:  # the service the key's one `*` names: service/<name>/status, alive/<name>
        return [(s, key.replace("*", s)) for s in services]
    if name == EVERYONE:
        return [(EVERY_IDENTITY, key)]
    return [(name, key)]


def _check_names(services: Sequence[str], operators: Sequence[str], viewers: Sequence[str],
                 routers: Sequence[str]) -> None:
    reserved = {OPERATOR, VIEWER, ROUTERS, EVERY_IDENTITY, EVERYONE, SELF}
    clash = reserved & set(services)
    if clash:
        raise ValueError(f"a service may not be named {', '.join(sorted(clash))}: the access control uses the name")
    for cn in (*services, *operators, *viewers, *routers):
        if not cn or "*" in cn:
            raise ValueError(f"{cn!r} is not a certificate common name")
    seen: dict[str, str] = {}
    for role, names in (("service", services), ("operator", operators), ("viewer", viewers)):
        for cn in names:
            if cn in seen:  # one CN, one role: a viewer named like a service would write its keys
                raise ValueError(f"common name {cn!r} is both {seen[cn]} and {role}")
            seen[cn] = role


def may_put(topics: Iterable[Topic], key: str, name: str, role: str) -> bool:
    """Whether the generated access control lets identity ``name``, whose certificate gives it
    ``role``, put the concrete relative ``key`` (what a tool checks, since zenoh drops a refused
    put without a word)."""
    return bool(writers_granting(topics, key, name, role))


def writers_granting(topics: Iterable[Topic], key: str, name: str, role: str) -> list[str]:
    """The writers entries of the topics matching ``key`` that grant ``name`` (role ``role``) its put."""
    out = []
    for topic in topics:
        if topic.kind == "liveliness" or not key_matches(topic.key, key):
            continue
        for w in topic.writers:
            if w in (EVERYONE, name) or (w == OPERATOR and role == OPERATOR) or (w == SELF and key == topic.key.replace("*", name)):
                out.append(w)
    return out


def may_ask(topics: Iterable[Topic], key: str, name: str, role: str) -> bool:
    """Whether a get on the concrete relative ``key`` by ``name`` (role ``role``) passes: every
    identity may ask, except where a topic's `asked_by` names who alone may (a get that acts)."""
    for topic in topics:
        if topic.asked_by and topic.key == key:
            return name in topic.asked_by or (role == OPERATOR and OPERATOR in topic.asked_by)
    return True


def writers_of(topics: Iterable[Topic], key: str) -> list[str]:
    """Who may put the concrete relative ``key``, as topics.toml says (for a refusal's message).
    An operator's agent (the console) is left out: it puts only for a logged-in operator, and a
    refusal names whom the refused could be instead."""
    shown = {EVERYONE: "every identity", SELF: "the service it names"}
    return list(dict.fromkeys(shown.get(w, w) for t in topics if t.kind != "liveliness" and key_matches(t.key, key)
                              for w in t.writers if w not in OPERATOR_AGENTS))


def writers_table(topics: Iterable[Topic], prefix: str = "lab") -> str:
    """A Markdown table of who may write and answer each key (docs/bus.md holds it verbatim)."""

    def names(values: tuple[str, ...]) -> str:
        shown = {EVERYONE: "every identity", SELF: "the service it names"}
        return ", ".join(shown.get(v, v) for v in values) or "—"

    lines = [f"| key (after `{prefix}/`) | who may put (liveliness: declare) | who may answer a get |", "|---|---|---|"]
    for t in topics:
        lines.append(f"| `{t.key}` | {names(t.writers)} | {names(t.answered_by)} |")
    return "\n".join(lines) + "\n"
