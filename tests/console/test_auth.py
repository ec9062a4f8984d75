"""Logins and rights on the console, pure: the password file, scrypt, sessions expiring, the
throttle on bad logins, and what each person may do following the bus's own rules — the same
`may_put` the routers' access control is held to — with the console's own identity allowed to
put every operator key and nothing a service owns."""

from __future__ import annotations

import pytest

import schemas
from services.acl import access_control, may_put, writers_of
from services.console import auth
from services.console.passwd import set_password
from tests.test_acl import allowed

TOPICS = schemas.topics()
RESERVED = set(schemas.services()) | set(schemas.tools())
FAST = {"n": 2 ** 4, "r": 8, "p": 1}  # a cheap scrypt for the tests that only need a hash


def test_a_password_checks_only_against_its_own_hash():
    hashed = auth.hash_password("correct horse")
    assert hashed.startswith("scrypt$16384$8$1$") and "correct" not in hashed
    assert auth.check_password("correct horse", hashed)
    assert not auth.check_password("correct horsE", hashed)
    assert not auth.check_password("", hashed)
    assert auth.hash_password("same", salt=b"s" * 16, **FAST) == auth.hash_password("same", salt=b"s" * 16, **FAST)
    assert auth.hash_password("same", **FAST) != auth.hash_password("same", **FAST)  # a fresh salt each time
    assert not auth.check_password("x", "scrypt$16$8$1$notbase64!$AA") and not auth.check_password("x", "md5$abc")


def test_the_password_file_names_people_and_roles_and_refuses_the_rest():
    good = f"# the lab's people\nalice:operator:{auth.hash_password('a', **FAST)}\n\nvictor:viewer:{auth.hash_password('v', **FAST)}\n"
    people = auth.parse_passwords(good, RESERVED)
    assert {n: p.role for n, p in people.items()} == {"alice": "operator", "victor": "viewer"}
    h = auth.hash_password("x", **FAST)
    for text, words in ((f"alice:admin:{h}", "role 'admin'"), (f"console:operator:{h}", "cannot be a person's name"),
                        (f"radio:viewer:{h}", "cannot be a person's name"), (f"Alice:viewer:{h}", "cannot be"),
                        ("alice:operator:plaintext", "write NAME:ROLE:scrypt"), (f"a:viewer:{h}\na:operator:{h}", "a twice"),
                        (f"anonymous:viewer:{h}", "cannot be")):
        with pytest.raises(auth.PasswordFileError, match=words):
            auth.parse_passwords(text, RESERVED)


def test_set_password_adds_and_replaces_a_line_in_a_file_only_its_owner_reads(tmp_path):
    path = tmp_path / "passwords"
    set_password(path, "alice", "viewer", "first password")
    set_password(path, "bob", "operator", "bob's password")
    set_password(path, "alice", "operator", "second password")
    people = auth.parse_passwords(path.read_text(), RESERVED)
    assert {n: p.role for n, p in people.items()} == {"alice": "operator", "bob": "operator"}
    assert auth.check_password("second password", people["alice"].hashed)
    assert not auth.check_password("first password", people["alice"].hashed)
    assert path.stat().st_mode & 0o077 == 0
    with pytest.raises(auth.PasswordFileError):
        set_password(path, "uwb", "operator", "a service's name")


def test_a_session_lasts_its_lifetime_and_ends_at_logout():
    sessions = auth.Sessions(lifetime_s=100.0)
    alice = auth.Person("alice", "operator", "")
    token = sessions.start(alice, now=1000.0)
    assert len(token) >= 40 and sessions.get(token, 1099.0) == auth.Login("alice", "operator", 1100.0)
    assert sessions.get(token, 1100.0) is None and sessions.get(token, 1000.0) is None  # gone once expired
    other = sessions.start(alice, now=2000.0)
    assert sessions.start(alice, now=2000.0) != other
    sessions.end(other)
    assert sessions.get(other, 2001.0) is None and sessions.get(None, 0.0) is None and sessions.get("forged", 0.0) is None


def test_bad_logins_from_one_address_wait_out_the_window():
    throttle = auth.LoginThrottle(allowed=3, window_s=60.0)
    for t in (0.0, 1.0, 2.0):
        assert throttle.blocked_for("10.0.0.5", t) == 0.0
        throttle.failed("10.0.0.5", t)
    assert throttle.blocked_for("10.0.0.5", 10.0) == pytest.approx(50.0)  # the first failure leaves the window at 60 s
    assert throttle.blocked_for("10.0.0.6", 10.0) == 0.0  # another address is not held up
    assert throttle.blocked_for("10.0.0.5", 60.5) == 0.0  # two left in the window: it may try again
    throttle.failed("10.0.0.6", 10.0)
    throttle.succeeded("10.0.0.6")
    assert throttle.blocked_for("10.0.0.6", 10.0) == 0.0


def test_what_a_person_may_do_follows_the_roles_of_the_bus():
    operator = auth.Login("alice", "operator", 1e12)
    viewer = auth.Login("victor", "viewer", 1e12)
    for action in auth.ACTIONS:
        assert auth.may(TOPICS, action, operator)
        assert auth.may(TOPICS, action, viewer) == (action == "estop")
        assert auth.may(TOPICS, action, None) == (action == "estop")  # not logged in: a viewer's rights
    assert auth.refusal(TOPICS, "release", None) == "refused: release needs an operator's login; log in first"
    assert auth.refusal(TOPICS, "path", viewer) == "refused: victor (role viewer) may not path; only an operator may"
    assert auth.refusal(TOPICS, "release", operator) is None


def test_the_consoles_identity_puts_every_operator_key_and_nothing_a_service_owns():
    assert auth.console_refusal(TOPICS, "console") == {}
    assert set(auth.console_refusal(TOPICS, "foxglove")) == set(auth.ACTIONS) - {"estop"}
    acl = access_control(TOPICS, services=schemas.services(), tools=schemas.tools())
    keys = sorted({t.key.replace("*", "robot1") for t in TOPICS if t.kind != "liveliness"})
    operator_keys = [k for k in keys if may_put(TOPICS, k, "operator", "operator")]
    console_keys = [k for k in keys if allowed(acl, "console", "put", "ingress", f"lab/{k}")]
    assert console_keys == sorted({*operator_keys, "estop"}) and "cmd/robot1" not in console_keys
    # a get that acts stays the operator's: the console starts a recording with a put
    assert not allowed(acl, "console", "query", "ingress", "lab/recorder/control")
    assert writers_of(TOPICS, "estop/release") == ["operator"]  # a refusal names whom a person can be
