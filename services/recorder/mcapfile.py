"""Writing one MCAP file of a recording session: chunked, zstd-compressed, chunk and data CRCs
on, one channel per key and publisher (message encoding `json`, schema encoding `jsonschema`, the schema text
from `schemas/` unchanged), and two metadata records — `clusterbus.session` at the start (name,
path, params, version, host, format) and `clusterbus.session.end` at the end (counts and
sequence gaps per key).

It writes to a stream it is given and nothing else: it never opens files, never talks to the
bus and never alters a payload.
"""

from __future__ import annotations

import json
from typing import IO

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

import services
from services.recordings import END_METADATA, FORMAT, SESSION_METADATA

CHUNK_BYTES = 1 << 20  # a chunk closes at 1 MiB, or at each flush (at least once a second)
UINT32 = 0xFFFFFFFF


def as_metadata(values: dict) -> dict[str, str]:
    """MCAP metadata holds strings only: strings stay, everything else becomes JSON text."""
    return {str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in values.items()}


class RecordingWriter:
    """One MCAP file. ``channel()`` once per topic, ``write()`` per message, ``flush()`` at
    least once a second (what was flushed survives a kill -9), ``finish()`` once."""

    def __init__(self, stream: IO[bytes], session: dict, chunk_bytes: int = CHUNK_BYTES) -> None:
        self._stream = stream
        self._writer = Writer(
            stream,
            chunk_size=chunk_bytes,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library=f"clusterbus-recorder/{services.__version__} {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata(SESSION_METADATA, as_metadata({"format": FORMAT, **session}))
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str | None], int] = {}
        self.messages = 0
        self.finished = False

    def channel(self, topic: str, schema_name: str | None, schema_text: str | None, metadata: dict[str, str],
                publisher: str | None = None) -> int:
        """The channel id of ``topic`` (one per ``publisher`` when given), registering it (and its
        schema) the first time."""
        channel_id = self._channels.get((topic, publisher))
        if channel_id is not None:
            return channel_id
        schema_id = 0  # no schema: a key outside the topic list
        if schema_name is not None and schema_text is not None:
            schema_id = self._schemas.get(schema_name, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(schema_name, SchemaEncoding.JSONSchema, schema_text.encode("utf-8"))
                self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id, metadata)
        self._channels[(topic, publisher)] = channel_id
        return channel_id

    def write(self, channel_id: int, log_time_ns: int, publish_time_ns: int, sequence: int, data: bytes) -> None:
        # MCAP times are uint64 ns and the sequence a uint32: a publisher counts far beyond 2^32
        # only after years at 12 Hz, so wrapping it is the honest mapping.
        self._writer.add_message(channel_id, log_time_ns, data, max(0, publish_time_ns), sequence & UINT32)
        self.messages += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS."""
        self._writer.flush()

    @property
    def bytes_written(self) -> int:
        return self._stream.tell()

    def finish(self, end: dict) -> None:
        """Write the end-of-session metadata and the summary; the file is complete after this."""
        if self.finished:
            return
        self._writer.add_metadata(END_METADATA, as_metadata(end))
        self._writer.finish()
        self._stream.flush()
        self.finished = True
