"""The plant core of dry runs: ``sim.plant_core = "python"`` against ``"compiled"``.

Measured side by side in one run:

* one plant step, ``Stand.advance`` against ``sim.fast.CompiledStand.advance`` (motor lag, BEMT
  rotors with flapping, RKMK4), released, 5 m/s edgewise wind, the motors commanded to hover,
  at the dry run's step (1 / loop.rate_hz);
* the lockstep dry run (``rig.dryrun.run_lockstep``, as ``rig sim`` runs it, without a log so
  that the I/O process does not compete for the two cores) on the default configuration, for
  the in-memory twins (``driver = "memory"`` for the three device roles) and the wire-level
  twins (the shipped rig.toml: the real drivers on the VN-100 and DroneCAN bytes): its real-time
  factor (simulated seconds over wall seconds, warm-up included in the wall time as ``rig sim``
  reports it), and the same over the process's CPU time, which other jobs on the machine
  disturb much less than the wall time.

The runs are interleaved (python, compiled, python, compiled, ...) so that load from other jobs
falls on both cores alike; each figure is the median over the repeats, and the ratio is
compiled over python of the medians. ``FLOWRIG_BENCH_CORE_S`` sets the simulated length of each
run (default 5 s), ``FLOWRIG_BENCH_CORE_REPEATS`` the repeats (default 3). Without numba the
compiled figures are reported as not measured.
"""

from __future__ import annotations

import asyncio
import gc
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.common import time_call
from rig.config import RigConfig, from_dict
from rig.dryrun import run_lockstep
from sim.params import StandParams
from sim.stand import InitialCondition, Stand
from sim.wind import SteadyWind, WindConfig, build_wind

MEMORY_DEVICES: dict[str, Any] = {r: {"driver": "memory"} for r in ("imu", "probes", "escs")}


def _stand(cls: type[Stand], dt: float) -> Stand:
    p = StandParams()
    wind = build_wind(
        WindConfig(steady=SteadyWind((5.0, 0.0, 0.0))), np.random.default_rng(0), 10.0, dt
    )
    stand = cls(p, InitialCondition((1.0, 1.0, 0.0, 10.0), (0.5, -0.2, 0.1)), wind=wind)
    stand.release()
    stand.command_thrust((p.nominal_thrust_N,) * 4)
    return stand


def _advance(stand: Stand, dt: float) -> Callable[[], None]:
    def step() -> None:
        stand.advance(dt)

    return step


def _step_timings(compiled: type[Stand] | None, dt: float) -> list[str]:
    classes: list[tuple[str, type[Stand]]] = [("python: Stand.advance", Stand)]
    if compiled is not None:
        classes.append(("compiled: CompiledStand.advance", compiled))
    lines = [f"one plant step ({dt * 1e6:.0f} us simulated), 5 m/s edgewise wind:"]
    medians: list[float] = []
    for name, cls in classes:
        t = time_call(f"  {name}", _advance(_stand(cls, dt), dt), n=3000, warmup=300)
        medians.append(t.median_us)
        lines.append(t.line())
    if len(medians) == 2:
        lines.append(f"  ratio python / compiled (median): {medians[0] / medians[1]:.1f}x")
    return lines


def _rtf(cfg: RigConfig, duration_s: float) -> tuple[float, float]:
    """Real-time factor of one run: over its wall time (as ``rig sim`` reports it) and over the
    CPU time of this process (every thread; the run has no other process without a log)."""
    gc.collect()
    cpu0 = time.process_time()
    s = asyncio.run(run_lockstep(cfg, duration_s, None))
    cpu = time.process_time() - cpu0
    return s.realtime_factor, s.sim_s / cpu


def run() -> list[str]:
    duration_s = float(os.environ.get("FLOWRIG_BENCH_CORE_S", "5"))
    repeats = max(1, int(os.environ.get("FLOWRIG_BENCH_CORE_REPEATS", "3")))
    compiled: type[Stand] | None
    t0 = time.perf_counter()
    try:
        from sim.fast import CompiledStand
    except ImportError as err:
        compiled, why = None, str(err)
    else:
        compiled, why = CompiledStand, ""
    import_s = time.perf_counter() - t0
    cores = ["python"] + (["compiled"] if compiled is not None else [])
    base = RigConfig()
    dt = 1.0 / base.loop.rate_hz
    lines = _step_timings(compiled, dt)
    if compiled is None:
        lines.append(f"  compiled: NOT MEASURED: {why}")
    else:
        lines.append(f"  (importing sim.fast, numba's cache warm: {import_s:.2f} s)")

    lines.append(
        f"lockstep dry run, default config, no log, {duration_s:g} s simulated + "
        f"{base.sim.warmup_s:g} s warm-up, {base.loop.rate_hz:g} Hz; real-time factor, median "
        f"of {repeats}:"
    )
    for twins, devices in (("memory twins", MEMORY_DEVICES), ("wire twins", None)):
        cfgs = {
            core: from_dict(
                {"sim": {"plant_core": core}, **({"devices": devices} if devices else {})}
            )
            for core in cores
        }
        for cfg in cfgs.values():  # first use of each code path, not timed
            _rtf(cfg, 0.05)
        rtf: dict[str, list[float]] = {core: [] for core in cores}
        rtf_cpu: dict[str, list[float]] = {core: [] for core in cores}
        for _ in range(repeats):
            for core in cores:
                wall, cpu = _rtf(cfgs[core], duration_s)
                rtf[core].append(wall)
                rtf_cpu[core].append(cpu)
        med = {core: statistics.median(v) for core, v in rtf.items()}
        med_cpu = {core: statistics.median(v) for core, v in rtf_cpu.items()}
        for core in cores:
            runs = ", ".join(f"{x:.2f}" for x in rtf[core])
            lines.append(
                f"  {twins:<13} {core:<9} {med[core]:6.2f}x real time (wall; runs: {runs}),"
                f" {med_cpu[core]:6.2f}x per CPU second"
            )
        if compiled is not None:
            lines.append(
                f"  {twins:<13} ratio compiled / python: {med['compiled'] / med['python']:.2f}x"
                f" wall, {med_cpu['compiled'] / med_cpu['python']:.2f}x CPU"
            )
        else:
            lines.append(f"  {twins:<13} compiled: NOT MEASURED: {why}")
    return lines
