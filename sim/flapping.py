"""Blade-flapping analysis built on :mod:`sim.rotor`: Fig. 2 of the paper, the Eq. 2 moment, the
feed-forward table for the controller and a one-call report.

All functions here take an *edgewise* wind: air moving along +b1 relative to a stand at rest
(R = I, Ω = 0), every rotor at the same speed, so all four rotors have the same flapping and
only the direction of their hub moments differs (docs/flapping.md §5). Speeds in m/s, rotor
speeds in rpm where named so, angles in radians unless the key/name ends in ``_deg``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from sim.params import StandParams
from sim.rotor import MU_MAX, FloatArray, RotorAero, rotor_aero, rotor_constants


def _omega_rad_s(params: StandParams, rpm: float | None) -> float:
    if rpm is None:
        return params.nominal_speed_rad_s
    if not rpm > 0.0:
        raise ValueError(f"rpm: must be > 0, got {rpm}")
    return rpm * 2.0 * math.pi / 60.0


def edgewise_aero(
    params: StandParams, speeds_m_s: npt.ArrayLike, rpm: float | None = None
) -> RotorAero:
    """:func:`sim.rotor.rotor_aero` of the stand at rest in an edgewise wind along +b1.

    Parameters
    ----------
    params : StandParams
    speeds_m_s : array_like, shape (n,) or scalar
        In-plane wind speeds [m/s], >= 0.
    rpm : float, optional
        Rotor speed of all four rotors [rpm]; default ``params.nominal_speed_rpm``.

    Returns
    -------
    RotorAero
        Fields of shape (n, 4) (or (4,) for a scalar speed).
    """
    v = np.asarray(speeds_m_s, dtype=np.float64)
    if np.any(v < 0.0):
        raise ValueError("speeds_m_s: must be >= 0 (the direction is +b1)")
    omega = np.full((*v.shape, 4), _omega_rad_s(params, rpm))
    v_rel = np.zeros((*v.shape, 4, 3))
    v_rel[..., 0] = v[..., None]
    return rotor_aero(params, omega, v_rel)


def flapping_table(
    params: StandParams, speeds_m_s: npt.ArrayLike, rpm: float | None = None
) -> tuple[FloatArray, FloatArray]:
    """β_max and φ_D against in-plane wind speed, for the controller's Eq. 2 feed-forward.

    Parameters
    ----------
    params : StandParams
    speeds_m_s : array_like, shape (n,)
        In-plane (edgewise) relative wind speeds [m/s], >= 0; increasing if the caller wants to
        use ``np.interp`` on the result.
    rpm : float, optional
        Rotor speed [rpm]; default nominal (Table 1: 12000 rpm).

    Returns
    -------
    beta_max_rad : ndarray, shape (n,)
        Amplitude of first-harmonic flapping [rad] (same for every rotor).
    phi_D_rad : ndarray, shape (n,)
        Phase delay φ_D [rad] (paper's definition, docs/flapping.md §4); 0 at zero wind.
    """
    a = edgewise_aero(params, np.atleast_1d(np.asarray(speeds_m_s, dtype=np.float64)), rpm)
    return a.beta_max_rad[..., 0].copy(), a.phi_D_rad[..., 0].copy()


def beta_max_bound_rad(params: StandParams) -> float:
    """The paper's bound on flapping at zero rates (after Eq. 32): ℓ T' / (4 k_β) [rad]."""
    return params.beam_length_m * params.thrust_margin_N / (4.0 * params.hinge_spring_Nm_rad)


def wind_speed_for_beta_max(
    params: StandParams, beta_max_rad: float | None = None, rpm: float | None = None
) -> float:
    """In-plane wind speed [m/s] at which this model's β_max reaches ``beta_max_rad``.

    Parameters
    ----------
    params : StandParams
    beta_max_rad : float, optional
        Flapping amplitude to reach [rad]; default :func:`beta_max_bound_rad` (≈ 1.1° for
        Table 1), the paper's Fig. 2 discussion ("reached in about a 35 m/s gust").
    rpm : float, optional
        Rotor speed [rpm]; default nominal.

    Raises
    ------
    ValueError
        If the amplitude is not reached below the model's validity limit μ = MU_MAX.
    """
    from scipy.optimize import brentq  # here, not at the top: it costs a re-run 0.5 s to import

    target = beta_max_bound_rad(params) if beta_max_rad is None else beta_max_rad
    v_top = 0.999 * MU_MAX * _omega_rad_s(params, rpm) * params.rotor_radius_m

    def excess(v: float) -> float:
        return float(flapping_table(params, np.array([v]), rpm)[0][0]) - target

    if excess(v_top) < 0.0:
        raise ValueError(
            f"β_max = {math.degrees(target):.3f} deg is not reached below "
            f"{v_top:.1f} m/s (μ = {MU_MAX}), the model's validity limit"
        )
    if excess(0.0) >= 0.0:
        return 0.0
    return float(brentq(excess, 0.0, v_top, xtol=1e-9))


def flapping_report(
    params: StandParams, wind_m_s: float, rpm: float | None = None
) -> dict[str, float]:
    """Flapping, thrust and hub moments of the stand at rest in an edgewise wind.

    Parameters
    ----------
    params : StandParams
    wind_m_s : float
        In-plane wind speed along +b1 [m/s], >= 0.
    rpm : float, optional
        Rotor speed of all rotors [rpm]; default nominal.

    Returns
    -------
    dict
        ``beta_0_deg, beta_1c_deg, beta_1s_deg, beta_max_deg, phi_D_deg`` (one rotor; all four
        are equal), ``M_aero_Nm``: the paper's Eq. 2 magnitude 4 k_β β_max |sin φ_D| with this
        model's β_max and φ_D; ``M_hub_model_Nm``: magnitude of the in-plane moment the four
        rotors put on the airframe in this model (hub stiffness k_β + offset, plus aerodynamic
        shear at the offset: docs/flapping.md §5); ``M_bound_Nm``: 4 k_β β_max, the
        |sin φ_D| ≤ 1 bound used in Eq. 32; ``inflow_ratio``, ``advance_ratio``,
        ``thrust_N`` (per rotor); ``nu_beta``; ``hub_stiffness_Nm_rad`` (per blade);
        ``beta_max_bound_deg`` (ℓT'/(4k_β)); ``wind_m_s``; ``rpm``.
    """
    omega = _omega_rad_s(params, rpm)
    a = edgewise_aero(params, float(wind_m_s), rpm)
    C = rotor_constants(params)
    k_b = params.hinge_spring_Nm_rad
    bmax = float(a.beta_max_rad[0])
    phi = float(a.phi_D_rad[0])
    m_total = a.torque_B_Nm.sum(axis=0)
    return {
        "wind_m_s": float(wind_m_s),
        "rpm": omega * 60.0 / (2.0 * math.pi),
        "beta_0_deg": math.degrees(float(a.beta0_rad[0])),
        "beta_1c_deg": math.degrees(float(a.beta1c_rad[0])),
        "beta_1s_deg": math.degrees(float(a.beta1s_rad[0])),
        "beta_max_deg": math.degrees(bmax),
        "phi_D_deg": math.degrees(phi),
        "M_aero_Nm": 4.0 * k_b * bmax * abs(math.sin(phi)),
        "M_hub_model_Nm": math.hypot(float(m_total[0]), float(m_total[1])),
        "M_bound_Nm": 4.0 * k_b * bmax,
        "inflow_ratio": float(a.inflow_ratio[0]),
        "advance_ratio": float(a.advance_ratio[0]),
        "thrust_N": float(a.thrust_N[0]),
        "nu_beta": C.nu_beta(omega),
        "hub_stiffness_Nm_rad": C.hub_stiffness_Nm_rad(omega),
        "beta_max_bound_deg": math.degrees(beta_max_bound_rad(params)),
    }
