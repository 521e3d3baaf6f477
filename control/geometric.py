"""The geometric attitude controller of Craig & Paley (Eq. 14), with thrust saturation.

v = H⁻¹ J [−k_R e_R − k_Ω e_Ω − J⁻¹(−Ω×JΩ + M_aero) − Ω̂ Rᵀ R_d Ω_d + Rᵀ R_d Ω̇_d]

split as v = δ + u: δ is the cost of feedback linearisation (everything but the gains) and
u = H⁻¹ J (−k_R e_R − k_Ω e_Ω) the stabilising part (Prop. 2). In Eq. 13-14 the paper prints
Rᵀ R_d Ω̂_d where Lee, Leok and McClamroch (its ref. 7) have Rᵀ R_d dΩ_d/dt; we use the latter.

Optional integral action adds −k_I e_I to the stabilising part (in the same J-scaled units),
with e_I the integral of e_R, clamped, and frozen while the allocation saturates (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control.allocation import SATURATION_MODES, saturate
from control.record import record
from control.so3 import FloatArray

_I3 = np.eye(3)
_ZERO3 = np.zeros(3)


@dataclass(frozen=True, slots=True)
class ControlModel:
    """What the controller believes about the stand (may differ from the plant)."""

    inertia_kg_m2: tuple[float, float, float]
    arm_m: float
    """ℓ/2: lever of each rotor about the pivot."""
    torque_coefficient_m: float
    """c_m: yaw reaction torque per newton of thrust."""
    nominal_thrust_N: float
    max_thrust_N: float

    @property
    def thrust_margin_N(self) -> float:
        """T' of Lemma 1."""
        return min(self.max_thrust_N - self.nominal_thrust_N, self.nominal_thrust_N)


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Gains and modes (the ``[controller]`` section of rig.toml)."""

    k_R: float = field(
        default=400.0, metadata={"unit": "1/s^2", "doc": "attitude gain of Eq. 14", "gt": 0.0}
    )
    k_Omega: float = field(
        default=40.0, metadata={"unit": "1/s", "doc": "rate gain of Eq. 14", "gt": 0.0}
    )
    saturation: str = field(
        default="clip",
        metadata={
            "unit": "",
            "doc": "thrust saturation: none | clip | prioritized",
            "choices": SATURATION_MODES,
        },
    )
    flow_sensing: bool = field(
        default=True,
        metadata={"unit": "", "doc": "feed the Eq. 2 moment forward from the wind estimate"},
    )
    epsilon_N: float = field(
        default=0.2,
        metadata={"unit": "N", "doc": "authority reserved for stabilisation in Prop. 2", "ge": 0.0},
    )
    k_I: float = field(
        default=0.0,
        metadata={"unit": "1/s^3", "doc": "integral gain on e_R; 0 disables", "ge": 0.0},
    )
    integral_limit: float = field(
        default=0.05,
        metadata={"unit": "rad s", "doc": "clamp on each component of ∫e_R dt", "gt": 0.0},
    )


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Desired attitude R_d (world <- body), body rate Ω_d and its derivative."""

    R_d: FloatArray
    omega_d: FloatArray = field(default_factory=lambda: _ZERO3.copy())
    domega_d: FloatArray = field(default_factory=lambda: _ZERO3.copy())

    @staticmethod
    def hold(R_d: FloatArray | None = None) -> Setpoint:
        return Setpoint(R_d=_I3.copy() if R_d is None else R_d)


@record
class ControllerState:
    """The only memory of the controller: the integral of e_R (rad s)."""

    e_I: tuple[float, float, float] = (0.0, 0.0, 0.0)


@record
class ControlOutput:
    """Everything one controller tick computed, for the motors, the log and the operator."""

    thrust_N: tuple[float, float, float, float]
    thrust_demand_N: tuple[float, float, float, float]
    saturated: tuple[bool, bool, bool, bool]
    v: tuple[float, float, float]
    v_applied: tuple[float, float, float]
    delta: tuple[float, float, float]
    u: tuple[float, float, float]
    e_R: tuple[float, float, float]
    e_Omega_rad_s: tuple[float, float, float]
    psi: float
    error_angle_rad: float
    lemma1_slack_N: float
    prop2_slack_N: float
    M_aero_ff_Nm: tuple[float, float, float]


def control_step(
    R: FloatArray,
    omega: FloatArray,
    setpoint: Setpoint,
    M_aero_ff: tuple[float, float, float],
    model: ControlModel,
    params: ControllerParams,
    state: ControllerState,
    dt: float,
) -> tuple[ControlOutput, ControllerState]:
    """One tick of Eq. 14 plus allocation and saturation.

    Parameters
    ----------
    R, omega
        Measured attitude (world <- body) and body rate (rad/s).
    setpoint
        R_d, Ω_d (rad/s), dΩ_d/dt (rad/s²).
    M_aero_ff
        Aerodynamic moment fed forward (N m, body frame); zeros for inertial-only control.
    dt
        Tick period (s), used only by the integrator.
    """
    m = np.asarray(R, dtype=float)
    w = np.asarray(omega, dtype=float).reshape(3)
    return control_step_flat(
        tuple(m.reshape(9).tolist()),
        (float(w[0]), float(w[1]), float(w[2])),
        setpoint,
        M_aero_ff,
        model,
        params,
        state,
        dt,
        R_array=m,
    )


# The last setpoint seen and whether it is the level hold (R_d = I, Ω_d = dΩ_d/dt = 0): a
# setpoint is immutable (its arrays are never changed in place) and changes rarely, so the
# test runs once per setpoint object. One tuple, replaced whole: safe across threads.
_last_setpoint: tuple[Setpoint | None, bool] = (None, False)


def _is_level_hold(sp: Setpoint) -> bool:
    global _last_setpoint
    last = _last_setpoint
    if last[0] is sp:
        return last[1]
    level = bool(np.array_equal(sp.R_d, _I3) and not np.any(sp.omega_d) and not np.any(sp.domega_d))
    _last_setpoint = (sp, level)
    return level


def control_step_flat(
    R: tuple[float, ...],
    omega: tuple[float, float, float],
    setpoint: Setpoint,
    M_aero_ff: tuple[float, float, float],
    model: ControlModel,
    params: ControllerParams,
    state: ControllerState,
    dt: float,
    *,
    R_array: FloatArray | None = None,
) -> tuple[ControlOutput, ControllerState]:
    """:func:`control_step` on plain floats, the control loop's path: ``R`` as its nine entries
    row by row (:func:`control.so3.R_flat_from_quat`), ``omega`` as three floats.

    Scalar code throughout (numpy's per-call overhead dominates at 3x3), with one exception
    that keeps the results bit-identical to the array formulation: unless the setpoint is the
    level hold (R_d = I, Ω_d = dΩ_d/dt = 0, where R_dᵀR = R exactly), R_dᵀR and the setpoint
    terms are numpy products as before (OpenBLAS fuses multiply-adds, which plain floats cannot
    reproduce). ``R_array``: R as a 3x3 array when the caller has one.
    """
    J1, J2, J3 = model.inertia_kg_m2
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    if _is_level_hold(setpoint):
        E00, E01, E02, E10, E11, E12, E20, E21, E22 = r00, r01, r02, r10, r11, r12, r20, r21, r22
        a1 = a2 = a3 = b1 = b2 = b3 = 0.0
    else:
        if R_array is None:
            R_array = np.array(R, dtype=float).reshape(3, 3)
        E = setpoint.R_d.T @ R_array  # R_d^T R
        E00, E01, E02, E10, E11, E12, E20, E21, E22 = E.reshape(9).tolist()
        Et = E.T  # R^T R_d
        a1, a2, a3 = (Et @ setpoint.omega_d).tolist()  # R^T R_d Ω_d
        b1, b2, b3 = (Et @ setpoint.domega_d).tolist()  # R^T R_d dΩ_d/dt
    eR1 = 0.5 * (E21 - E12)
    eR2 = 0.5 * (E02 - E20)
    eR3 = 0.5 * (E10 - E01)
    # |e_R| = sin θ and tr = 1 + 2 cos θ; atan2 keeps θ (and Ψ = 1 − cos θ = 2 sin²(θ/2))
    # accurate for tiny errors, where ½(3 − tr) would cancel to rounding noise
    # (so3.angle_from_trace and so3.psi_from_angle, inlined).
    theta = math.atan2(
        math.sqrt(eR1 * eR1 + eR2 * eR2 + eR3 * eR3), 0.5 * ((E00 + E11 + E22) - 1.0)
    )
    sh = math.sin(0.5 * theta)
    psi = 2.0 * sh * sh
    p, q, r = omega
    eW1, eW2, eW3 = p - a1, q - a2, r - a3

    # Integral of e_R with clamping; anti-windup freezes it below when the motors saturate.
    eI1, eI2, eI3 = state.e_I
    kR, kW, kI = params.k_R, params.k_Omega, params.k_I
    if kI > 0.0:
        lim = params.integral_limit
        eI1 = min(lim, max(-lim, eI1 + eR1 * dt))
        eI2 = min(lim, max(-lim, eI2 + eR2 * dt))
        eI3 = min(lim, max(-lim, eI3 + eR3 * dt))

    arm, cm = model.arm_m, model.torque_coefficient_m
    # Stabilising part u = H^-1 J (-k_R e_R - k_Ω e_Ω - k_I e_I).
    u1 = J1 * (-kR * eR1 - kW * eW1 - kI * eI1) / arm
    u2 = J2 * (-kR * eR2 - kW * eW2 - kI * eI2) / arm
    u3 = J3 * (-kR * eR3 - kW * eW3 - kI * eI3) / cm
    # Cost of feedback linearisation δ = H^-1 [Ω×JΩ − M_aero + J(−Ω×(RᵀR_dΩ_d) + RᵀR_d dΩ_d)].
    gx = (J3 - J2) * q * r  # (Ω × JΩ)_x = q J3 r − r J2 q
    gy = (J1 - J3) * r * p
    gz = (J2 - J1) * p * q
    cx = q * a3 - r * a2  # Ω × (RᵀR_dΩ_d)
    cy = r * a1 - p * a3
    cz = p * a2 - q * a1
    Mx, My, Mz = M_aero_ff
    d1 = (gx - Mx + J1 * (-cx + b1)) / arm
    d2 = (gy - My + J2 * (-cy + b2)) / arm
    d3 = (gz - Mz + J3 * (-cz + b3)) / cm
    v1, v2, v3 = d1 + u1, d2 + u2, d3 + u3
    v = (v1, v2, v3)

    # Allocation (Eq. 8, allocation.allocate) and saturation (allocation.saturate, whose
    # unsaturated case is inlined: the demand is the command).
    T0, Tmax = model.nominal_thrust_N, model.max_thrust_N
    demand = (
        T0 - 0.5 * v2 - 0.25 * v3,
        T0 + 0.5 * v2 - 0.25 * v3,
        T0 + 0.5 * v1 + 0.25 * v3,
        T0 - 0.5 * v1 + 0.25 * v3,
    )
    t1, t2, t3, t4 = demand
    s1 = t1 < 0.0 or t1 > Tmax
    s2 = t2 < 0.0 or t2 > Tmax
    s3 = t3 < 0.0 or t3 > Tmax
    s4 = t4 < 0.0 or t4 > Tmax
    mode = params.saturation
    if (s1 or s2 or s3 or s4) and mode != "none":
        alloc = saturate(v, T0, Tmax, mode)
        thrust, v_applied, saturated = alloc.thrust_N, alloc.v_applied, alloc.saturated
        if kI > 0.0:
            eI1, eI2, eI3 = state.e_I  # anti-windup: do not integrate while saturated
    else:
        thrust, v_applied, saturated = demand, v, (s1, s2, s3, s4)
        if kI > 0.0 and (s1 or s2 or s3 or s4):
            eI1, eI2, eI3 = state.e_I
    # T' of Lemma 1 and the slacks of Eq. 19 and Eq. 24 (allocation.lemma1_slack, prop2_slack).
    T_margin = Tmax - T0
    if T_margin > T0:
        T_margin = T0
    a = abs(2.0 * v2) + abs(v3)
    c = abs(2.0 * v1) + abs(v3)
    lemma1 = 4.0 * T_margin - (c if c > a else a)
    a = abs(2.0 * d2) + abs(d3)
    c = abs(2.0 * d1) + abs(d3)
    prop2 = 4.0 * T_margin - (c if c > a else a) - params.epsilon_N
    out = ControlOutput(
        thrust,
        demand,
        saturated,
        v,
        v_applied,
        (d1, d2, d3),
        (u1, u2, u3),
        (eR1, eR2, eR3),
        (eW1, eW2, eW3),
        psi,
        theta,
        lemma1,
        prop2,
        (Mx, My, Mz),
    )
    return out, ControllerState((eI1, eI2, eI3))
