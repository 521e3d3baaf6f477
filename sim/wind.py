"""Wind over the stand: steady wind, repeated 1-cosine gusts, Dryden turbulence and CSV series.

The stand is small next to every length scale of the wind, so the wind is taken as uniform over
it: one air velocity, in the world frame W (z up), in m/s, as a function of time. It is the
velocity *of the air* over the ground (a wind blowing towards +x is ``(v, 0, 0)``).

Four components are configured in the ``[wind]`` section (:class:`WindConfig`) and summed:

``[wind.steady]`` (:class:`SteadyWind`)
    a constant velocity;
``[[wind.gust]]`` (:class:`GustConfig`, any number)
    trains of 1-cosine gusts, v = A/2 (1 - cos(2π τ / d)) along a fixed direction, the shape
    Craig & Paley (DSCC 2017, Fig. 3) use for their repeated edgewise 20 m/s gust;
``[wind.dryden]`` (:class:`DrydenConfig`)
    Dryden turbulence in the MIL-F-8785C form (see :class:`DrydenConfig`);
``[wind.csv]`` (:class:`CsvWindConfig`)
    a measured or scripted time series, interpolated in time.

:func:`build_wind` turns the configuration into a :class:`WindField`, whose
:meth:`WindField.velocity_W` is cheap enough to call every 1 ms step of the simulation. The
turbulence is drawn from a ``numpy.random.Generator`` passed in; the same generator state, the
same configuration and the same ``dt_s`` give bit-identical wind, whatever times are queried
and in whatever order (on one NumPy version; NumPy may change its normal sampler between
versions).
"""

from __future__ import annotations

import array
import bisect
import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Dryden samples are generated in blocks of this many, each block from its own generator (seeded
# from the root seed and the block index). Fixed, so a value at time t never depends on the
# duration hint given to build_wind; changing it changes every turbulence record.
DRYDEN_BLOCK_SAMPLES = 16384

_SQRT3 = math.sqrt(3.0)
_TWO_PI = 2.0 * math.pi


def _unit3(v: tuple[float, ...], name: str) -> tuple[float, float, float]:
    """``v`` scaled to unit length; ValueError("name: ...") unless it is a non-zero 3-vector."""
    if len(v) != 3:
        raise ValueError(f"{name}: must be a 3-vector [x, y, z], got {list(v)}")
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n < 1e-9:
        raise ValueError(f"{name}: must be a non-zero 3-vector, got {list(v)}")
    return (v[0] / n, v[1] / n, v[2] / n)


def _fmt_vec(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{c:.3g}" for c in v) + ")"


# --- configuration --------------------------------------------------------------------------


class WindDataError(ValueError):
    """A wind time series file is missing or malformed; the message names file and line."""


@dataclass(frozen=True, slots=True)
class SteadyWind:
    """A constant wind velocity."""

    velocity_W_m_s: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.0),
        metadata={"unit": "m/s", "doc": "constant wind velocity [x, y, z], world frame (z up)"},
    )

    def __post_init__(self) -> None:
        if len(self.velocity_W_m_s) != 3:
            raise ValueError(
                f"velocity_W_m_s: must have 3 values [x, y, z], got {list(self.velocity_W_m_s)}"
            )


@dataclass(frozen=True, slots=True)
class GustConfig:
    """A train of ``count`` 1-cosine gusts along ``direction_W``.

    Gust n (n = 0 .. count-1) starts at ``start_s + n (duration_s + gap_s)``; inside it the
    speed is v = amplitude/2 · (1 - cos(2π τ / duration)), τ the time since that gust started,
    so it rises from 0 to ``amplitude_m_s`` at mid-gust and back to 0. Zero between gusts,
    before the first and after the last.
    """

    amplitude_m_s: float = field(
        metadata={"unit": "m/s", "doc": "peak gust speed (reached at mid-gust)", "ge": 0.0}
    )
    duration_s: float = field(
        metadata={"unit": "s", "doc": "length of one gust, 0 to peak to 0", "gt": 0.0}
    )
    gap_s: float = field(
        default=0.0,
        metadata={"unit": "s", "doc": "still time from the end of a gust to the next", "ge": 0.0},
    )
    count: int = field(default=1, metadata={"unit": "", "doc": "number of gusts", "ge": 1})
    start_s: float = field(
        default=0.0, metadata={"unit": "s", "doc": "start time of the first gust", "ge": 0.0}
    )
    direction_W: tuple[float, ...] = field(
        default=(1.0, 0.0, 0.0),
        metadata={"unit": "", "doc": "direction the gust blows, world frame (normalised on load)"},
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction_W", _unit3(self.direction_W, "direction_W"))

    @property
    def period_s(self) -> float:
        """Time from the start of one gust to the start of the next [s]."""
        return self.duration_s + self.gap_s

    @property
    def end_s(self) -> float:
        """Time the last gust ends [s]."""
        return self.start_s + (self.count - 1) * self.period_s + self.duration_s


@dataclass(frozen=True, slots=True)
class DrydenConfig:
    """Dryden turbulence, MIL-F-8785C form, frozen turbulence convected at ``mean_wind_m_s``.

    With V = ``mean_wind_m_s`` turning spatial into temporal frequency (Taylor's frozen-field
    hypothesis), the shaping filters of MIL-F-8785C (1980), §3.7 are, for unit white noise::

        H_u(s) = σ_u sqrt(2 L_u / (π V)) · 1 / (1 + (L_u/V) s)
        H_v(s) = σ_v sqrt(L_v / (π V))   · (1 + √3 (L_v/V) s) / (1 + (L_v/V) s)²
        H_w(s) = σ_w sqrt(L_w / (π V))   · (1 + √3 (L_w/V) s) / (1 + (L_w/V) s)²

    MIL-HDBK-1797 writes the lateral and vertical filters with 2 L_v, 2 L_w in place of L_v, L_w
    (and halves its low-altitude L_v, L_w to match). To enter MIL-HDBK-1797 scale lengths here,
    double ``L_v_m`` and ``L_w_m``; ``L_u_m`` is the same in both.

    The component u is along the mean flow ``direction_W``, v is horizontal and to its left
    (z × u), w completes the right-handed set (up when the flow is horizontal). Only the
    turbulence is produced: put the mean wind itself in ``[wind.steady]`` if it should blow.

    Defaults: the MIL-F-8785C low-altitude model at its lowest height, h = 10 ft (3.05 m), light
    turbulence (W20 = 15 kt): σ_w = 0.1 W20 = 0.77 m/s, σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4
    = 1.5 m/s, L_w = h = 3.05 m, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 = 23 m (h in ft).
    """

    enabled: bool = field(default=False, metadata={"unit": "", "doc": "add Dryden turbulence"})
    mean_wind_m_s: float = field(
        default=5.0,
        metadata={
            "unit": "m/s",
            "doc": "reference speed V convecting the frozen turbulence (> 0 when enabled)",
            "ge": 0.0,
        },
    )
    sigma_u_m_s: float = field(
        default=1.5, metadata={"unit": "m/s", "doc": "intensity along the mean flow", "ge": 0.0}
    )
    sigma_v_m_s: float = field(
        default=1.5, metadata={"unit": "m/s", "doc": "intensity, lateral horizontal", "ge": 0.0}
    )
    sigma_w_m_s: float = field(
        default=0.77, metadata={"unit": "m/s", "doc": "intensity, vertical", "ge": 0.0}
    )
    L_u_m: float = field(
        default=23.0, metadata={"unit": "m", "doc": "scale length of u (MIL-F-8785C)", "gt": 0.0}
    )
    L_v_m: float = field(
        default=23.0, metadata={"unit": "m", "doc": "scale length of v (MIL-F-8785C)", "gt": 0.0}
    )
    L_w_m: float = field(
        default=3.05, metadata={"unit": "m", "doc": "scale length of w (MIL-F-8785C)", "gt": 0.0}
    )
    direction_W: tuple[float, ...] = field(
        default=(1.0, 0.0, 0.0),
        metadata={"unit": "", "doc": "mean-flow direction, world frame (normalised on load)"},
    )

    def __post_init__(self) -> None:
        if self.enabled and self.mean_wind_m_s <= 0.0:
            raise ValueError(f"mean_wind_m_s: must be > 0 when enabled, got {self.mean_wind_m_s:g}")
        d = _unit3(self.direction_W, "direction_W")
        if math.hypot(d[0], d[1]) < 1e-6:
            raise ValueError(
                "direction_W: must have a horizontal component (the lateral axis v is "
                f"horizontal), got {list(self.direction_W)}"
            )
        object.__setattr__(self, "direction_W", d)

    def axes_W(self) -> tuple[tuple[float, float, float], ...]:
        """Unit vectors (e_u, e_v, e_w) of the turbulence components, world frame."""
        ux, uy, uz = self.direction_W
        h = math.hypot(ux, uy)
        ev = (-uy / h, ux / h, 0.0)  # z × e_u, normalised: horizontal, left of the flow
        ew = (uy * ev[2] - uz * ev[1], uz * ev[0] - ux * ev[2], ux * ev[1] - uy * ev[0])
        return ((ux, uy, uz), ev, ew)


INTERPOLATIONS = ("linear", "hold")


@dataclass(frozen=True, slots=True)
class CsvWindConfig:
    """A wind time series from a CSV file with a header row.

    Rows are (time, vx, vy, vz) in seconds and m/s, world frame, times strictly increasing;
    other columns are ignored, as are blank lines and lines starting with ``#``. Between rows
    the velocity is interpolated (``linear``) or held at the earlier row (``hold``). Before the
    first row it is the first row's; after the last, the last row's, or with ``repeat`` the
    record replays with period (last time - first time). A relative ``path`` is resolved against
    the ``base_dir`` given to :func:`build_wind` (the directory of the TOML file), else the
    working directory.
    """

    path: str = field(metadata={"unit": "", "doc": "CSV file with a header row"})
    time_column: str = field(
        default="t_s", metadata={"unit": "", "doc": "name of the time column (values in s)"}
    )
    columns: tuple[str, str, str] = field(
        default=("vx_W_m_s", "vy_W_m_s", "vz_W_m_s"),
        metadata={"unit": "m/s", "doc": "columns of the world-frame velocity x, y, z"},
    )
    interpolation: str = field(
        default="linear",
        metadata={"unit": "", "doc": "between rows: linear | hold", "choices": INTERPOLATIONS},
    )
    repeat: bool = field(
        default=False,
        metadata={"unit": "", "doc": "replay the record after its end (else hold the last row)"},
    )

    def __post_init__(self) -> None:
        if not self.path.strip():
            raise ValueError("path: must name a CSV file, got ''")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"interpolation: must be one of {', '.join(INTERPOLATIONS)}; "
                f"got {self.interpolation!r}"
            )
        names = (self.time_column, *self.columns)
        if len(set(names)) != len(names):
            raise ValueError(f"columns: time and velocity columns must differ, got {list(names)}")


@dataclass(frozen=True, slots=True)
class WindConfig:
    """The ``[wind]`` section: the sum of a steady wind, gust trains, turbulence and a series."""

    steady: SteadyWind = field(
        default_factory=SteadyWind, metadata={"unit": "", "doc": "constant wind"}
    )
    gust: tuple[GustConfig, ...] = field(
        default=(), metadata={"unit": "", "doc": "1-cosine gust trains ([[wind.gust]])"}
    )
    dryden: DrydenConfig = field(
        default_factory=DrydenConfig, metadata={"unit": "", "doc": "Dryden turbulence"}
    )
    csv: CsvWindConfig | None = field(
        default=None, metadata={"unit": "", "doc": "wind time series from a CSV file"}
    )


# --- Dryden: exact discretisation -------------------------------------------------------------


def _exp2_moments(H: float) -> tuple[float, float, float]:
    """I_n = ∫_0^H s^n e^{-2s} ds for n = 0, 1, 2, accurate to rounding for every H > 0.

    The closed forms subtract nearly equal numbers when H is small (H = dt/T is ~1e-4 at
    1 ms), so below 0.5 the power series is summed instead.
    """
    if H < 0.5:
        out = []
        for n in (0, 1, 2):
            total, coef, k = 0.0, 1.0, 0  # coef = (-2)^k / k!
            while True:
                term = coef * H ** (n + k + 1) / (n + k + 1)
                total += term
                if abs(term) <= 1e-18 * abs(total) or k > 60:
                    break
                k += 1
                coef *= -2.0 / k
            out.append(total)
        return out[0], out[1], out[2]
    e = math.exp(-2.0 * H)
    return (
        0.5 * (1.0 - e),
        0.25 * (1.0 - e * (1.0 + 2.0 * H)),
        0.25 * (1.0 - e * (1.0 + 2.0 * H * (1.0 + H))),
    )


@dataclass(frozen=True, slots=True)
class _SecondOrderStep:
    """Exact one-step map of the states of (1 + √3 T s)/(1 + T s)², driven by unit white noise.

    Realisation: x1' = (η - x1)/T, x2' = (x1 - x2)/T, y ∝ √3 x1 + (1 - √3) x2; states scaled by
    sqrt(T) so they do not depend on T. Over a step h, with H = h/T and a = e^{-H}:
    x[k+1] = a [[1, 0], [H, 1]] x[k] + w[k], w ~ N(0, Q), Q = [[I0, I1], [I1, I2]] (H).
    """

    a: float
    c: float  # H·a, the x1 -> x2 coupling of the step
    l11: float  # Cholesky factor of Q
    l21: float
    l22: float

    @classmethod
    def for_step(cls, H: float) -> _SecondOrderStep:
        I0, I1, I2 = _exp2_moments(H)
        l11 = math.sqrt(I0)
        l21 = I1 / l11
        l22 = math.sqrt(max(I2 - l21 * l21, 0.0))
        a = math.exp(-H)
        return cls(a=a, c=H * a, l11=l11, l21=l21, l22=l22)


# Stationary covariance of the scaled states: P = ∫_0^∞ e^{-2s} [[1, s], [s, s²]] ds.
_P_STATIONARY = ((0.5, 0.25), (0.25, 0.25))
_P_CHOL = (math.sqrt(0.5), 0.25 / math.sqrt(0.5), math.sqrt(0.25 - 0.125))


def _ar1(a: float, drive: FloatArray, x0: float) -> FloatArray:
    """x[1..n] of x[k+1] = a x[k] + drive[k], from x[0] = x0 (vectorised by lfilter)."""
    # Imported here: scipy.signal takes 1.4 s to import, and only Dryden turbulence needs it,
    # while every command that reads a configuration imports this module.
    from scipy.signal import lfilter

    y, _ = lfilter([1.0], [1.0, -a], drive, zi=[a * x0])
    return np.asarray(y, dtype=np.float64)


class _DrydenSeries:
    """Dryden velocity on the grid t = k·dt, world frame, interleaved [x0, y0, z0, x1, ...].

    Samples are produced in blocks of :data:`DRYDEN_BLOCK_SAMPLES`; block k draws its noise from
    ``Generator(PCG64(SeedSequence(root, spawn_key=(k,))))`` and continues the filter states
    where block k-1 ended, so the record is one continuous stationary process however far it is
    extended, and extending it never changes samples already made. The filters start in their
    stationary distribution (no start-up transient).
    """

    # ``buf``, ``n`` and ``inv_dt`` are read directly by WindField.velocity_W: plain slots, no
    # properties, because every attribute access counts at one call per millisecond.
    __slots__ = (
        "_a_u",
        "_axes",
        "_cfg",
        "_q_u",
        "_root",
        "_state",
        "_step_v",
        "_step_w",
        "buf",
        "dt_s",
        "inv_dt",
        "n",
    )

    def __init__(self, cfg: DrydenConfig, root_entropy: list[int], dt_s: float) -> None:
        self._cfg = cfg
        self._root = root_entropy
        self.dt_s = dt_s
        self.inv_dt = 1.0 / dt_s
        V = cfg.mean_wind_m_s
        H_u = dt_s * V / cfg.L_u_m
        self._a_u = math.exp(-H_u)
        self._q_u = math.sqrt(-math.expm1(-2.0 * H_u))  # sqrt(1 - a²), unit-variance AR(1)
        self._step_v = _SecondOrderStep.for_step(dt_s * V / cfg.L_v_m)
        self._step_w = _SecondOrderStep.for_step(dt_s * V / cfg.L_w_m)
        self._axes = cfg.axes_W()  # e_u, e_v, e_w
        self.buf: array.array[float] = array.array("d")  # interleaved x, y, z per sample
        self.n = 0  # samples generated
        self._state: tuple[float, ...] = ()  # (u, v1, v2, w1, w2) after the last sample

    def ensure(self, n_samples: int) -> None:
        """Generate blocks until at least ``n_samples`` samples exist."""
        while self.n < n_samples:
            self._add_block()

    def _add_block(self) -> None:
        k = self.n // DRYDEN_BLOCK_SAMPLES
        rng = np.random.Generator(
            np.random.PCG64(np.random.SeedSequence(self._root, spawn_key=(k,)))
        )
        if k == 0:
            z = rng.standard_normal(5)
            p11, p21, p22 = _P_CHOL
            self._state = (
                float(z[0]),
                p11 * float(z[1]),
                p21 * float(z[1]) + p22 * float(z[2]),
                p11 * float(z[3]),
                p21 * float(z[3]) + p22 * float(z[4]),
            )
        noise = rng.standard_normal((5, DRYDEN_BLOCK_SAMPLES))
        u0, v1, v2, w1, w2 = self._state
        cfg = self._cfg
        xu = _ar1(self._a_u, self._q_u * noise[0], u0)
        yv, v1n, v2n = self._second_order(self._step_v, noise[1], noise[2], v1, v2)
        yw, w1n, w2n = self._second_order(self._step_w, noise[3], noise[4], w1, w2)
        self._state = (float(xu[-1]), v1n, v2n, w1n, w2n)
        u, v, w = cfg.sigma_u_m_s * xu, cfg.sigma_v_m_s * yv, cfg.sigma_w_m_s * yw
        eu, ev, ew = self._axes
        # Element-wise rather than a matrix product: BLAS kernels may round differently with
        # alignment or thread count, and the record must be bit-reproducible.
        xyz = np.empty((DRYDEN_BLOCK_SAMPLES, 3), dtype=np.float64)
        for c in range(3):
            xyz[:, c] = u * eu[c] + v * ev[c] + w * ew[c]
        self.buf.frombytes(xyz.tobytes())
        self.n += DRYDEN_BLOCK_SAMPLES

    @staticmethod
    def _second_order(
        st: _SecondOrderStep, n1: FloatArray, n2: FloatArray, x1_0: float, x2_0: float
    ) -> tuple[FloatArray, float, float]:
        """Unit-variance output of the v/w filter over one block, and the final states."""
        x1 = _ar1(st.a, st.l11 * n1, x1_0)
        x1_prev = np.concatenate(([x1_0], x1[:-1]))
        x2 = _ar1(st.a, st.c * x1_prev + st.l21 * n1 + st.l22 * n2, x2_0)
        return _SQRT3 * x1 + (1.0 - _SQRT3) * x2, float(x1[-1]), float(x2[-1])

    def values(self, t: FloatArray) -> FloatArray:
        """Linearly interpolated samples at times ``t`` (>= 0), shape (n, 3)."""
        f = t * self.inv_dt
        i = np.floor(f).astype(np.intp)
        if i.size:
            self.ensure(int(i.max()) + 2)
        a = (f - i)[:, None]
        # A view of the growing buffer: taken after ensure() and dropped on return, because
        # array.array cannot grow while a buffer export is alive.
        grid = np.frombuffer(self.buf, dtype=np.float64).reshape(-1, 3)
        v0 = grid[i]
        v1 = grid[i + 1]
        out: FloatArray = v0 + a * (v1 - v0)
        del grid
        return out

    def describe(self) -> str:
        c = self._cfg
        return (
            f"Dryden (MIL-F-8785C) σ_uvw {_fmt_vec((c.sigma_u_m_s, c.sigma_v_m_s, c.sigma_w_m_s))}"
            f" m/s, L_uvw {_fmt_vec((c.L_u_m, c.L_v_m, c.L_w_m))} m, V {c.mean_wind_m_s:g} m/s"
            f" along {_fmt_vec(c.direction_W)}, grid {self.dt_s * 1e3:g} ms"
        )


# --- CSV series -----------------------------------------------------------------------------


class _CsvSeries:
    """A CSV record as Python lists, for bisect lookups without NumPy per call."""

    __slots__ = ("_cfg", "_label", "hold", "period", "repeat", "t", "t0", "t_end", "x", "y", "z")

    def __init__(self, cfg: CsvWindConfig, path: Path) -> None:
        self._cfg = cfg
        self._label = str(path)
        self.t, (self.x, self.y, self.z) = _read_csv(cfg, path)
        self.t0, self.t_end = self.t[0], self.t[-1]
        self.period = self.t_end - self.t0
        self.repeat = cfg.repeat and self.period > 0.0
        self.hold = cfg.interpolation == "hold"

    def value(self, t_s: float) -> tuple[float, float, float]:
        t = self.t
        if t_s <= self.t0:
            return (self.x[0], self.y[0], self.z[0])
        if t_s >= self.t_end:
            if not self.repeat:
                return (self.x[-1], self.y[-1], self.z[-1])
            t_s = self.t0 + (t_s - self.t0) % self.period
        i = bisect.bisect_right(t, t_s) - 1  # t[i] <= t_s < t[i+1]
        if self.hold:
            return (self.x[i], self.y[i], self.z[i])
        f = (t_s - t[i]) / (t[i + 1] - t[i])
        x, y, z = self.x, self.y, self.z
        return (
            x[i] + f * (x[i + 1] - x[i]),
            y[i] + f * (y[i + 1] - y[i]),
            z[i] + f * (z[i + 1] - z[i]),
        )

    def values(self, ts: FloatArray) -> FloatArray:
        """The same as :meth:`value` at many times, shape (n, 3)."""
        t = np.asarray(self.t)
        v = np.column_stack([self.x, self.y, self.z])
        s = ts.copy()
        if self.repeat:
            late = s >= self.t_end
            s[late] = self.t0 + np.mod(s[late] - self.t0, self.period)
        s = np.clip(s, self.t0, self.t_end)
        i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 1)
        if self.hold or len(t) == 1:
            return np.asarray(v[i], dtype=np.float64)
        j = np.minimum(i + 1, len(t) - 1)
        span = np.where(j > i, t[j] - t[i], 1.0)
        f = ((s - t[i]) / span)[:, None]
        out: FloatArray = v[i] + f * (v[j] - v[i])
        return out

    def describe(self) -> str:
        after = "repeated" if self.repeat else "held"
        return (
            f"CSV {self._label!r} ({len(self.t)} rows, {self.t0:g}-{self.t_end:g} s, "
            f"{self._cfg.interpolation}, {after} after the end)"
        )


def _read_csv(cfg: CsvWindConfig, path: Path) -> tuple[list[float], tuple[list[float], ...]]:
    """Parse and check the CSV; WindDataError("wind CSV 'path' line N: problem") when bad."""
    where = f"wind CSV {str(path)!r}"
    try:
        fh = path.open(newline="", encoding="utf-8")
    except FileNotFoundError as err:
        raise WindDataError(f"{where}: file not found") from err
    except OSError as err:
        raise WindDataError(f"{where}: cannot be read: {err.strerror or err}") from err
    names = (cfg.time_column, *cfg.columns)
    times: list[float] = []
    cols: tuple[list[float], ...] = ([], [], [])
    with fh:
        reader = csv.reader(fh)
        index: list[int] | None = None
        prev_line = 0
        try:
            for row in reader:
                line = reader.line_num
                if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                    continue
                if index is None:
                    header = [h.strip() for h in row]
                    index = []
                    for name in names:
                        hits = [k for k, h in enumerate(header) if h == name]
                        if not hits:
                            raise WindDataError(
                                f"{where} line {line}: missing column {name!r}; "
                                f"the header has: {', '.join(header)}"
                            )
                        if len(hits) > 1:
                            raise WindDataError(f"{where} line {line}: column {name!r} repeats")
                        index.append(hits[0])
                    continue
                if len(row) <= max(index):
                    raise WindDataError(
                        f"{where} line {line}: {len(row)} fields, the header has {len(header)}"
                    )
                vals = []
                for name, k in zip(names, index, strict=True):
                    cell = row[k].strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        raise WindDataError(
                            f"{where} line {line}: column {name!r}: not a number: {cell!r}"
                        ) from None
                    if not math.isfinite(v):
                        raise WindDataError(
                            f"{where} line {line}: column {name!r}: must be finite, got {cell!r}"
                        )
                    vals.append(v)
                if times and vals[0] <= times[-1]:
                    raise WindDataError(
                        f"{where} line {line}: time {vals[0]:g} s is not after "
                        f"{times[-1]:g} s (line {prev_line}); times must strictly increase"
                    )
                times.append(vals[0])
                for c, v in zip(cols, vals[1:], strict=True):
                    c.append(v)
                prev_line = line
        except csv.Error as err:
            raise WindDataError(f"{where} line {reader.line_num}: {err}") from err
        except UnicodeDecodeError as err:
            raise WindDataError(f"{where}: not UTF-8 text ({err.reason})") from err
    if index is None:
        raise WindDataError(f"{where}: empty (no header row)")
    if not times:
        raise WindDataError(f"{where}: no data rows after the header")
    return times, cols


# --- the wind field -------------------------------------------------------------------------


class WindField:
    """Wind velocity over the stand as a function of time; build it with :func:`build_wind`.

    :meth:`velocity_W` is the per-step call (pure ``math`` and list indexing, no NumPy);
    :meth:`velocity_W_array` evaluates many times at once for reports and agrees with it to
    rounding (about 1e-15 relative). Not thread-safe: the first query past the generated
    turbulence record extends it.
    """

    __slots__ = ("_csv", "_dryden", "_gusts", "_steady", "config")

    def __init__(
        self,
        config: WindConfig,
        dryden: _DrydenSeries | None,
        csv_series: _CsvSeries | None,
    ) -> None:
        self.config = config
        s = config.steady.velocity_W_m_s
        self._steady = (float(s[0]), float(s[1]), float(s[2]))
        # Per gust train: (start, duration, period, end of train, A/2, 2π/duration, direction).
        self._gusts = tuple(
            (
                g.start_s,
                g.duration_s,
                g.period_s,
                (g.count - 1) * g.period_s + g.duration_s,
                0.5 * g.amplitude_m_s,
                _TWO_PI / g.duration_s,
                *g.direction_W,
            )
            for g in config.gust
            if g.amplitude_m_s > 0.0
        )
        self._dryden = dryden
        self._csv = csv_series

    @property
    def dt_s(self) -> float | None:
        """Grid step of the turbulence record [s]; None without turbulence."""
        return None if self._dryden is None else self._dryden.dt_s

    def velocity_W(self, t_s: float) -> tuple[float, float, float]:
        """Wind velocity at time ``t_s`` [s, >= 0]: (x, y, z) in m/s, world frame W (z up).

        Raises
        ------
        ValueError
            If ``t_s`` is negative, NaN or infinite.
        """
        if not 0.0 <= t_s < math.inf:
            raise ValueError(f"t_s: must be finite and >= 0, got {t_s!r}")
        x, y, z = self._steady
        for t0, dur, period, end, half, w, dx, dy, dz in self._gusts:
            r = t_s - t0
            if 0.0 <= r < end:
                tau = r - math.floor(r / period) * period
                if tau < dur:
                    s = half * (1.0 - math.cos(w * tau))
                    x += s * dx
                    y += s * dy
                    z += s * dz
        d = self._dryden
        if d is not None:
            f = t_s * d.inv_dt
            i = int(f)
            if i + 1 >= d.n:
                d.ensure(i + 2)
            a = f - i
            b = d.buf
            j = 3 * i
            x0, y0, z0, x1, y1, z1 = b[j], b[j + 1], b[j + 2], b[j + 3], b[j + 4], b[j + 5]
            x += x0 + a * (x1 - x0)
            y += y0 + a * (y1 - y0)
            z += z0 + a * (z1 - z0)
        c = self._csv
        if c is not None:
            cx, cy, cz = c.value(t_s)
            x += cx
            y += cy
            z += cz
        return (x, y, z)

    def velocity_W_array(self, t_s: ArrayLike) -> FloatArray:
        """Wind velocity at many times [s, >= 0], shape (n, 3), m/s, world frame W.

        Raises
        ------
        ValueError
            If any time is negative, NaN or infinite.
        """
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if t.size and not (np.all(np.isfinite(t)) and t.min() >= 0.0):
            raise ValueError("t_s: every time must be finite and >= 0")
        out = np.tile(np.array(self._steady, dtype=np.float64), (t.size, 1))
        for t0, dur, period, end, half, w, dx, dy, dz in self._gusts:
            r = t - t0
            tau = r - np.floor(r / period) * period
            s = np.where((r >= 0.0) & (r < end) & (tau < dur), half * (1.0 - np.cos(w * tau)), 0.0)
            out += s[:, None] * np.array([dx, dy, dz])
        if self._dryden is not None:
            out += self._dryden.values(t)
        if self._csv is not None:
            out += self._csv.values(t)
        return out

    def describe(self) -> str:
        """A one-line human summary of the components, e.g. for logs and ``rig sim``."""
        parts: list[str] = []
        if any(self._steady):
            parts.append(f"steady {_fmt_vec(self._steady)} m/s")
        for g in self.config.gust:
            if g.amplitude_m_s > 0.0:
                parts.append(
                    f"{g.count} × {g.amplitude_m_s:g} m/s 1-cosine gust{'s' if g.count > 1 else ''}"
                    f" of {g.duration_s:g} s, gap {g.gap_s:g} s, from {g.start_s:g} s"
                    f" along {_fmt_vec(g.direction_W)}"
                )
        if self._dryden is not None:
            parts.append(self._dryden.describe())
        if self._csv is not None:
            parts.append(self._csv.describe())
        return "wind: " + ("; ".join(parts) if parts else "none (still air)")


def build_wind(
    cfg: WindConfig,
    rng: np.random.Generator,
    duration_s: float,
    dt_s: float = 1e-3,
    *,
    base_dir: str | os.PathLike[str] | None = None,
) -> WindField:
    """Build the runtime wind field of ``cfg``.

    Parameters
    ----------
    cfg
        The ``[wind]`` section.
    rng
        Source of the turbulence. Exactly one 128-bit root seed is drawn from it, whether or not
        turbulence is enabled, so other users of the same generator see the same stream either
        way.
    duration_s
        Expected length of the run [s]: the turbulence record is generated up front to cover it,
        so no step of the run pays for generation. Querying later times extends the record with
        the same values it would have had (the hint never changes the wind).
    dt_s
        Grid step of the turbulence record [s]; velocities between grid points are interpolated
        linearly. Part of the definition of the record: another ``dt_s`` gives another record.
    base_dir
        Directory a relative ``cfg.csv.path`` is resolved against (default: working directory).

    Raises
    ------
    ValueError
        For a negative or non-finite ``duration_s`` or a non-positive ``dt_s``.
    WindDataError
        If the CSV file is missing or malformed (the message names the file and line).
    """
    if not (0.0 <= duration_s < math.inf):
        raise ValueError(f"duration_s: must be finite and >= 0, got {duration_s!r}")
    if not (0.0 < dt_s < math.inf):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
    root = [int(v) for v in rng.integers(0, 2**32, size=4, dtype=np.uint64)]
    dryden = None
    if cfg.dryden.enabled:
        dryden = _DrydenSeries(cfg.dryden, root, dt_s)
        dryden.ensure(math.ceil(duration_s / dt_s) + 2)
    csv_series = None
    if cfg.csv is not None:
        p = Path(cfg.csv.path).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        csv_series = _CsvSeries(cfg.csv, p)
    return WindField(cfg, dryden, csv_series)


__all__ = [
    "DRYDEN_BLOCK_SAMPLES",
    "CsvWindConfig",
    "DrydenConfig",
    "GustConfig",
    "SteadyWind",
    "WindConfig",
    "WindField",
    "build_wind",
]
