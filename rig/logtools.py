"""Inspect and salvage MCAP logs: ``rig log info`` and ``rig log recover``.

Both read the file once, front to back, as a stream of records, so they work on a log whose
writer was killed (no summary, the last chunk cut short) as well as on a finished one. A chunk
that is complete but damaged (bad CRC, undecodable) is skipped and counted; reading stops at
the first record that runs past the end of the file.

:func:`recover` writes what could be read (header, schemas, channels, every message of every
complete chunk, metadata and attachments) into a new, finished MCAP file that any reader
opens, with the original log and publish times and sequence numbers.
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import os
import statistics
import struct
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from rig.logio import LogError

GAP_FACTOR = 5.0
"""A time gap is a pause longer than this many times the channel's typical period."""
MIN_MESSAGES_FOR_GAPS = 20
IRREGULAR_TOPICS = frozenset({"events", "calibration"})
"""Channels written on occasion, not periodically: no time-gap analysis."""
MAX_LISTED_GAPS = 5
_RECORD_LIMIT = 1 << 30  # a length past this is garbage, not a record
_BATCHED = True  # log_info takes a chunk of messages whole (tests compare it with False)
_FOLD = 1 << 16  # sequences counted together (add_many)


@dataclass
class _Scan:
    """What one pass over a file found besides its records."""

    header: Header | None = None
    complete: bool = False
    truncation: str = ""
    chunks: int = 0
    bad_chunks: int = 0
    good_bytes: int = 0
    size: int = 0


class _Messages(dict[int, tuple[list[int], list[int]]]):
    """A chunk's messages, by channel id: their sequence numbers and log times, in order."""


_MSG_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time
_REC_HEAD = struct.Struct("<BQ")  # opcode, length
_MSG_FIXED = 22  # channel id, sequence, log time, publish time


def _chunk_messages(chunk: Chunk) -> _Messages | None:
    """The messages of a chunk without a record object each, for ``rig log info``; None for
    a chunk that holds other records (schemas, channels) or does not parse cleanly, which then
    goes through the mcap reader as before. Decompression and the CRC check are mcap's, and
    raise as they do there."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size)
    out = _Messages()
    off = 0
    while off < size:
        if off + 9 > size:
            return None
        op, length = _REC_HEAD.unpack_from(data, off)
        body = off + 9
        off = body + length
        if off > size:
            return None
        if op == Opcode.MESSAGE:
            if length < _MSG_FIXED:
                return None
            cid, seq, log_time = _MSG_HEAD.unpack_from(data, body)
            got = out.get(cid)
            if got is None:
                got = out[cid] = ([], [])
            got[0].append(seq)
            got[1].append(log_time)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            return None
    return out


def _stream(path: Path, scan: _Scan, *, messages: bool = False) -> Iterator[Any]:
    """Yield Schema, Channel, Message, Metadata and Attachment records in file order, the
    contents of chunks included; record in ``scan`` how the pass went. With ``messages``, a
    chunk of messages only comes as one :class:`_Messages` instead of a Message each."""
    scan.size = path.stat().st_size
    with path.open("rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=_RECORD_LIMIT)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                scan.complete = True
                break
            except Exception as err:  # the file ends mid-record, or is not MCAP at all
                if scan.header is None:
                    raise LogError(f"{path}: not an MCAP file ({_describe(err)})") from err
                scan.truncation = _describe(err)
                break
            if isinstance(rec, Header):
                scan.header = rec
            elif isinstance(rec, Chunk):
                try:
                    batch = _chunk_messages(rec) if messages else None
                    inner = [batch] if batch is not None else breakup_chunk(rec, validate_crc=True)
                except Exception:
                    scan.bad_chunks += 1
                else:
                    scan.chunks += 1
                    yield from inner
            elif isinstance(rec, Schema | Channel | Message | Metadata | Attachment):
                yield rec
            elif isinstance(rec, Footer | DataEnd):
                pass
            scan.good_bytes = fh.tell()
    if scan.complete:
        scan.good_bytes = scan.size


def _describe(err: BaseException) -> str:
    text = str(err)
    name = type(err).__name__
    if name == "EndOfFile":
        return "the file ends inside a record"
    return f"{name}: {text}" if text else name


def _open_log(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such log file", hint="give the path of an .mcap file")
    return p


@dataclass
class _ChannelStats:
    topic: str
    schema: str
    message_encoding: str
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    last_seq: int | None = None
    sequence_gaps: int = 0
    missing_sequences: int = 0
    times: array[int] = field(default_factory=lambda: array("q"))
    _pending: array[int] = field(default_factory=lambda: array("q"))  # sequences not yet folded

    def add(self, msg: Message) -> None:
        self._fold()  # the sequences before it first
        self.messages += 1
        t = msg.log_time
        self.first_ns = t if self.first_ns is None else min(self.first_ns, t)
        self.last_ns = t if self.last_ns is None else max(self.last_ns, t)
        self.times.append(t)
        seq = msg.sequence
        if self.last_seq is not None and seq != 0:
            step = (seq - self.last_seq) & 0xFFFFFFFF
            if step != 1:
                self.sequence_gaps += 1
                if 1 < step < 0x80000000:
                    self.missing_sequences += step - 1
        self.last_seq = seq

    def add_many(self, seqs: list[int], times: list[int]) -> None:
        """:meth:`add` of each of these messages in turn (their sequences and log times); the
        sequence gaps are counted a fold of many chunks at a time (:meth:`_fold`)."""
        if not seqs:
            return
        self.messages += len(seqs)
        lo, hi = min(times), max(times)
        self.first_ns = lo if self.first_ns is None else min(self.first_ns, lo)
        self.last_ns = hi if self.last_ns is None else max(self.last_ns, hi)
        self.times.extend(times)
        self._pending.extend(seqs)
        if len(self._pending) >= _FOLD:
            self._fold()

    def _fold(self) -> None:
        """Count the sequence gaps of the pending sequences, as :meth:`add` does one by one."""
        if not self._pending:
            return
        s = np.frombuffer(self._pending, dtype=np.int64)
        prev = np.empty_like(s)
        prev[1:] = s[:-1]
        prev[0] = self.last_seq if self.last_seq is not None else 0
        counted = s != 0  # a zero sequence is a writer that does not number its messages
        if self.last_seq is None:
            counted[0] = False
        step = (s - prev) & 0xFFFFFFFF
        self.sequence_gaps += int((counted & (step != 1)).sum())
        skipped = counted & (step > 1) & (step < 0x80000000)
        self.missing_sequences += int((step[skipped] - 1).sum())
        self.last_seq = int(s[-1])
        self._pending = array("q")

    def summary(self) -> dict[str, Any]:
        self._fold()
        out: dict[str, Any] = {
            "topic": self.topic,
            "schema": self.schema,
            "message_encoding": self.message_encoding,
            "messages": self.messages,
            "first_ns": self.first_ns,
            "last_ns": self.last_ns,
            "sequence_gaps": self.sequence_gaps,
            "missing_sequences": self.missing_sequences,
            "period_s": None,
            "time_gaps": None,
            "largest_time_gaps": [],
        }
        if self.messages >= MIN_MESSAGES_FOR_GAPS and self.topic not in IRREGULAR_TOPICS:
            period, gaps = _time_gaps(self.times)
            if period is not None:
                out["period_s"] = period * 1e-9
                out["time_gaps"] = len(gaps)
                gaps.sort(key=lambda g: -g[1])
                out["largest_time_gaps"] = [
                    {"after_ns": t, "gap_s": d * 1e-9} for t, d in gaps[:MAX_LISTED_GAPS]
                ]
        return out


def _time_gaps(times: array[int]) -> tuple[float | None, list[tuple[int, int]]]:
    """The channel's typical period and its pauses longer than ``GAP_FACTOR`` periods.

    Several messages may share one instant (four probes per cycle): steps shorter than half
    the mean step are bursts, not periods, and do not count towards the median."""
    ts = sorted(times)
    steps = [b - a for a, b in itertools.pairwise(ts)]
    if not steps or ts[-1] == ts[0]:
        return None, []
    mean = (ts[-1] - ts[0]) / len(steps)
    periodic = [s for s in steps if s > 0.5 * mean]
    if not periodic:
        return None, []
    period = float(statistics.median(periodic))
    limit = GAP_FACTOR * period
    gaps = [(a, s) for a, s in zip(ts, steps, strict=False) if s > limit]
    return period, gaps


def log_info(path: str | Path) -> dict[str, Any]:
    """What is in a log, complete or truncated (see the module docstring).

    Keys: ``path``, ``bytes``, ``complete``, ``truncated``, ``truncation`` (why reading
    stopped), ``lost_bytes`` (after the last readable record), ``library``, ``profile``,
    ``chunks``, ``bad_chunks``, ``messages``, ``start_ns``, ``end_ns``, ``duration_s``,
    ``channels`` (per channel: ``topic``, ``schema``, ``message_encoding``, ``messages``,
    ``first_ns``, ``last_ns``, ``sequence_gaps``, ``missing_sequences``, ``period_s``,
    ``time_gaps`` (pauses > 5 periods), ``largest_time_gaps``), ``metadata`` (record names),
    ``attachments`` (names).
    """
    p = _open_log(path)
    scan = _Scan()
    schemas: dict[int, str] = {}
    channels: dict[int, _ChannelStats] = {}
    metadata: list[str] = []
    attachments: list[str] = []
    orphans = 0
    for rec in _stream(p, scan, messages=_BATCHED):
        if isinstance(rec, _Messages):
            for cid, (seqs, times) in rec.items():
                ch = channels.get(cid)
                if ch is None:
                    orphans += len(seqs)
                else:
                    ch.add_many(seqs, times)
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                orphans += 1
            else:
                ch.add(rec)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            if rec.id not in channels:
                channels[rec.id] = _ChannelStats(
                    rec.topic, schemas.get(rec.schema_id, ""), rec.message_encoding
                )
        elif isinstance(rec, Metadata):
            if rec.name not in metadata:
                metadata.append(rec.name)
        elif isinstance(rec, Attachment):
            attachments.append(rec.name)
    stats = [c for c in channels.values()]
    firsts = [c.first_ns for c in stats if c.first_ns is not None]
    lasts = [c.last_ns for c in stats if c.last_ns is not None]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    header = scan.header
    return {
        "path": str(p),
        "bytes": scan.size,
        "complete": scan.complete,
        "truncated": not scan.complete,
        "truncation": scan.truncation,
        "lost_bytes": scan.size - scan.good_bytes,
        "library": header.library if header else "",
        "profile": header.profile if header else "",
        "chunks": scan.chunks,
        "bad_chunks": scan.bad_chunks,
        "messages": sum(c.messages for c in stats),
        "orphan_messages": orphans,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9 if start is not None and end is not None else 0.0,
        "channels": sorted((c.summary() for c in stats), key=lambda c: str(c["topic"])),
        "metadata": metadata,
        "attachments": attachments,
    }


def default_recovered_path(path: str | Path) -> Path:
    """``<stem>.recovered.mcap`` beside ``path``."""
    p = Path(path)
    return p.with_name(f"{p.stem}.recovered.mcap")


def recover(path: str | Path, out: str | Path | None = None) -> Path:
    """Salvage every readable record of ``path`` into a new finished MCAP file; its path.

    ``out`` defaults to :func:`default_recovered_path`; an existing file there is replaced
    (the new file is written beside it and renamed when complete).
    """
    p = _open_log(path)
    dest = Path(out) if out is not None else default_recovered_path(p)
    if dest.resolve() == p.resolve():
        raise LogError(f"{dest}: the recovered log must not overwrite the original")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".partial")
    scan = _Scan()
    try:
        with tmp.open("wb") as fh:
            writer: Writer | None = None
            schema_ids: dict[int, int] = {0: 0}
            schemas: dict[int, Schema] = {}
            channel_ids: dict[int, int] = {}
            for rec in _stream(p, scan):
                if writer is None:
                    writer = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
                    h = scan.header
                    writer.start(profile=h.profile if h else "", library=h.library if h else "")
                if isinstance(rec, Message):
                    cid = channel_ids.get(rec.channel_id)
                    if cid is not None:
                        writer.add_message(
                            channel_id=cid,
                            log_time=rec.log_time,
                            data=rec.data,
                            publish_time=rec.publish_time,
                            sequence=rec.sequence,
                        )
                elif isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    if rec.id in channel_ids:
                        continue
                    sid = schema_ids.get(rec.schema_id)
                    if sid is None:
                        sch = schemas.get(rec.schema_id)
                        if sch is None:
                            continue  # its schema was in a lost chunk
                        sid = writer.register_schema(sch.name, sch.encoding, sch.data)
                        schema_ids[rec.schema_id] = sid
                    channel_ids[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                    )
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    writer.add_attachment(
                        rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                    )
            if writer is None:  # a header and nothing else
                writer = Writer(fh, compression=CompressionType.ZSTD)
                h = scan.header
                writer.start(profile=h.profile if h else "", library=h.library if h else "")
            writer.finish()
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


# --- the command line -------------------------------------------------------------------------


def _when(ns: int | None) -> str:
    if ns is None:
        return "-"
    if ns > 10**18:  # epoch time (real-time runs)
        stamp = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC)
        return stamp.isoformat(timespec="milliseconds").replace("+00:00", "Z")
    return f"{ns * 1e-9:.3f} s"  # sim time (lockstep)


def format_info(info: dict[str, Any]) -> str:
    """The text of ``rig log info``."""
    if info["complete"]:
        state = "complete"
    else:
        state = (
            f"TRUNCATED ({info['truncation'] or 'no footer'}; {info['lost_bytes']} bytes at "
            "the end unreadable): `rig log recover` salvages the rest"
        )
    lines = [
        f"log          {info['path']} ({info['bytes']:,} bytes)",
        f"state        {state}",
        f"written by   {info['library'] or '?'}",
        f"time         {_when(info['start_ns'])} .. {_when(info['end_ns'])}"
        f"  ({info['duration_s']:.3f} s)",
        f"messages     {info['messages']:,} in {info['chunks']} chunks"
        + (f", {info['bad_chunks']} damaged chunks skipped" if info["bad_chunks"] else "")
        + (f", {info['orphan_messages']} without a channel" if info["orphan_messages"] else ""),
        f"metadata     {', '.join(info['metadata']) or '-'}",
        f"attachments  {', '.join(info['attachments']) or '-'}",
        "",
    ]
    rows = [("channel", "schema", "messages", "period", "seq gaps", "time gaps")]
    for c in info["channels"]:
        period = f"{c['period_s'] * 1e3:.3f} ms" if c["period_s"] else "-"
        seq = (
            f"{c['sequence_gaps']} ({c['missing_sequences']} missing)"
            if c["sequence_gaps"]
            else "0"
        )
        gaps = "-" if c["time_gaps"] is None else str(c["time_gaps"])
        if c["largest_time_gaps"]:
            gaps += f" (max {c['largest_time_gaps'][0]['gap_s']:.3f} s)"
        rows.append((c["topic"], c["schema"] or "-", f"{c['messages']:,}", period, seq, gaps))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1])]
        cells += [r[i].rjust(widths[i]) for i in (2, 3)]
        cells += [r[i].ljust(widths[i]) for i in (4, 5)]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def cmd_log_info(args: argparse.Namespace) -> int:
    """``rig log info LOG [--json]``: exit 0 (also for a truncated log), 1 if unreadable."""
    info = log_info(args.log)
    print(json.dumps(info) if args.json else format_info(info))
    return 0


def cmd_log_recover(args: argparse.Namespace) -> int:
    """``rig log recover LOG [-o OUT] [--force] [--json]``: exit 0 when OUT was written."""
    src = _open_log(args.log)
    dest = Path(args.out) if args.out else default_recovered_path(src)
    if dest.exists() and not args.force:
        raise LogError(f"{dest}: already exists", hint="pass --force to replace it, or -o OTHER")
    before = log_info(src)
    written = recover(src, dest)
    after = log_info(written)
    result = {
        "log": str(src),
        "out": str(written),
        "was_complete": before["complete"],
        "messages": after["messages"],
        "channels": len(after["channels"]),
        "chunks_salvaged": before["chunks"],
        "damaged_chunks_skipped": before["bad_chunks"],
        "lost_bytes": before["lost_bytes"],
        "duration_s": after["duration_s"],
    }
    if args.json:
        print(json.dumps(result))
    else:
        note = "it was complete; copied" if before["complete"] else "it was truncated"
        print(
            f"recovered {result['messages']:,} messages on {result['channels']} channels "
            f"({result['duration_s']:.3f} s) from {src} ({note}) into {written}"
        )
        if before["bad_chunks"]:
            print(f"skipped {before['bad_chunks']} damaged chunks")
    return 0


def add_log_commands(sub: Any) -> None:
    """Register ``log info`` and ``log recover`` on a subparsers object (for ``rig.cli``)."""
    p = sub.add_parser("log", help="inspect or salvage MCAP logs")
    lsub = p.add_subparsers(dest="log_command", metavar="ACTION")
    lsub.required = True
    pi = lsub.add_parser("info", help="channels, counts, gaps, completeness of a log")
    pi.add_argument("log", metavar="LOG", help="an MCAP log (complete or truncated)")
    pi.add_argument("--json", action="store_true", help="print one JSON object")
    pi.add_argument("--debug", action="store_true", help="show tracebacks")
    pi.set_defaults(func=cmd_log_info)
    pr = lsub.add_parser("recover", help="salvage a truncated log into a readable copy")
    pr.add_argument("log", metavar="LOG", help="the (truncated) MCAP log")
    pr.add_argument(
        "-o", "--out", metavar="PATH", help="output (default: LOG's stem + .recovered.mcap)"
    )
    pr.add_argument("--force", action="store_true", help="replace OUT if it exists")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.add_argument("--debug", action="store_true", help="show tracebacks")
    pr.set_defaults(func=cmd_log_recover)


__all__ = [
    "add_log_commands",
    "cmd_log_info",
    "cmd_log_recover",
    "default_recovered_path",
    "format_info",
    "log_info",
    "recover",
]
