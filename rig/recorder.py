"""MCAP recorder: every message on its own channel, JSON-encoded with a JSON Schema.

The resolved configuration, versions and plant parameters go into the file's metadata and
``rig.toml`` (when there is one) as an attachment. Chunks are zstd-compressed and kept small so
that a killed process loses little (see ``log.chunk_size_bytes``): each finished chunk is handed
to the operating system at once, so a SIGKILL loses only the chunk being filled. Schemas and
channels are written outside the chunks, so a damaged chunk never orphans later messages.

The file is written by :class:`McapWriter`, a small writer of the MCAP format (the records of
the ``mcap`` package, a hand-packed message record): the ``mcap`` package's writer spends
about 8 µs on each message, and the I/O process writes some 5000 a second.

Every :class:`rig.messages.StateMsg` is also written as a ``foxglove.FrameTransform`` on
``/tf`` (parent ``world``, child ``stand``, rotation = the attitude quaternion of R_WB), so
Foxglove's 3D panel shows the stand. Log times are taken as given: epoch ns in real time, sim
ns in lockstep.
"""

from __future__ import annotations

import contextlib
import io
import json
import struct
import tempfile
import zlib
from pathlib import Path
from typing import IO, Any

import msgspec
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from rig import messages
from rig.messages import StateMsg

TF_TOPIC = "/tf"
TF_SCHEMA_NAME = "foxglove.FrameTransform"
TF_PARENT_FRAME = "world"
TF_CHILD_FRAME = "stand"


def _vector(title: str, axes: str, description: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {a: {"type": "number"} for a in axes},
        "required": list(axes),
    }


FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": TF_SCHEMA_NAME,
    "description": "Pose of the child frame in the parent frame (translation, then rotation)",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _vector("foxglove.Vector3", "xyz", "child origin in the parent frame"),
        "rotation": _vector("foxglove.Quaternion", "xyzw", "child orientation in the parent frame"),
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
"""Foxglove's ``foxglove.FrameTransform`` JSON Schema (the fields Foxglove reads)."""

_TF_ENCODER = msgspec.json.Encoder()


def frame_transform_json(state: StateMsg, log_time_ns: int) -> bytes:
    """The ``foxglove.FrameTransform`` of one state sample, JSON-encoded."""
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    x, y, z, w = state.quaternion_xyzw
    return _TF_ENCODER.encode(
        {
            "timestamp": {"sec": sec, "nsec": nsec},
            "parent_frame_id": TF_PARENT_FRAME,
            "child_frame_id": TF_CHILD_FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": {"x": x, "y": y, "z": z, "w": w},
        }
    )


class _ChunkDurableFile(io.BufferedWriter):
    """Pass every write on to the OS at once: the MCAP writer writes whole records (a chunk
    with its indexes), so a killed process leaves every finished chunk in the file."""

    def write(self, b: Any) -> int:
        n = super().write(b)
        self.flush()
        return n


MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time


def _record(rec: McapRecord) -> bytes:
    builder = RecordBuilder()
    rec.write(builder)
    return builder.end()


class McapWriter:
    """Write one MCAP file: chunked (zstd), with message indexes, statistics and a summary.

    Schemas, channels, metadata and attachments go straight into the data section; messages
    into the current chunk, which is written (with its message indexes, in one write) when it
    exceeds ``chunk_size`` bytes. ``finish()`` writes the summary and the footer.
    """

    def __init__(
        self, fh: IO[bytes], *, chunk_size: int, profile: str = "", library: str = ""
    ) -> None:
        self._fh = fh
        self._pos = 0
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._t0 = self._t1 = 0
        # Chunk indexes go to a spool file as they are made, not to a list: a long log has
        # hundreds of thousands of chunks, and the writer's memory must not grow with the log
        # (the soak, docs/soak.md). finish() copies the spool into the summary.
        self._chunk_index_spool: IO[bytes] = tempfile.TemporaryFile(prefix="flowrig-mcap-")  # noqa: SIM115 (closed by finish or discard_spool)
        self._chunk_index_bytes = 0
        self._chunk_count = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._first_ns: int | None = None
        self._last_ns = 0
        self._write(MCAP_MAGIC + _record(Header(profile=profile, library=library)))

    def _write(self, data: bytes) -> int:
        offset = self._pos
        self._fh.write(data)
        self._pos += len(data)
        return offset

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._write(_record(schema))
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            metadata=metadata,
            schema_id=schema_id,
        )
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._write(_record(channel))
        return channel.id

    def add_message(
        self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes
    ) -> None:
        buf = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        if not buf:
            self._t0 = self._t1 = log_time
        elif log_time < self._t0:
            self._t0 = log_time
        elif log_time > self._t1:
            self._t1 = log_time
        index.append((log_time, len(buf)))
        buf += _MESSAGE_HEAD.pack(
            Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        buf += data
        if len(buf) >= self._chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = _record(Metadata(name=name, metadata=data))
        offset = self._write(rec)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(rec), name=name))

    def add_attachment(
        self, log_time: int, create_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        rec = _record(
            Attachment(
                create_time=create_time,
                log_time=log_time,
                name=name,
                media_type=media_type,
                data=data,
            )
        )
        offset = self._write(rec)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=len(rec),
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def _finish_chunk(self) -> None:
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        packed = self._zstd.compress(raw)
        chunk = _record(
            Chunk(
                compression="zstd",
                data=packed,
                message_start_time=self._t0,
                message_end_time=self._t1,
                uncompressed_crc=zlib.crc32(raw),
                uncompressed_size=len(raw),
            )
        )
        start = self._pos
        parts = [chunk]
        offsets: dict[int, int] = {}
        offset = start + len(chunk)
        for cid, entries in self._index.items():
            rec = _record(MessageIndex(channel_id=cid, records=entries))
            offsets[cid] = offset
            offset += len(rec)
            parts.append(rec)
            self._counts[cid] += len(entries)
        self._write(b"".join(parts))  # the chunk and its indexes reach the file together
        rec = _record(
            ChunkIndex(
                chunk_length=len(chunk),
                chunk_start_offset=start,
                compression="zstd",
                compressed_size=len(packed),
                message_end_time=self._t1,
                message_index_length=offset - start - len(chunk),
                message_index_offsets=offsets,
                message_start_time=self._t0,
                uncompressed_size=len(raw),
            )
        )
        self._chunk_index_spool.write(rec)
        self._chunk_index_bytes += len(rec)
        self._chunk_count += 1
        self._first_ns = self._t0 if self._first_ns is None else min(self._first_ns, self._t0)
        self._last_ns = max(self._last_ns, self._t1)
        self._chunk = bytearray()
        self._index = {}

    def discard_spool(self) -> None:
        """Close the chunk-index spool file (after finish(), or when giving up on the log)."""
        self._chunk_index_spool.close()

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer (the file stays open)."""
        self._finish_chunk()
        self._write(_record(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        stats = Statistics(
            attachment_count=len(self._attachment_indexes),
            channel_count=len(self._channels),
            channel_message_counts=dict(self._counts),
            chunk_count=self._chunk_count,
            message_count=sum(self._counts.values()),
            message_end_time=self._last_ns,
            message_start_time=self._first_ns or 0,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self._schemas),
        )
        # Each group is written as it is built; the chunk indexes are copied from the spool.
        offsets = bytearray()
        pos = summary_start
        groups: tuple[tuple[int, list[Any] | None], ...] = (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, None),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            if records is None:
                length = self._chunk_index_bytes
                spool = self._chunk_index_spool
                spool.flush()
                spool.seek(0)
                while block := spool.read(1 << 20):
                    self._write(block)
            else:
                blob = b"".join(_record(r) for r in records)
                length = len(blob)
                self._write(blob)
            if length:
                offsets += _record(
                    SummaryOffset(group_opcode=opcode, group_start=pos, group_length=length)
                )
            pos += length
        self.discard_spool()
        footer = Footer(
            summary_start=summary_start,
            summary_offset_start=pos,
            summary_crc=0,  # "not available"
        )
        self._write(bytes(offsets) + _record(footer) + MCAP_MAGIC)


class Recorder:
    """Write messages to one MCAP file. ``close()`` is safe twice."""

    def __init__(
        self,
        path: Path,
        *,
        chunk_size: int = 65536,
        metadata: dict[str, dict[str, str]] | None = None,
        attachments: dict[str, bytes] | None = None,
    ) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = _ChunkDurableFile(io.FileIO(path, "wb"))
        self._writer = McapWriter(self._fh, chunk_size=chunk_size, library="flowrig")
        self._channels: dict[str, int] = {}
        self._schemas: dict[type[Any] | str, int] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._closed = False
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, data)
        for name, blob in (attachments or {}).items():
            self._writer.add_attachment(0, 0, name, "application/toml", blob)

    def _register(self, topic: str, key: type[Any] | str, name: str, schema: dict[str, Any]) -> int:
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._schemas[key] = sid
        ch = self._writer.register_channel(
            topic, "json", sid, {"format_version": str(messages.FORMAT_VERSION)}
        )
        self._channels[topic] = ch
        self._seq[topic] = 0
        self.counts[topic] = 0
        return ch

    def _channel(self, topic: str, cls: type[Any]) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._register(topic, cls, f"flowrig.{cls.__name__}", messages.json_schema(cls))
        return ch

    def _add(
        self, ch: int, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None
    ) -> None:
        seq = self._seq[topic] = self._seq[topic] + 1
        self._writer.add_message(
            ch,
            seq & 0xFFFFFFFF,
            log_time_ns,
            log_time_ns if publish_time_ns is None else publish_time_ns,
            data,
        )
        self.counts[topic] += 1

    def write(
        self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one message (and, for a state, its ``/tf`` frame transform).

        ``log_time_ns`` is when it was logged on the run's clock."""
        self.write_encoded(topic, type(msg), messages.encode(msg), log_time_ns, publish_time_ns)
        if type(msg) is StateMsg:
            self.write_transform(frame_transform_json(msg, log_time_ns), log_time_ns)

    def write_encoded(
        self,
        topic: str,
        cls: type[Any],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append a message already encoded by :func:`rig.messages.encode` (no ``/tf``)."""
        self._add(self._channel(topic, cls), topic, data, log_time_ns, publish_time_ns)

    def write_transform(self, data: bytes, log_time_ns: int) -> None:
        """Append an encoded ``foxglove.FrameTransform`` (see :func:`frame_transform_json`)."""
        ch = self._channels.get(TF_TOPIC)
        if ch is None:
            ch = self._register(TF_TOPIC, TF_SCHEMA_NAME, TF_SCHEMA_NAME, FRAME_TRANSFORM_SCHEMA)
        self._add(ch, TF_TOPIC, data, log_time_ns, None)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._writer.discard_spool()
            self._fh.close()

    def abort(self) -> None:
        """Give up on the file after a failed write (a full disk): close it as it is, without
        the open chunk and the summary. What reached it reads (``rig log recover``)."""
        if self._closed:
            return
        self._closed = True
        self._writer.discard_spool()
        with contextlib.suppress(OSError):
            self._fh.close()  # its buffer may fail to flush again; the descriptor closes
