"""Loss accounting by sequence numbers, per publisher: every stream message carries its
publisher's `seq` (+1 per message), so a jump from 41 to 44 from one publisher means two
messages have not arrived. This module only counts; it never drops, reorders or judges a
message, and it does no I/O.

A key can have several publishers (two uwb services, a `lab replay` beside the live stream);
each (key, publisher) pair is its own stream, told apart by the publisher id the bus layer
sends with each sample (zenoh's source info: the publishing session and entity). Samples that
carry no id (an older publisher, the zenoh CLI) share one anonymous stream per key.

Within a stream the first message sets the baseline (a recorder that joins late has not lost
what came before it). A jump forward counts the skipped numbers as lost for now; one of them
arriving later (reordering) is counted as `late` and taken back off the loss. A number seen
before is a `duplicate`. A drop back to 0, below the stream's first number, or further back than
the reorder window, is a `restart` of that publisher (its count starts again): not a loss, but
the numbers before the first one seen after it are (a restart at 0 loses nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

REORDER_WINDOW = 1024  # a message this many numbers behind the newest may still arrive late
PUBLISHERS_PER_KEY = 64  # streams kept per key; the least recently heard is forgotten first
ANONYMOUS = ""  # the stream of samples that carry no publisher id


@dataclass
class StreamSequence:
    """What one publisher's sequence numbers on one key said so far."""

    first_seq: int
    last_seq: int  # the highest seen since the last restart
    missing: set[int] = field(default_factory=set)  # skipped numbers within the reorder window
    received: int = 1
    lost: int = 0
    late: int = 0
    restarts: int = 0
    duplicates: int = 0


@dataclass
class KeySequence:
    """One key's account, summed over its publishers."""

    received: int = 0
    lost: int = 0
    late: int = 0
    restarts: int = 0
    duplicates: int = 0
    publishers: int = 0  # distinct publishers heard
    streams: dict[str, StreamSequence] = field(default_factory=dict)


class SequenceGaps:
    """Sequence tracking by (key, publisher). ``observe(key, seq, publisher)`` for every message
    that has a seq; ``reject(key)`` for every message of the key that failed its schema."""

    def __init__(self, window: int = REORDER_WINDOW, publishers_per_key: int = PUBLISHERS_PER_KEY) -> None:
        self.window = window
        self.publishers_per_key = publishers_per_key
        self.keys: dict[str, KeySequence] = {}
        self.rejected: dict[str, int] = {}
        self.total_lost = 0

    def observe(self, key: str, seq: int, publisher: str | None = None) -> int:
        """Account one message; returns the change it makes to the loss (negative when a
        message counted lost arrived late)."""
        state = self.keys.get(key)
        if state is None:
            state = self.keys[key] = KeySequence()
        state.received += 1
        pid = publisher or ANONYMOUS
        streams = state.streams
        stream = streams.get(pid)
        if stream is None:
            if len(streams) >= self.publishers_per_key:
                del streams[next(iter(streams))]
            streams[pid] = StreamSequence(first_seq=seq, last_seq=seq)
            state.publishers += 1
            return 0
        if len(streams) > 1 and next(reversed(streams)) != pid:
            streams[pid] = streams.pop(pid)  # most recently heard last
        stream.received += 1
        last = stream.last_seq
        if seq == last + 1:
            stream.last_seq = seq
            return 0
        if seq > last:
            missing = seq - last - 1
            stream.missing.update(range(max(last + 1, seq - self.window), seq))
            stream.last_seq = seq
            if len(stream.missing) > 2 * self.window:
                horizon = seq - self.window
                stream.missing = {s for s in stream.missing if s >= horizon}
            return self._lose(state, stream, missing)
        if seq in stream.missing:
            stream.missing.discard(seq)
            stream.late += 1
            state.late += 1
            return self._lose(state, stream, -1)
        if seq == last or (seq > 0 and last - seq <= self.window and seq >= stream.first_seq):
            stream.duplicates += 1
            state.duplicates += 1
            return 0
        # The publisher counts from 0 again (or from far back): a restart, whatever was still
        # missing stays lost, and the numbers before this one of the new count are lost.
        stream.restarts += 1
        state.restarts += 1
        stream.missing.clear()
        stream.first_seq = stream.last_seq = seq
        return self._lose(state, stream, seq)

    def _lose(self, state: KeySequence, stream: StreamSequence, n: int) -> int:
        stream.lost += n
        state.lost += n
        self.total_lost += n
        return n

    def reject(self, key: str) -> None:
        """One message on ``key`` failed its schema: counted apart from loss."""
        self.rejected[key] = self.rejected.get(key, 0) + 1

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def lost_by_key(self) -> dict[str, int]:
        """Keys that lost messages, with how many."""
        return {k: s.lost for k, s in sorted(self.keys.items()) if s.lost}

    def summary(self) -> dict:
        """A JSON-ready account: totals plus the keys with anything unusual."""
        items = sorted(self.keys.items())
        return {
            "lost": self.total_lost,
            "gaps": self.lost_by_key(),
            "late": {k: s.late for k, s in items if s.late},
            "restarts": {k: s.restarts for k, s in items if s.restarts},
            "duplicates": {k: s.duplicates for k, s in items if s.duplicates},
            "publishers": {k: s.publishers for k, s in items if s.publishers > 1},
            "rejected": dict(sorted(self.rejected.items())),
        }
