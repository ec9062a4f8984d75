"""Who may do what on the console. People log in with a password the lab set for them (a file of
`name:role:scrypt$N$r$p$salt$hash` lines, hashed with `hashlib.scrypt`); a login lasts a while
as a session token; what a person may do follows the roles of the bus, through the very rules
the routers' access control is generated from (`may_put`, `may_ask` of services/acl.py):
an operator may release the e-stop, put a path or gains, tare a plate and start or stop a
recording; a viewer, or anyone not logged in, may engage the e-stop and watch.

Repeated bad logins from one address are refused for a while without checking the password.
Pure but for the hash's cost: text, names and times in (the caller's clock, seconds); no files,
no bus, no threads.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
from collections import deque
from dataclasses import dataclass

from schemas import Topic
from services.acl import may_ask, may_put
from services.identity import NAME, PERSON_ROLES

SCRYPT = {"n": 2 ** 14, "r": 8, "p": 1}  # 16 MiB and ~50 ms a check: OWASP's scrypt floor
MAX_PASSWORD = 1024
ANONYMOUS = "anonymous"  # whoever opened the page without logging in: a viewer's rights
FAILURES_ALLOWED = 5  # bad logins from one address within FAILURE_WINDOW_S before it must wait
FAILURE_WINDOW_S = 60.0

# What a page may ask the console to do: the key it puts (or asks, for a get that acts).
# Every identity may engage the e-stop; the rest follows the roles of the bus.
ACTIONS: dict[str, tuple[str, bool]] = {
    "estop": ("estop", False),
    "release": ("estop/release", False),
    "path": ("control/path", False),
    "params": ("control/params", False),
    "tare": ("force/robot1/tare", False),  # the same rule for each plate
    "record": ("recorder/control", False),
}


class PasswordFileError(ValueError):
    """A password file that cannot be used; the message names the line."""


@dataclass(frozen=True)
class Person:
    name: str
    role: str
    hashed: str


def _b64(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def hash_password(password: str, *, salt: bytes | None = None, n: int = SCRYPT["n"], r: int = SCRYPT["r"],
                  p: int = SCRYPT["p"]) -> str:
    """``scrypt$N$r$p$salt$hash`` (base64url), what a password file holds."""
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, maxmem=256 * 1024 * 1024, dklen=32)
    return f"scrypt${n}${r}${p}${_b64(salt)}${_b64(digest)}"


def check_password(password: str, hashed: str) -> bool:
    """Whether ``password`` matches ``hashed`` (compared in constant time)."""
    try:
        kind, n, r, p, salt, digest = hashed.split("$")
        if kind != "scrypt" or len(password) > MAX_PASSWORD:
            return False
        got = hashlib.scrypt(password.encode(), salt=_unb64(salt), n=int(n), r=int(r), p=int(p),
                             maxmem=256 * 1024 * 1024, dklen=len(_unb64(digest)))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, _unb64(digest))


def parse_passwords(text: str, reserved: set[str]) -> dict[str, Person]:
    """The people of a password file; ``reserved`` are names no person may have (the services
    and tools: a person called `console` would hold the console's own rights)."""
    people: dict[str, Person] = {}
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(":")
        if len(parts) != 3 or not parts[2].startswith("scrypt$") or parts[2].count("$") != 5:
            raise PasswordFileError(f"line {number}: write NAME:ROLE:scrypt$N$r$p$SALT$HASH "
                                    "(`python -m services.console.passwd` writes them)")
        name, role, hashed = parts
        if not NAME.match(name) or name in reserved or name == ANONYMOUS:
            raise PasswordFileError(f"line {number}: {name!r} cannot be a person's name (a lowercase letter, then a-z 0-9 _ -; "
                                    "not a service's)")
        if role not in PERSON_ROLES:
            raise PasswordFileError(f"line {number}: role {role!r}; one of {', '.join(PERSON_ROLES)}")
        if name in people:
            raise PasswordFileError(f"line {number}: {name} twice")
        people[name] = Person(name, role, hashed)
    return people


def password_line(name: str, role: str, password: str) -> str:
    return f"{name}:{role}:{hash_password(password)}"


@dataclass(frozen=True)
class Login:
    name: str
    role: str
    expires: float


class Sessions:
    """Session tokens (random, 256 bits) of the people logged in, each until it expires."""

    def __init__(self, lifetime_s: float) -> None:
        self.lifetime_s = lifetime_s
        self._by_token: dict[str, Login] = {}

    def start(self, person: Person, now: float) -> str:
        self._expire(now)
        token = secrets.token_urlsafe(32)
        self._by_token[token] = Login(person.name, person.role, now + self.lifetime_s)
        return token

    def get(self, token: str | None, now: float) -> Login | None:
        login = self._by_token.get(token or "")
        if login is not None and login.expires <= now:
            del self._by_token[token]
            return None
        return login

    def end(self, token: str | None) -> None:
        self._by_token.pop(token or "", None)

    def _expire(self, now: float) -> None:
        for token in [t for t, login in self._by_token.items() if login.expires <= now]:
            del self._by_token[token]

    def __len__(self) -> int:
        return len(self._by_token)


class LoginThrottle:
    """Bad logins per address; an address with FAILURES_ALLOWED in the window waits it out."""

    def __init__(self, allowed: int = FAILURES_ALLOWED, window_s: float = FAILURE_WINDOW_S) -> None:
        self.allowed, self.window_s = allowed, window_s
        self._failures: dict[str, deque[float]] = {}

    def blocked_for(self, address: str, now: float) -> float:
        """Seconds ``address`` must wait before its next try (0: it may try)."""
        failures = self._failures.get(address)
        if not failures:
            return 0.0
        while failures and failures[0] <= now - self.window_s:
            failures.popleft()
        if not failures:
            del self._failures[address]
            return 0.0
        return failures[0] + self.window_s - now if len(failures) >= self.allowed else 0.0

    def failed(self, address: str, now: float) -> None:
        self._failures.setdefault(address, deque()).append(now)

    def succeeded(self, address: str) -> None:
        self._failures.pop(address, None)


def may(topics: tuple[Topic, ...], action: str, login: Login | None) -> bool:
    """Whether ``login`` (None: not logged in) may ``action``, by the bus's own rules."""
    key, ask = ACTIONS[action]
    name, role = (login.name, login.role) if login else (ANONYMOUS, "viewer")
    return (may_ask if ask else may_put)(topics, key, name, role)


def refusal(topics: tuple[Topic, ...], action: str, login: Login | None) -> str | None:
    """Why ``login`` may not ``action`` (one line for the page), or None when it may."""
    if may(topics, action, login):
        return None
    if login is None:
        return f"refused: {action} needs an operator's login; log in first"
    return f"refused: {login.name} (role {login.role}) may not {action}; only an operator may"


def console_refusal(topics: tuple[Topic, ...], name: str) -> dict[str, str]:
    """The actions the console's own identity ``name`` may not put on the bus (action -> why):
    the access control would drop them without a word, so the page says so instead."""
    out = {}
    for action, (key, ask) in ACTIONS.items():
        if not (may_ask if ask else may_put)(topics, key, name, "service"):
            out[action] = f"the console's identity {name} may not put {key} (schemas/topics.toml writers)"
    return out
