"""DroneCAN codec: golden vectors, fast path vs the dronecan library, reassembler robustness."""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.dronecan import (
    Decoded,
    Decoder,
    EscStatus,
    Message,
    NodeStatus,
    RawAirData,
    RawCommand,
    decode_payload,
    decode_payload_reference,
    decode_transfer_reference,
    encode,
    encode_reference,
    message_type,
    raw_command_can_id,
    raw_command_data,
    transfer_crc,
)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- helpers


def same_float(a: float, b: float) -> bool:
    """Equal incl. the sign of zero; any NaN equals any NaN."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def same_msg(a: Message, b: Message) -> bool:
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, tuple):
            if len(x) != len(y) or not all(
                same_float(p, q) if isinstance(p, float) else p == q
                for p, q in zip(x, y, strict=True)
            ):
                return False
        elif isinstance(x, float):
            if not same_float(x, y):
                return False
        elif x != y:
            return False
    return True


def frame_tuples(frames: list[can.Message]) -> list[tuple[int, bool, bytes]]:
    return [(f.arbitration_id, f.is_extended_id, bytes(f.data)) for f in frames]


def feed_all(decoder: Decoder, frames: list[can.Message]) -> list[Decoded]:
    out = []
    for f in frames:
        r = decoder.feed(f)
        if r is not None:
            out.append(r)
    return out


def ext(can_id: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    return can.Message(arbitration_id=can_id, is_extended_id=True, data=data, timestamp=timestamp)


# float16 values that round-trip exactly: every finite 16-bit pattern plus NaN (incl.
# subnormals and -0.0). Infinities are left out: the library saturates them on encode, see
# test_library_saturates_infinities_on_encode.
f16 = (
    st.integers(0, 0xFFFF)
    .map(lambda h: struct.unpack("<e", struct.pack("<H", h))[0])
    .filter(lambda x: not math.isinf(x))
)
f32 = st.floats(width=32, allow_nan=True, allow_infinity=False)
node_ids = st.integers(1, 127)
transfer_ids = st.integers(0, 10_000)
priorities = st.integers(0, 31)
cmds = st.lists(st.integers(-8192, 8191), max_size=20).map(tuple)

esc_status = st.builds(
    EscStatus,
    esc_index=st.integers(0, 31),
    error_count=st.integers(0, 2**32 - 1),
    voltage_V=f16,
    current_A=f16,
    temperature_K=f16,
    rpm=st.integers(-(2**17), 2**17 - 1),
    power_rating_pct=st.integers(0, 127),
)
raw_air_data = st.builds(
    RawAirData,
    flags=st.integers(0, 255),
    differential_pressure_Pa=f32,
    static_pressure_Pa=f32,
    static_air_temperature_K=f16,
    pitot_temperature_K=f16,
    differential_pressure_sensor_temperature_K=f16,
    static_pressure_sensor_temperature_K=f16,
    covariance=st.lists(f16, max_size=16).map(tuple),
)
node_status = st.builds(
    NodeStatus,
    uptime_sec=st.integers(0, 2**32 - 1),
    health=st.integers(0, 3),
    mode=st.integers(0, 7),
    sub_mode=st.integers(0, 7),
    vendor_specific_status_code=st.integers(0, 0xFFFF),
)
messages = st.one_of(cmds.map(RawCommand), esc_status, raw_air_data, node_status)


# ----------------------------------------------------------------------------- golden vectors


def test_golden_raw_command_vector() -> None:
    msg = RawCommand((0, 1000, 4095, 8191))
    expected = [(0x1404060A, True, bytes.fromhex("0003A03FF3FFDFC0"))]
    assert frame_tuples(encode(msg, source_node=10, transfer_id=0, priority=20)) == expected
    assert frame_tuples(encode_reference(msg, 10, 0, 20)) == expected
    (frame,) = encode(msg, 10, 0, 20)
    assert len(frame.data) == 8
    decoded = Decoder().feed(frame)
    assert decoded == Decoded(1030, 10, 0, 20, 0.0, msg)


def test_golden_node_status_and_signature_crc() -> None:
    # NodeStatus: u32 uptime LE, health<<6 | mode<<3 | sub_mode, u16 vendor LE, tail.
    (frame,) = encode(NodeStatus(5, 1, 2, 3, 0xBEEF), 5, 1)
    assert frame.arbitration_id == 0x10015505
    assert bytes(frame.data) == bytes.fromhex("0500000053EFBE") + bytes([0xC1])
    # The transfer CRC state after the signature equals the library's base_crc.
    import dronecan

    lib = dronecan.get_dronecan_data_type(dronecan.uavcan.equipment.esc.RawCommand())
    assert transfer_crc(1030, b"") == lib.base_crc


def test_multi_frame_layout() -> None:
    frames = encode(RawCommand(tuple(range(5))), 10, 33, 20)  # 70 bits -> 9 bytes -> 2 frames
    assert [len(f.data) for f in frames] == [8, 5]
    tails = [f.data[-1] for f in frames]
    assert tails == [0x80 | 1, 0x40 | 0x20 | 1]  # SOT/tid 1, then EOT|toggle/tid 1 (33 mod 32)
    payload = bytes(frames[0].data[2:7]) + bytes(frames[1].data[:-1])
    crc = frames[0].data[0] | frames[0].data[1] << 8
    assert crc == transfer_crc(1030, payload)


# ----------------------------------------------------------------------------- vs the library


@SETTINGS
@given(cmd=cmds, node=node_ids, tid=transfer_ids, prio=priorities)
def test_raw_command_fast_encode_is_bit_exact(
    cmd: tuple[int, ...], node: int, tid: int, prio: int
) -> None:
    msg = RawCommand(cmd)
    fast = encode(msg, node, tid, prio)
    assert frame_tuples(fast) == frame_tuples(encode_reference(msg, node, tid, prio))
    assert all(len(f.data) <= 8 and f.is_extended_id for f in fast)
    (decoded,) = feed_all(Decoder(), fast)
    assert decoded.msg == msg
    assert (decoded.source_node, decoded.transfer_id, decoded.priority) == (node, tid % 32, prio)
    assert decode_transfer_reference(fast).msg == msg


@SETTINGS
@given(
    cmd=st.tuples(*[st.integers(-8192, 8191)] * 4),
    node=node_ids,
    tid=transfer_ids,
    prio=priorities,
)
def test_the_loops_raw_command_frame_is_the_encoders(
    cmd: tuple[int, int, int, int], node: int, tid: int, prio: int
) -> None:
    """The ESC driver's per-tick path (identifier and data, no can.Message) gives the frame
    encode gives, and the library's."""
    ((can_id, extended, data),) = frame_tuples(encode_reference(RawCommand(cmd), node, tid, prio))
    assert extended
    assert raw_command_can_id(node, prio) == can_id
    assert raw_command_data(cmd, tid) == data


class _Index:  # anything with __index__, like numpy.int16
    def __index__(self) -> int:
        return 100


@pytest.mark.parametrize(
    ("cmd", "tid", "exc", "match"),
    [
        ((0, 0, 8192, 0), 0, ValueError, r"RawCommand\.cmd\[2\]"),
        ((-8193, 0, 0, 0), 0, ValueError, r"RawCommand\.cmd\[0\]"),
        ((0, True, 0, 0), 0, TypeError, r"RawCommand\.cmd\[1\]"),
        ((0, 0, 0, 1.0), 0, TypeError, r"RawCommand\.cmd\[3\]"),
        ((0, 0, 0), 0, ValueError, "4 entries, got 3"),
        ((0, 0, 0, 0, 0), 0, ValueError, "4 entries, got 5"),
        ((0, 0, 0, 0), -1, ValueError, "transfer_id"),
    ],
)
def test_the_loops_raw_command_frame_refuses_what_encode_refuses(
    cmd: tuple[object, ...], tid: int, exc: type[Exception], match: str
) -> None:
    with pytest.raises(exc, match=match):
        raw_command_data(cmd, tid)  # type: ignore[arg-type]


def test_the_loops_raw_command_frame_takes_int_likes_and_wraps_the_transfer_id() -> None:
    (f,) = encode(RawCommand((_Index(), 1, 2, 3)), 10, 32 + 5)
    assert raw_command_data((_Index(), 1, 2, 3), 32 + 5) == bytes(f.data)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="source_node"):
        raw_command_can_id(0, 8)
    with pytest.raises(ValueError, match="priority"):
        raw_command_can_id(10, 32)


@SETTINGS
@given(msg=node_status, node=node_ids, tid=transfer_ids, prio=priorities)
def test_node_status_fast_encode_is_bit_exact(
    msg: NodeStatus, node: int, tid: int, prio: int
) -> None:
    fast = encode(msg, node, tid, prio)
    assert frame_tuples(fast) == frame_tuples(encode_reference(msg, node, tid, prio))
    assert decode_transfer_reference(fast).msg == msg


def test_the_escs_node_status_is_encoded_without_the_library(
    python_out: Callable[[str], str],
) -> None:
    """The ESC driver sends a NodeStatus a second from the loop: the first one must not import
    the dronecan package (0.3-0.6 s of DSDL compiling), which stalled a real-time run."""
    code = (
        "import sys\n"
        "from drivers.dronecan.codec import NodeStatus, encode\n"
        "encode(NodeStatus(uptime_sec=7), 10, 3)\n"
        "print('dronecan' in sys.modules)\n"
    )
    assert python_out(code) == "False"


@SETTINGS
@given(msg=messages, node=node_ids, tid=transfer_ids, prio=priorities)
def test_fast_decoder_matches_library(msg: Message, node: int, tid: int, prio: int) -> None:
    frames = encode_reference(msg, node, tid, prio)
    (fast,) = feed_all(Decoder(), frames)
    (ref,) = feed_all(Decoder(reference=True), frames)
    lib = decode_transfer_reference(frames)
    assert same_msg(fast.msg, lib.msg) and same_msg(ref.msg, lib.msg)
    assert same_msg(fast.msg, msg)  # inputs are exactly representable on the wire
    assert (fast.data_type_id, fast.source_node, fast.transfer_id, fast.priority) == (
        lib.data_type_id,
        lib.source_node,
        lib.transfer_id,
        lib.priority,
    )


@SETTINGS
@given(dtid=st.sampled_from([1030, 1034, 1027, 341]), payload=st.binary(max_size=60))
def test_fast_payload_decode_agrees_with_library_on_any_bytes(dtid: int, payload: bytes) -> None:
    try:
        ref: Message | None = decode_payload_reference(dtid, payload)
    except ValueError:
        ref = None
    try:
        fast: Message | None = decode_payload(dtid, payload)
    except ValueError:
        fast = None
    if fast is None and ref is not None:
        # Library quirk: it decodes tail arrays longer than the DSDL capacity (it appends to
        # the list without the size check); the fast path rejects them like libcanard.
        assert (isinstance(ref, RawCommand) and len(ref.cmd) > RawCommand.MAX_LEN) or (
            isinstance(ref, RawAirData) and len(ref.covariance) > RawAirData.MAX_COVARIANCE_LEN
        )
        return
    assert (ref is None) == (fast is None)
    if ref is not None and fast is not None:
        assert same_msg(fast, ref)


def test_air_data_nan_static_pressure_like_ap_periph() -> None:
    msg = RawAirData(
        differential_pressure_Pa=42.5,
        static_pressure_Pa=math.nan,
        static_air_temperature_K=291.25,
        differential_pressure_sensor_temperature_K=300.5,
    )
    frames = encode(msg, 77, 3)
    assert len(frames) == 3  # 17 bytes + 2 CRC -> 7 + 7 + 5
    (decoded,) = feed_all(Decoder(), frames)
    assert isinstance(decoded.msg, RawAirData)
    assert math.isnan(decoded.msg.static_pressure_Pa)
    assert decoded.msg.differential_pressure_Pa == 42.5
    assert decoded.msg.static_air_temperature_K == 291.25
    assert same_msg(decoded.msg, msg)


def test_library_saturates_infinities_on_encode() -> None:
    # pydronecan applies DSDL "saturated" casting to floats: +-inf become +-max (65504 for
    # float16, FLT_MAX for float32), whereas libuavcan keeps infinities. The fast decoder
    # passes whatever is on the wire through, inf included.
    msg = EscStatus(0, 0, math.inf, -math.inf, math.nan, 0, 0)
    (decoded,) = feed_all(Decoder(), encode(msg, 3, 0))
    assert isinstance(decoded.msg, EscStatus)
    assert (decoded.msg.voltage_V, decoded.msg.current_A) == (65504.0, -65504.0)
    assert math.isnan(decoded.msg.temperature_K)
    payload = struct.pack("<Ieee", 0, math.inf, -math.inf, 1.0) + bytes(4)
    assert decode_payload(EscStatus.DATA_TYPE_ID, payload) == EscStatus(
        0, 0, math.inf, -math.inf, 1.0, 0, 0
    )


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"source_node": 0}, ValueError, "source_node"),
        ({"source_node": 128}, ValueError, "source_node"),
        ({"transfer_id": -1}, ValueError, "transfer_id"),
        ({"priority": 32}, ValueError, "priority"),
        ({"msg": RawCommand((8192,))}, ValueError, r"cmd\[0\]=8192"),
        ({"msg": RawCommand((0, -8193))}, ValueError, r"cmd\[1\]"),
        ({"msg": RawCommand((0,) * 21)}, ValueError, "at most 20"),
        ({"msg": RawCommand((1.5,))}, TypeError, "int"),
        ({"msg": RawCommand((True,))}, TypeError, "bool"),
        ({"msg": EscStatus(32, 0, 0.0, 0.0, 0.0, 0, 0)}, ValueError, "esc_index"),
        ({"msg": EscStatus(0, 0, 0.0, 0.0, 0.0, 2**17, 0)}, ValueError, "rpm"),
        ({"msg": EscStatus(0, 0, 0.0, 0.0, 0.0, 0, 128)}, ValueError, "power_rating_pct"),
        ({"msg": RawAirData(flags=256)}, ValueError, "flags"),
        ({"msg": RawAirData(covariance=(0.0,) * 17)}, ValueError, "covariance"),
        ({"msg": NodeStatus(0, health=4)}, ValueError, "health"),
    ],
)
def test_encode_rejects_out_of_range(
    kwargs: dict[str, object], exc: type[Exception], match: str
) -> None:
    args: dict[str, object] = {
        "msg": RawCommand((0,)),
        "source_node": 10,
        "transfer_id": 0,
        "priority": 16,
    }
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        encode(**args)
    with pytest.raises(exc, match=match):
        encode_reference(**args)


def test_transfer_id_wraps_and_numpy_style_ints_accepted() -> None:
    class Index:  # anything with __index__, like numpy.int16
        def __index__(self) -> int:
            return 100

    (f,) = encode(RawCommand((Index(),)), 10, 32 + 5)
    assert f.data[-1] & 0x1F == 5
    assert decode_payload(1030, bytes(f.data[:-1])) == RawCommand((100,))


def test_message_type_lists_valid_ids() -> None:
    assert message_type(1034) is EscStatus
    with pytest.raises(KeyError, match="1030"):
        message_type(9999)
    with pytest.raises(KeyError):
        Decoder(data_type_ids=[9999])


# ----------------------------------------------------------------------------- reassembler


def air_frames(
    node: int = 20, tid: int = 3, t0: float = 100.0
) -> tuple[RawAirData, list[can.Message]]:
    msg = RawAirData(differential_pressure_Pa=10.0, covariance=(1.0, 2.0, 3.0))
    frames = encode(msg, node, tid)
    for i, f in enumerate(frames):
        f.timestamp = t0 + i * 1e-4
    return msg, frames


def test_ignores_and_counts_non_dronecan_frames() -> None:
    d = Decoder()
    good = encode(RawCommand((1, 2)), 10, 0)[0]
    assert d.feed(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xc0")) is None
    assert d.feed(can.Message(is_error_frame=True)) is None
    assert (
        d.feed(can.Message(arbitration_id=good.arbitration_id, is_remote_frame=True, dlc=3)) is None
    )
    assert d.feed(ext(good.arbitration_id | 0x80, bytes(good.data))) is None  # service
    assert d.feed(ext(good.arbitration_id & ~0x7F, bytes(good.data))) is None  # anonymous
    assert d.feed(ext((16 << 24) | (1063 << 8) | 10, b"\xc0")) is None  # unknown type
    assert d.feed(ext(good.arbitration_id, b"")) is None  # no tail byte
    assert d.feed(ext(good.arbitration_id, bytes(12))) is None  # > 8 bytes classic
    assert (
        d.feed(
            can.Message(
                arbitration_id=good.arbitration_id,
                is_extended_id=True,
                is_fd=True,
                data=bytes(good.data),
            )
        )
        is None
    )
    s = d.stats
    assert (
        s.standard_frames,
        s.error_frames,
        s.remote_frames,
        s.service_frames,
        s.anonymous_frames,
        s.unknown_type,
        s.malformed,
        s.fd_frames,
    ) == (1, 1, 1, 1, 1, 1, 2, 1)
    assert d.feed(good) is not None and s.good == 1 and s.frames == 10
    assert s.internal_errors == 0


def test_filter_by_data_type_id() -> None:
    d = Decoder(data_type_ids=[EscStatus.DATA_TYPE_ID])
    assert d.feed(encode(RawCommand((1,)), 10, 0)[0]) is None
    assert d.stats.filtered == 1
    assert feed_all(d, encode(EscStatus(0, 0, 1.0, 2.0, 3.0, 4, 5), 11, 0))[0].source_node == 11


def test_interleaved_transfers_from_two_nodes() -> None:
    m1, f1 = air_frames(node=20, tid=1)
    m2, f2 = air_frames(node=21, tid=9)
    assert same_msg(m1, m2)
    d = Decoder()
    out = feed_all(d, [f for pair in zip(f1, f2, strict=True) for f in pair])
    assert [(o.source_node, o.transfer_id) for o in out] == [(20, 1), (21, 9)]
    assert all(same_msg(o.msg, m1) for o in out)
    assert out[0].timestamp == f1[-1].timestamp


def test_duplicate_frame_and_foreign_tid_are_skipped() -> None:
    msg, frames = air_frames()
    assert len(frames) == 4  # 17 + 3 * 2 payload bytes + 2 CRC = 25 = 7 + 7 + 7 + 4
    garbage = ext(frames[0].arbitration_id, bytes(7) + bytes([0x20 | 7]), 100.0)  # other tid
    d = Decoder()
    out = feed_all(d, [frames[0], frames[1], frames[1], garbage, *frames[2:]])
    assert len(out) == 1 and same_msg(out[0].msg, msg)
    assert d.stats.toggle_errors == 1 and d.stats.transfer_id_errors == 1


def corrupt(frame: can.Message) -> can.Message:
    bad = bytearray(frame.data)
    bad[0] ^= 0x01
    return ext(frame.arbitration_id, bytes(bad), frame.timestamp)


def test_crc_mismatch_toggle_and_missing_start() -> None:
    _, frames = air_frames()
    mangled = [frames[0], corrupt(frames[1]), *frames[2:]]
    d = Decoder()
    assert feed_all(d, mangled) == []
    assert d.stats.crc_errors == 1
    assert feed_all(d, frames[1:]) == []  # continuation with no start
    assert d.stats.missing_start == len(frames) - 1
    single_with_toggle = ext(frames[0].arbitration_id, b"\x00" * 7 + bytes([0xE0]))
    assert d.feed(single_with_toggle) is None and d.stats.toggle_errors == 1
    # reference mode classifies the same corruption as a CRC error too
    r = Decoder(reference=True)
    assert feed_all(r, mangled) == []
    assert r.stats.crc_errors == 1


def test_stale_partial_transfer_times_out() -> None:
    _, frames = air_frames(t0=10.0)
    d = Decoder(transfer_timeout_s=0.05)
    frames[2].timestamp = frames[1].timestamp + 0.2  # gap before the third of four frames
    assert feed_all(d, frames) == []
    assert d.stats.timeouts == 1 and d.pending_transfers == 0
    # restart abandons a partial; prune() drops old partials explicitly
    assert d.feed(frames[0]) is None and d.feed(frames[0]) is None
    assert d.stats.restarts == 1 and d.pending_transfers == 1
    assert d.prune(now=frames[0].timestamp + 1.0) == 1 and d.pending_transfers == 0


def test_short_non_final_frame_and_oversize_transfer_are_malformed() -> None:
    _, frames = air_frames()
    d = Decoder()
    short = ext(frames[1].arbitration_id, bytes(frames[1].data[:4]) + bytes(frames[1].data[-1:]))
    assert feed_all(d, [frames[0], short]) == [] and d.stats.malformed == 1
    can_id = frames[0].arbitration_id
    endless = [ext(can_id, bytes(7) + bytes([0x80]))] + [
        ext(can_id, bytes(7) + bytes([0x20 if i % 2 == 0 else 0x00])) for i in range(10)
    ]
    assert feed_all(d, endless) == [] and d.stats.malformed == 2 and d.pending_transfers == 0


frame_strategy = st.builds(
    can.Message,
    arbitration_id=st.one_of(
        st.integers(0, 0x1FFFFFFF),
        st.builds(
            lambda p, t, n: (p << 24) | (t << 8) | n,
            priorities,
            st.sampled_from([1030, 1034, 1027, 341]),
            st.integers(0, 3),
        ),
    ),
    is_extended_id=st.booleans(),
    is_remote_frame=st.booleans(),
    is_error_frame=st.booleans(),
    data=st.binary(max_size=9),
    timestamp=st.floats(0, 10),
)


@SETTINGS
@given(frames=st.lists(frame_strategy, max_size=40), reference=st.booleans())
def test_garbage_never_raises(frames: list[can.Message], reference: bool) -> None:
    d = Decoder(reference=reference)
    for f in frames:
        d.feed(f)
    assert d.stats.frames == len(frames)
    assert d.stats.internal_errors == 0


@SETTINGS
@given(msg=messages, data=st.data())
def test_shuffled_or_dropped_frames_never_yield_a_wrong_message(
    msg: Message, data: st.DataObject
) -> None:
    frames = encode(msg, 42, 5)
    mangled = data.draw(st.lists(st.sampled_from(frames), max_size=2 * len(frames)))
    for r in feed_all(Decoder(), mangled):
        assert same_msg(r.msg, msg)
