"""Reading flowrig MCAP logs, also truncated ones.

A log whose writer was killed lacks its summary and its last (open) chunk; the seeking reader
then fails, while a non-seeking pass over the file still yields every complete chunk.

Reading messages is the hot path of reports and re-runs, and the mcap package's reader spends
about 25 µs per message in generic record objects. :func:`iter_messages` therefore parses the
data section itself (the MCAP spec's Chunk, Channel and Message records; zstd, lz4 or no
compression), skips unwanted channels before decoding anything, decodes payloads with msgspec,
and stops cleanly at a truncated record. The mcap reader stays the reference (tests compare
the two) and the fallback for anything this parser does not handle.

Payloads are JSON, or CDR on the channels a ``log.encoding = "cdr"`` run wrote (rig.cdr): a
CDR payload is decoded to what the JSON payload of the same message decodes to (lists for
tuples, None for a non-finite float), so that every reader takes both kinds of log.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgspec
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from drivers.errors import RigError


class LogError(RigError):
    """A log cannot be read."""


@dataclass(frozen=True, slots=True)
class LoggedMessage:
    topic: str
    log_time_ns: int
    sequence: int
    data: dict[str, Any]


def iter_messages(
    path: str | Path,
    topics: list[str] | None = None,
    *,
    start_ns: int | None = None,
    skip: tuple[str, ...] = (),
) -> Iterator[LoggedMessage]:
    """Every message of the log (of ``topics``, if given; none whose topic starts with one of
    ``skip``) in file order, decoded from JSON (or CDR, as if from JSON). With ``start_ns``,
    from the first of them logged at or after it on (what comes before is not decoded)."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such log file")
    try:
        yield from _fast_iter(p, topics, start_ns, skip)
    except _Unsupported:
        yield from _from_start(_iter(p, topics, seeking=is_complete(p)), start_ns, skip)


def _from_start(
    it: Iterator[LoggedMessage], start_ns: int | None, skip: tuple[str, ...]
) -> Iterator[LoggedMessage]:
    """:func:`iter_messages`'s ``start_ns`` and ``skip`` over any reader's messages."""
    start = -1 if start_ns is None else start_ns  # -1: started
    for m in it:
        if skip and m.topic.startswith(skip):
            continue
        if start >= 0:
            if m.log_time_ns < start:
                continue
            start = -1
        yield m


def iter_messages_reference(
    path: str | Path, topics: list[str] | None = None
) -> Iterator[LoggedMessage]:
    """The same through the mcap package's readers (the reference for tests)."""
    p = Path(path)
    yield from _iter(p, topics, seeking=is_complete(p))


class _Unsupported(Exception):
    pass


_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA = 0x03
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = 0x04, 0x05, 0x06, 0x0F, 0x02
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")


def _string(buf: bytes | memoryview, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    off += 4
    return bytes(buf[off : off + n]).decode(), off + n


def _records(buf: bytes | memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, content start, content end) of each complete record in buf[start:end]."""
    off = start
    size = _REC.size
    while off + size <= end:
        op, n = _REC.unpack_from(buf, off)
        body = off + size
        if body + n > end:
            return  # truncated: the writer died inside this record
        yield op, body, body + n
        off = body + n


def payload_decoder(
    topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None
) -> Any:
    """The function that decodes a channel's payloads to a JSON value; LogError naming the
    channel for an encoding flowrig did not write. ``schema``: (name, encoding, data)."""
    if message_encoding == "json":
        return msgspec.json.decode
    if message_encoding == "cdr":
        from rig.cdr import CdrError, layout_for_schema

        lay = layout_for_schema(schema)
        if lay is None:
            name = "no schema" if schema is None else f"schema {schema[0]!r} ({schema[1]})"
            raise LogError(
                f"channel {topic!r}: CDR with {name}, not a layout this flowrig writes"
                " (rig.cdr); read it with a ROS 2 decoder (mcap-ros2-support)"
            )

        def decode(payload: Any) -> Any:
            try:
                return lay.json_like(payload)
            except CdrError as err:
                raise LogError(f"channel {topic!r}: {err}") from err

        return decode
    raise LogError(
        f"channel {topic!r}: message encoding {message_encoding!r} (flowrig writes json or cdr)"
    )


def _channel_record(view: bytes | memoryview, a: int) -> tuple[int, int, str, str]:
    """(id, schema id, topic, message encoding) of a Channel record's content at ``a``."""
    cid, sid = struct.unpack_from("<HH", view, a)
    topic, off = _string(view, a + 4)
    encoding, _ = _string(view, off)
    return cid, sid, topic, encoding


def _schema_record(view: bytes | memoryview, a: int) -> tuple[int, tuple[str, str, bytes]]:
    """(id, (name, encoding, data)) of a Schema record's content at ``a``."""
    (sid,) = struct.unpack_from("<H", view, a)
    name, off = _string(view, a + 2)
    encoding, off = _string(view, off)
    (n,) = struct.unpack_from("<I", view, off)
    return sid, (name, encoding, bytes(view[off + 4 : off + 4 + n]))


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame

        out: bytes = lz4.frame.decompress(data)
        return out
    raise _Unsupported(kind)


def _decompress_many(frames: list[tuple[str, Any, int]]) -> list[Any]:
    """The chunks ``frames`` ((compression, data, uncompressed size) each) decompressed:
    zstd ones together on every core (zstandard releases the GIL), the same bytes as
    :func:`_decompress` of each."""
    if len(frames) < 2 or any(kind != "zstd" for kind, _d, _n in frames):
        return [_decompress(kind, data, size) for kind, data, size in frames]
    import zstandard

    sizes = struct.pack(f"<{len(frames)}Q", *(size for _k, _d, size in frames))
    # threads=-1 ran on one core here (zstandard 0.26); a count of them uses them all
    got = zstandard.ZstdDecompressor().multi_decompress_to_buffer(
        [data for _k, data, _n in frames], decompressed_sizes=sizes, threads=os.cpu_count() or 1
    )
    return [got[i] for i in range(len(got))]


def _fast_iter(
    p: Path, topics: list[str] | None, start_ns: int | None = None, skip: tuple[str, ...] = ()
) -> Iterator[LoggedMessage]:
    with p.open("rb") as fh:
        if fh.read(len(_MAGIC)) != _MAGIC:
            raise LogError(f"{p}: not an MCAP file")
        yield from _parse(_file_records(fh), topics, start_ns, skip)


def _file_records(fh: BinaryIO) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of each complete record from ``fh`` on, read a record at a time: a
    reader holds a chunk, not the whole log (an hour of it is about 2 GB). Stops at a record
    cut short, as :func:`_records`, and at the file's length when it was opened."""
    size = os.fstat(fh.fileno()).st_size
    pos = fh.tell()
    head = _REC.size
    while pos + head <= size:
        top = fh.read(head)
        if len(top) < head:
            return  # the file shrank under us
        op, n = _REC.unpack(top)
        pos += head
        if pos + n > size:
            return  # truncated: the writer died inside this record
        body = fh.read(n)
        if len(body) < n:
            return  # the file shrank under us
        pos += n
        yield op, body


def _parse(
    records: Iterator[tuple[int, bytes]],
    topics: list[str] | None,
    start_ns: int | None,
    skip: tuple[str, ...],
) -> Iterator[LoggedMessage]:
    want = None if topics is None else set(topics)
    # id -> (topic, its payloads' decoder); None: not wanted
    channels: dict[int, tuple[str, Any] | None] = {}
    schemas: dict[int, tuple[str, str, bytes]] = {}
    start = -1 if start_ns is None else start_ns  # -1: started

    def handle(view: bytes | memoryview, op: int, a: int, b: int) -> Iterator[LoggedMessage]:
        nonlocal start
        if op == _OP_CHANNEL:
            cid, sid, name, encoding = _channel_record(view, a)
            wanted = (want is None or name in want) and not (skip and name.startswith(skip))
            channels[cid] = (
                (name, payload_decoder(name, encoding, schemas.get(sid))) if wanted else None
            )
        elif op == _OP_SCHEMA:
            sid, schema = _schema_record(view, a)
            schemas[sid] = schema
        elif op == _OP_MESSAGE:
            cid, seq, log_time, _pub = _MSG.unpack_from(view, a)
            ch = channels.get(cid)
            if ch is not None:
                if start >= 0:
                    if log_time < start:
                        return
                    start = -1
                yield LoggedMessage(ch[0], log_time, seq, ch[1](view[a + _MSG.size : b]))

    for op, body in records:
        if op == _OP_CHUNK:
            _start, _end, usize, _crc = _CHUNK.unpack_from(body, 0)
            kind, off = _string(body, _CHUNK.size)
            (rlen,) = struct.unpack_from("<Q", body, off)
            off += 8
            if off + rlen > len(body):
                return
            inner = _decompress(kind, body[off : off + rlen], usize)
            for op2, a2, b2 in _records(inner, 0, len(inner)):
                yield from handle(inner, op2, a2, b2)
        elif op in (_OP_DATA_END, _OP_FOOTER):
            return  # the summary section repeats channels; the data section is complete
        else:
            yield from handle(body, op, 0, len(body))


def is_complete(path: str | Path) -> bool:
    """True when the log has its footer and summary (the writer finished it)."""
    try:
        with Path(path).open("rb") as fh:
            return make_reader(fh).get_summary() is not None
    except (McapError, EOFError, ValueError, AssertionError, KeyError, OSError, struct.error):
        return False


def _iter(p: Path, topics: list[str] | None, *, seeking: bool) -> Iterator[LoggedMessage]:
    with p.open("rb") as fh:
        reader: Any = make_reader(fh) if seeking else NonSeekingReader(fh, record_size_limit=None)
        it = reader.iter_messages(topics=topics, log_time_order=False)
        if not seeking:
            it = _until_truncation(it)
        decoders: dict[int, Any] = {}
        for schema, channel, message in it:
            dec = decoders.get(channel.id)
            if dec is None:
                if channel.message_encoding == "json":
                    dec = json.loads
                else:
                    dec = payload_decoder(
                        channel.topic,
                        channel.message_encoding,
                        None if schema is None else (schema.name, schema.encoding, schema.data),
                    )
                decoders[channel.id] = dec
            yield LoggedMessage(
                topic=channel.topic,
                log_time_ns=message.log_time,
                sequence=message.sequence,
                data=dec(message.data),
            )


_OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET = 0x0C, 0x0D, 0x0E
_FOOTER = struct.Struct("<BQQQI")  # opcode, length 20, summary start, summary offset start, crc
_SUMMARY_OFFSET = struct.Struct("<BQQ")  # group opcode, group start, group length
_U64PAIR = struct.Struct("<QQ")


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a (complete) log.

    Located from the footer through the summary offsets and metadata indexes, a few small
    reads whatever the log's length (mcap's reader loads every chunk index of the summary
    first: about 5 s for an hour of log here); any log this does not cover goes through mcap.
    """
    p = Path(path)
    try:
        fast = _metadata_by_index(p)
    except (OSError, struct.error, UnicodeDecodeError, ValueError):
        fast = None
    if fast is not None:
        return fast
    with p.open("rb") as fh:
        reader = make_reader(fh)
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}


def _metadata_by_index(path: Path) -> dict[str, dict[str, str]] | None:
    with path.open("rb") as fh:
        size = fh.seek(0, os.SEEK_END)
        tail_len = _FOOTER.size + len(_MAGIC)
        if size < len(_MAGIC) + tail_len:
            return None
        fh.seek(size - tail_len)
        tail = fh.read(tail_len)
        if tail[_FOOTER.size :] != _MAGIC:
            return None
        op, n, summary_start, offsets_start, _crc = _FOOTER.unpack_from(tail)
        footer_at = size - tail_len
        if op != _OP_FOOTER or n != 20 or not 0 < offsets_start <= footer_at:
            return None
        # The summary offset section names where the metadata index group starts.
        fh.seek(offsets_start)
        offsets = fh.read(footer_at - offsets_start)
        group: tuple[int, int] | None = None
        for rop, a, _b in _records(offsets, 0, len(offsets)):
            if rop == _OP_SUMMARY_OFFSET:
                gop, start, length = _SUMMARY_OFFSET.unpack_from(offsets, a)
                if gop == _OP_METADATA_INDEX:
                    group = (start, length)
        if group is None or not summary_start <= group[0] <= group[0] + group[1] <= footer_at:
            return None
        fh.seek(group[0])
        index = fh.read(group[1])
        out: dict[str, dict[str, str]] = {}
        for rop, a, _b in _records(index, 0, len(index)):
            if rop != _OP_METADATA_INDEX:
                continue
            at, length = _U64PAIR.unpack_from(index, a)
            if not 0 < at < at + length <= footer_at:
                return None
            fh.seek(at)
            record = fh.read(length)
            recs = list(_records(record, 0, len(record)))
            if len(recs) != 1 or recs[0][0] != _OP_METADATA:
                return None
            name, off = _string(record, recs[0][1])
            (map_len,) = struct.unpack_from("<I", record, off)
            off += 4
            end = off + map_len
            if end > recs[0][2]:
                return None
            entries: dict[str, str] = {}
            while off < end:
                k, off = _string(record, off)
                v, off = _string(record, off)
                entries[k] = v
            if off != end:
                return None
            out[name] = entries
        return out


def _until_truncation(it: Iterator[Any]) -> Iterator[Any]:
    """Yield from a non-seeking reader until the file ends mid-record."""
    try:
        yield from it
    except (McapError, EOFError, ValueError, AssertionError, KeyError, struct.error):
        return
