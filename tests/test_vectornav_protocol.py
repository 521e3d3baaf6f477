"""VN-100 protocol: goldens from public sources, codec round trips, stream-parser properties."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.vectornav.protocol import (
    COMMON_FIELDS,
    MASK_USUAL,
    MAX_ASCII_LINE,
    MAX_FRAME_LEN,
    AsyncOutput,
    BinaryOutputConfig,
    BinaryStreamParser,
    ErrorReply,
    InvalidLine,
    RegisterReply,
    VectorNavProtocolError,
    VnErrorCode,
    VnFrame,
    ascii_checksum,
    build_async_output_off,
    build_command,
    build_error,
    build_read_register,
    common_frame_length,
    crc16,
    decode_common_frame,
    encode_common,
    format_ymr_values,
    format_ypr_values,
    parse_command,
    parse_reply,
    validate_common_mask,
)

# Property tests run the same examples every time (CI must not flake on a 1-in-65536 CRC
# coincidence) and are sized to keep this file well under a few seconds.
PROPS = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)

# ----------------------------------------------------------------------------------------------
# Goldens
# ----------------------------------------------------------------------------------------------


def _crc_bitwise(data: bytes) -> int:
    """Independent CRC-16/XMODEM (poly 0x1021, init 0), bit by bit, as the oracle."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc16_is_xmodem() -> None:
    assert crc16(b"123456789") == 0x31C3  # the catalogue check value of CRC-16/XMODEM
    assert _crc_bitwise(b"123456789") == 0x31C3
    assert crc16(b"") == 0


# UM001 rev 2.22 p.39, "Example Case 1": group 1, Ypr only.
# https://manualshive.com/en/manual/vectornav/vn-100/3752294?page=39
UM001_EXAMPLE_1 = bytes.fromhex("FA 01 0800 93502E42 833EF13F 48B504BB 9288")
# UM001 p.40, "Example Case 2": groups 1 (Ypr) and 3 (Temp). As printed it is inconsistent: its
# group-3 field word 0x0001 selects ImuStatus (uint16; Temp is bit 4, 0x0010, per the table on
# p.32) while the payload carries a float Temp, and its CRC (A8 3A) matches neither reading.
UM001_EXAMPLE_2 = bytes.fromhex("FA 05 0800 0100 A4150242 4DDFEB3F F61A36BE BF2DA441 A83A")


def test_um001_example_case_1_decodes() -> None:
    assert crc16(UM001_EXAMPLE_1[1:]) == 0  # CRC over group..CRC is zero
    frame = decode_common_frame(UM001_EXAMPLE_1)
    assert frame is not None
    assert frame.mask == 0x0008
    assert frame.ypr_deg == pytest.approx((43.578686, 1.8847202, -2.0249654e-3), rel=1e-7)
    assert frame.quaternion_xyzw is None and frame.time_startup_ns is None
    assert frame.raw == UM001_EXAMPLE_1
    # ...and the encoder reproduces the manual's bytes exactly.
    assert frame.ypr_deg is not None
    assert encode_common({"ypr_deg": frame.ypr_deg}, 0x0008) == UM001_EXAMPLE_1


def test_um001_example_case_2_misprint_and_multigroup_skip() -> None:
    assert struct.unpack("<4f", UM001_EXAMPLE_2[6:22]) == pytest.approx(
        (32.521133, 1.8427521, -0.17783722, 20.522337), rel=1e-7
    )
    body = UM001_EXAMPLE_2[1:-2]
    for word in (b"\x01\x00", b"\x10\x00"):  # as printed, and with Temp's real bit
        assert crc16(body[:3] + word + body[5:]) != 0xA83A
    # The same content with the Temp bit and a correct CRC: a valid two-group frame.
    body = body[:3] + b"\x10\x00" + body[5:]
    fixed = b"\xfa" + body + crc16(body).to_bytes(2, "big")
    p = BinaryStreamParser()
    out = p.feed(UM001_EXAMPLE_2 + fixed + UM001_EXAMPLE_1)
    # The printed example is rejected, the corrected one recognised as another group set and
    # skipped whole (counted), and the Common frame after it decoded.
    assert [f.raw for f in out] == [UM001_EXAMPLE_1]
    assert p.stats.unsupported_groups == 1
    assert p.stats.frames == 1


# A hand-assembled golden of the rig's usual frame, field by field (offsets in the comments).
USUAL_VALUES: dict[str, tuple[float, ...] | int] = {
    "time_startup_ns": 1_000_000_000,
    "quaternion_xyzw": (0.0, 0.0, 0.0, 1.0),
    "angular_rate_rad_s": (0.5, -0.25, 2.0),
    "accel_m_s2": (0.0, 0.0, -9.8125),
    "imu_accel_m_s2": (1.0, -1.0, -9.75),
    "imu_gyro_rad_s": (0.125, 0.0, -0.5),
}
USUAL_GOLDEN = bytes.fromhex(
    "FA"  # 0 sync
    "01"  # 1 group: Common
    "3103"  # 2 mask 0x0331 LE
    "00CA9A3B00000000"  # 4 TimeStartup 1e9 ns = 0x3B9ACA00, uint64 LE
    "00000000 00000000 00000000 0000803F"  # 12 quaternion x y z w (w = 1.0f)
    "0000003F 000080BE 00000040"  # 28 angular rate 0.5 -0.25 2.0
    "00000000 00000000 00001DC1"  # 40 accel 0 0 -9.8125
    "0000803F 000080BF 00001CC1"  # 52 imu accel 1 -1 -9.75
    "0000003E 00000000 000000BF"  # 64 imu gyro 0.125 0 -0.5
)  # 76: CRC appended below from the bitwise oracle


def test_usual_frame_golden() -> None:
    golden = USUAL_GOLDEN + _crc_bitwise(USUAL_GOLDEN[1:]).to_bytes(2, "big")
    assert len(golden) == 78 == common_frame_length(MASK_USUAL)
    assert encode_common(USUAL_VALUES, MASK_USUAL) == golden
    frame = decode_common_frame(golden)
    assert frame is not None
    for attr, value in USUAL_VALUES.items():
        assert getattr(frame, attr) == value
    assert frame.ypr_deg is None and frame.mag_gauss is None


def test_ascii_checksums_from_protocols_md_and_manuals() -> None:
    assert ascii_checksum("VNWRG,75,2,8,1,128") == 0x74
    assert ascii_checksum("VNWRG,75,1,16,01,0339") == 0x4A
    assert ascii_checksum("VNWRG,06,0") == 0x6C  # also UM001 p.63
    assert ascii_checksum("VNRRG,06,0") == 0x69  # UM004 p.31 example response
    assert ascii_checksum("VNYPR,+010.071,+000.278,-002.026") == 0x60  # UM004 p.36


def test_command_builders_reproduce_protocols_md() -> None:
    assert BinaryOutputConfig(2, 8, 0x128).command(zero_pad=False) == (
        b"$VNWRG,75,2,8,1,128*74\r\n"
    )
    assert BinaryOutputConfig(1, 16, 0x0339).command() == b"$VNWRG,75,1,16,01,0339*4A\r\n"
    assert build_async_output_off() == b"$VNWRG,06,0*6C\r\n"
    assert build_read_register(75) == b"$VNRRG,75*71\r\n"  # XOR worked by hand
    assert build_command("VNRRG,75", checksum=False) == b"$VNRRG,75*XX\r\n"
    assert BinaryOutputConfig(1, 16, 0x0339).rate_hz == 50.0
    assert BinaryOutputConfig(2, 8, 0x128).rate_hz == 100.0


def test_ymr_format_matches_um001_register_27_example() -> None:
    # UM001 p.94: $VNRRG,27,+006.380,...,-0.001218*4F
    text = format_ymr_values(
        (6.38, 0.023, -1.953),
        (1.064, -0.2531, 3.0614),
        (0.005, 0.344, -9.758),
        (-0.001222, -0.00045, -0.001218),
    )
    line = "VNRRG,27," + text
    assert line == (
        "VNRRG,27,+006.380,+000.023,-001.953,+1.0640,-0.2531,+3.0614,+00.005,+00.344,"
        "-09.758,-0.001222,-0.000450,-0.001218"
    )
    assert ascii_checksum(line) == 0x4F
    assert format_ypr_values((10.071, 0.278, -2.026)) == "+010.071,+000.278,-002.026"


@pytest.mark.parametrize(
    "line",
    ["$VNWRG,75,2,8,1,128*74", "$VNWRG,75,2,8,01,0128*74", "$VNWRG,075,2,08,1,0128*44\r\n"],
)
def test_register_echo_compared_numerically(line: str) -> None:
    reply = parse_reply(line)
    assert isinstance(reply, RegisterReply), reply
    assert reply.write and reply.register == 75
    assert reply.binary_output() == BinaryOutputConfig(2, 8, 0x0128)
    assert reply.confirms(75, BinaryOutputConfig(2, 8, 0x0128))
    assert not reply.confirms(75, BinaryOutputConfig(2, 8, 0x0129))
    assert not reply.confirms(76, BinaryOutputConfig(2, 8, 0x0128))


def test_register_6_reply_and_register_number_is_numeric() -> None:
    a, b = parse_reply(b"$VNWRG,06,0*6C\r\n"), parse_reply(build_command("VNWRG,6,0"))
    assert isinstance(a, RegisterReply) and isinstance(b, RegisterReply)
    assert a.register == b.register == 6 and a.values == b.values == ("0",)
    read = parse_reply("$VNRRG,06,0*69")
    assert read == RegisterReply(False, 6, ("0",))


@pytest.mark.parametrize(
    ("code", "error"),
    [
        (3, VnErrorCode.INVALID_CHECKSUM),
        (7, VnErrorCode.INVALID_PARAMETER),
        (8, VnErrorCode.INVALID_REGISTER),
        (4, VnErrorCode.INVALID_COMMAND),
        (12, VnErrorCode.INSUFFICIENT_BAUD_RATE),
    ],
)
def test_error_replies(code: int, error: VnErrorCode) -> None:
    wire = build_error(code)
    assert wire == f"$VNERR,{code:02d}*{ascii_checksum(f'VNERR,{code:02d}'):02X}\r\n".encode()
    reply = parse_reply(wire)
    assert reply == ErrorReply(code)
    assert isinstance(reply, ErrorReply) and reply.error is error
    assert build_error(3) == b"$VNERR,03*72\r\n"


def test_unknown_error_code_kept_by_number() -> None:
    reply = parse_reply(build_error(42))
    assert isinstance(reply, ErrorReply)
    assert reply.code == 42 and reply.error is None and reply.description == "UNKNOWN (42)"


def test_bad_and_bypassed_checksums() -> None:
    bad = parse_reply("$VNWRG,06,0*6D")
    assert isinstance(bad, InvalidLine) and bad.bad_checksum
    bypass = parse_reply("$VNWRG,06,0*XX")
    assert isinstance(bypass, InvalidLine) and bypass.bad_checksum  # driver side: no bypass
    assert isinstance(parse_reply("$VNWRG,06,0*XX", accept_unchecked=True), RegisterReply)
    assert parse_command("$VNWRG,06,0*XX") == ("VNWRG", ("06", "0"))  # sensor side: bypass ok
    assert parse_command("$VNWRG,06,0*6c") == ("VNWRG", ("06", "0"))  # lowercase hex ok
    assert isinstance(parse_reply("$VNWRG,06,0"), InvalidLine)
    assert isinstance(parse_reply("VNWRG,06,0*6C"), InvalidLine)
    assert isinstance(parse_reply(b"\xff\xfe"), InvalidLine)
    ymr = parse_reply(build_command("VNYMR,+006.380,+000.023"))
    assert ymr == AsyncOutput("VNYMR", ("+006.380", "+000.023"))


@PROPS
@given(st.one_of(st.text(max_size=80), st.binary(max_size=80)))
def test_reply_parser_never_raises(line: str | bytes) -> None:
    parse_reply(line)
    parse_command(line)


# ----------------------------------------------------------------------------------------------
# Field table and masks
# ----------------------------------------------------------------------------------------------


def test_field_table_matches_protocols_md_and_um001() -> None:
    by_name = {f.name: f for f in COMMON_FIELDS.values()}
    expected = {  # name: (mask bit value, bytes)
        "TimeStartup": (0x0001, 8),
        "Ypr": (0x0008, 12),
        "Quaternion": (0x0010, 16),
        "AngularRate": (0x0020, 12),
        "Accel": (0x0100, 12),
        "Imu": (0x0200, 24),
        "TimeSyncIn": (0x0004, 8),
        "MagPres": (0x0400, 20),
        "DeltaThetaVel": (0x0800, 28),
        "VpeStatus": (0x1000, 2),
        "SyncInCnt": (0x2000, 4),
    }
    for name, (bit_value, size) in expected.items():
        f = by_name[name]
        assert 1 << f.bit == bit_value and f.size == size and f.vn100, name
    for f in COMMON_FIELDS.values():
        assert struct.calcsize("<" + f.fmt) == f.size, f.name
        assert sum(max(c, 1) for _, c in f.parts) == struct.Struct("<" + f.fmt).size // (
            8 if f.fmt[-1] in "Qd" else 4 if f.fmt[-1] in "fI" else 2
        )
    assert sorted(b for b, f in COMMON_FIELDS.items() if not f.vn100) == [1, 6, 7, 14]
    assert common_frame_length(MASK_USUAL) == 78


@pytest.mark.parametrize("bit", [1, 6, 7, 14])
def test_reserved_bits_rejected_at_config_time(bit: int) -> None:
    with pytest.raises(VectorNavProtocolError, match=f"bit {bit} "):
        validate_common_mask(MASK_USUAL | 1 << bit)
    with pytest.raises(ValueError):  # the error is a ValueError too
        BinaryOutputConfig(1, 8, MASK_USUAL | 1 << bit)
    with pytest.raises(VectorNavProtocolError):
        encode_common(USUAL_VALUES, MASK_USUAL | 1 << bit)
    assert validate_common_mask(1 << bit, allow_reserved=True) == 1 << bit


@pytest.mark.parametrize("mask", [0, -1, 0x8000, 0x8001, 0x10000, True])
def test_bad_masks_rejected(mask: int) -> None:
    with pytest.raises(VectorNavProtocolError):
        validate_common_mask(mask, allow_reserved=True)


def test_bad_config_values_rejected() -> None:
    with pytest.raises(VectorNavProtocolError, match="async_mode"):
        BinaryOutputConfig(4, 8, MASK_USUAL)
    with pytest.raises(VectorNavProtocolError, match="rate_divisor"):
        BinaryOutputConfig(1, 70000, MASK_USUAL)
    assert BinaryOutputConfig(1, 0, MASK_USUAL).rate_hz == 0.0  # divisor 0: poll only
    with pytest.raises(VectorNavProtocolError):
        build_command("VNRRG,75*XX")
    with pytest.raises(VectorNavProtocolError):
        build_read_register(300)


def test_encode_rejects_misuse() -> None:
    with pytest.raises(VectorNavProtocolError, match="imu_gyro_rad_s"):
        encode_common({k: v for k, v in USUAL_VALUES.items() if k != "imu_gyro_rad_s"}, 0x0331)
    with pytest.raises(VectorNavProtocolError, match="unknown"):
        encode_common({**USUAL_VALUES, "quaternion_wxyz": (1, 0, 0, 0)}, MASK_USUAL)
    with pytest.raises(VectorNavProtocolError, match="needs 4"):
        encode_common({**USUAL_VALUES, "quaternion_xyzw": (0.0, 0.0, 1.0)}, MASK_USUAL)
    with pytest.raises(VectorNavProtocolError, match="cannot pack"):
        encode_common({**USUAL_VALUES, "accel_m_s2": (1e39, 0.0, 0.0)}, MASK_USUAL)
    with pytest.raises(VectorNavProtocolError, match="cannot pack"):
        encode_common({**USUAL_VALUES, "time_startup_ns": -1}, MASK_USUAL)
    # Keys of fields the mask does not select are allowed (the mask selects).
    assert encode_common(USUAL_VALUES, 0x0001) == encode_common({"time_startup_ns": 10**9}, 1)


def test_decode_rejects_damaged_frames() -> None:
    good = encode_common(USUAL_VALUES, MASK_USUAL)
    assert decode_common_frame(good) is not None
    assert decode_common_frame(good + b"\x00") is None
    assert decode_common_frame(good[:-1]) is None
    assert decode_common_frame(b"\xfb" + good[1:]) is None
    assert decode_common_frame(b"") is None
    for i in range(1, len(good)):
        bad = bytearray(good)
        bad[i] ^= 0x10
        assert decode_common_frame(bytes(bad)) is None, i


# ----------------------------------------------------------------------------------------------
# Codec round trip (any Common field set)
# ----------------------------------------------------------------------------------------------

_INT_RANGES = {"Q": (0, 2**64 - 1), "I": (0, 2**32 - 1), "H": (0, 2**16 - 1)}


@st.composite
def common_frames(draw: st.DrawFn, allow_reserved: bool = False) -> tuple[int, dict[str, object]]:
    bits = [b for b, f in COMMON_FIELDS.items() if allow_reserved or f.vn100]
    chosen = draw(st.sets(st.sampled_from(bits), min_size=1, max_size=6))
    values: dict[str, object] = {}
    for b in sorted(chosen):
        f = COMMON_FIELDS[b]
        kind = f.fmt[-1]
        for attr, count in f.parts:
            if kind in _INT_RANGES:
                values[attr] = draw(st.integers(*_INT_RANGES[kind]))
            else:
                num = st.floats(width=64 if kind == "d" else 32, allow_nan=False)
                values[attr] = draw(num) if count == 0 else tuple(draw(num) for _ in range(count))
    return sum(1 << b for b in chosen), values


def _fields_of(frame: VnFrame) -> dict[str, object]:
    return {
        attr: getattr(frame, attr)
        for b, f in COMMON_FIELDS.items()
        if frame.mask >> b & 1
        for attr, _ in f.parts
    }


@PROPS
@given(common_frames(allow_reserved=True))
def test_encode_decode_round_trip_bit_exact(case: tuple[int, dict[str, object]]) -> None:
    mask, values = case
    wire = encode_common(values, mask, allow_reserved=True)  # type: ignore[arg-type]
    assert len(wire) == common_frame_length(mask)
    assert wire[:4] == bytes((0xFA, 0x01, mask & 0xFF, mask >> 8))
    assert crc16(wire[1:]) == 0
    frame = decode_common_frame(wire)
    assert frame is not None and frame.raw == wire and frame.mask == mask
    assert _fields_of(frame) == values  # float32 inputs survive exactly
    assert encode_common(_fields_of(frame), mask, allow_reserved=True) == wire  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# Stream parser properties
# ----------------------------------------------------------------------------------------------


def _wire(case: tuple[int, dict[str, object]]) -> bytes:
    mask, values = case
    return encode_common(values, mask, allow_reserved=True)  # type: ignore[arg-type]


frames_st = common_frames(allow_reserved=True).map(_wire)
# Garbage rich in the bytes that matter: sync, Common group id, '$', 'V', 'N', CR, LF.
garbage_st = st.binary(max_size=40) | st.lists(
    st.sampled_from(b"\xfa\x01\x31\x03$VN\r\n*,") | st.integers(0, 255), max_size=40
).map(bytes)


@PROPS
@given(st.binary(max_size=3000), st.lists(st.integers(1, 400), max_size=20))
def test_arbitrary_bytes_never_raise_and_buffer_stays_bounded(data: bytes, cuts: list[int]) -> None:
    p = BinaryStreamParser(max_buffer=2 * MAX_FRAME_LEN)
    i = 0
    for c in [*cuts, len(data)]:
        p.feed(data[i : i + c])
        i += c
        assert p.buffered <= p.max_buffer
    p.feed(data[i:])
    assert p.buffered <= max(MAX_FRAME_LEN, MAX_ASCII_LINE)
    s = p.stats
    assert s.bytes_skipped + s.ascii_lines >= 0 and s.frames >= 0


@PROPS
@given(st.lists(st.tuples(garbage_st, frames_st), min_size=1, max_size=8), garbage_st)
def test_frames_between_garbage_are_all_recovered(
    pairs: list[tuple[bytes, bytes]], tail: bytes
) -> None:
    stream = b"".join(g + f for g, f in pairs) + tail
    p = BinaryStreamParser()
    got = [f.raw for f in p.feed(stream)]
    assert got == [f for _, f in pairs]
    assert p.stats.frames == len(pairs)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(st.lists(frames_st, min_size=1, max_size=3))
def test_frames_split_at_every_byte_boundary(frames: list[bytes]) -> None:
    line = b"$VNWRG,75,1,8,01,0331*7D\r\n"
    stream = frames[0] + line + b"".join(frames[1:])
    for cut in range(len(stream) + 1):
        p = BinaryStreamParser()
        got = p.feed(stream[:cut]) + p.feed(stream[cut:])
        assert [f.raw for f in got] == frames, cut
        assert p.pop_ascii_lines() == ["$VNWRG,75,1,8,01,0331*7D"], cut
        assert p.stats.bytes_skipped == 0 and p.stats.crc_failures == 0
    p = BinaryStreamParser()
    got = [f for b in stream for f in p.feed(bytes((b,)))]
    assert [f.raw for f in got] == frames


@PROPS
@given(frames_st, frames_st, st.data())
def test_flipped_bit_is_rejected_and_next_frame_parses(
    first: bytes, second: bytes, data: st.DataObject
) -> None:
    index = data.draw(st.integers(0, len(first) - 1), label="byte")
    bit = data.draw(st.integers(0, 7), label="bit")
    damaged = bytearray(first)
    damaged[index] ^= 1 << bit
    p = BinaryStreamParser()
    got = p.feed(bytes(damaged) + second)
    assert [f.raw for f in got] == [second]
    assert p.stats.bytes_skipped > 0


def test_truncated_frame_does_not_delay_the_next_one() -> None:
    usual = encode_common(USUAL_VALUES, MASK_USUAL)
    p = BinaryStreamParser()
    # A cut-off frame, then a whole one: the whole one comes out of this very feed, without
    # waiting for the bytes the cut-off header still promises.
    got = p.feed(usual[:30] + usual)
    assert [f.raw for f in got] == [usual]
    assert p.stats.resyncs == 1 and p.stats.bytes_skipped == 30


@PROPS
@given(
    st.lists(
        st.one_of(
            frames_st.map(lambda f: ("frame", f)),
            st.sampled_from(
                [b"$VNWRG,06,0*6C", b"$VNERR,03*72", b"$VNYMR,+006.380,+000.023,-001.953*00"]
            ).map(lambda line: ("line", line)),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_interleaved_ascii_lines_are_handed_out_separately(
    items: list[tuple[str, bytes]],
) -> None:
    stream = b"".join(x + b"\r\n" if kind == "line" else x for kind, x in items)
    p = BinaryStreamParser()
    got = p.feed(stream)
    assert [f.raw for f in got] == [x for kind, x in items if kind == "frame"]
    assert p.pop_ascii_lines() == [x.decode() for kind, x in items if kind == "line"]
    assert p.pop_ascii_lines() == []
    assert p.stats.bytes_skipped == 0


def test_large_feed_is_chunked_within_the_bound() -> None:
    usual = encode_common(USUAL_VALUES, MASK_USUAL)
    p = BinaryStreamParser()
    junk = bytes(range(256)) * 40
    got = p.feed(usual * 5000 + junk + usual)
    assert len(got) == 5001
    assert p.buffered <= p.max_buffer


def test_ascii_queue_is_bounded() -> None:
    p = BinaryStreamParser(max_ascii_lines=2)
    p.feed(b"$VNERR,03*72\r\n" * 5)
    assert p.pop_ascii_lines() == ["$VNERR,03*72"] * 2
    assert p.stats.ascii_lines == 5 and p.stats.ascii_dropped == 3


def test_parser_rejects_too_small_buffer() -> None:
    with pytest.raises(VectorNavProtocolError):
        BinaryStreamParser(max_buffer=100)


# ----------------------------------------------------------------------------------------------
# The driver's decoder: one read, one frame, without a VnFrame
# ----------------------------------------------------------------------------------------------


def _flip(frame: bytes, bit: int) -> bytes:
    i = 4 + bit % (8 * (len(frame) - 4)) // 8  # a bit after the header: the CRC fails
    return frame[:i] + bytes((frame[i] ^ 1 << bit % 8,)) + frame[i + 1 :]


@PROPS
@given(
    st.lists(
        st.tuples(frames_st, garbage_st, st.integers(0, 4), st.integers(0, 10_000)),
        min_size=1,
        max_size=10,
    )
)
def test_the_decoders_whole_frame_path_gives_what_the_parser_gives(
    items: list[tuple[bytes, bytes, int, int]],
) -> None:
    """Reads that are one whole frame (the usual case, decoded without a VnFrame), frames with
    garbage, split frames, frames whose CRC fails and masks without the IMU's fields: the same
    samples and counters as the parser's path alone."""
    from drivers.vectornav.driver import ImuFrameDecoder

    reads: list[bytes] = []
    for frame, garbage, how, n in items:
        if how == 0:
            reads += [frame, frame]  # the second one whole, of a mask now seen
        elif how == 1:
            reads.append(garbage + frame)
        elif how == 2:
            cut = 1 + n % (len(frame) - 1)
            reads += [frame[:cut], frame[cut:]]
        elif how == 3:
            reads += [frame, _flip(frame, n)]
        else:
            reads += [garbage, frame]
    fast, slow = ImuFrameDecoder(), ImuFrameDecoder()
    slow.parser.take_whole = lambda data: None  # type: ignore[method-assign]
    whole = [0]
    take = fast.parser.take_whole

    def counted(data: bytes | bytearray) -> object:
        got = take(data)
        whole[0] += got is not None
        return got

    fast.parser.take_whole = counted  # type: ignore[method-assign,assignment]
    for k, data in enumerate(reads):
        t = 1_000_000 * k - 5_000_000 * (k % 3)  # host time stamps that run backwards too
        assert fast.feed(data, t) == slow.feed(data, t), k
    for a in ("seq", "last_t_ns", "bad_events", "incomplete"):
        assert getattr(fast, a) == getattr(slow, a), a
    assert fast.parser.stats == slow.parser.stats
    assert fast.parser.buffered == slow.parser.buffered
    if any(how == 0 for _, _, how, _ in items):
        assert whole[0] > 0  # the path under test ran


def test_the_usual_frame_read_whole_is_one_sample_without_the_parser() -> None:
    from drivers.vectornav.driver import ImuFrameDecoder

    values = {
        "time_startup_ns": 123_456_789,
        "quaternion_xyzw": (0.0, 0.0, 0.5, 0.875),  # float32-exact, as every value here
        "angular_rate_rad_s": (0.25, -0.5, 1.0),
        "accel_m_s2": (0.0, 0.5, -9.75),
        "imu_accel_m_s2": (0.0, 0.5, -9.5),
        "imu_gyro_rad_s": (0.25, -0.5, 1.0),
    }
    frame = encode_common(values, MASK_USUAL)  # type: ignore[arg-type]
    dec = ImuFrameDecoder()
    dec.feed(frame, 10)  # the first frame of the mask
    assert dec.parser.take_whole(frame) is not None and dec.parser.stats.frames == 2
    (s,) = dec.feed(frame, 5)  # a host clock behind the last sample's: held at it
    assert (s.t_ns, s.seq, s.device_time_ns) == (10, 2, 123_456_789)
    assert (s.quaternion_xyzw, s.omega_B_rad_s, s.accel_B_m_s2) == tuple(
        values[k] for k in ("quaternion_xyzw", "angular_rate_rad_s", "accel_m_s2")
    )
    assert dec.parser.take_whole(frame[:-1]) is None  # not whole: the parser's
    assert dec.parser.take_whole(_flip(frame, 3)) is None and dec.parser.stats.frames == 3
