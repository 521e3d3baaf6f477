"""The compiled single-stand core (sim/fast.py) against Stand + control_step.

The reference is the single-stand pure-Python loop as the lockstep dry run wires it with ideal
sensors: control_step on the true state, the ESC twin (Stand.command_thrust) or ideal actuators
(Stand.set_thrust_direct), Stand.advance.

Tolerances. The kernels repeat the reference's arithmetic in the same order, and the one
operation they cannot repeat is numpy's 3x3 product R @ exp(hat θ) in the plant (OpenBLAS, with
fused multiply-adds), done here with plain products: at most an ulp of R per step. From one and
the same state the controller, ESC, motor lag, rotors and Ω agree to the last bit and R to an
ulp (test_each_step_agrees_to_rounding_from_the_same_state; asserted to 4 ulp, so that a
harmless reordering elsewhere does not fail CI). Over a closed-loop run these ulps feed back
through a stable loop and stay at about 1e-14 (measured: R 7e-15, Ω 1e-14 rad/s, thrusts 8e-14
relative over 1.5 s); the trajectory test asserts rtol 1e-9 (atol 1e-12 for the entries of R
and Ω that pass through zero), which leaves five orders of magnitude for rounding and none for a
modelling difference: a wrong coefficient or sign moves the trajectory by 1e-6 or more.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("numba")

import sim.rotor
from control.geometric import (
    ControllerParams,
    ControllerState,
    Setpoint,
    control_step,
)
from control.so3 import axis_angle
from rig.runtime import control_model
from sim.fast import FastStand
from sim.params import StandParams
from sim.stand import InitialCondition, Stand
from sim.wind import (
    DrydenConfig,
    GustConfig,
    SteadyWind,
    WindConfig,
    WindField,
    build_wind,
)

P = StandParams()
DT = 1e-3
EPS = float(np.finfo(float).eps)
ULP4 = 4 * EPS  # 4 ulp of values of order 1
# Tilted by 30 deg and spinning at 3.7 rad/s: the motors saturate for the first ~0.1 s.
IC = InitialCondition((1.0, 1.0, 0.0, 30.0), (3.0, -2.0, 1.0))


def _gust() -> WindField:
    """A steady 2 m/s breeze and two 20 m/s 1-cosine gusts (edgewise, across b1 and b2)."""
    cfg = WindConfig(
        steady=SteadyWind((2.0, 0.0, 0.0)),
        gust=(
            GustConfig(
                amplitude_m_s=20.0,
                duration_s=0.5,
                gap_s=0.2,
                count=2,
                start_s=0.1,
                direction_W=(1.0, 0.3, 0.0),
            ),
        ),
    )
    return build_wind(cfg, np.random.default_rng(0), 2.0)


class _PyWind:
    """The same wind seen through velocity_W only: FastStand evaluates it in Python."""

    def __init__(self, w: WindField) -> None:
        self.w = w

    def velocity_W(self, t_s: float) -> tuple[float, float, float]:
        return self.w.velocity_W(t_s)


def _reference(
    cp: ControllerParams,
    n: int,
    wind: WindField | None,
    *,
    ideal: bool = False,
    feedforward: bool = False,
    setpoint: Setpoint | None = None,
    ic: InitialCondition = IC,
) -> dict[str, np.ndarray]:
    stand = Stand(P, ic, wind=wind)
    stand.release()
    model = control_model(P)
    sp = setpoint or Setpoint.hold()
    cs = ControllerState()
    out_R, out_w, out_T, out_rot, out_cmd, out_sat = [], [], [], [], [], []
    for _ in range(n):
        m_ff = stand.M_aero_Nm if feedforward else (0.0, 0.0, 0.0)
        out, cs = control_step(stand.state.R, stand.state.omega, sp, m_ff, model, cp, cs, DT)
        if ideal:
            stand.set_thrust_direct(out.thrust_N)
        else:
            stand.command_thrust(out.thrust_N)
        stand.advance(DT)
        out_R.append(stand.state.R.copy())
        out_w.append(stand.state.omega.copy())
        out_T.append(stand.thrust_N)
        out_rot.append(list(stand.rotor_speed_rad_s))
        out_cmd.append(out.thrust_N)
        out_sat.append(out.saturated)
    return {
        "R": np.array(out_R),
        "omega": np.array(out_w),
        "thrust": np.array(out_T),
        "rotor": np.array(out_rot),
        "cmd": np.array(out_cmd),
        "saturated": np.array(out_sat),
    }


CASES = [
    # saturation, ideal actuators, feed-forward of the true hub moment, integral gain
    ("none", True, True, 0.0),  # the paper's unsaturated case: ideal actuators
    ("none", False, False, 300.0),  # ESC twin and motor lag (they clip at 0 and T_max)
    ("clip", False, False, 0.0),
    ("clip", False, True, 300.0),
    ("prioritized", False, False, 0.0),
    ("prioritized", False, True, 300.0),
]


@pytest.mark.parametrize(("saturation", "ideal", "feedforward", "k_I"), CASES)
def test_closed_loop_trajectory_agrees_with_the_reference(
    saturation: str, ideal: bool, feedforward: bool, k_I: float
) -> None:
    cp = replace(ControllerParams(), saturation=saturation, k_I=k_I, integral_limit=0.02)
    n = 1500  # 1.5 s: the saturated recovery and both gusts
    ref = _reference(cp, n, _gust(), ideal=ideal, feedforward=feedforward)
    fast = FastStand(
        P,
        IC,
        controller=cp,
        wind=_gust(),
        ideal_esc=ideal,
        feedforward="truth" if feedforward else "none",
    )
    run = fast.run(n, DT)
    assert run is not None
    assert ref["saturated"].any(axis=1).sum() > 30  # the saturation path is exercised
    np.testing.assert_array_equal(run.saturated, ref["saturated"])
    np.testing.assert_allclose(run.R, ref["R"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.omega, ref["omega"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.thrust_N, ref["thrust"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.thrust_cmd_N, ref["cmd"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.rotor_speed_rad_s, ref["rotor"], rtol=1e-9)
    assert fast.steps == n and fast.t_s == pytest.approx(n * DT)
    # the gusts reach 20 m/s and the attitude stays within a few degrees after the recovery
    assert np.degrees(run.error_angle_rad[500:]).max() < 5.0


def _descent() -> WindField:
    """Air from below at 30 m/s with little edgewise flow: the vortex-ring state, where
    sim.rotor solves the inflow by its bracketed iteration."""
    return build_wind(
        WindConfig(steady=SteadyWind((6.0, 0.0, 30.0))), np.random.default_rng(0), 1.0
    )


@pytest.mark.parametrize(
    ("saturation", "wind"),
    [("none", _gust), ("clip", _gust), ("prioritized", _gust), ("prioritized", _descent)],
)
def test_each_step_agrees_to_rounding_from_the_same_state(
    saturation: str, wind: Callable[[], WindField], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Teacher forcing: before every step the compiled stand is put into the reference's state;
    every quantity of the step then agrees to an ulp (measured: all bit-identical but R, which
    differs by at most 1.1e-16 through numpy's BLAS 3x3 product).

    In the vortex-ring state this is the only meaningful comparison: the bracketed inflow
    iteration stops at 1e-12 in λ, so an ulp of difference in its input can move λ by up to
    1e-12, and free-running trajectories separate to ~1e-9 (rad/s) within 0.4 s, both equally
    converged solutions."""
    bracketed = [0]
    original = sim.rotor._inflow_bracketed_scalar

    def counting(*args: float) -> float:
        bracketed[0] += 1
        return original(*args)

    monkeypatch.setattr(sim.rotor, "_inflow_bracketed_scalar", counting)
    cp = replace(ControllerParams(), saturation=saturation, k_I=300.0, integral_limit=0.02)
    stand = Stand(P, IC, wind=wind())
    stand.release()
    fast = FastStand(P, IC, controller=cp, wind=wind(), feedforward="truth")
    model = control_model(P)
    sp = Setpoint.hold()
    cs = ControllerState()
    saturated = 0
    for _ in range(800):
        fast.set_state(stand.state.R, stand.state.omega, stand.rotor_speed_rad_s)
        out, cs = control_step(
            stand.state.R, stand.state.omega, sp, stand.M_aero_Nm, model, cp, cs, DT
        )
        saturated += any(out.saturated)
        stand.command_thrust(out.thrust_N)
        stand.advance(DT)
        fast.step(DT)
        np.testing.assert_allclose(fast.thrust_cmd_N, out.thrust_N, rtol=ULP4, atol=ULP4)
        np.testing.assert_allclose(fast.e_I, cs.e_I, rtol=ULP4, atol=ULP4)
        np.testing.assert_allclose(fast.error_angle_rad, out.error_angle_rad, rtol=ULP4, atol=ULP4)
        assert fast.saturated == out.saturated
        np.testing.assert_allclose(fast.rotor_speed_rad_s, stand.rotor_speed_rad_s, rtol=ULP4)
        np.testing.assert_allclose(fast.thrust_N, stand.thrust_N, rtol=ULP4)
        np.testing.assert_allclose(fast.M_aero_Nm, stand.M_aero_Nm, rtol=ULP4, atol=1e-18)
        np.testing.assert_allclose(fast.omega, stand.state.omega, rtol=ULP4, atol=ULP4)
        np.testing.assert_allclose(fast.R, stand.state.R, rtol=ULP4, atol=ULP4)
        assert fast.t_s == stand.t_s
    assert saturated > 30
    assert (bracketed[0] > 100) == (wind is _descent)


def test_setpoint_with_rates_and_wind_from_below() -> None:
    """A rotated R_d with Ω_d and dΩ_d/dt, in still air and in edgewise air from below."""
    cp = replace(ControllerParams(), saturation="prioritized")
    sp = Setpoint(
        R_d=axis_angle((0.0, 0.0, 1.0), 0.3),
        omega_d=np.array([0.0, 0.0, 0.5]),
        domega_d=np.array([0.1, 0.0, 0.0]),
    )
    ic = InitialCondition((1.0, 0.0, 0.3, 5.0), (-1.0, 0.3, 0.0))
    upward = build_wind(
        WindConfig(steady=SteadyWind((3.0, -5.0, 1.0))), np.random.default_rng(0), 1.0
    )
    for wind in (None, upward):
        ref = _reference(cp, 600, wind, setpoint=sp, ic=ic)
        run = FastStand(P, ic, controller=cp, setpoint=sp, wind=wind).run(600, DT)
        assert run is not None
        np.testing.assert_allclose(run.R, ref["R"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(run.omega, ref["omega"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(run.thrust_N, ref["thrust"], rtol=1e-9, atol=1e-12)


def test_turbulence_is_evaluated_in_python_and_agrees() -> None:
    """Dryden turbulence is not compiled: its velocity_W feeds the kernel step by step."""
    cfg = WindConfig(steady=SteadyWind((5.0, 0.0, 0.0)), dryden=DrydenConfig(enabled=True))
    n = 600

    def wind() -> WindField:
        return build_wind(cfg, np.random.default_rng(7), n * DT)

    cp = ControllerParams()
    ref = _reference(cp, n, wind())
    run = FastStand(P, IC, controller=cp, wind=wind()).run(n, DT)
    assert run is not None
    np.testing.assert_allclose(run.R, ref["R"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.thrust_N, ref["thrust"], rtol=1e-9, atol=1e-12)


def test_compiled_wind_equals_velocity_W_and_step_equals_run() -> None:
    """The kernel's gust trains are WindField.velocity_W to the bit; step() is run(1)."""
    cp = ControllerParams()
    a = FastStand(P, IC, controller=cp, wind=_gust())
    b = FastStand(P, IC, controller=cp, wind=_PyWind(_gust()))
    ra = a.run(1200, DT)
    for _ in range(1200):
        b.step(DT)
    assert ra is not None
    np.testing.assert_array_equal(ra.R[-1], b.R)
    np.testing.assert_array_equal(ra.omega[-1], b.omega)
    np.testing.assert_array_equal(ra.thrust_N[-1], b.thrust_N)
    assert a.t_s == b.t_s and ra.t_s[-1] == a.t_s
    assert a.run(5, DT, record=False) is None and a.steps == 1205


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="saturation"):
        FastStand(P, controller=replace(ControllerParams(), saturation="hard"))
    with pytest.raises(ValueError, match="feedforward"):
        FastStand(P, feedforward="estimate")
    f = FastStand(P, ideal_esc=True, controller=replace(ControllerParams(), saturation="none"))
    with pytest.raises(ValueError, match="dt"):
        f.run(10, 0.0)
    f.set_state(omega=[float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match="rotor speed"):  # sim.rotor.rotor_aero raises too
        f.step(DT)
    with pytest.raises(ValueError, match="rotor_speed"):
        f.set_state(rotor_speed_rad_s=[-1.0, 0.0, 0.0, 0.0])


def test_without_numba_the_import_error_says_how_to_install_it(
    python_out: Callable[[str], str],
) -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "try:\n"
        "    import sim.fast\n"
        "except ImportError as e:\n"
        "    print(type(e).__name__, e)\n"
    )
    out = python_out(code)
    assert out.startswith("FastCoreUnavailable")
    assert "pip install 'numba>=0.60'" in out
