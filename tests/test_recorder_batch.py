"""Recorder.write_batch (McapWriter.add_messages) writes the file that message-by-message
writing gives, byte for byte: chunk boundaries, message indexes, channel records in their
place, statistics and summary."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, ChunkIndex, MessageIndex

import rig.recorder
from rig.messages import ControlMsg, EventMsg, ImuMsg, StateMsg
from rig.recorder import (
    McapWriter,
    Payloads,
    Recorder,
    _chunk_index_record,
    _chunk_record,
    _message_index,
    _record,
    frame_transform_json,
    frame_transforms_json,
    tf_period_ns,
    transforms_due,
)

KINDS: list[tuple[str, Any]] = [
    ("imu", ImuMsg),
    ("state", StateMsg),
    ("/tf", None),
    ("control", ControlMsg),
    ("events", EventMsg),
]


def _write_one(rec: Recorder, kind: int, data: bytes, t: int) -> None:
    topic, cls = KINDS[kind]
    if cls is None:
        rec.write_transform(data, t)
    else:
        rec.write_encoded(topic, cls, data, t)


def _messages(draw: Any) -> list[tuple[int, bytes, int]]:
    n = draw(st.integers(0, 120))
    out = []
    t = 0
    for _ in range(n):
        kind = draw(st.integers(0, len(KINDS) - 1))
        size = draw(st.integers(0, 400))
        t += draw(st.integers(-5, 1000))  # log times need not be monotonic
        out.append((kind, bytes([65 + kind]) * size, max(t, 0)))
    return out


@st.composite
def _case(draw: Any) -> tuple[int, list[tuple[int, bytes, int]], list[int], list[bool]]:
    msgs = _messages(draw)
    chunk = draw(st.integers(1, 3000))
    cuts = sorted(draw(st.lists(st.integers(0, len(msgs)), max_size=4)))
    singles = [draw(st.booleans()) for _ in range(len(cuts) + 1)]
    return chunk, msgs, cuts, singles


@settings(max_examples=120, deadline=None)
@given(_case())
def test_batches_write_the_same_file(tmp_path_factory: Any, case: Any) -> None:
    chunk, msgs, cuts, singles = case
    d = tmp_path_factory.mktemp("batch")
    meta = {"flowrig": {"mode": "test"}}
    a = Recorder(d / "a.mcap", chunk_size=chunk, metadata=meta)
    for kind, data, t in msgs:
        _write_one(a, kind, data, t)
    a.close()
    b = Recorder(d / "b.mcap", chunk_size=chunk, metadata=meta)
    bounds = [0, *cuts, len(msgs)]
    for i in range(len(bounds) - 1):
        part = msgs[bounds[i] : bounds[i + 1]]
        if singles[i] and part:  # some of it one at a time, the rest as a batch
            _write_one(b, *part[0])
            part = part[1:]
        b.write_batch(
            KINDS,
            np.array([k for k, _d, _t in part], dtype=np.int64),
            [x for _k, x, _t in part],
            np.array([t for _k, _d, t in part], dtype=np.int64),
        )
    b.close()
    assert (d / "b.mcap").read_bytes() == (d / "a.mcap").read_bytes()
    assert a.counts == b.counts


def _scattered(datas: list[bytes], rng: np.random.Generator) -> Payloads:
    """``datas`` as Payloads in two buffers (each payload in one chosen at random), stored in
    a shuffled order with gaps between."""
    bufs = [bytearray(b"#"), bytearray(b"%%%")]
    which = rng.integers(0, 2, len(datas))
    starts = np.zeros(len(datas), dtype=np.int64)
    for i in rng.permutation(len(datas)).tolist():
        buf = bufs[which[i]]
        starts[i] = len(buf)
        buf += datas[i] + b"##"
    return Payloads(
        bytes(bufs[0]),
        starts,
        [len(d) for d in datas],
        second=bufs[1],  # a bytearray: writable buffers are taken too
        in_second=which,
    )


@settings(max_examples=60, deadline=None)
@given(_case(), st.integers(0, 2**32 - 1), st.booleans())
def test_payloads_in_buffers_write_the_same_file(
    tmp_path_factory: Any, case: Any, seed: int, python: bool
) -> None:
    """Payloads scattered in two buffers, assembled by numba's kernel or by Python's join, give
    the file that message-by-message writing gives."""
    chunk, msgs, cuts, _singles = case
    rng = np.random.default_rng(seed)
    d = tmp_path_factory.mktemp("payloads")
    a = Recorder(d / "a.mcap", chunk_size=chunk)
    for kind, data, t in msgs:
        _write_one(a, kind, data, t)
    a.close()
    # python: the assembly without numba
    assembler = _python_assembler if python else rig.recorder._assembler
    with mock.patch.object(rig.recorder, "_assembler", assembler):
        b = Recorder(d / "b.mcap", chunk_size=chunk)
        bounds = [0, *cuts, len(msgs)]
        for i in range(len(bounds) - 1):
            part = msgs[bounds[i] : bounds[i + 1]]
            b.write_batch(
                KINDS,
                np.array([k for k, _d, _t in part], dtype=np.int64),
                _scattered([x for _k, x, _t in part], rng),
                np.array([t for _k, _d, t in part], dtype=np.int64),
            )
        b.close()
    assert (d / "b.mcap").read_bytes() == (d / "a.mcap").read_bytes()


def _python_assembler() -> Any:
    return rig.recorder._assemble_py


def test_payloads_refuse_what_lies_outside_their_buffer() -> None:
    with pytest.raises(ValueError, match="outside its buffer"):
        Payloads(b"abc", [1], [3])
    with pytest.raises(ValueError, match="outside its buffer"):
        Payloads(b"abcdef", [1], [3], second=b"ab", in_second=[1])
    with pytest.raises(ValueError, match="which buffer"):
        Payloads(b"abc", [0], [1], second=b"ab", in_second=[1, 0])
    with pytest.raises(ValueError, match="one start and one length"):
        Payloads(b"abc", [0, 1], [1])


def test_the_file_reads_back(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "x.mcap", chunk_size=512)
    datas = [b'{"i":%d}' % i for i in range(1000)]
    rec.write_batch(KINDS, np.arange(1000) % 2, datas, np.arange(1000, dtype=np.int64) * 1000)
    rec.close()
    with (tmp_path / "x.mcap").open("rb") as fh:
        got = [
            (c.topic, m.sequence, m.log_time, m.data)
            for _s, c, m in make_reader(fh).iter_messages()
        ]
    want = [(KINDS[i % 2][0], i // 2 + 1, i * 1000, datas[i]) for i in range(1000)]
    assert got == want


def test_packed_records_are_mcaps() -> None:
    entries = [(5, 0), (7, 31), (2**40, 99)]
    blob = np.array(entries, dtype=np.uint64).reshape(-1).tobytes()
    assert _message_index(3, blob) == _record(MessageIndex(channel_id=3, records=entries))
    packed = b"\x28\xb5\x2f\xfd" + bytes(range(40))
    assert _chunk_record(11, 2**50, 1234, 0xDEADBEEF, packed) == _record(
        Chunk(
            compression="zstd",
            data=packed,
            message_start_time=11,
            message_end_time=2**50,
            uncompressed_crc=0xDEADBEEF,
            uncompressed_size=1234,
        )
    )
    offsets = [(1, 100), (7, 2**33), (65535, 5)]
    assert _chunk_index_record(3, 9, 77, 500, offsets, 123, 456, 789) == _record(
        ChunkIndex(
            chunk_length=500,
            chunk_start_offset=77,
            compression="zstd",
            compressed_size=456,
            message_end_time=9,
            message_index_length=123,
            message_index_offsets=dict(offsets),
            message_start_time=3,
            uncompressed_size=789,
        )
    )


def _state(seq: int, q: tuple[Any, ...]) -> StateMsg:
    z3 = (0.0, 0.0, 0.0)
    return StateMsg(0.0, seq, q, z3, (0.0, 0.0, 0.0, 1.0), z3, z3, 0.0, 0.0, "ACTIVE")  # type: ignore[arg-type]


def test_frame_transforms_batch_matches_one_by_one() -> None:
    states = [_state(1, (0.1, -0.0, 0.5, 0.8)), _state(2, (1e-300, 2.5e17, 1, float("nan")))]
    times = [0, 1_234_567_890_123]
    assert frame_transforms_json([], []) == []
    assert frame_transforms_json([s.quaternion_xyzw for s in states], times) == [
        frame_transform_json(s, t) for s, t in zip(states, times, strict=True)
    ]


def test_writer_hold_keeps_records_out_of_the_file(tmp_path: Path) -> None:
    with (tmp_path / "h.mcap").open("wb") as fh:
        w = McapWriter(fh, chunk_size=100)
        size = fh.tell()
        w.hold()
        w.register_schema("s", "jsonschema", b"{}")
        held = w.release()
        assert fh.tell() == size and held
        w.discard_spool()


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(0, 3_000_000), max_size=60),
    st.integers(0, 4),
    st.sampled_from([0.0, 100.0, 333.0, 800.0, 1e9]),
)
def test_transforms_due_at_once_is_one_by_one(steps: list[int], cut: int, rate: float) -> None:
    """A run of states' /tf decisions array-wise (the re-run's log, in blocks) are the ones a
    recorder makes state by state: the first state in each 1 / rate of log time, none at 0."""
    times = list(np.cumsum([10**12, *steps]))  # epoch-like and non-decreasing
    one = Recorder.__new__(Recorder)  # only its /tf state
    one.tf_period_ns, one._last_state_ns = tf_period_ns(rate), None
    expected = [one.transform_due(int(t)) for t in times]
    period = tf_period_ns(rate)
    at = min(cut, len(times))
    got = [
        *transforms_due(times[:at], period, None).tolist(),
        *transforms_due(times[at:], period, int(times[at - 1]) if at else None).tolist(),
    ]
    assert got == expected
    spans = [t // period for t in times] if period else []
    assert sum(expected) == len(set(spans))  # one in each span that has a state
    if rate == 1e9:
        assert all(expected) or len(set(times)) < len(times)


def test_tf_rate_zero_writes_no_transform_and_bad_rates_are_refused(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "none.mcap", tf_rate_hz=0.0)
    for i in range(20):
        rec.write("state", _state(i + 1, (0.0, 0.0, 0.0, 1.0)), i * 1_250_000)
    rec.close()
    assert rec.counts == {"state": 20}
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="tf_rate_hz"):
            tf_period_ns(bad)


def test_the_config_refuses_a_negative_tf_rate() -> None:
    from drivers.errors import ConfigError
    from rig.config import from_dict

    with pytest.raises(ConfigError, match=r"log\.tf_rate_hz"):
        from_dict({"log": {"tf_rate_hz": -5.0}})
    assert from_dict({"log": {"tf_rate_hz": 0.0}}).log.tf_rate_hz == 0.0
