"""`lab topics`, `lab echo KEY` and `lab hz KEY`: what is on the bus, as the ROS 2 command line
shows it, measured against the topic list (`schemas/topics.toml`, the one list of keys).

`topics` listens to everything under the prefix for a few seconds and prints each key seen with
its measured rate beside the expected one, its quality of service (congestion control, priority,
express) and who may write it (and the stream keys that stayed silent). `echo`
prints messages as they arrive, checked against their schema. `hz` measures a key's rate from
arrival times on this machine's monotonic clock and, separately, from the messages' own `t`
stamps (so bunching on the way does not fake jitter — ros2cli#871), with interval statistics
and sequence gaps. The `RateMeter` is pure; the commands only listen, they never publish.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from ops import CommandError
from ops.client import cli_node
from schemas import Topic, codec, key_matches, topic_for_key, topics
from services.bus.qos import key_qos
from services.recorder.gaps import SequenceGaps

RATE_TOLERANCE = 0.2  # within ±20 % of the topic list's rate counts as ok


def relative_key(text: str, prefix: str) -> str:
    """A key the user typed, with or without the prefix (`lab/pose/box` or `pose/box`)."""
    key = text.strip().strip("/")
    if key == prefix:
        return "**"
    if key.startswith(prefix + "/"):
        key = key[len(prefix) + 1:]
    if not key:
        raise CommandError("give a key, e.g. pose/box or 'uwb/tag/*/raw'")
    try:
        zenoh.KeyExpr(f"{prefix}/{key}")
    except zenoh.ZError as exc:
        raise CommandError(f"{text!r} is not a key expression: {exc}") from None
    return key


class RateMeter:
    """Arrivals of one key within a sliding window of seconds."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._arrivals: deque[tuple[float, float | None]] = deque()  # (monotonic s, source t)
        self.gaps = SequenceGaps()
        self.total = 0

    def add(self, arrival_s: float, source_t: float | None = None, seq: int | None = None, key: str = "") -> None:
        self._arrivals.append((arrival_s, source_t))
        self.total += 1
        if seq is not None:
            self.gaps.observe(key, seq)

    def stats(self, now_s: float) -> dict:
        """Rate and interval statistics over the window ending ``now_s``."""
        while self._arrivals and self._arrivals[0][0] < now_s - self.window_s:
            self._arrivals.popleft()
        arrivals = [a for a, _ in self._arrivals]
        stamps = [t for _, t in self._arrivals if t is not None]
        out = {"n": len(arrivals), "rate_hz": None, "source_rate_hz": None, "min_s": None, "max_s": None,
               "std_s": None, "lost": self.gaps.total_lost}
        if len(arrivals) >= 2:
            span = arrivals[-1] - arrivals[0]
            intervals = [b - a for a, b in zip(arrivals, arrivals[1:])]
            mean = sum(intervals) / len(intervals)
            out.update(
                rate_hz=(len(arrivals) - 1) / span if span > 0 else None,
                min_s=min(intervals),
                max_s=max(intervals),
                std_s=math.sqrt(sum((x - mean) ** 2 for x in intervals) / len(intervals)),
            )
        if len(stamps) >= 2 and stamps[-1] > stamps[0]:
            out["source_rate_hz"] = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        return out


def classify(observed_hz: float | None, expected_hz: float | None, listed: bool, max_hz: float | None = None) -> str:
    """ok / slow / fast / event / not in topic list; ``max_hz`` the highest rate of a stream
    whose rate varies (``expected_hz`` its floor)."""
    if not listed:
        return "not in topic list"
    if not expected_hz:
        return "event"
    if observed_hz is None:
        return "slow"
    if observed_hz < expected_hz * (1 - RATE_TOLERANCE):
        return "slow"
    if observed_hz > (max_hz or expected_hz) * (1 + RATE_TOLERANCE):
        return "fast"
    return "ok"


def _listen(node, rel_pattern: str, on_sample: Callable[[str, bytes, float], None]):
    """Subscribe raw (the exact bytes published); returns the subscriber to undeclare."""
    prefix_len = len(node.settings.prefix) + 1

    def callback(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        on_sample(str(sample.key_expr)[prefix_len:], sample.payload.to_bytes(), time.monotonic())

    return node.session.declare_subscriber(node.key(rel_pattern), callback)


def _fields(payload: bytes) -> tuple[float | None, int | None]:
    try:
        d = json.loads(payload)
    except ValueError:
        return None, None
    if not isinstance(d, dict):
        return None, None
    t, seq = d.get("t"), d.get("seq")
    return (t if isinstance(t, (int, float)) and not isinstance(t, bool) else None,
            seq if isinstance(seq, int) and not isinstance(seq, bool) else None)


# --- lab topics --------------------------------------------------------------------------------


def writers_text(writers: list[str]) -> str:
    """Who may put a key, as `lab topics` prints it ("every identity" for `*`)."""
    return ", ".join("every identity" if w == "*" else w for w in writers) or "-"


def expected_text(rate_hz: float | None, max_hz: float | None) -> str:
    """A key's listed rate as `lab topics` and `lab hz` print it: 12, 12-24 (varies), - (none)."""
    if not rate_hz:
        return "-"
    return f"{rate_hz:g}-{max_hz:g}" if max_hz else f"{rate_hz:g}"


def topic_rows(meters: dict[str, RateMeter], now_s: float) -> list[dict]:
    rows = []
    for key in sorted(meters):
        topic = topic_for_key(key)
        stats = meters[key].stats(now_s)
        expected = topic.rate_hz if topic else None
        expected_max = topic.rate_max_hz if topic else None
        rows.append({
            "key": key,
            "rate_hz": None if stats["rate_hz"] is None else round(stats["rate_hz"], 2),
            "expected_hz": expected,
            "expected_max_hz": expected_max,
            "messages": meters[key].total,
            "lost": stats["lost"],
            "schema": topic.schema if topic else None,
            "writers": list(topic.writers) if topic else [],
            "qos": key_qos(key).text(),  # how its samples travel (topics.toml [qos])
            "state": classify(stats["rate_hz"], expected, topic is not None, expected_max),
        })
    return rows


def silent_streams(seen: list[str]) -> list[str]:
    """Stream keys of the topic list with a rate that nothing was seen on."""
    return [t.key for t in topics() if t.kind == "stream" and t.rate_hz > 0
            and not any(key_matches(t.key, k) for k in seen)]


def cmd_topics(args: argparse.Namespace) -> int:
    meters: dict[str, RateMeter] = {}
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes, arrival: float) -> None:
        t, seq = _fields(payload)
        with lock:
            meter = meters.get(key)
            if meter is None:
                meter = meters[key] = RateMeter(window_s=args.seconds + 1)
            meter.add(arrival, t, seq, key)

    with cli_node() as node:
        sub = _listen(node, "**", on_sample)
        try:
            time.sleep(args.seconds)
        finally:
            sub.undeclare()
        prefix = node.settings.prefix
    with lock:
        rows = topic_rows(meters, time.monotonic())
    silent = silent_streams([r["key"] for r in rows])
    if args.json:
        print(json.dumps({"seconds": args.seconds, "keys": rows, "silent": silent}, indent=2))
    else:
        table = [("key", "rate Hz", "expected", "msgs", "lost", "state", "qos", "writers")]
        for r in rows:
            table.append((f"{prefix}/{r['key']}", "-" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}",
                          expected_text(r["expected_hz"], r["expected_max_hz"]), str(r["messages"]),
                          str(r["lost"]), r["state"], r["qos"], writers_text(r["writers"])))
        widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
        for row in table:
            print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
        if silent:
            print(f"silent (listed streams with nothing in {args.seconds:g} s): " + ", ".join(f"{prefix}/{k}" for k in silent))
    if not rows:
        raise CommandError(f"nothing was published under {prefix}/** in {args.seconds:g} s (is `lab up` running?)")
    return 0


# --- lab echo ----------------------------------------------------------------------------------


def check_message(key: str, payload: bytes) -> str | None:
    """Why ``payload`` does not fit its key's schema, or None."""
    topic = topic_for_key(key)
    if topic is None or topic.schema is None:
        return None
    cls = codec.message_types().get(topic.schema)
    if cls is None:
        return None
    try:
        codec.decode(cls, payload)
    except codec.MessageError as exc:
        return str(exc)
    return None


def cmd_echo(args: argparse.Namespace) -> int:
    count = 0
    done = threading.Event()
    out_lock = threading.Lock()
    with cli_node() as node:
        key = relative_key(args.key, node.settings.prefix)
        wildcard = "*" in key
        prefix = node.settings.prefix

        def on_sample(k: str, payload: bytes, _arrival: float) -> None:
            nonlocal count
            if done.is_set():
                return
            problem = check_message(k, payload)
            text = payload.decode("utf-8", errors="replace")
            if args.pretty and problem is None:
                text = json.dumps(json.loads(payload), indent=2)
            with out_lock:
                if problem is not None:
                    print(f"{prefix}/{k}: INVALID ({problem}): {text[:200]}", file=sys.stderr, flush=True)
                    return
                print(f"{prefix}/{k} {text}" if wildcard else text, flush=True)
                count += 1
                if args.count and count >= args.count:
                    done.set()

        sub = _listen(node, key, on_sample)
        try:
            done.wait(args.timeout)
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    if args.count and count < args.count:
        raise CommandError(f"{count} of {args.count} messages on {prefix}/{key} within {args.timeout:g} s")
    if args.timeout and not args.count and count == 0:
        raise CommandError(f"no messages on {prefix}/{key} within {args.timeout:g} s")
    return 0


# --- lab hz ------------------------------------------------------------------------------------


def hz_line(key: str, stats: dict, topic: Topic | None) -> str:
    if stats["rate_hz"] is None:
        return f"{key}: {stats['n']} message(s) in the window, no rate yet"
    parts = [f"{key}: {stats['rate_hz']:.2f} Hz"]
    if stats["source_rate_hz"] is not None:
        parts.append(f"(by t stamps {stats['source_rate_hz']:.2f} Hz)")
    parts.append(f"min {stats['min_s']:.4f} s max {stats['max_s']:.4f} s std {stats['std_s']:.4f} s")
    parts.append(f"n={stats['n']}")
    parts.append(f"lost {stats['lost']}")
    if topic is not None and topic.rate_hz:
        parts.append(f"expected {expected_text(topic.rate_hz, topic.rate_max_hz)} Hz")
    return "  ".join(parts)


def cmd_hz(args: argparse.Namespace) -> int:
    meters: dict[str, RateMeter] = {}
    lock = threading.Lock()
    with cli_node() as node:
        key = relative_key(args.key, node.settings.prefix)
        prefix = node.settings.prefix

        def on_sample(k: str, payload: bytes, arrival: float) -> None:
            t, seq = _fields(payload)
            with lock:
                meter = meters.get(k)
                if meter is None:
                    meter = meters[k] = RateMeter(args.window)
                meter.add(arrival, t, seq, k)

        sub = _listen(node, key, on_sample)
        started = time.monotonic()
        try:
            while True:
                remaining = None if args.seconds is None else started + args.seconds - time.monotonic()
                time.sleep(args.every if remaining is None else max(0.0, min(args.every, remaining)))
                now = time.monotonic()
                with lock:
                    lines = [hz_line(f"{prefix}/{k}", meters[k].stats(now), topic_for_key(k)) for k in sorted(meters)]
                print("\n".join(lines) if lines else f"{prefix}/{key}: no messages yet", flush=True)
                if remaining is not None and remaining <= args.every:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    if not meters:
        raise CommandError(f"no messages on {prefix}/{key}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("topics", help="keys seen on the bus with their rates, beside the topic list's")
    p.add_argument("--seconds", type=float, default=3.0, help="how long to listen (default 3)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_topics)

    e = sub.add_parser("echo", help="print the messages on a key (wildcards allowed)")
    e.add_argument("key", help="e.g. pose/box, lab/uwb/tag/*/raw")
    e.add_argument("-n", "--count", type=int, default=0, help="stop after this many messages")
    e.add_argument("--timeout", type=float, default=None, help="give up after this many seconds (exit 1 if short)")
    e.add_argument("--pretty", action="store_true", help="indent the JSON")
    e.set_defaults(func=cmd_echo)

    h = sub.add_parser("hz", help="measure a key's rate (arrivals and t stamps), jitter and loss")
    h.add_argument("key", help="e.g. pose/box")
    h.add_argument("--window", type=float, default=5.0, help="sliding window, seconds (default 5)")
    h.add_argument("--every", type=float, default=1.0, help="print every this many seconds (default 1)")
    h.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    h.set_defaults(func=cmd_hz)
