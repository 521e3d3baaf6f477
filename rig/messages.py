"""Messages: each type defined once, giving the JSON payload (Zenoh, MCAP) and its JSON Schema.

Conventions: times in seconds (``t_s``) since the start of the run on the run's clock, and
``t_ns`` on the host clock; units and frames in field names; quaternions (x, y, z, w) of R_WB;
matrices row-major. Non-finite floats are encoded as ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from typing import Any, ClassVar, get_args, get_origin, get_type_hints

import msgspec

from control.record import record

FORMAT_VERSION = 1
# Frame transforms on /tf per second of log time, by default (log.tf_rate_hz; rig.recorder).
DEFAULT_TF_RATE_HZ = 100.0


@record
class StateMsg:
    """Attitude state and errors, one per tick."""

    TOPIC: ClassVar[str] = "state"
    t_s: float
    seq: int
    quaternion_xyzw: tuple[float, float, float, float]
    omega_B_rad_s: tuple[float, float, float]
    quaternion_d_xyzw: tuple[float, float, float, float]
    e_R: tuple[float, float, float]
    e_Omega_rad_s: tuple[float, float, float]
    psi: float
    error_angle_deg: float
    mode: str
    """Supervisor mode (DISARMED, ARMED, ACTIVE, FAILSAFE, ESTOP)."""


@record
class ControlMsg:
    """What the controller computed and sent, one per tick."""

    TOPIC: ClassVar[str] = "control"
    t_s: float
    seq: int
    thrust_N: tuple[float, float, float, float]
    thrust_demand_N: tuple[float, float, float, float]
    saturated: tuple[bool, bool, bool, bool]
    v: tuple[float, float, float]
    v_applied: tuple[float, float, float]
    delta: tuple[float, float, float]
    u: tuple[float, float, float]
    lemma1_slack_N: float
    prop2_slack_N: float
    M_aero_ff_Nm: tuple[float, float, float]
    saturation_mode: str
    flow_sensing: bool
    """Whether the feed-forward was applied this tick (configured on and probes healthy)."""
    thrust_cmd_N: tuple[float, float, float, float]
    """What the supervisor let through to the ESCs (zeros unless ACTIVE; idle when ARMED)."""
    latency_us: float
    """IMU sample complete -> this command handed to the ESC driver (0 in lockstep)."""


@record
class ImuMsg:
    """One IMU sample as the driver delivered it."""

    TOPIC: ClassVar[str] = "imu"
    t_s: float
    seq: int
    device_time_ns: int
    quaternion_xyzw: tuple[float, float, float, float]
    omega_B_rad_s: tuple[float, float, float]
    accel_B_m_s2: tuple[float, float, float]


@record
class ProbeMsg:
    """One differential-pressure sample of one probe."""

    TOPIC: ClassVar[str] = "probes"
    t_s: float
    seq: int
    probe: int
    name: str
    differential_pressure_Pa: float
    temperature_K: float


@record
class EscMsg:
    """Telemetry of one ESC."""

    TOPIC: ClassVar[str] = "esc"
    t_s: float
    index: int
    rpm: float
    voltage_V: float
    current_A: float
    temperature_K: float
    error_count: int


@record
class WindMsg:
    """The wind estimate (body frame) and, in dry runs, the true relative wind."""

    TOPIC: ClassVar[str] = "wind"
    t_s: float
    seq: int
    wind_B_m_s: tuple[float, float, float]
    std_B_m_s: tuple[float, float, float]
    status: str
    n_used: int
    n_rejected: int
    true_wind_B_m_s: tuple[float, float, float]
    """NaN on hardware, where the truth is unknown."""


@record
class LoopStatsMsg:
    """Timing of the loop over the last window of ticks."""

    TOPIC: ClassVar[str] = "loop"
    t_s: float
    ticks: int
    window: int
    period_mean_ms: float
    period_jitter_ms: float
    """Standard deviation of the tick period."""
    period_max_ms: float
    latency_p50_us: float
    """IMU sample complete -> ESC command handed to the driver."""
    latency_max_us: float
    compute_max_us: float
    overruns: int
    """Ticks whose work took longer than one period, since start."""
    missed_imu: int
    """IMU sequence gaps seen, since start."""
    sink_dropped: int


@record
class EventMsg:
    """A supervisor event: transition, degradation, rejected request."""

    TOPIC: ClassVar[str] = "events"
    t_s: float
    previous: str
    mode: str
    kind: str
    reason: str


@record
class SerialBytesMsg:
    """Bytes as read from a serial device (VN-100), base64 in JSON."""

    TOPIC: ClassVar[str] = "raw_imu"
    t_s: float
    device: str
    data: bytes


@record
class CanFrameMsg:
    """One CAN frame received or sent (DroneCAN), data base64 in JSON."""

    TOPIC: ClassVar[str] = "raw_can"
    t_s: float
    direction: str
    """rx | tx"""
    can_id: int
    extended: bool
    error_frame: bool
    data: bytes


@record
class CalibrationMsg:
    """Probe zero offsets and gyro bias in force from now on."""

    TOPIC: ClassVar[str] = "calibration"
    t_s: float
    probe_names: tuple[str, ...]
    probe_offsets_Pa: tuple[float, ...]
    gyro_bias_rad_s: tuple[float, float, float]
    source: str


MESSAGE_TYPES: tuple[type[Any], ...] = (
    StateMsg,
    ControlMsg,
    ImuMsg,
    ProbeMsg,
    EscMsg,
    WindMsg,
    LoopStatsMsg,
    EventMsg,
    CalibrationMsg,
    SerialBytesMsg,
    CanFrameMsg,
)


def json_schema(cls: type[Any]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a flat message dataclass, from msgspec, inlined."""
    raw = msgspec.json.schema(cls)
    defs = raw.get("$defs", {})
    schema: dict[str, Any] = dict(defs.get(cls.__name__, raw))
    if any(name != cls.__name__ for name in defs):
        schema["$defs"] = {k: v for k, v in defs.items() if k != cls.__name__}
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = f"flowrig.{cls.__name__}"
    # Non-finite floats travel as null (JSON has no NaN); say so where numbers are allowed.
    return _allow_null_numbers(schema)


def _allow_null_numbers(node: Any) -> Any:
    if isinstance(node, dict):
        out = {k: _allow_null_numbers(v) for k, v in node.items()}
        if out.get("type") == "number":
            out["type"] = ["number", "null"]
        return out
    if isinstance(node, list):
        return [_allow_null_numbers(v) for v in node]
    return node


_ENCODER = msgspec.json.Encoder()


def as_dict(msg: Any) -> dict[str, Any]:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def encode(msg: Any) -> bytes:
    """The JSON payload of a message (compact UTF-8; NaN and inf become null)."""
    return _ENCODER.encode(msg)


def encode_many(msgs: Iterable[Any]) -> list[bytes]:
    """:func:`encode` of each message."""
    return list(map(_ENCODER.encode, msgs))


def decode(cls: type[Any], payload: bytes) -> Any:
    """Inverse of :func:`encode` (lists back to tuples, null back to NaN)."""
    d = json.loads(payload)
    hints = get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        kwargs[f.name] = _restore(hints[f.name], d[f.name])
    return cls(**kwargs)


def _restore(tp: Any, value: Any) -> Any:
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_restore(args[0], v) for v in value)
        return tuple(_restore(a, v) for a, v in zip(args, value, strict=True))
    if tp is float:
        return math.nan if value is None else float(value)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return decode(tp, json.dumps(value).encode())
    return value
