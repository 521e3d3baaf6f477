"""rig.cdr against mcap-ros2-support, the MCAP project's own ROS 2 codec: the same bytes from
the same fields, each side decoding the other's; the column codec equal to the per-message one;
bad payloads refused with CdrError naming the message."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from rig.cdr import HEADER, LAYOUTS, CdrError, Layout, layout
from rig.messages import ControlMsg, EventMsg, StateMsg, encode

SETTINGS = settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])

_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_ints = st.integers(min_value=-(2**63), max_value=2**63 - 1)
_texts = st.text(
    alphabet=st.characters(exclude_categories=["Cs"], exclude_characters="\x00"), max_size=20
)


def _strategy(tp: Any) -> st.SearchStrategy[Any]:
    if tp is float:
        return _floats
    if tp is int:
        return _ints
    if tp is bool:
        return st.booleans()
    if tp is str:
        return _texts
    assert get_origin(tp) is tuple
    return st.tuples(*(_strategy(a) for a in get_args(tp)))


def _messages(cls: type[Any]) -> st.SearchStrategy[Any]:
    hints = get_type_hints(cls)
    return st.builds(cls, **{f.name: _strategy(hints[f.name]) for f in dataclasses.fields(cls)})


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b) and type(a) is type(b)


def _library(lay: Layout) -> tuple[Any, Any]:
    enc = serialize_dynamic(lay.schema_name, lay.schema_text)[lay.schema_name]
    dec = generate_dynamic(lay.schema_name, lay.schema_text)[lay.schema_name]
    return enc, dec


_ANY_MESSAGE = st.one_of(*(_messages(c) for c in LAYOUTS))


@SETTINGS
@given(msg=_ANY_MESSAGE)
def test_payload_is_the_library_s_and_each_side_decodes_the_other(msg: Any) -> None:
    lay = LAYOUTS[type(msg)]
    enc, dec = _library(lay)
    ours = lay.encode_msg(msg)
    theirs = enc({n.lower(): getattr(msg, n) for n in lay.order})
    assert ours == theirs
    assert ours.startswith(HEADER)
    back = lay.decode(ours)
    assert all(_same(getattr(back, n), getattr(msg, n)) for n in lay.order)
    read = dec(ours)
    for n in lay.order:
        got = getattr(read, n.lower())
        assert _same(tuple(got) if isinstance(got, list) else got, getattr(msg, n))


@SETTINGS
@given(msg=_ANY_MESSAGE)
def test_json_like_is_what_the_json_payload_decodes_to(msg: Any) -> None:
    import msgspec

    lay = LAYOUTS[type(msg)]
    want = msgspec.json.decode(encode(msg))
    payload = lay.encode_msg(msg)
    # twice: the second time a string's text is known (the fast reader's path)
    for got in (lay.json_like(payload), lay.json_like(payload)):
        assert list(got) != [] and set(got) == set(want)
        for k, v in want.items():
            assert _same(got[k], v), k
            assert type(got[k]) is type(v), k


@SETTINGS
@given(data=st.data(), cls=st.sampled_from(list(LAYOUTS)))
def test_columns_codec_equals_the_per_message_one(data: st.DataObject, cls: type[Any]) -> None:
    msgs = data.draw(st.lists(_messages(cls), min_size=1, max_size=12))
    lay = LAYOUTS[cls]
    columns = {n: [getattr(m, n) for m in msgs] for n in lay.order}
    buf, starts, lengths = lay.encode_columns(columns, len(msgs))
    one = [lay.encode_msg(m) for m in msgs]
    assert buf == b"".join(one)
    assert lengths.tolist() == [len(p) for p in one]
    fast = lay.encode_columns(columns, len(msgs), fast=True)  # numba's join, the same bytes
    assert fast[0] == buf and fast[1].tolist() == starts.tolist()
    assert fast[2].tolist() == lengths.tolist()
    raw = np.frombuffer(buf, dtype=np.uint8)
    for fast in (False, True):  # numba's gathers give the same columns
        cols = lay.decode_columns(raw, starts, starts + lengths, fast=fast)
        for i, m in enumerate(msgs):
            for f in lay.fields:
                v = cols[f.name][i]
                got = tuple(v.tolist()) if f.count else v.item()
                assert _same(got, getattr(m, f.name)), f.name
            if lay.string is not None:
                assert cols[lay.string][i] == getattr(m, lay.string)


@pytest.mark.parametrize("fast", [False, True])
def test_more_texts_than_the_gather_tells_apart_decode_too(fast: bool) -> None:
    lay = LAYOUTS[StateMsg]
    msgs = [dataclasses.replace(_state(), mode=f"MODE{i % 90}") for i in range(200)]
    buf, starts, lengths = lay.encode_columns(
        {n: [getattr(m, n) for m in msgs] for n in lay.order}, 200
    )
    raw = np.frombuffer(buf, dtype=np.uint8)
    cols = lay.decode_columns(raw, starts, starts + lengths, fast=fast)
    assert cols["mode"] == [m.mode for m in msgs]
    writable = raw.copy()  # the gathers take a writable array too
    assert lay.decode_columns(writable, starts, starts + lengths, fast=fast)["mode"] == cols["mode"]


def _state() -> StateMsg:
    return StateMsg(1.0, 2, (0, 0, 0, 1.0), (0.1, 0.2, 0.3), (0, 0, 0, 1.0), (0, 0, 0), (0, 0, 0),
                    0.0, 0.0, "ACTIVE")  # fmt: skip


def test_bad_payloads_are_refused_naming_what_is_wrong() -> None:
    lay = LAYOUTS[StateMsg]
    good = lay.encode_msg(_state())
    with pytest.raises(CdrError, match="shorter than the 172"):
        lay.decode(good[:100])
    with pytest.raises(CdrError, match="encapsulation header 00000000"):
        lay.decode(b"\x00" * 4 + good[4:])
    with pytest.raises(CdrError, match="does not end the payload"):
        lay.decode(good + b"x")
    with pytest.raises(CdrError, match="not NUL-terminated"):
        lay.decode(good[:-1] + b"x")
    raw = np.frombuffer(good + good[:-1] + b"x", dtype=np.uint8)
    n = len(good)
    bad = bytearray(good * 2)
    bad[n + 1] = 7
    for fast in (False, True):
        with pytest.raises(CdrError, match="message 1's string is not NUL-terminated"):
            lay.decode_columns(raw, np.array([0, n]), np.array([n, 2 * n]), fast=fast)
        with pytest.raises(CdrError, match="message 1 has encapsulation header 00070000"):
            lay.decode_columns(
                np.frombuffer(bytes(bad), np.uint8), np.array([0, n]), np.array([n, 2 * n]),
                fast=fast,
            )  # fmt: skip
        with pytest.raises(CdrError, match="message 1 lies outside the data"):
            lay.decode_columns(raw, np.array([0, n + 4]), np.array([n, 2 * n + 4]), fast=fast)


@SETTINGS
@given(cls=st.sampled_from(list(LAYOUTS)), junk=st.binary(max_size=400))
def test_any_bytes_decode_or_raise_cdr_error(cls: type[Any], junk: bytes) -> None:
    lay = LAYOUTS[cls]
    for payload in (junk, HEADER + junk):
        with contextlib.suppress(CdrError):
            lay.decode(payload)
        raw = np.frombuffer(payload, dtype=np.uint8)
        got = []
        for fast in (False, True):  # the same columns, or the same error
            try:
                got.append(lay.decode_columns(raw, [0, 0], [len(payload)] * 2, fast=fast))
            except CdrError as err:
                got.append(str(err))
        if isinstance(got[0], str):
            assert got[1] == got[0]
        else:
            assert set(got[0]) == set(got[1])
            for k, v in got[0].items():
                assert np.array_equal(v, got[1][k], equal_nan=not isinstance(v, list)), k


def test_messages_without_a_fixed_layout_have_none() -> None:
    with pytest.raises(TypeError, match="more than one string"):
        layout(EventMsg)
    assert ControlMsg in LAYOUTS and "saturation_mode" in LAYOUTS[ControlMsg].schema_text


def test_no_messages_is_no_bytes_and_no_rows() -> None:
    for lay in LAYOUTS.values():
        buf, starts, lengths = lay.encode_columns({n: [] for n in lay.order}, 0)
        assert (buf, starts.size, lengths.size) == (b"", 0, 0)
        cols = lay.decode_columns(np.zeros(0, np.uint8), starts, starts + lengths)
        assert set(cols) == set(lay.order) and all(len(v) == 0 for v in cols.values())
