"""The record assembly of :meth:`rig.recorder.McapWriter.add_messages` in a numba kernel, the
JSON arrays of payloads that rig.logcolumns decodes, and the gathers of CDR payloads that
rig.cdr decodes as columns.

A chunk's records are each message's 33-byte head followed by its payload. Joining them with
``bytes.join`` costs about half a microsecond per piece, and a re-run's log has two pieces per
message; the kernel copies them into one reused buffer at memory speed instead.

numba is a dependency of flowrig: where it cannot be imported, importing this module raises
ImportError and the recorder joins the pieces in Python, with the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from numba import njit

U8 = npt.NDArray[np.uint8]
I64 = npt.NDArray[np.int64]


_RO = "Array(u1, 1, 'C', readonly=True)"


@njit(
    f"i8(u1[:, ::1], {_RO}, {_RO}, u1[::1], i8[::1], i8[::1], i8, i8, u1[::1], i8)",
    cache=True,
    nogil=True,
)
def _assemble(
    heads: U8,
    buf: U8,
    second: U8,
    in_second: U8,
    starts: I64,
    lengths: I64,
    a: int,
    b: int,
    out: U8,
    pos: int,
) -> int:  # pragma: no cover - compiled; tests/test_recorder_batch.py runs it
    width = heads.shape[1]
    for i in range(a, b):
        for j in range(width):
            out[pos + j] = heads[i, j]
        pos += width
        s = starts[i]
        n = lengths[i]
        if in_second[i]:
            out[pos : pos + n] = second[s : s + n]
        else:
            out[pos : pos + n] = buf[s : s + n]
        pos += n
    return pos


assemble: Callable[..., int] = _assemble
"""``assemble(heads, buf, second, in_second, starts, lengths, a, b, out, pos)``: write the
records of messages ``a`` to ``b - 1`` into ``out`` from ``pos`` (row i of ``heads``, then
payload i: ``lengths[i]`` bytes from ``starts[i]`` of ``second`` where ``in_second[i]``, else
of ``buf``); return the end position."""


@njit(f"void({_RO}, i8[::1], i8[::1], u1[::1])", cache=True, nogil=True)
def _json_array(
    data: U8, starts: I64, ends: I64, out: U8
) -> None:  # pragma: no cover - compiled; tests/test_logcolumns.py runs it
    out[0] = 91  # [
    pos = 1
    for i in range(starts.shape[0]):
        if i:
            out[pos] = 44  # ,
            pos += 1
        s = starts[i]
        n = ends[i] - s
        out[pos : pos + n] = data[s : s + n]
        pos += n
    out[pos] = 93  # ]


def json_array(data: U8, starts: I64, ends: I64) -> U8:
    """The JSON array of the payloads ``data[starts[i]:ends[i]]``: ``[``, the payloads
    joined by commas, ``]`` (what ``b"[" + b",".join(...) + b"]"`` gives), in a new array."""
    n = len(starts)
    out = np.empty(int((ends - starts).sum()) + max(n - 1, 0) + 2, dtype=np.uint8)
    _json_array(data, starts, ends, out)
    return out


@njit(f"void({_RO}, i8[::1], u1[:, ::1])", cache=True, nogil=True)
def _rows(data: U8, starts: I64, out: U8) -> None:  # pragma: no cover - compiled
    width = out.shape[1]
    for i in range(starts.shape[0]):
        s = starts[i]
        out[i, :] = data[s : s + width]


def rows(data: U8, starts: I64, width: int) -> U8:
    """``data[starts[i]:starts[i] + width]`` of each i, as the rows of a new (n, width) array
    (the fixed parts of CDR payloads). The caller has checked that every row lies in
    ``data``."""
    out = np.empty((len(starts), width), dtype=np.uint8)
    _rows(data, starts, out)
    return out


@njit(cache=True, nogil=True)
def _equal(data: U8, a: int, b: int, n: int) -> bool:  # pragma: no cover - compiled
    for j in range(n):  # noqa: SIM110 (numba compiles no generator for all())
        if data[a + j] != data[b + j]:
            return False
    return True


@njit(f"i8({_RO}, i8[::1], i8[::1], i8[::1], i8[::1])", cache=True, nogil=True)
def _text_codes(
    data: U8, starts: I64, ends: I64, codes: I64, firsts: I64
) -> int:  # pragma: no cover - compiled; tests/test_cdr.py runs it
    k = 0  # distinct texts so far; firsts[c] is the first message with text c
    last = -1
    for i in range(starts.shape[0]):
        s = starts[i]
        n = ends[i] - s
        found = -1
        # the previous message's text first: a mode or a status changes seldom
        f = -1 if last < 0 else firsts[last]
        if f >= 0 and ends[f] - starts[f] == n and _equal(data, starts[f], s, n):
            found = last
        if found < 0:
            for c in range(k):
                f = firsts[c]
                if c != last and ends[f] - starts[f] == n and _equal(data, starts[f], s, n):
                    found = c
                    break
        if found < 0:
            if k == firsts.shape[0]:
                return -1
            firsts[k] = i
            found = k
            k += 1
        codes[i] = found
        last = found
    return k


@njit("void(u1[:, ::1], u1[:, ::1], i8[::1], i8[::1], u1[::1])", cache=True, nogil=True)
def _with_tails(
    fixed: U8, tails: U8, tail_len: I64, codes: I64, out: U8
) -> None:  # pragma: no cover - compiled; tests/test_cdr.py runs it
    width = fixed.shape[1]
    pos = 0
    for i in range(fixed.shape[0]):
        for j in range(width):
            out[pos + j] = fixed[i, j]
        pos += width
        c = codes[i]
        n = tail_len[c]
        for j in range(n):
            out[pos + j] = tails[c, j]
        pos += n


def with_tails(fixed: U8, tails: U8, tail_len: I64, codes: I64) -> bytes:
    """Row i of ``fixed`` followed by the first ``tail_len[c]`` bytes of row c of ``tails``,
    c = ``codes[i]``, for each i in turn (CDR payloads with a string: the fixed part, then the
    string's bytes), as one bytes object."""
    out = np.empty(fixed.size + int(tail_len[codes].sum()), dtype=np.uint8)
    _with_tails(fixed, tails, tail_len, codes, out)
    return out.tobytes()


def text_codes(data: U8, starts: I64, ends: I64, most: int = 64) -> tuple[I64, I64] | None:
    """The byte strings ``data[starts[i]:ends[i]]`` told apart, byte for byte: (the number of
    each one's string, in order of first appearance; the first message with each), or None if
    there are more than ``most`` different ones."""
    codes = np.empty(len(starts), dtype=np.int64)
    firsts = np.empty(most, dtype=np.int64)
    k = _text_codes(data, starts, ends, codes, firsts)
    if k < 0:
        return None
    return codes, firsts[:k]


__all__ = ["assemble", "json_array", "rows", "text_codes", "with_tails"]
