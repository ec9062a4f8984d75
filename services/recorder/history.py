"""The recorder's per-key ring buffer (DataTurbine's "give me the last 30 s"): every received
payload of a subscribed key is kept, in arrival order, until it is older than `max_age_s`, or the
key holds more than `max_bytes`, or all keys together hold more than `max_total_bytes` (then the
largest key gives up its oldest first: a flooding key pays, not the quiet ones), and a time
window of it can be asked for.

Also the parsing of a history selector's parameters (`since=-30`, `start=…;end=…`) and the
building of the reply message. Pure: no bus, no files, no clock of its own (callers pass the
time). It never reorders samples and never holds more than its bounds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime

import orjson

# Python's cost of one buffered sample beyond its payload (bytes object, tuple, float, deque
# slot), so the byte bound is close to the memory actually used.
SAMPLE_OVERHEAD_BYTES = 120
# A reply stays under the codec's 1 MiB payload limit with room for the JSON around samples.
REPLY_BUDGET_BYTES = 900_000
REPLY_SAMPLE_BYTES = 40  # {"received_t":…,"message":…}, around each sample's payload
PARAMETERS = ("since", "start", "end")
RING_OVERHEAD_BYTES = 1_000  # a key's ring itself (dict slot, deque blocks): many keys cost memory too
# A non-negative number in start= or end= is Unix seconds, and must look like one: `start=5`
# meant 1970 silently, when "5 s back" (start=-5) was meant.
EARLIEST_UNIX_S = 1e9  # 2001-09-09
SELECTOR_HELP = ("Unix seconds (e.g. 1797000000.5), an ISO 8601 time (e.g. 2026-12-17T11:30:00+00:00; "
                 "without an offset, the recorder's local time), or negative seconds back from now (e.g. -30)")


class WindowError(ValueError):
    """A history selector that cannot be answered; the message says how to write it."""


@dataclass(frozen=True)
class Window:
    start_t: float  # inclusive, Unix seconds
    end_t: float  # exclusive


def _time_value(name: str, text: str, now: float) -> float:
    """Unix seconds, ISO 8601 (local time unless it says otherwise), or a negative number of
    seconds back from ``now``; WindowError for anything else."""
    try:
        value = float(text)
    except ValueError:
        try:
            return datetime.fromisoformat(text).timestamp()
        except (ValueError, OverflowError, OSError):  # not ISO 8601, or a year the clock cannot hold
            raise WindowError(f"{name}={text!r}: not a time; use {SELECTOR_HELP}") from None
    if not math.isfinite(value):
        raise WindowError(f"{name}={text!r}: not a finite number; use {SELECTOR_HELP}")
    if value < 0:
        return now + value
    if value < EARLIEST_UNIX_S:
        raise WindowError(f"{name}={text!r}: as Unix seconds that is before 2001; for seconds back from now "
                          f"write {name}=-{text}; use {SELECTOR_HELP}")
    return value


def parse_window(params: Mapping[str, str], now: float) -> Window:
    """The window a selector asks for. ``since=-30``: the last 30 s. ``start``/``end``:
    absolute (or negative = relative to now). Nothing: everything buffered."""
    unknown = sorted(k for k in params if k not in PARAMETERS and not k.startswith("_"))
    if unknown:
        raise WindowError(f"unknown parameter {', '.join(unknown)}; use since=-SECONDS or start=T0;end=T1")
    if "since" in params:
        if "start" in params:
            raise WindowError("give since or start, not both")
        text = params["since"]
        try:
            since = float(text)
        except ValueError:
            raise WindowError(f"since={text!r}: a negative number of seconds, e.g. since=-30") from None
        if not math.isfinite(since) or since > 0:
            raise WindowError(f"since={text!r}: a negative number of seconds back from now, e.g. since=-30")
        start = now + since
    else:
        start = _time_value("start", params["start"], now) if "start" in params else -math.inf
    end = _time_value("end", params["end"], now) if "end" in params else math.inf
    if end < start:
        raise WindowError(f"end ({end:.3f}) is before start ({start:.3f})")
    return Window(start, end)


class _Ring:
    __slots__ = ("samples", "nbytes")

    def __init__(self) -> None:
        self.samples: deque[tuple[float, bytes]] = deque()
        self.nbytes = 0


class HistoryBuffer:
    """Recent payloads per key, bounded in age, in bytes per key and in bytes overall."""

    def __init__(self, max_age_s: float, max_bytes_per_key: int, max_total_bytes: int | None = None) -> None:
        if max_age_s <= 0 or max_bytes_per_key <= 0 or (max_total_bytes is not None and max_total_bytes <= 0):
            raise ValueError("history bounds must be positive")
        self.max_age_s = max_age_s
        self.max_bytes = max_bytes_per_key
        self.max_total_bytes = max_total_bytes
        self._rings: dict[str, _Ring] = {}
        self.nbytes = 0  # every ring's bytes, and RING_OVERHEAD_BYTES a key
        self.evicted = 0

    def add(self, key: str, received_t: float, payload: bytes) -> None:
        ring = self._rings.get(key)
        if ring is None:
            ring = self._rings[key] = _Ring()
            self.nbytes += RING_OVERHEAD_BYTES
        ring.samples.append((received_t, payload))
        size = len(payload) + SAMPLE_OVERHEAD_BYTES
        ring.nbytes += size
        self.nbytes += size
        while ring.nbytes > self.max_bytes and len(ring.samples) > 1:
            self._drop_oldest(key, ring)
        if self.max_total_bytes is not None:
            while self.nbytes > self.max_total_bytes:
                largest_key = max(self._rings, key=lambda k: self._rings[k].nbytes)
                largest = self._rings[largest_key]
                if largest is ring and len(ring.samples) == 1:
                    break  # the newest sample stays: a bound smaller than one sample keeps one
                self._drop_oldest(largest_key, largest)

    def _drop_oldest(self, key: str, ring: _Ring) -> None:
        _t, old = ring.samples.popleft()
        size = len(old) + SAMPLE_OVERHEAD_BYTES
        ring.nbytes -= size
        self.nbytes -= size
        self.evicted += 1
        if not ring.samples:
            del self._rings[key]
            self.nbytes -= RING_OVERHEAD_BYTES

    def expire(self, now: float) -> None:
        """Drop what is older than the age bound (call it from a periodic tick)."""
        horizon = now - self.max_age_s
        for key in list(self._rings):
            ring = self._rings[key]
            while key in self._rings and ring.samples[0][0] < horizon:
                self._drop_oldest(key, ring)

    def keys(self) -> list[str]:
        return sorted(self._rings)

    def window(self, key: str, window: Window, budget_bytes: int | None = None) -> list[tuple[float, bytes]]:
        """Samples of ``key`` logged in [start, end), oldest first; with ``budget_bytes``, only
        as many as a reply of that size holds, and one more (where the next page starts)."""
        ring = self._rings.get(key)
        if ring is None:
            return []
        out = []
        used = 0
        for t, p in ring.samples:
            if window.start_t <= t < window.end_t:
                out.append((t, p))
                used += len(p) + REPLY_SAMPLE_BYTES
                if budget_bytes is not None and used > budget_bytes:
                    break
        return out

    def oldest_t(self, key: str) -> float | None:
        ring = self._rings.get(key)
        return ring.samples[0][0] if ring and ring.samples else None

    def stats(self) -> dict:
        return {
            "keys": len(self._rings),
            "samples": sum(len(r.samples) for r in self._rings.values()),
            "bytes": self.nbytes,
            "max_bytes": self.max_total_bytes,
            "evicted": self.evicted,
        }


def history_reply(
    key: str,
    samples: list[tuple[float, bytes]],
    window: Window,
    now: float,
    buffered_from_t: float | None,
    budget_bytes: int = REPLY_BUDGET_BYTES,
) -> bytes:
    """The reply for one key, encoded (a clusterbus.History.v1): the window's samples, oldest
    first, cut to ``budget_bytes`` (then ``truncated`` and ``next_start_t`` tell the asker where
    to continue). The recorded payloads go in as they are, never parsed: each was checked
    against its schema when it arrived, and parsing a page and encoding it again was the whole
    cost of a history query (11 ms a 0.9 MB page, time the recording lost)."""
    used = 0
    next_start = None
    kept = 0
    for received_t, payload in samples:
        used += len(payload) + REPLY_SAMPLE_BYTES
        if used > budget_bytes and kept:
            next_start = received_t
            break
        kept += 1
    envelope = orjson.dumps({
        "t": now,
        "key": key,
        # an open window is reported as what the buffer covers
        "start_t": window.start_t if math.isfinite(window.start_t) else (buffered_from_t if buffered_from_t is not None else now),
        "end_t": window.end_t if math.isfinite(window.end_t) else now,
        "truncated": next_start is not None,
        "next_start_t": next_start,
        "buffered_from_t": buffered_from_t,
    })
    items = b",".join(b'{"received_t":' + orjson.dumps(t) + b',"message":' + payload + b"}" for t, payload in samples[:kept])
    return envelope[:-1] + b',"samples":[' + items + b"]}"
