"""CDR payloads (ROS 2's encoding, little-endian) of flowrig's fixed-size messages.

The JSON payloads of rig.messages cost the recorder and every reader of a log most of their
time: a 10 s log at 800 Hz holds 16.5 MB of JSON numbers, which are printed when written and
parsed when read. A CDR payload holds the same fields as IEEE doubles and 64-bit integers at
fixed offsets, so a whole topic is encoded from, and decoded to, numpy columns in one pass,
with NaN kept as NaN (JSON writes ``null``). MCAP names the pair (``cdr`` messages,
``ros2msg`` schemas) as a well-known encoding: Foxglove, the ``mcap`` CLI and
``mcap-ros2-support`` read these logs without flowrig. tests/test_cdr.py checks every layout
here against mcap-ros2-support's own encoder and decoder.

A layout covers a message class whose fields are floats, ints, bools, fixed-length tuples of
them, and at most one string. ros2msg allows only lower-case field names, so a schema names
each field by its JSON name lower-cased (``omega_B_rad_s`` is ``omega_b_rad_s``), with the JSON
name in a comment. The schema lists the 8-byte fields first, then the bools, then the string,
so that no field needs padding: the fixed part of every payload has one size and one numpy
dtype, and only a string's bytes vary in length.

Payload: the encapsulation header ``00 01 00 00`` (CDR, little-endian); the 8-byte fields; the
bools (one byte each); with a string, padding to a multiple of 4 (counted from after the
header), its length including the terminating NUL (uint32), its UTF-8 bytes and the NUL.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np

from rig.messages import (
    ControlMsg,
    EscMsg,
    ImuMsg,
    LoopStatsMsg,
    ProbeMsg,
    StateMsg,
    WindMsg,
)

MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"
HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation
_HEADER_U32 = int.from_bytes(HEADER, "little")
_FIELD_NAME = re.compile(r"^(?!.*__)(?!.*_$)[a-z][a-z0-9_]*$")  # ros2msg's rule
_U32 = struct.Struct("<I")


class CdrError(ValueError):
    """A payload that is not this layout's CDR (says which message and what is wrong)."""


@dataclass(frozen=True)
class _Field:
    name: str  # the JSON (dataclass) name
    kind: str  # "f8", "i8" or "b1"
    count: int  # 0 for a scalar, else a fixed-length tuple's length


@dataclass(frozen=True, eq=False)
class Layout:
    """How one message class is laid out in CDR (see the module docstring)."""

    cls: type[Any]
    schema_name: str
    schema_text: str
    fields: tuple[_Field, ...]  # the fixed part, in payload order
    string: str | None  # the string field's name, last in the payload
    dtype: np.dtype[Any]  # the fixed part, header included
    prefix: int  # its size in bytes
    tail_at: int  # where a string's length word starts (prefix padded to 4)
    order: tuple[str, ...]  # the dataclass's field names, in its order
    _pack: Callable[[Sequence[Any]], bytes]
    _unpack: struct.Struct
    _fast_json: Callable[[Any], dict[str, Any] | None]
    _texts: dict[bytes, str]  # string tails (length word and text) decoded so far

    def encode(self, values: Sequence[Any]) -> bytes:
        """The payload of one message given its field values in the dataclass's order."""
        return self._pack(values)

    def encode_msg(self, msg: Any) -> bytes:
        return self._pack([getattr(msg, n) for n in self.order])

    def values(self, payload: bytes | memoryview) -> dict[str, Any]:
        """One payload's fields by JSON name: floats, ints, bools, tuples and the string."""
        n = len(payload)
        if n < self.prefix:
            raise CdrError(
                f"{self.schema_name}: payload of {n} bytes, shorter than the {self.prefix} of"
                " its fixed part"
            )
        if bytes(payload[:4]) != HEADER:
            raise CdrError(
                f"{self.schema_name}: encapsulation header {bytes(payload[:4]).hex()},"
                f" expected {HEADER.hex()} (CDR little-endian)"
            )
        flat = self._unpack.unpack_from(payload, 4)
        out: dict[str, Any] = {}
        i = 0
        for f in self.fields:
            if f.count:
                out[f.name] = flat[i : i + f.count]
                i += f.count
            else:
                out[f.name] = flat[i]
                i += 1
        if self.string is not None:
            out[self.string] = _string_at(self, payload, self.tail_at)
            if len(self._texts) < 256:  # the fast reader takes this text from now on
                self._texts[bytes(payload[self.tail_at :])] = out[self.string]
        elif n != self.prefix:
            raise CdrError(f"{self.schema_name}: {n - self.prefix} bytes after the last field")
        return out

    def decode(self, payload: bytes | memoryview) -> Any:
        """The message (an instance of :attr:`cls`) of one payload."""
        v = self.values(payload)
        return self.cls(**{name: v[name] for name in self.order})

    def json_like(self, payload: bytes | memoryview) -> dict[str, Any]:
        """What the JSON payload of the same message decodes to (``msgspec.json.decode``):
        lists for tuples, None for a non-finite float."""
        got = self._fast_json(payload)
        if got is not None:
            return got
        return {name: _json_value(v) for name, v in self.values(payload).items()}

    def encode_columns(
        self, columns: dict[str, Any], n: int, *, fast: bool = False
    ) -> tuple[bytes, Any, Any]:
        """``n`` payloads, from one column per field (an array of n values, or n rows of a
        tuple's values, or one value for all; a string column a sequence of str, or one str):
        (one buffer of them all, each one's start, each one's length). ``fast``: join the
        fixed parts and the strings with numba (rig.chunkjit) where it is installed; the same
        bytes."""
        if n == 0:
            return b"", np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        rec = np.zeros(n, dtype=self.dtype)
        rec["header"] = _HEADER_U32
        for f in self.fields:
            col = np.asarray(columns[f.name])
            want = (n, f.count) if f.count else (n,)
            if col.shape != want and col.shape != want[1:]:
                raise ValueError(f"{self.schema_name}.{f.name}: shape {col.shape}, expected {want}")
            rec[f.name] = col
        fixed = rec.view(np.uint8).reshape(n, self.prefix)
        if self.string is None:
            lengths = np.full(n, self.prefix, dtype=np.int64)
            return fixed.tobytes(), np.arange(n, dtype=np.int64) * self.prefix, lengths
        texts = columns[self.string]
        if isinstance(texts, str):
            texts = [texts] * n
        if len(texts) != n:
            raise ValueError(f"{self.schema_name}.{self.string}: {len(texts)} texts for {n}")
        index = {t: i for i, t in enumerate(dict.fromkeys(texts))}  # the distinct texts
        codes = np.fromiter(map(index.__getitem__, texts), dtype=np.int64, count=n)
        pad = self.tail_at - self.prefix
        tails = [_string_tail(f"{self.schema_name}.{self.string}", pad, v) for v in index]
        tail_len = np.array([len(t) for t in tails], dtype=np.int64)
        tail_rows = np.zeros((len(tails), int(tail_len.max())), dtype=np.uint8)
        for i, t in enumerate(tails):
            tail_rows[i, : len(t)] = np.frombuffer(t, dtype=np.uint8)
        lengths = self.prefix + tail_len[codes]
        starts = np.cumsum(lengths) - lengths
        kernels = numba_kernels() if fast else None
        if kernels is not None:
            return kernels.with_tails(fixed, tail_rows, tail_len, codes), starts, lengths
        width = self.prefix + tail_rows.shape[1]
        rows = np.zeros((n, width), dtype=np.uint8)
        rows[:, : self.prefix] = fixed
        rows[:, self.prefix :] = tail_rows[codes]
        keep = np.arange(width)[None, :] < lengths[:, None]
        return rows[keep].tobytes(), starts, lengths

    def decode_columns(
        self, data: Any, starts: Any, ends: Any, *, fast: bool = False
    ) -> dict[str, Any]:
        """The payloads ``data[starts[i]:ends[i]]`` (``data`` a uint8 array) as columns by JSON
        name: an array per field (n rows of a tuple's values), a list of str for the string.
        ``fast``: gather the payloads with numba (rig.chunkjit) where it is installed, for
        callers that have loaded it anyway; the same columns and errors."""
        starts = np.asarray(starts, dtype=np.int64)
        ends = np.asarray(ends, dtype=np.int64)
        n = starts.size
        size = ends - starts
        kernels = numba_kernels() if fast else None
        if n == 0:
            cols: dict[str, Any] = {
                f.name: np.zeros((0, f.count) if f.count else 0) for f in self.fields
            }
            if self.string is not None:
                cols[self.string] = []
            return cols
        short = np.flatnonzero(size < self.prefix)
        if short.size:
            i = int(short[0])
            raise CdrError(
                f"{self.schema_name}: message {i} has {int(size[i])} bytes, shorter than the"
                f" {self.prefix} of its fixed part"
            )
        outside = np.flatnonzero((starts < 0) | (ends > len(data)))
        if outside.size:
            raise CdrError(f"{self.schema_name}: message {int(outside[0])} lies outside the data")
        view = memoryview(data)
        if kernels is not None:
            data = kernels.readonly(data)
            fixed = kernels.rows(data, starts, self.prefix).view(self.dtype).reshape(n)
        else:
            # Each fixed part cut out and joined (bytes.join: a fancy index of n x prefix
            # int64 positions cost several times more), then read as one array.
            at = starts.tolist()
            parts = map(view.__getitem__, map(slice, at, (starts + self.prefix).tolist()))
            fixed = np.frombuffer(b"".join(parts), dtype=self.dtype)
        bad = np.flatnonzero(fixed["header"] != _HEADER_U32)
        if bad.size:
            i = int(bad[0])
            raise CdrError(
                f"{self.schema_name}: message {i} has encapsulation header"
                f" {int(fixed['header'][i]).to_bytes(4, 'little').hex()}, expected"
                f" {HEADER.hex()} (CDR little-endian)"
            )
        out: dict[str, Any] = {f.name: fixed[f.name] for f in self.fields}
        if self.string is None:
            extra = np.flatnonzero(size != self.prefix)
            if extra.size:
                i = int(extra[0])
                raise CdrError(
                    f"{self.schema_name}: message {i} has {int(size[i]) - self.prefix} bytes"
                    " after its last field"
                )
            return out
        if bool((size < self.tail_at + 5).any()):
            i = int(np.flatnonzero(size < self.tail_at + 5)[0])
            raise CdrError(f"{self.schema_name}: message {i} ends before its string")
        if kernels is not None:
            words = kernels.rows(data, starts + self.tail_at, 4)
        else:
            words = data[starts[:, None] + self.tail_at + np.arange(4)]
        length = words.view("<u4").reshape(n)
        wrong = np.flatnonzero(self.tail_at + 4 + length.astype(np.int64) != size)
        if wrong.size:
            i = int(wrong[0])
            raise CdrError(
                f"{self.schema_name}: message {i}'s string of {int(length[i])} bytes does not end"
                " the message"
            )
        # The few distinct texts (modes, statuses, names), each checked and decoded once.
        text_at = starts + self.tail_at + 4
        told = None if kernels is None else kernels.text_codes(data, text_at, ends)
        if told is not None:
            codes, firsts = told
            texts = [
                _string_text(self, bytes(view[text_at[i] : ends[i]]), i) for i in firsts.tolist()
            ]
            out[self.string] = list(map(texts.__getitem__, codes.tolist()))
            return out
        spans = map(slice, text_at.tolist(), ends.tolist())
        raws = list(map(bytes, map(view.__getitem__, spans)))
        known: dict[bytes, str] = {}
        for i, raw in enumerate(raws):
            if raw not in known:
                known[raw] = _string_text(self, raw, i)
        out[self.string] = list(map(known.__getitem__, raws))
        return out


class Kernels:
    """rig.chunkjit's kernels, for :meth:`Layout.decode_columns` and
    :meth:`Layout.encode_columns`."""

    def __init__(self) -> None:
        from rig.chunkjit import rows, text_codes, with_tails

        self.rows = rows
        self.text_codes = text_codes
        self.with_tails = with_tails

    @staticmethod
    def readonly(data: Any) -> Any:
        """``data`` as the kernels take it: a read-only contiguous uint8 array."""
        a = np.ascontiguousarray(data, dtype=np.uint8)
        if a.flags.writeable:
            a = a.view()
            a.flags.writeable = False
        return a


_KERNELS: list[Kernels | None] = []


def numba_kernels() -> Kernels | None:
    """The numba gathers, None without numba (imported once, when first asked for)."""
    if not _KERNELS:
        try:
            _KERNELS.append(Kernels())
        except ImportError:
            _KERNELS.append(None)
    return _KERNELS[0]


def _json_value(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    return v


def _string_tail(where: str, pad: int, text: str) -> bytes:
    """A string field's bytes after the fixed part: ``pad`` zeros, the length word (with the
    NUL), the UTF-8 text and the NUL."""
    if not isinstance(text, str):
        raise TypeError(f"{where}: {type(text).__name__}, not str")
    raw = text.encode()
    if b"\x00" in raw:
        raise ValueError(f"{where}: a NUL in {text!r}")
    return b"\x00" * pad + _U32.pack(len(raw) + 1) + raw + b"\x00"


def _string_text(layout: Layout, raw: bytes, i: int) -> str:
    if not raw or raw[-1] != 0 or 0 in raw[:-1]:
        raise CdrError(f"{layout.schema_name}: message {i}'s string is not NUL-terminated text")
    try:
        return raw[:-1].decode()
    except UnicodeDecodeError as err:
        raise CdrError(f"{layout.schema_name}: message {i}'s string is not UTF-8: {err}") from err


def _string_at(layout: Layout, payload: bytes | memoryview, at: int) -> str:
    n = len(payload)
    if n < at + 5:
        raise CdrError(f"{layout.schema_name}: the payload ends before its string")
    (length,) = _U32.unpack_from(payload, at)
    if at + 4 + length != n:
        raise CdrError(
            f"{layout.schema_name}: a string of {length} bytes does not end the payload"
            f" ({n - at - 4} bytes left)"
        )
    return _string_text(layout, bytes(payload[at + 4 : n]), 0)


_KINDS = {float: ("f8", "float64", "d"), int: ("i8", "int64", "q"), bool: ("b1", "bool", "?")}
_NP = {"f8": "<f8", "i8": "<i8", "b1": "?"}
_STRUCT = {k: code for k, _ros, code in _KINDS.values()}


def _field_of(name: str, tp: Any, owner: str) -> _Field | None:
    """The fixed field of a type hint, None for ``str``."""
    if tp is str:
        return None
    if tp in _KINDS:
        return _Field(name, _KINDS[tp][0], 0)
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if args and Ellipsis not in args and all(a is args[0] for a in args) and args[0] in _KINDS:
            return _Field(name, _KINDS[args[0]][0], len(args))
    raise TypeError(f"{owner}.{name}: {tp!r} has no fixed CDR layout")


def layout(cls: type[Any], package: str = "flowrig") -> Layout:
    """The CDR layout of a message class (see the module docstring); TypeError if its fields
    have none."""
    hints = get_type_hints(cls)
    order = tuple(f.name for f in dataclasses.fields(cls))
    fixed: list[_Field] = []
    string: str | None = None
    for name in order:
        f = _field_of(name, hints[name], cls.__name__)
        if f is None:
            if string is not None:
                raise TypeError(f"{cls.__name__}: more than one string ({string}, {name})")
            string = name
        else:
            fixed.append(f)
    by_size = [f for f in fixed if f.kind != "b1"] + [f for f in fixed if f.kind == "b1"]
    names = [*(f.name for f in by_size), *([string] if string else [])]
    lowered = [n.lower() for n in names]
    if len(set(lowered)) != len(lowered):
        raise TypeError(f"{cls.__name__}: field names that differ only in case")
    for n in lowered:
        if not _FIELD_NAME.match(n):
            raise TypeError(f"{cls.__name__}.{n}: not a ros2msg field name")
    lines = [f"# flowrig {cls.__name__} (rig.messages); JSON field names in comments"]
    kind_name = {k: ros for k, ros, _c in _KINDS.values()}
    for f in by_size:
        ros = kind_name[f.kind] + (f"[{f.count}]" if f.count else "")
        lines.append(f"{ros} {f.name.lower()}  # {f.name}")
    if string is not None:
        lines.append(f"string {string.lower()}  # {string}")
    dtype = np.dtype(
        [("header", "<u4")]
        + [(f.name, _NP[f.kind], (f.count,) if f.count else ()) for f in by_size]
    )
    prefix = dtype.itemsize
    tail_at = 4 + -(-(prefix - 4) // 4) * 4
    codes = "".join((str(f.count) if f.count else "") + _STRUCT[f.kind] for f in by_size)
    fixed_struct = struct.Struct("<" + codes)
    pack = _packer(cls.__name__, order, by_size, string, fixed_struct, prefix, tail_at)
    texts: dict[bytes, str] = {}
    fast = _json_reader(by_size, string, fixed_struct, prefix, tail_at, texts)
    return Layout(
        cls=cls,
        schema_name=f"{package}/msg/{cls.__name__}",
        schema_text="\n".join(lines) + "\n",
        fields=tuple(by_size),
        string=string,
        dtype=dtype,
        prefix=prefix,
        tail_at=tail_at,
        order=order,
        _pack=pack,
        _unpack=fixed_struct,
        _fast_json=fast,
        _texts=texts,
    )


def _json_reader(
    fields: list[_Field],
    string: str | None,
    fixed: struct.Struct,
    prefix: int,
    tail_at: int,
    texts: dict[bytes, str],
) -> Callable[[Any], dict[str, Any] | None]:
    """:meth:`Layout.json_like` for the usual payload, built once: one unpack and a dict
    display; None (the general path decides) for anything else: a payload of another size or
    header, a non-finite float, a string whose tail is not in ``texts`` (those the general
    path decoded)."""
    items, floats, i = [], [], 0
    for f in fields:
        idx = list(range(i, i + (f.count or 1)))
        i += len(idx)
        if f.kind == "f8":
            floats += idx
        items.append(
            f"{f.name!r}: [{', '.join(f'v[{k}]' for k in idx)}]"
            if f.count
            else f"{f.name!r}: v[{idx[0]}]"
        )
    env: dict[str, Any] = {
        "unpack": fixed.unpack_from,
        "H": HEADER,
        "finite": math.isfinite,
        "pick": operator.itemgetter(*floats) if len(floats) > 1 else None,
    }
    check = (
        "    if not all(map(finite, pick(v))):\n        return None\n"
        if len(floats) > 1
        else (f"    if not finite(v[{floats[0]}]):\n        return None\n" if floats else "")
    )
    if string is None:
        head = f"    if len(p) != {prefix} or p[:4] != H:\n        return None\n"
        tail = ""
    else:
        env["texts"] = texts.get
        head = f"    if len(p) < {tail_at + 5} or p[:4] != H:\n        return None\n"
        tail = f"    s = texts(bytes(p[{tail_at}:]))\n    if s is None:\n        return None\n"
        items.append(f"{string!r}: s")
    src = (
        "def j(p):\n" + head + "    v = unpack(p, 4)\n" + check + tail
        + "    return {" + ", ".join(items) + "}\n"
    )  # fmt: skip
    exec(src, env)  # our own source, from the layout's fields
    fn: Callable[[Any], dict[str, Any] | None] = env["j"]
    return fn


def _packer(
    owner: str,
    order: tuple[str, ...],
    fields: list[_Field],
    string: str | None,
    fixed: struct.Struct,
    prefix: int,
    tail_at: int,
) -> Callable[[Sequence[Any]], bytes]:
    """A function of the values in dataclass order, built once: one ``struct.pack`` call (the
    header its first field, the tuples spread in place), and the string's tail, built once per
    distinct text (a mode, a status) and then looked up."""
    at = {name: i for i, name in enumerate(order)}
    args = ", ".join(f"*v[{at[f.name]}]" if f.count else f"v[{at[f.name]}]" for f in fields)
    with_header = struct.Struct("<4s" + fixed.format[1:])
    env: dict[str, Any] = {"pack": with_header.pack, "H": HEADER}
    if string is None:
        src = f"def p(v):\n    return pack(H, {args})\n"
    else:
        tails: dict[str, bytes] = {}

        def tail(text: str) -> bytes:
            t = _string_tail(f"{owner}.{string}", tail_at - prefix, text)
            if len(tails) < 256:  # a few distinct texts; not a cache of every name
                tails[text] = t
            return t

        env["get"], env["tail"] = tails.get, tail
        src = (
            "def p(v):\n"
            f"    s = v[{at[string]}]\n"
            f"    return pack(H, {args}) + (get(s) or tail(s))\n"
        )
    exec(src, env)  # our own source, from the dataclass's fields
    fn: Callable[[Sequence[Any]], bytes] = env["p"]
    return fn


# The message classes whose log channels may be CDR: the high-rate ones, whose fields have a
# fixed layout. Events, calibrations and raw bytes stay JSON.
CDR_CLASSES: tuple[type[Any], ...] = (
    ImuMsg,
    StateMsg,
    ControlMsg,
    WindMsg,
    ProbeMsg,
    EscMsg,
    LoopStatsMsg,
)
LAYOUTS: dict[type[Any], Layout] = {c: layout(c) for c in CDR_CLASSES}
BY_SCHEMA: dict[str, Layout] = {lay.schema_name: lay for lay in LAYOUTS.values()}


def layout_for_schema(schema: tuple[str, str, bytes] | None) -> Layout | None:
    """The layout whose ros2msg schema this is ((name, encoding, data) of an MCAP Schema
    record): the same name and the same text; None for any other (another version's)."""
    if schema is None or schema[1] != SCHEMA_ENCODING:
        return None
    lay = BY_SCHEMA.get(schema[0])
    return lay if lay is not None and schema[2] == lay.schema_text.encode() else None


__all__ = [
    "BY_SCHEMA",
    "CDR_CLASSES",
    "HEADER",
    "LAYOUTS",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "CdrError",
    "Layout",
    "layout",
    "layout_for_schema",
]
