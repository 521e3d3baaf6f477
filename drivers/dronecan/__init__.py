"""DroneCAN (UAVCAN v0) support: message codec and transfer reassembly over python-can.

See :mod:`drivers.dronecan.codec` for the wire format (CAN id layout, tail byte, payload bit
packing) and the message dataclasses with their units.
"""

from drivers.dronecan.codec import (
    PRIORITY_HIGH,
    PRIORITY_HIGHEST,
    PRIORITY_LOW,
    PRIORITY_LOWEST,
    PRIORITY_MEDIUM,
    Decoded,
    Decoder,
    DecoderStats,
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
