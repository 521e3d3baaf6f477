"""``sim.plant_core = "compiled"``: sim.fast.CompiledStand against sim.stand.Stand, and the
dry runs that use it.

Tolerances (as in tests/test_fast.py, whose kernels these are). CompiledStand repeats
Stand.advance's arithmetic in the same order; the one operation it cannot repeat is numpy's
3x3 product R @ exp(hat θ) in the plant (OpenBLAS, fused multiply-adds), done with plain
products: at most an ulp of R per step. From one and the same state every quantity of a step
therefore agrees to a few ulp (asserted to 4 ulp). Free-running, those ulps feed back through a
stable closed loop and stay at about 1e-14; the trajectory tests assert rtol 1e-9 (atol 1e-12
for entries that pass through zero), five orders of magnitude above rounding and far below any
modelling difference (a wrong coefficient or sign moves a trajectory by 1e-6 or more). The
lockstep dry runs add sensor noise, the drivers' encodings and the estimator to the loop, all
deterministic, so the same seed and configuration give the same bits run to run (asserted
exactly) and python against compiled stays within the same rtol 1e-9 on the truth.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("numba")

import rig.dryrun
from control.geometric import ControllerParams, ControllerState, Setpoint, control_step
from rig.cli import main as rig_main
from rig.config import RigConfig, from_dict, load_config
from rig.dryrun import build_stand, run_lockstep, stand_class
from rig.runtime import control_model
from sim.fast import CompiledStand
from sim.params import StandParams
from sim.stand import InitialCondition, Stand
from sim.wind import GustConfig, SteadyWind, WindConfig, WindField, build_wind

P = StandParams()
DT = 1.25e-3  # the dry run's step at 800 Hz
EPS = float(np.finfo(float).eps)
ULP4 = 4 * EPS
IC = InitialCondition((1.0, 1.0, 0.0, 30.0), (3.0, -2.0, 1.0))
MEMORY = {r: {"driver": "memory"} for r in ("imu", "probes", "escs")}


def _gust() -> WindField:
    """A 2 m/s breeze and two 20 m/s 1-cosine gusts, edgewise."""
    cfg = WindConfig(
        steady=SteadyWind((2.0, 0.0, 0.0)),
        gust=(
            GustConfig(
                amplitude_m_s=20.0,
                duration_s=0.4,
                gap_s=0.1,
                count=2,
                start_s=0.05,
                direction_W=(1.0, 0.3, 0.0),
            ),
        ),
    )
    return build_wind(cfg, np.random.default_rng(0), 2.0)


def _pair(rotor_model: str = "bemt") -> tuple[Stand, CompiledStand]:
    a = Stand(P, IC, wind=_gust(), rotor_model=rotor_model)
    b = CompiledStand(P, IC, wind=_gust(), rotor_model=rotor_model)
    return a, b


def _snapshot(s: Stand) -> np.ndarray:
    return np.concatenate(
        [
            s.state.R.ravel(),
            s.state.omega,
            s.rotor_speed_rad_s,
            s.speed_cmd_rad_s,
            s.thrust_N,
            s.M_aero_Nm,
            [s.t_s],
        ]
    )


def _assert_same_step(a: Stand, b: Stand) -> None:
    np.testing.assert_allclose(b.state.R, a.state.R, rtol=ULP4, atol=ULP4)
    np.testing.assert_allclose(b.state.omega, a.state.omega, rtol=ULP4, atol=ULP4)
    np.testing.assert_allclose(b.rotor_speed_rad_s, a.rotor_speed_rad_s, rtol=ULP4)
    np.testing.assert_allclose(b.thrust_N, a.thrust_N, rtol=ULP4)
    np.testing.assert_allclose(b.M_aero_Nm, a.M_aero_Nm, rtol=ULP4, atol=1e-18)
    assert b.t_s == a.t_s
    assert b.relative_wind_B() == pytest.approx(a.relative_wind_B(), rel=ULP4, abs=ULP4)


@pytest.mark.parametrize("rotor_model", ["bemt", "static"])
@pytest.mark.parametrize("direct", [False, True])
def test_each_step_agrees_to_rounding_from_the_same_state(rotor_model: str, direct: bool) -> None:
    """Teacher forcing: before every step the compiled stand gets the reference's R, Ω and
    rotor speeds (through the attributes the rest of the code writes); hold, release, a kick
    of Ω (the stand-kick fault writes state.omega in place) and the gusts are all crossed."""
    a, b = _pair(rotor_model)
    cp = replace(ControllerParams(), saturation="clip")
    model = control_model(P)
    sp = Setpoint.hold()
    cs = ControllerState()
    for s in (a, b):
        s.hold()
    for k in range(700):
        if k == 40:
            a.release()
            b.release()
        if k == 300:
            a.state.omega[0] += 2.0
            b.state.omega[0] += 2.0
        b.state.R = a.state.R.copy()
        b.state.omega[:] = a.state.omega
        b.rotor_speed_rad_s[:] = a.rotor_speed_rad_s
        out, cs = control_step(a.state.R, a.state.omega, sp, a.M_aero_Nm, model, cp, cs, DT)
        for s in (a, b):
            if direct:
                s.set_thrust_direct(out.thrust_N)
            else:
                s.command_thrust(out.thrust_N)
            s.advance(DT)
        _assert_same_step(a, b)
        if k < 40:  # held: nothing moves
            np.testing.assert_array_equal(b.state.R, IC.rotation())
            assert not b.state.omega.any()
    if rotor_model == "static":
        assert a.last_aero is None and b.last_aero is None
        return
    la, lb = a.last_aero, b.last_aero
    assert la is not None and lb is not None
    for name in ("thrust_N", "inflow_ratio", "beta0_rad", "beta1c_rad", "beta1s_rad"):
        np.testing.assert_allclose(getattr(lb, name), getattr(la, name), rtol=ULP4, atol=1e-18)
    for name in ("beta_max_rad", "phi_D_rad", "torque_B_Nm"):
        np.testing.assert_allclose(getattr(lb, name), getattr(la, name), rtol=1e-12, atol=1e-18)


def test_free_running_closed_loop_agrees_with_the_reference() -> None:
    """1.5 s from a 30 deg tilt through both gusts, the motors saturating at first."""
    a, b = _pair()
    cp = replace(ControllerParams(), saturation="prioritized", k_I=300.0, integral_limit=0.02)
    model = control_model(P)
    sp = Setpoint.hold()
    for s in (a, b):
        s.release()
    traj: dict[int, list[np.ndarray]] = {0: [], 1: []}
    for i, s in enumerate((a, b)):
        cs = ControllerState()
        for _ in range(1200):
            out, cs = control_step(s.state.R, s.state.omega, sp, s.M_aero_Nm, model, cp, cs, DT)
            s.command_thrust(out.thrust_N)
            s.advance(DT)
            traj[i].append(_snapshot(s))
    ta, tb = np.array(traj[0]), np.array(traj[1])
    assert np.abs(ta - ta[0]).max() > 1.0  # it moved
    np.testing.assert_allclose(tb, ta, rtol=1e-9, atol=1e-12)


def test_state_attributes_keep_the_base_class_semantics() -> None:
    b = CompiledStand(P, IC, wind=_gust())
    b.release()
    R0, om = b.state.R, b.state.omega
    speeds = b.rotor_speed_rad_s
    b.command_thrust((1.0, 2.0, 3.0, 4.0))
    b.advance(DT)
    # A new R per step (the old one is a snapshot), Ω and the speed list updated in place.
    assert b.state.R is not R0 and not np.array_equal(b.state.R, R0)
    assert b.state.omega is om and b.rotor_speed_rad_s is speeds
    assert isinstance(b.thrust_N, tuple) and all(isinstance(t, float) for t in b.thrust_N)
    assert isinstance(b.M_aero_Nm, tuple) and len(b.M_aero_Nm) == 3
    b.rotor_speed_rad_s[0] = float("nan")
    with pytest.raises(ValueError, match="rotor speeds must be >= 0"):
        b.advance(DT)


def test_build_stand_follows_the_config() -> None:
    rng = np.random.default_rng(0)
    assert type(build_stand(RigConfig(), rng)) is Stand
    cfg = from_dict({"sim": {"plant_core": "compiled"}})
    world = build_stand(cfg, rng)
    assert isinstance(world, CompiledStand) and world.held
    assert stand_class(cfg) is CompiledStand


def test_the_key_is_in_the_defaults_and_in_config_show(
    repo: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert RigConfig().sim.plant_core == "python"
    assert load_config(repo / "rig.toml").sim.plant_core == "python"
    assert rig_main(["config", "show", "--config", str(repo / "rig.toml")]) == 0
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if "sim.plant_core" in ln]
    assert "python" in line and "compiled" in line and "numba" in line
    with pytest.raises(ValueError, match=r"sim\.plant_core: must be one of python, compiled"):
        from_dict({"sim": {"plant_core": "fortran"}})


def _lockstep(cfg: RigConfig, duration_s: float, monkeypatch: pytest.MonkeyPatch) -> np.ndarray:
    """The true trajectory of the stand, one row per tick of the run proper."""
    worlds: list[Stand] = []
    original = rig.dryrun.build_stand

    def keep(*args: Any, **kwargs: Any) -> Stand:
        w = original(*args, **kwargs)
        worlds.append(w)
        return w

    monkeypatch.setattr(rig.dryrun, "build_stand", keep)
    rows: list[np.ndarray] = []
    asyncio.run(
        run_lockstep(
            cfg,
            duration_s,
            None,
            monitor=lambda t, loop: rows.append(_snapshot(worlds[0])),
            monitor_every=1,
        )
    )
    return np.array(rows)


def test_lockstep_dry_run_is_bit_identical_run_to_run_and_agrees_with_python(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """In-memory twins, sensor noise and the default 30 deg initial tilt."""
    compiled = from_dict({"devices": MEMORY, "sim": {"plant_core": "compiled", "seed": 3}})
    python = replace(compiled, sim=replace(compiled.sim, plant_core="python"))
    a = _lockstep(compiled, 1.0, monkeypatch)
    b = _lockstep(compiled, 1.0, monkeypatch)
    ref = _lockstep(python, 1.0, monkeypatch)
    assert a.shape == (800, ref.shape[1])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, ref, rtol=1e-9, atol=1e-12)
    assert np.abs(ref - ref[0]).max() > 0.5


def test_lockstep_on_the_wire_twins_agrees_with_python(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled = from_dict({"sim": {"plant_core": "compiled"}})
    a = _lockstep(compiled, 0.5, monkeypatch)
    ref = _lockstep(RigConfig(), 0.5, monkeypatch)
    np.testing.assert_allclose(a, ref, rtol=1e-9, atol=1e-12)


_NO_NUMBA = """
import sys
sys.modules["numba"] = None  # as if numba were not installed

def never(*args, **kwargs):
    raise AssertionError("a device or the twin process was started")

import rig.dryrun, rig.session
rig.dryrun.build_twins = never
rig.dryrun.build_devices = never
rig.session.TwinProcess = never
from rig.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("realtime", [False, True])
def test_compiled_without_numba_is_a_config_error(
    realtime: bool, repo: Path, tmp_path: Path
) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[sim]\nplant_core = "compiled"\n')
    log = tmp_path / "never.mcap"
    args = ["sim", "--duration", "1", "--config", str(cfg), "--log", str(log)]
    if realtime:
        args.append("--realtime")
    p = subprocess.run(
        [sys.executable, "-c", _NO_NUMBA, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=repo,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines == [
        f'rig: error: {cfg}: sim.plant_core: "compiled" needs numba, which is not installed',
        'rig: hint: pip install "numba>=0.60", or set sim.plant_core = "python"',
    ], p.stderr
    assert p.stdout == "" and not log.exists()
