"""A service's own proof of life: the watchdog that ends a stalled process, and the health file
that a container's healthcheck reads instead of starting a Python probe.

The watchdog (a thread) watches heartbeats — the node lock, which every handler, tick and query
of a service holds while it works (taken by the watchdog itself each turn), and the loop of
`Node.spin` — and when one is older than LAB_WATCHDOG_S (plus the loop's own period) it logs
one line naming what stalled and where the stuck thread is, then ends the process with
`os._exit(3)`: a hung device read or a deadlock must not leave a service that looks alive but
does nothing, and the restart policy brings a process that exits back. SIGTERM would not do:
the stop it asks for waits for the very lock that is stuck.

The health probe (another thread) asks the service's own status queryable every
HEALTH_PROBE_S through its router, from a second session of the process (a session's get of
its own queryable never leaves the session), presenting the service's own certificate. The
health file's mtime is the last time that round trip came back from this very process with
health "ok", with the node lock free and no heartbeat stale; its text is the last answer, one
line as `lab health` prints it. A shell line that asks `find` the file's age is then the healthcheck
(ops/deploy/services.yaml), with the meaning `lab health` has, for the price of a `stat`.
Nothing here changes what a service publishes or answers; it only reads.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from services.bus.settings import env_float, env_path

log = logging.getLogger("clusterbus.bus")

EXIT_STALLED = 3
WATCHDOG_S = 5.0  # default stall limit: a loop of ours never holds its lock for 0.1 s
HEALTH_PROBE_S = 2.0  # the health file is refreshed this often while the service is healthy
HEALTH_PROBE_TIMEOUT_S = 1.5
HEALTH_FILE_MAX_AGE_S = 6  # what the healthcheck allows: three probes (ops/deploy/services.yaml)
LOCK = "the node lock"
LOOP = "the service loop"


@dataclasses.dataclass(frozen=True)
class LivenessSettings:
    """The watchdog's limit and where the health file goes (none: no file)."""

    watchdog_s: float = WATCHDOG_S
    health_file: Path | None = None

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "LivenessSettings":
        watchdog_s = env_float(env, "LAB_WATCHDOG_S", WATCHDOG_S, lo=0.0, hi=600.0,
                               doc="a service whose loop or node lock is stuck this long logs what stalled and exits "
                                   "with status 3, for its restart policy to bring it back; 0: never exit")
        health_file = env_path(env, "LAB_HEALTH_FILE",
                               doc="a file whose mtime is the last time the service answered its own status query "
                                   "through the router with health ok, for a healthcheck that costs a `stat` "
                                   "(the image sets `/tmp/clusterbus-health`); unset: no file")
        return cls(watchdog_s=watchdog_s, health_file=health_file)

    @property
    def stall_s(self) -> float:
        """The age past which a heartbeat counts as stalled (for the health file too, when the
        watchdog does not exit)."""
        return self.watchdog_s if self.watchdog_s > 0 else WATCHDOG_S


# --- heartbeats (pure but for the clock) ----------------------------------------------------


class Heartbeats:
    """Named heartbeats: when each last beat (monotonic seconds) and how long it may stay quiet
    beyond the stall limit (a loop's own period). Beating is one dict store, safe from any thread."""

    def __init__(self) -> None:
        self._last: dict[str, float] = {}
        self._slack: dict[str, float] = {}
        self._thread: dict[str, int] = {}

    def expect(self, name: str, every_s: float = 0.0, *, now: float | None = None) -> None:
        """Start watching ``name``, beaten from the calling thread at least every ``every_s``."""
        self._slack[name] = every_s
        self._thread[name] = threading.get_ident()
        self.beat(name, now)

    def beat(self, name: str, now: float | None = None) -> None:
        self._last[name] = time.monotonic() if now is None else now

    def forget(self, name: str) -> None:
        self._last.pop(name, None)
        self._slack.pop(name, None)
        self._thread.pop(name, None)

    def thread_of(self, name: str) -> int | None:
        return self._thread.get(name)

    def ages(self, now: float | None = None) -> dict[str, float]:
        now = time.monotonic() if now is None else now
        return {name: now - t for name, t in dict(self._last).items()}

    def stalled(self, limit_s: float, now: float | None = None) -> tuple[str, float] | None:
        """The heartbeat furthest past its limit, with its age, or None when each is fresh."""
        return stalled(self.ages(now), self._slack, limit_s)


def stalled(ages: Mapping[str, float], slack: Mapping[str, float], limit_s: float) -> tuple[str, float] | None:
    """Of ``ages`` (seconds since each heartbeat), the one most past ``limit_s`` plus its
    ``slack``, with its age; None when none is past."""
    worst: tuple[str, float] | None = None
    worst_over = 0.0
    for name, age in ages.items():
        over = age - (limit_s + slack.get(name, 0.0))
        if over > 0 and (worst is None or over > worst_over):
            worst, worst_over = (name, age), over
    return worst


def lock_owner(lock: Any) -> int | None:
    """The thread id holding a `threading.RLock` (CPython shows it in the lock's repr), or None."""
    found = re.search(r"owner=(\d+)", repr(lock))
    return int(found.group(1)) if found and found.group(1) != "0" else None


def where(thread_id: int | None, depth: int = 3) -> str:
    """'thread NAME at file:line in function ← ...' for a live thread: its innermost frames."""
    if thread_id is None:
        return "no thread known"
    frame = sys._current_frames().get(thread_id)
    names = {t.ident: t.name for t in threading.enumerate()}
    name = names.get(thread_id, str(thread_id))
    if frame is None:
        return f"thread {name!r} (gone)"
    stack = traceback.extract_stack(frame)[-depth:][::-1]
    return f"thread {name!r} at " + " ← ".join(f"{Path(f.filename).name}:{f.lineno} in {f.name}" for f in stack)


class Watchdog:
    """Takes ``lock`` for a moment twice a second (beating LOCK), checks every heartbeat, and
    calls ``on_stall(line)`` when one is past the limit — by default: log the line and
    `os._exit(3)`; an ``on_stall`` that returns (LAB_WATCHDOG_S=0: the health file alone tells)
    is called again only after the stall has cleared. It stops watching when ``stop`` is set:
    a service on its way out has its stop_grace_period to finish (the recorder its file)."""

    def __init__(self, lock: Any, heartbeats: Heartbeats, limit_s: float, stop: threading.Event, *,
                 name: str = "service", on_stall: Callable[[str], None] | None = None) -> None:
        if limit_s <= 0:
            raise ValueError("the watchdog needs a positive limit")
        self._lock, self._beats, self._limit, self._stop = lock, heartbeats, limit_s, stop
        self._on_stall = on_stall or _exit_stalled
        self._period = min(0.5, max(0.02, limit_s / 4))  # a stall is seen within limit ± period
        self._thread = threading.Thread(target=self._run, name=f"{name}-watchdog", daemon=True)

    def start(self) -> None:
        self._beats.expect(LOCK)
        self._thread.start()

    def _run(self) -> None:
        reported = False
        while not self._stop.is_set():
            got_it = self._lock.acquire(timeout=self._period)  # a stuck lock: this waited the period
            if got_it:
                self._lock.release()
                self._beats.beat(LOCK)
            found = self._beats.stalled(self._limit)
            if found is not None and not reported and not self._stop.is_set():
                what, age = found
                stuck = lock_owner(self._lock) if what == LOCK else self._beats.thread_of(what)
                self._on_stall(f"watchdog: {what} stalled for {age:.1f} s (limit {self._limit:g} s, LAB_WATCHDOG_S): "
                               f"{where(stuck)}")
            reported = found is not None
            if got_it:
                self._stop.wait(self._period)


def report_stall(line: str) -> None:
    """LAB_WATCHDOG_S=0: say so, and leave the process to its health file."""
    log.error("%s; not exiting (LAB_WATCHDOG_S=0)", line)


def _exit_stalled(line: str) -> None:
    log.critical("%s; exiting with status %d for the restart policy", line, EXIT_STALLED)
    for handler in logging.getLogger().handlers:
        handler.flush()
    sys.stderr.flush()
    os._exit(EXIT_STALLED)


# --- the health file ------------------------------------------------------------------------


def status_line(status: Any) -> str:
    """One line for a ServiceStatus, as `lab health` prints it and Docker keeps it."""
    line = f"{status.service}: {status.health}, up {status.uptime_s:.0f} s"
    shown = {k: v for k, v in sorted(status.detail.items()) if k not in ("pid", "host")}
    if shown:
        line += " (" + ", ".join(f"{k}={v}" for k, v in shown.items()) + ")"
    if len(line) > 300:  # Docker keeps the last lines in `docker inspect`; keep them readable
        line = line[:297] + "..."
    return line


def own_answer(answers: Iterable[Any], service: str, pid: int, host: str) -> Any | None:
    """Of the statuses a get brought back, the one this process gave (same service, pid, host):
    another process may answer for the same name (three routers are all `router`)."""
    for status in answers:
        if status.service == service and status.detail.get("pid") == pid and status.detail.get("host") == host:
            return status
    return None


def verdict(status: Any | None, service: str, stalled_beat: tuple[str, float] | None) -> tuple[bool, str]:
    """(healthy, line) for the probe's own answer (None: none came back)."""
    if status is None:
        return False, f"{service}: no answer to its own status query through the router within {HEALTH_PROBE_TIMEOUT_S:g} s"
    line = status_line(status)
    if stalled_beat is not None:
        return False, f"{line}; but {stalled_beat[0]} has been stalled for {stalled_beat[1]:.1f} s"
    if "status_refresh" in status.detail:  # the lock was busy for the whole wait: the answer is old
        return False, line
    return status.health == "ok", line


def file_age_s(path: Path, now: float | None = None) -> float:
    """Seconds since the health file's mtime (inf when it is missing): what the healthcheck tests."""
    try:
        mtime = path.stat().st_mtime
    except OSError:
        return float("inf")
    return (time.time() if now is None else now) - mtime


class HealthFile:
    """The file: its text the latest answer, its mtime the last healthy one (0 before any)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._last_ok = 0.0

    def write(self, healthy: bool, line: str, now: float | None = None) -> None:
        now = time.time() if now is None else now
        if healthy:
            self._last_ok = now
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        try:
            tmp.write_text(line + "\n")
            os.utime(tmp, (now, self._last_ok))
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("cannot write the health file %s: %s", self.path, exc)


class HealthProbe:
    """Every HEALTH_PROBE_S: the service's own status through the router, into the health file."""

    def __init__(self, node: Any, path: Path, heartbeats: Heartbeats, stall_s: float) -> None:
        self._node, self._beats, self._stall_s = node, heartbeats, stall_s
        self.file = HealthFile(path)
        self._stop = threading.Event()
        self._session: Any = None
        self._session_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"{node.name}-health", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._session_lock:
            session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # on the way out: nothing to do about it
                log.debug("health probe session close: %s", exc)
        if self._thread.ident is not None:
            self._thread.join(HEALTH_PROBE_TIMEOUT_S + 0.5)
        self.file.write(False, f"{self._node.name}: stopped")

    def _run(self) -> None:
        node = self._node
        pid, host = os.getpid(), socket.gethostname()
        while not self._stop.wait(HEALTH_PROBE_S) and not node.stopping:
            try:
                healthy, line = self.probe(pid, host)
            except Exception as exc:  # a closing session, a router gone: unhealthy, never raised
                healthy, line = False, f"{node.name}: health probe failed: {exc}"
            if not self._stop.is_set():
                self.file.write(healthy, line)

    def probe(self, pid: int, host: str) -> tuple[bool, str]:
        import zenoh  # only the probe's thread needs it here

        from schemas import codec
        from schemas.messages import ServiceStatus

        node = self._node
        with self._session_lock:
            if self._session is None and not self._stop.is_set():
                conf = node.settings.zenoh_config(int(HEALTH_PROBE_TIMEOUT_S * 1000), node.name)
                self._session = zenoh.open(conf)
            session = self._session
        if session is None:
            return False, f"{node.name}: stopping"
        answers = []
        key = node.key(f"service/{node.name}/status")
        for reply in session.get(key, timeout=HEALTH_PROBE_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                try:
                    answers.append(codec.decode(ServiceStatus, reply.ok.payload.to_bytes()))
                except codec.MessageError:
                    continue
        return verdict(own_answer(answers, node.name, pid, host), node.name, self._beats.stalled(self._stall_s))
