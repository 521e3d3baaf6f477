"""The simulated stand: plant, rotors, wind and sensors, advanced in fixed steps.

The stand is the physical world for dry runs and tests. It knows nothing of drivers or the
runtime: twins read its sensors and write motor commands into it; whoever owns the clock calls
:meth:`Stand.advance`. Per step the rotors see the wind at their hubs (wind minus hub motion
Ω × r), the full rotor model gives thrust, yaw reaction and flapping hub moment of each rotor
(``sim.rotor``), and the plant integrates Eq. 1 with their sum held over the step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control.probes import ProbeModel
from control.so3 import FloatArray, axis_angle
from sim import rotor
from sim.params import ROTOR_DIRECTIONS_B, SPIN_DIRECTIONS, StandParams
from sim.plant import AttitudePlant, AttitudeState, thrust_moment
from sim.sensors import (
    EscReading,
    EscTelemetryModel,
    ImuModel,
    ImuReading,
    ProbeSensorModel,
    SensorsConfig,
)
from sim.wind import WindField

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class InitialCondition:
    """R(0) as an axis and angle, and Ω(0)."""

    axis_angle_deg: tuple[float, ...] = field(
        default=(0.0, 0.0, 1.0, 0.0),
        metadata={"unit": "(-, -, -, deg)", "doc": "rotation axis (x, y, z) and angle of R(0)"},
    )
    omega_B_rad_s: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.0), metadata={"unit": "rad/s", "doc": "body rate Ω(0)"}
    )

    def __post_init__(self) -> None:
        if len(self.axis_angle_deg) != 4:
            raise ValueError(
                f"axis_angle_deg: must be [x, y, z, angle_deg], got {list(self.axis_angle_deg)}"
            )
        if self.axis_angle_deg[3] != 0.0 and math.hypot(*self.axis_angle_deg[:3]) == 0.0:
            raise ValueError("axis_angle_deg: the axis must be non-zero for a non-zero angle")
        if len(self.omega_B_rad_s) != 3:
            raise ValueError(
                f"omega_B_rad_s: must have 3 components, got {list(self.omega_B_rad_s)}"
            )

    def rotation(self) -> FloatArray:
        x, y, z, ang = self.axis_angle_deg
        if ang == 0.0:
            return np.eye(3)
        return axis_angle((x, y, z), math.radians(ang))

    def state(self) -> AttitudeState:
        return AttitudeState(self.rotation(), np.array(self.omega_B_rad_s, dtype=float))


class Stand:
    """One simulated stand; see the module docstring.

    Parameters
    ----------
    params
        Plant parameters (Table 1).
    initial
        R(0) and Ω(0), applied at construction and again at :meth:`release`.
    wind
        Inertial wind field; None for still air. Its time is the stand's time since release
        (the wind tunnel is off while the stand is held for arming).
    sensors, probes, imu_rate_hz, rng
        Sensor error models, the probes' geometry, the IMU output rate (its noise is specified
        as densities), and the root generator from which each noise source gets its own stream.
    rotor_model
        "bemt": blade-element thrust with inflow and flapping (the paper's full model);
        "static": T = k ω² through the nominal point, no aerodynamic moment.
    """

    def __init__(
        self,
        params: StandParams,
        initial: InitialCondition | None = None,
        *,
        wind: WindField | None = None,
        sensors: SensorsConfig | None = None,
        probes: tuple[ProbeModel, ...] = (),
        imu_rate_hz: float = 800.0,
        rng: np.random.Generator | None = None,
        rotor_model: str = "bemt",
    ) -> None:
        if rotor_model not in ("bemt", "static"):
            raise ValueError(f"rotor_model: must be bemt or static, got {rotor_model!r}")
        self.params = params
        self.plant = AttitudePlant(params.inertia_kg_m2)
        self.initial = initial or InitialCondition()
        self.state = self.initial.state()
        self.t_s = 0.0
        self.t_release_s = 0.0
        self.held = False
        self.wind = wind
        self._extra_gusts: list[tuple[float, float, float, tuple[float, float, float]]] = []
        self.rotor_model = rotor_model
        self._rc = rotor.rotor_constants(params)
        w_nom = params.nominal_speed_rad_s
        # Static thrust through the nominal point (used by rotor_model = "static").
        self._k_thrust = params.nominal_thrust_N / (w_nom * w_nom)
        if rotor_model == "static":
            self._k_still = self._k_thrust
        else:
            w_ref = float(rotor.speed_for_thrust(self._rc, params.nominal_thrust_N))
            self._k_still = params.nominal_thrust_N / (w_ref * w_ref)
        self.max_speed_rad_s = self.speed_for_thrust(params.max_thrust_N)
        self._hubs = tuple(
            (params.arm_m * d[0], params.arm_m * d[1], params.arm_m * d[2])
            for d in ROTOR_DIRECTIONS_B
        )
        # Motors start at the still-air speed of the nominal thrust T0; see release().
        self.hover_speed_rad_s = self.speed_for_thrust(params.nominal_thrust_N)
        self.rotor_speed_rad_s: list[float] = [self.hover_speed_rad_s] * 4
        self.speed_cmd_rad_s: list[float] = [self.hover_speed_rad_s] * 4
        self._direct_thrust: tuple[float, float, float, float] | None = None
        self.thrust_N: tuple[float, float, float, float] = (params.nominal_thrust_N,) * 4
        self.M_aero_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.last_aero: rotor.RotorAero | None = None
        # Sensors, each with its own random stream.
        sensors = sensors or SensorsConfig(ideal=True)
        root = rng if rng is not None else np.random.default_rng(0)
        g_imu, g_probe, g_esc = root.spawn(3)
        self.sensors = sensors
        self.imu_model = ImuModel(sensors.imu, imu_rate_hz, g_imu, ideal=sensors.ideal)
        self.probe_model = ProbeSensorModel(
            sensors.probes, probes, params.air_density_kg_m3, g_probe, ideal=sensors.ideal
        )
        self.esc_model = EscTelemetryModel(
            sensors.escs, params.torque_coefficient_m, g_esc, ideal=sensors.ideal
        )
        self._update_thrust(0.0)

    # --- inputs -------------------------------------------------------------------------
    def command_speed(self, omega_rad_s: tuple[float, ...]) -> None:
        """Set the four motor speed setpoints (rad/s), clamped to [0, max speed]."""
        wmax = self.max_speed_rad_s
        self.speed_cmd_rad_s = [min(wmax, max(0.0, float(w))) for w in omega_rad_s]

    def speed_for_thrust(self, thrust_N: float) -> float:
        """Still-air rotor speed (rad/s) that gives ``thrust_N``: the ESCs' thrust curve."""
        if thrust_N <= 0.0:
            return 0.0
        # In still air blade-element thrust is exactly ∝ ω² (the inflow ratio of hover does not
        # depend on ω), so the inverse is a square root through one evaluated point.
        return math.sqrt(thrust_N / self._k_still)

    def command_thrust(self, thrust_N: tuple[float, ...]) -> None:
        """Set motor speeds for the still-air thrusts ``thrust_N`` (the in-memory ESC twin)."""
        self.command_speed(tuple(self.speed_for_thrust(t) for t in thrust_N))

    def set_thrust_direct(self, thrust_N: tuple[float, float, float, float]) -> None:
        """Ideal actuators: these thrusts act from the next step on, with no lag, no limits and
        no rotor model (the paper's unsaturated reference case). Only simulations can do it."""
        self._direct_thrust = thrust_N

    # --- holding the stand (arming before a dry run) --------------------------------------
    def hold(self) -> None:
        """Pin the stand at R(0) with Ω = 0: the sensors stream, the attitude does not move."""
        self.held = True
        self.state.omega[:] = 0.0

    def release(self) -> None:
        """Let go at R(0) with Ω(0), rotors at the speed of T0: t = 0 of a scenario.

        Setting the rotor speeds models the operator's spin-up before release, so that the
        paper's initial conditions hold exactly at t = 0 whatever the idle speed was.
        """
        self.held = False
        self.t_release_s = self.t_s
        self.state = self.initial.state()
        w = self.hover_speed_rad_s
        self.rotor_speed_rad_s = [w] * 4
        self.speed_cmd_rad_s = [w] * 4
        self._update_thrust(0.0)

    # --- dynamics -----------------------------------------------------------------------
    def add_gust(
        self,
        t_start_s: float,
        amplitude_m_s: float,
        duration_s: float,
        direction_W: tuple[float, ...],
    ) -> None:
        """An extra 1-cosine gust (time since release), e.g. from an operator's command."""
        n = math.sqrt(sum(d * d for d in direction_W))
        if not (n > 0.0 and duration_s > 0.0):
            raise ValueError("gust: direction must be non-zero and duration > 0")
        d = tuple(x / n for x in direction_W)
        self._extra_gusts.append((t_start_s, amplitude_m_s, duration_s, (d[0], d[1], d[2])))

    def wind_W(self) -> tuple[float, float, float]:
        """Inertial wind now (m/s); still air while held and before release."""
        if self.held or (self.wind is None and not self._extra_gusts):
            return (0.0, 0.0, 0.0)
        t = max(0.0, self.t_s - self.t_release_s)
        wx, wy, wz = self.wind.velocity_W(t) if self.wind is not None else (0.0, 0.0, 0.0)
        for t0, amp, dur, (dx, dy, dz) in self._extra_gusts:
            tau = t - t0
            if 0.0 <= tau <= dur:
                v = 0.5 * amp * (1.0 - math.cos(2.0 * math.pi * tau / dur))
                wx, wy, wz = wx + v * dx, wy + v * dy, wz + v * dz
        return (wx, wy, wz)

    def relative_wind_B(self) -> tuple[float, float, float]:
        """Air velocity relative to the pivot, body frame (m/s): Rᵀ w_W (the pivot is fixed)."""
        wx, wy, wz = self.wind_W()
        # On Python floats (one tolist, not nine numpy scalar reads): the same operations in
        # the same order, so the same numbers; 3.0 -> 1.5 us a call.
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.state.R.tolist()
        return (
            float(r00 * wx + r10 * wy + r20 * wz),
            float(r01 * wx + r11 * wy + r21 * wz),
            float(r02 * wx + r12 * wy + r22 * wz),
        )

    def _update_thrust(self, dt: float) -> tuple[float, float, float]:
        """Motor lag, then thrusts and the aerodynamic moment; returns the total moment."""
        p = self.params
        direct = self._direct_thrust
        w = self.rotor_speed_rad_s
        if direct is not None:
            # Ideal actuators: the thrusts are exactly the commanded ones (any value); the
            # rotors turn at the still-air speed of each thrust so that the flapping moment in
            # wind is still the full model's.
            for i in range(4):
                w[i] = self.speed_for_thrust(direct[i])
        elif dt > 0.0:
            tau = p.motor_time_constant_s
            a = 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)
            c = self.speed_cmd_rad_s
            for i in range(4):
                w[i] += a * (c[i] - w[i])
        if self.rotor_model == "static":
            k = self._k_thrust
            T = direct or (k * w[0] * w[0], k * w[1] * w[1], k * w[2] * w[2], k * w[3] * w[3])
            self.thrust_N = T
            self.M_aero_Nm = (0.0, 0.0, 0.0)
            return thrust_moment(T, p.arm_m, p.torque_coefficient_m)
        # Air relative to each hub: wind minus the hub's velocity Ω × r.
        vx, vy, vz = self.relative_wind_B()
        om = self.state.omega
        ox, oy, oz = float(om[0]), float(om[1]), float(om[2])
        v_rel = [
            (vx - (oy * hz - oz * hy), vy - (oz * hx - ox * hz), vz - (ox * hy - oy * hx))
            for hx, hy, hz in self._hubs
        ]
        aero = rotor.rotor_aero(self._rc, w, v_rel)
        self.last_aero = aero
        if direct is not None:
            self.thrust_N = direct
        else:
            Ta = aero.thrust_N
            self.thrust_N = (float(Ta[0]), float(Ta[1]), float(Ta[2]), float(Ta[3]))
        T = self.thrust_N
        tq = aero.torque_B_Nm.sum(axis=0)
        # torque_B holds the yaw reaction of the model's thrust; the rest is the hub moment.
        yaw_model = -p.torque_coefficient_m * sum(
            sd * float(t) for sd, t in zip(SPIN_DIRECTIONS, aero.thrust_N, strict=True)
        )
        self.M_aero_Nm = (float(tq[0]), float(tq[1]), float(tq[2]) - yaw_model)
        Mt = thrust_moment(T, p.arm_m, p.torque_coefficient_m)  # Eq. 3: levers and yaw reaction
        return (Mt[0] + self.M_aero_Nm[0], Mt[1] + self.M_aero_Nm[1], Mt[2] + self.M_aero_Nm[2])

    def advance(self, dt: float) -> None:
        """Advance the stand by ``dt`` seconds."""
        M = self._update_thrust(dt)
        self.t_s += dt
        if self.held:
            return
        self.plant.step(self.state, M, dt)

    # --- sensors ------------------------------------------------------------------------
    def specific_force_B(self) -> tuple[float, float, float]:
        """Accelerometer truth at the pivot (m/s²): −g expressed in the body frame."""
        R = self.state.R
        return (
            GRAVITY_M_S2 * float(R[2, 0]),
            GRAVITY_M_S2 * float(R[2, 1]),
            GRAVITY_M_S2 * float(R[2, 2]),
        )

    def omega_tuple(self) -> tuple[float, float, float]:
        om = self.state.omega
        return (float(om[0]), float(om[1]), float(om[2]))

    def imu_reading(self) -> ImuReading:
        """What the IMU outputs now (its noise advances one sample per call)."""
        return self.imu_model.sample(
            self.t_s, self.state.R, self.state.omega, self.specific_force_B()
        )

    def probe_dp(self) -> tuple[float, ...]:
        """Differential pressure (Pa) of every probe now."""
        return self.probe_model.sample(self.t_s, self.relative_wind_B(), self.omega_tuple())

    def esc_readings(self) -> tuple[EscReading, ...]:
        """Telemetry of the four ESCs now."""
        return self.esc_model.sample(self.rotor_speed_rad_s, self.thrust_N)
