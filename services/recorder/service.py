"""The recorder service: subscribes the recorded key expressions, hands every payload to
`core.Recorder` (schema check, gap count, history ring, MCAP session), and answers
`lab/recorder/control`, `lab/recorder/sessions` and `lab/history/**`. A 10 Hz tick flushes
(at least once a second), rotates and refreshes the status.

It subscribes with raw zenoh callbacks rather than `Node.subscribe`: the recorder must write the
bytes exactly as they were published, and decoding every message into a dataclass only to encode
it again would halve its rate. Everything else goes through the bus layer. It never publishes on
a recorded key.

The keys the topic list lets the router shed (drop, data_low or background: raw readings,
echoes, truth, status) come in on a second session of their own, so on a link of their own: a
flood of raw fixes fills that link's queue and socket, never the one the poses, forces and
commands come in on, which the router would otherwise shed behind it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from schemas import codec, key_matches
from schemas.messages import ControlParams, Path, RecorderControl, RecorderSessions
from services.bus import Node, QueryError, Request, run_service
from services.bus.qos import Qos, key_qos
from services.recorder.core import Recorder, RecorderConfig, SessionError
from services.recorder.history import REPLY_BUDGET_BYTES, WindowError, history_reply, parse_window
from services.recorder.lag import LagHistogram
from services.recordings import replay_of

TICK_S = 0.1
# Put-only keys whose owners also answer a get: asked at the start of a session and whenever the
# controller comes up, so the path and gains in force are in the file even when the recorder
# started first (`lab up`: the controller's defaults are never put).
ASK_AT_START = (("control/path", Path), ("control/params", ControlParams))
ASKED_BY = "alive/controller"
ASK_ROUNDS = 6  # a new token comes a moment before its queryables: ask again, 0.5 s apart
ASK_RETRY_S = 0.5
BULK_CONNECT_MS = 5000  # the router answered the node a moment ago


def sheddable(qos: Qos) -> bool:
    """A key the router may shed toward a slow consumer, at a priority below the lab's data."""
    return qos.congestion == "drop" and qos.priority in ("data_low", "background")


class _RecorderService:
    """The recorder's bus side: the `Recorder` core and a handler per key it declares, each
    called under the node's lock (the raw sample callbacks take it themselves)."""

    def __init__(self, node: Node, config: RecorderConfig) -> None:
        self.node = node
        self.config = config
        self.recorder = Recorder(config, prefix=node.settings.prefix, host=node.detail.get("host"))
        self.subscribers: list[zenoh.Subscriber] = []
        self.bulk: zenoh.Session | None = None  # the sheddable keys' own session, opened by declare
        self.lag = LagHistogram()  # router timestamp -> handled, per sample
        self._lost_reported = 0
        self.problem: str | None = None  # why the last start failed (a bad directory): degraded, still serving

    # --- the steps of `serve` -----------------------------------------------------------------

    def declare(self) -> None:
        """The recorded key expressions (raw), recorder/control, recorder/sessions, history/**."""
        node = self.node
        for pattern in self.config.keys:
            session = self._session_for(pattern)
            self.subscribers.append(session.declare_subscriber(node.key(pattern), self._on_sample_for(pattern)))
        self.subscribers.append(node.session.liveliness().declare_subscriber(
            node.key(ASKED_BY), self._on_controller_token, history=True))
        node.subscribe("recorder/control", RecorderControl, self.on_control_put)
        node.queryable("recorder/control", self.on_control_get)
        node.queryable("recorder/sessions", lambda _req: self.recorder.sessions_message(time.time()))
        # Unlocked: it copies the window under the lock and decodes it outside, so a big reply
        # never holds up the recording.
        node.queryable("history/**", self.on_history, locked=False)

    def _session_for(self, pattern: str) -> zenoh.Session:
        if not sheddable(key_qos(pattern)):
            return self.node.session
        if self.bulk is None:
            self.bulk = zenoh.open(self.node.settings.zenoh_config(BULK_CONNECT_MS, self.node.name))
        return self.bulk

    def autostart(self) -> None:
        """A session at once when RECORDER_AUTOSTART names one."""
        if self.config.autostart:
            with self.node.lock:
                try:
                    self.control(RecorderControl(t=time.time(), action="start", name=self.config.autostart,
                                                 source="RECORDER_AUTOSTART"))
                except QueryError as exc:
                    # A recordings directory that cannot be used must not take the lab down: the
                    # history and the status need no disk. Degraded, with the reason.
                    self.node.log.error("RECORDER_AUTOSTART %s: not recording: %s", self.config.autostart, exc)

    def tick(self) -> None:
        """Every TICK_S: flush, rotate, refresh the status."""
        self.recorder.tick(time.time())
        self.refresh()

    def close(self) -> None:
        """Undeclare the raw subscribers and close the bulk session, then the recording's file."""
        for sub in self.subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError as exc:
                self.node.log.debug("undeclare: %s", exc)
        if self.bulk is not None:
            self.bulk.close()
        with self.node.lock:
            self.recorder.close(time.time())
            self.refresh()

    def refresh(self) -> None:
        """The status detail, the lost-message count and the health (degraded while the last
        session failed and none is open, or the open one waits for the disk)."""
        node, recorder = self.node, self.recorder
        node.detail.update(recorder.status_detail())
        node.detail["lag_ms"] = self.lag.detail()
        if recorder.gaps.total_lost > self._lost_reported:
            node.count("lost", recorder.gaps.total_lost - self._lost_reported)
            self._lost_reported = recorder.gaps.total_lost
        last = recorder.finished[0] if recorder.finished else None
        failed = recorder.session is None and last is not None and last.state == "failed"
        session = recorder.session
        if session is None:
            node.detail["problem"] = self.problem
        else:  # a session waiting for the disk says why
            node.detail["problem"] = session.reason if session.state == "waiting" else None
        node.health = "degraded" if failed or node.detail["problem"] else "ok"

    # --- the recorded keys --------------------------------------------------------------------

    def _on_sample_for(self, pattern: str) -> Callable[[zenoh.Sample], None]:
        """The raw callback for one recorded key expression: the bytes as published, recorded
        only by the first key expression that covers the key."""
        node, recorder, lag = self.node, self.recorder, self.lag
        prefix_len = len(node.settings.prefix) + 1

        def on_sample(sample: zenoh.Sample) -> None:
            stamp = sample.timestamp  # the router's hybrid logical clock (services/router/router.json5)
            log_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else time.time_ns()
            key = str(sample.key_expr)[prefix_len:]
            if sample.kind != zenoh.SampleKind.PUT:
                return  # a DELETE carries nothing to record
            payload = sample.payload.to_bytes()
            source = sample.source_info
            publisher = f"{source.source_id.zid}/{source.source_id.eid}" if source is not None else None
            attachment = sample.attachment
            replay = replay_of(attachment.to_bytes()) if attachment is not None else None
            with node.lock:
                if node.stop_event.is_set():
                    return
                if recorder.route(key).owner != pattern:
                    return  # another, earlier key expression records this key
                if stamp is not None:
                    lag.add(time.time_ns() - log_ns)
                reason = recorder.on_message(key, payload, log_ns, publisher, replay, arrival_time=stamp is None)
            node.count("received")
            if reason is not None:
                node.count("rejected")
                node.throttled.warning(f"reject:{key}", f"not recorded, a bad message on {key}: {reason}")
        return on_sample

    def _on_controller_token(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self.node.lock:
            session = self.recorder.session
            name = session.name if session is not None else None
        if name is not None:
            self._ask_in_background(name)

    def _ask_in_background(self, session_name: str) -> None:
        threading.Thread(target=self.ask_latched, args=(session_name,), daemon=True, name="ask-latched").start()

    def ask_latched(self, session_name: str) -> None:
        """ASK_AT_START's keys for the session named (in a thread of its own): each answer is
        recorded, unless the same value is in force already; unanswered keys are asked again."""
        node, recorder = self.node, self.recorder
        pending = [(key, cls) for key, cls in ASK_AT_START if recorder.route(key).owner is not None]
        for attempt in range(ASK_ROUNDS):
            if attempt and node.stop_event.wait(ASK_RETRY_S):
                return
            unanswered = []
            for key, cls in pending:
                try:
                    answers = node.get(key, cls, timeout=1.0)
                except (QueryError, zenoh.ZError) as exc:
                    node.log.debug("no answer on %s: %s", key, exc)
                    answers = []
                if not answers:
                    unanswered.append((key, cls))
                    continue
                payload = codec.encode(answers[0][1])
                with node.lock:
                    session = recorder.session
                    if session is None or session.name != session_name:
                        return
                    if recorder.latched.get(key) != payload:
                        # an answer, not a sample: logged when it came (not counted as unstamped)
                        recorder.on_message(key, payload, time.time_ns())
            pending = unanswered
            if not pending:
                return

    # --- recorder/control, recorder/sessions, history/** -----------------------------------------

    def control(self, msg: RecorderControl) -> RecorderSessions:
        """Start or stop a session; QueryError with the core's reason if it refuses."""
        recorder = self.recorder
        now = time.time()
        try:
            if msg.action == "start":
                try:
                    session = recorder.start(now, msg.name, msg.params, msg.source or "")
                except SessionError as exc:
                    if recorder.session is None:  # "already recording" is no problem of the recorder's
                        self.problem = f"cannot start session {msg.name or ''}: {exc}".replace("  ", " ")
                        self.refresh()
                    raise
                self.problem = None
                self._ask_in_background(session.name)
            else:
                session = recorder.stop(now)
        except SessionError as exc:
            raise QueryError(str(exc)) from None
        self.refresh()
        return recorder.sessions_message(now, only=session)

    def on_control_put(self, msg: RecorderControl, _key: str) -> None:
        try:
            self.control(msg)
        except QueryError as exc:
            self.node.log.warning("recorder/control %s refused: %s", msg.action, exc)

    def on_control_get(self, request: Request) -> RecorderSessions:
        """No payload: the open session (or none); a RecorderControl payload: do it."""
        recorder = self.recorder
        if not request.payload:
            now = time.time()
            return recorder.sessions_message(now, only=recorder.session) if recorder.session else \
                RecorderSessions(t=now, recording=False, directory=str(self.config.recordings_dir), sessions=[])
        if request.key != "recorder/control":  # the access control tells askers apart by the exact key only
            raise QueryError("a recorder control must be asked on recorder/control itself, not a wildcard")
        try:
            msg = codec.decode(RecorderControl, request.payload)
        except codec.MessageError as exc:
            raise QueryError(f"not a clusterbus.RecorderControl.v1 payload: {exc}") from None
        return self.control(msg)

    def on_history(self, request: Request) -> list[tuple[str, bytes]]:
        """history/<key or pattern>?<window>: each matching key's recent messages, encoded. The
        window is copied under the lock (references only) and spliced into the reply outside it."""
        recorder = self.recorder
        now = time.time()
        pattern = request.key[len("history/"):] if request.key.startswith("history/") else "**"
        try:
            window = parse_window(request.params, now)
        except WindowError as exc:
            raise QueryError(str(exc)) from None
        history = recorder.history
        with self.node.lock:
            if "*" in pattern:
                keys = [k for k in history.keys() if key_matches(pattern, k)]
                if not keys:
                    raise QueryError(f"no keys matching {pattern} in the recorder's history")
            else:
                if pattern not in history.keys() and recorder.route(pattern).owner is None:
                    raise QueryError(f"the recorder keeps no history of {pattern} (it subscribes {', '.join(self.config.keys)})")
                keys = [pattern]
            copied = [(k, history.window(k, window, REPLY_BUDGET_BYTES), history.oldest_t(k)) for k in keys]
        return [(f"history/{k}", history_reply(k, samples, window, now, oldest)) for k, samples, oldest in copied]


def serve(node: Node, config: RecorderConfig) -> None:
    service = _RecorderService(node, config)
    try:
        service.declare()
        service.autostart()
        service.refresh()
        node.spin(TICK_S, service.tick)
    finally:
        service.close()


def main(env=None) -> int:
    return run_service("recorder", RecorderConfig.from_env, serve, env)
