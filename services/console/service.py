"""The lab console: one web page for the people in the room (services/console/web.py serves it;
docs/services/console.md says what it shows and who may do what).

This is the bus side. Samples of the keys the page draws come off raw zenoh callbacks into an
inbox the web loop drains at each push (no node lock: the console never holds up the lab's
messages); a poller thread asks every service's status, the e-stop latch holders and the
recorder's sessions. What a person does on the page is put with the console's own identity,
which the access control lets write every operator key (schemas/topics.toml); whether the
person may is decided first, by the bus's own rules (services/console/auth.py). Every write is
checked for its effect, as the `lab` commands check theirs. The web server binds to 127.0.0.1
unless CONSOLE_HOST says otherwise, and serves HTTPS with the console's own lab certificate when
the bus is secure.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import orjson
import zenoh

import schemas
from ops import CommandError
from ops.estop import holders, release_all
from ops.params import controller_reason, get_params
from ops.pathcmd import current_path, describe, same_path
from schemas import codec
from schemas.messages import ControlParams, ForceTare, RecorderControl, RecorderSessions, ServiceStatus
from schemas.messages import Path as PathMessage
from services.bus import Node, QueryError, SettingsError, run_service
from services.bus.settings import env_float, env_path, env_web_server
from services.console import actions, auth, recordings
from services.identity import cert_path, key_path
from services.recordings import RecordingError, open_recording
from services.state_file import default_state_dir

NAME = "console"
# The keys the page draws (relative); everything else on the bus passes the console by.
DRAWN = ("pose/", "sim/truth/", "force/", "uwb/tag/", "control/status", "control/path", "control/params", "estop")
STATUS_EVERY_S = 1.0
LATCH_EVERY_S = 0.5
SESSIONS_EVERY_S = 2.0
ASK_TIMEOUT_S = 0.8
CONFIRM_S = 3.0
INBOX_MAX = 20_000
REPEATS, REPEAT_GAP_S = 3, 0.05  # an engage is put three times, as `lab estop` does


@dataclass(frozen=True)
class ConsoleConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    tls: str = "auto"
    push_hz: float = 10.0
    passwords: Path | None = None
    session_h: float = 8.0
    recordings_dir: Path = Path("recordings")
    reports_dir: Path = Path("console-reports")

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "ConsoleConfig":
        passwords = env_path(env, "CONSOLE_PASSWORDS", must_exist=True,
                             doc="the people who may log in: `NAME:ROLE:scrypt$…` lines (`python -m services.console.passwd` "
                                 "writes them); unset: nobody logs in, the page only watches and engages the e-stop")
        if passwords is not None:
            check_password_file(passwords)
        host, port, tls = env_web_server(env, "CONSOLE", 8080, "the web server", "http")
        return cls(
            host=host, port=port, tls=tls,
            push_hz=env_float(env, "CONSOLE_PUSH_HZ", 10.0, lo=10.0, hi=50.0,
                              doc="each page is sent the lab's state at least this often, and at once on each box pose"),
            passwords=passwords,
            session_h=env_float(env, "CONSOLE_SESSION_H", 8.0, lo=0.01, hi=168.0, doc="how long a login lasts, hours"),
            recordings_dir=env_path(env, "RECORDINGS_DIR", Path("recordings"),
                                    doc="where session files go (the console serves them from there)"),
            reports_dir=env_path(env, "CONSOLE_REPORTS_DIR", default_state_dir(env) / "console-reports",
                                 doc="where the console keeps the `lab report` pages it made"),
        )


def check_password_file(path: Path) -> dict[str, auth.Person]:
    try:
        return auth.parse_passwords(path.read_text(encoding="utf-8"), set(schemas.services()) | set(schemas.tools()))
    except OSError as exc:
        raise SettingsError(f"CONSOLE_PASSWORDS={path}: cannot read it: {exc.strerror}") from None
    except (auth.PasswordFileError, UnicodeDecodeError) as exc:
        raise SettingsError(f"CONSOLE_PASSWORDS={path}: {exc}") from None


class Passwords:
    """The password file, read again when it changes (a person added needs no restart)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._stamp: tuple[int, int] | None = None
        self._people: dict[str, auth.Person] = {}
        self.problem: str | None = None if path else "no password file (CONSOLE_PASSWORDS): log-ins are off"

    def find(self, name: str) -> auth.Person | None:
        if self.path is None:
            return None
        try:
            st = self.path.stat()
            if (st.st_mtime_ns, st.st_size) != self._stamp:
                self._people = check_password_file(self.path)
                self._stamp = (st.st_mtime_ns, st.st_size)
                self.problem = None
        except (OSError, SettingsError) as exc:
            self.problem = str(exc)
            self._people = {}
        return self._people.get(name)


class ConsoleBus:
    """What the console does on the bus, each call blocking (the web side runs them in threads)."""

    def __init__(self, node: Node, config: ConsoleConfig) -> None:
        self.node = node
        self.config = config
        self.topics = schemas.topics()
        self.identity = node.settings.identity or node.name
        self.cannot = auth.console_refusal(self.topics, self.identity) if node.settings.secure else {}
        # (kind, ...) from zenoh's threads to the web loop; a loop that stalls loses the oldest
        # (~50 s of the lab's samples), never the process its memory
        self.inbox: deque[tuple] = deque(maxlen=INBOX_MAX)
        self.sessions_answer: dict | None = None
        self.summaries: dict[str, dict] = {}
        self._summary_stamp: dict[str, tuple[int, int]] = {}
        self.present: set[str] = set()
        self.on_box = None  # called from zenoh's thread on each box pose: the web side pushes it at once

    # --- what comes in ---------------------------------------------------------------------------

    def on_sample(self, sample: zenoh.Sample) -> None:
        rel = str(sample.key_expr)[len(self.node.settings.prefix) + 1:]
        if sample.kind != zenoh.SampleKind.PUT or not rel.startswith(DRAWN) or rel.endswith("/raw") and rel.startswith("force/"):
            return
        try:
            msg = orjson.loads(sample.payload.to_bytes())
        except orjson.JSONDecodeError:
            self.node.count("rejected")
            return
        if isinstance(msg, dict):
            self.node.count("received")
            self.inbox.append(("sample", rel, msg, time.time()))
            if rel == "pose/box" and self.on_box is not None:
                self.on_box()

    def on_token(self, sample: zenoh.Sample) -> None:
        self.inbox.append(("token", str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT))

    def poll(self, stop: threading.Event) -> None:
        """Statuses every STATUS_EVERY_S, the latch every LATCH_EVERY_S, the recordings every
        SESSIONS_EVERY_S, until ``stop``; a failed ask is counted and tried again next time."""
        due = {"status": 0.0, "latch": 0.0, "sessions": 0.0}
        while not stop.is_set():
            now = time.monotonic()
            for what, every, ask in (("latch", LATCH_EVERY_S, self._ask_latch), ("status", STATUS_EVERY_S, self._ask_status),
                                     ("sessions", SESSIONS_EVERY_S, self._ask_sessions)):
                if now >= due[what]:
                    due[what] = now + every
                    self.node.guarded(f"asking for the {what}", ask)
            stop.wait(max(0.02, min(due.values()) - time.monotonic()))

    def _ask_latch(self) -> None:
        answers = {h: codec.to_dict(m) for h, m in holders(self.node).items()}
        self.inbox.append(("latch", answers))

    def _ask_status(self) -> None:
        for _key, status in self.node.get("service/*/status", ServiceStatus, timeout=ASK_TIMEOUT_S):
            self.inbox.append(("status", codec.to_dict(status), time.time()))

    def _ask_sessions(self) -> None:
        try:
            answers = self.node.get("recorder/sessions", RecorderSessions, timeout=ASK_TIMEOUT_S)
        except QueryError:
            answers = []
        self.sessions_answer = codec.to_dict(answers[0][1]) if answers else None
        self._scan_recordings()

    def _scan_recordings(self) -> None:
        """The files in the console's recordings directory, each summary read once per change."""
        directory = self.config.recordings_dir
        present = set()
        try:
            entries = list(os.scandir(directory))
        except OSError:
            entries = []
        for entry in entries:
            name = recordings.file_name(entry.name)
            if name is None or not entry.is_file():
                continue
            present.add(name)
            st = entry.stat()
            stamp = (st.st_mtime_ns, st.st_size)
            if self._summary_stamp.get(name) != stamp:
                self._summary_stamp[name] = stamp
                try:
                    self.summaries[name] = recordings.summary_of(open_recording(Path(directory) / name))
                except RecordingError as exc:
                    self.summaries[name] = {"bytes": st.st_size, "problem": str(exc)}
        self.present = present

    def recording_rows(self) -> list[dict]:
        return recordings.rows(self.sessions_answer, self.summaries, set(self.present), time.time())

    # --- what a person does ----------------------------------------------------------------------

    def _check_identity(self, action: str) -> None:
        if action in self.cannot:
            raise CommandError(f"refused: {self.cannot[action]}")

    def engage(self, who: str, address: str) -> str:
        """Put an engage at once (then twice more); returns its id."""
        engage_id = uuid.uuid4().hex[:16]
        msg = actions.engage_message(who, address, engage_id, time.time())
        for i in range(REPEATS):
            if i:
                time.sleep(REPEAT_GAP_S)
            self.node.put("estop", msg)
        return engage_id

    def release(self, who: str) -> str:
        self._check_identity("release")
        answers = release_all(self.node, "released on the console", actions.source(who), repeats=REPEATS)
        if not answers:
            raise CommandError("no e-stop latch holder (radio, controller) answers: nothing to release")
        still = self._confirm(lambda: {h: a for h, a in holders(self.node).items() if a.engaged})
        if still:
            raise CommandError("e-stop release NOT confirmed: " +
                               "; ".join(f"{h}: still engaged: {a.reason} ({a.source})" for h, a in sorted(still.items())))
        return f"e-stop released; confirmed by {', '.join(sorted(answers))}"

    def put_path(self, msg: PathMessage) -> str:
        self._check_identity("path")
        current_path(self.node, ASK_TIMEOUT_S)  # somebody must be there to take it
        self.node.put("control/path", msg)

        def kept() -> str | None:
            held = current_path(self.node, ASK_TIMEOUT_S)
            return None if held is not None and same_path(held, msg) else describe(held)

        held = self._confirm(kept)
        if held:
            reason = controller_reason(self.node, "path")
            raise CommandError(f"the controller kept {held}" + (f": {reason}" if reason else ""))
        return f"path set: {describe(msg)}"

    def params_known(self) -> list[str]:
        return sorted(get_params(self.node, ASK_TIMEOUT_S).values)

    def put_params(self, msg: ControlParams) -> str:
        self._check_identity("params")
        self.node.put("control/params", msg)

        def differ() -> dict:
            now = get_params(self.node, ASK_TIMEOUT_S).values
            return {k: now.get(k) for k, v in msg.values.items() if not _same(now.get(k), v)}

        kept = self._confirm(differ)
        if kept:
            reason = controller_reason(self.node, "params")
            raise CommandError("the controller kept " + ", ".join(f"{k}={v}" for k, v in kept.items())
                               + (f": {reason}" if reason else ""))
        return "params set: " + ", ".join(f"{k}={v}" for k, v in sorted(msg.values.items()))

    def tare(self, key: str, msg: ForceTare) -> str:
        self._check_identity("tare")
        self.node.put(key, msg)
        return f"tare sent on {self.node.key(key)}"

    def record(self, msg: RecorderControl) -> str:
        self._check_identity("record")
        before = self.node.get("recorder/sessions", RecorderSessions, timeout=ASK_TIMEOUT_S)
        if not before:
            raise CommandError(f"no recorder answered on {self.node.key('recorder/sessions')} (is it running?)")
        self.node.put("recorder/control", msg)
        want = msg.action == "start"

        def pending():
            answers = self.node.get("recorder/sessions", RecorderSessions, timeout=ASK_TIMEOUT_S)
            return None if answers and answers[0][1].recording == want else "pending"

        if self._confirm(pending):
            raise CommandError(f"the recorder did not {msg.action} a session (`lab status recorder` says why)")
        after = self.node.get("recorder/sessions", RecorderSessions, timeout=ASK_TIMEOUT_S)
        s = after[0][1].sessions[0] if after and after[0][1].sessions else {}
        return f"recording {s.get('name')}" if want else f"stopped {s.get('name')}: {s.get('messages')} messages, {s.get('lost')} lost"

    @staticmethod
    def _confirm(left):
        """``left()`` until it returns nothing (done) or CONFIRM_S passes; returns what is left."""
        deadline = time.monotonic() + CONFIRM_S
        while True:
            remaining = left()
            if not remaining or time.monotonic() >= deadline:
                return remaining
            time.sleep(0.1)


def _same(a: object, b: object) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))
    return a == b


def ssl_files(node: Node, config: ConsoleConfig) -> tuple[Path, Path] | None:
    bus = node.settings
    if config.tls == "off" or not bus.secure:
        return None
    name = bus.identity or node.name
    return cert_path(bus.certs_dir, name), key_path(bus.certs_dir, name)


def serve(node: Node, config: ConsoleConfig) -> None:
    from services.console.web import WebServer  # aiohttp: only in the process that serves

    bus = ConsoleBus(node, config)
    web = WebServer(bus, config, Passwords(config.passwords), ssl_files(node, config))
    bus.on_box = web.poke
    stop = threading.Event()
    subscriber = node.session.declare_subscriber(node.key("**"), bus.on_sample)
    tokens = node.session.liveliness().declare_subscriber(node.key("alive/*"), bus.on_token, history=True)
    poller = threading.Thread(target=bus.poll, args=(stop,), name="console-poll", daemon=True)
    try:
        for rel in ("control/path", "control/params"):  # put before the console started: asked once
            for reply in node.session.get(node.key(rel), timeout=1.0):
                if reply.ok is not None:
                    bus.on_sample(reply.ok)
        web.start()
        poller.start()
        node.on_status(lambda: node.detail.update(web.status()))
        if bus.cannot:
            node.log.warning("the console's identity may not: %s", "; ".join(bus.cannot.values()))
        node.ready()
        node.spin(1.0, web.check)
    finally:
        stop.set()
        web.stop()
        tokens.undeclare()
        subscriber.undeclare()


def main(env=None) -> int:
    env = os.environ if env is None else env
    return run_service(NAME, ConsoleConfig.from_env, serve, env)
