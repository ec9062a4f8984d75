"""`lab replay FILE.mcap [--rate 2] [--keys 'lab/uwb/**'] [--raw] [--start 10] [--end 60] [--loop]`:
publish a recording's messages again, in log-time order (equal times keep file order), with
their recorded spacing divided by `--rate`, and a progress bar on stderr. Log time is the
router's timestamp of each sample (a hybrid logical clock: one router's never goes back), and
the pace is kept on the monotonic clock, so neither a step of this computer's clock nor of the
recording computer's reorders or rushes a replay.

`--raw` replays only the raw sensor keys (the topic list's `…/raw` keys: UWB fixes and plate
readings), so the uwb, force and controller services downstream reprocess them as live data.
A truncated recording replays what it holds and says where it broke off; a file that is not a
clusterbus recording is refused with the reason. Safety: motion commands and e-stops are never
replayed unless `--include-commands` is given; on a secure lab replay presents the `replay`
identity, whom the access control lets put the recorded data keys only (never a command, an
e-stop, a path or gains, whatever the flags); and with a radio service alive (real robots may
be listening) replay refuses to start, or stops the moment one comes up, unless `--force`.
Messages go out as recorded (their own `t` and `seq`), each checked against its schema first,
and each marked: the zenoh attachment `clusterbus.replay=<file>` and a publisher of its own, so
the recorder files them apart and counts none of them as the live lab's loss.
"""

from __future__ import annotations

import argparse
import heapq
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from ops import CommandError
from ops.client import cli_node, refusal
from schemas import codec, key_matches, topics
from services.bus.qos import Qos
from services.recordings import Channel, RecordedMessage, RecordingError, open_recording, replay_attachment

REORDER_WINDOW_NS = 2_000_000_000  # a message may sit up to 2 s of log time out of file order
# What steers the lab is never replayed by default: commands, the e-stop, tares, the recorder's
# control, and the path and gains (a recorded path would replace the one a live run is on).
COMMAND_KEYS = ("cmd/*", "estop", "estop/release", "force/*/tare", "recorder/control", "control/path", "control/params")
PROGRESS_EVERY_S = 0.2
# One lane for every key, lossless: a replay keeps the file's order across keys (each key's own
# priority would let a real-time key overtake the data recorded before it) and never jumps ahead
# of a live lab's traffic.
REPLAY_QOS = Qos("block", "data", express=False)
REPLAY_IDENTITY = "replay"  # may put the recorded data keys, never a command, e-stop or control (topics.toml)


def raw_sensor_keys() -> tuple[str, ...]:
    """The topic list's raw device keys (what the uwb and force services turn into data)."""
    return tuple(t.key for t in topics() if t.kind == "stream" and t.key.endswith("/raw"))


def relative(pattern: str, prefix: str) -> str:
    pattern = pattern.strip().strip("/")
    return pattern[len(prefix) + 1:] if pattern.startswith(prefix + "/") else pattern


@dataclass
class Selection:
    """Which recorded channels go out, and why the others do not."""

    prefix: str
    patterns: tuple[str, ...] | None  # relative; None = every bus key
    include_commands: bool
    refused: Callable[[str], str | None] = lambda _key: None  # why the access control drops a put on a key
    skipped: dict[str, str] = field(default_factory=dict)  # topic -> reason
    recorded: set[str] = field(default_factory=set)  # bus keys in the file

    def key_of(self, ch: Channel) -> str | None:
        """The relative key a channel is replayed on, or None (reason noted)."""
        if not ch.derived:
            self.recorded.add(ch.topic)
        if ch.derived:
            return None  # the Foxglove scene (services/scene.py): computed by the recorder, not bus traffic
        if ch.replayed:
            self.skipped[ch.topic] = "messages of an earlier replay, filed apart by the recorder"
            return None
        if not ch.topic.startswith(self.prefix + "/"):
            self.skipped[ch.topic] = f"not under the recording's prefix {self.prefix}/"
            return None
        key = ch.topic[len(self.prefix) + 1:]
        if self.patterns is not None and not any(key_matches(p, key) for p in self.patterns):
            return None
        if not self.include_commands and any(key_matches(p, key) for p in COMMAND_KEYS):
            self.skipped[ch.topic] = "a command or e-stop, or it steers the lab (a tare, the path, the gains): use --include-commands"
            return None
        if (why := self.refused(key)) is not None:
            self.skipped[ch.topic] = f"the access control refuses it ({why})"
            return None
        if ch.schema_name not in codec.message_types():
            self.skipped[ch.topic] = f"schema {ch.schema_name or 'none'} is not one this version knows"
            return None
        return key


class LogTimeOrder:
    """Messages out in log-time order, equal times in file order, holding at most a window of
    log time (the recorder writes in arrival order, so files are nearly sorted already)."""

    def __init__(self, window_ns: int = REORDER_WINDOW_NS) -> None:
        self.window_ns = window_ns
        self._heap: list[tuple[int, int, RecordedMessage]] = []
        self._newest = None

    def push(self, msg: RecordedMessage) -> list[RecordedMessage]:
        """Add one; returns those now safe to send (older than the window behind the newest)."""
        heapq.heappush(self._heap, (msg.log_time_ns, msg.index, msg))
        if self._newest is None or msg.log_time_ns > self._newest:
            self._newest = msg.log_time_ns
        out = []
        while self._heap and self._heap[0][0] <= self._newest - self.window_ns:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def drain(self) -> list[RecordedMessage]:
        out = [heapq.heappop(self._heap)[2] for _ in range(len(self._heap))]
        self._newest = None
        return out


def progress_bar(done_s: float, total_s: float | None, messages: int, rate: float, loop: int, width: int = 28) -> str:
    """One line: a bar when the length is known, else just the position."""
    where = f"{done_s:7.1f} s"
    if total_s and total_s > 0:
        frac = min(1.0, max(0.0, done_s / total_s))
        filled = int(frac * width)
        bar = "[" + "#" * filled + "." * (width - filled) + f"] {frac * 100:3.0f}% "
        where = f"{done_s:.1f}/{total_s:.1f} s"
    else:
        bar = ""
    lap = f"  loop {loop}" if loop > 1 else ""
    return f"{bar}{where}  x{rate:g}  {messages} msgs{lap}"


class Progress:
    def __init__(self, total_s: float | None, rate: float, quiet: bool) -> None:
        self.total_s, self.rate, self.quiet = total_s, rate, quiet
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self._last_tenth = -1

    def show(self, done_s: float, messages: int, loop: int, force: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if self.tty:
            if force or now - self._last >= PROGRESS_EVERY_S:
                self._last = now
                print("\r" + progress_bar(done_s, self.total_s, messages, self.rate, loop), end="", file=sys.stderr, flush=True)
            return
        # not a terminal (a log): a line at each tenth, or every 5 s when the length is unknown
        tenth = int(10 * done_s / self.total_s) if self.total_s else int(now // 5)
        if force or tenth != self._last_tenth:
            self._last_tenth = tenth
            print(progress_bar(done_s, self.total_s, messages, self.rate, loop), file=sys.stderr, flush=True)

    def end(self) -> None:
        if self.tty and not self.quiet:
            print(file=sys.stderr, flush=True)


class RadioAlive(Exception):
    """A radio service came alive while replaying (real robots may be listening)."""


class RadioWatch:
    """Watches the radio's liveliness token for the whole replay: ``alive`` is set the moment
    a radio service is up, whenever that is."""

    def __init__(self, node) -> None:
        self.alive = threading.Event()
        self._sub = node.session.liveliness().declare_subscriber(node.key("alive/radio"), self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.set()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


class Publishers:
    """One zenoh publisher per recorded channel (a recorded key may have had several
    publishers), each message sent with the replay attachment (which recording it came from)
    and its recorded ``seq`` as the source info, so a recorder counts a replay as a stream of its
    own, never as the live lab's loss."""

    def __init__(self, node, recording_name: str) -> None:
        self._node = node
        self._pubs: dict[tuple[int, str], zenoh.Publisher] = {}
        self.attachment = replay_attachment(recording_name)

    def put(self, channel_id: int, key: str, payload: bytes, seq: int) -> None:
        pub = self._pubs.get((channel_id, key))
        if pub is None:
            pub = self._pubs[(channel_id, key)] = self._node.session.declare_publisher(
                self._node.key(key), encoding=zenoh.Encoding.APPLICATION_JSON, **REPLAY_QOS.zenoh_options())
        pub.put(payload, attachment=self.attachment, source_info=zenoh.SourceInfo(pub.id, seq))
        self._node.count("published")

    def close(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._pubs.clear()


def _publish_pass(node, rec, selection: Selection, start_ns: int | None, end_ns: int | None, rate: float,
                  origin_ns: int, progress: Progress, loop: int, counts: dict, pubs: Publishers,
                  radio: RadioWatch | None = None) -> int:
    """One pass over the file; returns messages sent. ``counts["sent"]`` counts them as they
    go, so that a pass cut short by Ctrl-C still reports what it sent. Raises RadioAlive when
    ``radio`` sees a radio service come up."""
    classes = codec.message_types()
    keys: dict[int, str | None] = {}
    order = LogTimeOrder()
    sent_before = counts["sent"]
    clock: list[float] = []  # [wall0, log0] once the first message goes

    def want(ch: Channel) -> bool:
        key = selection.key_of(ch)
        keys[ch.id] = key
        return key is not None

    def send(m: RecordedMessage) -> None:
        if (start_ns is not None and m.log_time_ns < start_ns) or (end_ns is not None and m.log_time_ns >= end_ns):
            return
        if not clock:
            clock[:] = [time.monotonic(), m.log_time_ns]
        due = clock[0] + (m.log_time_ns - clock[1]) / 1e9 / rate
        delay = due - time.monotonic()
        if delay > 0:
            if radio is None:
                time.sleep(delay)  # --force: nothing to watch, but the pace is the same
            elif radio.alive.wait(delay):
                raise RadioAlive()
        if radio is not None and radio.alive.is_set():
            raise RadioAlive()
        try:
            msg = codec.decode(classes[m.channel.schema_name], m.data)
        except codec.MessageError:
            counts["invalid"] += 1
            return
        pubs.put(m.channel.id, keys[m.channel.id], codec.encode(msg), m.sequence)
        counts["sent"] += 1
        counts["keys"].add(keys[m.channel.id])
        progress.show((m.log_time_ns - origin_ns) / 1e9, counts["sent"], loop)

    for m in rec.messages(want):
        if end_ns is not None and m.log_time_ns >= end_ns + REORDER_WINDOW_NS:
            break  # past the end by more than any reordering could bring back
        for ready in order.push(m):
            send(ready)
    for ready in order.drain():
        send(ready)
    return counts["sent"] - sent_before


def cmd_replay(args: argparse.Namespace) -> int:
    if args.rate <= 0:
        raise CommandError(f"--rate {args.rate:g}: must be > 0 (2 = twice as fast)")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise CommandError(f"--end {args.end:g} is not after --start {args.start:g}")
    try:
        rec = open_recording(args.file)
    except RecordingError as exc:
        raise CommandError(str(exc)) from None
    prefix = rec.session.get("prefix", "lab")
    patterns: tuple[str, ...] | None = None
    if args.keys:
        patterns = tuple(relative(p, prefix) for item in args.keys for p in item.split(",") if p.strip())
    if args.raw:
        patterns = (patterns or ()) + raw_sensor_keys()
    selection = Selection(prefix, patterns, args.include_commands)
    # --start/--end and the progress count from when the recorder opened the file
    origin_ns = int(float(rec.session.get("started_t", 0)) * 1e9)
    if rec.start_ns and (not origin_ns or rec.start_ns < origin_ns):
        origin_ns = rec.start_ns
    start_ns = origin_ns + int(args.start * 1e9) if args.start is not None else None
    end_ns = origin_ns + int(args.end * 1e9) if args.end is not None else None
    total_s = None
    if rec.end_ns:
        total_s = (min(rec.end_ns, end_ns) if end_ns else rec.end_ns) / 1e9 - origin_ns / 1e9
    counts = {"sent": 0, "invalid": 0, "keys": set()}
    progress = Progress(total_s, args.rate, args.quiet)
    started = time.monotonic()
    loop = 0
    interrupted = False
    radio_came = False
    with cli_node(env={"LAB_IDENTITY": REPLAY_IDENTITY, **os.environ}) as node:
        selection.refused = lambda key: refusal(node.settings, key)
        alive = node.alive(timeout=1.0)
        if "radio" in alive and not args.force:
            raise CommandError("a radio service is alive: replayed data could drive real robots through the "
                               "controller; stop the radio (or use the simulator) or pass --force")
        if prefix != node.settings.prefix and not args.quiet:
            print(f"replaying keys recorded under {prefix}/ onto {node.settings.prefix}/", file=sys.stderr)
        # The check holds for the whole replay, every loop: a radio that comes up stops it.
        radio = None if args.force else RadioWatch(node)
        pubs = Publishers(node, os.path.basename(str(args.file)))
        try:
            while True:
                loop += 1
                sent = _publish_pass(node, rec, selection, start_ns, end_ns, args.rate, origin_ns, progress, loop, counts,
                                     pubs, radio)
                if not args.loop or sent == 0:
                    break
        except KeyboardInterrupt:
            interrupted = True
            progress.end()
            print("interrupted", file=sys.stderr)
        except RadioAlive:
            radio_came = True
            progress.end()
        else:
            progress.end()
        finally:
            pubs.close()
            if radio is not None:
                radio.close()
    if radio_came:
        raise CommandError(f"a radio service came alive during the replay: stopped after {counts['sent']} messages "
                           "(replayed data could drive real robots; --force replays anyway)")
    elapsed = time.monotonic() - started
    for topic, why in sorted(selection.skipped.items()):
        if not args.quiet:
            print(f"not replayed: {topic}: {why}", file=sys.stderr)
    if rec.problem:
        print(f"note: {args.file}: {rec.problem}; replayed what it holds", file=sys.stderr)
    if counts["invalid"]:
        print(f"note: {counts['invalid']} recorded messages failed their schema and were not sent", file=sys.stderr)
    if counts["sent"] == 0 and not interrupted:
        what = "nothing matched --keys" if patterns else "nothing to replay"
        if patterns and selection.recorded:
            what += " (recorded: " + ", ".join(sorted(selection.recorded)) + ")"
        window = f" between {args.start or 0:g} s and {args.end:g} s" if args.end is not None else (
            f" after {args.start:g} s" if args.start is not None else "")
        raise CommandError(f"{args.file}: {what}{window}")
    print(f"replayed {counts['sent']} messages on {len(counts['keys'])} keys in {elapsed:.1f} s"
          + (f" ({loop} loops)" if loop > 1 else ""))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="publish a recording again (log-time order, original spacing / --rate)")
    p.add_argument("file", help="a recording, e.g. recordings/run1.mcap")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; default 1)")
    p.add_argument("--keys", action="append", metavar="KEYEXPR",
                   help="only these keys, e.g. 'lab/uwb/**' (repeatable, or comma-separated)")
    p.add_argument("--raw", action="store_true",
                   help="only the raw sensor keys (" + ", ".join(raw_sensor_keys()) + "), for the services to reprocess")
    p.add_argument("--start", type=float, default=None,
                   help="from this many seconds after the recording (file) began")
    p.add_argument("--end", type=float, default=None, help="up to this many seconds after it began")
    p.add_argument("--loop", action="store_true", help="start again at the end until Ctrl-C")
    p.add_argument("--include-commands", action="store_true",
                   help="also replay motion commands and e-stops (" + ", ".join(COMMAND_KEYS) + ")")
    p.add_argument("--force", action="store_true", help="replay even with a radio service alive")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)
