"""Clusterbus recordings read back, finished or not: the session metadata, the channels, and
the messages in file order, plus the names the format is known by (the recorder's writer,
`services.recorder.mcapfile`, uses the same). A file the recorder finished has a summary; one
it never finished (killed, disk full, still recording) is read record by record up to its last
complete chunk, and `problem` says where and why it ended. Chunk and data-section CRCs are
checked. It is shared, not the recorder's: `lab replay`, `lab report`, the simulator's replay
and the benches read recordings too.

Every way a file can be wrong — not MCAP, not a clusterbus recording, another format version,
truncated, corrupt — becomes a `RecordingError` with a sentence for the user (or, for a file
that breaks off part-way, a `problem` after the messages it holds), never a traceback from the
mcap library. It only reads.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, ChunkIndex, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

FORMAT = "clusterbus-recording/1"  # bumped when a reader could misread a file of this layout
SESSION_METADATA = "clusterbus.session"
END_METADATA = "clusterbus.session.end"

# A replayed message says so: `lab replay` sends each one with the zenoh attachment
# `clusterbus.replay=<file name>`, and the recorder files it on channel `replay/<key>`, apart from
# the live lab's (a file recorded before replays were marked has no such channel).
REPLAY_ATTACHMENT = b"clusterbus.replay="
REPLAY_TOPIC_PREFIX = "replay/"

MAGIC = b"\x89MCAP0\r\n"
RECORD_LIMIT_BYTES = 256 << 20  # a corrupt length field must not make us allocate gigabytes
# A message index record: opcode (1) + length (8) + channel id (2) + array length (4), then 16
# bytes (log time, offset) per message; the chunk index gives their total length per chunk.
MESSAGE_INDEX_HEAD_BYTES = 15
MESSAGE_INDEX_ENTRY_BYTES = 16


class RecordingError(Exception):
    """A recording that cannot be used; the message is meant for the user."""


@dataclass(frozen=True)
class Channel:
    id: int
    topic: str
    schema_name: str | None
    metadata: dict[str, str]

    @property
    def derived(self) -> bool:
        """A channel the recorder computed (Foxglove poses), not a bus key."""
        return "derived_from" in self.metadata

    @property
    def replayed(self) -> bool:
        """A channel of replayed messages (`replay/<key>`), filed apart from the live ones."""
        return "replay" in self.metadata or self.topic.startswith(REPLAY_TOPIC_PREFIX)


def replay_attachment(recording_name: str) -> bytes:
    """The attachment a replayed message carries: which recording it came from."""
    return REPLAY_ATTACHMENT + recording_name.encode()


def replay_of(attachment: bytes | None) -> str | None:
    """The recording a sample's attachment says it was replayed from, or None (live)."""
    if attachment is None or not attachment.startswith(REPLAY_ATTACHMENT):
        return None
    return attachment[len(REPLAY_ATTACHMENT):].decode(errors="replace") or "?"


@dataclass(frozen=True)
class SkippedChunk:
    """A chunk of a finished file that could not be read, and what the index says it held."""

    start_byte: int
    end_byte: int
    log_start_ns: int
    log_end_ns: int
    messages: int  # every channel's, Foxglove copies included
    why: str

    def describe(self, origin_ns: int) -> str:
        return (f"bytes {self.start_byte}-{self.end_byte}, log time {(self.log_start_ns - origin_ns) / 1e9:.3f}-"
                f"{(self.log_end_ns - origin_ns) / 1e9:.3f} s, {self.messages} messages ({self.why})")


def _chunk_records(raw: bytes) -> list:
    """The records inside one Chunk record's bytes, its CRC checked."""
    if len(raw) < 9 or raw[0] != Opcode.CHUNK:
        raise ValueError("no chunk record at the offset the index gives")
    length = int.from_bytes(raw[1:9], "little")
    if length != len(raw) - 9:
        raise ValueError(f"the chunk record says {length} bytes, the index {len(raw) - 9}")
    return breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(raw[9:]))), validate_crc=True)


def _indexed_messages(chunk: ChunkIndex) -> int:
    entries = chunk.message_index_length - MESSAGE_INDEX_HEAD_BYTES * len(chunk.message_index_offsets)
    return max(0, entries // MESSAGE_INDEX_ENTRY_BYTES)


@dataclass(frozen=True)
class RecordedMessage:
    index: int  # position in the file, for stable ordering of equal log times
    channel: Channel
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


class _Picker:
    """Numbers a file's messages (``index``: every one, picked or not, a skipped chunk's too,
    so a message keeps its position whatever is read) and picks those of the channels ``want``
    accepts."""

    def __init__(self, want: Callable[[Channel], bool] | None) -> None:
        self.want = want
        self.channels: dict[int, Channel] = {}
        self.wanted: dict[int, bool] = {}
        self.index = self.count = 0

    def channel(self, ch: Channel) -> None:
        self.channels[ch.id] = ch
        self.wanted[ch.id] = self.want is None or self.want(ch)

    def message(self, record: Message) -> RecordedMessage | None:
        self.index += 1
        ch = self.channels.get(record.channel_id)
        if ch is None or not self.wanted[ch.id]:
            return None
        self.count += 1
        return RecordedMessage(self.index, ch, record.log_time, record.publish_time, record.sequence, record.data)


def _parse_metadata(values: dict[str, str]) -> dict:
    out = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


@dataclass
class Recording:
    """An opened recording. Iterate ``messages()``; afterwards ``problem`` is None when the
    file was read to its end, or a sentence saying where it broke off."""

    path: Path
    size: int
    library: str
    session: dict
    finished: bool
    end: dict | None = None
    message_count: int | None = None  # from the summary, when finished
    start_ns: int | None = None
    end_ns: int | None = None
    channels_in_summary: list[Channel] = field(default_factory=list)
    chunks: list[ChunkIndex] = field(default_factory=list)  # from the summary, in file order
    problem: str | None = None
    skipped: list[SkippedChunk] = field(default_factory=list)

    @property
    def origin_ns(self) -> int:
        """When the recorder opened the file (times in reports count from here)."""
        return int(float(self.session.get("started_t", 0)) * 1e9)

    def messages(self, want: Callable[[Channel], bool] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (the recorder writes them in arrival order), optionally only
        those of channels ``want`` accepts."""
        self.problem = None
        self.skipped = []
        if self.chunks:
            yield from self._by_chunk_index(want)
            return
        schemas: dict[int, str] = {}
        picker = _Picker(want)
        with open(self.path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=RECORD_LIMIT_BYTES)
            records = reader.records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except Exception as exc:  # corrupt input can fail in any layer of the mcap library
                    self.problem = self._ended_early(picker.count, f, exc)
                    return
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, McapChannel):
                    picker.channel(Channel(record.id, record.topic, schemas.get(record.schema_id), dict(record.metadata)))
                elif isinstance(record, Message):
                    if (msg := picker.message(record)) is not None:
                        yield msg
                elif isinstance(record, Footer):
                    break

    def _by_chunk_index(self, want: Callable[[Channel], bool] | None) -> Iterator[RecordedMessage]:
        """A finished file, one indexed chunk at a time: a bad chunk is skipped and listed."""
        picker = _Picker(want)
        for ch in self.channels_in_summary:
            picker.channel(ch)
        with open(self.path, "rb") as f:
            for chunk in self.chunks:
                f.seek(chunk.chunk_start_offset)
                raw = f.read(chunk.chunk_length)
                try:
                    records = _chunk_records(raw)
                except Exception as exc:  # corrupt input can fail in any layer of the mcap library
                    n = _indexed_messages(chunk)
                    self.skipped.append(SkippedChunk(chunk.chunk_start_offset, chunk.chunk_start_offset + chunk.chunk_length,
                                                     chunk.message_start_time, chunk.message_end_time, n,
                                                     f"{type(exc).__name__}: {exc}"[:200]))
                    picker.index += n
                    continue
                for record in records:
                    if isinstance(record, Message) and (msg := picker.message(record)) is not None:
                        yield msg
        if self.skipped:
            lost = sum(s.messages for s in self.skipped)
            self.problem = (f"skipped {len(self.skipped)} corrupt chunk{'s' if len(self.skipped) > 1 else ''} "
                            f"({lost} messages): " + "; ".join(s.describe(self.origin_ns) for s in self.skipped)
                            + f"; read {picker.count} messages around them")

    def _ended_early(self, count: int, f, exc: Exception) -> str:
        try:
            offset = f.tell()
        except (OSError, ValueError):
            offset = -1
        if offset >= self.size:
            why = ("the file ends part-way through a record, without its summary (the recorder did not "
                   "finish it: killed, or still recording)")
        else:
            why = f"the file is corrupt near byte {offset} of {self.size} ({type(exc).__name__}: {exc})"
        return f"{why}; read {count} messages before that"


def _check_magic(path: Path) -> int:
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path} is a directory, not a recording") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if head != MAGIC:
        if len(head) < len(MAGIC):
            raise RecordingError(f"{path} is not an MCAP file (only {size} bytes)")
        raise RecordingError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
    return size


def _summary(path: Path):
    """(summary, metadata records, header library) of a finished file, or None if unfinished."""
    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f, record_size_limit=RECORD_LIMIT_BYTES)
            summary = reader.get_summary()
            if summary is None:
                return None
            metadata = list(reader.iter_metadata())
            library = reader.get_header().library
            return summary, metadata, library
    except Exception:  # no footer, a torn summary: read it as an unfinished file instead
        return None


def _head(path: Path) -> tuple[str, list[Metadata]]:
    """Header library and the metadata records before the first chunk (unfinished files)."""
    library, metadata = "", []
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, record_size_limit=RECORD_LIMIT_BYTES).records:
                name = type(record).__name__
                if name == "Header":
                    library = record.library
                elif isinstance(record, Metadata):
                    metadata.append(record)
                elif name in ("Chunk", "Message", "Schema", "Channel", "Footer"):
                    break
    except Exception as exc:  # torn right after the header
        if not metadata:
            raise RecordingError(f"{path}: the file breaks off before its first record ({type(exc).__name__})") from None
    return library, metadata


def open_recording(path: str | os.PathLike) -> Recording:
    """Open a recording for reading, or raise RecordingError saying why it cannot be used."""
    path = Path(path)
    size = _check_magic(path)
    found = _summary(path)
    if found is not None:
        summary, metadata, library = found
    else:
        library, metadata = _head(path)
    by_name = {m.name: _parse_metadata(dict(m.metadata)) for m in metadata}
    session = by_name.get(SESSION_METADATA)
    if session is None:
        raise RecordingError(
            f"{path} is an MCAP file but not a clusterbus recording (no {SESSION_METADATA} metadata; "
            f"written by {library or 'an unknown writer'})"
        )
    fmt = session.get("format")
    if fmt != FORMAT:
        raise RecordingError(
            f"{path} was recorded in format {fmt!r} by clusterbus {session.get('version', '?')}; "
            f"this version reads {FORMAT!r}"
        )
    rec = Recording(path=path, size=size, library=library, session=session, finished=found is not None,
                    end=by_name.get(END_METADATA))
    if found is not None:
        stats = summary.statistics
        if stats is not None:
            rec.message_count = stats.message_count
            rec.start_ns, rec.end_ns = stats.message_start_time, stats.message_end_time
        schema_names = {sid: s.name for sid, s in summary.schemas.items()}
        rec.channels_in_summary = [
            Channel(c.id, c.topic, schema_names.get(c.schema_id), dict(c.metadata)) for c in summary.channels.values()
        ]
        rec.chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    return rec
