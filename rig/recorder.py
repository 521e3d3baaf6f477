"""MCAP recorder: every message on its own channel, JSON-encoded with a JSON Schema; with
``encoding="cdr"`` (``log.encoding``, the default of a run) the high-rate topics CDR-encoded
with ros2msg schemas instead (rig.cdr).

The resolved configuration, versions and plant parameters go into the file's metadata and
``rig.toml`` (when there is one) as an attachment. Chunks are zstd-compressed and kept small so
that a killed process loses little (see ``log.chunk_size_bytes``): each finished chunk is handed
to the operating system at once, so a SIGKILL loses only the chunk being filled. Schemas and
channels are written outside the chunks, so a damaged chunk never orphans later messages.

The file is written by :class:`McapWriter`, a small writer of the MCAP format (the records of
the ``mcap`` package, a hand-packed message record): the ``mcap`` package's writer spends
about 8 µs on each message, and the I/O process writes some 5000 a second.

The first :class:`rig.messages.StateMsg` in each ``1 / tf_rate_hz`` of log time (``log.tf_rate_hz``,
100 Hz by default) is also written as a ``foxglove.FrameTransform`` on ``/tf`` (parent
``world``, child ``stand``, rotation = the attitude quaternion of R_WB), so Foxglove's 3D panel
shows the stand. The state topic keeps every sample's attitude; a frame transform per 800 Hz
state only repeated it, at a tenth of the log's bytes, for a panel that draws at the screen's
rate. Log times are taken as given: epoch ns in real time, sim ns in lockstep.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import struct
import tempfile
import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from itertools import repeat, starmap
from pathlib import Path
from typing import IO, Any

import msgspec
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from rig import cdr, messages
from rig.messages import DEFAULT_TF_RATE_HZ, StateMsg

# zstd level 1, not the library's default 3: on flowrig's 64 KiB chunks of JSON it compresses
# 1.5-1.9x faster to the same size (measured on a dry run's log: 31.24 MB at level 1 against
# 31.26 MB at 3, 0.33 s against 0.54 s for its 146 MB), and the I/O process shares the cores
# with the control loop.
ZSTD_LEVEL = 1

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


# The FrameTransform as msgspec structs (fields in the schema's order): built and encoded in C,
# one at a time or a whole log's at once (frame_transforms_json).
class _TfTime(msgspec.Struct, gc=False):
    sec: int
    nsec: int


class _TfVector(msgspec.Struct, gc=False):
    x: float
    y: float
    z: float


class _TfQuaternion(msgspec.Struct, gc=False):
    x: Any
    y: Any
    z: Any
    w: Any


class _Tf(msgspec.Struct, gc=False):
    timestamp: _TfTime
    parent_frame_id: str
    child_frame_id: str
    translation: _TfVector
    rotation: _TfQuaternion


_TF_ORIGIN = _TfVector(0.0, 0.0, 0.0)


def frame_transform_json(state: StateMsg, log_time_ns: int) -> bytes:
    """The ``foxglove.FrameTransform`` of one state sample, JSON-encoded."""
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    return _TF_ENCODER.encode(
        _Tf(
            _TfTime(sec, nsec),
            TF_PARENT_FRAME,
            TF_CHILD_FRAME,
            _TF_ORIGIN,
            _TfQuaternion(*state.quaternion_xyzw),
        )
    )


def frame_transforms_json(quaternions: list[Any], log_times_ns: list[int]) -> list[bytes]:
    """:func:`frame_transform_json` of many states: their quaternions (x, y, z, w) and times."""
    n = len(quaternions)
    if n == 0:
        return []
    stamps = map(_TfTime, *zip(*map(divmod, log_times_ns, repeat(1_000_000_000, n)), strict=True))
    tfs = map(
        _Tf,
        stamps,
        repeat(TF_PARENT_FRAME, n),
        repeat(TF_CHILD_FRAME, n),
        repeat(_TF_ORIGIN, n),
        starmap(_TfQuaternion, quaternions),
    )
    return list(map(_TF_ENCODER.encode, tfs))


def tf_period_ns(rate_hz: float) -> int:
    """The span of log time that gets one ``/tf`` frame transform at ``rate_hz`` (0: none)."""
    if rate_hz == 0.0:
        return 0
    if not (rate_hz > 0.0 and math.isfinite(rate_hz)):
        raise ValueError(f"tf_rate_hz: must be >= 0 and finite, got {rate_hz!r}")
    return max(1, round(1e9 / rate_hz))


def transforms_due(log_times_ns: Any, period_ns: int, last_ns: int | None) -> Any:
    """Which of a run of states (their log times, in order) get a ``/tf``: each that is the
    first in its span of ``period_ns`` (log time // period_ns differs from the state's before,
    whose log time is ``last_ns``, None for none). All False when ``period_ns`` is 0."""
    t = np.asarray(log_times_ns, dtype=np.int64)
    if period_ns == 0:
        return np.zeros(t.shape, dtype=bool)
    span = t // period_ns
    before = np.empty_like(span)
    before[1:] = span[:-1]
    if t.size:
        before[0] = span[0] - 1 if last_ns is None else last_ns // period_ns
    due: Any = span != before
    return due


class _ChunkDurableFile(io.BufferedWriter):
    """Pass every write on to the OS at once: the MCAP writer writes whole records (a chunk
    with its indexes), so a killed process leaves every finished chunk in the file."""

    def write(self, b: Any) -> int:
        n = super().write(b)
        self.flush()
        return n


MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time
_HEAD_DTYPE = np.dtype(
    [
        ("op", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)  # the same, packed (31 bytes)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, byte length of the entries


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_ZSTD = b"zstd"


def _chunk_record(t0: int, t1: int, size: int, crc: int, packed: bytes) -> bytes:
    """A Chunk record (zstd): mcap's Chunk, packed here (the same bytes, see the tests)."""
    body = 8 + 8 + 8 + 4 + 4 + len(_ZSTD) + 8 + len(packed)
    return b"".join(
        (
            _CHUNK_HEAD.pack(Opcode.CHUNK, body, t0, t1, size, crc),
            struct.pack("<I", len(_ZSTD)),
            _ZSTD,
            struct.pack("<Q", len(packed)),
            packed,
        )
    )


def _chunk_index_record(
    t0: int,
    t1: int,
    start: int,
    length: int,
    offsets: list[tuple[int, int]],
    index_length: int,
    compressed: int,
    uncompressed: int,
) -> bytes:
    """A ChunkIndex record (zstd): mcap's ChunkIndex, packed here."""
    entries = b"".join(struct.pack("<HQ", c, o) for c, o in offsets)
    body = b"".join(
        (
            struct.pack("<QQQQI", t0, t1, start, length, len(entries)),
            entries,
            struct.pack("<QI", index_length, len(_ZSTD)),
            _ZSTD,
            struct.pack("<QQ", compressed, uncompressed),
        )
    )
    return struct.pack("<BQ", Opcode.CHUNK_INDEX, len(body)) + body


_COMPRESS_BATCH = 32  # chunks compressed together by add_messages


class Payloads:
    """Many message payloads in one buffer, or two: payload i is ``buf[starts[i]:starts[i] +
    lengths[i]]`` (of ``second`` where ``in_second[i]``), in any order in the buffers.
    :meth:`McapWriter.add_messages` takes these without a bytes object per message."""

    def __init__(
        self,
        buf: Any,
        starts: Any,
        lengths: Any,
        *,
        second: Any = None,
        in_second: Any = None,
    ) -> None:
        self.buf = _read_only(buf)
        self.starts = np.ascontiguousarray(starts, dtype=np.int64)
        self.lengths = np.ascontiguousarray(lengths, dtype=np.int64)
        n = len(self.starts)
        if self.lengths.shape != (n,) or self.starts.ndim != 1:
            raise ValueError("Payloads: one start and one length per payload")
        if second is None:
            self.second = self.buf
            self.in_second = np.zeros(n, dtype=np.uint8)
        else:
            self.second = _read_only(second)
            self.in_second = np.ascontiguousarray(in_second, dtype=np.uint8)
            if self.in_second.shape != (n,):
                raise ValueError("Payloads: say for each payload which buffer holds it")
        if n:
            ends = self.starts + self.lengths
            size = np.where(self.in_second != 0, len(self.second), len(self.buf))
            if int(self.starts.min()) < 0 or int(self.lengths.min()) < 0 or (ends > size).any():
                raise ValueError("Payloads: a payload lies outside its buffer")

    @classmethod
    def of(cls, datas: Sequence[bytes]) -> Payloads:
        """The payloads of ``datas``, in their order."""
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
        return cls(b"".join(datas), np.cumsum(lengths) - lengths, lengths)

    def __len__(self) -> int:
        return len(self.starts)


def _read_only(buf: Any) -> Any:
    """``buf`` as a read-only uint8 array, whatever it was (bytes, a mapped file, a bytearray):
    the recorder only reads payloads."""
    a = np.frombuffer(buf, dtype=np.uint8)
    a.flags.writeable = False
    return a


def _assemble_py(heads: Any, p: Payloads, a: int, b: int, out: Any, pos: int) -> int:
    """rig.chunkjit.assemble without numba: the same bytes, by bytes.join."""
    hb = memoryview(heads).cast("B")
    bufs = (p.buf.data, p.second.data)
    width = heads.shape[1]
    parts: list[Any] = [b""] * (2 * (b - a))
    parts[0::2] = [hb[i * width : (i + 1) * width] for i in range(a, b)]
    which, starts, lengths = (x[a:b].tolist() for x in (p.in_second, p.starts, p.lengths))
    parts[1::2] = [bufs[k][s : s + n] for k, s, n in zip(which, starts, lengths, strict=True)]
    joined = b"".join(parts)
    out[pos : pos + len(joined)] = np.frombuffer(joined, dtype=np.uint8)
    return pos + len(joined)


def _assembler() -> Any:
    """The fastest assembly at hand: numba's (rig.chunkjit) or Python's."""
    try:
        from rig.chunkjit import assemble
    except ImportError:  # no numba: the same bytes, slower
        return _assemble_py
    return lambda heads, p, a, b, out, pos: assemble(
        heads, p.buf, p.second, p.in_second, p.starts, p.lengths, a, b, out, pos
    )


def _message_index(channel_id: int, entries: bytes) -> bytes:
    """A MessageIndex record: ``entries`` the packed (log time, offset) pairs, u64 each."""
    return (
        _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(entries), channel_id, len(entries)) + entries
    )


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
        self._held: list[bytes] | None = None
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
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
        if self._held is not None:
            self._held.append(data)
            return -1
        offset = self._pos
        self._fh.write(data)
        self._pos += len(data)
        return offset

    def hold(self) -> None:
        """Keep what is written from now on (schemas and channels) for :meth:`release`."""
        self._held = []

    def release(self) -> bytes:
        """What was written since :meth:`hold`, not yet in the file: for add_messages."""
        held, self._held = self._held or [], None
        return b"".join(held)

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
        index = b"".join(
            _message_index(cid, np.array(entries, dtype=np.uint64).reshape(-1).tobytes())
            for cid, entries in self._index.items()
        )
        counts = [(cid, len(entries)) for cid, entries in self._index.items()]
        self._write_chunk(bytes(self._chunk), None, index, counts, self._t0, self._t1)
        self._chunk = bytearray()
        self._index = {}

    def _write_chunk(
        self,
        raw: bytes | memoryview,
        packed: bytes | None,
        index: bytes,
        counts: list[tuple[int, int]],
        t0: int,
        t1: int,
        crc: int | None = None,
    ) -> None:
        """Write one chunk (``raw``, compressed unless ``packed`` is given; ``crc`` its CRC-32
        where known) and its message indexes (``index``: the records, in ``counts``' channel
        order) in one write."""
        if packed is None:
            packed = self._zstd.compress(raw)
        n_raw = len(raw)
        chunk = _chunk_record(t0, t1, n_raw, zlib.crc32(raw) if crc is None else crc, packed)
        start = self._pos
        offsets: list[tuple[int, int]] = []
        offset = start + len(chunk)
        for cid, n in counts:
            offsets.append((cid, offset))
            offset += 15 + 16 * n  # a message index record
            self._counts[cid] += n
        self._write(chunk + index)  # the chunk and its indexes reach the file together
        rec = _chunk_index_record(
            t0, t1, start, len(chunk), offsets, len(index), len(packed), n_raw
        )
        self._chunk_index_spool.write(rec)
        self._chunk_index_bytes += len(rec)
        self._chunk_count += 1
        self._first_ns = t0 if self._first_ns is None else min(self._first_ns, t0)
        self._last_ns = max(self._last_ns, t1)

    def _pack(self, frames: Any, raws: list[memoryview]) -> tuple[list[bytes], list[int]]:
        """The chunks ``frames`` (a BufferWithSegments of ``raws``) compressed, each as
        compress() would, on every core; and each one's CRC-32 (zlib releases the GIL too)."""
        if len(raws) == 1:
            done = [self._zstd.compress(raws[0])]
        else:
            res = self._zstd.multi_compress_to_buffer(frames, threads=-1)
            done = [res[i].tobytes() for i in range(len(raws))]
        return done, [zlib.crc32(r) for r in raws]

    def add_messages(
        self,
        channel_ids: Any,
        sequences: Any,
        log_times: Any,
        datas: Sequence[bytes] | Payloads,
        records_before: Sequence[tuple[int, bytes]] = (),
    ) -> None:
        """:meth:`add_message` of many messages (publish time = log time), array-wise: the same
        file, record for record. ``datas``: the payloads, as bytes or :class:`Payloads`.
        ``records_before``: (position, records) written to the file when the message at that
        position is added (a schema and channel registered there), in position order.
        Finished chunks are assembled in one buffer (numba where installed) and compressed on
        every core."""
        pl = datas if isinstance(datas, Payloads) else Payloads.of(datas)
        n = len(pl)
        if n == 0:
            for _pos, rec in records_before:
                self._write(rec)
            return
        ch = np.asarray(channel_ids, dtype=np.int64)
        lt = np.asarray(log_times, dtype=np.int64)
        size = _MESSAGE_HEAD.size
        sizes = pl.lengths + size
        ends = np.cumsum(sizes)
        starts = ends - sizes
        heads = np.empty(n, dtype=_HEAD_DTYPE)
        heads["op"] = Opcode.MESSAGE
        heads["length"] = sizes - 9
        heads["channel"] = ch
        heads["sequence"] = np.asarray(sequences, dtype=np.uint32)
        heads["log_time"] = lt
        heads["publish_time"] = lt
        hv = heads.view(np.uint8).reshape(n, size)
        assemble = _assembler()

        # Where the chunks end: after the message that brings the open chunk to chunk_size.
        head = len(self._chunk)
        bounds = [0]
        fill = head
        base = 0
        while True:
            i = int(np.searchsorted(ends, base + self._chunk_size - fill, side="left"))
            if i >= n:
                break
            bounds.append(i + 1)
            base = int(ends[i])
            fill = 0
        n_done = len(bounds) - 1  # chunks finished here; the messages after stay open
        bounds.append(n)
        b_arr = np.array(bounds, dtype=np.int64)
        chunk_of = np.repeat(np.arange(len(bounds) - 1), np.diff(b_arr))
        offset = starts - np.append(starts, ends[-1])[b_arr[:-1]][chunk_of]
        offset[chunk_of == 0] += head
        # The message index entries: each chunk's, by channel in order of first appearance
        # (the open chunk's channels first, as it has them), then in message order.
        old = self._index
        if old:
            o_ch = np.concatenate([np.full(len(v), c, dtype=np.int64) for c, v in old.items()])
            o_e = np.array([e for v in old.values() for e in v], dtype=np.int64).reshape(-1, 2)
            g_ch = np.concatenate((o_ch, ch))
            g_chunk = np.concatenate((np.zeros(len(o_ch), dtype=np.int64), chunk_of))
            g_t = np.concatenate((o_e[:, 0], lt))
            g_off = np.concatenate((o_e[:, 1], offset))
        else:
            g_ch, g_chunk, g_t, g_off = ch, chunk_of, lt, offset
        key = g_chunk * 65536 + g_ch
        _u, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        order = np.argsort(first[inverse], kind="stable")
        pairs = np.empty((len(order), 2), dtype=np.uint64)
        pairs[:, 0] = g_t[order]
        pairs[:, 1] = g_off[order]
        blob = pairs.tobytes()
        gkey = key[order]
        gstart = np.flatnonzero(np.r_[True, gkey[1:] != gkey[:-1]])
        gend = np.r_[gstart[1:], len(order)]
        index_parts: list[list[bytes]] = [[] for _ in range(n_done)]
        counts: list[list[tuple[int, int]]] = [[] for _ in range(n_done)]
        still_open: dict[int, list[tuple[int, int]]] = {}  # the open rest's index, as _index
        for k, c, a, b in zip(
            (gkey[gstart] >> 16).tolist(),
            (gkey[gstart] & 0xFFFF).tolist(),
            gstart.tolist(),
            gend.tolist(),
            strict=True,
        ):
            if k < n_done:
                index_parts[k].append(_message_index(c, blob[16 * a : 16 * b]))
                counts[k].append((c, b - a))
            else:
                still_open[c] = list(map(tuple, pairs[a:b].astype(np.int64).tolist()))
        seg_start = b_arr[:-1]
        filled = np.diff(b_arr) > 0  # the open rest may be empty
        t_lo = np.zeros(len(seg_start), dtype=np.int64)
        t_hi = np.zeros(len(seg_start), dtype=np.int64)
        t_lo[filled] = np.minimum.reduceat(lt, seg_start[filled])
        t_hi[filled] = np.maximum.reduceat(lt, seg_start[filled])
        pending = list(records_before)
        p = 0
        cum = np.concatenate(([0], ends))  # record bytes before each message
        raws: dict[int, memoryview] = {}
        packed: dict[int, tuple[bytes, int]] = {}  # chunk -> (compressed, CRC of the raw)
        # Two buffers, batches in turn: a batch is written before the one after next reuses its.
        scratch = [np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.uint8)]
        batches = [
            range(k, min(k + _COMPRESS_BATCH, n_done)) for k in range(0, n_done, _COMPRESS_BATCH)
        ]
        compressing: dict[int, Any] = {}  # batch number -> its compression (a future)

        def start(j: int) -> None:
            """Assemble batch j's chunks in one buffer and start their compression in the
            worker thread, on every core (zstandard releases the GIL; the bytes are
            compress()'s): the next batch is assembled, and this one written, meanwhile."""
            batch = batches[j]
            k = batch[0]
            m_a, m_b = bounds[k], bounds[batch[-1] + 1]
            lead = head if k == 0 else 0
            cuts = [lead + int(cum[bounds[kk]] - cum[m_a]) for kk in batch[1:]]
            total = lead + int(cum[m_b] - cum[m_a])
            if len(scratch[j % 2]) < total:
                scratch[j % 2] = np.empty(total, dtype=np.uint8)
            buf = scratch[j % 2]
            if lead:
                buf[:lead] = np.frombuffer(self._chunk, dtype=np.uint8)
            assemble(hv, pl, m_a, m_b, buf, lead)
            view = buf.data
            edges = [0, *cuts, total]
            for i, kk in enumerate(batch):
                raws[kk] = view[edges[i] : edges[i + 1]]
            segments = np.empty((len(batch), 2), dtype=np.uint64)
            segments[:, 0] = edges[:-1]
            segments[:, 1] = np.diff(edges)
            frames = zstandard.BufferWithSegments(view[:total], segments.tobytes())
            mine = [raws[kk] for kk in batch]
            compressing[j] = worker.submit(self._pack, frames, mine)

        def finish(j: int) -> None:
            done, crcs = compressing.pop(j).result()
            for kk, pk, crc in zip(batches[j], done, crcs, strict=True):
                packed[kk] = (pk, crc)

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-zstd") as worker:
            try:
                for k in range(len(bounds) - 1):
                    a, b = bounds[k], bounds[k + 1]
                    if k < n_done and k % _COMPRESS_BATCH == 0:
                        j = k // _COMPRESS_BATCH
                        if j not in compressing:
                            start(j)
                        if j + 1 < len(batches):
                            start(j + 1)  # assembled while batch j compresses
                        finish(j)
                    while p < len(pending) and pending[p][0] < b:
                        self._write(pending[p][1])
                        p += 1
                    if a == b:
                        continue
                    t_a, t_b = int(t_lo[k]), int(t_hi[k])
                    if k == 0 and head:
                        t_a, t_b = min(t_a, self._t0), max(t_b, self._t1)
                    if k < n_done:
                        index = b"".join(index_parts[k])
                        pk, crc = packed.pop(k)
                        self._write_chunk(raws.pop(k), pk, index, counts[k], t_a, t_b, crc)
                        self._chunk = bytearray()
                        self._index = {}
                        continue
                    # the rest stays open, as add_message leaves it
                    self._t0, self._t1 = t_a, t_b
                    rest = np.empty(int(cum[b] - cum[a]), dtype=np.uint8)
                    assemble(hv, pl, a, b, rest, 0)
                    self._chunk += rest.data
                    self._index = still_open
            finally:
                for fut in compressing.values():
                    fut.cancel()
        while p < len(pending):
            self._write(pending[p][1])
            p += 1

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
        tf_rate_hz: float = DEFAULT_TF_RATE_HZ,
        encoding: str = "json",
    ) -> None:
        if encoding not in ("json", "cdr"):
            raise ValueError(f"log encoding {encoding!r}: expected json or cdr")
        self.path = path
        self.encoding = encoding
        self.tf_period_ns = tf_period_ns(tf_rate_hz)
        self._last_state_ns: int | None = None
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

    def _register(
        self,
        topic: str,
        key: type[Any] | str,
        name: str,
        schema: dict[str, Any] | str,
        message_encoding: str = "json",
    ) -> int:
        sid = self._schemas.get(key)
        if sid is None:
            if isinstance(schema, str):  # a ros2msg definition
                sid = self._writer.register_schema(name, cdr.SCHEMA_ENCODING, schema.encode())
            else:
                sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._schemas[key] = sid
        ch = self._writer.register_channel(
            topic, message_encoding, sid, {"format_version": str(messages.FORMAT_VERSION)}
        )
        self._channels[topic] = ch
        self._seq[topic] = 0
        self.counts[topic] = 0
        return ch

    def _channel(self, topic: str, cls: type[Any]) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            lay = self.layout(cls)
            if lay is not None:
                ch = self._register(
                    topic, cls, lay.schema_name, lay.schema_text, cdr.MESSAGE_ENCODING
                )
            else:
                ch = self._register(
                    topic, cls, f"flowrig.{cls.__name__}", messages.json_schema(cls)
                )
        return ch

    def layout(self, cls: type[Any]) -> cdr.Layout | None:
        """The CDR layout this log encodes ``cls`` with; None where it is JSON."""
        return cdr.LAYOUTS.get(cls) if self.encoding == "cdr" else None

    def encode(self, msg: Any) -> bytes:
        """``msg``'s payload in this log (:meth:`write_encoded` takes it)."""
        lay = self.layout(type(msg))
        return messages.encode(msg) if lay is None else lay.encode_msg(msg)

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
        """Append one message (and, for a state that :meth:`transform_due` says, its ``/tf``
        frame transform).

        ``log_time_ns`` is when it was logged on the run's clock."""
        self.write_encoded(topic, type(msg), self.encode(msg), log_time_ns, publish_time_ns)
        if type(msg) is StateMsg and self.transform_due(log_time_ns):
            self.write_transform(frame_transform_json(msg, log_time_ns), log_time_ns)

    def transform_due(self, log_time_ns: int) -> bool:
        """Whether the state logged at ``log_time_ns`` (states in log order, each asked once)
        gets a ``/tf``: the first in its span of ``tf_period_ns`` (:func:`transforms_due`)."""
        period, last = self.tf_period_ns, self._last_state_ns
        self._last_state_ns = log_time_ns
        if period == 0:
            return False
        return last is None or log_time_ns // period != last // period

    def write_encoded(
        self,
        topic: str,
        cls: type[Any],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append a message already encoded by :meth:`encode` (no ``/tf``)."""
        self._add(self._channel(topic, cls), topic, data, log_time_ns, publish_time_ns)

    def write_batch(
        self,
        kinds: Sequence[tuple[str, type[Any] | None]],
        kind_of: Any,
        datas: Sequence[bytes] | Payloads,
        log_times_ns: Any,
    ) -> None:
        """Append many encoded messages at once, as :meth:`write_encoded` (and
        :meth:`write_transform`) of each in turn would: the same file. Message i is of
        ``kinds[kind_of[i]]``, a (topic, message class) pair, the class None for ``/tf``."""
        n = len(datas)
        kind_of = np.asarray(kind_of, dtype=np.int64)
        if n == 0:
            return
        if kind_of.shape != (n,) or len(log_times_ns) != n:
            raise ValueError("write_batch: one kind and one log time per message")
        channel_ids = np.zeros(n, dtype=np.uint16)
        sequences = np.zeros(n, dtype=np.uint32)
        firsts: list[tuple[int, int]] = []  # (first position, kind) of unregistered topics
        for k, (topic, _cls) in enumerate(kinds):
            where = np.flatnonzero(kind_of == k)
            if where.size == 0:
                continue
            if topic not in self._channels:
                firsts.append((int(where[0]), k))
            seq0 = self._seq.get(topic, 0)
            sequences[where] = (seq0 + np.arange(1, where.size + 1)) & 0xFFFFFFFF
        records: list[tuple[int, bytes]] = []
        for pos, k in sorted(firsts):
            topic, cls = kinds[k]
            # registered now, its records written in their place among the chunks
            self._writer.hold()
            try:
                if cls is None:
                    self._register(TF_TOPIC, TF_SCHEMA_NAME, TF_SCHEMA_NAME, FRAME_TRANSFORM_SCHEMA)
                else:
                    self._channel(topic, cls)
            finally:
                records.append((pos, self._writer.release()))
        for k, (topic, _cls) in enumerate(kinds):
            where = kind_of == k
            count = int(where.sum())
            if count:
                channel_ids[where] = self._channels[topic]
                self._seq[topic] += count
                self.counts[topic] += count
        self._writer.add_messages(channel_ids, sequences, log_times_ns, datas, records)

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
