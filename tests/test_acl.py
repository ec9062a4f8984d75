"""The routers' access control against the topic list it is generated from: the generated rules
grant each key's put to exactly its writers (held by a small model of zenoh's evaluation, and
structurally), and a real router on loopback with mutual TLS and that ACL delivers the writers'
puts and drops everyone else's."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

import schemas
from ops.launcher import free_port
from ops.registry import SERVICES
from services.acl import EVERY_IDENTITY, access_control, may_put, writers_of, writers_table

ROOT = Path(__file__).resolve().parent.parent
TOPICS = schemas.topics()
SERVICE_NAMES = schemas.services()
TOOLS = schemas.tools()
ACL = access_control(TOPICS, services=SERVICE_NAMES, tools=TOOLS)
IDENTITIES = (*SERVICE_NAMES, *TOOLS, "operator", "viewer")


def _subjects(acl: dict, cn: str) -> set[str]:
    return {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}


def allowed(acl: dict, cn: str, message: str, flow: str, key: str) -> bool:
    """Whether zenoh lets ``message`` with concrete ``key`` pass ``flow`` for a link whose
    certificate has common name ``cn``: deny by default, allow when a policy of one of the
    subjects the CN matches has an allow rule for it, unless one has a deny rule for it (deny wins,
    as a real router showed)."""
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = _subjects(acl, cn)
    verdicts = set()
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rule in map(rules.__getitem__, policy["rules"]):
            if message in rule["messages"] and flow in rule["flows"] and any(
                    schemas.key_matches(k, key) for k in rule["key_exprs"]):
                verdicts.add(rule["permission"])
    return verdicts == {"allow"}


def concrete(key: str) -> list[str]:
    """Concrete keys standing for a topic-list key: each service's name for `*` (the self
    keys), a robot, a tag; `**` as a nested key."""
    out = []
    for chunk in (*SERVICE_NAMES, "robot1", "0021F7B1"):
        out.append(key.replace("**", "pose/box").replace("*", chunk))
    return sorted(set(out))


def expected_writers(topic: schemas.Topic, key: str) -> set[str]:
    names = set()
    for w in topic.writers:
        if w == schemas.EVERYONE:
            names |= set(IDENTITIES)
        elif w == schemas.SELF:
            names |= {s for s in SERVICE_NAMES if key == topic.key.replace("*", s)}
        else:
            names.add(w)
    return names


# --- the generated ACL held against topics.toml ------------------------------------------------


def test_every_topics_writers_and_nobody_else_may_put_it():
    for topic in TOPICS:
        message = "liveliness_token" if topic.kind == "liveliness" else "put"
        for key in concrete(topic.key):
            # the router's own certificate links routers, so it passes everything (see below)
            want = expected_writers(topic, key) | {"router"}
            got = {cn for cn in (*IDENTITIES, "rogue") if allowed(ACL, cn, message, "ingress", f"lab/{key}")}
            assert got == want, (key, message)
            if message == "put":
                assert got == {cn for cn in (*IDENTITIES, "rogue") if allowed(ACL, cn, "delete", "ingress", f"lab/{key}")}


def test_the_tools_check_agrees_with_the_generated_access_control():
    """may_put (what `lab` commands and replay check) against the model of the real ACL."""
    roles = {**{n: "service" for n in (*SERVICE_NAMES, *TOOLS)}, "operator": "operator", "viewer": "viewer"}
    for topic in TOPICS:
        if topic.kind == "liveliness":
            continue
        for key in concrete(topic.key):
            for cn, role in roles.items():
                if cn != "router":  # the routers' own certificate passes everything on
                    assert may_put(TOPICS, key, cn, role) == allowed(ACL, cn, "put", "ingress", f"lab/{key}"), (key, cn)
    assert writers_of(TOPICS, "estop/release") == ["operator"]
    assert not may_put(TOPICS, "cmd/robot1", "replay", "service") and may_put(TOPICS, "pose/box", "replay", "service")


def test_put_rules_name_each_key_for_exactly_its_writers():
    """Structurally: the put rules that list a topic's key belong to its writers' subjects."""
    rules = {r["id"]: r for r in ACL["rules"]}
    all_subjects = {s["id"] for s in ACL["subjects"]}
    for topic in TOPICS:
        if topic.kind == "liveliness" or schemas.SELF in topic.writers:
            continue
        holders = set()
        for policy in ACL["policies"]:
            if policy["id"] == "routers":
                continue
            for rule in map(rules.__getitem__, policy["rules"]):
                if "put" in rule["messages"] and f"lab/{topic.key}" in rule["key_exprs"]:
                    holders |= set(policy["subjects"])
        want = all_subjects if schemas.EVERYONE in topic.writers else set(topic.writers)
        assert holders == want, topic.key
    put_keys = {k for r in ACL["rules"] if "put" in r["messages"] and r["id"] not in ("read-out", "routers-link")
                for k in r["key_exprs"]}
    assert put_keys == {f"lab/{t.key}" for t in TOPICS if t.writers and t.kind != "liveliness"}


def test_viewer_may_put_only_the_estop_engage_and_operator_no_command():
    every_key = sorted({f"lab/{k}" for t in TOPICS for k in concrete(t.key)} | {"lab/other", "elsewhere/cmd/robot1"})
    assert [k for k in every_key if allowed(ACL, "viewer", "put", "ingress", k)] == ["lab/estop"]
    assert not any(allowed(ACL, "rogue", m, "ingress", k) for m in ("put", "delete", "declare_subscriber", "query",
                                                                   "declare_queryable", "reply", "liveliness_token")
                   for k in every_key)
    for robot in ("robot1", "robot2"):
        assert not allowed(ACL, "operator", "put", "ingress", f"lab/cmd/{robot}")
        assert allowed(ACL, "controller", "put", "ingress", f"lab/cmd/{robot}")
    assert allowed(ACL, "operator", "put", "ingress", "lab/estop/release")
    assert not allowed(ACL, "viewer", "put", "ingress", "lab/estop/release")
    assert not allowed(ACL, "controller", "put", "ingress", "lab/estop/release")


def test_only_an_operator_may_ask_a_get_that_acts():
    for cn in (*IDENTITIES, "rogue"):
        may = allowed(ACL, cn, "query", "ingress", "lab/recorder/control")
        assert may == (cn in ("operator", "router")), cn  # a router link passes an operator's ask on
        assert allowed(ACL, cn, "query", "ingress", "lab/recorder/sessions") == (cn != "rogue")


def test_only_the_named_service_answers_its_keys_and_holds_its_token():
    for name in SERVICE_NAMES:
        for cn in (*IDENTITIES, "rogue"):
            if cn == "router":  # a router link passes everything on
                continue
            for message, key in (("declare_queryable", f"lab/service/{name}/status"), ("reply", f"lab/service/{name}/status"),
                                 ("liveliness_token", f"lab/alive/{name}")):
                assert allowed(ACL, cn, message, "ingress", key) == (cn == name), (cn, message, key)
    answers = {"lab/estop": {"radio", "controller"}, "lab/control/path": {"controller"},
               "lab/control/params": {"controller"}, "lab/recorder/control": {"recorder"},
               "lab/recorder/sessions": {"recorder"}, "lab/history/pose/box": {"recorder"}}
    for key, want in answers.items():
        assert {cn for cn in (*IDENTITIES, "rogue") if allowed(ACL, cn, "declare_queryable", "ingress", key)} == want | {"router"}, key


def test_every_identity_reads_everything_under_the_prefix_only():
    for cn in IDENTITIES:
        for key in ("lab/**", "lab/pose/box", "lab/cmd/robot1"):
            assert allowed(ACL, cn, "declare_subscriber", "ingress", key)
            assert allowed(ACL, cn, "query", "ingress", key)
        for message in ("put", "reply", "declare_subscriber", "liveliness_token"):  # what a reader receives
            assert allowed(ACL, cn, message, "egress", "lab/cmd/robot1")
        assert not allowed(ACL, cn, "declare_subscriber", "ingress", "other/pose/box")
    assert not allowed(ACL, "rogue", "put", "egress", "lab/pose/box")


def test_routers_pass_everything_on_and_the_prefix_is_a_parameter():
    """Linked routers match the routers subject, else deny by default drops every message
    between them (rmw_zenoh#468). By default that is the router service's own CN."""
    assert [s["cert_common_names"] for s in ACL["subjects"] if s["id"] == "routers"] == [["router"]]
    acl = access_control(TOPICS, services=SERVICE_NAMES, tools=TOOLS, prefix="lab2", routers=("router", "router-b"))
    for message in ("put", "declare_queryable", "liveliness_token", "reply"):
        for flow in ("ingress", "egress"):
            assert allowed(acl, "router-b", message, flow, "lab2/cmd/robot1")
    assert allowed(acl, "controller", "put", "ingress", "lab2/cmd/robot1")
    assert not allowed(acl, "controller", "put", "ingress", "lab/cmd/robot1")
    assert not allowed(acl, "router-b", "put", "ingress", "lab/cmd/robot1")


def test_output_is_deterministic_sorted_and_has_no_empty_subject():
    again = access_control(reversed(TOPICS), services=tuple(reversed(SERVICE_NAMES)), tools=TOOLS)
    assert json.dumps(again) == json.dumps(ACL)
    for rule in ACL["rules"]:
        assert rule["key_exprs"] == sorted(rule["key_exprs"])
    ids = [r["id"] for r in ACL["rules"]]
    assert len(ids) == len(set(ids)) and len(json.dumps(ACL)) < 8000
    # zenoh matches a subject with no attributes against every link: a role nobody holds is left out
    nobody = access_control(TOPICS, services=SERVICE_NAMES, tools=TOOLS, viewers=(), operators=())
    assert all(s["cert_common_names"] for s in nobody["subjects"])
    assert {"viewer", "operator"}.isdisjoint(s["id"] for s in nobody["subjects"])
    assert not allowed(nobody, "operator", "put", "ingress", "lab/control/path")
    everyone = next(p for p in ACL["policies"] if p["id"] == EVERY_IDENTITY)
    assert set(everyone["subjects"]) == {s["id"] for s in ACL["subjects"]}


def test_people_are_checked_against_services():
    with pytest.raises(ValueError, match="both service and viewer"):
        access_control(TOPICS, services=SERVICE_NAMES, tools=TOOLS, viewers=("controller",))
    with pytest.raises(ValueError, match="may not be named"):
        access_control(TOPICS, services=(*SERVICE_NAMES, "viewer"), tools=TOOLS)
    acl = access_control(TOPICS, services=SERVICE_NAMES, tools=TOOLS, operators=("operator", "alice"), viewers=("viewer", "bob"))
    assert allowed(acl, "alice", "put", "ingress", "lab/control/path")
    assert allowed(acl, "bob", "put", "ingress", "lab/estop")
    assert not allowed(acl, "bob", "put", "ingress", "lab/estop/release")


def test_topics_toml_refuses_a_missing_or_unknown_writer():
    base = {"key": "cmd/*", "schema": "clusterbus.VelocityCommand.v1", "kind": "stream", "rate_hz": 10.0,
            "record": True, "description": "v, omega"}
    with pytest.raises(ValueError, match=r"entry 0 \(cmd/\*\): no writers"):
        schemas.parse_topics({"services": ["controller"], "topic": [base]})
    with pytest.raises(ValueError, match=r"unknown writer 'contoller'; known: controller, operator"):
        schemas.parse_topics({"services": ["controller"], "topic": [{**base, "writers": ["contoller"]}]})
    with pytest.raises(ValueError, match="needs writers"):
        schemas.parse_topics({"services": ["controller"], "topic": [{**base, "writers": []}]})
    with pytest.raises(ValueError, match="unknown answered_by 'viewer'"):
        schemas.parse_topics({"services": ["controller"], "topic": [{**base, "writers": ["controller"],
                                                                     "answered_by": ["viewer"]}]})
    ok = schemas.parse_topics({"services": ["controller"], "topic": [{**base, "writers": ["controller"]}]})
    assert ok[0].writers == ("controller",) and ok[0].answered_by == ()


def test_topics_toml_names_the_services_the_launcher_starts():
    assert set(SERVICE_NAMES) == set(SERVICES)


def test_docs_hold_the_generated_writers_table():
    assert writers_table(TOPICS) in (ROOT / "docs" / "bus.md").read_text(encoding="utf-8"), (
        "docs/bus.md's 'Who may write' table differs from topics.toml; paste services.acl.writers_table(topics())")


# --- a real router with mutual TLS and the generated ACL ---------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def make_certs(directory: Path, names: list[str]) -> None:
    """A throwaway CA and, per name, a key and certificate with CN = name (EC P-256, two days;
    the router's with a SAN for 127.0.0.1). Test-only: the lab's CA comes from ops/certs."""
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=test-lab-ca",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=directory)
    for name in names:
        ext = directory / f"{name}.ext"
        ext.write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n")
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=directory)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", ext.name, cwd=directory)


def tls_config(directory: Path, name: str, *, endpoint: str, router: bool) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router" if router else "client"))
    conf.insert_json5("listen/endpoints" if router else "connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = {"root_ca_certificate": str(directory / "ca.pem"), "enable_mtls": True}
    if router:
        tls |= {"listen_certificate": str(directory / f"{name}.pem"), "listen_private_key": str(directory / f"{name}.key")}
        conf.insert_json5("access_control", json.dumps(ACL))
    else:
        tls |= {"connect_certificate": str(directory / f"{name}.pem"), "connect_private_key": str(directory / f"{name}.key")}
        conf.insert_json5("connect/timeout_ms", "5000")
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


class Counter:
    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        text = sample.payload.to_string()
        with self.lock:
            self.counts[text.split(":")[0]] = self.counts.get(text.split(":")[0], 0) + 1

    def get(self, tag: str) -> int:
        with self.lock:
            return self.counts.get(tag, 0)


def wait_until(check, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.02)
    return check()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_live_router_delivers_writers_and_drops_everyone_else(tmp_path):
    names = ["router", "controller", "radio", "viewer", "rogue", "operator"]
    make_certs(tmp_path, names)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = zenoh.open(tls_config(tmp_path, "router", endpoint=endpoint, router=True))
    sessions = {}
    try:
        for name in names[1:]:
            sessions[name] = zenoh.open(tls_config(tmp_path, name, endpoint=endpoint, router=False))
        controller, radio, viewer, rogue, operator = (sessions[n] for n in names[1:])

        commands, estops, paths = Counter(), Counter(), Counter()
        subs = [radio.declare_subscriber("lab/cmd/**", commands),
                radio.declare_subscriber("lab/estop/**", estops),  # `**` takes estop itself too
                controller.declare_subscriber("lab/control/path", paths)]

        asked = {"rogue": 0, "controller": 0}

        def answer(who: str):
            def on_query(query: zenoh.Query) -> None:
                asked[who] += 1
                query.reply("lab/service/controller/status", f"{who}:status")
            return on_query

        queryables = [rogue.declare_queryable("lab/service/controller/status", answer("rogue")),
                      controller.declare_queryable("lab/service/controller/status", answer("controller"))]
        tokens = [rogue.liveliness().declare_token("lab/alive/controller"),
                  radio.liveliness().declare_token("lab/alive/radio")]

        # a declared publisher (as the services use) delivers only once it learns of the subscriber
        cmd_pub = controller.declare_publisher("lab/cmd/robot1")
        assert wait_until(lambda: cmd_pub.matching_status.matching, 5.0), "the controller never saw the radio subscribe"
        time.sleep(0.3)  # let the other clients learn of the subscribers too

        for i in range(100):
            viewer.put("lab/cmd/robot1", f"viewer:{i}")
            rogue.put("lab/cmd/robot1", f"rogue:{i}")
            rogue.delete("lab/cmd/robot2")
        for i in range(100):
            cmd_pub.put(f"controller:{i}")
        viewer.put("lab/estop", "viewer-engage:1")
        viewer.put("lab/estop/release", "viewer-release:1")
        rogue.put("lab/estop/release", "rogue-release:1")
        operator.put("lab/estop/release", "operator-release:1")
        viewer.put("lab/control/path", "viewer-path:1")
        operator.put("lab/control/path", "operator-path:1")

        assert wait_until(lambda: commands.get("controller") == 100 and paths.get("operator-path") == 1
                          and estops.get("operator-release") == 1 and estops.get("viewer-engage") == 1, 10.0)
        time.sleep(0.5)  # anything denied would have arrived by now
        assert commands.get("controller") == 100
        assert commands.get("viewer") == 0 and commands.get("rogue") == 0 and commands.get("") == 0
        assert estops.get("viewer-engage") == 1 and estops.get("operator-release") == 1
        assert estops.get("viewer-release") == 0 and estops.get("rogue-release") == 0
        assert paths.get("operator-path") == 1 and paths.get("viewer-path") == 0

        replies = [r.ok.payload.to_string() for r in viewer.get("lab/service/*/status", timeout=2.0) if r.ok]
        assert replies == ["controller:status"] and asked == {"rogue": 0, "controller": 1}

        alive = sorted(str(r.ok.key_expr) for r in viewer.liveliness().get("lab/alive/*", timeout=2.0) if r.ok)
        assert alive == ["lab/alive/radio"]  # the rogue's alive/controller token is invisible
        for declared in (*subs, *queryables, *tokens, cmd_pub):
            declared.undeclare()
    finally:
        for session in sessions.values():
            session.close()
        router.close()
