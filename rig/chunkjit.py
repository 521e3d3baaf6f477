"""The record assembly of :meth:`rig.recorder.McapWriter.add_messages` in a numba kernel.

A chunk's records are each message's 33-byte head followed by its payload. Joining them with
``bytes.join`` costs about half a microsecond per piece, and a re-run's log has two pieces per
message; the kernel copies them into one reused buffer at memory speed instead.

numba is an optional dependency (the ``fast`` extra): without it importing this module raises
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


__all__ = ["assemble"]
