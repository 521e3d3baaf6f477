"""Probe measurement model, zeroing, least squares and the wind Kalman filter."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control import so3
from control.estimator import (
    CalibrationError,
    EstimatorParams,
    ProbeReading,
    WindEstimate,
    WindEstimator,
    ZeroCalibrator,
    apply_offsets,
    least_squares_wind,
)
from control.probes import (
    ProbeModel,
    air_density,
    dp_from_speed,
    into_inlet_speed,
    speed_from_dp,
)
from drivers.errors import ConfigError
from rig import schema
from rig.config import ProbeGeometry

RHO = 1.225
Z = 0.05  # probe height above the pivot (m), as in rig.toml

Vec = tuple[float, float, float]
FloatVec = np.ndarray


def four_probes(coefficients: Sequence[float] = (1.0, 1.0, 1.0, 1.0)) -> list[ProbeModel]:
    """fore, aft, left, right, as the shipped rig.toml."""
    dirs = [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)]
    return [ProbeModel(d, (0.0, 0.0, Z), c) for d, c in zip(dirs, coefficients, strict=True)]


def dp_of(
    probe: ProbeModel, wind_B: Sequence[float], omega_B: Sequence[float] = (0, 0, 0)
) -> float:
    return probe.dp(wind_B, omega_B, RHO)


WindFn = Callable[[float], Sequence[float]]


def simulate(
    est: WindEstimator,
    wind_B: WindFn,
    t_end_s: float,
    *,
    rng: np.random.Generator,
    speed_noise_m_s: float = 0.3,
    dp_noise_Pa: float = 0.05,
    rate_hz: float = 100.0,
    loop_hz: float = 800.0,
    latency_s: float = 0.001,
    omega_B: Sequence[float] = (0.0, 0.0, 0.0),
    live: Callable[[int, float], bool] = lambda i, t: True,
    t0_s: float = 0.0,
) -> list[tuple[float, WindEstimate]]:
    """Run the loop: probes sampled at rate_hz, staggered, delivered after latency_s; the
    estimator called every loop tick. Returns (t, estimate) per tick."""
    n = len(est.probes)
    period = 1.0 / rate_hz
    pending: list[tuple[float, ProbeReading]] = []
    for k in range(int(t_end_s * rate_hz) + 1):
        for i, p in enumerate(est.probes):
            ts = t0_s + k * period + i * period / n
            if ts > t0_s + t_end_s or not live(i, ts):
                continue
            v = p.into_inlet_speed(wind_B(ts), omega_B) + speed_noise_m_s * rng.standard_normal()
            dp = dp_from_speed(v, RHO, p.coefficient) + dp_noise_Pa * rng.standard_normal()
            pending.append((ts + latency_s, ProbeReading(i, ts, dp)))
    pending.sort(key=lambda x: x[0])
    out = []
    j = 0
    for tick in range(1, int(t_end_s * loop_hz) + 1):
        t = t0_s + tick / loop_hz
        new = []
        while j < len(pending) and pending[j][0] <= t:
            new.append(pending[j][1])
            j += 1
        out.append((t, est.update(t, new, omega_B)))
    return out


# --- measurement model ---------------------------------------------------------------------


@given(
    st.floats(-60.0, 60.0, allow_nan=False),
    st.floats(0.5, 1.5),
    st.floats(0.1, 10.0),
)
def test_dp_speed_round_trip(v: float, rho: float, c: float) -> None:
    dp = dp_from_speed(v, rho, c)
    assert math.copysign(1.0, dp) == math.copysign(1.0, v) or v == 0.0
    assert speed_from_dp(dp, rho, c) == pytest.approx(v, rel=1e-12, abs=1e-12)
    assert dp_from_speed(speed_from_dp(dp, rho, c), rho, c) == pytest.approx(dp, rel=1e-12)


vec = st.tuples(*[st.floats(-20.0, 20.0, allow_nan=False)] * 3)
unit = vec.filter(lambda d: math.sqrt(sum(c * c for c in d)) > 1e-2)


@given(vec, vec, unit, vec, vec)
def test_into_inlet_speed_is_affine_in_wind(
    wind: Vec, omega: Vec, d: Vec, r: Vec, induced: Vec
) -> None:
    p = ProbeModel(d, r, 1.0, induced)
    dn = np.array(p.direction_B)
    w_rel = np.array(wind) - np.cross(omega, r) + np.array(induced)
    expected = -float(w_rel @ dn)
    v = into_inlet_speed(wind, omega, p.direction_B, r, induced)
    assert v == pytest.approx(expected, abs=1e-9)
    assert p.into_inlet_speed(wind, omega) == pytest.approx(expected, abs=1e-9)
    assert -float(dn @ np.array(wind)) + p.speed_offset_m_s(omega) == pytest.approx(
        expected, abs=1e-9
    )


def test_sign_conventions() -> None:
    fore, aft, left, right = four_probes()
    headwind = (-8.0, 0.0, 0.0)  # the air moves towards −b1: the stand faces into it
    assert fore.into_inlet_speed(headwind) == pytest.approx(8.0)
    assert dp_of(fore, headwind) == pytest.approx(0.5 * RHO * 64.0)
    assert dp_of(aft, headwind) == pytest.approx(-0.5 * RHO * 64.0)
    assert dp_of(left, headwind) == 0.0 and dp_of(right, headwind) == 0.0
    # Air from the left (moving towards −b2) blows into the left-facing inlet.
    assert dp_of(left, (0.0, -3.0, 0.0)) > 0.0 > dp_of(right, (0.0, -3.0, 0.0))
    # In still air, pitching nose-down (Ω2 > 0) moves a probe above the pivot forwards:
    # Ω × r = (Ω2 z, 0, 0), so the fore probe meets air, v = Ω2 z > 0.
    assert fore.into_inlet_speed((0.0, 0.0, 0.0), (0.0, 2.0, 0.0)) == pytest.approx(2.0 * Z)
    # Induced flow blowing backwards over the probes reads like a headwind on the fore probe.
    p = ProbeModel((1.0, 0.0, 0.0), (0.0, 0.0, Z), 1.0, induced_flow_B_m_s=(-1.5, 0.0, 0.0))
    assert p.into_inlet_speed((0.0, 0.0, 0.0)) == pytest.approx(1.5)


def test_probe_model_validation_and_geometry() -> None:
    p = ProbeModel((0.0, 3.0, 4.0), (0.1, 0.0, 0.0), 2.0)
    assert p.direction_B == pytest.approx((0.0, 0.6, 0.8))
    with pytest.raises(ValueError, match="direction_B"):
        ProbeModel((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="coefficient"):
        ProbeModel((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="position_B_m"):
        ProbeModel((1.0, 0.0, 0.0), (0.0, math.nan, 0.0), 1.0)
    g = ProbeGeometry("aft", (-2.0, 0.0, 0.0), (0.0, 0.0, 0.05), 1.3, 21)
    m = ProbeModel.from_geometry(g)
    assert m.direction_B == (-1.0, 0.0, 0.0) and m.coefficient == 1.3
    assert air_density(101325.0, 288.15) == pytest.approx(1.225, rel=1e-3)


# --- configuration ---------------------------------------------------------------------------


def test_params_follow_the_schema_conventions() -> None:
    for f in EstimatorParams.__dataclass_fields__.values():
        assert f.metadata.get("doc") and "unit" in f.metadata, f.name
    p = schema.load(EstimatorParams, {"max_age_s": 0.02, "min_probes": 2}, "estimator")
    assert p.max_age_s == 0.02 and p.min_probes == 2
    with pytest.raises(ConfigError, match=r"estimator\.max_age_s: must be > 0"):
        schema.load(EstimatorParams, {"max_age_s": 0.0}, "estimator")
    with pytest.raises(ValueError, match="measurement_noise_m_s: must be > 0"):
        EstimatorParams(measurement_noise_m_s=-1.0)
    with pytest.raises(ValueError, match="initial_std_m_s: must be finite"):
        EstimatorParams(initial_std_m_s=math.inf)


# --- least squares ---------------------------------------------------------------------------


@pytest.mark.parametrize("omega", [(0.0, 0.0, 0.0), (3.0, -2.0, 5.0)])
def test_least_squares_recovers_in_plane_wind_exactly(omega: Vec) -> None:
    probes = four_probes((1.0, 0.9, 1.1, 1.0))
    wind = (-7.0, 2.5, 0.0)
    dps = [dp_of(p, wind, omega) for p in probes]
    v = [speed_from_dp(dp, RHO, p.coefficient) for dp, p in zip(dps, probes, strict=True)]
    sol = least_squares_wind(probes, v, omega, std_m_s=0.3)
    assert sol.wind_B_m_s == pytest.approx(wind, abs=1e-12)
    assert sol.rank == 2 and sol.observable == (True, True, False)
    assert sol.residual_rms_m_s < 1e-12
    # Two probes per in-plane axis, each with std 0.3: 0.3/sqrt(2).
    assert sol.std_B_m_s[:2] == pytest.approx((0.3 / math.sqrt(2),) * 2)
    assert sol.std_B_m_s[2] == math.inf
    # Ignoring the rotation would be wrong whenever the probes sit off the pivot.
    if any(omega):
        wrong = least_squares_wind(probes, v, (0.0, 0.0, 0.0))
        assert not np.allclose(wrong.wind_B_m_s, wind, atol=1e-3)


@given(vec, vec)
def test_least_squares_recovers_3d_wind_with_a_tilted_probe(wind: Vec, omega: Vec) -> None:
    probes = [*four_probes(), ProbeModel((0.6, 0.0, 0.8), (0.02, 0.0, Z), 1.0)]
    v = [p.into_inlet_speed(wind, omega) for p in probes]
    sol = least_squares_wind(probes, v, omega)
    assert sol.rank == 3 and all(sol.observable)
    assert sol.wind_B_m_s == pytest.approx(wind, abs=1e-9)
    assert all(math.isfinite(s) for s in sol.std_B_m_s)


def test_least_squares_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="one speed per probe"):
        least_squares_wind(four_probes(), [1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        least_squares_wind(four_probes(), [1.0, 2.0, math.nan, 0.0])


# --- Kalman filter -------------------------------------------------------------------------


def test_converges_to_constant_wind_and_std_shrinks() -> None:
    # A quiet wind model (small q): the filter averages many samples.
    est = WindEstimator(four_probes(), EstimatorParams(process_noise_m_s_per_sqrt_s=0.2))
    wind = (-6.0, 3.0, 0.0)
    run = simulate(est, lambda t: wind, 1.0, rng=np.random.default_rng(1))
    early = next(e for t, e in run if e.n_used > 0)
    final = run[-1][1]
    assert final.status == "ok"
    assert early.std_B_m_s[0] > 3.0 * final.std_B_m_s[0]
    assert early.std_B_m_s[1] > 3.0 * final.std_B_m_s[1]
    err = np.subtract(final.wind_B_m_s, wind)
    assert abs(err[0]) < 4.0 * final.std_B_m_s[0] and abs(err[1]) < 4.0 * final.std_B_m_s[1]
    # The reported std is honest: about the error spread over the last half second.
    tail = np.array([e.wind_B_m_s[0] - wind[0] for t, e in run if t > 0.5])
    mean_std = np.mean([e.std_B_m_s[0] for t, e in run if t > 0.5])
    assert 0.5 * mean_std < float(np.sqrt(np.mean(tail**2))) < 2.0 * mean_std
    assert est.counts.outlier == 0 and est.counts.used > 300


def gust_1cos(t: float, t0: float = 0.5, duration: float = 1.0, peak: float = 20.0) -> float:
    if t0 <= t <= t0 + duration:
        return 0.5 * peak * (1.0 - math.cos(2.0 * math.pi * (t - t0) / duration))
    return 0.0


def test_tracks_a_1cos_gust(record_property: Callable[[str, object], None]) -> None:
    est = WindEstimator(four_probes())

    def wind(t: float) -> Vec:
        return (-gust_1cos(t), 0.0, 0.0)  # a headwind gust

    run = simulate(est, wind, 2.0, rng=np.random.default_rng(7))
    errors = np.array(
        [math.hypot(e.wind_B_m_s[0] - wind(t)[0], e.wind_B_m_s[1]) for t, e in run if t >= 0.25]
    )
    rms = float(np.sqrt(np.mean(errors**2)))
    record_property("gust_rms_error_m_s", rms)
    print(f"1-cos gust 20 m/s / 1 s: RMS error {rms:.3f} m/s, max {errors.max():.3f} m/s")
    assert rms < 0.6
    assert errors.max() < 2.0
    assert all(e.status == "ok" for t, e in run if t >= 0.25)
    assert est.counts.outlier == 0  # the gate must not fight a real (smooth) gust


def test_rotating_stand_in_a_steady_wind() -> None:
    """A steady inertial wind seen from a stand spinning in yaw rotates in the body frame; the
    model transports it, so a low-noise, slow filter still has no lag. The probes sit on a
    boom off the yaw axis, so Ω × r is a 0.3 m/s bias the filter must remove."""
    rate = 2.0
    omega = (0.0, 0.0, rate)
    wind_W = np.array([8.0, 0.0, 0.0])

    def wind_B(t: float) -> FloatVec:
        return so3.axis_angle((0.0, 0.0, 1.0), rate * t).T @ wind_W

    boom = (0.15, 0.0, Z)
    probes = [ProbeModel(p.direction_B, boom, 1.0) for p in four_probes()]
    assert probes[2].speed_offset_m_s(omega) == pytest.approx(0.3)
    params = EstimatorParams(process_noise_m_s_per_sqrt_s=0.5)
    est = WindEstimator(probes, params)
    est.reset(wind_B(0.0))
    run = simulate(est, wind_B, 2.0, rng=np.random.default_rng(3), omega_B=omega)
    err = [np.linalg.norm(np.subtract(e.wind_B_m_s, wind_B(t))) for t, e in run if t > 0.5]
    # A pure body-frame random walk with this q lags by ~0.7 m/s (16 m/s² / 24 rad/s);
    # ignoring Ω × r would leave 0.3 m/s on b2.
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.15


def test_prediction_alone_rotates_the_wind_exactly() -> None:
    est = WindEstimator(four_probes())
    wind_W = np.array([3.0, -4.0, 2.0])
    est.reset(wind_W)
    omega = np.array([0.7, -1.1, 2.3])
    dt = 1.0 / 800.0
    for k in range(1601):  # the first call anchors the filter's time
        e = est.update(k * dt, (), omega)
    R = so3.expm(omega * 1600 * dt)  # R_WB after 2 s at constant Ω
    np.testing.assert_allclose(e.wind_B_m_s, R.T @ wind_W, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    vec,
    st.lists(st.tuples(vec, st.floats(0.0, 0.02), st.booleans()), min_size=1, max_size=30),
    st.integers(0, 2**32 - 1),
)
def test_wind_at_is_the_next_updates_wind_to_the_bit(
    wind: Vec, steps: list[tuple[Vec, float, bool]], seed: int
) -> None:
    """The real-time tick's feed-forward comes from wind_at before the command and the
    estimate from update(t, (), Ω) after it: the same wind and status, bit for bit, whatever
    the rates, step lengths (zero included) and fusions in between, and wind_at changes
    nothing in the filter."""
    est = WindEstimator(four_probes())
    rng = np.random.default_rng(seed)
    assert est.wind_at(0.5) == ((0.0, 0.0, 0.0), "unavailable")  # before any update
    t = 0.0
    for omega, dt, fuse in steps:
        t += dt
        if fuse:  # probe samples between ticks, as the real-time runner fuses them
            est.update(
                t,
                [
                    (i, t, dp_of(p, wind, omega) + rng.normal(0.0, 0.05))
                    for i, p in enumerate(est.probes)
                ],
                omega,
            )
        t += dt
        before = (est.wind_B_m_s, est.covariance.tolist(), est.counts)
        w_ff, status = est.wind_at(t, omega)
        assert (est.wind_B_m_s, est.covariance.tolist(), est.counts) == before
        e = est.update(t, (), omega)
        assert e.wind_B_m_s == w_ff
        assert e.status == status


def test_rejects_an_outlier() -> None:
    probes = four_probes()
    wind = (-5.0, 1.0, 0.0)
    est = WindEstimator(probes)
    simulate(est, lambda t: wind, 0.5, rng=np.random.default_rng(2))
    before = est.wind_B_m_s
    t = 0.501
    spike = ProbeReading(0, t, dp_of(probes[0], wind) + 400.0)
    e = est.update(t, [spike])
    assert e.n_used == 0 and e.n_rejected == 1
    assert est.counts.outlier == 1
    assert e.wind_B_m_s == pytest.approx(before, abs=1e-6)
    assert e.status == "ok"


def test_rejects_stale_non_finite_implausible_and_unknown() -> None:
    probes = four_probes()
    est = WindEstimator(probes)
    t = 1.0
    e = est.update(
        t,
        [
            (0, t - 0.2, 10.0),  # 200 ms old
            (1, t, math.nan),
            (2, t, 0.5 * RHO * 100.0**2),  # 100 m/s
            (7, t, 1.0),
            (3, t + 1.0, 1.0),  # a second in the future: a clock problem
        ],
    )
    c = est.counts
    assert (c.stale, c.non_finite, c.implausible, c.unknown_probe) == (2, 1, 1, 1)
    assert (e.n_used, e.n_rejected, c.used) == (0, 5, 0)
    assert e.status == "unavailable"
    assert e.wind_B_m_s == (0.0, 0.0, 0.0)
    assert e.std_B_m_s == pytest.approx((10.0, 10.0, 10.0))


def test_reopens_after_a_step_instead_of_locking_out() -> None:
    est = WindEstimator(four_probes())
    step = 12.0

    def wind(t: float) -> Vec:
        return (-step if t >= 0.5 else 0.0, 0.0, 0.0)

    run = simulate(est, wind, 1.0, rng=np.random.default_rng(4))
    assert est.counts.gate_reopened >= 1
    after = [e.wind_B_m_s[0] for t, e in run if t > 0.75]
    assert np.allclose(after, -step, atol=1.0)


def test_sample_order_within_a_tick_does_not_matter() -> None:
    probes = four_probes()
    wind = (-4.0, 2.0, 0.0)
    t = 0.01
    samples = [ProbeReading(i, t - 0.002 * i, dp_of(p, wind)) for i, p in enumerate(probes)]
    a = WindEstimator(probes).update(t, samples)
    b = WindEstimator(probes).update(t, samples[::-1])
    assert a == b and a.n_used == 4


def test_lost_probes_degrade_then_unavailable() -> None:
    probes = four_probes()
    est = WindEstimator(probes)
    wind = (-6.0, 2.0, 0.0)
    rng = np.random.default_rng(5)
    run = simulate(est, lambda t: wind, 0.5, rng=rng)
    assert run[-1][1].status == "ok"
    # The right probe stops: three remain and still span the plane.
    run = simulate(est, lambda t: wind, 0.5, rng=rng, t0_s=0.5, live=lambda i, t: i != 3)
    e = run[-1][1]
    assert e.status == "ok"
    assert e.wind_B_m_s[:2] == pytest.approx(wind[:2], abs=0.5)
    # The left one too: b2 is no longer measured.
    run = simulate(est, lambda t: wind, 0.5, rng=rng, t0_s=1.0, live=lambda i, t: i < 2)
    e = run[-1][1]
    assert e.status == "degraded"
    assert e.std_B_m_s[1] > 3.0 * e.std_B_m_s[0]
    # Two probes left with min_probes = 2 is enough in number, but fore/aft cannot see b2.
    two = WindEstimator(probes, EstimatorParams(min_probes=2))
    run = simulate(two, lambda t: wind, 0.2, rng=rng, t0_s=1.0, live=lambda i, t: i < 2)
    assert run[-1][1].status == "degraded"
    run = simulate(two, lambda t: wind, 0.2, rng=rng, t0_s=1.2, live=lambda i, t: i in (0, 2))
    assert run[-1][1].status == "ok"
    # All lost: the estimate is held, its std grows towards the prior and stays finite.
    stds = [est.update(1.5 + k * 0.01).std_B_m_s for k in range(1, 400)]
    assert est.update(1.5 + 4.0).status == "unavailable"
    assert est.update(1.5 + 4.0).wind_B_m_s[:2] == pytest.approx(wind[:2], abs=0.5)
    s0 = [s[0] for s in stds]
    assert all(b >= a for a, b in itertools.pairwise(s0))
    assert s0[-1] > 5.0 * s0[0]
    assert all(s <= 10.0 + 1e-9 for s3 in stds for s in s3)


def test_unobservable_b3_keeps_its_prior() -> None:
    """In-plane probes never see b3; with yaw-only rates nothing mixes b3 in either."""
    est = WindEstimator(four_probes())
    omega = (0.0, 0.0, 1.5)
    wind_W = np.array([5.0, -2.0, 4.0])  # an updraft the probes cannot see

    def wind_B(t: float) -> FloatVec:
        return so3.axis_angle((0.0, 0.0, 1.0), 1.5 * t).T @ wind_W

    run = simulate(est, wind_B, 3.0, rng=np.random.default_rng(6), omega_B=omega)
    for _, e in run:
        assert all(math.isfinite(c) for c in (*e.wind_B_m_s, *e.std_B_m_s))
        assert e.wind_B_m_s[2] == 0.0
        assert e.std_B_m_s[2] == pytest.approx(10.0)
    final = run[-1][1]
    assert final.status == "ok" and final.std_B_m_s[0] < 0.5
    assert np.isfinite(est.covariance).all()


@settings(max_examples=25, deadline=None)
@given(
    st.lists(unit, min_size=1, max_size=5),
    vec,
    vec,
    st.integers(0, 2**32 - 1),
)
def test_any_geometry_stays_finite(dirs: list[Vec], wind: Vec, omega: Vec, seed: int) -> None:
    """Degenerate geometries (parallel probes, tilted ones, one probe) must not blow up."""
    probes = [ProbeModel(d, (0.01 * k, 0.0, Z), 1.0) for k, d in enumerate(dirs)]
    est = WindEstimator(probes)
    rng = np.random.default_rng(seed)
    for k in range(1, 60):
        t = k * 0.005
        samples = [
            (i, t, dp_from_speed(p.into_inlet_speed(wind, omega) + rng.normal(0.0, 0.3), RHO, 1.0))
            for i, p in enumerate(probes)
        ]
        e = est.update(t, samples, omega)
        assert all(math.isfinite(c) for c in (*e.wind_B_m_s, *e.std_B_m_s))
        assert all(0.0 <= s <= 10.0 + 1e-9 for s in e.std_B_m_s)
        assert np.all(np.linalg.eigvalsh(est.covariance) > -1e-9)


# --- zeroing -------------------------------------------------------------------------------


def test_zero_calibration_recovers_offsets() -> None:
    rng = np.random.default_rng(8)
    offsets = (0.8, -0.3, 0.05, -1.2)
    cal = ZeroCalibrator(4)
    for k in range(0, 201):  # 2 s at 100 Hz
        for i, o in enumerate(offsets):
            cal.add(i, k * 0.01, o + 0.05 * rng.standard_normal())
    cal.add(0, 1.0, math.inf)
    assert cal.complete() and cal.n_non_finite == 1
    z = cal.result()
    assert z.counts == (201,) * 4
    assert z.offsets_Pa == pytest.approx(offsets, abs=4 * 0.05 / math.sqrt(201))
    assert z.std_Pa == pytest.approx((0.05,) * 4, rel=0.2)
    assert apply_offsets([1.0, 1.0, 1.0, 1.0], z) == pytest.approx([1.0 - o for o in z.offsets_Pa])
    # Zeroed, the estimator reads still air as still air.
    probes = four_probes()
    est = WindEstimator(probes, offsets=z)
    for k in range(1, 101):
        t = k * 0.01
        est.update(t, [(i, t, o + 0.05 * rng.standard_normal()) for i, o in enumerate(offsets)])
    raw = WindEstimator(probes)
    for k in range(1, 101):
        t = k * 0.01
        raw.update(t, [(i, t, o) for i, o in enumerate(offsets)])
    assert math.hypot(*est.wind_B_m_s[:2]) < 0.2 < math.hypot(*raw.wind_B_m_s[:2])


def test_zero_calibration_rejects_a_windy_or_short_window() -> None:
    rng = np.random.default_rng(9)
    probes = four_probes()
    cal = ZeroCalibrator(4)
    for k in range(0, 201):
        t = k * 0.01
        gusty = (-2.0 + 1.5 * rng.standard_normal(), 0.5 * rng.standard_normal(), 0.0)
        cal.add_many((i, t, dp_of(p, gusty)) for i, p in enumerate(probes))
    with pytest.raises(CalibrationError, match="air is moving"):
        cal.result()
    cal.reset()
    for k in range(0, 50):
        cal.add_many((i, k * 0.01, 0.0) for i in range(4))
    assert not cal.complete()
    with pytest.raises(CalibrationError, match="too short"):
        cal.result()
    # A steady breeze: quiet, but far from zero.
    cal.reset()
    for k in range(0, 201):
        cal.add_many((i, k * 0.01, dp_of(p, (-7.0, 0.0, 0.0))) for i, p in enumerate(probes))
    with pytest.raises(CalibrationError, match="steady wind"):
        cal.result()
    with pytest.raises(ValueError, match="probe"):
        cal.add(4, 0.0, 0.0)
