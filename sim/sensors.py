"""Sensor models of the simulated stand: IMU, ESC telemetry (probes: :mod:`sim.probes`).

Every random source takes its own seeded ``numpy.random.Generator`` so that enabling one noise
source never changes the draws of another. ``ideal`` configurations give exact truth.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from control.probes import ProbeModel
from control.record import record
from control.so3 import FloatArray, quat_from_R


@dataclass(frozen=True, slots=True)
class ImuNoiseConfig:
    """VN-100-like IMU errors (defaults are of the order of its datasheet)."""

    gyro_noise_rad_s_rtHz: float = field(
        default=6.1e-5,
        metadata={"unit": "rad/s/√Hz", "doc": "gyro white-noise density (ARW)", "ge": 0.0},
    )
    gyro_bias_walk_rad_s2_rtHz: float = field(
        default=2.0e-6,
        metadata={"unit": "rad/s²/√Hz", "doc": "gyro bias random walk", "ge": 0.0},
    )
    gyro_bias_initial_rad_s: float = field(
        default=1.0e-4,
        metadata={"unit": "rad/s", "doc": "std of each gyro bias at start", "ge": 0.0},
    )
    accel_noise_m_s2_rtHz: float = field(
        default=1.4e-3,
        metadata={"unit": "m/s²/√Hz", "doc": "accelerometer white-noise density", "ge": 0.0},
    )
    attitude_error_deg: float = field(
        default=0.05,
        metadata={
            "unit": "deg",
            "doc": "RMS of the slowly varying attitude output error",
            "ge": 0.0,
        },
    )
    attitude_error_tau_s: float = field(
        default=2.0,
        metadata={"unit": "s", "doc": "correlation time of the attitude error", "gt": 0.0},
    )
    latency_samples: int = field(
        default=1,
        metadata={"unit": "samples", "doc": "output delay in IMU samples", "ge": 0, "le": 100},
    )


@dataclass(frozen=True, slots=True)
class EscTelemetryConfig:
    """ESC telemetry: rpm noise and a simple battery."""

    rpm_noise: float = field(
        default=20.0, metadata={"unit": "rpm", "doc": "rpm noise std", "ge": 0.0}
    )
    battery_voltage_V: float = field(
        default=16.8, metadata={"unit": "V", "doc": "open-circuit battery voltage", "gt": 0.0}
    )
    battery_resistance_ohm: float = field(
        default=0.02, metadata={"unit": "Ω", "doc": "battery internal resistance", "ge": 0.0}
    )
    efficiency: float = field(
        default=0.7,
        metadata={"unit": "", "doc": "motor + ESC efficiency", "gt": 0.0, "le": 1.0},
    )


@dataclass(frozen=True, slots=True)
class ProbeSensorConfig:
    """Differential-pressure probe errors (per probe, independent draws)."""

    noise_Pa: float = field(
        default=0.05, metadata={"unit": "Pa", "doc": "white noise std", "ge": 0.0}
    )
    zero_offset_std_Pa: float = field(
        default=0.5,
        metadata={"unit": "Pa", "doc": "std of each probe's zero offset (drawn once)", "ge": 0.0},
    )
    tube_lag_s: float = field(
        default=0.005,
        metadata={"unit": "s", "doc": "first-order pneumatic lag of the tubing", "ge": 0.0},
    )
    coefficient_error: float = field(
        default=0.0,
        metadata={
            "unit": "",
            "doc": "true C = configured C × (1 + this): a calibration error",
            "gt": -0.9,
            "lt": 10.0,
        },
    )
    induced_flow_B_m_s: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.0),
        metadata={"unit": "m/s", "doc": "rotor-induced air velocity at the probes (body frame)"},
    )

    def __post_init__(self) -> None:
        if len(self.induced_flow_B_m_s) != 3:
            raise ValueError(
                f"induced_flow_B_m_s: must have 3 components, got {list(self.induced_flow_B_m_s)}"
            )


@dataclass(frozen=True, slots=True)
class SensorsConfig:
    """The ``[sensors]`` section: error models of the simulated devices."""

    ideal: bool = field(
        default=False,
        metadata={"unit": "", "doc": "true: no noise, bias, lag or offsets anywhere"},
    )
    imu: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    probes: ProbeSensorConfig = field(default_factory=ProbeSensorConfig)
    escs: EscTelemetryConfig = field(default_factory=EscTelemetryConfig)


class ProbeSensorModel:
    """dp of each probe from the true relative wind (the shared model of ``control.probes``),
    with zero offsets, noise, a calibration error and a first-order tube lag."""

    def __init__(
        self,
        cfg: ProbeSensorConfig,
        probes: tuple[ProbeModel, ...],
        rho_kg_m3: float,
        rng: np.random.Generator,
        *,
        ideal: bool,
    ) -> None:
        self.cfg = cfg
        self.ideal = ideal
        self.rng = rng
        self.rho = rho_kg_m3
        induced = (0.0, 0.0, 0.0) if ideal else tuple(float(x) for x in cfg.induced_flow_B_m_s)
        scale = 1.0 if ideal else 1.0 + cfg.coefficient_error
        self.probes = tuple(
            ProbeModel(
                direction_B=p.direction_B,
                position_B_m=p.position_B_m,
                coefficient=p.coefficient * scale,
                induced_flow_B_m_s=(induced[0], induced[1], induced[2]),
            )
            for p in probes
        )
        n = len(probes)
        self.offsets_Pa: tuple[float, ...] = (
            (0.0,) * n
            if ideal
            else tuple(float(x) for x in rng.normal(0.0, cfg.zero_offset_std_Pa, n))
        )
        self._filtered: list[float | None] = [None] * n
        self._last_t: float | None = None

    def sample(
        self, t_s: float, wind_B: tuple[float, float, float], omega_B: tuple[float, float, float]
    ) -> tuple[float, ...]:
        """dp (Pa) of every probe at time ``t_s``."""
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        tau = self.cfg.tube_lag_s
        a = (
            1.0
            if self.ideal or tau <= 0.0 or self._filtered[0] is None
            else 1.0 - math.exp(-dt / tau)
        )
        noise = (
            np.zeros(len(self.probes))
            if self.ideal
            else self.rng.normal(0.0, self.cfg.noise_Pa, len(self.probes))
        )
        out = []
        for i, p in enumerate(self.probes):
            dp = p.dp(wind_B, omega_B, self.rho)
            prev = self._filtered[i]
            f = dp if prev is None else prev + a * (dp - prev)
            self._filtered[i] = f
            out.append(f + self.offsets_Pa[i] + float(noise[i]))
        return tuple(out)


@record
class ImuReading:
    """What the IMU outputs: attitude (filter), compensated rates, specific force."""

    device_time_ns: int
    quaternion_xyzw: tuple[float, float, float, float]
    omega_B_rad_s: tuple[float, float, float]
    accel_B_m_s2: tuple[float, float, float]
    gyro_raw_B_rad_s: tuple[float, float, float]


class ImuModel:
    """Turns the stand's truth into IMU readings at a fixed output rate.

    The gyro output is truth + bias + white noise; the attitude output is truth rotated by a
    small first-order Gauss–Markov error; the accelerometer is truth + white noise. With
    ``ideal`` the readings are exact and undelayed.
    """

    def __init__(
        self, cfg: ImuNoiseConfig, rate_hz: float, rng: np.random.Generator, *, ideal: bool
    ) -> None:
        self.cfg = cfg
        self.ideal = ideal
        self.dt = 1.0 / rate_hz
        self.rng = rng
        sq = math.sqrt(rate_hz)  # density * sqrt(bandwidth) with bandwidth = rate
        self._gyro_std = cfg.gyro_noise_rad_s_rtHz * sq
        self._accel_std = cfg.accel_noise_m_s2_rtHz * sq
        self._bias_step = cfg.gyro_bias_walk_rad_s2_rtHz * math.sqrt(self.dt)
        # Raw gyro bias = turn-on bias + random walk; the VN-100's compensated rate removes its
        # estimate of the bias, modelled as knowing the turn-on bias and not the walk.
        self._bias0: list[float] = (
            [0.0, 0.0, 0.0] if ideal else rng.normal(0.0, cfg.gyro_bias_initial_rad_s, 3).tolist()
        )
        self._walk: list[float] = [0.0, 0.0, 0.0]
        self._att_a = math.exp(-self.dt / cfg.attitude_error_tau_s)
        self._att_std = math.radians(cfg.attitude_error_deg) / math.sqrt(3.0)
        self._att_c = math.sqrt(1.0 - self._att_a**2) * self._att_std
        self._att_err: list[float] = (
            [0.0, 0.0, 0.0] if ideal else rng.normal(0.0, self._att_std, 3).tolist()
        )
        self._queue: deque[ImuReading] = deque()
        self._block: list[list[float]] = []
        self._k = 0

    def sample(
        self,
        t_s: float,
        R: FloatArray,
        omega_B: FloatArray,
        accel_B: tuple[float, float, float],
    ) -> ImuReading:
        """The reading output at time ``t_s`` (possibly of an earlier state, see latency)."""
        dev_ns = round(t_s * 1e9)
        if self.ideal:
            return ImuReading(
                dev_ns,
                quat_from_R(R),
                (float(omega_B[0]), float(omega_B[1]), float(omega_B[2])),
                accel_B,
                (float(omega_B[0]), float(omega_B[1]), float(omega_B[2])),
            )
        # Noise comes in blocks: one Generator call per 256 samples instead of several per
        # sample (numpy's per-call overhead dominated this model).
        k = self._k
        if k >= len(self._block):
            self._block = self.rng.standard_normal((256, 12)).tolist()
            k = 0
        self._k = k + 1
        nz = self._block[k]
        bs, gs = self._bias_step, self._gyro_std
        w = self._walk
        w[0] += bs * nz[0]
        w[1] += bs * nz[1]
        w[2] += bs * nz[2]
        rate = (
            float(omega_B[0]) + w[0] + gs * nz[3],
            float(omega_B[1]) + w[1] + gs * nz[4],
            float(omega_B[2]) + w[2] + gs * nz[5],
        )
        b0 = self._bias0
        gyro = (rate[0] + b0[0], rate[1] + b0[1], rate[2] + b0[2])
        a, c = self._att_a, self._att_c
        e = self._att_err
        e[0] = a * e[0] + c * nz[6]
        e[1] = a * e[1] + c * nz[7]
        e[2] = a * e[2] + c * nz[8]
        q = _qmul(quat_from_R(R), _quat_of_rotvec(e[0], e[1], e[2]))
        sa = self._accel_std
        reading = ImuReading(
            dev_ns,
            q,
            rate,
            (accel_B[0] + sa * nz[9], accel_B[1] + sa * nz[10], accel_B[2] + sa * nz[11]),
            gyro,
        )
        n = self.cfg.latency_samples
        if n == 0:
            return reading
        self._queue.append(reading)
        if len(self._queue) <= n:
            return self._queue[0]
        return self._queue.popleft()


def _quat_of_rotvec(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the rotation vector (x, y, z) (rad)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-12:
        return (0.5 * x, 0.5 * y, 0.5 * z, 1.0)
    s = math.sin(0.5 * th) / th
    return (s * x, s * y, s * z, math.cos(0.5 * th))


def _qmul(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """Hamilton product a ⊗ b of (x, y, z, w) quaternions: R(a ⊗ b) = R(a) R(b)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


@record
class EscReading:
    rpm: float
    voltage_V: float
    current_A: float
    temperature_K: float


class EscTelemetryModel:
    """ESC telemetry from rotor speed and thrust: rpm with noise, battery sag, current.

    Shaft power is Q ω with the rotor torque Q = c_m T (Eq. 3); battery current is the sum of
    the four electrical powers over the loaded battery voltage.
    """

    RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)

    def __init__(
        self, cfg: EscTelemetryConfig, c_m: float, rng: np.random.Generator, *, ideal: bool
    ) -> None:
        self.cfg = cfg
        self.c_m = c_m
        self.rng = rng
        self.ideal = ideal

    def sample(
        self, speeds_rad_s: list[float], thrust_N: tuple[float, float, float, float]
    ) -> tuple[EscReading, ...]:
        cfg = self.cfg
        p_elec = [
            self.c_m * max(0.0, t) * w / cfg.efficiency
            for t, w in zip(thrust_N, speeds_rad_s, strict=True)
        ]
        v0, r = cfg.battery_voltage_V, cfg.battery_resistance_ohm
        total = sum(p_elec)
        # Loaded voltage V solves V (v0 − V)/r = total; take the physical (upper) root.
        if r > 0.0 and total > 0.0:
            disc = v0 * v0 - 4.0 * r * total
            v = 0.5 * (v0 + math.sqrt(disc)) if disc > 0.0 else 0.5 * v0
        else:
            v = v0
        noise = (
            np.zeros(4)
            if self.ideal or cfg.rpm_noise == 0.0
            else self.rng.normal(0.0, cfg.rpm_noise, 4)
        )
        return tuple(
            EscReading(
                rpm=w * self.RPM_PER_RAD_S + float(noise[i]),
                voltage_V=v,
                current_A=p_elec[i] / v,
                temperature_K=300.0,
            )
            for i, w in enumerate(speeds_rad_s)
        )
