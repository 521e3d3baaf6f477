"""Compiled single-stand core: the closed loop of one stand in numba kernels.

:class:`FastStand` advances the same model as :class:`sim.stand.Stand` (rotor model ``"bemt"``,
ideal sensors) driven by :func:`control.geometric.control_step` on the true state, as the lockstep
dry run wires them, every step inside ``@njit(cache=True)`` kernels on float64 arrays. The
kernels have explicit signatures: they are compiled when this module is first imported (about
10 s) and loaded from numba's cache after that (about 0.3 s). Per step, in the order of the
single-stand loop:

1. Eq. 14 on (R, Ω), allocation (Eq. 8) and the configured saturation (``none`` / ``clip`` /
   ``prioritized``, as :func:`control.allocation.saturate`), optional integral action with
   clamping and anti-windup (:func:`control.geometric.control_step`);
2. the ESC twin: still-air rotor speed of each thrust command, clamped to [0, ω_max]
   (:meth:`Stand.command_thrust`), or ideal actuators (:meth:`Stand.set_thrust_direct`);
3. the first-order motor lag, then the rotors of :mod:`sim.rotor` (blade-element thrust with
   Glauert inflow, the same Newton iteration and bracketed fallback, first-harmonic flapping and
   its hub moment, yaw reaction) at each hub in the air ``Rᵀ w_W − Ω × r_hub``
   (:meth:`Stand.advance`);
4. the RKMK4 step of :class:`sim.plant.AttitudePlant` with the moment held over the step.

The arithmetic is that of the reference written out in the same order, so the only differences
are rounding: numpy's 3x3 products (OpenBLAS, fused multiply-adds) in the reference against plain
products here. tests/test_fast.py checks the trajectories against Stand + control_step.

Wind: a :class:`sim.wind.WindField` of steady wind and 1-cosine gust trains is evaluated inside the
kernel with the formulas of ``WindField.velocity_W``; any other wind (turbulence, CSV series, or
any object with ``velocity_W(t)``) is evaluated in Python each step and handed to the kernel.

:class:`CompiledStand` is the other use of the same kernels: :class:`sim.stand.Stand` with the
motor lag, rotors and plant step of ``Stand.advance`` in one kernel call (``_stand_step``) and
everything else (wind, commands, holding, sensors) the base class's; dry runs and the twin
process use it with ``sim.plant_core = "compiled"`` (rig/dryrun.py ``build_stand``).

numba is a dependency of flowrig; where it cannot be imported (a broken or partial install),
importing this module raises :class:`FastCoreUnavailable`, an ImportError.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from control.allocation import SATURATION_MODES
from control.geometric import ControllerParams, ControlModel, Setpoint
from control.probes import ProbeModel
from sim import rotor
from sim.params import ROTOR_DIRECTIONS_B, StandParams
from sim.rotor import LAMBDA_AXIAL_MAX, MU_MAX, OMEGA_EPS_RAD_S
from sim.sensors import SensorsConfig
from sim.stand import InitialCondition, Stand
from sim.wind import WindField

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class FastCoreUnavailable(ImportError):
    """The compiled core needs numba (a dependency of flowrig): ``pip install 'numba>=0.60'``."""


try:
    from numba import njit
except ImportError as _err:  # pragma: no cover - exercised only without numba
    raise FastCoreUnavailable(
        "sim.fast needs numba, a dependency of flowrig that cannot be imported here: "
        "pip install 'numba>=0.60'"
    ) from _err

from control.compiled import eq14_split, saturated_thrust  # noqa: E402  # numba kernels, so after numba


class _Wind(Protocol):
    def velocity_W(self, t_s: float) -> tuple[float, float, float]: ...


# ---------------------------------------------------------------------------------------------
# Array layouts (module constants: numba freezes them into the kernels)
# ---------------------------------------------------------------------------------------------

# State vector x.
X_R = 0  # R row-major (9)
X_W = 9  # Ω (3)
X_ROT = 12  # rotor speeds (4)
X_CMD = 16  # speed setpoints (4)
X_EI = 20  # ∫e_R dt (3)
X_T = 23  # time since release [s]
X_THRUST = 24  # rotor thrusts of the last step (4)
X_MAERO = 28  # hub (flapping) + residual yaw moment of the last step, as Stand.M_aero_Nm (3)
X_TCMD = 31  # thrust commands of the last tick (4)
X_SAT = 35  # saturation flags of the last tick, 0 / 1 (4)
X_ANGLE = 39  # attitude error angle θ of the last tick [rad]
X_PSI = 40  # Ψ of the last tick
X_STATUS = 41  # 0 ok; k > 0: step k produced a rotor speed that is not >= 0 (NaN)
N_STATE = 42
# Recorded per step: the state up to and including the error angle.
N_REC = 40

# Constants vector k.
K_J = 0  # plant inertia J1, J2, J3
K_IJ = 3  # 1 / J
K_ARM = 6  # plant ℓ/2
K_CM = 7  # plant c_m
K_TAU = 8  # motor time constant
K_KSTILL = 9  # ESC curve T = k ω² (Stand._k_still)
K_WMAX = 10  # ω of T_max
K_CJ = 11  # controller model inertia (3)
K_CARM = 14
K_CCM = 15
K_T0 = 16
K_TMAX = 17
K_KR = 18
K_KW = 19
K_KI = 20
K_ILIM = 21
K_SAT = 22  # 0 none, 1 clip, 2 prioritized
K_IDEAL = 23  # 1: ideal actuators (thrust as commanded)
K_FF = 24  # 1: feed the previous step's M_aero forward
K_RD = 25  # R_d row-major (9)
K_WD = 34  # Ω_d (3)
K_DWD = 37  # dΩ_d/dt (3)
K_STEADY = 40  # steady wind, world frame (3)
K_HUB = 43  # hub positions r_i (4 x 3)
# rotor constants (sim.rotor.RotorConstants)
K_INV_R = 55
K_TF = 56
K_CT0 = 57
K_CT2 = 58
K_CTL = 59
K_NU0 = 60
K_OB0 = 61
K_KB = 62
K_OFFS = 63
K_SHEAR = 64
K_HALFNB = 65
K_RCM = 66
K_SPIN = 67  # (4)
K_CB = 71
K_CC = 72
K_GJ1 = 73
K_GI0Q = 74
K_CR0 = 75
K_CR0MU2 = 76
K_GI1 = 77
K_CR2 = 78
K_GI0 = 79
K_K0Q = 80
K_TWOB1 = 81
K_K0 = 82
K_K1 = 83
K_I1 = 84
N_CONST = 85

# Gust trains: one row each (start, duration, period, train length, A/2, 2π/duration, dx, dy, dz).
N_GUST = 9

SATURATION_CODES = {mode: i for i, mode in enumerate(SATURATION_MODES)}

# The inflow iteration of sim.rotor.
_NEWTON_TOL = 1e-12
_NEWTON_MAX_ITER = 12
_BISECT_MAX_ITER = 80
_S_EPS2 = 1e-24


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@njit("f8(f8, f8, f8, f8, f8)", cache=True)
def _inflow_bracketed(mu2: float, lam_ax: float, A: float, B: float, lam: float) -> float:
    """sim.rotor._inflow_bracketed_scalar."""
    h = math.sqrt(0.5 * abs(A)) + 1e-9
    lo = min(lam_ax, 0.0) - h
    hi = max(lam_ax, 0.0) + h
    hB = 0.5 * B
    hA = 0.5 * A
    lam = min(max(lam, lo), hi)
    for _ in range(_BISECT_MAX_ITER):
        s2 = mu2 + lam * lam + _S_EPS2
        s = math.sqrt(s2)
        d = lam - lam_ax
        G = d * s + hB * lam - hA
        if G < 0.0:
            lo = lam
        else:
            hi = lam
        gp = (s2 + lam * d) / s + hB
        new = lam - G / gp if gp > 0.0 else 0.5 * (lo + hi)
        if not lo < new < hi:
            new = 0.5 * (lo + hi)
        if abs(new - lam) < _NEWTON_TOL or hi - lo < _NEWTON_TOL:
            return new
        lam = new
    return lam


@njit("f8(f8, f8, f8, f8, f8)", cache=True)
def _inflow(mu: float, mu2: float, lam_ax: float, A: float, B: float) -> float:
    """sim.rotor._inflow_scalar: Glauert inflow solved jointly with C_T = A − Bλ."""
    hB = 0.5 * B
    hA = 0.5 * A
    bq = B - 2.0 * lam_ax
    lam_q = 0.25 * (math.sqrt(max(bq * bq + 8.0 * A, 0.0)) - bq)
    s0 = math.sqrt(mu2 + lam_q * lam_q)
    lam = (2.0 * s0 * lam_ax + A) / (2.0 * s0 + B)
    if lam_ax >= 0.0 or 8.0 * mu2 >= lam_ax * lam_ax or (lam > 0.0 and lam_ax * mu + hA > 0.0):
        for _ in range(_NEWTON_MAX_ITER):
            s2 = mu2 + lam * lam + _S_EPS2
            s = math.sqrt(s2)
            d = lam - lam_ax
            step = (d * s + hB * lam - hA) / ((s2 + lam * d) / s + hB)
            lam -= step
            if abs(step) < _NEWTON_TOL:
                return lam
    return _inflow_bracketed(mu2, lam_ax, A, B, lam)


@njit("UniTuple(f8, 4)(f8[::1], i8, f8, f8, f8, f8)", cache=True)
def _rotor(
    k: FloatArray, i: int, w: float, vx: float, vy: float, vz: float
) -> tuple[float, float, float, float]:
    """Rotor i of sim.rotor._rotor_aero_one_stand: thrust and moment (Mx, My, Mz), body frame."""
    ws = w if w > OMEGA_EPS_RAD_S else OMEGA_EPS_RAD_S
    iw = k[K_INV_R] / ws
    vh = math.sqrt(vx * vx + vy * vy)
    mu = vh * iw
    if mu > MU_MAX:
        mu = MU_MAX
    lam_ax = -vz * iw
    if lam_ax > LAMBDA_AXIAL_MAX:
        lam_ax = LAMBDA_AXIAL_MAX
    elif lam_ax < -LAMBDA_AXIAL_MAX:
        lam_ax = -LAMBDA_AXIAL_MAX
    mu2 = mu * mu
    A = k[K_CT0] + k[K_CT2] * mu2
    lam = _inflow(mu, mu2, lam_ax, A, k[K_CTL])
    w2 = w * w
    thrust = k[K_TF] * w2 * (A - k[K_CTL] * lam)
    if vh > 0.0:
        ux = vx / vh
        uy = vy / vh
    else:
        ux = 0.0
        uy = 0.0
    # sim.rotor._flap_and_moment (β_max and φ_D are not needed by the dynamics)
    iws2 = 1.0 / (ws * ws)
    nu_sq = k[K_NU0] + k[K_OB0] * iws2
    d = nu_sq - 1.0
    b = k[K_CB] * mu
    c = k[K_CC] * mu
    q = k[K_GI0Q] * mu2
    f = k[K_GJ1] + q
    h = q - k[K_GJ1]
    w2r = w2 * iws2
    r0 = (k[K_CR0] + k[K_CR0MU2] * mu2 - k[K_GI1] * lam) * w2r
    r2 = mu * (k[K_CR2] - k[K_GI0] * lam) * w2r
    m = d * d - f * h
    cd = c * d
    idet = 1.0 / (nu_sq * m - b * cd)
    fr2 = f * r2
    beta0 = (r0 * m + b * fr2) * idet
    beta1c = -(nu_sq * fr2 + r0 * cd) * idet
    beta1s = (r2 * (nu_sq * d - b * c) + r0 * c * h) * idet
    k_hub = k[K_KB] + k[K_OFFS] * w2
    sh = k[K_SHEAR] * w2
    q0 = k[K_K0Q] * mu2
    m1c = k_hub * beta1c - sh * (k[K_K1] * mu * beta0 + (k[K_I1] + q0) * beta1s)
    m1s = k_hub * beta1s + sh * (mu * (k[K_TWOB1] - k[K_K0] * lam) + (k[K_I1] - q0) * beta1c)
    s = k[K_SPIN + i]
    sm1s = s * m1s
    mx = k[K_HALFNB] * (sm1s * ux + m1c * uy)
    my = k[K_HALFNB] * (sm1s * uy - m1c * ux)
    mz = -k[K_RCM] * s * thrust
    return thrust, mx, my, mz


@njit("UniTuple(f8, 3)(f8[::1], f8[:, ::1], f8[:, ::1], i8, f8)", cache=True)
def _wind(
    k: FloatArray, gusts: FloatArray, samples: FloatArray, j: int, t: float
) -> tuple[float, float, float]:
    """World-frame wind at time t: samples[j] if given, else steady + gust trains
    (WindField.velocity_W)."""
    if samples.shape[0] > 0:
        return samples[j, 0], samples[j, 1], samples[j, 2]
    x = k[K_STEADY]
    y = k[K_STEADY + 1]
    z = k[K_STEADY + 2]
    for g in range(gusts.shape[0]):
        r = t - gusts[g, 0]
        if 0.0 <= r < gusts[g, 3]:
            period = gusts[g, 2]
            tau = r - math.floor(r / period) * period
            if tau < gusts[g, 1]:
                s = gusts[g, 4] * (1.0 - math.cos(gusts[g, 5] * tau))
                x += s * gusts[g, 6]
                y += s * gusts[g, 7]
                z += s * gusts[g, 8]
    return x, y, z


@njit("UniTuple(f8, 3)(f8[::1], f8[::1], f8, f8, f8, b1)", cache=True)
def _rotors(
    x: FloatArray, k: FloatArray, wx: float, wy: float, wz: float, ideal: bool
) -> tuple[float, float, float]:
    """Thrusts and M_aero into x at the current rotor speeds; returns the total moment
    (Stand._update_thrust after the motor lag)."""
    # Air relative to the pivot, body frame: Rᵀ w_W.
    vx = x[0] * wx + x[3] * wy + x[6] * wz
    vy = x[1] * wx + x[4] * wy + x[7] * wz
    vz = x[2] * wx + x[5] * wy + x[8] * wz
    ox = x[X_W]
    oy = x[X_W + 1]
    oz = x[X_W + 2]
    tq0 = 0.0
    tq1 = 0.0
    tq2 = 0.0
    yaw = 0.0
    for i in range(4):
        hx = k[K_HUB + 3 * i]
        hy = k[K_HUB + 3 * i + 1]
        hz = k[K_HUB + 3 * i + 2]
        T, mx, my, mz = _rotor(
            k,
            i,
            x[X_ROT + i],
            vx - (oy * hz - oz * hy),
            vy - (oz * hx - ox * hz),
            vz - (ox * hy - oy * hx),
        )
        if not ideal:
            x[X_THRUST + i] = T
        tq0 += mx
        tq1 += my
        tq2 += mz
        yaw += k[K_SPIN + i] * T
    # the rotors' yaw reaction of their own thrust is in Mt below; M_aero keeps the residual
    ma0 = tq0
    ma1 = tq1
    ma2 = tq2 - -k[K_CM] * yaw
    x[X_MAERO] = ma0
    x[X_MAERO + 1] = ma1
    x[X_MAERO + 2] = ma2
    T1 = x[X_THRUST]
    T2 = x[X_THRUST + 1]
    T3 = x[X_THRUST + 2]
    T4 = x[X_THRUST + 3]
    arm = k[K_ARM]
    return (
        arm * (T3 - T4) + ma0,
        arm * (T2 - T1) + ma1,
        k[K_CM] * ((T3 + T4) - (T1 + T2)) + ma2,
    )


@njit("void(f8[::1], f8[::1], f8)", cache=True)
def _control(x: FloatArray, k: FloatArray, dt: float) -> None:
    """control_step on the true state: thrust commands, flags, θ, Ψ and e_I into x."""
    # E = R_dᵀ R
    E00 = k[K_RD] * x[0] + k[K_RD + 3] * x[3] + k[K_RD + 6] * x[6]
    E01 = k[K_RD] * x[1] + k[K_RD + 3] * x[4] + k[K_RD + 6] * x[7]
    E02 = k[K_RD] * x[2] + k[K_RD + 3] * x[5] + k[K_RD + 6] * x[8]
    E10 = k[K_RD + 1] * x[0] + k[K_RD + 4] * x[3] + k[K_RD + 7] * x[6]
    E11 = k[K_RD + 1] * x[1] + k[K_RD + 4] * x[4] + k[K_RD + 7] * x[7]
    E12 = k[K_RD + 1] * x[2] + k[K_RD + 4] * x[5] + k[K_RD + 7] * x[8]
    E20 = k[K_RD + 2] * x[0] + k[K_RD + 5] * x[3] + k[K_RD + 8] * x[6]
    E21 = k[K_RD + 2] * x[1] + k[K_RD + 5] * x[4] + k[K_RD + 8] * x[7]
    E22 = k[K_RD + 2] * x[2] + k[K_RD + 5] * x[5] + k[K_RD + 8] * x[8]
    eR1 = 0.5 * (E21 - E12)
    eR2 = 0.5 * (E02 - E20)
    eR3 = 0.5 * (E10 - E01)
    theta = math.atan2(math.sqrt(eR1 * eR1 + eR2 * eR2 + eR3 * eR3), 0.5 * (E00 + E11 + E22 - 1.0))
    sh = math.sin(0.5 * theta)
    x[X_ANGLE] = theta
    x[X_PSI] = 2.0 * sh * sh
    # Rᵀ R_d Ω_d and Rᵀ R_d dΩ_d/dt (Eᵀ times the setpoint vectors)
    wd0, wd1, wd2 = k[K_WD], k[K_WD + 1], k[K_WD + 2]
    dd0, dd1, dd2 = k[K_DWD], k[K_DWD + 1], k[K_DWD + 2]
    a1 = E00 * wd0 + E10 * wd1 + E20 * wd2
    a2 = E01 * wd0 + E11 * wd1 + E21 * wd2
    a3 = E02 * wd0 + E12 * wd1 + E22 * wd2
    b1 = E00 * dd0 + E10 * dd1 + E20 * dd2
    b2 = E01 * dd0 + E11 * dd1 + E21 * dd2
    b3 = E02 * dd0 + E12 * dd1 + E22 * dd2
    p = x[X_W]
    q = x[X_W + 1]
    r = x[X_W + 2]
    eW1 = p - a1
    eW2 = q - a2
    eW3 = r - a3
    eI1_old = x[X_EI]
    eI2_old = x[X_EI + 1]
    eI3_old = x[X_EI + 2]
    eI1, eI2, eI3 = eI1_old, eI2_old, eI3_old
    kR, kW, kI = k[K_KR], k[K_KW], k[K_KI]
    if kI > 0.0:
        lim = k[K_ILIM]
        eI1 = min(lim, max(-lim, eI1 + eR1 * dt))
        eI2 = min(lim, max(-lim, eI2 + eR2 * dt))
        eI3 = min(lim, max(-lim, eI3 + eR3 * dt))
    J1, J2, J3 = k[K_CJ], k[K_CJ + 1], k[K_CJ + 2]
    arm, cm = k[K_CARM], k[K_CCM]
    if k[K_FF] != 0.0:
        Mx, My, Mz = x[X_MAERO], x[X_MAERO + 1], x[X_MAERO + 2]
    else:
        Mx, My, Mz = 0.0, 0.0, 0.0
    d1, d2, d3, u1, u2, u3 = eq14_split(
        eR1, eR2, eR3, eW1, eW2, eW3, eI1, eI2, eI3, p, q, r, a1, a2, a3,
        b1, b2, b3, Mx, My, Mz, kR, kW, kI, J1, J2, J3, arm, cm,
    )  # fmt: skip
    v1 = d1 + u1
    v2 = d2 + u2
    v3 = d3 + u3
    # Allocation (Eq. 8) and saturation (control.allocation.saturate).
    T0, Tmax = k[K_T0], k[K_TMAX]
    dm1 = T0 - 0.5 * v2 - 0.25 * v3
    dm2 = T0 + 0.5 * v2 - 0.25 * v3
    dm3 = T0 + 0.5 * v1 + 0.25 * v3
    dm4 = T0 - 0.5 * v1 + 0.25 * v3
    s1 = dm1 < 0.0 or dm1 > Tmax
    s2 = dm2 < 0.0 or dm2 > Tmax
    s3 = dm3 < 0.0 or dm3 > Tmax
    s4 = dm4 < 0.0 or dm4 > Tmax
    any_sat = s1 or s2 or s3 or s4
    mode = k[K_SAT]
    if mode == 0.0 or not any_sat:
        T1, T2, T3, T4 = dm1, dm2, dm3, dm4
    else:  # clip or prioritized (control.allocation.saturate)
        T1, T2, T3, T4 = saturated_thrust(v1, v2, v3, T0, Tmax, mode)
    if kI > 0.0 and any_sat:
        eI1, eI2, eI3 = eI1_old, eI2_old, eI3_old  # anti-windup
    x[X_EI] = eI1
    x[X_EI + 1] = eI2
    x[X_EI + 2] = eI3
    x[X_TCMD] = T1
    x[X_TCMD + 1] = T2
    x[X_TCMD + 2] = T3
    x[X_TCMD + 3] = T4
    x[X_SAT] = 1.0 if s1 else 0.0
    x[X_SAT + 1] = 1.0 if s2 else 0.0
    x[X_SAT + 2] = 1.0 if s3 else 0.0
    x[X_SAT + 3] = 1.0 if s4 else 0.0


@njit("f8(f8, f8)", cache=True)
def _speed_for_thrust(T: float, k_still: float) -> float:
    """Stand.speed_for_thrust: the ESC's still-air curve."""
    if T <= 0.0:
        return 0.0
    return math.sqrt(T / k_still)


@njit("void(f8[::1], f8[::1], f8, f8, f8, f8)", cache=True)
def _plant(x: FloatArray, k: FloatArray, M0: float, M1: float, M2: float, dt: float) -> None:
    """AttitudePlant.step (RKMK4), written out in the same order."""
    J1, J2, J3 = k[K_J], k[K_J + 1], k[K_J + 2]
    i1, i2, i3 = k[K_IJ], k[K_IJ + 1], k[K_IJ + 2]
    d1, d2, d3 = J2 - J3, J3 - J1, J1 - J2
    p0, q0, r0 = x[X_W], x[X_W + 1], x[X_W + 2]
    h2 = 0.5 * dt
    kk = 1.0 / 12.0
    a1 = i1 * (d1 * q0 * r0 + M0)
    a2 = i2 * (d2 * r0 * p0 + M1)
    a3 = i3 * (d3 * p0 * q0 + M2)
    t0, t1, t2 = h2 * p0, h2 * q0, h2 * r0
    p, q, r = p0 + h2 * a1, q0 + h2 * a2, r0 + h2 * a3
    b1 = i1 * (d1 * q * r + M0)
    b2 = i2 * (d2 * r * p + M1)
    b3 = i3 * (d3 * p * q + M2)
    c0 = t1 * r - t2 * q
    c1 = t2 * p - t0 * r
    c2 = t0 * q - t1 * p
    u1 = p + 0.5 * c0 + kk * (t1 * c2 - t2 * c1)
    u2 = q + 0.5 * c1 + kk * (t2 * c0 - t0 * c2)
    u3 = r + 0.5 * c2 + kk * (t0 * c1 - t1 * c0)
    t0, t1, t2 = h2 * u1, h2 * u2, h2 * u3
    p, q, r = p0 + h2 * b1, q0 + h2 * b2, r0 + h2 * b3
    e1 = i1 * (d1 * q * r + M0)
    e2 = i2 * (d2 * r * p + M1)
    e3 = i3 * (d3 * p * q + M2)
    c0 = t1 * r - t2 * q
    c1 = t2 * p - t0 * r
    c2 = t0 * q - t1 * p
    v1 = p + 0.5 * c0 + kk * (t1 * c2 - t2 * c1)
    v2 = q + 0.5 * c1 + kk * (t2 * c0 - t0 * c2)
    v3 = r + 0.5 * c2 + kk * (t0 * c1 - t1 * c0)
    t0, t1, t2 = dt * v1, dt * v2, dt * v3
    p, q, r = p0 + dt * e1, q0 + dt * e2, r0 + dt * e3
    g1 = i1 * (d1 * q * r + M0)
    g2 = i2 * (d2 * r * p + M1)
    g3 = i3 * (d3 * p * q + M2)
    c0 = t1 * r - t2 * q
    c1 = t2 * p - t0 * r
    c2 = t0 * q - t1 * p
    w1 = p + 0.5 * c0 + kk * (t1 * c2 - t2 * c1)
    w2 = q + 0.5 * c1 + kk * (t2 * c0 - t0 * c2)
    w3 = r + 0.5 * c2 + kk * (t0 * c1 - t1 * c0)
    s = dt / 6.0
    tx = s * (p0 + 2.0 * u1 + 2.0 * v1 + w1)
    ty = s * (q0 + 2.0 * u2 + 2.0 * v2 + w2)
    tz = s * (r0 + 2.0 * u3 + 2.0 * v3 + w3)
    x[X_W] = p0 + s * (a1 + 2.0 * b1 + 2.0 * e1 + g1)
    x[X_W + 1] = q0 + s * (a2 + 2.0 * b2 + 2.0 * e2 + g2)
    x[X_W + 2] = r0 + s * (a3 + 2.0 * b3 + 2.0 * e3 + g3)
    th2 = tx * tx + ty * ty + tz * tz
    if th2 < 1e-16:
        ca, cb = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        ca, cb = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    F00 = 1.0 - cb * (ty * ty + tz * tz)
    F01 = -ca * tz + cb * tx * ty
    F02 = ca * ty + cb * tx * tz
    F10 = ca * tz + cb * tx * ty
    F11 = 1.0 - cb * (tx * tx + tz * tz)
    F12 = -ca * tx + cb * ty * tz
    F20 = -ca * ty + cb * tx * tz
    F21 = ca * tx + cb * ty * tz
    F22 = 1.0 - cb * (tx * tx + ty * ty)
    # R <- R exp(hat θ)
    for i in range(3):
        R0, R1, R2 = x[3 * i], x[3 * i + 1], x[3 * i + 2]
        x[3 * i] = R0 * F00 + R1 * F10 + R2 * F20
        x[3 * i + 1] = R0 * F01 + R1 * F11 + R2 * F21
        x[3 * i + 2] = R0 * F02 + R1 * F12 + R2 * F22


@njit("void(f8[::1], f8[::1], f8[:, ::1], f8[:, ::1])", cache=True)
def _prime(x: FloatArray, k: FloatArray, gusts: FloatArray, samples: FloatArray) -> None:
    """Thrusts and M_aero at the current state with no lag (Stand._update_thrust(0.0))."""
    wx, wy, wz = _wind(k, gusts, samples, 0, x[X_T])
    _rotors(x, k, wx, wy, wz, False)


# CompiledStand's state vector: the layout above, then what the rotors saw in the last
# evaluation (the inputs of CompiledStand.last_aero).
X_SEEN_W = N_STATE  # rotor speeds (4)
X_SEEN_V = N_STATE + 4  # air relative to each hub, body frame (4 x 3)
N_STAND_STATE = N_STATE + 16


@njit("UniTuple(f8, 3)(f8[::1], f8[::1], f8, f8, f8, f8, f8, b1, b1, b1)", cache=True)
def _stand_step(
    x: FloatArray,
    k: FloatArray,
    wx: float,
    wy: float,
    wz: float,
    a: float,
    dt: float,
    lag: bool,
    ideal: bool,
    move: bool,
) -> tuple[float, float, float]:
    """Stand.advance with rotor model "bemt" (Stand._update_thrust, then AttitudePlant.step):
    the motor lag with factor ``a`` if ``lag``, the rotors in the world-frame wind (wx, wy, wz)
    (thrusts as in x[X_THRUST] if ``ideal``), then the RKMK4 step of ``dt`` if ``move``. Returns
    the total moment."""
    if lag:
        for i in range(4):
            x[X_ROT + i] += a * (x[X_CMD + i] - x[X_ROT + i])
    # What the rotors see, kept for CompiledStand.last_aero (the arithmetic of _rotors).
    vx = x[0] * wx + x[3] * wy + x[6] * wz
    vy = x[1] * wx + x[4] * wy + x[7] * wz
    vz = x[2] * wx + x[5] * wy + x[8] * wz
    ox = x[X_W]
    oy = x[X_W + 1]
    oz = x[X_W + 2]
    for i in range(4):
        hx = k[K_HUB + 3 * i]
        hy = k[K_HUB + 3 * i + 1]
        hz = k[K_HUB + 3 * i + 2]
        x[X_SEEN_W + i] = x[X_ROT + i]
        x[X_SEEN_V + 3 * i] = vx - (oy * hz - oz * hy)
        x[X_SEEN_V + 3 * i + 1] = vy - (oz * hx - ox * hz)
        x[X_SEEN_V + 3 * i + 2] = vz - (ox * hy - oy * hx)
    M0, M1, M2 = _rotors(x, k, wx, wy, wz, ideal)
    if move:
        _plant(x, k, M0, M1, M2, dt)
    return M0, M1, M2


@njit("i8(f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], i8, f8, f8[:, ::1])", cache=True)
def _run(
    x: FloatArray,
    k: FloatArray,
    gusts: FloatArray,
    samples: FloatArray,
    n: int,
    dt: float,
    rec: FloatArray,
) -> int:
    """n closed-loop steps; row j of rec (if it has rows) gets the state after step j.

    Returns the number of steps taken (< n if a rotor speed is not >= 0, i.e. NaN; x[X_STATUS]
    is then set), where sim.rotor.rotor_aero raises.
    """
    ideal = k[K_IDEAL] != 0.0
    tau = k[K_TAU]
    a = 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)
    k_still = k[K_KSTILL]
    wmax = k[K_WMAX]
    record = rec.shape[0] > 0
    for j in range(n):
        _control(x, k, dt)
        # ESC twin (Stand.command_thrust) or ideal actuators (Stand.set_thrust_direct), then
        # the motor lag (Stand._update_thrust)
        for i in range(4):
            T = x[X_TCMD + i]
            if ideal:
                x[X_THRUST + i] = T
                x[X_ROT + i] = _speed_for_thrust(T, k_still)
            else:
                x[X_CMD + i] = min(wmax, max(0.0, _speed_for_thrust(T, k_still)))
                x[X_ROT + i] += a * (x[X_CMD + i] - x[X_ROT + i])
            if not x[X_ROT + i] >= 0.0:
                x[X_STATUS] = j + 1
                return j
        t = x[X_T]
        wx, wy, wz = _wind(k, gusts, samples, j, t if t > 0.0 else 0.0)
        M0, M1, M2 = _rotors(x, k, wx, wy, wz, ideal)
        x[X_T] = t + dt
        _plant(x, k, M0, M1, M2, dt)
        if record:
            for c in range(N_REC):
                rec[j, c] = x[c]
    return n


# ---------------------------------------------------------------------------------------------
# Python front end
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FastRun:
    """Trajectory of :meth:`FastStand.run`, one row per step (the state after it).

    Attributes
    ----------
    t_s : (n,) time since release after each step [s].
    R : (n, 3, 3) attitude (world <- body).
    omega : (n, 3) body rate [rad/s].
    rotor_speed_rad_s : (n, 4) rotor speeds [rad/s] during the step.
    thrust_N : (n, 4) rotor thrusts of the step [N].
    thrust_cmd_N : (n, 4) thrust commands of the controller tick [N].
    M_aero_Nm : (n, 3) hub moment of the rotors (Stand.M_aero_Nm) [N m].
    saturated : (n, 4) the tick's unsaturated demand was outside [0, T_max].
    error_angle_rad : (n,) attitude error θ of R_dᵀR at the tick (before the step) [rad].
    """

    t_s: FloatArray
    R: FloatArray
    omega: FloatArray
    rotor_speed_rad_s: FloatArray
    thrust_N: FloatArray
    thrust_cmd_N: FloatArray
    M_aero_Nm: FloatArray
    saturated: BoolArray
    error_angle_rad: FloatArray


def _controller_model(p: StandParams) -> ControlModel:
    """The controller's model of the stand from the plant parameters (rig.runtime's)."""
    return ControlModel(
        inertia_kg_m2=p.inertia_kg_m2,
        arm_m=p.arm_m,
        torque_coefficient_m=p.torque_coefficient_m,
        nominal_thrust_N=p.nominal_thrust_N,
        max_thrust_N=p.max_thrust_N,
    )


def _compiled_wind(wind: object) -> tuple[tuple[float, float, float], FloatArray] | None:
    """Steady wind and gust rows of a WindField the kernel can evaluate itself, else None."""
    if wind is None:
        return (0.0, 0.0, 0.0), np.zeros((0, N_GUST))
    if not isinstance(wind, WindField):
        return None
    cfg = wind.config
    if cfg.dryden.enabled or cfg.csv is not None:
        return None
    s = cfg.steady.velocity_W_m_s
    rows = [
        (
            g.start_s,
            g.duration_s,
            g.period_s,
            (g.count - 1) * g.period_s + g.duration_s,
            0.5 * g.amplitude_m_s,
            2.0 * math.pi / g.duration_s,
            *g.direction_W,
        )
        for g in cfg.gust
        if g.amplitude_m_s > 0.0
    ]
    gusts = np.array(rows, dtype=np.float64).reshape(len(rows), N_GUST)
    return (float(s[0]), float(s[1]), float(s[2])), gusts


def plant_constants(params: StandParams) -> FloatArray:
    """The constants vector with the plant, ESC-curve, hub and rotor entries filled (the
    controller entries are zero): what :func:`_rotors` and :func:`_plant` read. The ESC curve
    and speeds are computed exactly as :class:`sim.stand.Stand` computes them."""
    rc = rotor.rotor_constants(params)
    T0 = params.nominal_thrust_N
    w_ref = float(rotor.speed_for_thrust(rc, T0))
    k_still = T0 / (w_ref * w_ref)
    k = np.zeros(N_CONST)
    J = params.inertia_kg_m2
    k[K_J : K_J + 3] = J
    k[K_IJ : K_IJ + 3] = [1.0 / j for j in J]
    k[K_ARM] = params.arm_m
    k[K_CM] = params.torque_coefficient_m
    k[K_TAU] = params.motor_time_constant_s
    k[K_KSTILL] = k_still
    k[K_WMAX] = math.sqrt(params.max_thrust_N / k_still)
    arm = params.arm_m
    k[K_HUB : K_HUB + 12] = [arm * c for d in ROTOR_DIRECTIONS_B for c in d]
    k[K_INV_R] = rc.inv_radius
    k[K_TF] = rc.thrust_factor
    k[K_CT0] = rc.ct0
    k[K_CT2] = rc.ct2
    k[K_CTL] = rc.ct_lambda
    k[K_NU0] = rc.nu0_sq
    k[K_OB0] = rc.omega_beta0_sq
    k[K_KB] = rc.hinge_spring_Nm_rad
    k[K_OFFS] = rc.offset_stiffness_kg_m2
    k[K_SHEAR] = rc.shear_factor
    k[K_HALFNB] = rc.half_n_blades
    k[K_RCM] = rc.torque_coefficient_m
    k[K_SPIN : K_SPIN + 4] = rc.spin
    k[K_CB] = rc.c_b
    k[K_CC] = rc.c_c
    k[K_GJ1] = rc.g_J1
    k[K_GI0Q] = rc.g_I0_q
    k[K_CR0] = rc.c_r0
    k[K_CR0MU2] = rc.c_r0_mu2
    k[K_GI1] = rc.g_I1
    k[K_CR2] = rc.c_r2
    k[K_GI0] = rc.g_I0
    k[K_K0Q] = rc.K0_q
    k[K_TWOB1] = rc.two_B1
    k[K_K0] = rc.K0
    k[K_K1] = rc.K1
    k[K_I1] = rc.I1
    return k


class FastStand:
    """One stand in closed loop under Eq. 14, compiled; see the module docstring.

    Parameters
    ----------
    params : StandParams
        Plant and rotor parameters (Table 1).
    initial : InitialCondition, optional
        R(0) and Ω(0); the stand starts released at t = 0 with the rotors at the still-air speed
        of T0, as after :meth:`sim.stand.Stand.release`.
    controller : ControllerParams, optional
        Gains, saturation mode and integral action. ``flow_sensing`` is not read: the moment fed
        forward is chosen by ``feedforward``.
    model : ControlModel, optional
        What the controller believes; default the plant's own parameters.
    setpoint : Setpoint, optional
        R_d, Ω_d, dΩ_d/dt, held constant; default hold R_d = I.
    wind : WindField or any object with ``velocity_W(t) -> (x, y, z)``, optional
        World-frame wind over time since release; None for still air.
    ideal_esc : bool
        Thrusts exactly as commanded (``Stand.set_thrust_direct``, the paper's unsaturated case
        with ``saturation = "none"``); else the ESC twin and the motor lag.
    feedforward : {"none", "truth"}
        Moment fed forward to Eq. 14: zero, or the rotors' hub moment of the previous step
        (``Stand.M_aero_Nm``, perfect flow sensing).
    """

    def __init__(
        self,
        params: StandParams,
        initial: InitialCondition | None = None,
        *,
        controller: ControllerParams | None = None,
        model: ControlModel | None = None,
        setpoint: Setpoint | None = None,
        wind: _Wind | None = None,
        ideal_esc: bool = False,
        feedforward: str = "none",
    ) -> None:
        cp = controller or ControllerParams()
        if cp.saturation not in SATURATION_CODES:
            raise ValueError(
                f"saturation mode must be one of {SATURATION_MODES}, got {cp.saturation!r}"
            )
        if feedforward not in ("none", "truth"):
            raise ValueError(f"feedforward: must be none or truth, got {feedforward!r}")
        self.params = params
        self.controller = cp
        self.model = model or _controller_model(params)
        self.setpoint = setpoint or Setpoint.hold()
        self.initial = initial or InitialCondition()
        self.wind = wind
        self.ideal_esc = ideal_esc
        self.feedforward = feedforward

        k = plant_constants(params)
        T0 = params.nominal_thrust_N
        k_still = float(k[K_KSTILL])
        self.hover_speed_rad_s = math.sqrt(T0 / k_still)
        self.max_speed_rad_s = float(k[K_WMAX])
        m = self.model
        k[K_CJ : K_CJ + 3] = m.inertia_kg_m2
        k[K_CARM] = m.arm_m
        k[K_CCM] = m.torque_coefficient_m
        k[K_T0] = m.nominal_thrust_N
        k[K_TMAX] = m.max_thrust_N
        k[K_KR] = cp.k_R
        k[K_KW] = cp.k_Omega
        k[K_KI] = cp.k_I
        k[K_ILIM] = cp.integral_limit
        k[K_SAT] = SATURATION_CODES[cp.saturation]
        k[K_IDEAL] = 1.0 if ideal_esc else 0.0
        k[K_FF] = 1.0 if feedforward == "truth" else 0.0
        sp = self.setpoint
        k[K_RD : K_RD + 9] = np.asarray(sp.R_d, dtype=np.float64).reshape(9)
        k[K_WD : K_WD + 3] = np.asarray(sp.omega_d, dtype=np.float64).reshape(3)
        k[K_DWD : K_DWD + 3] = np.asarray(sp.domega_d, dtype=np.float64).reshape(3)
        compiled = _compiled_wind(wind)
        if compiled is None:
            self._gusts = np.zeros((0, N_GUST))
            self._wind_fn: _Wind | None = wind
        else:
            k[K_STEADY : K_STEADY + 3], self._gusts = compiled
            self._wind_fn = None
        self._k = k

        x = np.zeros(N_STATE)
        x[X_R : X_R + 9] = self.initial.rotation().reshape(9)
        x[X_W : X_W + 3] = self.initial.omega_B_rad_s
        x[X_ROT : X_ROT + 4] = self.hover_speed_rad_s
        x[X_CMD : X_CMD + 4] = self.hover_speed_rad_s
        x[X_TCMD : X_TCMD + 4] = T0
        self._x = x
        self._no_rec = np.zeros((0, N_REC))
        self._one = np.zeros((1, 3))
        self._none = np.zeros((0, 3))
        _prime(x, k, self._gusts, self._samples(0.0, 1))
        self.steps = 0

    # --- stepping ---------------------------------------------------------------------------
    def _samples(self, dt: float, n: int) -> FloatArray:
        """Wind samples for the next n steps if Python evaluates the wind, else an empty array."""
        fn = self._wind_fn
        if fn is None:
            return self._none
        out = self._one if n == 1 else np.empty((n, 3))
        t = float(self._x[X_T])
        for j in range(n):
            out[j] = fn.velocity_W(t if t > 0.0 else 0.0)
            t += dt
        return out

    def _check(self, taken: int, n: int) -> None:
        self.steps += taken
        if taken < n:
            raise ValueError(
                f"rotor speed is not >= 0 (NaN) at step {self.steps + 1} (t = {self.t_s:.6f} s)"
            )

    def set_state(
        self,
        R: npt.ArrayLike | None = None,
        omega: npt.ArrayLike | None = None,
        rotor_speed_rad_s: npt.ArrayLike | None = None,
    ) -> None:
        """Overwrite the attitude (3, 3), the body rate (3,) [rad/s] and/or the rotor speeds
        (4,) [rad/s]. Thrusts and M_aero keep the values of the last step until the next one."""
        x = self._x
        if R is not None:
            x[X_R : X_R + 9] = np.asarray(R, dtype=np.float64).reshape(9)
        if omega is not None:
            x[X_W : X_W + 3] = np.asarray(omega, dtype=np.float64).reshape(3)
        if rotor_speed_rad_s is not None:
            w = np.asarray(rotor_speed_rad_s, dtype=np.float64).reshape(4)
            if not np.all(w >= 0.0):
                raise ValueError("rotor_speed_rad_s: must be >= 0")
            x[X_ROT : X_ROT + 4] = w

    def step(self, dt: float) -> None:
        """One closed-loop step of ``dt`` [s]: controller tick, ESC, motor lag, rotors, plant."""
        samples = self._none if self._wind_fn is None else self._samples(dt, 1)
        taken = _run(self._x, self._k, self._gusts, samples, 1, dt, self._no_rec)
        if taken == 1:
            self.steps += 1
        else:
            self._check(taken, 1)

    def run(self, n_steps: int, dt: float, *, record: bool = True) -> FastRun | None:
        """``n_steps`` closed-loop steps of ``dt`` in one kernel call; the trajectory if
        ``record``."""
        if n_steps < 0:
            raise ValueError(f"n_steps: must be >= 0, got {n_steps}")
        if not dt > 0.0:
            raise ValueError(f"dt: must be > 0, got {dt}")
        t0 = float(self._x[X_T])
        rec = np.zeros((n_steps, N_REC)) if record else self._no_rec
        samples = self._samples(dt, n_steps)
        taken = _run(self._x, self._k, self._gusts, samples, n_steps, dt, rec)
        self._check(taken, n_steps)
        if not record:
            return None
        t = np.empty(n_steps)
        tt = t0
        for j in range(n_steps):  # the kernel's time accumulation, step by step
            tt += dt
            t[j] = tt
        return FastRun(
            t_s=t,
            R=rec[:, X_R : X_R + 9].reshape(n_steps, 3, 3),
            omega=rec[:, X_W : X_W + 3],
            rotor_speed_rad_s=rec[:, X_ROT : X_ROT + 4],
            thrust_N=rec[:, X_THRUST : X_THRUST + 4],
            thrust_cmd_N=rec[:, X_TCMD : X_TCMD + 4],
            M_aero_Nm=rec[:, X_MAERO : X_MAERO + 3],
            saturated=rec[:, X_SAT : X_SAT + 4] != 0.0,
            error_angle_rad=rec[:, X_ANGLE],
        )

    # --- state ----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Time since release [s]."""
        return float(self._x[X_T])

    @property
    def R(self) -> FloatArray:
        """Attitude (world <- body), (3, 3); a copy."""
        return self._x[X_R : X_R + 9].reshape(3, 3).copy()

    @property
    def omega(self) -> FloatArray:
        """Body rate Ω [rad/s], (3,); a copy."""
        return self._x[X_W : X_W + 3].copy()

    @property
    def rotor_speed_rad_s(self) -> FloatArray:
        """Rotor speeds [rad/s], (4,); a copy."""
        return self._x[X_ROT : X_ROT + 4].copy()

    @property
    def thrust_N(self) -> FloatArray:
        """Rotor thrusts of the last step [N], (4,); a copy."""
        return self._x[X_THRUST : X_THRUST + 4].copy()

    @property
    def thrust_cmd_N(self) -> FloatArray:
        """Thrust commands of the last controller tick [N], (4,); a copy."""
        return self._x[X_TCMD : X_TCMD + 4].copy()

    @property
    def saturated(self) -> tuple[bool, bool, bool, bool]:
        """Per motor: the last tick's unsaturated demand was outside [0, T_max]."""
        s = self._x[X_SAT : X_SAT + 4]
        return (bool(s[0]), bool(s[1]), bool(s[2]), bool(s[3]))

    @property
    def M_aero_Nm(self) -> tuple[float, float, float]:
        """Hub moment of the rotors in the last step, body frame [N m] (Stand.M_aero_Nm)."""
        m = self._x[X_MAERO : X_MAERO + 3]
        return (float(m[0]), float(m[1]), float(m[2]))

    @property
    def e_I(self) -> tuple[float, float, float]:
        """The controller's integral of e_R [rad s]."""
        e = self._x[X_EI : X_EI + 3]
        return (float(e[0]), float(e[1]), float(e[2]))

    @property
    def error_angle_rad(self) -> float:
        """Attitude error θ at the last controller tick [rad]."""
        return float(self._x[X_ANGLE])


class CompiledStand(Stand):
    """:class:`sim.stand.Stand` whose :meth:`advance` runs in the kernels (``sim.plant_core =
    "compiled"``).

    Per step the motor lag, the rotors (``"bemt"``: blade-element thrust with inflow, flapping
    hub moments and yaw reaction, in :func:`_rotors`) and the RKMK4 plant step (:func:`_plant`)
    are one kernel call; with rotor model ``"static"`` the thrusts stay in Python (they are a
    product each) and only the plant step is compiled. Everything else is the base class: the
    wind (evaluated in Python, so the wind truth is the same object either way), holding and
    release, commands, gusts and the sensor models, which read the state this class keeps in
    the base class's attributes after every step:

    - ``state.R`` is a new (3, 3) array after each plant step, as ``AttitudePlant.step`` makes;
    - ``state.omega`` is a view of the kernel's state (written in place, as the base class
      does; writes into it, e.g. a stand kick, reach the next step);
    - ``rotor_speed_rad_s`` (the same list, updated in place), ``thrust_N`` and ``M_aero_Nm``
      (tuples of floats) as the base class sets them;
    - ``last_aero`` (thrust, inflow, flapping angles, β_max, φ_D, moments of each rotor) is
      computed on demand by :func:`sim.rotor.rotor_aero` from the rotor speeds and the air at
      each hub the kernel used in its last rotor evaluation, so it costs nothing unless read.

    The trajectory equals the base class's up to rounding (numpy's 3x3 product in the plant
    against plain products here, at most an ulp of R per step; tests/test_compiled_stand.py).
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
        self._x = np.zeros(N_STAND_STATE)
        self._k = plant_constants(params)
        self._omega = self._x[X_W : X_W + 3]
        self._seen = False
        super().__init__(
            params,
            initial,
            wind=wind,
            sensors=sensors,
            probes=probes,
            imu_rate_hz=imu_rate_hz,
            rng=rng,
            rotor_model=rotor_model,
        )

    def _load(self) -> FloatArray:
        """The kernel's state vector with R and Ω of ``self.state`` (which may have been
        replaced, e.g. by release(), or written into)."""
        x = self._x
        st = self.state
        if st.omega is not self._omega:
            self._omega[:] = st.omega
            st.omega = self._omega
        x[X_R : X_R + 9] = st.R.reshape(9)
        return x

    def _update_thrust(self, dt: float) -> tuple[float, float, float]:
        return self._step(dt, False)

    def advance(self, dt: float) -> None:
        """Advance the stand by ``dt`` seconds (as :meth:`Stand.advance`)."""
        self._step(dt, not self.held)
        self.t_s += dt

    def _step(self, dt: float, move: bool) -> tuple[float, float, float]:
        """Motor lag and rotors over ``dt`` and, with ``move``, the plant step; the moment."""
        if self.rotor_model == "static":
            M = Stand._update_thrust(self, dt)
            if move:
                x = self._load()
                _plant(x, self._k, M[0], M[1], M[2], dt)
                self.state.R = x[X_R : X_R + 9].reshape(3, 3).copy()
            return M
        x = self._load()
        w = self.rotor_speed_rad_s
        direct = self._direct_thrust
        if direct is not None:
            for i in range(4):
                w[i] = self.speed_for_thrust(direct[i])
            x[X_THRUST : X_THRUST + 4] = direct
            lag = False
            a = 0.0
        else:
            lag = dt > 0.0
            tau = self.params.motor_time_constant_s
            a = (1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)) if lag else 0.0
        if not (w[0] >= 0.0 and w[1] >= 0.0 and w[2] >= 0.0 and w[3] >= 0.0):
            raise ValueError(f"omega_rad_s: rotor speeds must be >= 0, got {w}")
        x[X_ROT : X_CMD + 4] = w + self.speed_cmd_rad_s
        wx, wy, wz = self.wind_W()
        M = _stand_step(x, self._k, wx, wy, wz, a, dt, lag, direct is not None, move)
        # rotor speeds (4), setpoints (4), e_I (3), t (1), thrusts (4), M_aero (3)
        out = x[X_ROT : X_MAERO + 3].tolist()
        w[:] = out[0:4]
        self.thrust_N = direct if direct is not None else (out[12], out[13], out[14], out[15])
        self.M_aero_Nm = (out[16], out[17], out[18])
        self._seen = True
        if move:
            self.state.R = x[X_R : X_R + 9].reshape(3, 3).copy()
        return M

    @property
    def last_aero(self) -> rotor.RotorAero | None:
        """The full rotor model's outputs of the last step (as :attr:`Stand.last_aero`)."""
        if not self._seen:
            return None
        x = self._x
        return rotor.rotor_aero(
            self._rc,
            x[X_SEEN_W : X_SEEN_W + 4].copy(),
            x[X_SEEN_V : X_SEEN_V + 12].reshape(4, 3).copy(),
        )

    @last_aero.setter
    def last_aero(self, value: rotor.RotorAero | None) -> None:
        if value is not None:
            raise AttributeError("CompiledStand.last_aero is computed from the last step")
        self._seen = False


def compile_kernels() -> float:
    """Compile (or load from numba's cache) every kernel; returns the wall time [s]."""
    t0 = time.perf_counter()
    FastStand(StandParams()).run(2, 1e-3, record=True)
    return time.perf_counter() - t0


__all__ = [
    "CompiledStand",
    "FastCoreUnavailable",
    "FastRun",
    "FastStand",
    "compile_kernels",
    "plant_constants",
]
