"""Rotations on SO(3): the wedge/vee maps, exponential and logarithm, and the attitude errors
of Lee, Leok and McClamroch used by Craig & Paley (Eq. 4-6).

Conventions, stated once for the whole project:

* ``R`` (or ``R_WB``) maps body-frame coordinates to the inertial (world) frame: x_W = R x_B.
  Kinematics: dR/dt = R hat(Omega), with Omega the body-frame angular velocity (rad/s).
* Quaternions are ordered ``(x, y, z, w)`` (scalar last, as VectorNav and Foxglove use) and are
  unit quaternions of the same rotation ``R_WB``.
* The world frame is z-up; thrust acts along +b3.

Functions accept a single rotation (shape ``(3, 3)``) or vector (``(3,)``) unless said otherwise.
Cross products are written component-wise: ``np.cross`` costs ~16 µs a call here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_EPS = 1e-12


def hat(v: ArrayLike) -> FloatArray:
    """Wedge map R^3 -> so(3): hat(x) @ y == x × y."""
    x, y, z = (float(c) for c in np.asarray(v, dtype=float).reshape(3))
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(M: ArrayLike) -> FloatArray:
    """Vee map so(3) -> R^3, the inverse of :func:`hat` (uses the skew part of ``M``)."""
    m = np.asarray(M, dtype=float)
    return np.array(
        [0.5 * (m[2, 1] - m[1, 2]), 0.5 * (m[0, 2] - m[2, 0]), 0.5 * (m[1, 0] - m[0, 1])]
    )


def cross(a: Sequence[float] | FloatArray, b: Sequence[float] | FloatArray) -> FloatArray:
    """a × b for 3-vectors, component-wise (about 10x cheaper than ``np.cross`` on one vector)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]],
        dtype=float,
    )


def expm(phi: ArrayLike) -> FloatArray:
    """Exponential map: the rotation by angle |phi| (rad) about phi/|phi| (Rodrigues)."""
    x, y, z = (float(c) for c in np.asarray(phi, dtype=float).reshape(3))
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:
        # Second-order series; exact to rounding for the angles where it is used.
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
        ]
    )


def logm(R: ArrayLike) -> FloatArray:
    """Logarithm map: the rotation vector phi with expm(phi) == R, |phi| <= pi.

    Robust near the identity (series) and near pi (from the symmetric part).
    """
    m = np.asarray(R, dtype=float)
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    tr = float(m[0, 0] + m[1, 1] + m[2, 2])
    th = angle_from_trace(0.5 * float(np.linalg.norm(w)), tr)
    c = math.cos(th)
    if th < 1e-6:
        return 0.5 * (1.0 + th * th / 6.0) * w
    if math.pi - th > 1e-3:
        return (th / (2.0 * math.sin(th))) * w
    # Near pi the skew part vanishes; the symmetric part is S = cos θ I + (1 − cos θ) n nᵀ.
    B = (0.5 * (m + m.T) - c * np.eye(3)) / (1.0 - c)
    i = int(np.argmax(np.diag(B)))
    n = B[:, i] / math.sqrt(max(_EPS, float(B[i, i])))
    n = n / np.linalg.norm(n)
    # Sign from the (small) skew part, 2 sin θ n, so that expm(θ n) reproduces R.
    if float(n @ w) < 0.0:
        n = -n
    return th * n


def axis_angle(axis: ArrayLike, angle_rad: float) -> FloatArray:
    """Rotation by ``angle_rad`` about ``axis`` (need not be unit length, must be non-zero)."""
    a = np.asarray(axis, dtype=float).reshape(3)
    n = float(np.linalg.norm(a))
    if n < _EPS:
        raise ValueError(f"rotation axis must be non-zero, got {a.tolist()}")
    return expm(a * (angle_rad / n))


def angle_from_trace(sin_theta: float, trace: float) -> float:
    """θ from |sin θ| (= |e_R|) and tr(R_dᵀR) = 1 + 2 cos θ, accurate also for tiny θ."""
    return math.atan2(sin_theta, 0.5 * (trace - 1.0))


def psi_from_angle(theta: float) -> float:
    """Ψ = 1 − cos θ = 2 sin²(θ/2), without the cancellation of ½(3 − tr)."""
    s = math.sin(0.5 * theta)
    return 2.0 * s * s


def psi(R: FloatArray, R_d: FloatArray) -> float:
    """Configuration error Ψ(R, R_d) = ½ tr(I − R_dᵀ R) (Eq. 4), in [0, 2]."""
    return psi_from_angle(error_angle_rad(R, R_d))


def attitude_error(R: FloatArray, R_d: FloatArray) -> FloatArray:
    """e_R = ½ (R_dᵀ R − Rᵀ R_d)^∨ (Eq. 5), body frame."""
    E = R_d.T @ R
    return np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) * 0.5


def rate_error(
    R: FloatArray, R_d: FloatArray, omega: FloatArray, omega_d: FloatArray
) -> FloatArray:
    """e_Ω = Ω − Rᵀ R_d Ω_d (Eq. 6), body frame, rad/s."""
    return omega - R.T @ (R_d @ omega_d)


def error_angle_rad(R: FloatArray, R_d: FloatArray) -> float:
    """Angle θ_R of the rotation R_dᵀ R (rad), in [0, π]."""
    E = R_d.T @ R
    s = 0.5 * math.sqrt(
        float(E[2, 1] - E[1, 2]) ** 2
        + float(E[0, 2] - E[2, 0]) ** 2
        + float(E[1, 0] - E[0, 1]) ** 2
    )
    return angle_from_trace(s, float(E[0, 0] + E[1, 1] + E[2, 2]))


def error_angle_from_psi(psi_value: float) -> float:
    """θ_R from Ψ: Ψ = 1 − cos θ_R."""
    return math.acos(min(1.0, max(-1.0, 1.0 - psi_value)))


def quat_from_R(R: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of R, with w >= 0."""
    m00, m01, m02 = float(R[0, 0]), float(R[0, 1]), float(R[0, 2])
    m10, m11, m12 = float(R[1, 0]), float(R[1, 1]), float(R[1, 2])
    m20, m21, m22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def R_from_quat(q: Sequence[float]) -> FloatArray:
    """Rotation matrix of the quaternion (x, y, z, w); normalises the input."""
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < _EPS:
        raise ValueError("quaternion must be non-zero")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_flat_from_quat(q: Sequence[float]) -> tuple[float, ...]:
    """:func:`R_from_quat` as its nine entries row by row, plain floats (the same values)."""
    x, y, z, w = q
    x, y, z, w = float(x), float(y), float(z), float(w)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < _EPS:
        raise ValueError("quaternion must be non-zero")
    x, y, z, w = x / n, y / n, z / n, w / n
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - z * w),
        2 * (x * z + y * w),
        2 * (x * y + z * w),
        1 - 2 * (x * x + z * z),
        2 * (y * z - x * w),
        2 * (x * z - y * w),
        2 * (y * z + x * w),
        1 - 2 * (x * x + y * y),
    )


def euler_zyx_deg(R: FloatArray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees, aerospace Z-Y-X order; for people, never for control."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw))


def orthonormalize(R: FloatArray) -> FloatArray:
    """Nearest rotation matrix (polar decomposition via SVD)."""
    U, _, Vt = np.linalg.svd(R)
    M: FloatArray = U @ Vt
    if np.linalg.det(M) < 0.0:
        U[:, -1] = -U[:, -1]
        M = U @ Vt
    return M
