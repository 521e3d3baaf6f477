"""VectorNav VN-100 wire protocol: binary output frames and ASCII commands. Pure, no I/O.

Sources (public; checked for this module):

* VN-100 User Manual UM001 rev 2.22 (firmware v2.1.0.0), mirrored page by page at
  https://manualshive.com/en/manual/vectornav/vn-100/3752294?page=NN :
  p.31-32 (sec. 4.1-4.2, output groups and fields, the VN-100 field table),
  p.35 (the ``*XX`` "bypass the checksum" convention), p.36 (sec. 4.3, frame layout),
  p.39 (the per-group field-length table ``groupLen`` and Example Case 1, used as a golden in
  the tests), p.40 (Example Case 2), p.41-43 (sec. 4.4, the Common group field contents),
  p.56 (``$VNASY``), p.63 (register 6, example ``$VNWRG,06,0*6C``), p.73 (register 76, which
  has the layout of register 75), p.93 (quaternion with the scalar last), p.94 (register 27,
  the ``$VNYMR`` number formats and checksum).
* VN-200 User Manual UM004 sec. 4.5 p.23 (system error codes 1-12; VectorNav uses one code table
  for all sensors, and the VN-100 header in https://github.com/yyjqr/IMU ``Arduino/VN100.h``
  lists the same twelve): https://manualshive.com/en/manual/vectornav/vn-200/3751189?page=23
* ArduPilot ``libraries/AP_ExternalAHRS/AP_ExternalAHRS_VectorNav.cpp`` (reads the VN-100
  quaternion as x, y, z, w and checks frames with a CRC over group..CRC equal to zero).

Binary frame (everything little-endian except the CRC)::

    offset  size  content
    0       1     sync byte 0xFA
    1       1     group byte; bit n selects binary group n+1 (0x01 = Common group only)
    2       2*G   one LE uint16 field mask per selected group, in group order
    2+2G    N     payload: each selected field in bit order, LE (uint64, float32, float64, ...)
    2+2G+N  2     CRC-16/XMODEM (poly 0x1021, init 0) over bytes 1 .. 2+2G+N-1, BIG-endian,
                  so the CRC over group byte .. CRC bytes is 0.

This module encodes the Common group (0x01) only; it decodes any Common field set, and the
stream parser recognises and skips (counts) CRC-valid frames of other group sets.

ASCII commands: ``$`` + body + ``*`` + two uppercase hex digits (8-bit XOR of every character
of body, i.e. between ``$`` and ``*``) + CR LF. The sensor accepts ``*XX`` as "no checksum".
Register 75 (binary output 1): ``$VNWRG,75,<async mode>,<rate divisor>,<groups hex>,<fields
hex>``; async mode 0 off, 1 serial port 1, 2 port 2, 3 both; the output rate is
800 Hz / divisor; the hex words are accepted with or without leading zeros.
"""

from __future__ import annotations

import binascii
import re
import struct
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final

from control.record import record

__all__ = [
    "ASYNC_MODE_BOTH",
    "ASYNC_MODE_OFF",
    "ASYNC_MODE_PORT1",
    "ASYNC_MODE_PORT2",
    "COMMON_FIELDS",
    "GROUP_COMMON",
    "IMU_RATE_HZ",
    "MASK_USUAL",
    "MAX_ASCII_LINE",
    "MAX_FRAME_LEN",
    "REG_ASYNC_OUTPUT_FREQ",
    "REG_ASYNC_OUTPUT_TYPE",
    "REG_BINARY_OUTPUT_1",
    "REG_MODEL_NUMBER",
    "SYNC_BYTE",
    "VN100_RESERVED_COMMON_BITS",
    "AsyncOutput",
    "BinaryOutputConfig",
    "BinaryStreamParser",
    "CommonField",
    "ErrorReply",
    "InvalidLine",
    "ParserStats",
    "RegisterReply",
    "VectorNavProtocolError",
    "VnErrorCode",
    "VnFrame",
    "VnReply",
    "ascii_checksum",
    "build_async_output_off",
    "build_command",
    "build_error",
    "build_read_register",
    "build_write_register",
    "common_frame_length",
    "crc16",
    "decode_common_frame",
    "encode_common",
    "format_ymr_values",
    "format_ypr_values",
    "parse_command",
    "parse_reply",
    "validate_common_mask",
]

SYNC_BYTE: Final = 0xFA
GROUP_COMMON: Final = 0x01
#: Nominal IMU rate (Hz); the register-75 rate divisor divides it (UM001 p.73).
IMU_RATE_HZ: Final = 800

REG_MODEL_NUMBER: Final = 1
REG_ASYNC_OUTPUT_TYPE: Final = 6
REG_ASYNC_OUTPUT_FREQ: Final = 7
REG_BINARY_OUTPUT_1: Final = 75

ASYNC_MODE_OFF: Final = 0
ASYNC_MODE_PORT1: Final = 1
ASYNC_MODE_PORT2: Final = 2
ASYNC_MODE_BOTH: Final = 3

#: Common-group bits that UM001 p.41 marks "Reserved. Not used on this product" for the VN-100
#: (TimeGps, Position, Velocity, TimeGpsPps on the VN-200/300), plus bit 15, the extension bit.
VN100_RESERVED_COMMON_BITS: Final = (1 << 1) | (1 << 6) | (1 << 7) | (1 << 14) | (1 << 15)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class VectorNavProtocolError(ValueError):
    """Misuse at configuration time: a bad field mask, a reserved bit, a missing field value.

    Raised only by builders and encoders; the parsers of wire bytes never raise.
    """


# --------------------------------------------------------------------------------------------
# Checksums
# --------------------------------------------------------------------------------------------


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR) of ``data``.

    The frame CRC covers the group byte through the end of the payload; computed over the
    group byte through the two (big-endian) CRC bytes it is 0.
    """
    return binascii.crc_hqx(data, 0)


def ascii_checksum(body: str | bytes) -> int:
    """8-bit XOR of the characters between ``$`` and ``*`` (pass them without either)."""
    raw = body.encode("ascii") if isinstance(body, str) else body
    x = 0
    for c in raw:
        x ^= c
    return x


# --------------------------------------------------------------------------------------------
# Common group field table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommonField:
    """One field of binary group 1 (Common), as UM001 sec. 4.4 (p.41-43) describes it.

    ``fmt`` is the ``struct`` format of the field without byte order (the wire is LE);
    ``parts`` maps the field onto :class:`VnFrame` attributes as (attribute, count), count 0
    meaning a scalar. ``vn100`` is False for the bits the VN-100 reserves.
    """

    bit: int
    name: str
    size: int
    fmt: str
    parts: tuple[tuple[str, int], ...]
    unit: str
    vn100: bool


#: bit -> field. Sizes are those of UM001 p.39 ``groupLen[0]``; bit 12 is VpeStatus on the
#: VN-100 (UM001 p.41's table prints "InsStatus", the VN-200/300 name of the same uint16 slot).
COMMON_FIELDS: Final[Mapping[int, CommonField]] = {
    f.bit: f
    for f in (
        CommonField(0, "TimeStartup", 8, "Q", (("time_startup_ns", 0),), "ns", True),
        CommonField(1, "TimeGps", 8, "Q", (("time_gps_ns", 0),), "ns", False),
        CommonField(2, "TimeSyncIn", 8, "Q", (("time_syncin_ns", 0),), "ns", True),
        CommonField(3, "Ypr", 12, "3f", (("ypr_deg", 3),), "deg", True),
        CommonField(4, "Quaternion", 16, "4f", (("quaternion_xyzw", 4),), "1", True),
        CommonField(5, "AngularRate", 12, "3f", (("angular_rate_rad_s", 3),), "rad/s", True),
        CommonField(6, "Position", 24, "3d", (("position_lla", 3),), "deg, deg, m", False),
        CommonField(7, "Velocity", 12, "3f", (("velocity_ned_m_s", 3),), "m/s", False),
        CommonField(8, "Accel", 12, "3f", (("accel_m_s2", 3),), "m/s^2", True),
        CommonField(
            9,
            "Imu",
            24,
            "6f",
            (("imu_accel_m_s2", 3), ("imu_gyro_rad_s", 3)),
            "m/s^2, rad/s",
            True,
        ),
        CommonField(
            10,
            "MagPres",
            20,
            "5f",
            (("mag_gauss", 3), ("temperature_c", 0), ("pressure_kpa", 0)),
            "gauss, degC, kPa",
            True,
        ),
        CommonField(
            11,
            "DeltaThetaVel",
            28,
            "7f",
            (("delta_time_s", 0), ("delta_theta_deg", 3), ("delta_velocity_m_s", 3)),
            "s, deg, m/s",
            True,
        ),
        CommonField(12, "VpeStatus", 2, "H", (("vpe_status", 0),), "bits", True),
        CommonField(13, "SyncInCnt", 4, "I", (("sync_in_count", 0),), "count", True),
        CommonField(14, "TimeGpsPps", 8, "Q", (("time_gps_pps_ns", 0),), "ns", False),
    )
}

#: TimeStartup + Quaternion + AngularRate + Accel + Imu: the frame the rig streams (78 bytes).
MASK_USUAL: Final = 0x0331

# UM001 p.39 groupLen: payload bytes per (group index, field bit); 0 = unknown to this table.
# Used only to recognise (CRC-check, then skip and count) frames of other group sets.
_GROUP_FIELD_LEN: Final[tuple[tuple[int, ...], ...]] = (
    (8, 8, 8, 12, 16, 12, 24, 12, 12, 24, 20, 28, 2, 4, 8, 0),
    (8, 8, 8, 2, 8, 8, 8, 4, 4, 1, 1, 0, 0, 0, 0, 0),
    (2, 12, 12, 12, 4, 4, 16, 12, 12, 12, 12, 2, 40, 0, 0, 0),
    (8, 8, 2, 1, 1, 24, 24, 12, 12, 12, 4, 4, 2, 28, 2, 12),
    (2, 12, 16, 36, 12, 12, 12, 12, 12, 12, 28, 24, 0, 0, 0, 0),
    (2, 24, 24, 12, 12, 12, 12, 12, 12, 4, 4, 68, 64, 0, 0, 0),
    (8, 8, 2, 1, 1, 24, 24, 12, 12, 12, 4, 4, 2, 28, 2, 12),
)
#: The longest frame this module will wait for (all seven groups, every known field).
MAX_FRAME_LEN: Final = 2 + 2 * 7 + sum(sum(g) for g in _GROUP_FIELD_LEN) + 2


def validate_common_mask(mask: int, *, allow_reserved: bool = False) -> int:
    """Check a Common-group field mask for use on a VN-100 and return it.

    Raises :class:`VectorNavProtocolError` for a mask that is not a non-zero 16-bit integer,
    that sets bit 15 (the extension bit), or, unless ``allow_reserved``, that sets a bit the
    VN-100 reserves (1 TimeGps, 6 Position, 7 Velocity, 14 TimeGpsPps).
    """
    if isinstance(mask, bool) or not isinstance(mask, int):
        raise VectorNavProtocolError(f"field mask must be an int, got {type(mask).__name__}")
    if not 0 < mask <= 0xFFFF:
        raise VectorNavProtocolError(f"field mask must be in 0x0001..0x7FFF, got {mask:#x}")
    if mask & 0x8000:
        raise VectorNavProtocolError(
            f"field mask {mask:#06x} sets bit 15, the extension bit (no fields exist past 14)"
        )
    if not allow_reserved:
        bad = mask & VN100_RESERVED_COMMON_BITS
        if bad:
            names = ", ".join(
                f"bit {b} ({COMMON_FIELDS[b].name})" for b in range(15) if bad >> b & 1
            )
            raise VectorNavProtocolError(
                f"field mask {mask:#06x} requests Common-group bits reserved on the VN-100: {names}"
            )
    return mask


# --------------------------------------------------------------------------------------------
# Decoded frame
# --------------------------------------------------------------------------------------------


@record
class VnFrame:
    """One decoded Common-group (0x01) binary frame. Fields the mask did not select are None.

    Units and frames are the sensor's: the quaternion is (x, y, z, w), scalar last; YPR is the
    3-2-1 Euler sequence in degrees; rates in rad/s, accelerations in m/s^2, all body frame.
    ``raw`` is the whole frame, sync byte to CRC.
    """

    mask: int
    raw: bytes
    time_startup_ns: int | None = None
    time_gps_ns: int | None = None
    time_syncin_ns: int | None = None
    ypr_deg: Vec3 | None = None
    quaternion_xyzw: Quat | None = None
    angular_rate_rad_s: Vec3 | None = None
    position_lla: Vec3 | None = None
    velocity_ned_m_s: Vec3 | None = None
    accel_m_s2: Vec3 | None = None
    imu_accel_m_s2: Vec3 | None = None
    imu_gyro_rad_s: Vec3 | None = None
    mag_gauss: Vec3 | None = None
    temperature_c: float | None = None
    pressure_kpa: float | None = None
    delta_time_s: float | None = None
    delta_theta_deg: Vec3 | None = None
    delta_velocity_m_s: Vec3 | None = None
    vpe_status: int | None = None
    sync_in_count: int | None = None
    time_gps_pps_ns: int | None = None


# Attribute order of VnFrame after (mask, raw): positional arguments of the builder.
_FRAME_ATTRS: Final[tuple[str, ...]] = tuple(
    attr for bit in range(15) for attr, _ in COMMON_FIELDS[bit].parts
)
_ATTR_INDEX: Final[Mapping[str, int]] = {a: i for i, a in enumerate(_FRAME_ATTRS)}
_ALL_ATTRS: Final[frozenset[str]] = frozenset(_FRAME_ATTRS)


@dataclass(frozen=True, slots=True)
class _Layout:
    """Precompiled codec of one Common mask: the payload ``struct.Struct`` and a builder."""

    mask: int
    payload: struct.Struct
    frame_len: int
    # (attribute, count; 0 = scalar) in wire order, for the encoder
    parts: tuple[tuple[str, int], ...]
    # (unpacked payload values, raw frame) -> VnFrame
    build: Callable[[tuple[Any, ...], bytes], VnFrame]
    # where TimeStartup, Quaternion, AngularRate and Accel start in the unpacked values
    # (-1: not in the mask), for BinaryStreamParser.take_whole's callers
    imu_at: tuple[int, int, int, int]


def _compile_builder(mask: int, slots: Sequence[tuple[int, int, int]]) -> Callable[..., VnFrame]:
    """Generate the VnFrame constructor of one mask (as :mod:`dataclasses` generates __init__).

    The frozen dataclass ``__init__`` costs ~2.6 µs for 22 fields (one object.__setattr__
    each); setting the slots through their member descriptors, with every index and slice
    resolved in advance, costs ~1.4 µs. The result is an ordinary, fully initialised VnFrame.
    """
    source = ["None"] * len(_FRAME_ATTRS)
    for idx, start, count in slots:
        source[idx] = f"v[{start}]" if count == 0 else f"v[{start}:{start + count}]"
    ns: dict[str, Any] = {
        "_new": object.__new__,
        "_cls": VnFrame,
        "_s_mask": VnFrame.__dict__["mask"].__set__,
        "_s_raw": VnFrame.__dict__["raw"].__set__,
    }
    lines = [
        "def build(v, raw):",
        "    o = _new(_cls)",
        f"    _s_mask(o, {mask})",
        "    _s_raw(o, raw)",
    ]
    for i, attr in enumerate(_FRAME_ATTRS):
        ns[f"_s{i}"] = VnFrame.__dict__[attr].__set__
        lines.append(f"    _s{i}(o, {source[i]})")
    lines.append("    return o")
    exec("\n".join(lines), ns)  # generated from the constant field table only
    build: Callable[..., VnFrame] = ns["build"]
    return build


def _build_layout(mask: int) -> _Layout:
    fmt = "<"
    slots: list[tuple[int, int, int]] = []
    parts: list[tuple[str, int]] = []
    vi = 0
    for bit in range(15):
        if mask >> bit & 1:
            f = COMMON_FIELDS[bit]
            fmt += f.fmt
            for attr, count in f.parts:
                slots.append((_ATTR_INDEX[attr], vi, count))
                parts.append((attr, count))
                vi += max(count, 1)
    payload = struct.Struct(fmt)
    start = {_FRAME_ATTRS[idx]: vi for idx, vi, _ in slots}
    imu_at = (
        start.get("time_startup_ns", -1),
        start.get("quaternion_xyzw", -1),
        start.get("angular_rate_rad_s", -1),
        start.get("accel_m_s2", -1),
    )
    return _Layout(
        mask, payload, 4 + payload.size + 2, tuple(parts), _compile_builder(mask, slots), imu_at
    )


_LAYOUTS: dict[int, _Layout] = {}
_LAYOUT_CACHE_MAX: Final = 1024  # garbage can produce any of 32767 masks; cache the first ones


def _layout(mask: int) -> _Layout | None:
    """The codec for a Common mask (any of bits 0-14), or None for 0 or bit 15 set."""
    lay = _LAYOUTS.get(mask)
    if lay is None:
        if not 0 < mask < 0x8000:
            return None
        lay = _build_layout(mask)
        if len(_LAYOUTS) < _LAYOUT_CACHE_MAX:
            _LAYOUTS[mask] = lay
    return lay


# Payload bytes of the Common fields selected by one mask byte (low: bits 0-7, high: 8-14), so
# that a frame length costs two lookups and no codec is compiled for a false sync in garbage.
_SIZES_LOW: Final = tuple(
    sum(COMMON_FIELDS[b].size for b in range(8) if m >> b & 1) for m in range(256)
)
_SIZES_HIGH: Final = tuple(
    sum(COMMON_FIELDS[8 + b].size for b in range(7) if m >> b & 1) for m in range(128)
)


def common_frame_length(mask: int) -> int | None:
    """Total bytes (sync to CRC) of a Common-only frame with this mask; None if impossible."""
    if not 0 < mask < 0x8000:
        return None
    return 6 + _SIZES_LOW[mask & 0xFF] + _SIZES_HIGH[mask >> 8]


def _frame_from(lay: _Layout, buf: bytes | bytearray | memoryview, pos: int) -> VnFrame:
    return lay.build(lay.payload.unpack_from(buf, pos + 4), bytes(buf[pos : pos + lay.frame_len]))


def decode_common_frame(frame: bytes | bytearray | memoryview) -> VnFrame | None:
    """Decode one complete Common-group frame (sync to CRC, nothing more); None if invalid.

    Accepts any Common field set, the length being computed from the mask. Never raises.
    """
    n = len(frame)
    if n < 6 or frame[0] != SYNC_BYTE or frame[1] != GROUP_COMMON:
        return None
    mask = frame[2] | frame[3] << 8
    if common_frame_length(mask) != n or binascii.crc_hqx(frame[1:], 0) != 0:
        return None
    lay = _layout(mask)
    assert lay is not None
    return _frame_from(lay, frame, 0)


def encode_common(
    fields: Mapping[str, Sequence[float] | float | int],
    mask: int,
    *,
    allow_reserved: bool = False,
) -> bytes:
    """Encode one Common-group frame: 0xFA, 0x01, LE uint16 mask, LE payload, BE CRC.

    ``fields`` maps :class:`VnFrame` attribute names (``"time_startup_ns"``,
    ``"quaternion_xyzw"``, ``"imu_accel_m_s2"``, ...) to values: a sequence of the right length
    for vectors, a number for scalars (ints for the uint fields). Keys for fields the mask does
    not select are allowed and left out; unknown keys, missing or mis-sized values, values a
    float32/uint cannot hold, and a bad mask raise :class:`VectorNavProtocolError`.
    """
    validate_common_mask(mask, allow_reserved=allow_reserved)
    unknown = set(fields) - _ALL_ATTRS
    if unknown:
        raise VectorNavProtocolError(
            f"unknown Common field name(s) {sorted(unknown)}; valid: {list(_FRAME_ATTRS)}"
        )
    lay = _layout(mask)
    assert lay is not None  # validated above
    flat: list[float | int] = []
    for attr, count in lay.parts:
        if attr not in fields:
            raise VectorNavProtocolError(f"mask {mask:#06x} selects {attr!r}, not given")
        val = fields[attr]
        if count == 0:
            if isinstance(val, (int, float)):
                flat.append(val)
                continue
            raise VectorNavProtocolError(f"{attr!r} must be a number, got {val!r}")
        if isinstance(val, (int, float)) or len(val) != count:
            raise VectorNavProtocolError(f"{attr!r} needs {count} values, got {val!r}")
        flat.extend(val)
    try:
        payload = lay.payload.pack(*flat)
    except (struct.error, OverflowError, TypeError) as err:
        raise VectorNavProtocolError(f"cannot pack fields for mask {mask:#06x}: {err}") from err
    body = bytes((GROUP_COMMON, mask & 0xFF, mask >> 8)) + payload
    return bytes((SYNC_BYTE,)) + body + binascii.crc_hqx(body, 0).to_bytes(2, "big")


# --------------------------------------------------------------------------------------------
# Incremental stream parser (binary frames with interleaved ASCII lines)
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class ParserStats:
    """Counters of a :class:`BinaryStreamParser` (monotonic, never reset by the parser).

    * ``frames``: valid Common frames returned.
    * ``crc_failures``: complete, well-formed frame candidates whose CRC did not match.
    * ``unsupported_groups``: CRC-valid frames of another group set, skipped whole.
    * ``bytes_skipped``: bytes discarded as not part of any frame or ASCII line.
    * ``resyncs``: runs of skipped bytes, i.e. times the parser lost and regained sync.
    * ``ascii_lines``: ``$VN...`` lines extracted; ``ascii_dropped``: lines lost because the
      line queue was full (the oldest go first).
    """

    frames: int = 0
    crc_failures: int = 0
    unsupported_groups: int = 0
    bytes_skipped: int = 0
    resyncs: int = 0
    ascii_lines: int = 0
    ascii_dropped: int = 0


_NEED: Final = 0  # candidate incomplete: wait for more bytes
_BAD: Final = -1  # not a frame header: slide one byte
_DOLLAR: Final = 0x24
_ASCII_BODY: Final = re.compile(rb"\$VN[\x20-\x7e]*")
#: Longest ASCII line accepted; the VN-100 input and reply lines are well under 256 chars.
MAX_ASCII_LINE: Final = 256


def _candidate_length(buf: bytearray, pos: int, n: int) -> int:
    """Length of the frame whose sync byte is at ``pos``; _NEED or _BAD when not known."""
    if n - pos < 2:
        return _NEED
    groups = buf[pos + 1]
    if groups == GROUP_COMMON:
        if n - pos < 4:
            return _NEED
        length = common_frame_length(buf[pos + 2] | buf[pos + 3] << 8)
        return _BAD if length is None else length
    if groups == 0 or groups & 0x80:  # no group, or an extension byte (groups 8+): unknown
        return _BAD
    length = 2
    payload = 0
    for g in range(7):
        if groups >> g & 1:
            if n - pos < length + 2:
                return _NEED
            word = buf[pos + length] | buf[pos + length + 1] << 8
            length += 2
            if word == 0 or word & 0x8000:
                return _BAD
            sizes = _GROUP_FIELD_LEN[g]
            for b in range(15):
                if word >> b & 1:
                    if sizes[b] == 0:
                        return _BAD
                    payload += sizes[b]
    return length + payload + 2


class BinaryStreamParser:
    """Incremental parser of a VN-100 serial stream: binary frames and ``$VN...`` lines.

    ``feed(data)`` returns the Common-group frames completed by ``data``, in order; ASCII lines
    (replies such as ``$VNWRG,...``/``$VNERR,...`` or async ``$VNYMR,...`` output, which the
    sensor sends between frames) are queued and handed out by :meth:`pop_ascii_lines`, without
    their CR LF and without checking their checksum (:func:`parse_reply` does that).

    Resynchronisation: bytes before the next 0xFA or ``$`` are skipped. At a 0xFA the frame
    length follows from the group byte and mask(s); when complete, the CRC decides: a match
    consumes the frame, a mismatch slides by one byte. An incomplete candidate is abandoned
    early (slide) when a complete valid frame already follows it in the buffer, so a false
    sync in garbage delays real frames by at most one frame. Each step consumes at least one
    byte or stops for more input, so ``feed`` ends; it never raises; the buffer never holds
    more than ``max_buffer`` bytes (input is processed in chunks).
    """

    def __init__(self, *, max_buffer: int = 4096, max_ascii_lines: int = 64) -> None:
        if max_buffer < 2 * MAX_FRAME_LEN:
            raise VectorNavProtocolError(
                f"max_buffer must be >= {2 * MAX_FRAME_LEN} bytes, got {max_buffer}"
            )
        if max_ascii_lines < 1:
            raise VectorNavProtocolError(f"max_ascii_lines must be >= 1, got {max_ascii_lines}")
        self._buf = bytearray()
        self._max_buffer = max_buffer
        self._lines: deque[str] = deque()
        self._max_lines = max_ascii_lines
        self._skipping = False
        self.stats = ParserStats()

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame or line."""
        return len(self._buf)

    @property
    def max_buffer(self) -> int:
        """The bound on :attr:`buffered`."""
        return self._max_buffer

    def pop_ascii_lines(self) -> list[str]:
        """Return and forget the ASCII lines collected so far, oldest first."""
        out = list(self._lines)
        self._lines.clear()
        return out

    def reset(self) -> None:
        """Drop buffered bytes and queued lines (e.g. after reopening the port). Keeps stats."""
        self._buf.clear()
        self._lines.clear()
        self._skipping = False

    def take_whole(
        self, data: bytes | bytearray
    ) -> tuple[tuple[int, int, int, int], tuple[Any, ...]] | None:
        """The usual read, without a VnFrame: with nothing buffered, ``data`` exactly one valid
        Common frame of a mask seen before. Returns where TimeStartup, Quaternion, AngularRate
        and Accel start in its unpacked payload (-1: not in the mask) and the payload, counted
        as :meth:`feed` counts a frame. Otherwise None, nothing consumed or counted: then
        :meth:`feed` the bytes."""
        if self._buf or len(data) < 6 or data[0] != SYNC_BYTE or data[1] != GROUP_COMMON:
            return None
        lay = _LAYOUTS.get(data[2] | data[3] << 8)
        if lay is None or lay.frame_len != len(data) or binascii.crc_hqx(data[1:], 0) != 0:
            return None
        self.stats.frames += 1
        self._skipping = False
        return lay.imu_at, lay.payload.unpack_from(data, 4)

    def feed(self, data: bytes | bytearray | memoryview) -> list[VnFrame]:
        """Add received bytes; return the Common frames they complete, oldest first."""
        frames: list[VnFrame] = []
        mv = data if isinstance(data, (bytes, bytearray)) else memoryview(data).cast("B")
        if len(self._buf) + len(mv) <= self._max_buffer:  # the usual case: one pass
            self._buf += mv
            self._process(frames)
            return frames
        i = 0
        while i < len(mv):
            room = self._max_buffer - len(self._buf)
            self._buf += mv[i : i + room]
            i += room
            self._process(frames)
        return frames

    # -- internals -----------------------------------------------------------------------

    def _skip(self, count: int) -> None:
        self.stats.bytes_skipped += count
        if not self._skipping:
            self._skipping = True
            self.stats.resyncs += 1

    def _process(self, frames: list[VnFrame]) -> None:
        buf = self._buf
        n = len(buf)
        pos = 0
        stats = self.stats
        layouts = _LAYOUTS
        crc = binascii.crc_hqx
        while pos < n:
            c = buf[pos]
            if c == SYNC_BYTE:
                # Fast path: a complete, valid Common frame of a cached mask.
                if n - pos >= 4 and buf[pos + 1] == GROUP_COMMON:
                    lay = layouts.get(buf[pos + 2] | buf[pos + 3] << 8)
                    if lay is not None:
                        end = pos + lay.frame_len
                        if end <= n and crc(buf[pos + 1 : end], 0) == 0:
                            frames.append(
                                lay.build(
                                    lay.payload.unpack_from(buf, pos + 4), bytes(buf[pos:end])
                                )
                            )
                            stats.frames += 1
                            self._skipping = False
                            pos = end
                            continue
                length = _candidate_length(buf, pos, n)
                if length == _BAD:
                    self._skip(1)
                    pos += 1
                    continue
                if length == _NEED or pos + length > n:
                    if length > self._max_buffer or self._valid_frame_after(pos, n):
                        self._skip(1)
                        pos += 1
                        continue
                    break  # wait for the rest
                if crc(buf[pos + 1 : pos + length], 0) != 0:
                    stats.crc_failures += 1
                    self._skip(1)
                    pos += 1
                    continue
                if buf[pos + 1] == GROUP_COMMON:
                    lay = _layout(buf[pos + 2] | buf[pos + 3] << 8)
                    assert lay is not None
                    frames.append(_frame_from(lay, buf, pos))
                    stats.frames += 1
                else:
                    stats.unsupported_groups += 1
                self._skipping = False
                pos += length
            elif c == _DOLLAR:
                step = self._try_line(buf, pos, n)
                if step == _NEED:
                    break
                if step == _BAD:
                    self._skip(1)
                    pos += 1
                else:
                    self._skipping = False
                    pos = step
            else:
                j = buf.find(SYNC_BYTE, pos)
                k = buf.find(_DOLLAR, pos, n if j < 0 else j)
                nxt = k if k >= 0 else (j if j >= 0 else n)
                self._skip(nxt - pos)
                pos = nxt
        del buf[:pos]

    def _valid_frame_after(self, pos: int, n: int) -> bool:
        """True if a complete, CRC-valid frame starts somewhere in buf[pos+1:n]."""
        buf = self._buf
        q = buf.find(SYNC_BYTE, pos + 1)
        while q >= 0:
            length = _candidate_length(buf, q, n)
            if length > 0 and q + length <= n and binascii.crc_hqx(buf[q + 1 : q + length], 0) == 0:
                return True
            q = buf.find(SYNC_BYTE, q + 1)
        return False

    def _try_line(self, buf: bytearray, pos: int, n: int) -> int:
        """End of the ``$VN...`` line at ``pos`` (queued), or _NEED / _BAD."""
        head = bytes(buf[pos : pos + 3])
        if len(head) < 3:
            return _NEED if b"$VN".startswith(head) else _BAD
        m = _ASCII_BODY.match(buf, pos, min(n, pos + MAX_ASCII_LINE))
        if m is None:
            return _BAD
        stop = m.end()
        if stop >= n:
            return _NEED if stop - pos < MAX_ASCII_LINE else _BAD
        term = buf[stop]
        if term == 0x0A:  # LF
            end = stop + 1
        elif term == 0x0D:  # CR, normally followed by LF
            if stop + 1 >= n:
                return _NEED
            end = stop + 2 if buf[stop + 1] == 0x0A else stop + 1
        else:
            return _BAD  # a non-printable byte inside: the '$' was not a line start
        if len(self._lines) >= self._max_lines:
            self._lines.popleft()
            self.stats.ascii_dropped += 1
        self._lines.append(buf[pos:stop].decode("ascii"))
        self.stats.ascii_lines += 1
        return end


# --------------------------------------------------------------------------------------------
# ASCII commands and replies
# --------------------------------------------------------------------------------------------


class VnErrorCode(IntEnum):
    """``$VNERR,nn`` codes (UM004 sec. 4.5; the VN-100 uses the same table)."""

    HARD_FAULT = 1
    SERIAL_BUFFER_OVERFLOW = 2
    INVALID_CHECKSUM = 3
    INVALID_COMMAND = 4
    NOT_ENOUGH_PARAMETERS = 5
    TOO_MANY_PARAMETERS = 6
    INVALID_PARAMETER = 7
    INVALID_REGISTER = 8
    UNAUTHORIZED_ACCESS = 9
    WATCHDOG_RESET = 10
    OUTPUT_BUFFER_OVERFLOW = 11
    INSUFFICIENT_BAUD_RATE = 12


def build_command(body: str, *, checksum: bool = True) -> bytes:
    """``$<body>*<XOR>\\r\\n``; with ``checksum=False`` the sensor's ``*XX`` bypass instead."""
    try:
        raw = body.encode("ascii")
    except UnicodeEncodeError as err:
        raise VectorNavProtocolError(f"command body must be ASCII: {body!r}") from err
    if any(c in body for c in "$*\r\n"):
        raise VectorNavProtocolError(f"command body may not contain $, *, CR or LF: {body!r}")
    cs = f"{ascii_checksum(raw):02X}" if checksum else "XX"
    return b"$" + raw + b"*" + cs.encode("ascii") + b"\r\n"


def _check_register(register: int) -> None:
    if isinstance(register, bool) or not isinstance(register, int) or not 0 <= register <= 255:
        raise VectorNavProtocolError(f"register must be an int in 0..255, got {register!r}")


def build_write_register(
    register: int, values: Sequence[str | int], *, checksum: bool = True
) -> bytes:
    """``$VNWRG,<register as 2+ digits>,<values...>*CS\\r\\n``; ints are written in decimal."""
    _check_register(register)
    body = ",".join([f"VNWRG,{register:02d}", *(str(v) for v in values)])
    return build_command(body, checksum=checksum)


def build_read_register(register: int, *, checksum: bool = True) -> bytes:
    """``$VNRRG,<register as 2+ digits>*CS\\r\\n``."""
    _check_register(register)
    return build_command(f"VNRRG,{register:02d}", checksum=checksum)


def build_async_output_off() -> bytes:
    """``$VNWRG,06,0*6C``: set register 6 (ASCII async output type) to 0, i.e. off."""
    return build_write_register(REG_ASYNC_OUTPUT_TYPE, [0])


def build_error(code: int) -> bytes:
    """``$VNERR,<code as 2 digits>*CS\\r\\n``, as the sensor sends it."""
    return build_command(f"VNERR,{code:02d}")


_DEC: Final = re.compile(r"[0-9]{1,5}")
_HEX2: Final = re.compile(r"[0-9A-Fa-f]{1,2}")
_HEX4: Final = re.compile(r"[0-9A-Fa-f]{1,4}")


@dataclass(frozen=True, slots=True)
class BinaryOutputConfig:
    """Contents of register 75 (binary output 1) for a Common-group-only message.

    ``async_mode``: 0 off, 1 serial port 1, 2 port 2, 3 both. ``rate_divisor``: output rate is
    800 Hz / divisor; 0 means no periodic output (poll only, UM001 p.56). ``fields``: the
    Common field mask. Construction validates (raises :class:`VectorNavProtocolError`);
    :meth:`from_values` parses wire text and never raises.
    """

    async_mode: int
    rate_divisor: int
    fields: int

    def __post_init__(self) -> None:
        if self.async_mode not in (0, 1, 2, 3):
            raise VectorNavProtocolError(f"async_mode must be 0..3, got {self.async_mode!r}")
        if (
            isinstance(self.rate_divisor, bool)
            or not isinstance(self.rate_divisor, int)
            or not 0 <= self.rate_divisor <= 0xFFFF
        ):
            raise VectorNavProtocolError(
                f"rate_divisor must be an int in 0..65535, got {self.rate_divisor!r}"
            )
        validate_common_mask(self.fields)

    @property
    def groups(self) -> int:
        """The group byte: always the Common group, 0x01."""
        return GROUP_COMMON

    @property
    def rate_hz(self) -> float:
        """Output rate in Hz (800 / divisor), 0 when the async mode or the divisor is 0."""
        if self.async_mode == 0 or self.rate_divisor == 0:
            return 0.0
        return IMU_RATE_HZ / self.rate_divisor

    def values(self, *, zero_pad: bool = True) -> tuple[str, ...]:
        """Register values as text: groups and fields in hex, zero-padded to 2/4 digits."""
        if zero_pad:
            groups, fields = f"{GROUP_COMMON:02X}", f"{self.fields:04X}"
        else:
            groups, fields = f"{GROUP_COMMON:X}", f"{self.fields:X}"
        return (str(self.async_mode), str(self.rate_divisor), groups, fields)

    def command(
        self, register: int = REG_BINARY_OUTPUT_1, *, zero_pad: bool = True, checksum: bool = True
    ) -> bytes:
        """The ``$VNWRG,75,...`` command writing this configuration."""
        return build_write_register(register, self.values(zero_pad=zero_pad), checksum=checksum)

    @classmethod
    def from_values(cls, values: Sequence[str]) -> BinaryOutputConfig | None:
        """Parse register values ("mode", "divisor", "groups hex", "fields hex"), numerically.

        None when the text is not a valid Common-only configuration. Never raises.
        """
        if len(values) != 4:
            return None
        mode, div, groups, fields = (v.strip() for v in values)
        if not (
            _DEC.fullmatch(mode)
            and _DEC.fullmatch(div)
            and _HEX2.fullmatch(groups)
            and _HEX4.fullmatch(fields)
        ):
            return None
        if int(groups, 16) != GROUP_COMMON:
            return None
        try:
            return cls(int(mode), int(div), int(fields, 16))
        except VectorNavProtocolError:
            return None


@dataclass(frozen=True, slots=True)
class RegisterReply:
    """A checksum-verified ``$VNWRG,...`` echo (``write``) or ``$VNRRG,...`` read reply."""

    write: bool
    register: int
    values: tuple[str, ...]

    def binary_output(self) -> BinaryOutputConfig | None:
        """The register-75..77 contents as a config (compared numerically), else None."""
        if self.register not in (75, 76, 77):
            return None
        return BinaryOutputConfig.from_values(self.values)

    def confirms(self, register: int, config: BinaryOutputConfig) -> bool:
        """True if this reply reports ``config`` in ``register`` (numbers, not strings)."""
        return self.register == register and self.binary_output() == config


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """A checksum-verified ``$VNERR,nn`` reply; ``code`` kept even when not in the table."""

    code: int

    @property
    def error(self) -> VnErrorCode | None:
        """The known error, or None for a code outside 1..12."""
        try:
            return VnErrorCode(self.code)
        except ValueError:
            return None

    @property
    def description(self) -> str:
        """Readable name, e.g. ``"INVALID_CHECKSUM (03)"``."""
        err = self.error
        return f"{err.name if err else 'UNKNOWN'} ({self.code:02d})"


@dataclass(frozen=True, slots=True)
class AsyncOutput:
    """A checksum-verified line of any other kind, e.g. ``$VNYMR,...`` async output."""

    header: str
    values: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class InvalidLine:
    """A line that failed to parse; ``bad_checksum`` tells a checksum mismatch apart."""

    line: str
    reason: str
    bad_checksum: bool = False


VnReply = RegisterReply | ErrorReply | AsyncOutput | InvalidLine

_SENTENCE: Final = re.compile(r"\$(VN[A-Z]{3})((?:,[^,*$]*)*)\*([0-9A-Fa-f]{2}|XX)")


def _split_sentence(line: str, accept_unchecked: bool) -> tuple[str, tuple[str, ...]] | InvalidLine:
    text = line.strip()
    m = _SENTENCE.fullmatch(text)
    if m is None:
        return InvalidLine(line, "not a $VNxxx,...*CS sentence")
    cmd, rest, cs = m.group(1), m.group(2), m.group(3)
    if cs == "XX":
        if not accept_unchecked:
            return InvalidLine(line, "checksum bypass *XX not accepted here", bad_checksum=True)
    elif int(cs, 16) != ascii_checksum(text[1 : text.index("*")]):
        return InvalidLine(line, f"checksum {cs} does not match the sentence", bad_checksum=True)
    fields = tuple(f.strip() for f in rest[1:].split(",")) if rest else ()
    return cmd, fields


def parse_reply(line: str | bytes, *, accept_unchecked: bool = False) -> VnReply:
    """Parse one ASCII line from the sensor (with or without CR LF). Never raises.

    The checksum is verified (``*XX`` only if ``accept_unchecked``). ``$VNWRG``/``$VNRRG``
    become :class:`RegisterReply` with the register as an int, ``$VNERR`` an
    :class:`ErrorReply`, any other ``$VNxxx`` an :class:`AsyncOutput`.
    """
    if isinstance(line, (bytes, bytearray)):
        try:
            line = bytes(line).decode("ascii")
        except UnicodeDecodeError:
            return InvalidLine(repr(line), "not ASCII")
    split = _split_sentence(line, accept_unchecked)
    if isinstance(split, InvalidLine):
        return split
    cmd, fields = split
    if cmd in ("VNWRG", "VNRRG"):
        if not fields or not _DEC.fullmatch(fields[0]):
            return InvalidLine(line, f"{cmd} without a numeric register")
        return RegisterReply(cmd == "VNWRG", int(fields[0]), fields[1:])
    if cmd == "VNERR":
        if len(fields) != 1 or not _DEC.fullmatch(fields[0]):
            return InvalidLine(line, "VNERR without a numeric code")
        return ErrorReply(int(fields[0]))
    return AsyncOutput(cmd, fields)


def parse_command(
    line: str | bytes, *, accept_unchecked: bool = True
) -> tuple[str, tuple[str, ...]] | InvalidLine:
    """Sensor side: split a received command into (command, fields), e.g. ("VNWRG", ("75",
    "1", ...)); ``*XX`` accepted by default, as the sensor does. Never raises."""
    if isinstance(line, (bytes, bytearray)):
        try:
            line = bytes(line).decode("ascii")
        except UnicodeDecodeError:
            return InvalidLine(repr(line), "not ASCII")
    return _split_sentence(line, accept_unchecked)


def _fmt(values: Sequence[float], spec: str) -> list[str]:
    return [format(v, spec) for v in values]


def format_ypr_values(ypr_deg: Sequence[float]) -> str:
    """The ``$VNYPR`` payload: yaw, pitch, roll as ``+006.380`` (deg), UM004 p.36 example."""
    return ",".join(_fmt(ypr_deg, "+08.3f"))


def format_ymr_values(
    ypr_deg: Sequence[float],
    mag_gauss: Sequence[float],
    accel_m_s2: Sequence[float],
    gyro_rad_s: Sequence[float],
) -> str:
    """The register-27 / ``$VNYMR`` payload in the sensor's number formats (UM001 p.94)."""
    return ",".join(
        _fmt(ypr_deg, "+08.3f")
        + _fmt(mag_gauss, "+07.4f")
        + _fmt(accel_m_s2, "+07.3f")
        + _fmt(gyro_rad_s, "+09.6f")
    )
