"""The MCAP recorder (DESIGN.md §4, MCAP).

One channel per key and per link kind; the exact msgpack bytes are logged with message encoding
``msgpack``; ``log_time`` is the delivery time and ``publish_time`` the send time (ns, wall clock).
Every channel carries the metadata ``link`` (``eth``, ``wifi``, ``sim`` or ``dropped``), ``src``
and ``dst``. The lab's own JSON channel (``P/lab/netem``, the recorded link changes) has a full
JSON Schema. The run's config and scenario are an MCAP metadata record. The log is the record of
the run; the viewer-ready file (Foxglove schemas, simulated time, decoded protocol) is made from
it by ``scdmpc export`` (:mod:`deploy.foxglove`), which the live view shares.

The log is indexed: zstd-compressed chunks (1 MiB, or what arrived in ``CHUNK_MAX_S`` of wall time,
whichever comes first), a message index after each chunk, and in the summary the chunk indexes,
schemas, channels, statistics and summary offsets, so seeking readers (Foxglove, the mcap
library's seeking reader) open it without reading it whole. The mcap writer would keep every
chunk's index in memory until the end (about 8 KB each with 90 channels: tens of MB over a long
run); here they are kept in a temporary file instead (:class:`SpilledRecords`) and copied into
the summary at the end, so the recorder's memory stays flat however long the run (measured in
docs/logs.md). The file is flushed after every chunk and every step, so a log whose writer was
killed stays readable up to its last complete chunk (at most about ``CHUNK_MAX_S`` is lost), and
``scdmpc repair`` rewrites such a log as a complete indexed one.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, IndexType, Writer

RECORDER_SCHEMA_VERSION = "3"  # 2: StepRecord on P/lab/step, malformed messages recorded; 3: indexed, no /viz channels
CHUNK_BYTES = 1024 * 1024
CHUNK_MAX_S = 1.0  # a chunk is closed at a step's end once it holds this much wall time

NETEM_CHANGE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "scdmpc.NetemChange",
    "description": "A link change requested with `scdmpc netem` and applied by the lab.",
    "type": "object",
    "properties": {
        "time_ns": {"type": "integer", "description": "wall time the change was applied [ns since the epoch]"},
        "target": {"type": "string", "description": "the link or link class changed: wifi, eth, wifi:i, eth:q->j"},
        "settings": {"type": "object", "description": "the requested settings (delay_ms, jitter_ms, loss, ...)",
                     "additionalProperties": {"type": ["number", "string", "boolean", "null"]}},
        "change": {"type": "string", "description": "what changed, as the lab reported it"},
    },
    "required": ["time_ns", "target", "settings", "change"],
    "additionalProperties": False,
}

JSON_SCHEMAS = {"scdmpc.NetemChange": NETEM_CHANGE_SCHEMA}


class _Raw:
    """Serialized records that write themselves into a record builder as they are."""

    def __init__(self, data: bytes):
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class SpilledRecords:
    """A stand-in for the mcap writer's list of chunk indexes: each record is serialized to a temporary file
    when appended and read back, in order, when the writer writes its summary."""

    def __init__(self) -> None:
        self._file = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        self._count = 0

    def append(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._file.write(builder.end())
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[_Raw]:
        self._file.flush()
        self._file.seek(0)
        while piece := self._file.read(1 << 20):
            yield _Raw(piece)
        self._file.seek(0, 2)

    def close(self) -> None:
        self._file.close()


def indexed_writer(f: Any, library: str) -> tuple[Writer, SpilledRecords]:
    """The one way this project writes an MCAP file: zstd chunks, every index, chunk indexes spilled to disk."""
    writer = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
    spilled = SpilledRecords()
    if not isinstance(getattr(writer, "_Writer__chunk_indices", None), list):
        raise RuntimeError("mcap.writer.Writer no longer keeps its chunk indexes in __chunk_indices: "
                           "update lab_sim.recorder.indexed_writer for this mcap version")
    writer._Writer__chunk_indices = spilled  # type: ignore[attr-defined]
    writer.start(profile="", library=library)
    return writer, spilled


class McapRecorder:
    """Thread-safe MCAP writer; see the module docstring."""

    def __init__(self, path: Path, metadata: dict[str, Any]):
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer, self._spilled = indexed_writer(self._file, "scdmpc-fleet")
        self._chunk_started = time.monotonic()
        self._lock = threading.Lock()
        self._channels: dict[tuple, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq = 0
        self.messages = 0
        self._writer.add_metadata("scdmpc.run", {k: v if isinstance(v, str) else json.dumps(v)
                                                 for k, v in {**metadata, "recorder_schema": RECORDER_SCHEMA_VERSION}.items()})
        self._closed = False

    def _channel(self, topic: str, encoding: str, link: str, src: str, dst: str, schema: str | None = None,
                 extra: dict[str, str] | None = None) -> int:
        key = (topic, encoding, link, src, dst, schema)
        if key not in self._channels:
            schema_id = 0
            if schema is not None:
                if schema not in self._schemas:
                    body = json.dumps(JSON_SCHEMAS[schema]).encode()  # KeyError: a channel without a schema here
                    self._schemas[schema] = self._writer.register_schema(schema, "jsonschema", body)
                schema_id = self._schemas[schema]
            meta = {"link": link, "src": src, "dst": dst, **(extra or {})}
            self._channels[key] = self._writer.register_channel(topic, encoding, schema_id, meta)
        return self._channels[key]

    def write(self, topic: str, payload: bytes, *, link: str, src: str, dst: str, publish_ns: int, log_ns: int,
              kind: str | None = None) -> None:
        """Record one raw (msgpack) message; ``kind`` is the link kind of a dropped message."""
        with self._lock:
            if self._closed:
                return
            ch = self._channel(topic, "msgpack", link, src, dst, None, {"kind": kind} if kind else None)
            self._add(ch, payload, publish_ns, log_ns)

    def write_json(self, topic: str, obj: Any, *, schema: str, log_ns: int, link: str = "sim", src: str = "lab",
                   dst: str = "viewer") -> None:
        with self._lock:
            if self._closed:
                return
            ch = self._channel(topic, "json", link, src, dst, schema)
            self._add(ch, json.dumps(obj, separators=(",", ":")).encode(), log_ns, log_ns)

    def _add(self, channel: int, data: bytes, publish_ns: int, log_ns: int) -> None:
        self._seq += 1
        self.messages += 1
        before = self._file.tell()
        self._writer.add_message(channel_id=channel, log_time=int(log_ns), data=data, publish_time=int(publish_ns),
                                 sequence=self._seq)
        if self._file.tell() != before:  # a chunk was written: make it durable now
            self._file.flush()
            self._chunk_started = time.monotonic()

    def flush(self) -> None:
        """End of a step: close the chunk if it holds CHUNK_MAX_S of wall time, and make the file durable."""
        with self._lock:
            if self._closed:
                return
            if time.monotonic() - self._chunk_started >= CHUNK_MAX_S:
                self._writer.flush()  # finishes the chunk in progress and flushes the file
                self._chunk_started = time.monotonic()
            else:
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()
            self._spilled.close()

