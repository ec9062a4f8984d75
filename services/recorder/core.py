"""The recorder without the bus: what to do with each received payload (check it against its
key's schema, count sequence gaps, keep it in the history ring, write it to the session's MCAP
file with the Foxglove scene services/scene.py derives from it), sessions started and stopped on
request, a flush at least once a second, rotation by size or age, and the status and session
lists the bus shows.

It writes files under the recordings directory and nothing else: no zenoh, no threads, no clock
of its own (callers pass receive times and `now`; it only times its own fsyncs), so the tests
drive it directly. A payload that fails its schema is counted and dropped, never written. A
part is fsynced, with its directory, when it closes (stop, rotation, shutdown), and every
`fsync_s` when set. A failing disk (full, gone) never takes the service down: the part is cut
back to its last flush, so the session's counts are what its files hold; the session waits
(state `waiting`) and opens a new part once writing works again.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable

import orjson

import services
from schemas import Topic, codec, key_matches, schema_text, topic_for_key, topics
from schemas.messages import RecorderSessions
from services import scene
from services.bus.settings import SettingsError, env_bool, env_float, env_int, env_path, env_str
from services.recorder.gaps import SequenceGaps
from services.recorder.history import HistoryBuffer
from services.recorder.mcapfile import RecordingWriter
from services.recorder.naming import Rotation, check_name, default_name, next_part, part_file, unique_name
from services.recordings import REPLAY_TOPIC_PREFIX

log = logging.getLogger("clusterbus.recorder")
SCENE_PERIOD_NS = 100_000_000  # a whole foxglove.SceneUpdate every 0.1 s of log time, as the bridge draws it
SESSIONS_KEPT = 100  # finished sessions listed on lab/recorder/sessions
ON_DISK_LISTED = 200  # files of the recordings directory listed there too
RETRY_S = 1.0  # a waiting session tries a new part this often
# ...once the disk has room for a few chunks: the few kB a cut-back part frees must not start a
# part that fills up again at once.
RESUME_MIN_FREE_BYTES = 256_000
_KEY_CHUNK = r"[A-Za-z0-9_.\-]+|\*|\*\*"


def default_keys() -> tuple[str, ...]:
    """The topic list's `record = true` keys, in file order."""
    return tuple(t.key for t in topics() if t.record)


def _check_key_expr(name: str, expr: str) -> str:
    chunks = expr.split("/")
    if not expr or any(not re.fullmatch(_KEY_CHUNK, c) for c in chunks):
        raise SettingsError(f"{name}: {expr!r} is not a key expression relative to the prefix (like pose/* or uwb/**)")
    return expr


@dataclass(frozen=True)
class RecorderConfig:
    recordings_dir: Path = Path("recordings")
    keys: tuple[str, ...] = field(default_factory=default_keys)
    rotate_bytes: int = 1 << 30  # 1 GiB a file
    rotate_s: float = 0.0  # off
    flush_s: float = 0.5  # what was flushed survives a kill -9
    fsync_s: float = 0.0  # off: parts are fsynced when they close
    chunk_bytes: int = 1 << 20
    history_s: float = 300.0
    history_key_bytes: int = 2_000_000
    history_bytes: int = 64_000_000  # all keys: the lab's ~20 recorded keys need ~40 MB at 2 MB each
    autostart: str | None = None
    foxglove: bool = True
    foxglove_hz: float = 50.0  # Foxglove copies per pose key at most this often (0: every pose)

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "RecorderConfig":
        raw_keys = env_str(env, "RECORDER_KEYS",
            doc="comma-separated key expressions (relative to the prefix) to record and keep history of")
        keys = default_keys() if raw_keys is None else tuple(
            _check_key_expr("RECORDER_KEYS", k.strip()) for k in raw_keys.split(",") if k.strip()
        )
        if not keys:
            raise SettingsError("RECORDER_KEYS: no key expressions given")
        autostart = env_str(env, "RECORDER_AUTOSTART",
            doc="a session name to start recording at once (compose sets `LAB_SESSION`, default `lab`)")
        if autostart is not None:
            try:
                check_name(autostart)
            except ValueError as exc:
                raise SettingsError(f"RECORDER_AUTOSTART: {exc}") from None
        return cls(
            recordings_dir=env_path(env, "RECORDINGS_DIR", Path("recordings"), doc="where session files go"),
            keys=keys,
            rotate_bytes=int(env_float(env, "RECORDER_ROTATE_MB", 1024.0, lo=0.0, hi=1e7,
                doc="start a new part at this size, MB (10⁶ bytes); 0 off") * 1e6),
            rotate_s=env_float(env, "RECORDER_ROTATE_S", 0.0, lo=0.0, hi=1e7, doc="start a new part at this age"),
            flush_s=env_float(env, "RECORDER_FLUSH_S", 0.5, lo=0.05, hi=1.0, doc="flush period (what survives a kill -9)"),
            fsync_s=env_float(env, "RECORDER_FSYNC_S", 0.0, lo=0.0, hi=3600.0,
                doc="also fsync the open part this often, seconds (what survives a power cut); 0: only when a part closes"),
            chunk_bytes=env_int(env, "RECORDER_CHUNK_BYTES", 1 << 20, lo=4096, hi=64 << 20, doc="MCAP chunk size"),
            history_s=env_float(env, "RECORDER_HISTORY_S", 300.0, lo=1.0, hi=86400.0, doc="history ring length per key, seconds"),
            history_key_bytes=int(env_float(env, "RECORDER_HISTORY_KEY_MB", 2.0, lo=0.01, hi=1024.0,
                doc="history ring size per key, MB (10⁶ bytes)") * 1e6),
            history_bytes=int(env_float(env, "RECORDER_HISTORY_MB", 64.0, lo=0.1, hi=65536.0,
                doc="history of all keys together, MB (10⁶ bytes); past it the largest key drops its oldest") * 1e6),
            autostart=autostart,
            foxglove=env_bool(env, "RECORDER_FOXGLOVE", True, doc="write the Foxglove pose copies"),
            foxglove_hz=env_float(env, "RECORDER_FOXGLOVE_HZ", 50.0, lo=0.0, hi=1e6,
                doc="Foxglove copies per pose key at most this often (0: every pose)"),
        )


class SessionError(Exception):
    """A start or stop that cannot be done (already recording, nothing to stop, bad name)."""


@dataclass(frozen=True)
class Route:
    """How one concrete key is handled, worked out the first time it is seen."""

    key: str  # relative
    owner: str | None  # the configured key expression that records it (None: not recorded)
    topic: Topic | None
    check: Callable[[Any], None] | None
    has_seq: bool
    latched: bool  # a put (path, params, e-stop): the last value goes into every new file


def _route(key: str, patterns: tuple[str, ...]) -> Route:
    owner = next((p for p in patterns if key_matches(p, key)), None)
    topic = topic_for_key(key)
    check = None
    has_seq = False
    if topic is not None and topic.schema is not None:
        cls = codec.message_types().get(topic.schema)
        if cls is not None:
            mt = codec.type_of(cls)
            check, has_seq = mt.check, mt.has_seq
    return Route(
        key=key,
        owner=owner,
        topic=topic,
        check=check,
        has_seq=has_seq,
        latched=topic is not None and topic.kind == "put",
    )


class Session:
    """One recording session: its parts (files), counts and sequence gaps."""

    def __init__(self, recorder: "Recorder", name: str, params: dict, source: str, now: float) -> None:
        self.recorder = recorder
        self.name = name
        self.params = params
        self.source = source
        self.started_t = now
        self.stopped_t: float | None = None
        self.state = "recording"
        self.reason = ""
        self.files: list[Path] = []
        self.part = 0  # the number of the open (or last) part; a stale file's number is skipped
        self.gaps = SequenceGaps()
        self.replay_gaps = SequenceGaps()  # replayed streams, filed apart from the live ones
        self.messages = 0
        self.replayed = 0
        self.derived = 0
        self.keys: set[str] = set()
        self.bytes_closed = 0
        self.unwritten = 0  # arrived while the disk failed, or cut off with a failed part: in no file
        self.arrival_logged = 0
        self.write_errors = 0
        self._part_messages = 0
        self._pending = (0, 0)  # (messages, replayed) written since the last successful flush
        self._flushed_bytes = 0
        self._retry_t = now
        self._derived_channels: dict[str, list[int]] = {}  # topic -> [channel id, messages written]
        self.scene = scene.Scene()
        self._scene_last_ns = -SCENE_PERIOD_NS
        self._channel_ids: dict[tuple[str, str | None], int] = {}
        self._derived_last_ns: dict[str, int] = {}
        self._stream: IO[bytes] | None = None
        self._writer: RecordingWriter | None = None
        self._part_started = now
        self._last_flush = self._last_sync = now
        self._open_part(now)

    # --- files --------------------------------------------------------------------------------

    def _open_part(self, now: float) -> None:
        rec = self.recorder
        directory = rec.config.recordings_dir
        part = next_part(self.name, self.part, set(os.listdir(directory)))
        path = directory / part_file(self.name, part)
        stream = open(path, "xb")  # never overwrite a file
        try:
            self._start_writer(stream, path, part, now)
        except (OSError, ValueError):
            # A disk that is still full: the file is ours and holds at most a torn header.
            self._writer = self._stream = None
            _close_quietly(stream)
            path.unlink(missing_ok=True)
            raise
        self.part = part
        self.files.append(path)
        # The path, the gains and the e-stop were put before this file began: repeat the last
        # of each so every part is complete on its own.
        now_ns = int(now * 1e9)
        for key, payload in list(rec.latched.items()):
            self.write(rec.route(key), json.loads(payload), payload, now_ns, None)

    def _start_writer(self, stream: IO[bytes], path: Path, part: int, now: float) -> None:
        rec = self.recorder
        self._stream = stream
        self._part_started = self._last_flush = self._last_sync = now
        self._part_messages = 0
        self._pending = (0, 0)
        self._derived_channels.clear()
        self._derived_last_ns.clear()
        # each part draws its own scene from what it holds (its first messages: the puts in force)
        self.scene = scene.Scene()
        self._scene_last_ns = -SCENE_PERIOD_NS
        self._channel_ids.clear()
        self._writer = RecordingWriter(stream, {
            "name": self.name,
            "path": str(path),
            "part": part,
            "params": self.params,
            "source": self.source,
            "version": services.__version__,
            "host": rec.host,
            "prefix": rec.prefix,
            "started_t": now,
            "session_started_t": self.started_t,
            # log_time: the router's hybrid-logical-clock timestamp of each sample, so files of
            # three computers order alike; a sample without one is logged at its arrival
            "log_time": "router-timestamp",
            "keys": list(rec.config.keys),
            "recorder": {"flush_s": rec.config.flush_s, "rotate_bytes": rec.config.rotate_bytes,
                         "rotate_s": rec.config.rotate_s, "foxglove": rec.config.foxglove,
                         "foxglove_hz": rec.config.foxglove_hz, "scene_hz": 1e9 / SCENE_PERIOD_NS,
                         "fsync_s": rec.config.fsync_s},
        }, chunk_bytes=rec.config.chunk_bytes)
        self._flush()  # the header on disk now: a disk that is still full fails here, not later
        rec.sync_directory()  # the new name survives a power cut

    def _close_part(self, now: float, reason: str) -> None:
        if self._writer is None or self._stream is None:
            return
        writer, stream = self._writer, self._stream
        summary = self.gaps.summary()
        # A failure here leaves the part open for `suspend` to cut back to its last flush.
        writer.finish({
            "stopped_t": now,
            "reason": reason,
            "part": self.part,
            "part_messages": self._part_messages,
            "part_foxglove_messages": writer.messages - self._part_messages,
            "session_messages": self.messages,
            "keys": len(self.keys),
            **summary,
            "replayed": self.replayed,
            "replay": self.replay_gaps.summary(),
            "unwritten": self.unwritten,
            "write_errors": self.write_errors,
            "arrival_logged": self.arrival_logged,
        })
        self.recorder.fsync(stream)
        self.bytes_closed += writer.bytes_written
        stream.close()
        self._writer = self._stream = None
        self.recorder.sync_directory()

    @property
    def bytes(self) -> int:
        live = 0
        if self._writer is not None:
            try:
                live = self._writer.bytes_written
            except (OSError, ValueError):
                live = 0
        return self.bytes_closed + live

    # --- messages -----------------------------------------------------------------------------

    def write(self, route: Route, message: dict, payload: bytes, log_ns: int, seq: int | None,
              publisher: str | None = None, replay: str | None = None) -> None:
        writer = self._writer
        if writer is None:
            return
        rec = self.recorder
        # Counted before the write: a write the disk refuses is in the pending count that
        # `suspend` moves to `unwritten`.
        written, replayed = self._pending
        self._pending = (written + (replay is None), replayed + (replay is not None))
        self._part_messages += 1
        if replay is not None:
            self.replayed += 1
            if seq is not None:
                self.replay_gaps.observe(route.key, seq, publisher)
        else:
            self.messages += 1
            self.keys.add(route.key)
            if seq is not None:
                self.gaps.observe(route.key, seq, publisher)
        topic = rec.full_key(route.key)
        if replay is not None:
            # A replayed message is filed apart: its own channel, outside the prefix, so a
            # report or a replay of this file never takes it for the live lab's.
            topic = f"{REPLAY_TOPIC_PREFIX}{topic}"
        channel = self._channel_ids.get((topic, publisher))
        if channel is None:
            # One channel per publisher of a key (same topic), so a reader of the file counts
            # each publisher's sequence on its own, as the recorder did.
            meta = rec.channel_metadata(route)
            if publisher is not None or replay is not None:
                meta = {**meta, **({"publisher": publisher} if publisher else {}), **({"replay": replay} if replay else {})}
            channel = self._channel_ids[(topic, publisher)] = writer.channel(
                topic, route.topic.schema if route.topic else None,
                schema_text(route.topic.schema) if route.topic and route.topic.schema else None, meta, publisher)
        t = message.get("t")
        publish_ns = int(t * 1e9) if isinstance(t, (int, float)) and math.isfinite(t) and t > 0 else log_ns
        writer.write(channel, log_ns, publish_ns, seq or 0, payload)
        if replay is None and rec.config.foxglove:
            self._write_scene(writer, route.key, message, log_ns, topic)

    def _write_scene(self, writer: RecordingWriter, key: str, message: dict, log_ns: int, source: str) -> None:
        """What services/scene.py derives from a message (a pose's PoseInFrame and frames, at
        most `foxglove_hz` a key; a mode change's log line), then the whole SceneUpdate every
        SCENE_PERIOD_NS of log time: the scene the bridge shows live."""
        try:
            derived = self.scene.update(key, message, log_ns)
        except (KeyError, TypeError, ValueError):  # a key no schema checks (RECORDER_KEYS) that the scene cannot read
            derived = []
        hz = self.recorder.config.foxglove_hz
        if derived and hz > 0 and derived[0][1] != scene.LOG_SCHEMA:
            # A view needs no more than a few tens of frames a second; a flood of poses must not
            # triple the recorder's work.
            last = self._derived_last_ns.get(key)
            if last is not None and log_ns - last < 1e9 / hz:
                derived = []
            else:
                self._derived_last_ns[key] = log_ns
        for topic, schema, msg in derived:
            self._write_derived(writer, topic, schema, msg, log_ns, source)
        if self.scene.fed and log_ns - self._scene_last_ns >= SCENE_PERIOD_NS:
            self._scene_last_ns = log_ns
            self._write_derived(writer, scene.SCENE_TOPIC, scene.SCENE_SCHEMA, self.scene.scene_update(log_ns), log_ns,
                                f"{self.recorder.prefix}/**")

    def _write_derived(self, writer: RecordingWriter, topic: str, schema: str, msg: dict, log_ns: int, source: str) -> None:
        ids = self._derived_channels.get(topic)
        if ids is None:
            # derived_from: `lab replay` and `lab report` leave the channel out
            ids = self._derived_channels[topic] = [
                writer.channel(topic, schema, scene.SCHEMAS[schema], {"derived_from": source}), 0]
        writer.write(ids[0], log_ns, log_ns, ids[1], orjson.dumps(msg))
        ids[1] += 1
        self.derived += 1

    # --- time ---------------------------------------------------------------------------------

    def _flush(self) -> None:
        """Flush; what was flushed is what the part holds if the disk fails later."""
        self._writer.flush()
        self._flushed_bytes = self._writer.bytes_written
        self._pending = (0, 0)

    def tick(self, now: float) -> None:
        if self.state == "waiting":
            if now - self._retry_t >= RETRY_S:
                self._retry_t = now
                self._resume(now)
            return
        if self._writer is None:
            return
        rec = self.recorder
        if now - self._last_flush >= rec.config.flush_s:
            self._flush()
            self._last_flush = now
        if rec.config.fsync_s > 0 and now - self._last_sync >= rec.config.fsync_s:
            if self._last_flush != now:
                self._flush()
                self._last_flush = now
            rec.fsync(self._stream)
            self._last_sync = now
        if rec.rotation.due(self._writer.bytes_written, now - self._part_started):
            self._close_part(now, "rotated")
            self._open_part(now)

    def _resume(self, now: float) -> None:
        directory = self.recorder.config.recordings_dir
        try:
            if shutil.disk_usage(directory).free < max(RESUME_MIN_FREE_BYTES, 4 * self.recorder.config.chunk_bytes):
                return
            self._open_part(now)
        except (OSError, ValueError) as exc:
            log.debug("session %s still cannot write: %s", self.name, exc)
            return
        self.state = "recording"
        log.warning("session %s writes again, into %s (%d messages were not written)", self.name, self.files[-1],
                    self.unwritten)

    def stop(self, now: float, reason: str, state: str = "finished") -> None:
        if self.state == "waiting":
            self.stopped_t = now
            self.state = "failed"  # its last part was cut short and never finished
            self.reason = f"{self.reason}; stopped ({reason}) before writing worked again"
            return
        if self.state != "recording":
            return
        self.stopped_t = now
        self.reason = reason
        self.state = state
        self._close_part(now, reason)

    def suspend(self, now: float, error: Exception) -> None:
        """A write failed (disk full, directory gone): cut the part back to its last flush, so
        the counts are what the files hold, and wait (state `waiting`) for writing to work."""
        self.state = "waiting"
        self.reason = f"write error: {error}"
        self.write_errors += 1
        self._retry_t = now
        stream = self._stream
        self._writer = self._stream = None
        lost_written, lost_replayed = self._pending
        self._pending = (0, 0)
        self.messages -= lost_written
        self.replayed -= lost_replayed
        self.unwritten += lost_written + lost_replayed
        if stream is not None:
            _close_quietly(stream)
            try:
                os.truncate(self.files[-1], self._flushed_bytes)  # a torn chunk would be unreadable anyway
            except OSError as exc:
                log.warning("cannot cut %s back to its last flush: %s", self.files[-1], exc)
        self.bytes_closed += self._flushed_bytes if stream is not None else 0
        self._flushed_bytes = 0

    def missed(self) -> None:
        """A message that arrived while waiting for the disk: in no file."""
        self.unwritten += 1

    def info(self) -> dict:
        summary = self.gaps.summary()
        return {
            "name": self.name,
            "state": self.state,
            "files": [str(p) for p in self.files],
            "started_t": self.started_t,
            "stopped_t": self.stopped_t,
            "messages": self.messages,
            "bytes": self.bytes,
            "keys": len(self.keys),
            "lost": summary["lost"],
            "gaps": summary["gaps"],
            "late": summary["late"],
            "restarts": summary["restarts"],
            "duplicates": summary["duplicates"],
            "rejected": summary["rejected"],
            "replayed": self.replayed,
            "unwritten": self.unwritten,
            "write_errors": self.write_errors,
            "arrival_logged": self.arrival_logged,
            "params": dict(self.params),
            "reason": self.reason,
        }


def _close_quietly(stream: IO[bytes]) -> None:
    try:
        stream.close()
    except (OSError, ValueError):  # the buffer could not be written: the fd is closed anyway
        pass


class Recorder:
    """Every received payload goes through ``on_message``; ``tick(now)`` a few times a second."""

    def __init__(self, config: RecorderConfig, prefix: str = "lab", host: str | None = None) -> None:
        self.config = config
        self.prefix = prefix
        self.host = host or socket.gethostname()
        self.rotation = Rotation(config.rotate_bytes, config.rotate_s)
        self.history = HistoryBuffer(config.history_s, config.history_key_bytes, config.history_bytes)
        self.gaps = SequenceGaps()  # since the service started, for its status
        self.latched: dict[str, bytes] = {}
        self.session: Session | None = None
        self.finished: list[Session] = []
        self.received = 0
        self.rejected = 0
        self.replayed = 0
        self.write_errors = 0
        self.arrival_logged = 0  # samples without a router timestamp: logged at their arrival
        self.fsyncs = 0
        self.fsync_s_total = 0.0
        self.fsync_s_max = 0.0
        self._routes: dict[str, Route] = {}
        self._channel_meta: dict[str, dict[str, str]] = {}

    def fsync(self, stream: IO[bytes]) -> None:
        """fsync an open part, timed: what periodic fsync costs is in the status."""
        t0 = time.perf_counter()
        os.fsync(stream.fileno())
        took = time.perf_counter() - t0
        self.fsyncs += 1
        self.fsync_s_total += took
        self.fsync_s_max = max(self.fsync_s_max, took)

    def sync_directory(self) -> None:
        """fsync the recordings directory, so a part's name (new, or closed) survives a power cut."""
        fd = os.open(self.config.recordings_dir, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def full_key(self, rel: str) -> str:
        return f"{self.prefix}/{rel}"

    def route(self, key: str) -> Route:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = _route(key, self.config.keys)
        return route

    def channel_metadata(self, route: Route) -> dict[str, str]:
        meta = self._channel_meta.get(route.key)
        if meta is None:
            meta = {"key": route.key}
            if route.topic is not None:
                meta.update(topic=route.topic.key, kind=route.topic.kind, rate_hz=repr(route.topic.rate_hz))
            self._channel_meta[route.key] = meta
        return meta

    # --- messages -----------------------------------------------------------------------------

    def on_message(self, key: str, payload: bytes, log_ns: int, publisher: str | None = None,
                   replay: str | None = None, arrival_time: bool = False) -> str | None:
        """Handle one payload received on the relative ``key`` from ``publisher`` (its id, when
        the sample carried one); ``replay`` names the recording a replayed message came from.
        ``log_ns`` is the router's timestamp of the sample, or (``arrival_time``) the time it
        arrived, when it carried none. Returns the reason it was rejected, or None."""
        self.received += 1
        if arrival_time:
            self.arrival_logged += 1
        route = self.route(key)
        session = self.session
        recording = session is not None and session.state == "recording"
        waiting = session is not None and session.state == "waiting"
        message = None
        try:
            message = json.loads(payload)
            if route.check is not None:
                route.check(message)
            elif not isinstance(message, dict):
                raise codec.MessageError("expected a JSON object")
        except (ValueError, codec.MessageError, RecursionError) as exc:
            # A reject, not a loss: its seq (when it has one) still counts as arrived.
            self.rejected += 1
            bad_seq = message.get("seq") if route.has_seq and isinstance(message, dict) else None
            bad_seq = bad_seq if type(bad_seq) is int and bad_seq >= 0 and replay is None else None
            for gaps in (self.gaps, session.gaps) if recording else (self.gaps,):
                gaps.reject(key)
                if bad_seq is not None:
                    gaps.observe(key, bad_seq, publisher)
            return f"{exc}"
        seq = message.get("seq") if route.has_seq else None
        if replay is not None:
            # Not the live lab's: neither its loss, nor its history, nor a value in force.
            self.replayed += 1
        else:
            if seq is not None:
                self.gaps.observe(key, seq, publisher)
            self.history.add(key, log_ns / 1e9, payload)
            if route.latched:
                self.latched[key] = payload
        if recording:
            if arrival_time:
                session.arrival_logged += 1
            try:
                session.write(route, message, payload, log_ns, seq, publisher, replay)
            except (OSError, ValueError) as exc:
                self._fail(log_ns / 1e9, exc)
        elif waiting:
            session.missed()
            if replay is None and seq is not None:
                session.gaps.observe(key, seq, publisher)  # arrived: not the network's loss
        return None

    def _fail(self, now: float, exc: Exception) -> None:
        self.write_errors += 1
        session = self.session
        if session is not None:
            log.error("recording %s cannot write (%s): waiting for the disk, then a new part", session.name, exc)
            session.suspend(now, exc)

    # --- sessions -----------------------------------------------------------------------------

    def start(self, now: float, name: str | None = None, params: dict | None = None, source: str = "") -> Session:
        if self.session is not None:
            raise SessionError(f"already recording session {self.session.name!r}; stop it first")
        try:
            base = check_name(name) if name else default_name(now)
        except ValueError as exc:
            raise SessionError(str(exc)) from None
        directory = self.config.recordings_dir
        try:
            directory.mkdir(parents=True, exist_ok=True)
            existing = {p.name for p in directory.iterdir()}
        except OSError as exc:
            raise SessionError(f"cannot use the recordings directory {directory}: {exc.strerror or exc}") from None
        try:
            session = Session(self, unique_name(base, existing), dict(params or {}), source, now)
        except OSError as exc:
            raise SessionError(f"cannot create a recording in {directory}: {exc.strerror or exc}") from None
        self.session = session
        log.info("recording session %s to %s", session.name, session.files[0])
        return session

    def stop(self, now: float, reason: str = "requested") -> Session:
        session = self.session
        if session is None:
            raise SessionError("not recording")
        try:
            session.stop(now, reason)
        except (OSError, ValueError) as exc:
            session.suspend(now, exc)
            session.stop(now, reason)
        self._retire(session)
        log.info("session %s %s: %d messages, %d lost, %s", session.name, session.state, session.messages,
                 session.gaps.total_lost, ", ".join(str(p) for p in session.files))
        return session

    def _retire(self, session: Session) -> None:
        if self.session is session:
            self.session = None
        self.finished.insert(0, session)
        del self.finished[SESSIONS_KEPT:]

    def tick(self, now: float) -> None:
        self.history.expire(now)
        session = self.session
        if session is not None:
            try:
                session.tick(now)
            except (OSError, ValueError) as exc:
                self._fail(now, exc)

    def close(self, now: float) -> None:
        if self.session is not None:
            self.stop(now, "shutdown")

    # --- what the bus shows -------------------------------------------------------------------

    def sessions_message(self, now: float, only: Session | None = None) -> RecorderSessions:
        """The sessions of this run of the recorder (newest first) and, for the full list, the
        files in the recordings directory (earlier runs included)."""
        listed = [only] if only is not None else ([self.session] if self.session else []) + self.finished
        return RecorderSessions(
            t=now,
            recording=self.session is not None,
            directory=str(self.config.recordings_dir),
            sessions=[s.info() for s in listed],
            on_disk=None if only is not None else self.files_on_disk(),
        )

    def files_on_disk(self, limit: int = ON_DISK_LISTED) -> list[dict]:
        try:
            entries = [e for e in os.scandir(self.config.recordings_dir) if e.name.endswith(".mcap") and e.is_file()]
        except OSError:
            return []
        found = []
        for e in entries:
            try:
                st = e.stat()
            except OSError:  # removed while we looked
                continue
            found.append({"file": e.path, "bytes": st.st_size, "modified_t": st.st_mtime})
        found.sort(key=lambda f: f["modified_t"], reverse=True)
        return found[:limit]

    def status_detail(self) -> dict:
        session = self.session
        lost = self.gaps.lost_by_key()
        return {
            "recording": session.name if session else None,
            "file": str(session.files[-1]) if session and session.files else None,
            "session_messages": session.messages if session else 0,
            "session_lost": session.gaps.total_lost if session else 0,
            "session_state": session.state if session else None,
            "session_unwritten": session.unwritten if session else 0,
            "write_errors": self.write_errors,
            "arrival_logged": self.arrival_logged,
            "fsync": {"count": self.fsyncs, "total_ms": round(self.fsync_s_total * 1e3, 3),
                      "max_ms": round(self.fsync_s_max * 1e3, 3)},
            "lost": self.gaps.total_lost,
            "gaps": dict(list(lost.items())[:50]),  # keys with loss, at most 50 listed
            "rejected": dict(list(self.gaps.rejected.items())[:50]),
            "replayed": self.replayed,
            "keys_seen": len(self._routes),
            "history": self.history.stats(),
            "sessions": len(self.finished) + (1 if session else 0),
            "directory": str(self.config.recordings_dir),
        }
