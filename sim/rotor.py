"""Rotor aerodynamics of the stand: thrust, inflow, yaw reaction and blade-flapping hub moment.

This is the plant's "full aerodynamic model" (Craig & Paley, DSCC 2017, Eq. 1-3, 10-11 and
Table 1). Per rotor and per call:

1. Blade-element/momentum thrust (Leishman, *Principles of Helicopter Aerodynamics*, ch. 3-4):
   ``C_T = σ a / 2 [θ0/3 (1 + 3μ²/2) + θ_tw/4 (1 + μ²) - λ/2]`` and
   ``T = ρ π r² (ω r)² C_T``, with the inflow ``λ = λ_ind + λ_axial``,
   ``λ_axial = -(v_rel · b3) / (ω r)`` and Glauert's ``λ_ind = C_T / (2 sqrt(μ² + λ²))`` solved
   jointly with ``C_T`` by Newton's method (safeguarded by bisection where the equation is not
   monotone).
2. First-harmonic flapping ``β(ψ) = β0 + β1c cos ψ + β1s sin ψ`` of a spring-restrained blade
   with hinge offset, from the closed-form harmonic balance of the rotating-frame flap equation
   (3x3 linear system, solved by Cramer's rule), and the revolution-averaged hub moment it puts
   on the airframe.
3. Yaw reaction ``Q = c_m T`` opposite to the spin.

The derivation, every sign convention and the comparison with the paper are in docs/flapping.md.
Conventions in one place:

* ``ψ`` is the blade azimuth measured from the downstream direction ``u1`` (the direction the
  in-plane relative air moves), increasing in the direction of rotation; the advancing blade is
  at ``ψ = 90°``. With this choice the flap equation in ``ψ`` is the same for both spin
  directions; the spin only mirrors the disk: blade direction ``cos ψ u1 + s sin ψ u2``.
* ``β > 0`` is flap up (towards ``+b3``, the thrust side). ``β1c > 0``: blade high over the
  downstream side; ``β1s > 0``: blade high over the advancing side.
* Wind frame ``U``: ``u3 = b3``, ``u1`` along the in-plane part of ``v_rel``, ``u2 = u3 × u1``.
* Hub moment on the airframe (rotor-revolution mean): ``(N_b/2)(s m1s u1 - m1c u2)`` where
  ``m1c, m1s`` are the first harmonics of one blade's root flap moment and ``s = ±1`` the spin.

Hot path: :func:`rotor_aero` is called every plant step. For one stand (4 rotors) it runs a
scalar loop with :mod:`math` (numpy's per-call overhead would dominate at 4 elements); for any
other shape it runs the same arithmetic on arrays. Both paths share :func:`_flap_and_moment`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from control.record import record
from sim.params import SPIN_DIRECTIONS, StandParams

FloatArray = npt.NDArray[np.float64]

# Below this speed the rotor is treated as stopped for the non-dimensional ratios (they divide by
# ω r); the dimensional outputs carry an explicit ω² factor, so ω = 0 gives exactly zero.
OMEGA_EPS_RAD_S = 1e-3
# Validity limits of the closed-form blade-element integrals (no reverse flow, small inflow
# angles). Beyond μ = 1 the whole retreating side is in reverse flow; beyond |λ| = 1 the tip
# inflow angle exceeds 45°. The ratios are saturated there so that thrust and moments fade out
# as ~ω² when a rotor spins down in wind instead of growing without bound.
MU_MAX = 1.0
LAMBDA_AXIAL_MAX = 1.0
# Newton stops when the inflow update is below this (λ is O(0.1); quadratic convergence means the
# error after the last step is ~1e-20).
_NEWTON_TOL = 1e-12
_NEWTON_MAX_ITER = 12
_BISECT_MAX_ITER = 80
# sqrt(μ² + λ²) is floored at 1e-12 so that a rotor with no lift in still air (λ = μ = 0) has a
# defined Newton step; the change to the root is far below round-off otherwise.
_S_EPS2 = 1e-24


# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RotorConstants:
    """Rotor constants precomputed once from :class:`StandParams` (see :func:`rotor_constants`).

    Non-dimensional spanwise coordinate ``x = r_blade / R`` from the rotation axis; the flapping
    part of the blade runs from the hinge ``x = e`` to the tip. All angles in radians.

    Attributes
    ----------
    radius_m : rotor radius R [m].
    thrust_factor : ρ π R⁴ [kg/m]; ``T = thrust_factor ω² C_T``.
    solidity : σ = N_b c / (π R).
    ct0, ct2, ct_lambda : ``C_T = ct0 + ct2 μ² - ct_lambda λ``.
    lock_number : γ = ρ a c R⁴ / I_β.
    nu0_sq : centrifugal + offset part of ν_β²: 1 + 3e / (2(1 - e)) (uniform blade).
    omega_beta0_sq : k_β / I_β [rad²/s²], spring part of ν_β² times Ω².
    hinge_spring_Nm_rad, blade_inertia_kg_m2, hinge_offset : k_β, I_β, e.
    torque_coefficient_m : c_m [m].
    half_n_blades : N_b / 2.
    spin : spin direction of each rotor about +b3.
    I0.., J0.., K0.., A0.., B0.. : span integrals, see docs/flapping.md §3.
    """

    radius_m: float
    inv_radius: float
    thrust_factor: float
    solidity: float
    ct0: float
    ct2: float
    ct_lambda: float
    lock_number: float
    nu0_sq: float
    omega_beta0_sq: float
    hinge_spring_Nm_rad: float
    blade_inertia_kg_m2: float
    hinge_offset: float
    offset_stiffness_kg_m2: float
    torque_coefficient_m: float
    half_n_blades: float
    spin: tuple[float, float, float, float]
    # span integrals
    I0: float
    I1: float
    J0: float
    J1: float
    K0: float
    K1: float
    A0: float
    A1: float
    A2: float
    B1: float
    # products used by the harmonic solution (γ/2 folded in), see _flap_and_moment
    c_b: float
    c_c: float
    g_J1: float
    g_I0_q: float
    c_r0: float
    c_r0_mu2: float
    g_I1: float
    c_r2: float
    g_I0: float
    K0_q: float
    two_B1: float
    shear_factor: float

    @property
    def omega_beta0_rad_s(self) -> float:
        """Non-rotating natural frequency of the blade on its spring, sqrt(k_β/I_β) [rad/s]."""
        return math.sqrt(self.omega_beta0_sq)

    def nu_beta(self, omega_rad_s: float) -> float:
        """Rotating flap frequency ratio ν_β at rotor speed ``omega_rad_s`` [rad/s] (> 0)."""
        return math.sqrt(self.nu0_sq + self.omega_beta0_sq / omega_rad_s**2)

    def hub_stiffness_Nm_rad(self, omega_rad_s: float) -> float:
        """Per-blade hub moment per radian of 1P flapping, k_β + e R S_β Ω² = I_β Ω² (ν_β² - 1)."""
        return self.hinge_spring_Nm_rad + self.offset_stiffness_kg_m2 * omega_rad_s**2

    def aero_flap_damping_ratio(self, omega_rad_s: float) -> float:
        """Hover aerodynamic flap damping ratio ζ = γ J1 / (4 ν_β) of the flap equation."""
        return self.lock_number * self.J1 / (4.0 * self.nu_beta(omega_rad_s))


def _span_integral(n: int, e: float) -> float:
    """K_n = ∫_e^1 x^n dx."""
    return (1.0 - e ** (n + 1)) / (n + 1)


@lru_cache(maxsize=32)
def rotor_constants(params: StandParams) -> RotorConstants:
    """Build (once per distinct ``params``; cached) the constants used by :func:`rotor_aero`.

    Parameters read: rotor_radius_m, chord_m, n_blades, lift_slope_per_rad, root_pitch_deg,
    blade_twist_deg, air_density_kg_m3, hinge_offset_ratio, hinge_spring_Nm_rad,
    blade_inertia_kg_m2, torque_coefficient_m. Table 1's γ (lock_number), ν_β, ω_β0, λ0, ζ and T0
    are derived quantities here and are not read (tests check γ, ν_β and ω_β0 agree with the
    values computed; λ0, ζ and T0 do not, see docs/flapping.md §9).
    """
    R = params.rotor_radius_m
    e = params.hinge_offset_ratio
    a = params.lift_slope_per_rad
    th0 = math.radians(params.root_pitch_deg)
    tw = math.radians(params.blade_twist_deg)
    sigma = params.n_blades * params.chord_m / (math.pi * R)
    k = 0.5 * sigma * a
    K = [_span_integral(n, e) for n in range(6)]
    # I_n = ∫(x-e) x^n, J_n = ∫(x-e)² x^n over the flapping span [e, 1]
    In = [K[n + 1] - e * K[n] for n in range(5)]
    J = [K[n + 2] - 2.0 * e * K[n + 1] + e * e * K[n] for n in range(4)]
    A = [th0 * In[n] + tw * In[n + 1] for n in range(3)]  # ∫(x-e) θ(x) x^n
    B = [th0 * K[n] + tw * K[n + 1] for n in range(3)]  # ∫θ(x) x^n
    I_b = params.blade_inertia_kg_m2
    # Lock number from the same ρ, a, c as the thrust (the flap moment is the same lift); Table 1's
    # rounded γ = 1.04 agrees to 0.3 % (tested) and is not read.
    gamma = params.air_density_kg_m3 * a * params.chord_m * R**4 / I_b
    g = 0.5 * gamma
    offset_cf = 1.5 * e / (1.0 - e)  # e R S_β / I_β for a uniform blade
    return RotorConstants(
        radius_m=R,
        inv_radius=1.0 / R,
        thrust_factor=params.air_density_kg_m3 * math.pi * R**4,
        solidity=sigma,
        ct0=k * (th0 / 3.0 + tw / 4.0),
        ct2=k * (th0 / 2.0 + tw / 4.0),
        ct_lambda=0.5 * k,
        lock_number=gamma,
        nu0_sq=1.0 + offset_cf,
        omega_beta0_sq=params.hinge_spring_Nm_rad / I_b,
        hinge_spring_Nm_rad=params.hinge_spring_Nm_rad,
        blade_inertia_kg_m2=I_b,
        hinge_offset=e,
        offset_stiffness_kg_m2=I_b * offset_cf,
        torque_coefficient_m=params.torque_coefficient_m,
        half_n_blades=0.5 * params.n_blades,
        spin=(
            float(SPIN_DIRECTIONS[0]),
            float(SPIN_DIRECTIONS[1]),
            float(SPIN_DIRECTIONS[2]),
            float(SPIN_DIRECTIONS[3]),
        ),
        I0=In[0],
        I1=In[1],
        J0=J[0],
        J1=J[1],
        K0=K[0],
        K1=K[1],
        A0=A[0],
        A1=A[1],
        A2=A[2],
        B1=B[1],
        c_b=0.5 * g * (In[1] - J[0]),
        c_c=g * In[1],
        g_J1=g * J[1],
        g_I0_q=0.25 * g * In[0],
        c_r0=g * A[2],
        c_r0_mu2=0.5 * g * A[0],
        g_I1=g * In[1],
        c_r2=2.0 * g * A[1],
        g_I0=g * In[0],
        K0_q=0.25 * K[0],
        two_B1=2.0 * B[1],
        shear_factor=e * I_b * g,
    )


def _constants(params: StandParams | RotorConstants) -> RotorConstants:
    return params if isinstance(params, RotorConstants) else rotor_constants(params)


# ---------------------------------------------------------------------------------------------
# Output record
# ---------------------------------------------------------------------------------------------


@record
class RotorAero:
    """Aerodynamic state of each rotor. Every field has the leading shape ``(..., 4)`` of the
    inputs (``torque_B_Nm``: ``(..., 4, 3)``).

    Attributes
    ----------
    thrust_N : thrust along +b3 [N] (flapping tilt of the thrust neglected, paper's assumption).
    torque_B_Nm : moment on the airframe from this rotor, body frame [N m], EXCLUDING the
        thrust lever ``r_hub × T b3``: yaw reaction ``-s c_m T b3`` plus the revolution-mean
        flapping hub moment (in the b1-b2 plane).
    inflow_ratio : total inflow λ through the disk, positive down (along -b3) [-].
    advance_ratio : in-plane advance ratio μ = |v_rel,in-plane| / (ω R), saturated at MU_MAX [-].
    beta0_rad, beta1c_rad, beta1s_rad : coning and first-harmonic flapping [rad], ψ from the
        downstream direction u1 in the sense of rotation (docs/flapping.md §1).
    beta_max_rad : sqrt(β1c² + β1s²) [rad].
    phi_D_rad : azimuth of maximum flapping minus 90° (the advancing blade moving into the
        wind), in (-π, π] [rad]; 0 when there is no in-plane wind.
    """

    thrust_N: FloatArray
    torque_B_Nm: FloatArray
    inflow_ratio: FloatArray
    advance_ratio: FloatArray
    beta0_rad: FloatArray
    beta1c_rad: FloatArray
    beta1s_rad: FloatArray
    beta_max_rad: FloatArray
    phi_D_rad: FloatArray


# ---------------------------------------------------------------------------------------------
# Inflow: Glauert momentum theory solved jointly with blade-element C_T
# ---------------------------------------------------------------------------------------------
#
# With C_T = A - B λ (A = ct0 + ct2 μ², B = ct_lambda), λ solves
#     G(λ) = (λ - λ_ax) sqrt(μ² + λ²) + (B/2) λ - A/2 = 0,
#     G'(λ) = (μ² + λ² + λ (λ - λ_ax)) / sqrt(μ² + λ²) + B/2.
# Plain Newton is safe (G increasing on the whole path) when
#   * λ_ax >= 0 (climb/hover: G' > 0 for λ >= λ_ax/2, where the root and the start lie; see
#     docs/flapping.md §2 and the grid test over μ <= 1, |λ_ax| <= 1), or
#   * 8 μ² >= λ_ax² (then μ² + λ(2λ - λ_ax) >= 0 for every λ, so G' > 0 everywhere), or
#   * descent with G(0) = -λ_ax μ - A/2 < 0 and a positive start: the root is then positive and
#     on λ > 0 G is increasing and convex, so Newton stays on λ > 0 and converges to it.
# Otherwise (descent, little edgewise flow, root at λ < 0: the vortex-ring region, where momentum
# theory is invalid anyway) G may have several roots and plain Newton can stall; a bracketed
# Newton with bisection fallback is used there. The start is the exact μ = 0 root of the λ > 0
# branch, corrected once for μ by solving G = 0 with sqrt(μ² + λ²) frozen.


def _inflow_start(mu2: float, lam_ax: float, A: float, B: float) -> float:
    bq = B - 2.0 * lam_ax
    lam_q = 0.25 * (math.sqrt(max(bq * bq + 8.0 * A, 0.0)) - bq)
    s0 = math.sqrt(mu2 + lam_q * lam_q)
    return (2.0 * s0 * lam_ax + A) / (2.0 * s0 + B)


def _inflow_bracket(lam_ax: float, A: float) -> tuple[float, float]:
    # G(hi) >= 0 and G(lo) <= 0 for these (proof in docs/flapping.md §2).
    h = math.sqrt(0.5 * abs(A)) + 1e-9
    return min(lam_ax, 0.0) - h, max(lam_ax, 0.0) + h


def _inflow_scalar(mu: float, mu2: float, lam_ax: float, A: float, C: RotorConstants) -> float:
    B = C.ct_lambda
    hB = 0.5 * B
    hA = 0.5 * A
    lam = _inflow_start(mu2, lam_ax, A, B)
    if lam_ax >= 0.0 or 8.0 * mu2 >= lam_ax * lam_ax or (lam > 0.0 and lam_ax * mu + hA > 0.0):
        for _ in range(_NEWTON_MAX_ITER):
            s2 = mu2 + lam * lam + _S_EPS2
            s = math.sqrt(s2)
            d = lam - lam_ax
            step = (d * s + hB * lam - hA) / ((s2 + lam * d) / s + hB)
            lam -= step
            if abs(step) < _NEWTON_TOL:
                return lam
    return _inflow_bracketed_scalar(mu2, lam_ax, A, B, lam)


def _inflow_bracketed_scalar(mu2: float, lam_ax: float, A: float, B: float, lam: float) -> float:
    lo, hi = _inflow_bracket(lam_ax, A)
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


def _inflow_vector(
    mu: FloatArray, mu2: FloatArray, lam_ax: FloatArray, A: FloatArray, C: RotorConstants
) -> FloatArray:
    B = C.ct_lambda
    hB = 0.5 * B
    hA = 0.5 * A
    bq = B - 2.0 * lam_ax
    lam_q = 0.25 * (np.sqrt(np.maximum(bq * bq + 8.0 * A, 0.0)) - bq)
    s0 = np.sqrt(mu2 + lam_q * lam_q)
    lam = (2.0 * s0 * lam_ax + A) / (2.0 * s0 + B)
    del bq, lam_q, s0
    safe = (
        (lam_ax >= 0.0) | (8.0 * mu2 >= lam_ax * lam_ax) | ((lam > 0.0) & (lam_ax * mu + hA > 0.0))
    )
    all_safe = bool(np.all(safe))
    converged = False
    for _ in range(_NEWTON_MAX_ITER):
        s2 = mu2 + lam * lam + _S_EPS2
        s = np.sqrt(s2)
        d = lam - lam_ax
        step = (d * s + hB * lam - hA) / ((s2 + lam * d) / s + hB)
        if not all_safe:
            step[~safe] = 0.0
        lam -= step
        if float(np.max(np.abs(step), initial=0.0)) < _NEWTON_TOL:
            converged = True
            break
    redo = ~safe if converged else np.ones(lam.shape, dtype=bool)
    if np.any(redo):
        # Rare (descent with little edgewise flow): the bracketed iteration of the scalar path,
        # element-wise, so that both paths return the same root.
        lam = lam.copy()
        lam[redo] = _inflow_bracketed_vector(mu2[redo], lam_ax[redo], A[redo], B, lam[redo])
    return lam


def _inflow_bracketed_vector(
    mu2: FloatArray, lam_ax: FloatArray, A: FloatArray, B: float, lam: FloatArray
) -> FloatArray:
    """Array version of :func:`_inflow_bracketed_scalar` (1-D inputs)."""
    h = np.sqrt(0.5 * np.abs(A)) + 1e-9
    lo = np.minimum(lam_ax, 0.0) - h
    hi = np.maximum(lam_ax, 0.0) + h
    hB = 0.5 * B
    hA = 0.5 * A
    lam = np.minimum(np.maximum(lam, lo), hi)
    done = np.zeros(lam.shape, dtype=bool)
    for _ in range(_BISECT_MAX_ITER):
        s2 = mu2 + lam * lam + _S_EPS2
        s = np.sqrt(s2)
        d = lam - lam_ax
        G = d * s + hB * lam - hA
        neg = G < 0.0
        lo = np.where(neg, lam, lo)
        hi = np.where(neg, hi, lam)
        gp = (s2 + lam * d) / s + hB
        mid = 0.5 * (lo + hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            new = np.where(gp > 0.0, lam - G / gp, mid)
        new = np.where((lo < new) & (new < hi), new, mid)
        stop = (np.abs(new - lam) < _NEWTON_TOL) | (hi - lo < _NEWTON_TOL)
        # Elements already finished keep their value, as the scalar loop returns there.
        lam = np.where(done, lam, new)
        done |= stop
        if np.all(done):
            break
    return lam


# ---------------------------------------------------------------------------------------------
# Flapping and hub moment (shared by the scalar and the array path)
# ---------------------------------------------------------------------------------------------

N = TypeVar("N", float, FloatArray)


def _flap_and_moment(
    C: RotorConstants,
    w2: N,
    iws2: N,
    mu: N,
    mu2: N,
    lam: N,
    ux: N,
    uy: N,
    s: N | float,
    thrust: N,
    sqrt: Callable[[Any], Any],
    atan2: Callable[[Any, Any], Any],
) -> tuple[N, N, N, N, N, N, N, N]:
    """Closed-form harmonic flapping and the revolution-mean hub moment of one rotor.

    ``w2`` = ω², ``iws2`` = 1/max(ω, ε)², ``(ux, uy)`` unit in-plane wind direction (zero if no
    in-plane wind), ``s`` spin. Returns β0, β1c, β1s, β_max, φ_D, M_x, M_y, M_z (body frame).
    Rows of the system (docs/flapping.md eq. F1-F3):

        [ν²      b      0 ] [β0 ]   [r0]
        [c       d      f ] [β1c] = [0 ]
        [0       h      d ] [β1s]   [r2]
    """
    # (`del` of intermediates keeps the peak memory of the array path low: at N = 1000 stands
    # every live temporary is 32 kB, and memory the allocator hands back to the OS between calls
    # costs page faults on the next call.)
    nu_sq = C.nu0_sq + C.omega_beta0_sq * iws2
    d = nu_sq - 1.0
    b = C.c_b * mu
    c = C.c_c * mu
    q = C.g_I0_q * mu2
    f = C.g_J1 + q
    h = q - C.g_J1
    del q
    # The forcing is proportional to ω² in dimensional terms: scaling it by (ω/ω_safe)² makes a
    # stopped rotor give exactly zero flapping (and leaves running rotors untouched).
    w2r = w2 * iws2
    r0 = (C.c_r0 + C.c_r0_mu2 * mu2 - C.g_I1 * lam) * w2r
    r2 = mu * (C.c_r2 - C.g_I0 * lam) * w2r
    del w2r
    m = d * d - f * h
    cd = c * d
    idet = 1.0 / (nu_sq * m - b * cd)
    fr2 = f * r2
    del f
    beta0 = (r0 * m + b * fr2) * idet
    del m
    beta1c = -(nu_sq * fr2 + r0 * cd) * idet
    del fr2, cd
    beta1s = (r2 * (nu_sq * d - b * c) + r0 * c * h) * idet
    del nu_sq, d, b, c, h, r0, r2, idet
    beta_max = sqrt(beta1c * beta1c + beta1s * beta1s)
    # φ_D = atan2(β1s, β1c) - 90°, written so that it falls in (-π, π] without wrapping.
    phi_d = atan2(-beta1c, beta1s)
    # Root flap moment harmonics of one blade: spring + centrifugal/inertial shear at the offset
    # (K_hub β1) + aerodynamic shear at the offset.
    k_hub = C.hinge_spring_Nm_rad + C.offset_stiffness_kg_m2 * w2
    sh = C.shear_factor * w2
    q0 = C.K0_q * mu2
    m1c = k_hub * beta1c - sh * (C.K1 * mu * beta0 + (C.I1 + q0) * beta1s)
    m1s = k_hub * beta1s + sh * (mu * (C.two_B1 - C.K0 * lam) + (C.I1 - q0) * beta1c)
    del k_hub, sh, q0
    sm1s = s * m1s
    del m1s
    mx = C.half_n_blades * (sm1s * ux + m1c * uy)
    my = C.half_n_blades * (sm1s * uy - m1c * ux)
    del sm1s, m1c
    mz = -C.torque_coefficient_m * s * thrust
    return beta0, beta1c, beta1s, beta_max, phi_d, mx, my, mz


# ---------------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------------


def rotor_aero(
    params: StandParams | RotorConstants,
    omega_rad_s: npt.ArrayLike,
    v_rel_B_m_s: npt.ArrayLike,
) -> RotorAero:
    """Thrust, inflow, flapping and airframe moment of each of the four rotors.

    Parameters
    ----------
    params : StandParams or RotorConstants
        Stand parameters, or constants from :func:`rotor_constants` (fastest: no cache lookup).
    omega_rad_s : array_like, shape (..., 4)
        Rotor speeds [rad/s], >= 0, rotor order of ``SPIN_DIRECTIONS``.
    v_rel_B_m_s : array_like, shape (..., 4, 3)
        Air velocity relative to each hub in the body frame [m/s]: wind (rotated into the body
        frame) minus the hub velocity ``Ω × r_hub``. The axial part gives λ_axial (the paper's
        Eq. 10 climb inflow when it comes from Ω × r_hub); the in-plane part gives μ and ``u1``.
        The leading shape must broadcast with that of ``omega_rad_s``.

    Returns
    -------
    RotorAero
        Fields with the broadcast leading shape ``(..., 4)``.

    Raises
    ------
    ValueError
        On a wrong trailing shape or a negative rotor speed.
    """
    C = _constants(params)
    w_arr = np.asarray(omega_rad_s, dtype=np.float64)
    v_arr = np.asarray(v_rel_B_m_s, dtype=np.float64)
    if w_arr.shape == (4,) and v_arr.shape == (4, 3):
        return _rotor_aero_one_stand(C, w_arr, v_arr)
    if w_arr.ndim < 1 or w_arr.shape[-1] != 4 or v_arr.ndim < 2 or v_arr.shape[-2:] != (4, 3):
        raise ValueError(
            f"omega_rad_s must have shape (..., 4) and v_rel_B_m_s (..., 4, 3); "
            f"got {w_arr.shape} and {v_arr.shape}"
        )
    if not np.all(w_arr >= 0.0):
        raise ValueError("omega_rad_s: rotor speeds must be >= 0 (and not NaN)")
    return _rotor_aero_arrays(C, w_arr, v_arr)


def _rotor_aero_arrays(C: RotorConstants, w_arr: FloatArray, v_arr: FloatArray) -> RotorAero:
    shape = np.broadcast_shapes(w_arr.shape, v_arr.shape[:-1])
    w = np.broadcast_to(w_arr, shape)
    vx = np.broadcast_to(v_arr[..., 0], shape)
    vy = np.broadcast_to(v_arr[..., 1], shape)
    vz = np.broadcast_to(v_arr[..., 2], shape)
    # materialised once: broadcasting a length-4 axis inside each op is ~5x slower than a plain op
    spin = np.ascontiguousarray(np.broadcast_to(np.asarray(C.spin), shape))
    # `del` as soon as a temporary is dead: see the note in _flap_and_moment.
    ws = np.maximum(w, OMEGA_EPS_RAD_S)
    iw = C.inv_radius / ws
    vh = np.sqrt(vx * vx + vy * vy)
    mu = np.minimum(vh * iw, MU_MAX)
    lam_ax = np.clip(-vz * iw, -LAMBDA_AXIAL_MAX, LAMBDA_AXIAL_MAX)
    del iw
    mu2 = mu * mu
    A = C.ct0 + C.ct2 * mu2
    lam = _inflow_vector(mu, mu2, lam_ax, A, C)
    del lam_ax
    w2 = w * w
    thrust = C.thrust_factor * w2 * (A - C.ct_lambda * lam)
    del A
    ivh = 1.0 / np.maximum(vh, 1e-300)
    del vh
    ux = vx * ivh
    uy = vy * ivh
    del ivh
    iws2 = 1.0 / (ws * ws)
    del ws
    b0, b1c, b1s, bmax, phi, mx, my, mz = _flap_and_moment(
        C, w2, iws2, mu, mu2, lam, ux, uy, spin, thrust, np.sqrt, np.arctan2
    )
    torque = np.empty((*shape, 3))
    torque[..., 0] = mx
    torque[..., 1] = my
    torque[..., 2] = mz
    return RotorAero(thrust, torque, lam, mu, b0, b1c, b1s, bmax, phi)


def _rotor_aero_one_stand(C: RotorConstants, w_arr: FloatArray, v_arr: FloatArray) -> RotorAero:
    # Scalar loop: for 4 rotors this is ~3x faster than numpy (per-call overhead ~0.4 µs/op).
    ws_list = w_arr.tolist()
    v_list = v_arr.tolist()
    # field-major flat buffer: out[k * 4 + i] = field k of rotor i, fields in the order
    # T, λ, μ, β0, β1c, β1s, βmax, φD, Mx, My, Mz (one np.array call, rows are cheap views)
    out = [0.0] * 44
    inv_r = C.inv_radius
    sqrt = math.sqrt
    for i in range(4):
        w = ws_list[i]
        if not w >= 0.0:
            raise ValueError(f"omega_rad_s: rotor speeds must be >= 0, got {w} for rotor {i + 1}")
        vx, vy, vz = v_list[i]
        ws = w if w > OMEGA_EPS_RAD_S else OMEGA_EPS_RAD_S
        iw = inv_r / ws
        vh = sqrt(vx * vx + vy * vy)
        mu = vh * iw
        if mu > MU_MAX:
            mu = MU_MAX
        lam_ax = -vz * iw
        if lam_ax > LAMBDA_AXIAL_MAX:
            lam_ax = LAMBDA_AXIAL_MAX
        elif lam_ax < -LAMBDA_AXIAL_MAX:
            lam_ax = -LAMBDA_AXIAL_MAX
        mu2 = mu * mu
        A = C.ct0 + C.ct2 * mu2
        lam = _inflow_scalar(mu, mu2, lam_ax, A, C)
        w2 = w * w
        thrust = C.thrust_factor * w2 * (A - C.ct_lambda * lam)
        if vh > 0.0:
            ux = vx / vh
            uy = vy / vh
        else:
            ux = uy = 0.0
        res = _flap_and_moment(
            C, w2, 1.0 / (ws * ws), mu, mu2, lam, ux, uy, C.spin[i], thrust, sqrt, math.atan2
        )
        out[i] = thrust
        out[4 + i] = lam
        out[8 + i] = mu
        out[12 + i], out[16 + i], out[20 + i], out[24 + i] = res[0], res[1], res[2], res[3]
        out[28 + i], out[32 + i], out[36 + i], out[40 + i] = res[4], res[5], res[6], res[7]
    a = np.array(out).reshape(11, 4)
    return RotorAero(a[0], a[8:11].T, a[1], a[2], a[3], a[4], a[5], a[6], a[7])


# ---------------------------------------------------------------------------------------------
# Inverse: rotor speed for a thrust
# ---------------------------------------------------------------------------------------------


def hover_thrust_coefficient(params: StandParams | RotorConstants) -> float:
    """Still-air C_T (independent of ω): root of C_T = ct0 - B λ with λ = sqrt(C_T / 2).

    With λ > 0 the joint equation is the quadratic 2λ² + Bλ - ct0 = 0.
    """
    C = _constants(params)
    B = C.ct_lambda
    lam = 0.25 * (math.sqrt(B * B + 8.0 * C.ct0) - B)
    return C.ct0 - B * lam


def speed_for_thrust(
    params: StandParams | RotorConstants,
    thrust_N: npt.ArrayLike,
    v_rel_B_m_s: npt.ArrayLike | None = None,
) -> FloatArray:
    """Rotor speed [rad/s] giving ``thrust_N`` [N]: the inverse of the thrust of :func:`rotor_aero`.

    Parameters
    ----------
    params : StandParams or RotorConstants
    thrust_N : array_like
        Wanted thrust(s) [N], >= 0.
    v_rel_B_m_s : array_like, shape (..., 3), optional
        Air velocity relative to the hub, body frame [m/s], broadcast against ``thrust_N``.
        None (default): still air, solved in closed form ``ω = sqrt(T / (ρ π R⁴ C_T,hover))``.
        Otherwise solved by bisection on ω (thrust is computed exactly as in :func:`rotor_aero`).

    Returns
    -------
    ndarray
        Rotor speed(s) [rad/s], shape of the broadcast inputs.

    Raises
    ------
    ValueError
        If a thrust is negative or not finite, or cannot be reached at any speed.
    """
    C = _constants(params)
    T = np.asarray(thrust_N, dtype=np.float64)
    if np.any(T < 0.0) or not np.all(np.isfinite(T)):
        raise ValueError("thrust_N: must be finite and >= 0")
    w_hover = np.sqrt(T / (C.thrust_factor * hover_thrust_coefficient(C)))
    if v_rel_B_m_s is None:
        return np.asarray(w_hover, dtype=np.float64)
    v = np.asarray(v_rel_B_m_s, dtype=np.float64)
    if v.ndim < 1 or v.shape[-1] != 3:
        raise ValueError(f"v_rel_B_m_s must have shape (..., 3), got {v.shape}")
    shape = np.broadcast_shapes(T.shape, v.shape[:-1])
    T = np.broadcast_to(T, shape)
    v = np.broadcast_to(v, (*shape, 3))

    def thrust_at(w: FloatArray) -> FloatArray:
        return _thrust_only(C, w, v)

    lo = np.zeros(shape)
    hi = np.maximum(np.broadcast_to(w_hover, shape), 1.0) * 2.0
    for _ in range(60):
        short = thrust_at(hi) < T
        if not np.any(short):
            break
        hi = np.where(short, 2.0 * hi, hi)
    else:
        raise ValueError("speed_for_thrust: thrust not reachable at any rotor speed")
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        below = thrust_at(mid) < T
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _thrust_only(C: RotorConstants, w: FloatArray, v: FloatArray) -> FloatArray:
    """Thrust [N] of rotors at speeds ``w`` (...) in relative air ``v`` (..., 3), as rotor_aero."""
    ws = np.maximum(w, OMEGA_EPS_RAD_S)
    iw = C.inv_radius / ws
    mu = np.minimum(np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2) * iw, MU_MAX)
    lam_ax = np.clip(-v[..., 2] * iw, -LAMBDA_AXIAL_MAX, LAMBDA_AXIAL_MAX)
    mu2 = mu * mu
    A = C.ct0 + C.ct2 * mu2
    lam = _inflow_vector(mu, mu2, lam_ax, A, C)
    result: FloatArray = C.thrust_factor * w * w * (A - C.ct_lambda * lam)
    return result
