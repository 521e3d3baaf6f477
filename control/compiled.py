"""The re-run's tick in one numba kernel: wind estimator, Eq. 2 feed-forward, Eq. 14 control,
allocation, saturation and the supervisor's gate, over a run of logged samples.

``rig replay LOG --rerun --no-log`` (rig/replay.py ``_compiled_rerun``) asks "what would these
gains, modes or estimator settings have commanded?" of a whole log. The reference for every
number here is the Python the control loop runs: :meth:`control.estimator.WindEstimator.update`,
:meth:`control.aero.FlowFeedForward.moment`, :func:`control.geometric.control_step_flat` and
:meth:`rig.supervisor.Supervisor.gate`. The kernel writes out the same operations in the same
order on float64, so its commands are the reference's bit for bit (tests/test_rerun_compiled.py
compares them on logs that exercise every branch). Three details keep that true:

- Python's ``min``/``max`` keep their first argument unless the second is strictly smaller
  (larger); :func:`_pmin`/:func:`_pmax` do the same, which matters for NaN.
- CPython's ``math.hypot`` is not the C library's ``hypot`` (numba's): it is CPython's own
  correctly-rounded ``vector_norm``, ported in :func:`_hypot` (for 2 finite normal arguments;
  the rare rest is handed back, see below).
- The setpoint products ``R_dᵀR`` of a setpoint other than the level hold are numpy (OpenBLAS)
  products in the reference; the caller computes them with numpy per tick and passes them in.

What the kernel does not reproduce (a zero quaternion, which the reference refuses; a non-finite
command, which the ESC driver refuses) stops it: it returns that
tick's index and the caller re-runs the log on the reference path, which reports the error.

numba is a dependency of flowrig; where it cannot be imported, importing this module raises
:class:`CompiledUnavailable`, an ImportError, and the re-run uses the reference path.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

# The reference's thresholds, as compile-time constants of the kernels.
from control.aero import _MIN_INPLANE_SPEED
from control.estimator import _MIN_ROTATION_SQ
from control.so3 import _EPS

if TYPE_CHECKING:  # pragma: no cover
    from control.aero import FlowFeedForward


class CompiledUnavailable(ImportError):
    """The compiled re-run kernel needs numba (a dependency): ``pip install 'numba>=0.60'``."""


try:
    from numba import njit
except ImportError as _err:  # pragma: no cover - exercised only without numba
    raise CompiledUnavailable(
        "control.compiled needs numba, a dependency of flowrig that cannot be imported here: "
        "pip install 'numba>=0.60'"
    ) from _err

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# Layout of the parameter vector ``cp`` (controller, model, supervisor, loop).
(
    CP_K_R,
    CP_K_OMEGA,
    CP_K_I,
    CP_I_LIMIT,
    CP_SATURATION,
    CP_FLOW_SENSING,
    CP_J1,
    CP_J2,
    CP_J3,
    CP_ARM,
    CP_CM,
    CP_T0,
    CP_TMAX,
    CP_IDLE,
    CP_DT,
    CP_GB0,
    CP_GB1,
    CP_GB2,
    CP_HAS_FF,
    CP_K_BETA,
    CP_EPSILON,
) = range(21)
CP_SIZE = 21
SATURATION_CODES = {"none": 0, "clip": 1, "prioritized": 2}
# Layout of the estimator's parameters ``ep`` and of a probe's row of ``pr``.
EP_Q2, EP_R2, EP_GATE2, EP_S2MAX, EP_MAX_AGE, EP_MAX_V, EP_REOPEN, EP_MIN_PROBES = range(8)
PR_D, PR_RXD, PR_DIND, PR_K, PR_OFFSET = 0, 3, 6, 7, 8
# The estimator's state ``es``: wind (3), covariance upper triangle (6), filter time, has time.
# Supervisor mode of a tick: anything else, ARMED, ACTIVE.
MODE_OTHER, MODE_ARMED, MODE_ACTIVE = 0, 1, 2
# The estimator's status (WindEstimate.status), as STATUS_NAMES[code].
STATUS_UNAVAILABLE, STATUS_DEGRADED, STATUS_OK = 0, 1, 2
STATUS_NAMES = ("unavailable", "degraded", "ok")
# Layout of a row of ``out``, the logged fields of a tick (see rerun_ticks): the ControlOutput,
# the measured rate (gyro bias removed), whether the feed-forward was applied, the estimate.
OUT_THRUST = 0  # thrust_N (4), before the supervisor's gate
OUT_DEMAND = 4  # thrust_demand_N (4)
OUT_SATURATED = 8  # saturated (4), 1.0 or 0.0
OUT_V = 12  # v (3)
OUT_V_APPLIED = 15  # v_applied (3)
OUT_DELTA = 18  # delta (3)
OUT_U = 21  # u (3)
OUT_E_R = 24  # e_R (3)
OUT_E_OMEGA = 27  # e_Omega_rad_s (3)
OUT_PSI = 30
OUT_THETA = 31  # error angle (rad)
OUT_LEMMA1 = 32
OUT_PROP2 = 33
OUT_M_FF = 34  # M_aero_ff_Nm (3)
OUT_USE_FF = 37  # 1.0 if the feed-forward was applied
OUT_OMEGA = 38  # the rate the controller used (3)
OUT_WIND = 41  # wind_B_m_s (3)
OUT_STD = 44  # std_B_m_s (3)
OUT_STATUS = 47  # STATUS_* code
OUT_N_USED = 48
OUT_N_REJECTED = 49
OUT_SIZE = 50

_T27 = 134217729.0  # 2**27 + 1, Veltkamp's splitter


@njit("f8(f8, f8)", cache=True, inline="always")
def _pmin(a: float, b: float) -> float:
    return b if b < a else a  # Python's min(a, b)


@njit("f8(f8, f8)", cache=True, inline="always")
def _pmax(a: float, b: float) -> float:
    return b if b > a else a  # Python's max(a, b)


@njit("f8(f8, f8, f8)", cache=True, inline="always")
def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x  # control.allocation._clip


@njit("UniTuple(f8, 6)(" + ", ".join(["f8"] * 29) + ")", cache=True)
def eq14_split(
    eR1: float,
    eR2: float,
    eR3: float,
    eW1: float,
    eW2: float,
    eW3: float,
    eI1: float,
    eI2: float,
    eI3: float,
    p: float,
    q: float,
    r: float,
    a1: float,
    a2: float,
    a3: float,
    b1: float,
    b2: float,
    b3: float,
    M1: float,
    M2: float,
    M3: float,
    kR: float,
    kW: float,
    kI: float,
    J1: float,
    J2: float,
    J3: float,
    arm: float,
    cm: float,
) -> tuple[float, float, float, float, float, float]:
    """(δ1, δ2, δ3, u1, u2, u3) of Eq. 14 in the order of operations of
    :func:`control.geometric.control_step_flat`: errors e_R, e_Ω, ∫e_R, body rate Ω = (p, q,
    r), a = RᵀR_dΩ_d, b = RᵀR_d dΩ_d/dt, feed-forward moment M, gains, inertia J, arm ℓ/2 and
    c_m. Shared by the compiled stand (sim/fast.py) and the re-run kernel."""
    u1 = J1 * (-kR * eR1 - kW * eW1 - kI * eI1) / arm
    u2 = J2 * (-kR * eR2 - kW * eW2 - kI * eI2) / arm
    u3 = J3 * (-kR * eR3 - kW * eW3 - kI * eI3) / cm
    gx = (J3 - J2) * q * r
    gy = (J1 - J3) * r * p
    gz = (J2 - J1) * p * q
    cx = q * a3 - r * a2
    cy = r * a1 - p * a3
    cz = p * a2 - q * a1
    d1 = (gx - M1 + J1 * (-cx + b1)) / arm
    d2 = (gy - M2 + J2 * (-cy + b2)) / arm
    d3 = (gz - M3 + J3 * (-cz + b3)) / cm
    return d1, d2, d3, u1, u2, u3


@njit("UniTuple(f8, 4)(f8, f8, f8, f8, f8, f8)", cache=True)
def saturated_thrust(
    v1: float, v2: float, v3: float, T0: float, Tmax: float, mode: float
) -> tuple[float, float, float, float]:
    """The thrusts of :func:`control.allocation.saturate` for ``mode`` 1 (clip) or 2
    (prioritized: ``allocation._prioritized``), called when a demand of Eq. 8 leaves
    [0, T_max]; the compiled stand (sim/fast.py) and the re-run kernel share it."""
    if mode == 1.0:
        return (
            _clip(T0 - 0.5 * v2 - 0.25 * v3, 0.0, Tmax),
            _clip(T0 + 0.5 * v2 - 0.25 * v3, 0.0, Tmax),
            _clip(T0 + 0.5 * v1 + 0.25 * v3, 0.0, Tmax),
            _clip(T0 - 0.5 * v1 + 0.25 * v3, 0.0, Tmax),
        )
    b1, b2 = abs(v1), abs(v2)
    T_margin = _pmin(T0, Tmax - T0)
    s = 1.0
    if b1 > Tmax:
        s = _pmin(s, Tmax / b1)
    if b2 > Tmax:
        s = _pmin(s, Tmax / b2)
    if b1 + b2 > 4.0 * T_margin:
        s = _pmin(s, 4.0 * T_margin / (b1 + b2))
    lower = _pmax(T0 - Tmax + 0.5 * s * b2, 0.5 * s * b1 - T0)
    upper = _pmin(T0 - 0.5 * s * b2, Tmax - T0 - 0.5 * s * b1)
    a = _clip(0.25 * v3, lower, upper) if lower <= upper else 0.5 * (lower + upper)
    w1, w2, w3 = s * v1, s * v2, 4.0 * a
    return (
        _clip(T0 - 0.5 * w2 - 0.25 * w3, 0.0, Tmax),
        _clip(T0 + 0.5 * w2 - 0.25 * w3, 0.0, Tmax),
        _clip(T0 + 0.5 * w1 + 0.25 * w3, 0.0, Tmax),
        _clip(T0 - 0.5 * w1 + 0.25 * w3, 0.0, Tmax),
    )


@njit("f8(f8, f8)", cache=True)
def _hypot(a: float, b: float) -> float:
    """CPython 3.11's ``math.hypot(a, b)`` (Modules/mathmodule.c ``vector_norm``), except for
    a subnormal maximum, where it returns that maximum: still below the feed-forward's
    threshold of 1e-6 m/s, so the moment is zero either way."""
    x0 = abs(a)
    x1 = abs(b)
    mx = x1 if x1 > x0 else x0
    if math.isinf(mx):
        return mx
    if math.isnan(a) or math.isnan(b):
        return math.nan
    if mx == 0.0:
        return mx
    _m, max_e = math.frexp(mx)
    if max_e < -1021:
        return mx
    scale = math.ldexp(1.0, -max_e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    frac3 = 0.0
    for k in range(2):
        x = (x0 if k == 0 else x1) * scale
        t = x * _T27
        hi = t - (t - x)
        lo = x - hi
        x = hi * hi
        old = csum
        csum += x
        frac1 += (old - csum) + x
        x = 2.0 * hi * lo
        old = csum
        csum += x
        frac2 += (old - csum) + x
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    x = h
    t = x * _T27
    hi = t - (t - x)
    lo = x - hi
    x = -hi * hi
    old = csum
    csum += x
    frac1 += (old - csum) + x
    x = -2.0 * hi * lo
    old = csum
    csum += x
    frac2 += (old - csum) + x
    x = -lo * lo
    old = csum
    csum += x
    frac3 += (old - csum) + x
    x = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + x / (2.0 * h)) / scale


@njit("f8(f8, f8[::1], f8[::1])", cache=True)
def _interp(x: float, xp: FloatArray, fp: FloatArray) -> float:
    """control.aero._interp (numpy's np.interp for one x)."""
    if x != x:
        return x
    if x < xp[0]:
        return fp[0]
    last = xp.size - 1
    if x >= xp[last]:
        return fp[last]
    lo = 0
    hi = xp.size  # bisect_right
    while lo < hi:
        mid = (lo + hi) // 2
        if x < xp[mid]:
            hi = mid
        else:
            lo = mid + 1
    j = lo - 1
    x0 = xp[j]
    if x0 == x:
        return fp[j]
    f0 = fp[j]
    f1 = fp[j + 1]
    slope = (f1 - f0) / (xp[j + 1] - x0)
    r = slope * (x - x0) + f0
    if r != r:
        r = slope * (x - xp[j + 1]) + f1
        if r != r and f0 == f1:
            r = f0
    return r


@njit("void(f8[::1], f8)", cache=True)
def _cap(es: FloatArray, s2max: float) -> None:
    """control.estimator._cap on es[3:9] in place."""
    p00, p01, p02, p11, p12, p22 = es[3], es[4], es[5], es[6], es[7], es[8]
    if p00 <= s2max and p11 <= s2max and p22 <= s2max:
        return
    if p00 > s2max:
        s = math.sqrt(s2max / p00)
        p00, p01, p02 = s2max, p01 * s, p02 * s
    if p11 > s2max:
        s = math.sqrt(s2max / p11)
        p11, p01, p12 = s2max, p01 * s, p12 * s
    if p22 > s2max:
        s = math.sqrt(s2max / p22)
        p22, p02, p12 = s2max, p02 * s, p12 * s
    es[3], es[4], es[5], es[6], es[7], es[8] = p00, p01, p02, p11, p12, p22


@njit("void(f8[::1], f8, f8, f8, f8, f8, f8)", cache=True)
def _predict(
    es: FloatArray, ox: float, oy: float, oz: float, dt: float, q2: float, s2max: float
) -> None:
    """control.estimator._predict on the state vector in place."""
    p00, p01, p02, p11, p12, p22 = es[3], es[4], es[5], es[6], es[7], es[8]
    tx, ty, tz = -ox * dt, -oy * dt, -oz * dt
    th2 = tx * tx + ty * ty + tz * tz
    if th2 > _MIN_ROTATION_SQ:
        if th2 < 1e-8:
            a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
        else:
            th = math.sqrt(th2)
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
        e00 = 1.0 - b * (ty * ty + tz * tz)
        e11 = 1.0 - b * (tx * tx + tz * tz)
        e22 = 1.0 - b * (tx * tx + ty * ty)
        bxy, bxz, byz = b * tx * ty, b * tx * tz, b * ty * tz
        e01, e10 = bxy - a * tz, bxy + a * tz
        e02, e20 = bxz + a * ty, bxz - a * ty
        e12, e21 = byz - a * tx, byz + a * tx
        w0, w1, w2 = es[0], es[1], es[2]
        es[0] = e00 * w0 + e01 * w1 + e02 * w2
        es[1] = e10 * w0 + e11 * w1 + e12 * w2
        es[2] = e20 * w0 + e21 * w1 + e22 * w2
        m00 = e00 * p00 + e01 * p01 + e02 * p02
        m01 = e00 * p01 + e01 * p11 + e02 * p12
        m02 = e00 * p02 + e01 * p12 + e02 * p22
        m10 = e10 * p00 + e11 * p01 + e12 * p02
        m11 = e10 * p01 + e11 * p11 + e12 * p12
        m12 = e10 * p02 + e11 * p12 + e12 * p22
        m20 = e20 * p00 + e21 * p01 + e22 * p02
        m21 = e20 * p01 + e21 * p11 + e22 * p12
        m22 = e20 * p02 + e21 * p12 + e22 * p22
        p00 = m00 * e00 + m01 * e01 + m02 * e02
        p01 = m00 * e10 + m01 * e11 + m02 * e12
        p02 = m00 * e20 + m01 * e21 + m02 * e22
        p11 = m10 * e10 + m11 * e11 + m12 * e12
        p12 = m10 * e20 + m11 * e21 + m12 * e22
        p22 = m20 * e20 + m21 * e21 + m22 * e22
    qd = q2 * dt
    es[3], es[4], es[5], es[6], es[7], es[8] = p00 + qd, p01, p02, p11 + qd, p12, p22 + qd
    _cap(es, s2max)


@njit(
    "i8(f8, i8[::1], f8[::1], f8[::1], f8, f8, f8, f8[::1], f8[::1], f8[:, ::1], b1[::1],"
    " f8[::1], i8[::1], i8[::1])",
    cache=True,
)
def _estimate(
    t_s: float,
    idx: IntArray,
    pt: FloatArray,
    pdp: FloatArray,
    ox: float,
    oy: float,
    oz: float,
    ep: FloatArray,
    es: FloatArray,
    pr: FloatArray,
    inplane: BoolArray,
    last_ok: FloatArray,
    streak: IntArray,
    counts: IntArray,
) -> int:
    """WindEstimator.update on this tick's samples (probe idx, time pt, raw dp pdp, already in
    the reference's order: probe index, then stably sorted by time here); the status as
    STATUS_UNAVAILABLE, STATUS_DEGRADED or STATUS_OK."""
    n = last_ok.size
    m = idx.size
    if m > 0:
        q2, r2, gate2, s2max = ep[EP_Q2], ep[EP_R2], ep[EP_GATE2], ep[EP_S2MAX]
        max_age, max_v = ep[EP_MAX_AGE], ep[EP_MAX_V]
        order = np.arange(m)
        for a in range(1, m):  # stable insertion sort by time (sorted(..., key=t))
            k = order[a]
            b = a - 1
            while b >= 0 and pt[order[b]] > pt[k]:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = k
        for r in range(m):
            k = order[r]
            i = idx[k]
            t_i = pt[k]
            dp = pdp[k]
            if not (0 <= i < n):
                counts[5] += 1
                continue
            if not (math.isfinite(dp) and math.isfinite(t_i)):
                counts[2] += 1
                continue
            age = t_s - t_i
            if age > max_age or age < -max_age:
                counts[1] += 1
                continue
            x = dp - pr[i, PR_OFFSET]
            v = math.copysign(math.sqrt(abs(x) * pr[i, PR_K]), x)
            if v > max_v or v < -max_v:
                counts[3] += 1
                continue
            t_i = _pmin(t_i, t_s)
            if es[10] == 0.0:
                es[9] = t_i
                es[10] = 1.0
            elif t_i > es[9]:
                _predict(es, ox, oy, oz, t_i - es[9], q2, s2max)
                es[9] = t_i
            w0, w1, w2 = es[0], es[1], es[2]
            p00, p01, p02, p11, p12, p22 = es[3], es[4], es[5], es[6], es[7], es[8]
            dx, dy, dz = pr[i, PR_D], pr[i, PR_D + 1], pr[i, PR_D + 2]
            c0, c1, c2 = pr[i, PR_RXD], pr[i, PR_RXD + 1], pr[i, PR_RXD + 2]
            v_hat = -(dx * w0 + dy * w1 + dz * w2) + (ox * c0 + oy * c1 + oz * c2) - pr[i, PR_DIND]
            nu = v - v_hat
            u0 = p00 * dx + p01 * dy + p02 * dz
            u1 = p01 * dx + p11 * dy + p12 * dz
            u2 = p02 * dx + p12 * dy + p22 * dz
            S = dx * u0 + dy * u1 + dz * u2 + r2
            if nu * nu > gate2 * S:
                counts[4] += 1
                st = streak[i] + 1
                if st >= ep[EP_REOPEN]:
                    es[3] = p00 + s2max * dx * dx
                    es[4] = p01 + s2max * dx * dy
                    es[5] = p02 + s2max * dx * dz
                    es[6] = p11 + s2max * dy * dy
                    es[7] = p12 + s2max * dy * dz
                    es[8] = p22 + s2max * dz * dz
                    _cap(es, s2max)
                    counts[6] += 1
                    st = 0
                streak[i] = st
                continue
            streak[i] = 0
            g = nu / S
            es[0], es[1], es[2] = w0 - u0 * g, w1 - u1 * g, w2 - u2 * g
            iS = 1.0 / S
            es[3] = _pmax(p00 - u0 * u0 * iS, 0.0)
            es[4] = p01 - u0 * u1 * iS
            es[5] = p02 - u0 * u2 * iS
            es[6] = _pmax(p11 - u1 * u1 * iS, 0.0)
            es[7] = p12 - u1 * u2 * iS
            es[8] = _pmax(p22 - u2 * u2 * iS, 0.0)
            last_ok[i] = t_i
            counts[0] += 1
    if es[10] == 0.0:
        es[9] = t_s
        es[10] = 1.0
    elif t_s > es[9]:
        _predict(es, ox, oy, oz, t_s - es[9], ep[EP_Q2], ep[EP_S2MAX])
        es[9] = t_s
    # WindEstimator._status
    horizon = t_s - ep[EP_MAX_AGE]
    mask = 0
    n_live = 0
    for i in range(n):
        if last_ok[i] >= horizon:
            mask |= 1 << i
            n_live += 1
    if n_live == 0:
        return STATUS_UNAVAILABLE
    if n_live < ep[EP_MIN_PROBES]:
        return STATUS_DEGRADED
    return STATUS_OK if inplane[mask] else STATUS_DEGRADED


@njit(
    "i8(i8, i8, f8[::1], f8[:, ::1], f8[:, ::1], i8[::1], b1[::1], b1[::1], f8[:, ::1],"
    " i8[::1], i8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[:, ::1], b1[::1], f8[:, ::1],"
    " f8[::1], f8[::1], i8[::1], i8[::1], f8[::1], f8[:, ::1], f8[:, ::1])",
    cache=True,
)
def rerun_ticks(
    start: int,
    stop: int,
    t_s: FloatArray,
    quat: FloatArray,
    omega: FloatArray,
    mode: IntArray,
    degraded: BoolArray,
    level: BoolArray,
    sp: FloatArray,
    pptr: IntArray,
    pidx: IntArray,
    pt: FloatArray,
    pdp: FloatArray,
    cp: FloatArray,
    ep: FloatArray,
    pr: FloatArray,
    inplane: BoolArray,
    table: FloatArray,
    es: FloatArray,
    last_ok: FloatArray,
    streak: IntArray,
    counts: IntArray,
    e_I: FloatArray,
    cmd: FloatArray,
    out: FloatArray,
) -> int:
    """Ticks ``start`` to ``stop - 1``: the commands into ``cmd``; the estimator's state (es,
    last_ok, streak, counts) and the integrator e_I carried in place. Returns -1, or the first
    tick the kernel does not reproduce (see the module docstring). Unless ``out`` has no rows,
    ``out[k]`` receives what tick k logs besides the command (the OUT_* layout).

    Per tick k: unit quaternion quat[k] (x, y, z, w), raw body rate omega[k], time t_s[k]
    (s since the origin), mode[k] (MODE_*), degraded[k], and the setpoint: level[k] (R_d = I,
    no rate) or sp[k] = (R_dᵀR row by row, RᵀR_dΩ_d, RᵀR_d dΩ_d/dt) from numpy. Probe samples
    of tick k: pidx/pt/pdp[pptr[k]:pptr[k + 1]]."""
    kR, kW, kI, lim = cp[CP_K_R], cp[CP_K_OMEGA], cp[CP_K_I], cp[CP_I_LIMIT]
    sat = cp[CP_SATURATION]
    flow = cp[CP_FLOW_SENSING] != 0.0 and cp[CP_HAS_FF] != 0.0
    J1, J2, J3 = cp[CP_J1], cp[CP_J2], cp[CP_J3]
    arm, cm, T0, Tmax = cp[CP_ARM], cp[CP_CM], cp[CP_T0], cp[CP_TMAX]
    idle, dt = cp[CP_IDLE], cp[CP_DT]
    gb0, gb1, gb2 = cp[CP_GB0], cp[CP_GB1], cp[CP_GB2]
    has_gb = not (gb0 == 0.0 and gb1 == 0.0 and gb2 == 0.0)
    k_beta = cp[CP_K_BETA]
    xp, beta_t, phi_t = table[0], table[1], table[2]
    full = out.shape[0] > 0
    T_margin = Tmax - T0  # control_step_flat's T' (Lemma 1)
    if T_margin > T0:
        T_margin = T0
    for k in range(start, stop):
        # control.so3.R_flat_from_quat
        x, y, z, w = quat[k, 0], quat[k, 1], quat[k, 2], quat[k, 3]
        nq = math.sqrt(x * x + y * y + z * z + w * w)
        if nq < _EPS:
            return k
        x, y, z, w = x / nq, y / nq, z / nq, w / nq
        r01 = 2.0 * (x * y - z * w)
        r02 = 2.0 * (x * z + y * w)
        r10 = 2.0 * (x * y + z * w)
        r12 = 2.0 * (y * z - x * w)
        r20 = 2.0 * (x * z - y * w)
        r21 = 2.0 * (y * z + x * w)
        p, q, r = omega[k, 0], omega[k, 1], omega[k, 2]
        if has_gb:
            p, q, r = p - gb0, q - gb1, r - gb2

        a0, a1 = pptr[k], pptr[k + 1]
        used0 = counts[0]
        rejected0 = counts[1] + counts[2] + counts[3] + counts[4] + counts[5]
        status = _estimate(
            t_s[k],
            pidx[a0:a1],
            pt[a0:a1],
            pdp[a0:a1],
            p,
            q,
            r,
            ep,
            es,
            pr,
            inplane,
            last_ok,
            streak,
            counts,
        )
        Mx = My = Mz = 0.0
        use_ff = flow and status == STATUS_OK and not degraded[k]
        if use_ff:
            # FlowFeedForward.moment and eq2_moment (whose hypot is the same number again)
            wx, wy = es[0], es[1]
            s = _hypot(wx, wy)
            beta = _interp(s, xp, beta_t)
            phi = _interp(s, xp, phi_t)
            if not s < _MIN_INPLANE_SPEED:
                c = 4.0 * k_beta * beta * math.sin(phi) / s
                Mx, My = -c * wy, c * wx

        # control.geometric.control_step_flat
        # (the error angle and Ψ, which need the diagonal, are logged, not commanded)
        if level[k]:
            E01, E02, E10, E12, E20, E21 = r01, r02, r10, r12, r20, r21
            sa1 = sa2 = sa3 = sb1 = sb2 = sb3 = 0.0
        else:
            E01, E02 = sp[k, 1], sp[k, 2]
            E10, E12 = sp[k, 3], sp[k, 5]
            E20, E21 = sp[k, 6], sp[k, 7]
            sa1, sa2, sa3 = sp[k, 9], sp[k, 10], sp[k, 11]
            sb1, sb2, sb3 = sp[k, 12], sp[k, 13], sp[k, 14]
        eR1 = 0.5 * (E21 - E12)
        eR2 = 0.5 * (E02 - E20)
        eR3 = 0.5 * (E10 - E01)
        eW1, eW2, eW3 = p - sa1, q - sa2, r - sa3
        eI1, eI2, eI3 = e_I[0], e_I[1], e_I[2]
        if kI > 0.0:
            eI1 = _pmin(lim, _pmax(-lim, eI1 + eR1 * dt))
            eI2 = _pmin(lim, _pmax(-lim, eI2 + eR2 * dt))
            eI3 = _pmin(lim, _pmax(-lim, eI3 + eR3 * dt))
        d1, d2, d3, u1, u2, u3 = eq14_split(
            eR1, eR2, eR3, eW1, eW2, eW3, eI1, eI2, eI3, p, q, r, sa1, sa2, sa3,
            sb1, sb2, sb3, Mx, My, Mz, kR, kW, kI, J1, J2, J3, arm, cm,
        )  # fmt: skip
        v1, v2, v3 = d1 + u1, d2 + u2, d3 + u3
        t1 = T0 - 0.5 * v2 - 0.25 * v3
        t2 = T0 + 0.5 * v2 - 0.25 * v3
        t3 = T0 + 0.5 * v1 + 0.25 * v3
        t4 = T0 - 0.5 * v1 + 0.25 * v3
        any_sat = (
            (t1 < 0.0 or t1 > Tmax)
            or (t2 < 0.0 or t2 > Tmax)
            or (t3 < 0.0 or t3 > Tmax)
            or (t4 < 0.0 or t4 > Tmax)
        )
        d_1, d_2, d_3, d_4 = t1, t2, t3, t4
        if any_sat and sat != 0.0:
            t1, t2, t3, t4 = saturated_thrust(v1, v2, v3, T0, Tmax, sat)
        if full:
            o = out[k]
            o[OUT_THRUST], o[OUT_THRUST + 1], o[OUT_THRUST + 2], o[OUT_THRUST + 3] = t1, t2, t3, t4
            o[OUT_DEMAND], o[OUT_DEMAND + 1] = d_1, d_2
            o[OUT_DEMAND + 2], o[OUT_DEMAND + 3] = d_3, d_4
            o[OUT_SATURATED] = 1.0 if d_1 < 0.0 or d_1 > Tmax else 0.0
            o[OUT_SATURATED + 1] = 1.0 if d_2 < 0.0 or d_2 > Tmax else 0.0
            o[OUT_SATURATED + 2] = 1.0 if d_3 < 0.0 or d_3 > Tmax else 0.0
            o[OUT_SATURATED + 3] = 1.0 if d_4 < 0.0 or d_4 > Tmax else 0.0
            o[OUT_V], o[OUT_V + 1], o[OUT_V + 2] = v1, v2, v3
            if any_sat and sat != 0.0:  # allocation.virtual_inputs of the saturated thrusts
                o[OUT_V_APPLIED] = t3 - t4
                o[OUT_V_APPLIED + 1] = t2 - t1
                o[OUT_V_APPLIED + 2] = (t3 + t4) - (t1 + t2)
            else:
                o[OUT_V_APPLIED], o[OUT_V_APPLIED + 1], o[OUT_V_APPLIED + 2] = v1, v2, v3
            o[OUT_DELTA], o[OUT_DELTA + 1], o[OUT_DELTA + 2] = d1, d2, d3
            o[OUT_U], o[OUT_U + 1], o[OUT_U + 2] = u1, u2, u3
            o[OUT_E_R], o[OUT_E_R + 1], o[OUT_E_R + 2] = eR1, eR2, eR3
            o[OUT_E_OMEGA], o[OUT_E_OMEGA + 1], o[OUT_E_OMEGA + 2] = eW1, eW2, eW3
            # The error angle and Ψ (control_step_flat: atan2 of |e_R| and the trace)
            if level[k]:
                E00 = 1.0 - 2.0 * (y * y + z * z)
                E11 = 1.0 - 2.0 * (x * x + z * z)
                E22 = 1.0 - 2.0 * (x * x + y * y)
            else:
                E00, E11, E22 = sp[k, 0], sp[k, 4], sp[k, 8]
            theta = math.atan2(
                math.sqrt(eR1 * eR1 + eR2 * eR2 + eR3 * eR3), 0.5 * ((E00 + E11 + E22) - 1.0)
            )
            sh = math.sin(0.5 * theta)
            o[OUT_PSI] = 2.0 * sh * sh
            o[OUT_THETA] = theta
            a = abs(2.0 * v2) + abs(v3)
            c = abs(2.0 * v1) + abs(v3)
            o[OUT_LEMMA1] = 4.0 * T_margin - (c if c > a else a)
            a = abs(2.0 * d2) + abs(d3)
            c = abs(2.0 * d1) + abs(d3)
            o[OUT_PROP2] = 4.0 * T_margin - (c if c > a else a) - cp[CP_EPSILON]
            o[OUT_M_FF], o[OUT_M_FF + 1], o[OUT_M_FF + 2] = Mx, My, Mz
            o[OUT_USE_FF] = 1.0 if use_ff else 0.0
            o[OUT_OMEGA], o[OUT_OMEGA + 1], o[OUT_OMEGA + 2] = p, q, r
            o[OUT_WIND], o[OUT_WIND + 1], o[OUT_WIND + 2] = es[0], es[1], es[2]
            o[OUT_STD] = math.sqrt(es[3])
            o[OUT_STD + 1] = math.sqrt(es[6])
            o[OUT_STD + 2] = math.sqrt(es[8])
            o[OUT_STATUS] = status
            o[OUT_N_USED] = counts[0] - used0
            o[OUT_N_REJECTED] = (
                counts[1] + counts[2] + counts[3] + counts[4] + counts[5] - rejected0
            )
        if kI > 0.0 and any_sat:
            eI1, eI2, eI3 = e_I[0], e_I[1], e_I[2]  # anti-windup
        md = mode[k]
        if md == MODE_ACTIVE:
            e_I[0], e_I[1], e_I[2] = eI1, eI2, eI3
        elif md == MODE_ARMED:
            t1 = t2 = t3 = t4 = idle
        else:
            t1 = t2 = t3 = t4 = 0.0
        if not (
            math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3) and math.isfinite(t4)
        ):
            return k
        cmd[k, 0], cmd[k, 1], cmd[k, 2], cmd[k, 3] = t1, t2, t3, t4
    return -1


def controller_vector(
    *,
    k_R: float,
    k_Omega: float,
    k_I: float,
    integral_limit: float,
    saturation: str,
    flow_sensing: bool,
    inertia: tuple[float, float, float],
    arm_m: float,
    torque_coefficient_m: float,
    nominal_thrust_N: float,
    max_thrust_N: float,
    idle_thrust_N: float,
    dt: float,
    gyro_bias: tuple[float, float, float],
    feedforward: FlowFeedForward | None,
    epsilon_N: float = 0.0,
) -> FloatArray:
    """The ``cp`` vector of :func:`rerun_ticks` (``epsilon_N`` enters only the logged Prop. 2
    slack)."""
    cp = np.zeros(CP_SIZE)
    cp[CP_K_R], cp[CP_K_OMEGA], cp[CP_K_I] = k_R, k_Omega, k_I
    cp[CP_I_LIMIT] = integral_limit
    cp[CP_SATURATION] = SATURATION_CODES[saturation]
    cp[CP_FLOW_SENSING] = 1.0 if flow_sensing else 0.0
    cp[CP_J1], cp[CP_J2], cp[CP_J3] = inertia
    cp[CP_ARM], cp[CP_CM] = arm_m, torque_coefficient_m
    cp[CP_T0], cp[CP_TMAX], cp[CP_IDLE], cp[CP_DT] = (
        nominal_thrust_N,
        max_thrust_N,
        idle_thrust_N,
        dt,
    )
    cp[CP_GB0], cp[CP_GB1], cp[CP_GB2] = gyro_bias
    cp[CP_HAS_FF] = 1.0 if feedforward is not None else 0.0
    cp[CP_K_BETA] = feedforward.k_beta if feedforward is not None else 0.0
    cp[CP_EPSILON] = epsilon_N
    return cp


def feedforward_table(feedforward: FlowFeedForward | None) -> FloatArray:
    """The (speed, β_max, φ_D) rows of the feed-forward's table, C-contiguous."""
    if feedforward is None:
        return np.zeros((3, 2))
    speed, beta, phi = feedforward.table_rows()
    return np.ascontiguousarray(np.array([speed, beta, phi], dtype=np.float64))


__all__ = [
    "CompiledUnavailable",
    "controller_vector",
    "eq14_split",
    "feedforward_table",
    "rerun_ticks",
    "saturated_thrust",
]
