"""The simplified blade-flapping moment of Eq. 2 and the flow-sensing feed-forward built on it.

M_aero = 4 k_β β_max sin(φ_D) (u2·b1, u2·b2, 0), with the wind frame U of the paper:
u3 = b3, u1 along the component of the relative wind in the rotor plane, u2 = u3 × u1.
β_max and φ_D depend on the in-plane wind speed through the flapping model; the caller supplies
them as a table over speed (``sim.rotor.flapping_table``), so this module stays pure math with
no dependency on the simulator.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from control.so3 import FloatArray

_MIN_INPLANE_SPEED = 1e-6


def eq2_moment(
    k_beta: float, beta_max_rad: float, phi_D_rad: float, wind_B: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Eq. 2 moment (N m, body frame) for the relative wind ``wind_B`` (m/s, body frame).

    Only the direction of the in-plane wind enters here; its speed enters through β_max, φ_D.
    Zero when the in-plane wind vanishes (the wind frame is then undefined).
    """
    wx, wy = wind_B[0], wind_B[1]
    s = math.hypot(wx, wy)
    if s < _MIN_INPLANE_SPEED:
        return (0.0, 0.0, 0.0)
    # u1 = (wx, wy, 0)/s, u2 = b3 × u1 = (−wy, wx, 0)/s.
    c = 4.0 * k_beta * beta_max_rad * math.sin(phi_D_rad) / s
    return (-c * wy, c * wx, 0.0)


@dataclass(frozen=True, slots=True)
class FlappingTable:
    """β_max(V) and φ_D(V) over in-plane wind speed V (m/s), from the flapping model."""

    speed_m_s: tuple[float, ...]
    beta_max_rad: tuple[float, ...]
    phi_D_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.speed_m_s)
        if n < 2 or len(self.beta_max_rad) != n or len(self.phi_D_rad) != n:
            raise ValueError("flapping table needs >= 2 rows of equal length")
        if any(b <= a for a, b in zip(self.speed_m_s, self.speed_m_s[1:], strict=False)):
            raise ValueError("flapping table speeds must increase strictly")


class FlowFeedForward:
    """M_aero from an estimated body-frame wind through Eq. 2, interpolating the table."""

    __slots__ = ("_beta", "_beta_t", "_k_beta", "_phi", "_phi_t", "_speed", "_speed_t")

    def __init__(self, table: FlappingTable, k_beta: float) -> None:
        self._speed: FloatArray = np.asarray(table.speed_m_s, dtype=float)
        self._beta: FloatArray = np.asarray(table.beta_max_rad, dtype=float)
        self._phi: FloatArray = np.asarray(table.phi_D_rad, dtype=float)
        self._k_beta = k_beta
        # The same tables as plain floats for the per-tick lookup (see _interp).
        self._speed_t: tuple[float, ...] = tuple(self._speed.tolist())
        self._beta_t: tuple[float, ...] = tuple(self._beta.tolist())
        self._phi_t: tuple[float, ...] = tuple(self._phi.tolist())

    @property
    def k_beta(self) -> float:
        """The hinge spring k_β (N m/rad) of Eq. 2."""
        return self._k_beta

    def table_rows(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """The table the lookup interpolates: (speed m/s, β_max rad, φ_D rad)."""
        return self._speed_t, self._beta_t, self._phi_t

    def moment(self, wind_B: tuple[float, float, float]) -> tuple[float, float, float]:
        """Eq. 2 moment (N m) for the estimated relative wind (m/s, body frame).

        Beyond the table the end values are held (the model breaks down there anyway).
        """
        s = math.hypot(wind_B[0], wind_B[1])
        xp = self._speed_t
        beta = _interp(s, xp, self._beta_t)
        phi = _interp(s, xp, self._phi_t)
        return eq2_moment(self._k_beta, beta, phi, wind_B)


def _interp(x: float, xp: tuple[float, ...], fp: tuple[float, ...]) -> float:
    """``float(np.interp(x, xp, fp))`` for one x, on plain floats: the same steps as numpy's
    C loop (end values held, exact hits returned as is, slope (fp[j+1] - fp[j]) / (xp[j+1] -
    xp[j]) times (x - xp[j]) plus fp[j], its NaN fallbacks), so the same result bit for bit,
    without numpy's per-call cost. ``xp`` increases strictly (FlappingTable checks it)."""
    if x != x:
        return x
    if x < xp[0]:
        return fp[0]
    last = len(xp) - 1
    if x >= xp[last]:
        return fp[last]
    j = bisect_right(xp, x) - 1
    x0 = xp[j]
    if x0 == x:
        return fp[j]
    f0, f1 = fp[j], fp[j + 1]
    slope = (f1 - f0) / (xp[j + 1] - x0)
    r = slope * (x - x0) + f0
    if r != r:
        r = slope * (x - xp[j + 1]) + f1
        if r != r and f0 == f1:
            r = f0
    return r
