"""DroneCAN (UAVCAN v0) codec for the four messages the rig exchanges with its CAN nodes.

Wire format (CAN 2.0B, 29-bit extended identifier, classic frames of at most 8 data bytes)::

    CAN id (message frame)
      bits 28..24  priority, 0 (highest) .. 31 (lowest)
      bits 23..8   data type id (16 bits), e.g. 1030 = 0x0406 for esc.RawCommand
      bit  7       service-not-message: 0 for a message (service frames are ignored here)
      bits 6..0    source node id, 1..127 (0 = anonymous, ignored here)

    last data byte of every frame = tail byte
      bit 7  start of transfer (SOT)
      bit 6  end of transfer (EOT)
      bit 5  toggle: 0 on the first frame of a transfer, alternating afterwards
      bits 4..0  transfer id, 0..31, incremented (mod 32) by the publisher per transfer

A transfer whose payload fits in 7 bytes is one frame with SOT=EOT=1. A longer payload is
split into 7-byte chunks after prepending the 16-bit *transfer CRC* in little-endian order;
the CRC is CRC-16-CCITT (poly 0x1021, init 0xFFFF, no reflection, no final xor) over the
data type signature (8 bytes, little endian) followed by the payload. Every non-final frame of
a multi-frame transfer carries exactly 7 payload bytes + tail.

Payload bit packing (DSDL v0): fields are written one after another into a bit stream, most
significant bit of each byte first. A field of N bits is emitted in little-endian byte order:
first its low 8 bits, then the next 8 bits, ..., finally the top N mod 8 bits. The last field
of a message, if it is a dynamic array of elements of >= 8 bits, is written without its
length prefix ("tail array optimisation"); the receiver infers the length from the payload
size. Byte-aligned fields are therefore plain little-endian values (``struct`` ``'<'``).

Messages (units in the field names):

* ``uavcan.equipment.esc.RawCommand`` 1030, signature 0x217F5C87D7EC951D:
  ``int14[<=20] cmd`` (tail array) -- 4 commands pack into 56 bits = one frame.
* ``uavcan.equipment.esc.Status`` 1034, signature 0xA9AF28AEA2FBB254: 14 bytes =
  u32 error_count, f16 voltage V, f16 current A, f16 temperature K, int18 rpm,
  uint7 power_rating_pct, uint5 esc_index (+2 pad bits).
* ``uavcan.equipment.air_data.RawAirData`` 1027, signature 0xC77DF38BA122F5DA: 17..49 bytes =
  u8 flags, f32 static_pressure Pa, f32 differential_pressure Pa, f16 static pressure sensor
  temperature K, f16 differential pressure sensor temperature K, f16 static air temperature K,
  f16 pitot temperature K, ``float16[<=16] covariance`` (tail array).
* ``uavcan.protocol.NodeStatus`` 341, signature 0x0F0868D0C1A7C6F1: 7 bytes = u32 uptime_sec,
  uint2 health, uint3 mode, uint3 sub_mode, u16 vendor_specific_status_code.

The ``dronecan`` package is the reference implementation (``encode_reference``,
``decode_transfer_reference``, ``Decoder(reference=True)``). The default paths are
hand-written with ``struct``/integer arithmetic because the library costs tens of
microseconds per frame; tests check them bit-exact against the library.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Final, SupportsFloat, SupportsIndex, TypeAlias

import can

from control.record import record

__all__ = [
    "PRIORITY_HIGH",
    "PRIORITY_HIGHEST",
    "PRIORITY_LOW",
    "PRIORITY_LOWEST",
    "PRIORITY_MEDIUM",
    "Decoded",
    "Decoder",
    "DecoderStats",
    "EscStatus",
    "Message",
    "NodeStatus",
    "RawAirData",
    "RawCommand",
    "decode_payload",
    "decode_payload_reference",
    "decode_transfer_reference",
    "encode",
    "encode_reference",
    "message_type",
    "raw_command_can_id",
    "raw_command_data",
    "transfer_crc",
]

# Priority levels as named by libcanard (lower value wins arbitration).
PRIORITY_HIGHEST: Final = 0
PRIORITY_HIGH: Final = 8
PRIORITY_MEDIUM: Final = 16
PRIORITY_LOW: Final = 24
PRIORITY_LOWEST: Final = 31

_CAN_EFF_MASK: Final = 0x1FFFFFFF
_SERVICE_BIT: Final = 0x80
_SOT: Final = 0x80
_EOT: Final = 0x40
_TOGGLE: Final = 0x20
_TID_MASK: Final = 0x1F


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


@record
class RawCommand:
    """``uavcan.equipment.esc.RawCommand``: one normalised setpoint per ESC.

    ``cmd[i]`` is an int14 in -8192..8191 for the ESC with ``esc_index == i``; 0 = stop,
    positive = forward rotation, 8191 = full throttle. At most 20 entries.
    """

    DATA_TYPE_ID: ClassVar[int] = 1030
    SIGNATURE: ClassVar[int] = 0x217F5C87D7EC951D
    MAX_LEN: ClassVar[int] = 20
    CMD_MIN: ClassVar[int] = -8192
    CMD_MAX: ClassVar[int] = 8191

    cmd: tuple[int, ...]


@record
class EscStatus:
    """``uavcan.equipment.esc.Status``: telemetry of one ESC. Unknown floats are NaN.

    ``esc_index`` (0..31) matches the index into ``RawCommand.cmd``; ``error_count`` (u32)
    resets when the motor restarts; ``current_A`` is negative under regenerative braking;
    ``rpm`` is an int18 with the RawCommand sign convention; ``power_rating_pct`` is 0..127 %.
    The three floats travel as IEEE float16 (about 3 significant digits, max 65504).
    """

    DATA_TYPE_ID: ClassVar[int] = 1034
    SIGNATURE: ClassVar[int] = 0xA9AF28AEA2FBB254

    esc_index: int
    error_count: int
    voltage_V: float
    current_A: float
    temperature_K: float
    rpm: int
    power_rating_pct: int


@dataclass(frozen=True, slots=True, kw_only=True)
class RawAirData:
    """``uavcan.equipment.air_data.RawAirData`` from a pitot / differential-pressure node.

    Keyword-only because the DSDL order (static before differential pressure) differs from
    the order in which people usually think of an airspeed probe. Pressures in Pa (float32),
    temperatures in K (float16). Unused fields are NaN; ArduPilot AP_Periph airspeed nodes
    send ``static_pressure_Pa`` = NaN and fill ``static_air_temperature_K``. ``flags`` holds the
    heater bits ``FLAG_HEATER_*``. ``covariance`` has 0..16 float16 entries (diagonal order:
    static pressure, differential pressure, static air temperature, pitot temperature).
    """

    DATA_TYPE_ID: ClassVar[int] = 1027
    SIGNATURE: ClassVar[int] = 0xC77DF38BA122F5DA
    FLAG_HEATER_AVAILABLE: ClassVar[int] = 1
    FLAG_HEATER_WORKING: ClassVar[int] = 2
    FLAG_HEATER_OVERCURRENT: ClassVar[int] = 4
    FLAG_HEATER_OPENCIRCUIT: ClassVar[int] = 8
    MAX_COVARIANCE_LEN: ClassVar[int] = 16

    flags: int = 0
    differential_pressure_Pa: float = math.nan
    static_pressure_Pa: float = math.nan
    static_air_temperature_K: float = math.nan
    pitot_temperature_K: float = math.nan
    differential_pressure_sensor_temperature_K: float = math.nan
    static_pressure_sensor_temperature_K: float = math.nan
    covariance: tuple[float, ...] = ()


@record
class NodeStatus:
    """``uavcan.protocol.NodeStatus``, published by every node at 1..500 Hz.

    ``uptime_sec`` (u32, s), ``health`` (0..3, ``HEALTH_*``), ``mode`` (0..7, ``MODE_*``),
    ``sub_mode`` (0..7, normally 0), ``vendor_specific_status_code`` (u16).
    """

    DATA_TYPE_ID: ClassVar[int] = 341
    SIGNATURE: ClassVar[int] = 0x0F0868D0C1A7C6F1
    HEALTH_OK: ClassVar[int] = 0
    HEALTH_WARNING: ClassVar[int] = 1
    HEALTH_ERROR: ClassVar[int] = 2
    HEALTH_CRITICAL: ClassVar[int] = 3
    MODE_OPERATIONAL: ClassVar[int] = 0
    MODE_INITIALIZATION: ClassVar[int] = 1
    MODE_MAINTENANCE: ClassVar[int] = 2
    MODE_SOFTWARE_UPDATE: ClassVar[int] = 3
    MODE_OFFLINE: ClassVar[int] = 7

    uptime_sec: int
    health: int = 0
    mode: int = 0
    sub_mode: int = 0
    vendor_specific_status_code: int = 0


Message: TypeAlias = RawCommand | EscStatus | RawAirData | NodeStatus

_MESSAGE_TYPES: Final[dict[int, type[Message]]] = {
    t.DATA_TYPE_ID: t for t in (RawCommand, EscStatus, RawAirData, NodeStatus)
}


def message_type(data_type_id: int) -> type[Message]:
    """Return the dataclass for a supported data type id; ``KeyError`` lists the valid ids."""
    try:
        return _MESSAGE_TYPES[data_type_id]
    except KeyError:
        valid = ", ".join(f"{k} ({v.__name__})" for k, v in sorted(_MESSAGE_TYPES.items()))
        raise KeyError(f"unsupported data type id {data_type_id!r}; supported: {valid}") from None


@record
class Decoded:
    """One received transfer.

    ``priority`` 0..31 and ``source_node`` 1..127 come from the CAN id, ``transfer_id`` 0..31
    from the tail byte, ``timestamp`` (s, the bus clock of ``can.Message.timestamp``) is that
    of the last frame of the transfer.
    """

    data_type_id: int
    source_node: int
    transfer_id: int
    priority: int
    timestamp: float
    msg: Message


# --------------------------------------------------------------------------------------------
# Transfer CRC
# --------------------------------------------------------------------------------------------


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE: Final = _make_crc_table()


def _crc16(data: bytes | bytearray, crc: int = 0xFFFF) -> int:
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


# CRC state after the 8 signature bytes (little endian), per data type id.
_BASE_CRC: Final[dict[int, int]] = {
    t.DATA_TYPE_ID: _crc16(struct.pack("<Q", t.SIGNATURE)) for t in _MESSAGE_TYPES.values()
}

# Longest legal payload (bytes, tail-array optimised) per data type id.
_MAX_PAYLOAD: Final[dict[int, int]] = {
    RawCommand.DATA_TYPE_ID: (14 * RawCommand.MAX_LEN + 7) // 8,  # 35
    EscStatus.DATA_TYPE_ID: 14,
    RawAirData.DATA_TYPE_ID: 17 + 2 * RawAirData.MAX_COVARIANCE_LEN,  # 49
    NodeStatus.DATA_TYPE_ID: 7,
}


def transfer_crc(data_type_id: int, payload: bytes | bytearray) -> int:
    """Transfer CRC (CRC-16-CCITT, init 0xFFFF) over the type's LE signature then ``payload``."""
    return _crc16(payload, _BASE_CRC[message_type(data_type_id).DATA_TYPE_ID])


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    # bool is an int subclass but a True throttle is surely a bug; numpy ints are accepted.
    # (isinstance against a runtime Protocol costs microseconds, hence the exact-int shortcut.)
    if type(value) is int:
        if not lo <= value <= hi:
            raise ValueError(f"{name}={value} out of range {lo}..{hi}")
        return value
    if isinstance(value, bool) or not isinstance(value, SupportsIndex):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    v = operator.index(value)
    if not lo <= v <= hi:
        raise ValueError(f"{name}={v} out of range {lo}..{hi}")
    return v


def _check_float(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, SupportsFloat):
        raise TypeError(f"{name} must be a float, got {type(value).__name__} {value!r}")
    return float(value)


def _check_header(source_node: int, transfer_id: int, priority: int) -> int:
    """Validate the CAN id fields; returns the transfer id reduced mod 32."""
    _check_int("source_node", source_node, 1, 127)
    _check_int("priority", priority, 0, 31)
    tid = _check_int("transfer_id", transfer_id, 0, 2**63 - 1)
    return tid & _TID_MASK


def _check_cmd(cmd: Sequence[int]) -> tuple[int, ...]:
    if len(cmd) > RawCommand.MAX_LEN:
        raise ValueError(f"RawCommand.cmd has {len(cmd)} entries; at most {RawCommand.MAX_LEN}")
    if all(type(v) is int and -8192 <= v <= 8191 for v in cmd):  # hot path: plain ints
        return tuple(cmd)
    return tuple(
        _check_int(f"RawCommand.cmd[{i}]", v, RawCommand.CMD_MIN, RawCommand.CMD_MAX)
        for i, v in enumerate(cmd)
    )


def _check_message(msg: Message) -> None:
    if isinstance(msg, RawCommand):
        _check_cmd(msg.cmd)
    elif isinstance(msg, EscStatus):
        _check_int("EscStatus.esc_index", msg.esc_index, 0, 31)
        _check_int("EscStatus.error_count", msg.error_count, 0, 2**32 - 1)
        _check_int("EscStatus.rpm", msg.rpm, -(2**17), 2**17 - 1)
        _check_int("EscStatus.power_rating_pct", msg.power_rating_pct, 0, 127)
        for name in ("voltage_V", "current_A", "temperature_K"):
            _check_float(f"EscStatus.{name}", getattr(msg, name))
    elif isinstance(msg, RawAirData):
        _check_int("RawAirData.flags", msg.flags, 0, 255)
        if len(msg.covariance) > RawAirData.MAX_COVARIANCE_LEN:
            raise ValueError(
                f"RawAirData.covariance has {len(msg.covariance)} entries; "
                f"at most {RawAirData.MAX_COVARIANCE_LEN}"
            )
        for f in dataclasses.fields(msg):
            if f.name not in ("flags", "covariance"):
                _check_float(f"RawAirData.{f.name}", getattr(msg, f.name))
        for i, c in enumerate(msg.covariance):
            _check_float(f"RawAirData.covariance[{i}]", c)
    elif isinstance(msg, NodeStatus):
        _check_int("NodeStatus.uptime_sec", msg.uptime_sec, 0, 2**32 - 1)
        _check_int("NodeStatus.health", msg.health, 0, 3)
        _check_int("NodeStatus.mode", msg.mode, 0, 7)
        _check_int("NodeStatus.sub_mode", msg.sub_mode, 0, 7)
        _check_int(
            "NodeStatus.vendor_specific_status_code", msg.vendor_specific_status_code, 0, 0xFFFF
        )
    else:
        raise TypeError(f"not a DroneCAN message dataclass: {type(msg).__name__}")


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


def _message_can_id(priority: int, data_type_id: int, source_node: int) -> int:
    return (priority << 24) | (data_type_id << 8) | source_node


def _frames_from_payload(
    can_id: int, base_crc: int, payload: bytes | bytearray, tid: int
) -> list[can.Message]:
    """Split ``payload`` into classic frames with tail bytes (and transfer CRC if > 7 bytes)."""
    if len(payload) <= 7:
        data = bytearray(payload)
        data.append(_SOT | _EOT | tid)
        return [can.Message(arbitration_id=can_id, is_extended_id=True, data=data)]
    crc = _crc16(payload, base_crc)
    buf = bytes((crc & 0xFF, crc >> 8)) + bytes(payload)
    n = len(buf)
    frames = []
    toggle = 0
    for off in range(0, n, 7):
        tail = tid | toggle
        if off == 0:
            tail |= _SOT
        if off + 7 >= n:
            tail |= _EOT
        data = bytearray(buf[off : off + 7])
        data.append(tail)
        frames.append(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))
        toggle ^= _TOGGLE
    return frames


# --------------------------------------------------------------------------------------------
# Fast encoders / decoders (struct and integer bit arithmetic)
# --------------------------------------------------------------------------------------------


def _pack_raw_command(cmd: Sequence[int]) -> bytes:
    # Each int14 goes out as its low byte then its top 6 bits, MSB first: one 14-bit chunk
    # ((u & 0xFF) << 6) | (u >> 8) appended to a big-endian bit accumulator.
    acc = 0
    for v in cmd:
        u = v & 0x3FFF
        acc = (acc << 14) | ((u & 0xFF) << 6) | (u >> 8)
    nbits = 14 * len(cmd)
    pad = -nbits & 7
    return (acc << pad).to_bytes((nbits + pad) >> 3, "big")


def _unpack_raw_command(p: bytes | bytearray) -> RawCommand:
    nbits = len(p) << 3
    # The reference keeps reading 14-bit items while >= 8 bits remain, and fails if an
    # item is cut short; so the leftover after the last whole item must be < 8 bits.
    k, rest = divmod(nbits, 14)
    if rest >= 8:
        raise ValueError(f"RawCommand payload of {len(p)} bytes ends inside an int14")
    if k > RawCommand.MAX_LEN:
        raise ValueError(f"RawCommand payload holds {k} commands; at most {RawCommand.MAX_LEN}")
    acc = int.from_bytes(p, "big") >> rest
    out = [0] * k
    for i in range(k - 1, -1, -1):
        chunk = acc & 0x3FFF
        acc >>= 14
        u = (chunk >> 6) | ((chunk & 0x3F) << 8)
        out[i] = u - 0x4000 if u & 0x2000 else u
    return RawCommand(tuple(out))


_ESC_HEAD: Final = struct.Struct("<Ieee")  # error_count, voltage, current, temperature
_ESC_TAIL: Final = struct.Struct(">I")  # rpm:18 | pct:7 | index:5 | pad:2, as a bit stream


def _unpack_esc_status(p: bytes | bytearray) -> EscStatus:
    if len(p) < 14:
        raise ValueError(f"esc.Status payload is {len(p)} bytes; needs 14")
    error_count, voltage, current, temperature = _ESC_HEAD.unpack_from(p)
    (x,) = _ESC_TAIL.unpack_from(p, 10)
    c = x >> 14  # 18-bit rpm chunk: low byte, middle byte, top 2 bits
    u = ((c >> 10) & 0xFF) | (((c >> 2) & 0xFF) << 8) | ((c & 0x3) << 16)
    rpm = u - 0x40000 if u & 0x20000 else u
    return EscStatus(
        esc_index=(x >> 2) & 0x1F,
        error_count=error_count,
        voltage_V=voltage,
        current_A=current,
        temperature_K=temperature,
        rpm=rpm,
        power_rating_pct=(x >> 7) & 0x7F,
    )


_AIR_HEAD: Final = struct.Struct("<Bffeeee")
_F16_ARRAYS: Final = tuple(struct.Struct(f"<{n}e") for n in range(17))


def _unpack_raw_air_data(p: bytes | bytearray) -> RawAirData:
    n = len(p)
    if n < 17:
        raise ValueError(f"RawAirData payload is {n} bytes; needs at least 17")
    flags, sp, dp, spt, dpt, sat, pt = _AIR_HEAD.unpack_from(p)
    rest = n - 17
    if rest & 1:
        raise ValueError("RawAirData covariance ends inside a float16")
    if rest > 32:
        raise ValueError(f"RawAirData covariance has {rest // 2} entries; at most 16")
    cov = _F16_ARRAYS[rest >> 1].unpack_from(p, 17) if rest else ()
    return RawAirData(
        flags=flags,
        differential_pressure_Pa=dp,
        static_pressure_Pa=sp,
        static_air_temperature_K=sat,
        pitot_temperature_K=pt,
        differential_pressure_sensor_temperature_K=dpt,
        static_pressure_sensor_temperature_K=spt,
        covariance=cov,
    )


_NODE_STATUS: Final = struct.Struct("<IBH")


def _unpack_node_status(p: bytes | bytearray) -> NodeStatus:
    if len(p) < 7:
        raise ValueError(f"NodeStatus payload is {len(p)} bytes; needs 7")
    uptime, b, vendor = _NODE_STATUS.unpack_from(p)
    return NodeStatus(uptime, b >> 6, (b >> 3) & 0x7, b & 0x7, vendor)


def pack_node_status(m: NodeStatus) -> bytes:
    """The 7-byte payload: u32 uptime s, health:2 | mode:3 | sub_mode:3, u16 vendor code
    (fields not checked: :func:`encode` checks them first)."""
    b = ((m.health & 3) << 6) | ((m.mode & 7) << 3) | (m.sub_mode & 7)
    return _NODE_STATUS.pack(m.uptime_sec, b, m.vendor_specific_status_code)


_FAST_DECODERS: Final[dict[int, Callable[[bytes | bytearray], Message]]] = {
    RawCommand.DATA_TYPE_ID: _unpack_raw_command,
    EscStatus.DATA_TYPE_ID: _unpack_esc_status,
    RawAirData.DATA_TYPE_ID: _unpack_raw_air_data,
    NodeStatus.DATA_TYPE_ID: _unpack_node_status,
}


def decode_payload(data_type_id: int, payload: bytes | bytearray) -> Message:
    """Deserialize a reassembled payload (without tail bytes or CRC), fast path.

    Accepts exactly what the reference accepts (trailing bytes after fixed-size messages are
    ignored, as by the library). Raises ``ValueError`` on a malformed payload and ``KeyError``
    on an unsupported data type id.
    """
    message_type(data_type_id)
    return _FAST_DECODERS[data_type_id](payload)


# --------------------------------------------------------------------------------------------
# Reference implementation (dronecan library)
# --------------------------------------------------------------------------------------------


@functools.cache
def _library() -> Any:
    """The ``dronecan`` package, imported on first use: importing it compiles its DSDL
    definitions (about 0.3-0.6 s here), which a re-run, a report or a config check never need."""
    import dronecan

    return dronecan


def _to_library(msg: Message) -> Any:
    dronecan = _library()
    if isinstance(msg, RawCommand):
        return dronecan.uavcan.equipment.esc.RawCommand(cmd=list(msg.cmd))
    if isinstance(msg, EscStatus):
        return dronecan.uavcan.equipment.esc.Status(
            error_count=msg.error_count,
            voltage=float(msg.voltage_V),
            current=float(msg.current_A),
            temperature=float(msg.temperature_K),
            rpm=msg.rpm,
            power_rating_pct=msg.power_rating_pct,
            esc_index=msg.esc_index,
        )
    if isinstance(msg, RawAirData):
        return dronecan.uavcan.equipment.air_data.RawAirData(
            flags=msg.flags,
            static_pressure=float(msg.static_pressure_Pa),
            differential_pressure=float(msg.differential_pressure_Pa),
            static_pressure_sensor_temperature=float(msg.static_pressure_sensor_temperature_K),
            differential_pressure_sensor_temperature=float(
                msg.differential_pressure_sensor_temperature_K
            ),
            static_air_temperature=float(msg.static_air_temperature_K),
            pitot_temperature=float(msg.pitot_temperature_K),
            covariance=[float(c) for c in msg.covariance],
        )
    return dronecan.uavcan.protocol.NodeStatus(
        uptime_sec=msg.uptime_sec,
        health=msg.health,
        mode=msg.mode,
        sub_mode=msg.sub_mode,
        vendor_specific_status_code=msg.vendor_specific_status_code,
    )


def _from_library(data_type_id: int, obj: Any) -> Message:
    if data_type_id == RawCommand.DATA_TYPE_ID:
        return RawCommand(tuple(int(v) for v in obj.cmd))
    if data_type_id == EscStatus.DATA_TYPE_ID:
        return EscStatus(
            esc_index=obj.esc_index,
            error_count=obj.error_count,
            voltage_V=obj.voltage,
            current_A=obj.current,
            temperature_K=obj.temperature,
            rpm=obj.rpm,
            power_rating_pct=obj.power_rating_pct,
        )
    if data_type_id == RawAirData.DATA_TYPE_ID:
        return RawAirData(
            flags=obj.flags,
            differential_pressure_Pa=obj.differential_pressure,
            static_pressure_Pa=obj.static_pressure,
            static_air_temperature_K=obj.static_air_temperature,
            pitot_temperature_K=obj.pitot_temperature,
            differential_pressure_sensor_temperature_K=obj.differential_pressure_sensor_temperature,
            static_pressure_sensor_temperature_K=obj.static_pressure_sensor_temperature,
            covariance=tuple(float(c) for c in obj.covariance),
        )
    if data_type_id == NodeStatus.DATA_TYPE_ID:
        return NodeStatus(
            obj.uptime_sec, obj.health, obj.mode, obj.sub_mode, obj.vendor_specific_status_code
        )
    raise KeyError(data_type_id)


def encode_reference(
    msg: Message, source_node: int, transfer_id: int, priority: int = PRIORITY_MEDIUM
) -> list[can.Message]:
    """Same contract as :func:`encode`, serialised by the ``dronecan`` library."""
    tid = _check_header(source_node, transfer_id, priority)
    _check_message(msg)
    transfer = _library().transport.Transfer(
        transfer_id=tid,
        source_node_id=source_node,
        payload=_to_library(msg),
        transfer_priority=priority,
    )
    return [
        can.Message(arbitration_id=f.message_id, is_extended_id=True, data=bytes(f.bytes))
        for f in transfer.to_frames()
    ]


def decode_transfer_reference(frames: Sequence[can.Message]) -> Decoded:
    """Decode the complete frame sequence of one transfer with the ``dronecan`` library.

    Raises ``ValueError`` (from the library's ``TransferError`` and friends) on any defect,
    with "CRC" in the message for a transfer CRC mismatch.
    """
    if not frames:
        raise ValueError("no frames")
    lib = _library().transport
    lib_frames = [
        lib.Frame(message_id=f.arbitration_id, data=bytes(f.data), ts_monotonic=f.timestamp)
        for f in frames
    ]
    transfer = lib.Transfer()
    try:
        transfer.from_frames(lib_frames)
    except Exception as err:  # the library raises TransferError, ValueError, IndexError...
        raise ValueError(f"dronecan library rejected transfer: {err}") from err
    dtid = int(transfer.data_type_id)
    if transfer.service_not_message or dtid not in _MESSAGE_TYPES:
        raise ValueError(f"not a supported message transfer (data type id {dtid})")
    return Decoded(
        data_type_id=dtid,
        source_node=int(transfer.source_node_id),
        transfer_id=int(transfer.transfer_id),
        priority=int(transfer.transfer_priority),
        timestamp=float(frames[-1].timestamp),
        msg=_from_library(dtid, transfer.payload),
    )


def decode_payload_reference(data_type_id: int, payload: bytes | bytearray) -> Message:
    """Reference twin of :func:`decode_payload` (frames the payload, library decodes it)."""
    t = message_type(data_type_id)
    frames = _frames_from_payload(
        _message_can_id(PRIORITY_MEDIUM, t.DATA_TYPE_ID, 1), _BASE_CRC[t.DATA_TYPE_ID], payload, 0
    )
    return decode_transfer_reference(frames).msg


# --------------------------------------------------------------------------------------------
# Encoder (fast where it matters)
# --------------------------------------------------------------------------------------------


def encode(
    msg: Message, source_node: int, transfer_id: int, priority: int = PRIORITY_MEDIUM
) -> list[can.Message]:
    """Serialise ``msg`` into the CAN frames of one transfer.

    ``source_node`` 1..127; ``transfer_id`` any non-negative int, sent mod 32 (so a running
    counter can be passed); ``priority`` 0..31 (default 16, libcanard "medium"). Returns
    29-bit extended frames of <= 8 bytes each, the last byte being the tail byte; payloads
    over 7 bytes are split with the transfer CRC prepended. RawCommand is packed by a fast
    integer path and NodeStatus by ``struct`` (the ESC driver sends one a second from the
    loop, which must not wait on the library's import); the other messages go through the
    ``dronecan`` library, which saturates float fields: +-inf is sent as +-65504 (float16)
    or +-FLT_MAX (float32); NaN is kept.

    Raises ``ValueError`` for out-of-range values (node id, priority, cmd outside
    -8192..8191 or more than 20 entries, ...) and ``TypeError`` for non-integer ints.
    """
    tid = _check_header(source_node, transfer_id, priority)
    if isinstance(msg, RawCommand):
        cmd = _check_cmd(msg.cmd)
        return _frames_from_payload(
            _message_can_id(priority, RawCommand.DATA_TYPE_ID, source_node),
            _BASE_CRC[RawCommand.DATA_TYPE_ID],
            _pack_raw_command(cmd),
            tid,
        )
    if isinstance(msg, NodeStatus):
        _check_message(msg)
        return _frames_from_payload(
            _message_can_id(priority, NodeStatus.DATA_TYPE_ID, source_node),
            _BASE_CRC[NodeStatus.DATA_TYPE_ID],
            pack_node_status(msg),
            tid,
        )
    return encode_reference(msg, source_node, tid, priority)


def raw_command_can_id(source_node: int, priority: int = PRIORITY_MEDIUM) -> int:
    """The 29-bit identifier of a RawCommand from ``source_node`` (1..127) at ``priority``
    (0..31): what :func:`encode` gives each of its frames. Raises ``ValueError`` as it."""
    _check_header(source_node, 0, priority)
    return _message_can_id(priority, RawCommand.DATA_TYPE_ID, source_node)


def raw_command_data(cmd: tuple[int, int, int, int], transfer_id: int) -> bytes:
    """The 8 data bytes of the one frame of a four-entry RawCommand: the 7 payload bytes and
    the tail byte, as :func:`encode` gives them for ``RawCommand(cmd)`` (transfer_id any
    non-negative int, sent mod 32). The control loop's path, one a tick before the command is
    written: no ``can.Message``, no per-entry loop; the identifier is
    :func:`raw_command_can_id`'s. Raises ``ValueError`` / ``TypeError`` for entries outside
    -8192..8191 or not ints, and for a transfer id < 0."""
    if len(cmd) != 4:
        raise ValueError(f"raw_command_data takes 4 entries, got {len(cmd)}")
    a, b, c, d = cmd
    if not (
        type(a) is int
        and type(b) is int
        and type(c) is int
        and type(d) is int
        and -8192 <= a <= 8191
        and -8192 <= b <= 8191
        and -8192 <= c <= 8191
        and -8192 <= d <= 8191
    ):
        a, b, c, d = _check_cmd(cmd)  # raises, naming the entry (or accepts an int-like)
    if transfer_id < 0:
        raise ValueError(f"transfer_id must be >= 0, got {transfer_id}")
    # _pack_raw_command's accumulator, unrolled: each int14 as its low byte, then its top 6
    # bits; 4 x 14 bits fill the 7 payload bytes exactly, and the tail byte follows.
    a &= 0x3FFF
    b &= 0x3FFF
    c &= 0x3FFF
    d &= 0x3FFF
    acc = ((a & 0xFF) << 6) | (a >> 8)
    acc = (acc << 14) | ((b & 0xFF) << 6) | (b >> 8)
    acc = (acc << 14) | ((c & 0xFF) << 6) | (c >> 8)
    acc = (acc << 14) | ((d & 0xFF) << 6) | (d >> 8)
    return ((acc << 8) | _SOT | _EOT | (transfer_id & _TID_MASK)).to_bytes(8, "big")


# --------------------------------------------------------------------------------------------
# Decoder (reassembler)
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class DecoderStats:
    """Counters of a :class:`Decoder` (live; read them from the decoding thread).

    ``frames`` counts every frame fed, ``good`` every transfer decoded. A frame that merely
    continues a transfer in progress increments only ``frames``; a rejected frame increments
    the counter naming the reason.
    """

    frames: int = 0
    good: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    standard_frames: int = 0
    fd_frames: int = 0
    service_frames: int = 0
    anonymous_frames: int = 0
    unknown_type: int = 0
    filtered: int = 0
    malformed: int = 0  # bad length / tail / payload, short non-final frame, oversize transfer
    toggle_errors: int = 0
    transfer_id_errors: int = 0  # continuation of another transfer id or priority (interleaved)
    missing_start: int = 0  # continuation frame with no transfer in progress
    crc_errors: int = 0
    timeouts: int = 0  # continuation arrived after the partial transfer had gone stale
    restarts: int = 0  # a new start of transfer abandoned a partial one
    internal_errors: int = 0  # bug net: should stay 0


@dataclass(slots=True)
class _Partial:
    transfer_id: int
    priority: int
    next_toggle: int
    last_timestamp: float
    buf: bytearray
    frames: list[can.Message]


class Decoder:
    """Reassemble DroneCAN message transfers from raw ``can.Message`` frames.

    One transfer may be in progress per (source node, data type id). ``feed`` never raises:
    every rejected frame is counted in :attr:`stats`. ``transfer_timeout_s`` (s, default
    0.1) bounds the gap between frames of one transfer, measured on the frames' own
    timestamps. ``data_type_ids`` restricts decoding to some supported types (others count as
    ``filtered``). ``reference=True`` decodes completed transfers with the ``dronecan``
    library instead of the fast path (for verification; ~10x slower).
    """

    def __init__(
        self,
        data_type_ids: Iterable[int] | None = None,
        *,
        transfer_timeout_s: float = 0.1,
        reference: bool = False,
    ) -> None:
        if data_type_ids is None:
            self._accept: frozenset[int] = frozenset(_MESSAGE_TYPES)
        else:
            ids = frozenset(data_type_ids)
            for dtid in ids:
                message_type(dtid)
            self._accept = ids
        if not transfer_timeout_s > 0:
            raise ValueError(f"transfer_timeout_s must be > 0, got {transfer_timeout_s!r}")
        self._timeout_s = float(transfer_timeout_s)
        self._reference = reference
        self._partials: dict[int, _Partial] = {}
        self.stats = DecoderStats()

    @property
    def pending_transfers(self) -> int:
        """Number of multi-frame transfers currently in progress."""
        return len(self._partials)

    def reset(self) -> None:
        """Drop partial transfers and zero the counters."""
        self._partials.clear()
        self.stats = DecoderStats()

    def prune(self, now: float) -> int:
        """Drop partial transfers whose last frame is older than the timeout at ``now`` (s)."""
        stale = [k for k, p in self._partials.items() if now - p.last_timestamp > self._timeout_s]
        for k in stale:
            del self._partials[k]
        self.stats.timeouts += len(stale)
        return len(stale)

    def feed(self, frame: can.Message) -> Decoded | None:
        """Process one frame; return the transfer it completes, else ``None``."""
        try:
            return self._feed(frame)
        except Exception:  # safety net so a codec bug can never take down the control loop
            self.stats.internal_errors += 1
            return None

    def _feed(self, frame: can.Message) -> Decoded | None:
        st = self.stats
        st.frames += 1
        if frame.is_error_frame:
            st.error_frames += 1
            return None
        if frame.is_remote_frame:
            st.remote_frames += 1
            return None
        if not frame.is_extended_id:
            st.standard_frames += 1
            return None
        if frame.is_fd:
            st.fd_frames += 1
            return None
        can_id = frame.arbitration_id
        if not 0 <= can_id <= _CAN_EFF_MASK:
            st.malformed += 1
            return None
        if can_id & _SERVICE_BIT:
            st.service_frames += 1
            return None
        source = can_id & 0x7F
        if source == 0:
            st.anonymous_frames += 1
            return None
        dtid = (can_id >> 8) & 0xFFFF
        if dtid not in _MESSAGE_TYPES:
            st.unknown_type += 1
            return None
        if dtid not in self._accept:
            st.filtered += 1
            return None
        data = frame.data
        n = len(data) if data is not None else 0
        if n == 0 or n > 8:
            st.malformed += 1
            return None
        tail = data[-1]
        tid = tail & _TID_MASK
        priority = can_id >> 24
        timestamp = frame.timestamp
        key = can_id & 0x00FFFF7F

        if tail & _SOT:
            if key in self._partials:
                del self._partials[key]
                st.restarts += 1
            if tail & _TOGGLE:
                st.toggle_errors += 1
                return None
            if tail & _EOT:  # single-frame transfer
                return self._finish(
                    dtid, source, tid, priority, timestamp, data[:-1], False, [frame]
                )
            if n != 8:
                st.malformed += 1
                return None
            self._partials[key] = _Partial(
                tid, priority, _TOGGLE, timestamp, bytearray(data[:-1]), [frame]
            )
            return None

        partial = self._partials.get(key)
        if partial is None:
            st.missing_start += 1
            return None
        if timestamp - partial.last_timestamp > self._timeout_s:
            del self._partials[key]
            st.timeouts += 1
            return None
        if tid != partial.transfer_id or priority != partial.priority:
            st.transfer_id_errors += 1
            return None
        if (tail & _TOGGLE) != partial.next_toggle:
            st.toggle_errors += 1  # e.g. a duplicated frame; keep waiting for the right one
            return None
        if not tail & _EOT and n != 8:
            del self._partials[key]
            st.malformed += 1
            return None
        partial.buf += data[:-1]
        partial.frames.append(frame)
        if len(partial.buf) > _MAX_PAYLOAD[dtid] + 2:
            del self._partials[key]
            st.malformed += 1
            return None
        if not tail & _EOT:
            partial.next_toggle ^= _TOGGLE
            partial.last_timestamp = timestamp
            return None
        del self._partials[key]
        return self._finish(
            dtid, source, tid, priority, timestamp, partial.buf, True, partial.frames
        )

    def _finish(
        self,
        dtid: int,
        source: int,
        tid: int,
        priority: int,
        timestamp: float,
        payload: bytes | bytearray,
        multi_frame: bool,
        frames: list[can.Message],
    ) -> Decoded | None:
        st = self.stats
        if self._reference:
            try:
                decoded = decode_transfer_reference(frames)
            except ValueError as err:
                if "CRC" in str(err):
                    st.crc_errors += 1
                else:
                    st.malformed += 1
                return None
            st.good += 1
            return decoded
        if multi_frame:
            received_crc = payload[0] | (payload[1] << 8)
            payload = payload[2:]
            if _crc16(payload, _BASE_CRC[dtid]) != received_crc:
                st.crc_errors += 1
                return None
        try:
            msg = _FAST_DECODERS[dtid](payload)
        except (ValueError, struct.error):
            st.malformed += 1
            return None
        st.good += 1
        return Decoded(dtid, source, tid, priority, timestamp, msg)
