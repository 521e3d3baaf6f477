"""Whole topics of a flowrig log at once, as columns: the reader of the re-run and the report.

Where every chunk of a log has its message indexes, the payloads of a topic are cut out of the
decompressed chunks by those indexes and decoded a batch at a time, as one JSON array, by a
msgspec decoder of typed records (the fields the caller needs, the others skipped). A CDR
channel (``log.encoding = "cdr"``, rig.cdr) is decoded to numpy columns instead
(:meth:`_Topic.column`); its records, named tuples of the fields the caller's decoder names
(what that decoder gives, with NaN where JSON has null), are built only if read. A log this
reader does not take (truncated, no indexes) gets None, and the caller reads it message by
message (:func:`rig.logio.iter_messages`).

Moved here from rig/replay.py, so that ``rig report`` reads columns without importing the
re-run's runtime, devices and simulator.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import repeat
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.cdr import layout_for_schema, numba_kernels
from rig.logio import (
    _CHUNK,
    _MAGIC,
    _MSG,
    _OP_SCHEMA,
    LogError,
    _channel_record,
    _decompress_many,
    _records,
    _schema_record,
    _string,
    _Unsupported,
)

if TYPE_CHECKING:
    from rig.cdr import Layout

_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_INDEX = 0x04, 0x05, 0x06, 0x07
_OP_DATA_END, _OP_FOOTER = 0x0F, 0x02
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")
_ENTRY = struct.Struct("<QQ")
_MSG_DATA = 9 + _MSG.size  # a message record's payload starts here


def _plan(path: Path) -> _Plan | None:
    """The data section's chunks, each with its message indexes ((channel, start, end) of
    the entries) and whether they can be trusted: the chunk has some and a record other than
    a message index follows them (the writer finished that chunk's indexes). None when the log
    has what this reader leaves to iter_messages (no magic, messages outside chunks, an index
    naming a channel not declared at the top level, a channel whose payloads are neither JSON
    nor CDR of a rig.cdr layout). With the plan: the CDR channels' layouts, by channel id."""
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    buf = path.read_bytes()
    if not buf.startswith(_MAGIC):
        return None
    channels: dict[int, str] = {}
    schemas: dict[int, tuple[str, str, bytes]] = {}
    layouts: dict[int, Layout] = {}
    chunks: list[tuple[int, int, list[tuple[int, int, int]], bool]] = []
    current: tuple[int, int, list[tuple[int, int, int]]] | None = None

    def close(trusted: bool) -> None:
        nonlocal current
        if current is not None:
            a, b, idx = current
            chunks.append((a, b, idx, trusted and bool(idx)))
            current = None

    for op, a, b in _records(buf, len(_MAGIC), len(buf)):
        if op == _OP_INDEX and current is not None:
            (cid,) = _U16.unpack_from(buf, a)
            (n,) = _U32.unpack_from(buf, a + 2)
            if a + 6 + n > b:
                return None
            current[2].append((cid, a + 6, a + 6 + n))
            continue
        close(True)
        if op == _OP_CHUNK:
            current = (a, b, [])
        elif op == _OP_SCHEMA:
            sid, schema = _schema_record(buf, a)
            schemas[sid] = schema
        elif op == _OP_CHANNEL:
            cid, sid, topic, encoding = _channel_record(buf, a)
            if encoding == "cdr":
                lay = layout_for_schema(schemas.get(sid))
                if lay is None:
                    return None  # iter_messages says what it is
                layouts[cid] = lay
            elif encoding != "json":
                return None
            channels[cid] = topic
        elif op == _OP_MESSAGE:
            return None
        elif op in (_OP_DATA_END, _OP_FOOTER):
            break  # the summary section repeats channels; the data section is complete
    close(False)  # the file ends after this chunk's indexes: they may be incomplete
    for _a, _b, idx, trusted in chunks:
        if trusted and any(cid not in channels for cid, _ia, _ib in idx):
            return None
    return buf, channels, chunks, layouts


def tuples_of(rows: Any) -> list[tuple[Any, ...]]:
    """An (n, k) array as n tuples of Python values (what a JSON decoder gives a tuple field)."""
    return list(zip(*rows.T.tolist(), strict=True))


def _fields_of(decoder: Any, lay: Layout) -> tuple[str, ...]:
    """The fields a topic's decoder keeps (those of its msgspec Decoder's ``list[Struct]``),
    to build a CDR topic's records of; every field of the layout for any other decoder."""
    tp = getattr(getattr(decoder, "__self__", None), "type", None)
    args: tuple[Any, ...] = getattr(tp, "__args__", ())
    fields = getattr(args[0], "__struct_fields__", None) if len(args) == 1 else None
    if fields is None or not set(fields) <= set(lay.order):
        return lay.order
    return tuple(fields)


def python_values(column: Any) -> list[Any]:
    """A column (:meth:`_Topic.column`) as Python values: a list as it is, an (n, k) array as
    n tuples, an (n,) array as n values."""
    if isinstance(column, list):
        return column
    if column.ndim == 2:
        return tuples_of(column)
    out: list[Any] = column.tolist()
    return out


def _rows_of(cols: dict[str, Any], fields: tuple[str, ...]) -> list[Any]:
    """Named tuples of ``fields`` of a CDR topic's columns (tuples for the array fields)."""
    row = _row_class(fields)
    lists = [python_values(cols[name]) for name in fields]
    # tuple.__new__ of each, in C (namedtuple's _make is Python: 2 us a row here)
    return list(map(tuple.__new__, repeat(row), zip(*lists, strict=True)))


def _joined_columns(lay: Layout, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The columns of a CDR topic's batches, joined."""
    import numpy as np

    if len(parts) == 1:
        return parts[0]
    if not parts:
        return lay.decode_columns(np.zeros(0, dtype=np.uint8), [], [])
    out: dict[str, Any] = {}
    for name, first in parts[0].items():
        if isinstance(first, list):
            out[name] = [x for p in parts for x in p[name]]
        else:
            out[name] = np.concatenate([p[name] for p in parts])
    return out


_ROWS: dict[tuple[str, ...], Any] = {}


def _row_class(fields: tuple[str, ...]) -> Any:
    cls = _ROWS.get(fields)
    if cls is None:
        from collections import namedtuple

        cls = _ROWS[fields] = namedtuple("CdrRow", fields)
    return cls


@dataclass(slots=True)
class _Topic:
    """One topic's messages in file order: the tick each belongs to (the last IMU message
    before it; -1 before the first), log times, places in the file (int64 arrays that order
    the messages of all topics: chunk number << 40 plus offset in the chunk) and decoded
    records (none for a topic only located)."""

    tick: Any
    t_ns: Any
    recs: Any
    """A list of records; for a CDR topic a :class:`_LazyRows` of :attr:`cols`."""
    key: Any
    cols: dict[str, Any] | None = None
    """A CDR topic's fields as columns (rig.cdr.Layout.decode_columns); None for JSON."""

    def __len__(self) -> int:
        return len(self.key)

    def column(self, name: str) -> Any:
        """Field ``name`` of every message: an array (n values, or n rows of a tuple's) of a
        CDR topic, the records' values (a list) of a JSON one; a list of str for a string."""
        if self.cols is not None:
            return self.cols[name]
        return [getattr(r, name) for r in self.recs]

    def tuples(self, name: str) -> list[Any]:
        """Field ``name`` of every message as a list of tuples (of a tuple field)."""
        if self.cols is not None:
            return tuples_of(self.cols[name])
        return [getattr(r, name) for r in self.recs]


class _LazyRows:
    """The records of a CDR topic, named tuples of ``fields`` built from its columns when first
    read: readers that take the columns (:meth:`_Topic.column`) never build them."""

    def __init__(self, cols: dict[str, Any], fields: tuple[str, ...], n: int) -> None:
        self._cols, self._fields, self._n = cols, fields, n
        self._rows: list[Any] | None = None

    def _built(self) -> list[Any]:
        if self._rows is None:
            self._rows = _rows_of(self._cols, self._fields)
        return self._rows

    def __len__(self) -> int:
        return self._n

    def __bool__(self) -> bool:
        return self._n > 0

    def __getitem__(self, i: Any) -> Any:
        return self._built()[i]

    def __iter__(self) -> Any:
        return iter(self._built())


# Decompressed chunk bytes decoded together: one JSON-array decode per channel and batch.
_BATCH_BYTES = 8 << 20


_Plan = tuple[
    bytes,
    dict[int, str],
    list[tuple[int, int, list[tuple[int, int, int]], bool]],
    dict[int, "Layout"],
]


class _Batch:
    """Chunks decoded together (about _BATCH_BYTES of them, decompressed): their compressed
    frames (compression, data, uncompressed size), numbers in the file, and per topic the
    message index entries of each (its position in the batch, the entries)."""

    def __init__(self, topics: tuple[str, ...]) -> None:
        self.frames: list[tuple[str, Any, int]] = []
        self.chunks: list[int] = []
        self.index: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
        self.held = 0


def _column_plan(path: Path) -> _Plan | None:
    """The log's plan (:func:`_plan`) if every chunk has trusted message indexes, else None."""
    try:
        plan = _plan(path)
    except _Unsupported:
        return None
    if plan is None or not plan[2] or not all(trusted for _a, _b, _i, trusted in plan[2]):
        return None
    return plan


def _join_py(data: Any, view: memoryview, starts: Any, ends: Any) -> bytes:
    payloads = map(view.__getitem__, map(slice, starts.tolist(), ends.tolist()))
    return b"[" + b",".join(payloads) + b"]"


def _joiner() -> Callable[[Any, memoryview, Any, Any], Any]:
    """The JSON array of payloads ``data[starts[i]:ends[i]]``: numba's copy (rig.chunkjit),
    or Python's bytes.join, the same bytes. On a 60 s log's IMU, probe and ESC payloads the
    copies took 0.03 s against 0.07-0.14 s for the joins."""
    try:
        from rig.chunkjit import json_array
    except ImportError:  # no numba
        return _join_py
    return lambda data, _view, starts, ends: json_array(data, starts, ends)


def read_columns(
    path: Path,
    topics: tuple[str, ...],
    decoders: dict[str, Callable[[Any], Any]],
    plan: _Plan | None = None,
    *,
    compiled: bool = False,
    located: tuple[str, ...] = (),
) -> dict[str, _Topic] | None:
    """``topics`` of a log whose every chunk has trusted message indexes (of ``plan``, read
    from the file when not given); None for any other log (or an index that points outside
    its chunk). ``decoders[topic]`` decodes a JSON array of the topic's payloads into a list
    (a msgspec decoder of typed records). A topic's ticks are positions among the "imu"
    messages: all -1 when "imu" is not among ``topics``. ``compiled``: gather the payloads
    with numba (rig.chunkjit, where installed), for callers that have loaded it anyway (the
    re-run): importing it would lengthen a report's start more than it saves. The topics of
    ``located`` (among ``topics``) are found, not decoded: their records are empty, and they
    need no decoder."""
    import numpy as np

    if plan is None:
        plan = _column_plan(path)
        if plan is None:
            return None
    buf, channels, chunks, layouts = plan
    decode = decoders
    cdr_of = {channels[cid]: lay for cid, lay in layouts.items() if channels[cid] in topics}
    want = {cid: t for cid, t in channels.items() if t in topics}
    keys: dict[str, list[Any]] = {t: [] for t in topics}
    stamps: dict[str, list[Any]] = {t: [] for t in topics}
    recs: dict[str, list[Any]] = {t: [] for t in topics}
    parts: dict[str, list[dict[str, Any]]] = {t: [] for t in topics}  # CDR columns, by batch
    lengths = np.arange(1, 9)

    def decode_batch(batch: _Batch, raws: list[Any]) -> bool:
        big = b"".join(raws)
        sizes = np.array([len(x) for x in raws], dtype=np.int64)
        bases = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        data = np.frombuffer(big, dtype=np.uint8)  # read-only, as the kernels take it
        view = memoryview(big)
        for topic, items in batch.index.items():
            if not items:
                continue
            where = [c for c, _ix in items]
            counts = [len(ix) // 16 for _c, ix in items]
            entry = np.frombuffer(b"".join(ix for _c, ix in items), dtype="<u8").reshape(-1, 2)
            offsets = entry[:, 1].astype(np.int64)
            base = np.repeat(bases[where], counts)
            limit = base + np.repeat(sizes[where], counts)
            start = base + offsets
            if bool((offsets < 0).any()) or bool((start + _MSG_DATA > limit).any()):
                return False
            # each message record's length (its 8 bytes after the opcode; inside, as checked)
            if kernels is not None:
                words = kernels.rows(data, start + 1, 8)
            else:
                words = data[start[:, None] + lengths]
            size = words.view("<u8")[:, 0].astype(np.int64)
            end = start + 9 + size
            if bool((size < _MSG.size).any()) or bool((end > limit).any()):
                return False
            if topic in located:
                pass
            elif topic in cdr_of:
                parts[topic].append(
                    cdr_of[topic].decode_columns(data, start + _MSG_DATA, end, fast=compiled)
                )
            else:
                recs[topic].extend(decode[topic](join(data, view, start + _MSG_DATA, end)))
            chunk_no = np.repeat(np.array(batch.chunks, dtype=np.int64)[where], counts)
            keys[topic].append((chunk_no << 40) + offsets)
            stamps[topic].append(entry[:, 0].astype(np.int64))
        return True

    join = _joiner() if compiled else _join_py
    kernels = numba_kernels() if compiled else None
    whole = memoryview(buf)  # (slices of it copy nothing)
    batches = [_Batch(topics)]
    for ci, (a, b, indexes, _trusted) in enumerate(chunks):
        _start, _end, usize, _crc = _CHUNK.unpack_from(buf, a)
        kind, off = _string(buf, a + _CHUNK.size)
        (rlen,) = _U64.unpack_from(buf, off)
        off += 8
        if off + rlen > b:
            return None
        mine = [(want[cid], ia, ib) for cid, ia, ib in indexes if cid in want and ib > ia]
        if not mine:
            continue
        if batches[-1].held >= _BATCH_BYTES:
            batches.append(_Batch(topics))
        batch = batches[-1]
        pos = len(batch.frames)
        batch.frames.append((kind, whole[off : off + rlen], usize))
        batch.chunks.append(ci)
        for topic, ia, ib in mine:
            if (ib - ia) % 16:
                return None
            batch.index[topic].append((pos, buf[ia:ib]))
        batch.held += usize
    # Each batch decoded while the next one is decompressed (zstandard releases the GIL).
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-unzstd") as worker:
        coming = worker.submit(_decompress_many, batches[0].frames)
        for i, batch in enumerate(batches):
            raws = coming.result()
            if i + 1 < len(batches):
                coming = worker.submit(_decompress_many, batches[i + 1].frames)
            if batch.frames and not decode_batch(batch, raws):
                coming.cancel()
                return None
    # per topic: keys, times, records, CDR columns
    ordered: dict[str, tuple[Any, Any, Any, dict[str, Any] | None]] = {}
    for t in topics:
        k = np.concatenate(keys[t]) if keys[t] else np.zeros(0, dtype=np.int64)
        ts = np.concatenate(stamps[t]) if stamps[t] else np.zeros(0, dtype=np.int64)
        r: Any = recs[t]
        cols = _joined_columns(cdr_of[t], parts[t]) if t in cdr_of and t not in located else None
        if k.size > 1 and not bool(np.all(k[1:] > k[:-1])):
            o = np.argsort(k, kind="stable")
            k, ts = k[o], ts[o]
            if r:
                r = [r[i] for i in o.tolist()]
            if cols is not None:
                at = o.tolist()
                cols = {
                    n: [v[i] for i in at] if isinstance(v, list) else v[o] for n, v in cols.items()
                }
        if cols is not None:
            r = _LazyRows(cols, _fields_of(decode.get(t), cdr_of[t]), len(k))
        ordered[t] = (k, ts, r, cols)
    imu_keys = ordered["imu"][0] if "imu" in ordered else np.zeros(0, dtype=np.int64)
    return {
        t: _Topic(np.searchsorted(imu_keys, k, side="right") - 1, ts, r, k, c)
        for t, (k, ts, r, c) in ordered.items()
    }
