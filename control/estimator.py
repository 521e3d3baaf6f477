"""Body-frame wind from the differential-pressure probes: zeroing, Kalman filter, least squares.

The state is the relative wind at the pivot in body coordinates, ``w = wind_B`` (m/s): the
quantity Eq. 2 needs. Each probe measures, through :mod:`control.probes`, the sign-correct
into-inlet speed ``v_i = −d_i · (w − Ω × r_i + induced_i)``, affine in ``w`` for a known body
rate ``Ω``; the rate term and the induced flow enter as known offsets, not as states.

Process model: the *inertial* wind is a random walk. Expressed in the body frame, a constant
inertial wind obeys ``dw/dt = −Ω × w`` (``w = Rᵀ w_W``, ``dR/dt = R hat(Ω)``), so the prediction
rotates ``w`` by ``exp(−hat(Ω) dt)`` and adds isotropic noise ``q² dt I``. This needs only the
measured ``Ω`` (no ``R``), is exact for a steady tunnel jet while the stand turns, and reduces to
a plain body-frame random walk when ``Ω = 0``. See docs/estimator.md for why and for tuning.

Measurements are used one probe at a time (scalar Kalman updates: no matrix inverse) at their
own timestamps, in time order, after rejecting stale, non-finite, implausible and outlying ones.
The hot path is plain ``float`` arithmetic: numpy's per-call overhead dominates at 3 states.

Pure math: no I/O, no clocks; time comes in as ``t_s`` arguments.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Final, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from control.probes import ProbeModel, Vec3
from control.record import record
from control.so3 import FloatArray

Status = Literal["ok", "degraded", "unavailable"]
Cov6 = tuple[float, float, float, float, float, float]
"""A symmetric 3x3 covariance as its upper triangle (p00, p01, p02, p11, p12, p22)."""
_Mat9 = tuple[float, float, float, float, float, float, float, float, float]
"""A 3x3 matrix row by row."""

# Smallest eigenvalue of Σ p_i p_iᵀ (p_i: in-plane part of the inlet direction of each live
# probe) for the in-plane wind to count as observable. Fore/aft/left gives 1; fore/aft only 0.
_MIN_INPLANE_INFORMATION: Final = 0.1
# Below this rotation angle per prediction step (rad²) the wind is not rotated: exp(−θ̂) = I to
# double precision.
_MIN_ROTATION_SQ: Final = 1e-20
_ZERO3: Final[Vec3] = (0.0, 0.0, 0.0)
_by_time = itemgetter(1)


# ---------------------------------------------------------------------------------------------
# Configuration and value types
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Wind estimator and probe zeroing (the ``[estimator]`` section of rig.toml)."""

    process_noise_m_s_per_sqrt_s: float = field(
        default=3.0,
        metadata={
            "unit": "m/s/sqrt(s)",
            "doc": "random-walk intensity q of the inertial wind: its std grows as q sqrt(t)",
            "ge": 0.0,
        },
    )
    measurement_noise_m_s: float = field(
        default=0.3,
        metadata={
            "unit": "m/s",
            "doc": "std of one probe's into-inlet speed (sensor noise and turbulence)",
            "gt": 0.0,
        },
    )
    max_age_s: float = field(
        default=0.05,
        metadata={
            "unit": "s",
            "doc": "reject samples older than this; a probe with no sample this recent is lost",
            "gt": 0.0,
            "le": 10.0,
        },
    )
    max_speed_m_s: float = field(
        default=40.0,
        metadata={"unit": "m/s", "doc": "reject into-inlet speeds above this", "gt": 0.0},
    )
    innovation_gate_sigma: float = field(
        default=5.0,
        metadata={
            "unit": "",
            "doc": "reject a sample whose innovation exceeds this many predicted std",
            "gt": 0.0,
        },
    )
    gate_reopen_count: int = field(
        default=10,
        metadata={
            "unit": "",
            "doc": "after this many gated samples in a row from one probe, reopen its direction",
            "ge": 1,
        },
    )
    initial_std_m_s: float = field(
        default=10.0,
        metadata={
            "unit": "m/s",
            "doc": "prior std of each wind component; also the ceiling of the reported std",
            "gt": 0.0,
        },
    )
    air_density_kg_m3: float = field(
        default=1.225,
        metadata={"unit": "kg/m^3", "doc": "air density ρ used to invert dp", "gt": 0.0},
    )
    min_probes: int = field(
        default=3,
        metadata={
            "unit": "",
            "doc": "live probes needed for status ok (fewer: degraded; none: unavailable)",
            "ge": 1,
        },
    )
    zero_window_s: float = field(
        default=2.0,
        metadata={"unit": "s", "doc": "length of the motors-off zeroing window", "gt": 0.0},
    )
    zero_min_samples: int = field(
        default=20,
        metadata={"unit": "", "doc": "samples per probe needed to zero it", "ge": 2},
    )
    zero_max_std_Pa: float = field(
        default=0.5,
        metadata={
            "unit": "Pa",
            "doc": "reject the zeroing window if a probe's dp std exceeds this (air moving)",
            "gt": 0.0,
        },
    )
    zero_max_offset_Pa: float = field(
        default=20.0,
        metadata={
            "unit": "Pa",
            "doc": "reject the zeroing window if a probe's mean dp exceeds this (steady wind)",
            "gt": 0.0,
        },
    )

    def __post_init__(self) -> None:
        # rig.schema checks these bounds on load; repeat them for direct construction, since a
        # zero noise or a NaN here would silently break the filter.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{f.name}: must be finite, got {value}")
            for key, op, ok in (
                ("gt", ">", value > f.metadata.get("gt", -math.inf)),
                ("ge", ">=", value >= f.metadata.get("ge", -math.inf)),
                ("lt", "<", value < f.metadata.get("lt", math.inf)),
                ("le", "<=", value <= f.metadata.get("le", math.inf)),
            ):
                if not ok:
                    raise ValueError(f"{f.name}: must be {op} {f.metadata[key]:g}, got {value:g}")


class ProbeReading(NamedTuple):
    """One probe sample as the estimator takes it; a plain ``(probe, t_s, dp_Pa)`` tuple works.

    From a driver sample: ``ProbeReading(s.probe, s.t_ns * 1e-9, s.differential_pressure_Pa)``.
    A named tuple rather than a dataclass: the estimator unpacks several per tick, and callers
    may pass bare tuples without building objects.
    """

    probe: int
    """Index of the probe in the estimator's probe list."""
    t_s: float
    """Time the sample was taken (s), on the same clock as ``update``'s ``t_s``."""
    dp_Pa: float
    """Differential pressure as read, before zero offsets (Pa)."""


@record
class WindEstimate:
    """The wind estimate at ``t_s``: what the Eq. 2 feed-forward consumes."""

    wind_B_m_s: Vec3
    """Relative wind at the pivot, body frame (m/s)."""
    std_B_m_s: Vec3
    """Square roots of the covariance diagonal (m/s); capped at ``initial_std_m_s``."""
    n_used: int
    """Samples fused in this update."""
    n_rejected: int
    """Samples rejected in this update (any reason; see :class:`RejectionCounts`)."""
    status: Status
    """``ok``: enough live probes and the in-plane wind observable; ``degraded``: some live
    probes; ``unavailable``: none (the estimate is held, its std grows)."""
    t_s: float
    """Time of the estimate (s)."""


@dataclass(frozen=True, slots=True)
class RejectionCounts:
    """Cumulative sample counts of a :class:`WindEstimator` since construction or reset."""

    used: int
    stale: int
    """Older than ``max_age_s`` (or timestamped more than that in the future)."""
    non_finite: int
    implausible: int
    """Into-inlet speed above ``max_speed_m_s``."""
    outlier: int
    """Innovation outside the gate."""
    unknown_probe: int
    gate_reopened: int
    """Times a probe's direction was reopened after ``gate_reopen_count`` gated samples."""


@dataclass(frozen=True, slots=True)
class ZeroOffsets:
    """Per-probe zero offsets from a motors-off window."""

    offsets_Pa: tuple[float, ...]
    """Mean dp of each probe over the window (Pa): subtract from readings."""
    std_Pa: tuple[float, ...]
    """Sample standard deviation of dp over the window (Pa)."""
    counts: tuple[int, ...]
    """Samples per probe."""
    window_s: float
    """Time spanned by the samples (s)."""


class CalibrationError(ValueError):
    """A zeroing window that cannot be used (too short, too few samples, or air moving)."""


@dataclass(frozen=True, slots=True)
class LeastSquaresWind:
    """One-shot weighted least-squares wind from simultaneous probe speeds."""

    wind_B_m_s: Vec3
    """Minimum-norm solution (m/s, body frame): unobservable components are zero."""
    std_B_m_s: Vec3
    """Standard deviation per component (m/s); ``inf`` where the component is unobservable."""
    observable: tuple[bool, bool, bool]
    rank: int
    residual_rms_m_s: float
    """RMS of the unweighted speed residuals (m/s): large means inconsistent probes."""


# ---------------------------------------------------------------------------------------------
# Zeroing
# ---------------------------------------------------------------------------------------------


class ZeroCalibrator:
    """Collects dp per probe during a motors-off window and produces zero offsets.

    Feed every sample of the window to :meth:`add`; when :meth:`complete` is true, call
    :meth:`result`. The caller decides when the motors are off; this class only checks that the
    air was still (small std) and that no steady wind was blowing (small mean).
    """

    __slots__ = (
        "_m2",
        "_mean",
        "_n",
        "_n_probes",
        "_params",
        "_t_first",
        "_t_last",
        "n_non_finite",
    )

    def __init__(self, n_probes: int, params: EstimatorParams | None = None) -> None:
        if n_probes < 1:
            raise ValueError(f"n_probes: must be >= 1, got {n_probes}")
        self._n_probes = n_probes
        self._params = params if params is not None else EstimatorParams()
        self._n: list[int] = []
        self._mean: list[float] = []
        self._m2: list[float] = []
        self._t_first = math.inf
        self._t_last = -math.inf
        self.n_non_finite = 0
        self.reset()

    def reset(self) -> None:
        """Forget all samples (start a new window)."""
        n = self._n_probes
        self._n, self._mean, self._m2 = [0] * n, [0.0] * n, [0.0] * n
        self._t_first, self._t_last = math.inf, -math.inf
        self.n_non_finite = 0

    def add(self, probe: int, t_s: float, dp_Pa: float) -> None:
        """Add one raw reading of probe ``probe`` taken at ``t_s`` (s): ``dp_Pa`` (Pa).

        Non-finite readings are counted in ``n_non_finite`` and skipped.

        Raises
        ------
        ValueError
            If ``probe`` is not an index of the configured probes.
        """
        if not 0 <= probe < self._n_probes:
            raise ValueError(f"probe: index {probe} out of range 0..{self._n_probes - 1}")
        if not (math.isfinite(dp_Pa) and math.isfinite(t_s)):
            self.n_non_finite += 1
            return
        # Welford's update: one pass, no loss of precision when the offset is large.
        n = self._n[probe] + 1
        delta = dp_Pa - self._mean[probe]
        mean = self._mean[probe] + delta / n
        self._m2[probe] += delta * (dp_Pa - mean)
        self._n[probe], self._mean[probe] = n, mean
        self._t_first = min(self._t_first, t_s)
        self._t_last = max(self._t_last, t_s)

    def add_many(self, samples: Iterable[tuple[int, float, float]]) -> None:
        """:meth:`add` for each ``(probe, t_s, dp_Pa)``."""
        for probe, t_s, dp in samples:
            self.add(probe, t_s, dp)

    @property
    def elapsed_s(self) -> float:
        """Time spanned by the samples so far (s); 0 before two samples."""
        return max(0.0, self._t_last - self._t_first)

    def complete(self) -> bool:
        """True once the window is ``zero_window_s`` long with enough samples of every probe."""
        p = self._params
        return self.elapsed_s >= p.zero_window_s and min(self._n) >= p.zero_min_samples

    def result(self) -> ZeroOffsets:
        """The zero offsets of this window.

        Raises
        ------
        CalibrationError
            If the window is shorter than ``zero_window_s``, a probe has fewer than
            ``zero_min_samples`` samples, or a probe's std or |mean| exceeds ``zero_max_std_Pa``
            or ``zero_max_offset_Pa`` (the air was moving: shield the probes, stop the tunnel,
            wait for the rotors' wake to settle, and zero again).
        """
        p = self._params
        if self.elapsed_s < p.zero_window_s:
            raise CalibrationError(
                f"zeroing window too short: {self.elapsed_s:.3g} s of {p.zero_window_s:g} s"
            )
        std = [
            math.sqrt(m2 / (n - 1)) if n > 1 else math.inf
            for n, m2 in zip(self._n, self._m2, strict=True)
        ]
        for i, (n, mean, s) in enumerate(zip(self._n, self._mean, std, strict=True)):
            if n < p.zero_min_samples:
                raise CalibrationError(
                    f"probe {i}: {n} samples in the zeroing window, need {p.zero_min_samples}"
                )
            if s > p.zero_max_std_Pa:
                raise CalibrationError(
                    f"probe {i}: dp std {s:.3g} Pa over the zeroing window exceeds "
                    f"{p.zero_max_std_Pa:g} Pa: the air is moving; zero again in still air"
                )
            if abs(mean) > p.zero_max_offset_Pa:
                raise CalibrationError(
                    f"probe {i}: mean dp {mean:.3g} Pa over the zeroing window exceeds "
                    f"{p.zero_max_offset_Pa:g} Pa: a steady wind or a faulty sensor"
                )
        return ZeroOffsets(
            offsets_Pa=tuple(self._mean),
            std_Pa=tuple(std),
            counts=tuple(self._n),
            window_s=self.elapsed_s,
        )


def apply_offsets(dp_Pa: Sequence[float], offsets: ZeroOffsets) -> tuple[float, ...]:
    """Zeroed readings: ``dp_Pa[i] − offsets.offsets_Pa[i]`` (Pa), one per probe.

    Raises
    ------
    ValueError
        If the lengths differ.
    """
    o = offsets.offsets_Pa
    if len(dp_Pa) != len(o):
        raise ValueError(f"dp_Pa: {len(dp_Pa)} readings for {len(o)} offsets")
    return tuple(d - c for d, c in zip(dp_Pa, o, strict=True))


# ---------------------------------------------------------------------------------------------
# One-shot least squares
# ---------------------------------------------------------------------------------------------


def least_squares_wind(
    probes: Sequence[ProbeModel],
    speeds_m_s: Sequence[float],
    omega_B_rad_s: Sequence[float] = _ZERO3,
    std_m_s: float | Sequence[float] = 1.0,
    rcond: float = 1e-9,
) -> LeastSquaresWind:
    """Weighted least-squares wind from one into-inlet speed per probe, taken together.

    Solves ``v_i = −d_i · w + Ω · (r_i × d_i) − d_i · induced_i`` for ``w`` with weights
    ``1/std_i²``, by SVD: over the observable subspace only (pseudo-inverse), so with in-plane
    probes the ``b3`` component is 0 with ``std = inf`` instead of a failure.

    Parameters
    ----------
    probes : sequence of ProbeModel
        The probes, in the order of ``speeds_m_s``.
    speeds_m_s : sequence of float
        Into-inlet speeds (m/s), e.g. from :func:`control.probes.speed_from_dp`.
    omega_B_rad_s : sequence of 3 floats, optional
        Body rate at the time of the speeds (rad/s, body frame).
    std_m_s : float or sequence of float, optional
        Speed noise std per probe (m/s); scales the reported std, and weights when unequal.
    rcond : float, optional
        Singular values below ``rcond`` times the largest count as zero.

    Returns
    -------
    LeastSquaresWind

    Raises
    ------
    ValueError
        On mismatched lengths, no probes, non-finite speeds or non-positive std.
    """
    n = len(probes)
    if n == 0 or len(speeds_m_s) != n:
        raise ValueError(f"speeds_m_s: need one speed per probe, got {len(speeds_m_s)} for {n}")
    sig = np.full(n, float(std_m_s)) if isinstance(std_m_s, float | int) else np.array(std_m_s)
    if sig.shape != (n,) or not np.all(sig > 0.0) or not np.all(np.isfinite(sig)):
        raise ValueError(f"std_m_s: must be one positive std or {n} of them")
    v = np.asarray(speeds_m_s, dtype=float)
    if not np.all(np.isfinite(v)):
        raise ValueError("speeds_m_s: must be finite")
    A = -np.array([p.direction_B for p in probes], dtype=float)
    y = v - np.array([p.speed_offset_m_s(omega_B_rad_s) for p in probes])
    U, s, Vt = np.linalg.svd(A / sig[:, None], full_matrices=False)
    rank = int(np.sum(s > rcond * s[0])) if s[0] > 0.0 else 0
    Ur, sr, Vr = U[:, :rank], s[:rank], Vt[:rank].T
    w = Vr @ ((Ur.T @ (y / sig)) / sr)
    cov = (Vr / (sr * sr)) @ Vr.T
    # An axis is observable when it lies in the row space: its null-space component vanishes.
    in_row_space = np.sum(Vr * Vr, axis=1) if rank else np.zeros(3)
    observable = tuple(bool(1.0 - c < 1e-9) for c in in_row_space)
    std = tuple(
        math.sqrt(max(0.0, float(cov[k, k]))) if observable[k] else math.inf for k in range(3)
    )
    res = A @ w - y
    return LeastSquaresWind(
        wind_B_m_s=(float(w[0]), float(w[1]), float(w[2])),
        std_B_m_s=(std[0], std[1], std[2]),
        observable=(observable[0], observable[1], observable[2]),
        rank=rank,
        residual_rms_m_s=float(np.sqrt(np.mean(res * res))),
    )


# ---------------------------------------------------------------------------------------------
# Kalman filter
# ---------------------------------------------------------------------------------------------


class WindEstimator:
    """Kalman filter on the body-frame relative wind (3 states), fed asynchronously per probe.

    Parameters
    ----------
    probes : sequence of ProbeModel
        The probes; a sample's ``probe`` is an index into this sequence.
    params : EstimatorParams, optional
        Tuning and rejection thresholds.
    offsets : ZeroOffsets, optional
        Zero offsets subtracted from every reading (Pa); none by default.

    Notes
    -----
    The covariance is stored as its 6 distinct entries in plain floats. Its diagonal is capped
    at ``initial_std_m_s²`` by a symmetric scaling ``D P D`` (which keeps it positive definite),
    so that an unobserved component (``b3`` with in-plane probes, or everything while all probes
    are lost) relaxes to the prior std instead of growing without bound.
    """

    __slots__ = (
        "_P",
        "_counts",
        "_d",
        "_dind",
        "_gate2",
        "_inplane_ok",
        "_k_default",
        "_last_ok_t",
        "_n",
        "_offsets",
        "_params",
        "_probes",
        "_q2",
        "_r2",
        "_rxd",
        "_s2max",
        "_streak",
        "_t",
        "_w",
    )

    def __init__(
        self,
        probes: Sequence[ProbeModel],
        params: EstimatorParams | None = None,
        offsets: ZeroOffsets | None = None,
    ) -> None:
        if not probes:
            raise ValueError("probes: need at least one probe")
        p = params if params is not None else EstimatorParams()
        self._params = p
        self._probes = tuple(probes)
        self._n = len(self._probes)
        self._d = tuple(pr.direction_B for pr in self._probes)
        self._rxd = tuple(pr.r_cross_d for pr in self._probes)
        self._dind = tuple(pr.d_dot_induced_m_s for pr in self._probes)
        # 2/(ρ C) per probe at the configured density: dp -> v costs one sqrt.
        self._k_default = tuple(2.0 / (p.air_density_kg_m3 * pr.coefficient) for pr in probes)
        self._q2 = p.process_noise_m_s_per_sqrt_s**2
        self._r2 = p.measurement_noise_m_s**2
        self._gate2 = p.innovation_gate_sigma**2
        self._s2max = p.initial_std_m_s**2
        self._inplane_ok: dict[int, bool] = {}
        self._offsets: tuple[float, ...] = (0.0,) * self._n
        self.set_offsets(offsets)
        self._w: Vec3 = _ZERO3
        self._P: Cov6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._t: float | None = None
        self._last_ok_t: list[float] = []
        self._streak: list[int] = []
        self._counts: list[int] = []
        self.reset()

    # --- configuration and inspection --------------------------------------------------------
    @property
    def params(self) -> EstimatorParams:
        return self._params

    @property
    def probes(self) -> tuple[ProbeModel, ...]:
        return self._probes

    def set_offsets(self, offsets: ZeroOffsets | None) -> None:
        """Use these zero offsets from now on (``None``: no offsets).

        Raises
        ------
        ValueError
            If the number of offsets is not the number of probes.
        """
        if offsets is None:
            self._offsets = (0.0,) * self._n
            return
        if len(offsets.offsets_Pa) != self._n:
            raise ValueError(f"offsets: {len(offsets.offsets_Pa)} offsets for {self._n} probes")
        self._offsets = tuple(float(o) for o in offsets.offsets_Pa)

    def reset(self, wind_B_m_s: Sequence[float] = _ZERO3) -> None:
        """Back to the prior: ``wind_B_m_s`` (m/s) with std ``initial_std_m_s``, no time."""
        s2 = self._s2max
        self._w = (float(wind_B_m_s[0]), float(wind_B_m_s[1]), float(wind_B_m_s[2]))
        self._P = (s2, 0.0, 0.0, s2, 0.0, s2)
        self._t = None
        self._last_ok_t = [-math.inf] * self._n
        self._streak = [0] * self._n
        self._counts = [0] * 7

    @property
    def counts(self) -> RejectionCounts:
        """Cumulative used and rejected sample counts."""
        return RejectionCounts(*self._counts)

    @property
    def covariance(self) -> FloatArray:
        """The 3x3 covariance of the wind estimate (m²/s², body frame), a copy."""
        p00, p01, p02, p11, p12, p22 = self._P
        return np.array([[p00, p01, p02], [p01, p11, p12], [p02, p12, p22]])

    @property
    def wind_B_m_s(self) -> Vec3:
        """The current estimate (m/s, body frame), at the last update's time."""
        return self._w

    def compiled_arrays(
        self,
    ) -> tuple[
        FloatArray,
        FloatArray,
        npt.NDArray[np.bool_],
        FloatArray,
        FloatArray,
        npt.NDArray[np.int64],
        npt.NDArray[np.int64],
    ]:
        """The filter as arrays for :func:`control.compiled.rerun_ticks`: (parameters, per-probe
        rows of direction, r × d, d · induced, 2/(ρC) and zero offset, the in-plane
        observability of every set of live probes by this filter's own test, the state
        (wind, covariance, time, whether it has one), the last accepted sample time, the gate
        streak and the counts of each probe). Copies: the filter itself does not move."""
        p = self._params
        ep = np.array(
            [
                self._q2,
                self._r2,
                self._gate2,
                self._s2max,
                p.max_age_s,
                p.max_speed_m_s,
                float(p.gate_reopen_count),
                float(p.min_probes),
            ]
        )
        inplane = np.array(
            [self._inplane_observable(mask) for mask in range(1 << self._n)], dtype=np.bool_
        )
        t = self._t
        es = np.array([*self._w, *self._P, 0.0 if t is None else t, 0.0 if t is None else 1.0])
        return (
            ep,
            self.compiled_probe_rows(),
            inplane,
            es,
            np.array(self._last_ok_t, dtype=np.float64),
            np.array(self._streak, dtype=np.int64),
            np.array(self._counts, dtype=np.int64),
        )

    def compiled_probe_rows(self) -> FloatArray:
        """Per probe: direction, r × d, d · induced, 2/(ρC), zero offset (the part of
        :meth:`compiled_arrays` that calibration changes)."""
        return np.array(
            [
                [*self._d[i], *self._rxd[i], self._dind[i], self._k_default[i], self._offsets[i]]
                for i in range(self._n)
            ],
            dtype=np.float64,
        )

    # --- the filter ---------------------------------------------------------------------------
    def update(
        self,
        t_s: float,
        samples: Sequence[tuple[int, float, float]] = (),
        omega_B_rad_s: Sequence[float] = _ZERO3,
        rho_kg_m3: float | None = None,
    ) -> WindEstimate:
        """Fuse the new samples and return the estimate at ``t_s``.

        Parameters
        ----------
        t_s : float
            Current time (s), same clock as the samples' timestamps. Time never runs backwards
            in the filter: an earlier ``t_s`` does not predict.
        samples : sequence of (probe, t_s, dp_Pa)
            New readings since the last call (:class:`ProbeReading` or plain tuples), raw dp
            (Pa) before zero offsets, in any order. Each is used at its own timestamp; one
            older than the filter's time (out of order) is used at the filter's time.
        omega_B_rad_s : sequence of 3 floats, optional
            Body rate (rad/s, body frame), taken as constant since the previous call: it moves
            the probes (``Ω × r``) and rotates the wind into the body frame.
        rho_kg_m3 : float, optional
            Air density (kg/m³) for this call; ``params.air_density_kg_m3`` when omitted.

        Returns
        -------
        WindEstimate
        """
        ox, oy, oz = float(omega_B_rad_s[0]), float(omega_B_rad_s[1]), float(omega_B_rad_s[2])
        w, P = self._w, self._P
        t_f = self._t
        n_used = n_rej = 0
        if samples:
            par = self._params
            max_age = par.max_age_s
            max_v = par.max_speed_m_s
            q2, r2, gate2, s2max = self._q2, self._r2, self._gate2, self._s2max
            if rho_kg_m3 is None:
                k_dp = self._k_default
            else:
                k_dp = tuple(2.0 / (rho_kg_m3 * pr.coefficient) for pr in self._probes)
            counts = self._counts
            n = self._n
            # Time order, so that each prediction runs forward (a few tuples: cheap).
            ordered = sorted(samples, key=_by_time) if len(samples) > 1 else samples
            for i, t_i, dp in ordered:
                if not 0 <= i < n:
                    counts[5] += 1
                    n_rej += 1
                    continue
                if not (math.isfinite(dp) and math.isfinite(t_i)):
                    counts[2] += 1
                    n_rej += 1
                    continue
                age = t_s - t_i
                if age > max_age or age < -max_age:
                    counts[1] += 1
                    n_rej += 1
                    continue
                x = dp - self._offsets[i]
                v = math.copysign(math.sqrt(abs(x) * k_dp[i]), x)
                if v > max_v or v < -max_v:
                    counts[3] += 1
                    n_rej += 1
                    continue
                # A slightly future timestamp (clock skew within max_age) counts as now.
                t_i = min(t_i, t_s)
                if t_f is None:
                    t_f = t_i
                elif t_i > t_f:
                    w, P = _predict(w, P, ox, oy, oz, t_i - t_f, q2, s2max)
                    t_f = t_i
                # Scalar update with h = −dᵀ: u = P d, S = dᵀ P d + σ², K = −u/S.
                w0, w1, w2 = w
                p00, p01, p02, p11, p12, p22 = P
                dx, dy, dz = self._d[i]
                c = self._rxd[i]
                v_hat = (
                    -(dx * w0 + dy * w1 + dz * w2)
                    + (ox * c[0] + oy * c[1] + oz * c[2])
                    - self._dind[i]
                )
                nu = v - v_hat
                u0 = p00 * dx + p01 * dy + p02 * dz
                u1 = p01 * dx + p11 * dy + p12 * dz
                u2 = p02 * dx + p12 * dy + p22 * dz
                S = dx * u0 + dy * u1 + dz * u2 + r2
                if nu * nu > gate2 * S:
                    counts[4] += 1
                    n_rej += 1
                    streak = self._streak[i] + 1
                    if streak >= par.gate_reopen_count:
                        # Persistent disagreement is more likely a real change (a step in the
                        # wind) than a run of outliers: give this probe's direction back its
                        # prior uncertainty so the gate opens, instead of locking out forever.
                        P = _cap(
                            (
                                p00 + s2max * dx * dx,
                                p01 + s2max * dx * dy,
                                p02 + s2max * dx * dz,
                                p11 + s2max * dy * dy,
                                p12 + s2max * dy * dz,
                                p22 + s2max * dz * dz,
                            ),
                            s2max,
                        )
                        counts[6] += 1
                        streak = 0
                    self._streak[i] = streak
                    continue
                self._streak[i] = 0
                g = nu / S
                w = (w0 - u0 * g, w1 - u1 * g, w2 - u2 * g)
                iS = 1.0 / S
                # P − u uᵀ/S; the clamp guards the diagonal against rounding below zero.
                P = (
                    max(p00 - u0 * u0 * iS, 0.0),
                    p01 - u0 * u1 * iS,
                    p02 - u0 * u2 * iS,
                    max(p11 - u1 * u1 * iS, 0.0),
                    p12 - u1 * u2 * iS,
                    max(p22 - u2 * u2 * iS, 0.0),
                )
                self._last_ok_t[i] = t_i
                counts[0] += 1
                n_used += 1
        if t_f is None:
            t_f = t_s
        elif t_s > t_f:
            w, P = _predict(w, P, ox, oy, oz, t_s - t_f, self._q2, self._s2max)
            t_f = t_s
        self._w, self._P, self._t = w, P, t_f
        return WindEstimate(
            wind_B_m_s=self._w,
            std_B_m_s=(math.sqrt(P[0]), math.sqrt(P[3]), math.sqrt(P[5])),
            n_used=n_used,
            n_rejected=n_rej,
            status=self._status(t_s),
            t_s=t_s,
        )

    def wind_at(self, t_s: float, omega_B_rad_s: Sequence[float] = _ZERO3) -> tuple[Vec3, Status]:
        """The wind and status that ``update(t_s, (), omega_B_rad_s)`` would return, without
        changing the filter: the mean predicted to ``t_s`` (to the bit the update's) and no
        covariance. A real-time tick takes its feed-forward from this before the command, and
        makes the update (the covariance's half of the prediction, the estimate's record)
        after it."""
        w, t_f = self._w, self._t
        if t_f is not None and t_s > t_f:
            E = _rotation(
                float(omega_B_rad_s[0]), float(omega_B_rad_s[1]), float(omega_B_rad_s[2]), t_s - t_f
            )
            if E is not None:
                w0, w1, w2 = w
                w = (
                    E[0] * w0 + E[1] * w1 + E[2] * w2,
                    E[3] * w0 + E[4] * w1 + E[5] * w2,
                    E[6] * w0 + E[7] * w1 + E[8] * w2,
                )
        return w, self._status(t_s)

    def _status(self, t_s: float) -> Status:
        horizon = t_s - self._params.max_age_s
        mask = 0
        n_live = 0
        for i, t_ok in enumerate(self._last_ok_t):
            if t_ok >= horizon:
                mask |= 1 << i
                n_live += 1
        if n_live == 0:
            return "unavailable"
        if n_live < self._params.min_probes:
            return "degraded"
        ok = self._inplane_ok.get(mask)
        if ok is None:
            ok = self._inplane_ok[mask] = self._inplane_observable(mask)
        return "ok" if ok else "degraded"

    def _inplane_observable(self, mask: int) -> bool:
        # Information of the live probes about (w1, w2): Σ p pᵀ, p the in-plane part of d.
        a = b = c = 0.0
        for i, d in enumerate(self._d):
            if mask >> i & 1:
                a += d[0] * d[0]
                b += d[0] * d[1]
                c += d[1] * d[1]
        half_tr = 0.5 * (a + c)
        lam_min = half_tr - math.sqrt(max(0.0, half_tr * half_tr - (a * c - b * b)))
        return lam_min >= _MIN_INPLANE_INFORMATION


def _cap(P: Cov6, s2max: float) -> Cov6:
    """Scale row and column k of P by sqrt(s2max/P_kk) where P_kk > s2max (D P D, still PD)."""
    p00, p01, p02, p11, p12, p22 = P
    if p00 <= s2max and p11 <= s2max and p22 <= s2max:
        return P
    if p00 > s2max:
        s = math.sqrt(s2max / p00)
        p00, p01, p02 = s2max, p01 * s, p02 * s
    if p11 > s2max:
        s = math.sqrt(s2max / p11)
        p11, p01, p12 = s2max, p01 * s, p12 * s
    if p22 > s2max:
        s = math.sqrt(s2max / p22)
        p22, p02, p12 = s2max, p02 * s, p12 * s
    return (p00, p01, p02, p11, p12, p22)


def _rotation(ox: float, oy: float, oz: float, dt: float) -> _Mat9 | None:
    """E = exp(−hat(Ω) dt) row by row, None when the rotation is below rounding (E = I).

    Rodrigues, as in so3.expm, in plain floats (an array costs more than this). The one
    formula of both :func:`_predict` and :meth:`WindEstimator.wind_at`, so that the two give
    the same wind to the bit.
    """
    tx, ty, tz = -ox * dt, -oy * dt, -oz * dt
    th2 = tx * tx + ty * ty + tz * tz
    if not th2 > _MIN_ROTATION_SQ:
        return None
    if th2 < 1e-8:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    bxy, bxz, byz = b * tx * ty, b * tx * tz, b * ty * tz
    return (
        1.0 - b * (ty * ty + tz * tz),
        bxy - a * tz,
        bxz + a * ty,
        bxy + a * tz,
        1.0 - b * (tx * tx + tz * tz),
        byz - a * tx,
        bxz - a * ty,
        byz + a * tx,
        1.0 - b * (tx * tx + ty * ty),
    )


def _predict(
    w: Vec3, P: Cov6, ox: float, oy: float, oz: float, dt: float, q2: float, s2max: float
) -> tuple[Vec3, Cov6]:
    """Propagate (w, P) by dt: w ← E w, P ← E P Eᵀ + q² dt I, E = exp(−hat(Ω) dt), then cap.

    ``P`` is stored as its upper triangle ``(p00, p01, p02, p11, p12, p22)``.
    """
    p00, p01, p02, p11, p12, p22 = P
    E = _rotation(ox, oy, oz, dt)
    if E is not None:
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = E
        w0, w1, w2 = w
        w = (
            e00 * w0 + e01 * w1 + e02 * w2,
            e10 * w0 + e11 * w1 + e12 * w2,
            e20 * w0 + e21 * w1 + e22 * w2,
        )
        # M = E P, then E P Eᵀ = M Eᵀ (upper triangle only: it is symmetric).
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
    # Isotropic noise: E Q Eᵀ = Q, so adding it after the rotation is exact.
    qd = q2 * dt
    return w, _cap((p00 + qd, p01, p02, p11 + qd, p12, p22 + qd), s2max)
