"""Typed, frozen settings read once from the environment at start-up.

`BusSettings.from_env()` reads the ZENOH_* variables and LAB_PREFIX; `env_*` helpers let each
service read its own variables the same way. A bad value raises `SettingsError` naming the
variable, and `exit_on_bad_settings` turns that into a one-line message and exit status 2, so a
misconfigured service stops at start instead of misbehaving later. Nothing here touches zenoh
beyond building its Config.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from collections.abc import Callable, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import zenoh

MODES = ("client", "peer", "router")
TRANSPORTS = ("tcp", "tls")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(
    r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):\d{1,5}(#.*)?$|^unixsock-stream/.+$"
)
_PREFIX = re.compile(r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")
# connect/retry as one object: zenoh rejects sub-key paths. 250 ms first retry, 500 ms
# cap: a client reattaches ~0.3 s after its router returns, instead of zenoh's default ~4 s.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 500, "period_increase_factor": 2}


class SettingsError(ValueError):
    """A configuration value that cannot be used; the message names the variable."""


@dataclass(frozen=True)
class BusSettings:
    """How this process joins the bus."""

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    prefix: str = "lab"
    transport: str = "tls"  # mutual TLS with the lab's certificates; tcp: plain, asked for explicitly
    certs_dir: Path | None = None  # with tls
    identity: str | None = None  # the certificate presented; None: the process's own name

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> "BusSettings":
        env = os.environ if env is None else env
        mode = env_choice(env, "ZENOH_MODE", MODES, "client", doc="how the process joins the bus (the router always runs as `router`)")
        connect = env_endpoints(env, "ZENOH_CONNECT",
            doc="the routers to connect to (`tcp/host:port`, …; default `tcp/127.0.0.1:7447` for a client)")
        listen = env_endpoints(env, "ZENOH_LISTEN", doc="endpoints to listen on")
        config_file = env_path(env, "ZENOH_CONFIG", must_exist=True,
            doc="a zenoh JSON5 config file, applied first; the variables go on top")
        prefix = env_str(env, "LAB_PREFIX", "lab", doc="key prefix: key chunks of letters, digits, `_`, `-`, no wildcards")
        if not _PREFIX.match(prefix):
            raise SettingsError(
                f"LAB_PREFIX={prefix!r}: use key chunks of letters, digits, '_' or '-' separated by '/', no wildcards"
            )
        if config_file is not None:
            try:
                zenoh.Config.from_file(str(config_file))
            except Exception as exc:  # zenoh raises its own error type with the parse position
                raise SettingsError(f"ZENOH_CONFIG={config_file}: not a valid zenoh config: {exc}") from None
        if mode == "client" and not connect and config_file is None:
            connect = (DEFAULT_ROUTER,)
        transport = env_choice(env, "LAB_TRANSPORT", TRANSPORTS, "tls",
                               doc="`tls`: mutual TLS with the lab's certificates, every tcp/ endpoint carried over TLS; "
                                   "`tcp`: plain, no access control (for development; every service warns)")
        identity = env_str(env, "LAB_IDENTITY",
                           doc="with tls, the certificate to present (unset: a service's own name; `operator` for `lab` commands)")
        certs = None
        if transport == "tls":
            from services.identity import certs_dir

            certs = certs_dir(env)
        return cls(mode=mode, connect=connect, listen=listen, config_file=config_file, prefix=prefix,
                   transport=transport, certs_dir=certs, identity=identity)

    def check_identity(self, name: str) -> None:
        """With tls, the certificate ``name`` (or LAB_IDENTITY) presents is usable: raises
        SettingsError with one line naming the file and the problem. A bad certificate would
        otherwise only show as a router that never answers."""
        if self.transport != "tls":
            return
        from services.identity import IdentityError, check_identity

        try:
            check_identity(self.certs_dir, self.identity or name)
        except IdentityError as exc:
            raise SettingsError(f"LAB_TRANSPORT=tls: {exc}") from None

    def zenoh_config(self, connect_timeout_ms: int = -1, name: str | None = None) -> zenoh.Config:
        """The zenoh Config: the optional file first, then what the variables say on top.
        ``name`` is whose certificate a tls session presents, unless LAB_IDENTITY says.

        Services wait for their router forever (-1); command-line tools pass a few seconds so
        a missing router is an error, not a hang."""
        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps([self._endpoint(e) for e in self.connect]))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps([self._endpoint(e) for e in self.listen]))
        elif self.transport == "tls" and self.mode == "router":  # the file's listen endpoints, over TLS
            conf.insert_json5("listen/endpoints", json.dumps([self._endpoint(e) for e in _endpoints_of(conf, "listen")]))
        if self.transport == "tls":
            conf.insert_json5("transport/link/tls", json.dumps(self._tls(self.identity or name or "")))
        if self.config_file is None:
            # Multicast does not cross Docker bridges and finds strangers on lab LANs: explicit
            # endpoints only. A user config file decides for itself.
            conf.insert_json5("scouting/multicast/enabled", "false")
        if self.mode == "client":
            conf.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        return conf

    def _endpoint(self, endpoint: str) -> str:
        return "tls/" + endpoint[4:] if self.transport == "tls" and endpoint.startswith("tcp/") else endpoint

    def _tls(self, name: str) -> dict:
        """zenoh's transport/link/tls block: the lab CA, and ``name``'s certificate both to
        connect and (a router) to listen; mutual, so both sides must show one."""
        from services.identity import cert_path, key_path

        assert self.certs_dir is not None
        cert, key = str(cert_path(self.certs_dir, name)), str(key_path(self.certs_dir, name))
        return {"root_ca_certificate": str(cert_path(self.certs_dir, "ca")), "enable_mtls": True,
                "connect_certificate": cert, "connect_private_key": key,
                "listen_certificate": cert, "listen_private_key": key}

    @property
    def secure(self) -> bool:
        return self.transport == "tls"

    def describe(self) -> dict:
        return {
            "mode": self.mode,
            "connect": [self._endpoint(e) for e in self.connect],
            "listen": [self._endpoint(e) for e in self.listen],
            "config_file": str(self.config_file) if self.config_file else None,
            "prefix": self.prefix,
            "secure": self.secure,
        }


def _endpoints_of(conf: zenoh.Config, what: str) -> list[str]:
    endpoints = json.loads(conf.get_json(f"{what}/endpoints"))
    if isinstance(endpoints, dict):  # per-mode form: {router: [...], peer: [...]}
        endpoints = endpoints.get("router", [])
    return list(endpoints)


# --- typed readers for any service's variables --------------------------------------------


@dataclass(frozen=True)
class Setting:
    """One variable a service reads, as `lab config` lists it."""

    name: str
    kind: str  # text | choice | number | integer | boolean | path | endpoints | json
    default: object
    allowed: str  # the range or the choices ("" when any value of the kind goes)
    doc: str


class SettingsRecorder(Mapping[str, str]):
    """An empty environment that notes every variable read from it, with what the reader says
    of it: a config class's ``from_env(SettingsRecorder())`` lists the service's settings (the
    ones it reads when nothing is set; a variable read only when another is set shows too once
    that is set in ``preset``)."""

    def __init__(self, preset: Mapping[str, str] | None = None) -> None:
        self.preset = dict(preset or {})
        self.seen: dict[str, Setting] = {}

    def __getitem__(self, name: str) -> str:
        return self.preset[name]

    def __iter__(self):
        return iter(self.preset)

    def __len__(self) -> int:
        return len(self.preset)

    def note(self, setting: Setting) -> None:
        old = self.seen.get(setting.name)
        if old is None or (old.kind == "text" and setting.kind != "text") or (setting.doc and not old.doc):
            self.seen[setting.name] = Setting(setting.name, setting.kind, setting.default, setting.allowed,
                                              setting.doc or (old.doc if old else ""))


def _note(env: Mapping[str, str], name: str, kind: str, default: object, allowed: str = "", doc: str = "") -> None:
    if isinstance(env, SettingsRecorder):
        env.note(Setting(name, kind, default, allowed, doc))


def _number(x: float) -> str:
    if float(x).is_integer() and abs(x) < 1e15:
        return f"{int(x):,}" if abs(x) >= 100_000 else str(int(x))
    return f"{x:g}"


def _span(lo: float | None, hi: float | None) -> str:
    lo_s = None if lo is None or lo == -math.inf else _number(lo)
    hi_s = None if hi is None or hi == math.inf else _number(hi)
    if lo_s and hi_s:
        return f"{lo_s}–{hi_s}"
    return f"≥ {lo_s}" if lo_s else (f"≤ {hi_s}" if hi_s else "")


def env_str(env: Mapping[str, str], name: str, default: str | None = None, *, required: bool = False,
            doc: str = "") -> str:
    _note(env, name, "text", default, "required" if required else "", doc)
    raw = env.get(name)
    if raw is None or raw.strip() == "":
        if required:
            raise SettingsError(f"{name} is required but not set")
        return default  # type: ignore[return-value]
    return raw.strip()


def env_choice(env: Mapping[str, str], name: str, choices: tuple[str, ...], default: str, *, doc: str = "") -> str:
    _note(env, name, "choice", default, ", ".join(choices), doc)
    value = env_str(env, name, default)
    if value not in choices:
        raise SettingsError(f"{name}={value!r}: must be one of {', '.join(choices)}")
    return value


def env_float(
    env: Mapping[str, str], name: str, default: float, *, lo: float = -math.inf, hi: float = math.inf, doc: str = ""
) -> float:
    _note(env, name, "number", default, _span(lo, hi), doc)
    raw = env_str(env, name)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        raise SettingsError(f"{name}={raw!r}: not a number") from None
    if not math.isfinite(value) or not lo <= value <= hi:
        raise SettingsError(f"{name}={raw!r}: must be a finite number in [{lo}, {hi}]")
    return value


def env_int(env: Mapping[str, str], name: str, default: int, *, lo: int | None = None, hi: int | None = None,
            doc: str = "") -> int:
    _note(env, name, "integer", default, _span(lo, hi), doc)
    raw = env_str(env, name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise SettingsError(f"{name}={raw!r}: not an integer") from None
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise SettingsError(f"{name}={raw!r}: must be in [{lo}, {hi}]")
    return value


def env_bool(env: Mapping[str, str], name: str, default: bool, *, doc: str = "") -> bool:
    _note(env, name, "boolean", default, "true, false", doc)
    raw = env_str(env, name)
    if raw is None:
        return default
    lowered = raw.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise SettingsError(f"{name}={raw!r}: use true or false")


def env_web_server(env: Mapping[str, str], prefix: str, port: int, server: str, scheme: str) -> tuple[str, int, str]:
    """``(host, port, tls)`` of a service's web server from PREFIX_HOST, PREFIX_PORT and
    PREFIX_TLS: loopback unless told otherwise, ``scheme``s:// with the service's own lab
    certificate when the bus is secure (``auto``) or never (``off``)."""
    return (
        env_str(env, f"{prefix}_HOST", "127.0.0.1",
                doc=f"address {server} binds to (`0.0.0.0`: every interface; a container sets it)"),
        env_int(env, f"{prefix}_PORT", port, lo=1, hi=65535, doc=f"{server}'s port"),
        env_choice(env, f"{prefix}_TLS", ("auto", "off"), "auto",
                   doc=f"`auto`: {scheme}s:// with the service's lab certificate when the bus is secure; `off`: {scheme}:// always"),
    )


def env_path(env: Mapping[str, str], name: str, default: Path | None = None, *, must_exist: bool = False,
             doc: str = "") -> Path | None:
    _note(env, name, "path", None if default is None else str(default), "an existing file" if must_exist else "", doc)
    raw = env_str(env, name)
    if raw is None:
        return default
    path = Path(raw).expanduser()
    if must_exist and not path.is_file():
        raise SettingsError(f"{name}={raw!r}: no such file")
    return path


def env_endpoints(env: Mapping[str, str], name: str, *, doc: str = "") -> tuple[str, ...]:
    _note(env, name, "endpoints", None, "comma-separated zenoh endpoints", doc)
    raw = env_str(env, name)
    if raw is None:
        return ()
    endpoints = tuple(e.strip() for e in raw.split(",") if e.strip())
    for e in endpoints:
        if not _ENDPOINT.match(e):
            raise SettingsError(f"{name}: {e!r} is not a zenoh endpoint like tcp/127.0.0.1:7447")
        port = e.rsplit(":", 1)[-1].split("#")[0]
        if port.isdigit() and not 0 <= int(port) <= 65535:
            raise SettingsError(f"{name}: {e!r} has port {port} outside 0-65535")
    return endpoints


def env_json(env: Mapping[str, str], name: str, default: object, check: Callable[[object], None] | None = None,
             *, doc: str = "") -> object:
    """A JSON value from a variable (e.g. a tag-to-body map); ``check`` raises ValueError to reject it."""
    _note(env, name, "json", default, "", doc)
    raw = env_str(env, name)
    if raw is None:
        return default
    try:
        value = json.loads(raw)
        if check is not None:
            check(value)
    except ValueError as exc:
        raise SettingsError(f"{name}: {exc}") from None
    return value


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def env_log_level(env: Mapping[str, str]) -> str:
    """LAB_LOG_LEVEL, any case."""
    level = env_str(env, "LAB_LOG_LEVEL", "INFO", doc="how much every service logs").upper()
    _note(env, "LAB_LOG_LEVEL", "choice", "INFO", ", ".join(LOG_LEVELS), "how much every service logs")
    if level not in LOG_LEVELS:
        raise SettingsError(f"LAB_LOG_LEVEL={level!r}: must be one of {', '.join(LOG_LEVELS)}")
    return level


@contextmanager
def exit_on_bad_settings(service: str) -> Iterator[None]:
    """Turn a SettingsError raised inside into a clear message on stderr and exit status 2."""
    try:
        yield
    except SettingsError as exc:
        print(f"{service}: configuration error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
