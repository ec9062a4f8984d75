"""One service's place on the bus: session, typed publishers/subscribers/queryables, liveliness
token, status queryable, counters, and shutdown on SIGTERM/SIGINT.

Service code runs serialized: every subscriber handler, query handler and tick takes
`node.lock`, so the logic behind a service needs no locks of its own (threads a service starts
itself, e.g. a serial reader, take `node.lock` too). Work a service defers off its latency path
(`defer`: what follows a pose or a command the next service waits for) runs under the lock as
well, before the next input or DEFER_S later. Payloads are checked against their schema
before a handler sees them; a bad payload is counted as rejected, logged once in a while, and
dropped. This module never holds domain logic and never raises out of a zenoh callback.
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import itertools
import logging
import math
import os
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

import services
from schemas import codec
from schemas.messages import ServiceStatus
from services.bus.alarm import Alarm
from services.bus.priority import use_realtime_priority, wants_realtime
from services.bus.qos import Qos, key_qos
from services.bus.ratekeeper import Ratekeeper
from services.bus.settings import BusSettings, env_log_level, exit_on_bad_settings
from services.bus.watchdog import LOOP, HealthFile, HealthProbe, Heartbeats, LivenessSettings, Watchdog, report_stall

M = TypeVar("M")
log = logging.getLogger("clusterbus.bus")
JSON = zenoh.Encoding.APPLICATION_JSON
_SECRET = re.compile(r"password|secret|token|credential|passphrase", re.IGNORECASE)
STANDARD_COUNTERS = ("received", "rejected", "published", "dropped", "errors")
STATUS_LOCK_WAIT_S = 0.5
# Work deferred after a critical message (a pose, a command) waits this long at most: on a
# shared host it would take the core that the message's delivery downstream needs (a hop and a
# service's reaction take ~1-2 ms here). Anything the service takes in first runs it before.
DEFER_S = 0.003
# batches per priority of a client's link to its router (services/router/router.json5 says why)
CLIENT_QUEUE_SIZE = ('{control: 2, real_time: 4, interactive_high: 16, interactive_low: 4, data_high: 16, data: 16, '
                     'data_low: 16, background: 4}')


class BusUnavailable(RuntimeError):
    """The session could not be opened (no router within the connect timeout)."""


class QueryError(Exception):
    """Raised by a query handler to answer with an error (e.g. a bad selector parameter)."""


@dataclasses.dataclass(frozen=True)
class Request:
    """A get as a query handler sees it. ``key`` is relative to the prefix."""

    key: str
    params: dict[str, str]
    payload: bytes | None


class Throttled:
    """Logs the first of a kind at once, then at most one line per ``every_s`` with the count."""

    def __init__(self, logger: logging.Logger, every_s: float = 10.0) -> None:
        self._log, self._every, self._last, self._skipped = logger, every_s, {}, {}

    def warning(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -1e9) >= self._every:
            skipped = self._skipped.pop(kind, 0)
            self._last[kind] = now
            self._log.warning("%s%s", text, f" (and {skipped} more like it)" if skipped else "")
        else:
            self._skipped[kind] = self._skipped.get(kind, 0) + 1


class Publisher(Generic[M]):
    """Publishes one message type on one key; numbers stream messages with its own ``seq``."""

    def __init__(self, node: "Node", key: str, msg_cls: type[M], zpub: zenoh.Publisher) -> None:
        self.key, self._node, self._zpub = key, node, zpub
        self._numbered = codec.type_of(msg_cls).has_seq
        self._encode = codec.encoder(msg_cls)
        self._id = zpub.id  # a getter into zenoh on every call: read once
        self._next_seq = itertools.count().__next__  # atomic under the GIL, and no lock to take per message
        self._seq = 0  # the next seq, as far as `Node.counters` needs it (a racing put may lag it by one)
        self._failed = 0  # puts that raised: `Node.counters` counts _seq - _failed as published
        self._failed_lock = threading.Lock()

    def put(self, msg: M) -> int:
        """Send ``msg``; returns the sequence number it went out with (the message's own
        ``seq`` is replaced, so gaps seen by a subscriber always mean loss)."""
        seq = self._next_seq()
        self._seq = seq + 1
        # The source info names this publisher (session and entity), so a subscriber tells two
        # publishers of one key apart and counts each one's sequence on its own.
        try:
            self._zpub.put(self._encode(msg, seq if self._numbered else None),
                           source_info=zenoh.SourceInfo(self._id, seq))
        except BaseException:
            with self._failed_lock:
                self._failed += 1
            raise
        return seq


class Node:
    """A service on the bus. Use as a context manager: entering opens the session (waiting for
    the router if needed) and declares the liveliness token and status queryable; leaving
    undeclares everything and closes the session."""

    def __init__(
        self,
        name: str,
        settings: BusSettings,
        *,
        config: object = None,
        handle_signals: bool = True,
        announce: bool = True,
        connect_timeout_s: float | None = None,
        liveness: LivenessSettings | None = None,
    ) -> None:
        """``announce=False`` (command-line tools, benchmarks) declares no liveliness token and
        no status queryable; ``connect_timeout_s`` makes open fail instead of waiting forever
        for a router. ``liveness`` (a service process: `run_service`) starts the watchdog and
        the health file's probe once the service is ready (services/bus/watchdog.py)."""
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
            raise ValueError(f"service name {name!r}: letters, digits, '_' and '-' only")
        self.name = name
        self.settings = settings
        self.service_config = config
        self.lock = threading.RLock()
        self.stop_event = threading.Event()
        self.health = "starting"
        self.detail: dict[str, Any] = {}
        self.log = logging.getLogger(f"clusterbus.{name}")
        self.throttled = Throttled(self.log)
        self.session: zenoh.Session | None = None
        self._counters = {c: 0 for c in STANDARD_COUNTERS}
        self._count_lock = threading.Lock()
        # per message, each publisher and subscription counts on its own, without a lock
        self._publishers: list[Publisher] = []
        self._receipts: list[list[int]] = []  # one [received] per subscription, bumped by its one thread
        self._declared: list[Any] = []
        self._handle_signals = handle_signals
        self._announce = announce
        self._token: Any = None
        self._connect_timeout_ms = -1 if connect_timeout_s is None else int(connect_timeout_s * 1000)
        self._old_handlers: dict[int, Any] = {}
        self._started = time.monotonic()
        self._refresh_status: Callable[[], None] | None = None
        self._deferred: list[Callable[[], None]] = []  # touched under self.lock only
        self._alarm: Alarm | None = None
        self._last_words: list[Callable[[], None]] = []
        self.heartbeats = Heartbeats()
        self._liveness = liveness if announce else None
        self._health_probe: HealthProbe | None = None

    # --- life cycle ------------------------------------------------------------------------

    def key(self, rel: str) -> str:
        return f"{self.settings.prefix}/{rel}"

    def rel(self, key: str) -> str:
        return key[len(self.settings.prefix) + 1 :]

    def __enter__(self) -> "Node":
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            self.session = self._open()
            if self._announce:
                self.queryable(f"service/{self.name}/status", lambda _req: self.status(), locked=False)
        except BaseException:
            self.close()
            raise
        self.detail.update(pid=os.getpid(), host=socket.gethostname())
        if self._announce:
            self.log.info("on the bus as %s (%s)", self.name, self.settings.describe())
        else:
            self.health = "ok"
        return self

    def ready(self) -> None:
        """Declare the liveliness token: every subscriber and queryable of the service is in
        place and its loop runs, so whoever waits for ``alive/<name>`` can use it at once.
        ``spin`` calls this; a service with a loop of its own calls it before looping."""
        if not self._announce or self._token is not None:
            return
        # What start-up allocated (modules, numpy, zenoh, the service's tables) lives as long as
        # the process: out of the collector's reach, a full collection stops costing
        # milliseconds in the middle of a message.
        gc.freeze()
        self._token = self._session().liveliness().declare_token(self.key(f"alive/{self.name}"))
        self._declared.append(self._token)
        if self.health == "starting":
            self.health = "ok"
        self._watch()

    def _watch(self) -> None:
        liveness = self._liveness
        if liveness is None:
            return
        # The watchdog runs either way: its beats of the node lock tell the health probe too.
        Watchdog(self.lock, self.heartbeats, liveness.stall_s, self.stop_event, name=self.name,
                 on_stall=None if liveness.watchdog_s > 0 else report_stall).start()
        if liveness.health_file is not None:
            self._health_probe = HealthProbe(self, liveness.health_file, self.heartbeats, liveness.stall_s)
            self._health_probe.start()

    def _open(self) -> zenoh.Session:
        """zenoh.open in a thread: with connect/timeout_ms -1 it blocks until a router answers,
        and a signal must still be able to stop us while we wait."""
        conf = self.settings.zenoh_config(self._connect_timeout_ms, self.name)
        # Room for a burst of express samples (two commands, three poses at once) while the
        # router is a few milliseconds late reading: zenoh's 2 batches per priority shed them.
        conf.insert_json5("transport/link/tx/queue/size", CLIENT_QUEUE_SIZE)
        result: dict[str, Any] = {}

        def target() -> None:
            try:
                result["session"] = zenoh.open(conf)
            except Exception as exc:  # surfaced in the main thread below
                result["error"] = exc

        opener = threading.Thread(target=target, name="zenoh-open", daemon=True)
        opener.start()
        waited = 0.0
        while opener.is_alive():
            opener.join(0.1)
            waited += 0.1
            if self.stop_event.is_set():
                self.log.info("stopped while waiting for a router")
                raise SystemExit(0)
            if waited == 3.0 or (waited > 3 and int(waited * 10) % 100 == 0):
                self.log.warning("waiting for a zenoh router at %s", ", ".join(self.settings.connect) or "(config)")
        if "error" in result:
            where = ", ".join(self.settings.connect) or "the configured endpoints"
            raise BusUnavailable(f"cannot reach a zenoh router at {where}: {result['error']}")
        return result["session"]

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.stop_event.set()
        if self._health_probe is not None:
            self._health_probe.close()
            self._health_probe = None
        with self.lock:  # wait for a running handler to finish; new ones see stop_event
            self.run_deferred()  # what a last message left to do still goes out
            declared, self._declared = self._declared, []
            if self._alarm is not None:
                self._alarm.close()
                self._alarm = None
        for obj in reversed(declared):
            try:
                obj.undeclare()
            except Exception as exc:  # already gone with the session: nothing left to undo
                log.debug("undeclare: %s", exc)
        if self.session is not None:
            self.session.close()
            self.session = None
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self._old_handlers.clear()

    def on_abort(self, last_words: Callable[[], None]) -> None:
        """``last_words()`` runs when a second signal ends the process at once (the radio's
        stop frames): without the node lock, which the interrupted thread may hold."""
        self._last_words.append(last_words)

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self.stop_event.is_set():  # second signal: the user means it
            for last_words in self._last_words:
                try:
                    last_words()
                except Exception as exc:
                    log.error("on the way out: %r", exc)
            os._exit(128 + signum)
        self.log.info("%s received, stopping", signal.Signals(signum).name)
        self.stop_event.set()

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    # --- deferred work -----------------------------------------------------------------------

    def defer(self, work: Callable[[], None]) -> None:
        """Run ``work`` under the node lock DEFER_S from now, or sooner: before the next
        message, tick, query or line the service handles (`run_deferred`), and on close. For
        what follows a message the next service waits for — telemetry, a filter's second
        half — so that the message is delivered first. Call with the node lock held."""
        if self._alarm is None:
            self._alarm = Alarm(self._on_alarm, name=f"{self.name}-deferred")
        if not self._deferred:
            self._alarm.arm(DEFER_S)
        self._deferred.append(work)

    def run_deferred(self) -> None:
        """Run what was deferred, in order (the caller holds the node lock). Every handler,
        tick and status refresh of the node calls this first; a service's own input threads
        (a serial reader) call it before handling their input."""
        if not self._deferred:
            return
        while self._deferred:
            self.guarded("deferred work", self._deferred.pop(0))
        if self._alarm is not None:
            self._alarm.disarm()  # run early: the alarm would only wake us for nothing

    def guarded(self, what: str, work: Callable[[], None]) -> None:
        """Run ``work``; a failure is counted and logged (throttled per ``what``), never raised:
        one bad handler, tick or service loop step must not stop the service."""
        try:
            work()
        except Exception as exc:
            self._failed(what, exc)

    def _failed(self, what: str, exc: Exception) -> None:
        self.count("errors")
        self.throttled.warning(what, f"{what} failed: {exc!r}")
        self.log.debug("%s failure", what, exc_info=True)

    def _on_alarm(self) -> None:
        with self.lock:
            self.run_deferred()

    # --- counters and status -----------------------------------------------------------------

    def count(self, counter: str, n: int = 1) -> None:
        with self._count_lock:
            self._counters[counter] = self._counters.get(counter, 0) + n

    def counters(self) -> dict[str, int]:
        with self._count_lock:
            out = dict(self._counters)
        out["published"] += sum(p._seq - p._failed for p in self._publishers)
        out["received"] += sum(r[0] for r in self._receipts)
        return out

    def on_status(self, refresh: Callable[[], None]) -> None:
        """``refresh()`` brings ``health`` and ``detail`` up to date; it runs under the node lock
        when the status is asked for, instead of on every tick of a service's loop, where it
        would hold the lock a message waits for."""
        self._refresh_status = refresh

    def status(self) -> ServiceStatus:
        if self._refresh_status is not None:
            # A handler that hangs must not silence the status: after the wait, answer with
            # what the last refresh left and say so.
            if self.lock.acquire(timeout=STATUS_LOCK_WAIT_S):
                try:
                    self.run_deferred()
                    self._refresh_status()
                    self.detail.pop("status_refresh", None)
                except Exception as exc:
                    self.count("errors")
                    self.detail["status_refresh"] = f"failed: {exc!r}"
                finally:
                    self.lock.release()
            else:
                self.detail["status_refresh"] = f"service busy for {STATUS_LOCK_WAIT_S} s: detail may be old"
        return ServiceStatus(
            t=time.time(),
            service=self.name,
            version=services.__version__,
            health=self.health,
            uptime_s=round(time.monotonic() - self._started, 3),
            counters=self.counters(),
            config={"bus": self.settings.describe(), "service": _public_config(self.service_config)},
            detail=_jsonable(dict(self.detail)),
        )

    # --- declarations ------------------------------------------------------------------------

    def publisher(self, rel_key: str, msg_cls: type[M], *, express: bool | None = None,
                  qos: Qos | None = None) -> Publisher[M]:
        """A publisher on ``rel_key`` with the key's quality of service from topics.toml
        (services/bus/qos.py); ``qos`` replaces it, ``express`` overrides its express flag."""
        qos = qos or key_qos(rel_key)
        if express is not None:
            qos = dataclasses.replace(qos, express=express)
        zpub = self._session().declare_publisher(self.key(rel_key), encoding=JSON, **qos.zenoh_options())
        self._declared.append(zpub)
        pub = Publisher(self, rel_key, msg_cls, zpub)
        self._publishers.append(pub)
        return pub

    def subscribe(self, rel_key: str, msg_cls: type[M], handler: Callable[..., None], *,
                  deferred: bool = False, stamped: bool = False) -> None:
        """Call ``handler(msg, relative_key)`` for each valid message on ``rel_key`` (which may
        hold wildcards), serialized with the rest of the service. ``deferred=True`` checks and
        handles each message as deferred work (`defer`: DEFER_S later, or before the next
        input), in arrival order: for an input that comes exactly when the service should keep
        off the cores — the uwb hears each command the controller sends while the radio is
        turning it into a frame. ``stamped=True`` passes a third argument: the sample's router
        timestamp as text (one put has the same one on every receiver), or None."""
        prefix_len = len(self.settings.prefix) + 1
        decode = codec.decoder(msg_cls)

        def reject(key: str, payload: bytes, exc: codec.MessageError) -> None:
            self.count("rejected")
            if payload:  # an empty one (a DELETE) is counted, not worth a word
                self.throttled.warning(f"reject:{key}", f"rejected a message on {key}: {exc}")

        def check(key: str, payload: bytes) -> M | None:
            try:
                return decode(payload)
            except codec.MessageError as exc:
                reject(key, payload, exc)
                return None

        def call(msg: M, key: str, stamp: str | None) -> None:  # under the lock; `guarded` inline, as it runs per message
            try:
                if stamped:
                    handler(msg, key[prefix_len:], stamp)
                else:
                    handler(msg, key[prefix_len:])
            except Exception as exc:
                self._failed(f"handler for {key}", exc)

        def handle_deferred(key: str, payload: bytes, stamp: str | None) -> None:
            msg = check(key, payload)
            if msg is not None:
                call(msg, key, stamp)

        full_key = self.key(rel_key)
        fixed_key = None if any(c in full_key for c in "*$") else full_key  # no wildcard: every sample's key
        put_kind = zenoh.SampleKind.PUT
        received = [0]  # zenoh calls on_sample from one thread per subscription
        self._receipts.append(received)
        lock, stop_event, deferred_work = self.lock, self.stop_event, self._deferred

        def on_sample(sample: zenoh.Sample) -> None:  # `check` and `call` inline: this runs per message
            received[0] += 1
            key = fixed_key or str(sample.key_expr)
            # A DELETE carries no payload, which no schema accepts: the check rejects it
            # without asking zenoh for the sample's kind on every message.
            payload = sample.payload.to_bytes()
            try:
                msg = decode(payload)  # before taking the lock: garbage never waits for it
            except codec.MessageError as exc:
                reject(key, payload, exc)
                return
            stamp = str(sample.timestamp) if stamped and sample.timestamp is not None else None
            with lock:
                if stop_event.is_set():
                    self.count("dropped")
                    return
                if deferred_work:
                    self.run_deferred()
                try:
                    if stamped:
                        handler(msg, key[prefix_len:], stamp)
                    else:
                        handler(msg, key[prefix_len:])
                except Exception as exc:
                    self._failed(f"handler for {key}", exc)

        def on_sample_deferred(sample: zenoh.Sample) -> None:
            received[0] += 1
            if sample.kind != put_kind:
                self.count("rejected")
                return
            key = fixed_key or str(sample.key_expr)
            payload = sample.payload.to_bytes()
            stamp = str(sample.timestamp) if stamped and sample.timestamp is not None else None
            with lock:
                if stop_event.is_set():
                    self.count("dropped")
                else:
                    self.defer(lambda: handle_deferred(key, payload, stamp))

        self._declared.append(self._session().declare_subscriber(full_key, on_sample_deferred if deferred else on_sample))

    def queryable(
        self,
        rel_key: str,
        handler: Callable[[Request], Any],
        *,
        locked: bool = True,
    ) -> None:
        """Answer gets on ``rel_key``. ``handler(request)`` returns a message (answered on
        ``rel_key``), an iterable of ``(relative_key, message)`` pairs, or raises QueryError. A
        message may come already encoded, as bytes the handler vouches for (the recorder's
        history, spliced from payloads checked on arrival)."""
        prefix_len = len(self.settings.prefix) + 1

        def on_query(query: zenoh.Query) -> None:
            request = Request(
                key=str(query.key_expr)[prefix_len:],
                params={k: v for k, v in query.parameters},
                payload=query.payload.to_bytes() if query.payload is not None else None,
            )
            try:
                if locked:
                    with self.lock:
                        self.run_deferred()
                        result = handler(request)
                else:
                    result = handler(request)
                pairs = [(rel_key, result)] if codec.is_message(result) else list(result)
                for k, msg in pairs:  # a reply travels with its get's QoS (zenoh 1.10 ignores a reply's own)
                    query.reply(self.key(k), msg if isinstance(msg, bytes) else codec.encode(msg), encoding=JSON)
            except QueryError as exc:
                query.reply_err(codec.error_payload(str(exc)), encoding=JSON)
            except Exception as exc:
                self.count("errors")
                self.throttled.warning(f"query:{rel_key}", f"query on {rel_key} failed: {exc!r}")
                query.reply_err(codec.error_payload(f"internal error: {exc}"), encoding=JSON)
            finally:
                query.drop()

        self._declared.append(self._session().declare_queryable(self.key(rel_key), on_query))

    def put(self, rel_key: str, msg: Any) -> None:
        """One-off put (an e-stop, a path): no declared publisher, no sequence numbering. The
        key's quality of service from topics.toml, not zenoh's default DROP for session puts:
        an e-stop must not be shed under load (an unlisted key is not shed either)."""
        self._session().put(self.key(rel_key), codec.encode(msg), encoding=JSON, **key_qos(rel_key).zenoh_options())
        self.count("published")

    def get(self, selector: str, msg_cls: type[M], *, timeout: float = 2.0, payload: Any = None,
            every_answer: bool = False) -> list[tuple[str, M]]:
        """Query ``selector`` (relative, may carry ``?params``); returns valid answers as
        ``(relative_key, message)``. Error replies raise QueryError with their text. zenoh keeps
        one answer per key unless ``every_answer`` (several services answering on one key, as
        the e-stop latch holders do)."""
        body = codec.encode(payload) if payload is not None else None
        out: list[tuple[str, M]] = []
        errors = []
        consolidation = zenoh.ConsolidationMode.NONE if every_answer else None
        qos = key_qos(selector.split("?", 1)[0]).zenoh_options()  # the answers come back with it
        for reply in self._session().get(self.key(selector), payload=body, timeout=timeout, consolidation=consolidation,
                                         **qos):
            if reply.ok is None:
                errors.append(codec.error_text(reply.err.payload.to_bytes()))
                continue
            try:
                out.append((self.rel(str(reply.ok.key_expr)), codec.decode(msg_cls, reply.ok.payload.to_bytes())))
            except codec.MessageError as exc:
                self.count("rejected")
                self.throttled.warning(f"reply:{selector}", f"rejected a reply to {selector}: {exc}")
        if errors and not out:
            raise QueryError("; ".join(errors))
        return out

    def alive(self, timeout: float = 2.0) -> list[str]:
        """Names of the services whose liveliness tokens are present."""
        names = []
        for reply in self._session().liveliness().get(self.key("alive/*"), timeout=timeout):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(set(names))

    def _session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("the node is not open; use it inside `with Node(...)`")
        return self.session

    # --- the main loop -----------------------------------------------------------------------

    def spin(self, period_s: float | None = None, on_tick: Callable[[], None] | None = None) -> None:
        """Run until SIGTERM/SIGINT (or stop_event). With ``on_tick``, call it every
        ``period_s`` under the node lock, counting overruns."""
        self.ready()
        beats = self.heartbeats  # each turn of the loop beats LOOP, for the watchdog
        if on_tick is None:
            beats.expect(LOOP, 0.5)
            while not self.stop_event.wait(0.5):
                beats.beat(LOOP)
            return
        if period_s is None or period_s <= 0:
            raise ValueError("spin with on_tick needs a positive period_s")
        keeper = Ratekeeper(period_s)
        beats.expect(LOOP, period_s)
        while not self.stop_event.is_set():
            beats.beat(LOOP)
            with self.lock:
                if self.stop_event.is_set():
                    break
                self.run_deferred()
                self.guarded("tick", on_tick)
            if keeper.wait(self.stop_event):
                self.count("overruns")


def _public_config(config: object) -> dict:
    if config is None:
        return {}
    raw = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)  # type: ignore[arg-type]
    return _jsonable({k: ("<hidden>" if _SECRET.search(k) else v) for k, v in raw.items()})


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, Path):
        return str(value)
    return str(value)



C = TypeVar("C")


def run_service(
    name: str,
    load_config: Callable[[Any], C] | None,
    serve: Callable[[Node, C], None],
    env: Any = None,
    *,
    bus: BusSettings | None = None,
) -> int:
    """The whole life of a service process: logging, settings (a bad value exits 2 naming the
    variable), the node, ``serve(node, config)`` until SIGTERM/SIGINT, then a clean close.

    ``load_config(env)`` parses the service's own variables into a frozen dataclass; ``bus``
    replaces the settings read from the ZENOH_* variables (the router builds its own)."""
    env = os.environ if env is None else env
    with exit_on_bad_settings(name):
        logging.basicConfig(level=env_log_level(env), format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    # zenoh's own warnings (a router refusing us, a certificate rejected) reach the service's
    # log, which is the container's; RUST_LOG overrides
    zenoh.init_log_from_env_or("warn")
    _die_with_launcher(env)
    with exit_on_bad_settings(name):
        bus = bus if bus is not None else BusSettings.from_env(env)
        bus.check_identity(name)
        liveness = LivenessSettings.from_env(env)
        config = load_config(env) if load_config is not None else None
    if not bus.secure:
        log.warning("plain TCP (LAB_TRANSPORT=tcp): no certificates and no access control; "
                    "anyone who reaches the router can drive the robots")
    if liveness.health_file is not None:  # a restarted service is not healthy until it answers again
        HealthFile(liveness.health_file).write(False, f"{name}: starting")
    cpu = use_realtime_priority() if wants_realtime(name) else "default"
    with Node(name, bus, config=config, liveness=liveness) as node:
        node.detail["cpu"] = cpu
        if cpu.startswith("default ("):
            node.log.warning("CPU priority: %s; a busy computer can delay its commands", cpu)
        serve(node, config)  # type: ignore[arg-type]
    return 0


def _die_with_launcher(env: Any) -> None:
    """A child of `lab up` (LAB_LAUNCHER_PID set) gets SIGTERM when the launcher dies, even by
    kill -9, instead of living on as an orphan: Linux's PR_SET_PDEATHSIG."""
    launcher = env.get("LAB_LAUNCHER_PID")
    if not launcher or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    if str(os.getppid()) != launcher:  # it died before we asked to be told
        raise SystemExit(0)
