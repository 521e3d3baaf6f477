"""Simulator speed: one stand against rotorpy, and the batched stands of sim.batch.

Measured side by side in one run, all at a 1 kHz step:

* one stand, closed loop as the lockstep dry run wires it with ideal sensors: ``control_step``
  (Eq. 14 + allocation), the ESC twin ``Stand.command_thrust`` and ``Stand.advance`` (motor lag,
  BEMT rotors with flapping in edgewise wind, RKMK4 plant); also each part alone, and the wind
  field (steady + gust train + Dryden) per query;
* rotorpy (PyPI), timed in a subprocess of its own virtual environment
  ``benchmarks/.venv-rotorpy`` (created on first use with ``python -m venv`` and
  ``pip install rotorpy``): ``Multirotor.step(state, control, t_step)`` with a constant
  ``cmd_motor_speeds`` control (its default solve_ivp RK45 integrator, aero on, Crazyflie
  parameters) and ``SE3Control.update`` on a hover trajectory;
* the compiled single stand ``sim.fast.FastStand`` (numba; the same closed loop as the first
  item, checked against it in tests/test_fast.py), timed after its kernels are loaded and warmed
  up: ``FastStand.step`` (one closed-loop step per Python call, as rotorpy's step is called) and
  ``FastStand.run`` (the step loop inside the kernel); also what importing ``sim.fast`` costs
  with numba's cache and cold (a subprocess with an empty ``NUMBA_CACHE_DIR``);
* ``sim.batch.BatchStand.step`` (controller + rotors + plant) at N = 1, 100, 1000, in rotor-steps
  per second (N x 4 per step) against the 5M/s target.

Ratios are rotorpy's closed-loop step time (``Multirotor.step`` + ``SE3Control.update``) over
ours, against the 100x target. Where numba cannot be imported (``pip install 'numba>=0.60'``)
the compiled figures are reported as not measured.

Set ``FLOWRIG_BENCH_ROTORPY=0`` to skip rotorpy (no venv is created then).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from control.geometric import ControllerParams, ControllerState, Setpoint, control_step
from control.so3 import axis_angle
from rig.runtime import control_model
from sim.batch import BatchStand
from sim.params import StandParams
from sim.stand import InitialCondition, Stand
from sim.wind import DrydenConfig, GustConfig, SteadyWind, WindConfig, build_wind

DT_S = 1e-3
ROTORPY_VENV = Path(__file__).resolve().parent / ".venv-rotorpy"
BATCH_TARGET_ROTOR_STEPS_S = 5e6
RATIO_TARGET = 100.0

# Runs inside the rotorpy venv; prints one JSON line.
_ROTORPY_SCRIPT = r"""
import importlib.metadata, json, sys, time
import numpy as np
from rotorpy.vehicles.multirotor import Multirotor
from rotorpy.vehicles.crazyflie_params import quad_params
from rotorpy.controllers.quadrotor_control import SE3Control
from rotorpy.trajectories.hover_traj import HoverTraj

dt = float(sys.argv[1])
n = int(sys.argv[2])
vehicle = Multirotor(quad_params)  # defaults: aero=True, solve_ivp RK45
w_hover = float(np.sqrt(quad_params["mass"] * 9.81 / (4.0 * quad_params["k_eta"])))
control = {"cmd_motor_speeds": np.full(4, w_hover)}
controller = SE3Control(quad_params)
traj = HoverTraj()

def initial(wind, w):
    return {
        "x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.array(w), "wind": np.array(wind), "rotor_speeds": np.full(4, w_hover),
    }

def best(fn, n, repeats=3):
    for _ in range(max(5, n // 10)):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return min(out)

state = {}
def plant():
    state["s"] = vehicle.step(state["s"], control, dt)

# hover in still air, and in 5 m/s wind with small body rates (as our stand's case)
state["s"] = initial([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
step_still_s = best(plant, n)
state["s"] = initial([5.0, 0.0, 0.0], [0.05, -0.02, 0.01])
step_wind_s = best(plant, n)

t = [0.0]
def ctl():
    t[0] += dt
    controller.update(t[0], state["s"], traj.update(t[0]))

update_s = best(ctl, 10 * n)
print(json.dumps({
    "version": importlib.metadata.version("rotorpy"),
    "python": sys.version.split()[0],
    "step_still_s": step_still_s,
    "step_wind_s": step_wind_s,
    "update_s": update_s,
}))
"""


def _best_per_call(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Best over ``repeats`` blocks of ``n`` calls of the mean time per call [s]."""
    for _ in range(max(10, n // 10)):
        fn()
    best = math.inf
    pc = time.perf_counter
    for _ in range(repeats):
        t0 = pc()
        for _ in range(n):
            fn()
        best = min(best, (pc() - t0) / n)
    return best


def _line(name: str, per_call_s: float, unit: str = "steps/s") -> str:
    return f"  {name:<58} {per_call_s * 1e6:9.2f} us  {1.0 / per_call_s:12,.0f} {unit}"


def _wind_line() -> str:
    """``WindField.velocity_W`` of steady wind + a gust train + Dryden turbulence, called at
    successive 1 ms times (as a run queries it), per call."""
    cfg = WindConfig(
        steady=SteadyWind((1.0, 0.0, 0.0)),
        dryden=DrydenConfig(enabled=True),
        gust=(GustConfig(5.0, 1.0, 0.5, 3, 0.2),),
    )
    f = build_wind(cfg, np.random.default_rng(0), 20.0, 1e-3).velocity_W
    ts = itertools.cycle([k * 1e-3 for k in range(20_000)])  # the 20 s the field holds
    per = _best_per_call(lambda: f(next(ts)), 20_000)
    return _line("wind: velocity_W, steady + gust train + Dryden", per, "calls/s")


# --- one stand --------------------------------------------------------------------------------


def _single_stand() -> tuple[Stand, Callable[[], None], dict[str, Callable[[], object]]]:
    p = StandParams()
    wind = build_wind(
        WindConfig(steady=SteadyWind((5.0, 0.0, 0.0))), np.random.default_rng(0), 10.0
    )
    stand = Stand(p, InitialCondition((1.0, 1.0, 0.0, 10.0), (0.5, -0.2, 0.1)), wind=wind)
    stand.release()
    model = control_model(p)
    params = ControllerParams()
    sp = Setpoint.hold()
    cs = [ControllerState()]
    k_speed = p.nominal_thrust_N / stand.hover_speed_rad_s**2  # still-air T = k ω² (BEMT)

    def full() -> None:
        out, cs[0] = control_step(
            stand.state.R, stand.state.omega, sp, (0.0, 0.0, 0.0), model, params, cs[0], DT_S
        )
        stand.command_thrust(out.thrust_N)
        stand.advance(DT_S)

    def full_closed_form() -> None:
        out, cs[0] = control_step(
            stand.state.R, stand.state.omega, sp, (0.0, 0.0, 0.0), model, params, cs[0], DT_S
        )
        T = out.thrust_N
        stand.command_speed(tuple(math.sqrt(t / k_speed) if t > 0.0 else 0.0 for t in T))
        stand.advance(DT_S)

    plant_state = stand.state.copy()
    parts: dict[str, Callable[[], object]] = {
        "control_step (Eq. 14 + allocation)": lambda: control_step(
            stand.state.R, stand.state.omega, sp, (0.0, 0.0, 0.0), model, params, cs[0], DT_S
        ),
        "Stand.command_thrust (ESC twin: thrust -> speed)": lambda: stand.command_thrust(
            (1.3, 1.31, 1.29, 1.3)
        ),
        "Stand.advance (motor lag + BEMT/flapping + plant)": lambda: stand.advance(DT_S),
        "AttitudePlant.step (RKMK4)": lambda: stand.plant.step(
            plant_state, (1e-4, -2e-4, 0.0), DT_S
        ),
        "full step, thrust -> speed in closed form (command_speed)": full_closed_form,
    }
    return stand, full, parts


# --- compiled single stand ---------------------------------------------------------------------

# Runs in a subprocess with an empty numba cache: the cost of the first import ever.
_COLD_COMPILE_SCRIPT = r"""
import time
import numba, sim.stand, control.geometric, sim.wind  # imported first: not compile time
t0 = time.perf_counter()
import sim.fast
print(time.perf_counter() - t0)
"""


def _cold_compile_s() -> tuple[float | None, str]:
    """Seconds to import sim.fast with an empty numba cache (compiles every kernel)."""
    with tempfile.TemporaryDirectory(prefix="flowrig-numba-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        try:
            r = subprocess.run(
                [sys.executable, "-c", _COLD_COMPILE_SCRIPT],
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
                env=env,
            )
        except (OSError, subprocess.TimeoutExpired) as err:
            return None, str(err)
    if r.returncode != 0:
        return None, (r.stdout + r.stderr).strip()[-300:]
    return float(r.stdout.strip().splitlines()[-1]), ""


def bench_compiled() -> tuple[list[str], float | None, float | None]:
    """Report lines, and the time per step [s] of FastStand.step and FastStand.run."""
    t0 = time.perf_counter()
    try:
        import numba
    except ImportError as err:
        return (
            [f"compiled single stand: NOT MEASURED: {err} (pip install 'numba>=0.60')"],
            None,
            None,
        )
    t_numba = time.perf_counter() - t0
    t0 = time.perf_counter()
    from sim.fast import FastStand

    t_import = time.perf_counter() - t0
    p = StandParams()
    wind = build_wind(
        WindConfig(steady=SteadyWind((5.0, 0.0, 0.0))), np.random.default_rng(0), 10.0
    )
    fast = FastStand(p, InitialCondition((1.0, 1.0, 0.0, 10.0), (0.5, -0.2, 0.1)), wind=wind)
    n_run = 10000

    def one() -> None:
        fast.step(DT_S)

    def block() -> None:
        fast.run(n_run, DT_S, record=False)

    step_s = _best_per_call(one, 20000)
    run_s = _best_per_call(block, 3) / n_run
    cold, why = _cold_compile_s()
    lines = [
        f"compiled single stand, sim.fast.FastStand (numba {numba.__version__}), same case:",
        f"  {'import numba':<58} {t_numba:9.2f} s",
        f"  {'import sim.fast (kernels loaded from numba cache)':<58} {t_import:9.2f} s",
        f"  {'import sim.fast, cold (empty NUMBA_CACHE_DIR: compile)':<58} "
        + (f"{cold:9.2f} s" if cold is not None else f"NOT MEASURED: {why}"),
        _line("FastStand.step: one closed-loop step per Python call", step_s),
        _line(f"FastStand.run({n_run}): per step, loop inside the kernel", run_s),
    ]
    return lines, step_s, run_s


# --- rotorpy ------------------------------------------------------------------------------------


def _venv_python() -> Path:
    return ROTORPY_VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _ensure_rotorpy() -> tuple[Path | None, str]:
    """The venv's python with rotorpy importable, or None and why not."""
    py = _venv_python()
    if py.exists() and _run([str(py), "-c", "import rotorpy"], 120)[0] == 0:
        return py, "existing venv"
    if not py.exists():
        rc, out = _run([sys.executable, "-m", "venv", str(ROTORPY_VENV)], 300)
        if rc != 0:
            return None, f"python -m venv failed: {out.strip()[-300:]}"
    rc, out = _run([str(py), "-m", "pip", "install", "--quiet", "rotorpy"], 1800)
    if rc != 0:
        return None, f"pip install rotorpy failed: {out.strip()[-300:]}"
    return py, "installed into a new venv"


def _run(cmd: list[str], timeout_s: float) -> tuple[int, str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as err:
        return 1, str(err)
    return r.returncode, r.stdout + r.stderr


def _rotorpy_timing(n: int = 300) -> tuple[dict[str, float | str] | None, str]:
    if os.environ.get("FLOWRIG_BENCH_ROTORPY", "1") == "0":
        return None, "skipped (FLOWRIG_BENCH_ROTORPY=0)"
    py, how = _ensure_rotorpy()
    if py is None:
        return None, how
    rc, out = _run([str(py), "-c", _ROTORPY_SCRIPT, str(DT_S), str(n)], 900)
    if rc != 0:
        return None, f"timing script failed: {out.strip()[-400:]}"
    try:
        result: dict[str, float | str] = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None, f"unreadable output from the timing script: {out[-300:]!r}"
    return result, how


# --- batched ------------------------------------------------------------------------------------


def _batch(n: int, seed: int = 0) -> BatchStand:
    """N stands of a sweep: tilts up to 15 deg, body rates, gains and edgewise winds vary."""
    rng = np.random.default_rng(seed)
    R0 = np.stack(
        [axis_angle(rng.normal(size=3), math.radians(rng.uniform(0.0, 15.0))) for _ in range(n)]
    )
    speed = rng.uniform(0.0, 10.0, n)
    heading = rng.uniform(0.0, 2.0 * math.pi, n)
    wind = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(n)], axis=1)
    return BatchStand(
        StandParams(),
        n,
        k_R=rng.uniform(200.0, 600.0, n),
        k_Omega=rng.uniform(20.0, 60.0, n),
        R0=R0,
        omega0=rng.normal(0.0, 0.3, (n, 3)),
        wind=wind,
    )


def bench_batch(sizes: tuple[int, ...] = (1, 100, 1000)) -> tuple[list[str], list[float]]:
    """Report lines, and the time per step [s] at each of ``sizes``."""
    per_steps: list[float] = []
    lines = ["batched stands, sim.batch.BatchStand.step (controller + rotors + plant), 1 kHz:"]
    for n in sizes:
        b = _batch(n)

        def step(b: BatchStand = b) -> None:
            b.step(DT_S)

        per_step = _best_per_call(step, 300 if n >= 1000 else 1000)
        per_steps.append(per_step)
        rate = 4 * n / per_step
        lines.append(
            f"  N = {n:<5} {per_step * 1e6:9.1f} us/step  {rate:14,.0f} rotor-steps/s"
            f"   {rate / BATCH_TARGET_ROTOR_STEPS_S:6.2f}x the 5M/s target"
            f"   (sim.rotor fallbacks {b.rotor.fallbacks}, stands redone {b.rotor.patched})"
        )
    return lines, per_steps


# --- the suite ----------------------------------------------------------------------------------


def _verdict(ratio: float) -> str:
    return "met" if ratio >= RATIO_TARGET else "NOT met"


def run() -> list[str]:
    stand, full, parts = _single_stand()
    lines = [
        "one stand, 1 kHz, BEMT rotors with flapping, 5 m/s edgewise wind, ideal sensors:",
    ]
    for name, fn in parts.items():
        lines.append(_line(name, _best_per_call(fn, 2000)))
    lines.append(_wind_line())
    ours = _best_per_call(full, 3000)
    advance = _best_per_call(lambda: stand.advance(DT_S), 3000)
    lines.append(_line("full step: control_step + command_thrust + advance", ours))

    compiled_lines, fast_step, fast_run = bench_compiled()
    lines.extend(compiled_lines)
    batch_lines, batch_per_step = bench_batch()
    rp, how = _rotorpy_timing()
    if rp is None:
        lines.append(f"rotorpy: NOT MEASURED: {how}")
        lines.append(f"  ours alone: {1.0 / ours:,.0f} steps/s (no ratio)")
    else:
        still, windy = float(rp["step_still_s"]), float(rp["step_wind_s"])
        update_s = float(rp["update_s"])
        step_s = min(still, windy)  # the faster of the two: the ratio is not flattered
        lines.append(
            f"rotorpy {rp['version']} (Python {rp['python']}, venv {ROTORPY_VENV.name}, {how}),"
            " Crazyflie params, aero on:"
        )
        lines.append(_line("Multirotor.step, const. cmd_motor_speeds, hover, still air", still))
        lines.append(_line("Multirotor.step, const. cmd_motor_speeds, 5 m/s wind", windy))
        lines.append(_line("SE3Control.update, HoverTraj", update_s, "calls/s"))
        lines.append(_line("step (faster of the two) + update", step_s + update_s))
        rp_loop = step_s + update_s
        lines.append(
            f"closed loop at 1 kHz, side by side (ratio = rotorpy step + update / ours; "
            f"target {RATIO_TARGET:.0f}x):"
        )
        rows: list[tuple[str, float | None]] = [
            ("rotorpy: Multirotor.step + SE3Control.update", rp_loop),
            ("pure Python: control_step + command_thrust + advance", ours),
            ("compiled: FastStand.step (per Python call)", fast_step),
            ("compiled: FastStand.run (loop in the kernel)", fast_run),
        ]
        for name, per in rows:
            if per is None:
                lines.append(f"  {name:<54} NOT MEASURED (numba missing)")
                continue
            ratio = rp_loop / per
            tail = "" if per == rp_loop else f"  {ratio:8.1f}x  {_verdict(ratio)}"
            lines.append(f"  {name:<54} {per * 1e6:9.2f} us {1.0 / per:12,.0f} steps/s{tail}")
        lines.append(
            f"ratio, closed loop (rotorpy step + update) / (our full step): {rp_loop / ours:7.1f}x"
            f"   (target {RATIO_TARGET:.0f}x: {_verdict(rp_loop / ours)})"
        )
        if fast_step is not None:
            lines.append(
                f"ratio, closed loop (rotorpy step + update) / (FastStand.step):  "
                f"{rp_loop / fast_step:7.1f}x   (target {RATIO_TARGET:.0f}x: "
                f"{_verdict(rp_loop / fast_step)})"
            )
        lines.append(
            f"ratio, plant only (Multirotor.step / Stand.advance):            "
            f"{step_s / advance:7.1f}x"
        )
        lines.append(
            f"ratio, per stand-step, batched N = 1000 (rotorpy step + update) / "
            f"(BatchStand.step / 1000): {rp_loop / (batch_per_step[-1] / 1000):,.0f}x"
        )
    lines.extend(batch_lines)
    return lines
