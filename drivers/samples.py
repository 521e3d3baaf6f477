"""Typed, timestamped samples the drivers produce.

Every sample carries ``t_ns``: the host time (from the injected clock) at which the sample was
complete, in nanoseconds. Frames and units are in the field names. Quaternions are (x, y, z, w)
of R_WB (see ``control.so3``).
"""

from __future__ import annotations

from control.record import record


@record
class ImuSample:
    """One IMU output: attitude, rates and specific force in the body frame."""

    t_ns: int
    seq: int
    device_time_ns: int
    """The sensor's own clock (VectorNav TimeStartup); -1 when the device has none."""
    quaternion_xyzw: tuple[float, float, float, float]
    omega_B_rad_s: tuple[float, float, float]
    accel_B_m_s2: tuple[float, float, float]


@record
class ProbeSample:
    """One differential-pressure reading of one fore/aft probe."""

    t_ns: int
    seq: int
    probe: int
    """Index of the probe in the configuration."""
    differential_pressure_Pa: float
    temperature_K: float


@record
class EscTelemetry:
    """Status of one ESC."""

    t_ns: int
    index: int
    rpm: float
    voltage_V: float
    current_A: float
    temperature_K: float
    error_count: int
