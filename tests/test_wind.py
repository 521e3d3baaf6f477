from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.linalg import expm
from scipy.signal import welch

from drivers.errors import ConfigError
from rig import schema
from sim import wind as wind_mod
from sim.wind import (
    DRYDEN_BLOCK_SAMPLES,
    CsvWindConfig,
    DrydenConfig,
    GustConfig,
    SteadyWind,
    WindConfig,
    WindDataError,
    WindField,
    build_wind,
)

PAPER_TOML = """
[wind.steady]
velocity_W_m_s = [0.0, 0.0, 0.0]
[[wind.gust]]
amplitude_m_s = 20.0
duration_s = 1.0
gap_s = 1.0
count = 5
start_s = 0.5
direction_W = [1.0, 0.0, 0.0]
"""


def _field(
    cfg: WindConfig, seed: int = 0, duration_s: float = 10.0, dt_s: float = 1e-3
) -> WindField:
    return build_wind(cfg, np.random.default_rng(seed), duration_s, dt_s)


def _gust_only(**kw: Any) -> WindField:
    """The paper's train (Fig. 3 as configured in the example TOML), with overrides."""
    base: dict[str, Any] = {
        "amplitude_m_s": 20.0,
        "duration_s": 1.0,
        "gap_s": 1.0,
        "count": 5,
        "start_s": 0.5,
    }
    return _field(WindConfig(gust=(GustConfig(**{**base, **kw}),)))


# --- configuration -----------------------------------------------------------------------------


def test_toml_section_loads_through_the_schema() -> None:
    text = (
        PAPER_TOML
        + """
[[wind.gust]]
amplitude_m_s = 3.0
duration_s = 0.5
direction_W = [0.0, 2.0, 0.0]
[wind.dryden]
enabled = true
mean_wind_m_s = 8.0
[wind.csv]
path = "gusts.csv"
interpolation = "hold"
"""
    )
    cfg = schema.load(WindConfig, tomllib.loads(text)["wind"], "wind")
    assert isinstance(cfg.gust, tuple) and len(cfg.gust) == 2
    assert all(isinstance(g, GustConfig) for g in cfg.gust)
    assert cfg.gust[0] == GustConfig(20.0, 1.0, 1.0, 5, 0.5, (1.0, 0.0, 0.0))
    assert cfg.gust[1].direction_W == (0.0, 1.0, 0.0)  # normalised on load
    assert cfg.gust[1].count == 1 and cfg.gust[1].gap_s == 0.0
    assert cfg.dryden.enabled and cfg.dryden.mean_wind_m_s == 8.0
    assert cfg.csv == CsvWindConfig(path="gusts.csv", interpolation="hold")
    # Without the optional tables: the defaults, no CSV.
    assert schema.load(WindConfig, {}, "wind") == WindConfig()
    assert WindConfig().csv is None


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"steady": {"velocity_W_m_s": [1, 2]}}, "wind.steady.velocity_W_m_s: must have 3 values"),
        ({"gust": [{"amplitude_m_s": 1.0}]}, "wind.gust[0].duration_s: missing"),
        (
            {"gust": [{"amplitude_m_s": 1.0, "duration_s": 0.0}]},
            "wind.gust[0].duration_s: must be > 0",
        ),
        (
            {"gust": [{"amplitude_m_s": 1.0, "duration_s": 1.0, "count": 0}]},
            "wind.gust[0].count: must be >= 1",
        ),
        (
            {"gust": [{"amplitude_m_s": 1.0, "duration_s": 1.0, "start_s": -1.0}]},
            "wind.gust[0].start_s: must be >= 0",
        ),
        (
            {"gust": [{"amplitude_m_s": 1.0, "duration_s": 1.0, "direction_W": [0, 0, 0]}]},
            "wind.gust[0].direction_W: must be a non-zero 3-vector",
        ),
        (
            {"gust": [{"amplitude_m_s": 1.0, "duration_s": 1.0, "dir": [1, 0, 0]}]},
            "wind.gust[0].dir: unknown key",
        ),
        (
            {"dryden": {"enabled": True, "mean_wind_m_s": 0.0}},
            "wind.dryden.mean_wind_m_s: must be > 0 when enabled",
        ),
        (
            {"dryden": {"direction_W": [0, 0, 1]}},
            "wind.dryden.direction_W: must have a horizontal component",
        ),
        ({"dryden": {"L_u_m": 0.0}}, "wind.dryden.L_u_m: must be > 0"),
        ({"dryden": {"sigma_w_m_s": -1.0}}, "wind.dryden.sigma_w_m_s: must be >= 0"),
        ({"csv": {"path": "a.csv", "columns": ["a", "b"]}}, "wind.csv.columns: must have 3 values"),
        (
            {"csv": {"path": "a.csv", "columns": ["t_s", "b", "c"]}},
            "wind.csv.columns: time and velocity columns must differ",
        ),
        (
            {"csv": {"path": "a.csv", "interpolation": "cubic"}},
            "wind.csv.interpolation: must be one of linear, hold",
        ),
        ({"csv": {"path": ""}}, "wind.csv.path: must name a CSV file"),
        ({"csv": {}}, "wind.csv.path: missing"),
    ],
)
def test_bad_wind_config_names_the_key(doc: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        schema.load(WindConfig, doc, "wind")
    assert str(err.value).startswith(message), str(err.value)


def test_still_air_by_default() -> None:
    w = _field(WindConfig())
    assert w.velocity_W(0.0) == (0.0, 0.0, 0.0)
    assert w.velocity_W(1e6) == (0.0, 0.0, 0.0)
    assert w.describe() == "wind: none (still air)"
    assert w.dt_s is None


def test_steady_wind() -> None:
    w = _field(WindConfig(steady=SteadyWind((1.0, -2.0, 0.5))))
    assert w.velocity_W(0.0) == (1.0, -2.0, 0.5)
    assert w.velocity_W(123.4) == (1.0, -2.0, 0.5)
    np.testing.assert_array_equal(w.velocity_W_array([0.0, 5.0]), [[1.0, -2.0, 0.5]] * 2)


# --- gusts ---------------------------------------------------------------------------------------


def test_gust_train_of_the_paper() -> None:
    w = _gust_only()
    starts = [0.5 + 2.0 * n for n in range(5)]
    for s in starts:
        peak = w.velocity_W(s + 0.5)
        assert peak[0] == pytest.approx(20.0, abs=1e-12)  # peak at mid-gust equals the amplitude
        assert peak[1] == 0.0 and peak[2] == 0.0
        assert w.velocity_W(s + 0.25)[0] == pytest.approx(10.0, abs=1e-12)  # half way up: A/2
        assert w.velocity_W(s)[0] == pytest.approx(0.0, abs=1e-12)  # starts from rest
        assert w.velocity_W(s + 0.999999)[0] < 1e-8  # and returns to it
        for gap in (s + 1.0, s + 1.3, s + 1.99):
            assert w.velocity_W(gap) == (0.0, 0.0, 0.0)  # still between gusts
    assert w.velocity_W(0.0) == w.velocity_W(0.49) == (0.0, 0.0, 0.0)  # before the first
    assert w.velocity_W(10.5 + 0.5) == (
        0.0,
        0.0,
        0.0,
    )  # a sixth gust would peak here: count respected
    assert w.velocity_W(1e4) == (0.0, 0.0, 0.0)
    # Exactly five peaks in a sampled record.
    vx = w.velocity_W_array(np.arange(0.0, 20.0, 1e-3))[:, 0]
    peaks = np.flatnonzero((vx[1:-1] > vx[:-2]) & (vx[1:-1] >= vx[2:]) & (vx[1:-1] > 1.0))
    assert len(peaks) == 5
    assert vx.max() == pytest.approx(20.0, abs=1e-9)


def test_gust_direction_is_normalised_and_followed() -> None:
    w = _gust_only(direction_W=(3.0, 0.0, -4.0), count=1, start_s=0.0)
    x, y, z = w.velocity_W(0.5)
    assert (x, y, z) == pytest.approx((12.0, 0.0, -16.0), abs=1e-12)
    assert math.hypot(x, y, z) == pytest.approx(20.0, abs=1e-12)


def test_back_to_back_gusts_without_gap() -> None:
    w = _gust_only(gap_s=0.0, count=3, start_s=0.0, duration_s=2.0)
    for k in range(3):
        assert w.velocity_W(2.0 * k + 1.0)[0] == pytest.approx(20.0, abs=1e-12)
        assert w.velocity_W(2.0 * k)[0] == pytest.approx(0.0, abs=1e-9)
    assert w.velocity_W(7.0) == (0.0, 0.0, 0.0)


@given(
    t=st.floats(0.0, 50.0),
    amp=st.floats(0.1, 40.0),
    dur=st.floats(0.05, 5.0),
    gap=st.floats(0.0, 3.0),
    count=st.integers(1, 6),
    start=st.floats(0.0, 5.0),
)
def test_gust_closed_form(
    t: float, amp: float, dur: float, gap: float, count: int, start: float
) -> None:
    g = GustConfig(amp, dur, gap, count, start, (0.0, 1.0, 0.0))
    w = build_wind(WindConfig(gust=(g,)), np.random.default_rng(0), 0.0)
    v = w.velocity_W(t)
    n = math.floor((t - start) / (dur + gap)) if t >= start else -1
    tau = t - start - n * (dur + gap)
    inside = 0 <= n < count and tau < dur
    expected = amp / 2.0 * (1.0 - math.cos(2.0 * math.pi * tau / dur)) if inside else 0.0
    assert v[0] == 0.0 and v[2] == 0.0
    assert v[1] == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert 0.0 <= v[1] <= amp * (1.0 + 1e-12)
    assert w.velocity_W_array([t])[0] == pytest.approx(v, rel=1e-12, abs=1e-12)


# --- sum of components -------------------------------------------------------------------------


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_components_add(tmp_path: Path) -> None:
    csv_path = _write(tmp_path / "w.csv", "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,0,0,1\n10,2,0,-1\n")
    steady = SteadyWind((1.0, 2.0, 3.0))
    gust = (GustConfig(20.0, 1.0, 1.0, 5, 0.5), GustConfig(4.0, 3.0, 0.0, 2, 0.0, (0.0, 0.0, 1.0)))
    dryden = DrydenConfig(enabled=True)
    csv = CsvWindConfig(path=str(csv_path))
    full = _field(WindConfig(steady=steady, gust=gust, dryden=dryden, csv=csv), seed=7)
    parts = [
        _field(WindConfig(steady=steady), seed=7),
        _field(WindConfig(gust=gust), seed=7),
        _field(WindConfig(dryden=dryden), seed=7),
        _field(WindConfig(csv=csv), seed=7),
    ]
    t = np.linspace(0.0, 12.0, 1201)
    total = sum(p.velocity_W_array(t) for p in parts)
    np.testing.assert_allclose(full.velocity_W_array(t), total, rtol=0, atol=1e-12)
    for tk in (0.0, 1.0, 1.37, 5.5, 11.0):
        expected = np.sum([p.velocity_W(tk) for p in parts], axis=0)
        np.testing.assert_allclose(full.velocity_W(tk), expected, rtol=0, atol=1e-12)
    # The two gust trains overlap in time: both count.
    g = parts[1]
    assert g.velocity_W(1.0) == pytest.approx((20.0, 0.0, 3.0), abs=1e-12)  # 2 (1 - cos 2π/3)
    text = full.describe()
    assert text.startswith("wind: steady (1, 2, 3) m/s; 5 × 20 m/s 1-cosine gusts")
    assert "Dryden (MIL-F-8785C)" in text and "w.csv" in text and "\n" not in text


# --- CSV -----------------------------------------------------------------------------------------


def test_csv_linear_hold_ends_and_repeat(tmp_path: Path) -> None:
    text = (
        "# recorded in the tunnel, 2024-05-01\n"
        "t_s, vx_W_m_s, vy_W_m_s, vz_W_m_s, note\n"
        "\n"
        "1.0, 0.0, 10.0, 0.0, a\n"
        "2.0, 4.0, 10.0, -2.0, b\n"
        "# a comment in the middle\n"
        "4.0, 0.0, 10.0, 0.0, c\n"
    )
    p = _write(tmp_path / "series.csv", text)
    lin = _field(WindConfig(csv=CsvWindConfig(path=str(p))))
    assert lin.velocity_W(1.5) == pytest.approx((2.0, 10.0, -1.0), abs=1e-12)
    assert lin.velocity_W(3.0) == pytest.approx((2.0, 10.0, -1.0), abs=1e-12)
    assert lin.velocity_W(2.0) == (4.0, 10.0, -2.0)
    assert lin.velocity_W(0.0) == (0.0, 10.0, 0.0)  # held before the first row
    assert lin.velocity_W(100.0) == (0.0, 10.0, 0.0)  # and after the last
    hold = _field(WindConfig(csv=CsvWindConfig(path=str(p), interpolation="hold")))
    assert hold.velocity_W(1.99) == (0.0, 10.0, 0.0)
    assert hold.velocity_W(2.0) == hold.velocity_W(3.9) == (4.0, 10.0, -2.0)
    rep = _field(WindConfig(csv=CsvWindConfig(path=str(p), repeat=True)))  # period 3 s
    for t in (1.5, 2.0, 3.0, 3.7):
        assert rep.velocity_W(t + 3.0) == pytest.approx(lin.velocity_W(t), abs=1e-12)
        assert rep.velocity_W(t + 30.0) == pytest.approx(lin.velocity_W(t), abs=1e-9)
    times = np.linspace(0.0, 20.0, 2001)
    for w in (lin, hold, rep):
        scalar = np.array([w.velocity_W(float(x)) for x in times])
        np.testing.assert_allclose(w.velocity_W_array(times), scalar, rtol=0, atol=1e-12)


def test_csv_custom_columns_and_base_dir(tmp_path: Path) -> None:
    _write(tmp_path / "rel.csv", "time,u,v,w\n0,1,2,3\n")
    cfg = WindConfig(csv=CsvWindConfig(path="rel.csv", time_column="time", columns=("u", "v", "w")))
    w = build_wind(cfg, np.random.default_rng(0), 1.0, base_dir=tmp_path)
    assert w.velocity_W(0.0) == w.velocity_W(5.0) == (1.0, 2.0, 3.0)  # one row: constant


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        (
            "t_s,vx_W_m_s,vy_W_m_s\n0,1,2\n",
            " line 1: missing column 'vz_W_m_s'; the header has: t_s, vx_W_m_s, vy_W_m_s",
        ),
        ("# c\ntime,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n", " line 2: missing column 't_s'"),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n1,1,fast,3\n",
            " line 3: column 'vy_W_m_s': not a number: 'fast'",
        ),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n1,1,,3\n",
            " line 3: column 'vy_W_m_s': not a number: ''",
        ),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n1,nan,2,3\n",
            " line 3: column 'vx_W_m_s': must be finite, got 'nan'",
        ),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\ninf,1,2,3\n",
            " line 3: column 't_s': must be finite",
        ),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n\n2,1,2,3\n1,1,2,3\n",
            " line 5: time 1 s is not after 2 s (line 4); times must strictly increase",
        ),
        (
            "t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n0,1,2,3\n",
            " line 3: time 0 s is not after 0 s (line 2)",
        ),
        ("t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n0,1,2,3\n1,1,2\n", " line 3: 3 fields, the header has 4"),
        ("t_s,vx_W_m_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n", " line 1: column 'vx_W_m_s' repeats"),
        ("t_s,vx_W_m_s,vy_W_m_s,vz_W_m_s\n", ": no data rows after the header"),
        ("# nothing here\n\n", ": empty (no header row)"),
    ],
)
def test_bad_csv_names_file_line_and_problem(tmp_path: Path, body: str, problem: str) -> None:
    p = _write(tmp_path / "bad.csv", body)
    with pytest.raises(WindDataError) as err:
        _field(WindConfig(csv=CsvWindConfig(path=str(p))))
    assert str(err.value).startswith(f"wind CSV {str(p)!r}{problem}"), str(err.value)
    assert isinstance(err.value, ValueError)  # WindDataError is a ValueError


def test_missing_csv_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.csv"
    with pytest.raises(WindDataError, match=r"nope\.csv'?: file not found"):
        _field(WindConfig(csv=CsvWindConfig(path=str(p))))


# --- determinism and the time axis -------------------------------------------------------------


TURB = WindConfig(dryden=DrydenConfig(enabled=True), gust=(GustConfig(5.0, 1.0, 0.5, 3, 0.2),))


def test_same_seed_same_wind_whatever_the_query_order_and_hint() -> None:
    # Times inside the precomputed span, far past it, and on block edges.
    edge = DRYDEN_BLOCK_SAMPLES * 1e-3
    times = [
        0.0,
        0.0005,
        1.2345,
        9.999,
        edge - 1e-4,
        edge,
        edge + 1e-4,
        57.3,
        3 * edge + 0.1,
        250.0,
    ]
    a = _field(TURB, seed=42, duration_s=1.0)
    b = _field(TURB, seed=42, duration_s=300.0)
    va = [a.velocity_W(t) for t in reversed(times)][::-1]  # far times first: lazy extension
    vb = [b.velocity_W(t) for t in times]
    assert va == vb  # bit-identical
    c = _field(TURB, seed=42, duration_s=0.0)
    np.testing.assert_allclose(c.velocity_W_array(times), vb, rtol=0, atol=1e-12)
    assert [c.velocity_W(t) for t in times] == vb
    d = _field(TURB, seed=43, duration_s=1.0)
    assert all(d.velocity_W(t) != v for t, v in zip(times, vb, strict=True))


def test_rng_use_does_not_depend_on_the_config() -> None:
    draws = []
    for cfg in (WindConfig(), TURB):
        rng = np.random.default_rng(5)
        build_wind(cfg, rng, 1.0)
        draws.append(rng.random(3))
    np.testing.assert_array_equal(draws[0], draws[1])


def test_turbulence_is_continuous_across_blocks() -> None:
    w = _field(WindConfig(dryden=DrydenConfig(enabled=True, L_w_m=1.0)), seed=3, duration_s=0.0)
    n = 4 * DRYDEN_BLOCK_SAMPLES
    v = w.velocity_W_array(np.arange(n) * 1e-3)
    steps = np.abs(np.diff(v, axis=0))
    edges = np.arange(1, 4) * DRYDEN_BLOCK_SAMPLES - 1
    assert steps[edges].max() < 6.0 * steps.std(axis=0).max() + steps.mean()


def test_bad_times_are_rejected() -> None:
    w = _field(TURB)
    for t in (-1e-9, math.nan, math.inf):
        with pytest.raises(ValueError, match="t_s"):
            w.velocity_W(t)
    with pytest.raises(ValueError, match="t_s"):
        w.velocity_W_array([0.0, -1.0])
    assert w.velocity_W_array([]).shape == (0, 3)
    with pytest.raises(ValueError, match="dt_s"):
        build_wind(TURB, np.random.default_rng(0), 1.0, dt_s=0.0)
    with pytest.raises(ValueError, match="duration_s"):
        build_wind(TURB, np.random.default_rng(0), -1.0)


# --- Dryden: discretisation and statistics -----------------------------------------------------


@pytest.mark.parametrize("H", [1e-6, 2e-4, 0.01, 0.3, 0.49999, 0.5, 0.8, 2.0, 10.0])
def test_second_order_step_is_exact(H: float) -> None:
    """The discrete step of the v/w filter: exact transition, exact noise covariance."""
    s = wind_mod._SecondOrderStep.for_step(H)
    Phi = s.a * np.array([[1.0, 0.0], [H, 1.0]])
    # Scaled realisation with T = 1 (step h = H): x1' = η - x1, x2' = x1 - x2.
    A = np.array([[-1.0, 0.0], [1.0, -1.0]])
    np.testing.assert_allclose(Phi, expm(A * H), rtol=1e-13, atol=1e-15)
    # Q = ∫_0^H e^{Aτ} B B' e^{A'τ} dτ with e^{Aτ} B = e^{-τ} (1, τ), by quadrature, to relative
    # precision (the entries are ~H, H², H³: an absolute tolerance would pass anything).
    for n, value in ((0, s.l11**2), (1, s.l21 * s.l11), (2, s.l21**2 + s.l22**2)):
        ref, _ = quad(
            lambda tau, n=n: tau**n * math.exp(-2.0 * tau), 0.0, H, epsabs=0.0, epsrel=1e-13
        )
        assert value == pytest.approx(ref, rel=1e-10), n
    # The step keeps the stationary covariance (no drift of the variance along the record).
    L = np.array([[s.l11, 0.0], [s.l21, s.l22]])
    P = np.array(wind_mod._P_STATIONARY)
    np.testing.assert_allclose(Phi @ P @ Phi.T + L @ L.T, P, rtol=0, atol=1e-15)


def _components(w: WindField, cfg: DrydenConfig, t: np.ndarray) -> np.ndarray:
    axes = np.array(cfg.axes_W())
    return w.velocity_W_array(t) @ axes.T  # columns u, v, w


def _acf(x: np.ndarray, lags: np.ndarray) -> np.ndarray:
    x = x - x.mean()
    var = x @ x / len(x)
    return np.array([(x[: len(x) - k] @ x[k:]) / (len(x) - k) / var for k in lags])


# Two regimes of H = dt V / L: the 1 ms grid of the sim (series path) and a coarse grid
# (closed-form path); flow along a diagonal so the frame rotation is exercised too.
@pytest.mark.parametrize(
    ("dt", "L_u", "L_v", "L_w", "V", "n"),
    [(1e-3, 0.5, 0.5, 0.25, 5.0, 300_000), (0.2, 5.0, 4.0, 2.0, 5.0, 40_000)],
)
def test_dryden_statistics(dt: float, L_u: float, L_v: float, L_w: float, V: float, n: int) -> None:
    cfg = DrydenConfig(
        enabled=True,
        mean_wind_m_s=V,
        sigma_u_m_s=2.0,
        sigma_v_m_s=1.0,
        sigma_w_m_s=0.5,
        L_u_m=L_u,
        L_v_m=L_v,
        L_w_m=L_w,
        direction_W=(1.0, 1.0, 0.0),
    )
    w = _field(WindConfig(dryden=cfg), seed=11, duration_s=n * dt, dt_s=dt)
    t = np.arange(n) * dt
    uvw = _components(w, cfg, t)
    sig = np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(uvw.std(axis=0), sig, rtol=0.08)
    assert np.all(np.abs(uvw.mean(axis=0)) < 0.15 * sig)
    corr = np.corrcoef(uvw.T)
    assert np.abs(corr[np.triu_indices(3, 1)]).max() < 0.05  # independent components
    # Autocorrelation: u is exp(-τ/T), v and w are (1 - τ/2T) exp(-τ/T), T = L/V (MIL-F-8785C).
    T = np.array([L_u, L_v, L_w]) / V
    for k, shape in (
        (0, lambda s: np.exp(-s)),
        (1, lambda s: (1 - s / 2) * np.exp(-s)),
        (2, lambda s: (1 - s / 2) * np.exp(-s)),
    ):
        s = np.array([0.5, 1.0, 2.0, 3.0])
        lags = np.round(s * T[k] / dt).astype(int)
        s = lags * dt / T[k]
        np.testing.assert_allclose(_acf(uvw[:, k], lags), shape(s), atol=0.06)
    # v, w cross zero at τ = 2T (a first-order filter would still give e^-2 = 0.135 there).
    assert abs(_acf(uvw[:, 1], np.array([round(2 * T[1] / dt)]))[0]) < 0.05
    # Integral time scale of u: L_u / V.
    lags = np.arange(0, round(4 * T[0] / dt))
    ts_u = _acf(uvw[:, 0], lags).sum() * dt / (1.0 - math.exp(-4.0))  # truncation at 4T
    assert ts_u == pytest.approx(T[0], rel=0.2)


def test_dryden_psd_shape() -> None:
    """Welch PSD of u and w against the one-sided Dryden spectra, over two decades."""
    V, L_u, L_w, dt, n = 10.0, 20.0, 5.0, 0.02, 2**18
    cfg = DrydenConfig(
        enabled=True, mean_wind_m_s=V, sigma_u_m_s=1.0, sigma_w_m_s=1.0, L_u_m=L_u, L_w_m=L_w
    )
    w = _field(WindConfig(dryden=cfg), seed=2, duration_s=n * dt, dt_s=dt)
    uvw = _components(w, cfg, np.arange(n) * dt)
    f, S = welch(uvw.T, fs=1.0 / dt, nperseg=4096, axis=-1)
    Tu, Tw = L_u / V, L_w / V
    band = (f > 0.02) & (f < 2.5)  # well below Nyquist (25 Hz): no aliasing to speak of
    x_u, x_w = 2 * np.pi * f * Tu, 2 * np.pi * f * Tw
    S_u = 4.0 * Tu / (1.0 + x_u**2)
    S_w = 2.0 * Tw * (1.0 + 3.0 * x_w**2) / (1.0 + x_w**2) ** 2
    for meas, model in ((S[0], S_u), (S[2], S_w)):
        ratio = meas[band] / model[band]
        # Averaged over octave-ish groups of bins the estimate is good to ~10 %.
        groups = np.array_split(ratio, 8)
        assert all(abs(g.mean() - 1.0) < 0.15 for g in groups), [g.mean() for g in groups]


def test_zero_intensity_component_is_zero() -> None:
    cfg = DrydenConfig(enabled=True, sigma_v_m_s=0.0, sigma_w_m_s=0.0)
    w = _field(WindConfig(dryden=cfg), seed=1)
    v = w.velocity_W_array(np.arange(0.0, 10.0, 0.01))
    assert np.all(v[:, 1] == 0.0) and np.all(v[:, 2] == 0.0) and v[:, 0].std() > 0.1
