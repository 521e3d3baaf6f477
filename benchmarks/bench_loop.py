"""The control loop: one tick of estimator + controller + allocation, lockstep dry runs with the
in-memory and the wire-level twins (in this process, and `rig sim` in a new one as it is run),
a re-run of a log, and the report of a 60 s log."""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import Timing, time_call
from control.estimator import ProbeReading, WindEstimator
from control.geometric import ControllerParams, ControllerState, Setpoint, control_step
from control.so3 import axis_angle
from rig.config import RigConfig, from_dict
from rig.dryrun import feedforward_for, probe_models, run_lockstep
from rig.runtime import control_model


def bench_tick() -> list[Timing]:
    cfg = RigConfig()
    model = control_model(cfg.plant)
    params = ControllerParams()
    R = axis_angle([1.0, 1.0, 0.0], 0.2)
    w = np.array([0.5, -0.2, 0.1])
    sp = Setpoint.hold()
    st = ControllerState()
    est = WindEstimator(probe_models(cfg), cfg.estimator)
    ff = feedforward_for(cfg.plant)
    k = [0]
    dt = 1.0 / 800.0

    def tick() -> None:
        # The loop's per-tick work: every 8th tick the four probes deliver (100 Hz at 800 Hz).
        k[0] += 1
        t = k[0] * dt
        readings = (
            [ProbeReading(i, t, 30.0 * (1 if i == 0 else -1 if i == 1 else 0.1)) for i in range(4)]
            if k[0] % 8 == 0
            else []
        )
        e = est.update(t, readings, (0.5, -0.2, 0.1))
        M = ff.moment(e.wind_B_m_s)
        control_step(R, w, sp, M, model, params, st, dt)

    return [
        time_call(
            "controller tick (Eq. 14 + allocation)",
            lambda: control_step(R, w, sp, (0.0, 0.0, 0.0), model, params, st, dt),
            n=20000,
        ),
        time_call("estimator + feed-forward + controller tick", tick, n=20000),
    ]


def bench_wind_before_command() -> list[str]:
    """The wind a real-time tick needs before its command (the probes were fused between
    ticks): the whole no-sample update, its path before, against ``wind_at``, the mean alone
    (the update follows the command)."""
    cfg = RigConfig()
    est = WindEstimator(probe_models(cfg), cfg.estimator)
    w = (0.5, -0.2, 0.1)
    est.update(0.0, [ProbeReading(i, 0.0, 30.0) for i in range(4)], w)
    t = [0.0]
    dt = 1.0 / 800.0

    def update() -> None:
        t[0] += dt
        est.update(t[0], (), w)

    def wind_at() -> None:
        t[0] += dt  # the filter stays where it was: each call predicts a step further
        est.wind_at(t[0], w)

    def both() -> None:
        t[0] += dt
        est.wind_at(t[0], w)
        est.update(t[0], (), w)

    old = time_call("wind before the command: update(t, (), w)", update, n=20000)
    new = time_call("wind before the command: wind_at(t, w)", wind_at, n=20000)
    est.update(t[0], (), w)
    total = time_call("  the tick's total: wind_at, then update", both, n=20000)
    return [
        old.line(),
        new.line(),
        total.line(),
        f"{'  = before the command, speed-up':<44} {old.median_us / new.median_us:9.2f}x",
    ]


def _memory(cfg: RigConfig) -> RigConfig:
    """The same configuration with the in-memory twins."""
    devices = from_dict({"devices": {r: {"driver": "memory"} for r in ("imu", "probes", "escs")}})
    return replace(cfg, devices=devices.devices)


def bench_lockstep(duration_s: float = 10.0) -> tuple[list[str], Path]:
    wire = RigConfig()
    mem = _memory(wire)
    lines = []
    tmp = Path(tempfile.mkdtemp(prefix="flowrig-bench-"))
    keep = tmp / "wire.mcap"
    for label, cfg in (("memory twins", mem), ("wire twins", wire)):
        for rec in (False, True):
            log = None if not rec else keep if cfg is wire else tmp / "memory.mcap"
            s = asyncio.run(run_lockstep(cfg, duration_s, log))
            lines.append(
                f"lockstep dry run, {label:<12} {'MCAP log' if rec else 'no log':<8}"
                f" {s.ticks / s.wall_s:9,.0f} ticks/s  {s.realtime_factor:6.1f}x real time"
                f"  (target 10x)"
            )
    lines += _fresh_process_lines(duration_s, tmp)
    return lines, keep


# The fastest configuration: the in-memory twins and the compiled plant (numba).
_FAST_TOML = """
[sim]
plant_core = "compiled"
[devices.imu]
driver = "memory"
[devices.probes]
driver = "memory"
[devices.escs]
driver = "memory"
"""


def _fresh_process_lines(duration_s: float, tmp: Path, repeats: int = 3) -> list[str]:
    """`rig sim` as it is run, a new process each time (its I/O process starts while the stand
    is built), on the in-memory twins with the compiled plant, without and with a log; the
    median of ``repeats`` runs, alternating."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return ["rig sim, memory twins + compiled plant: not measured (no numba)"]
    cfg = tmp / "fast.toml"
    cfg.write_text(_FAST_TOML)
    got: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for rec in (False, True):
            where = ["--log", str(tmp / "fast.mcap")] if rec else ["--no-log"]
            cmd = [sys.executable, "-m", "rig", "sim", "--config", str(cfg), "--json"]
            p = subprocess.run(
                [*cmd, "--duration", f"{duration_s:g}", *where],
                capture_output=True,
                text=True,
                cwd=tmp,
                check=False,
            )
            if p.returncode != 0:
                return [
                    f"rig sim, memory twins + compiled plant: failed ({p.stderr.strip()[-200:]})"
                ]
            got[rec].append(json.loads(p.stdout.strip().splitlines()[-1])["realtime_factor"])
    return [
        f"rig sim (a new process), memory twins + compiled plant,"
        f" {'MCAP log' if rec else 'no log':<8} {statistics.median(got[rec]):6.1f}x real time"
        f"  (median of {repeats}; target 10x)"
        for rec in (False, True)
    ]


def bench_rerun_and_report(log: Path) -> list[str]:
    from rig.replay import rerun
    from rig.report import report

    out = []
    # The re-run (rig replay --rerun): without and with a new log, on the compiled kernel
    # (numba; the new log built by rig.rerun_log) and on the Python fast path (the new log by
    # the recorder's I/O process); and, in the same run, both through the full Loop (devices,
    # asyncio, Loop.process), the reference.
    new = log.with_suffix(".rerun.mcap")
    runs: tuple[tuple[str, dict[str, Any]], ...] = (
        ("no new log, compiled kernel", dict(out=None)),
        ("no new log, Python", dict(out=None, compiled=False)),
        ("new log, compiled kernel", dict(out=new)),
        ("new log, Python", dict(out=new, compiled=False)),
        ("no new log, via Loop", dict(out=None, fast=False)),
        ("new log, via Loop", dict(out=new, fast=False)),
    )
    # Untimed first: on a fresh install numba compiles the kernels of a new log on first use
    # (a few seconds, once; its cache keeps them), which is not what a re-run costs.
    asyncio.run(rerun(log, out=new))
    for label, kw in runs:
        r = asyncio.run(rerun(log, **kw))
        n = r.ticks / 800
        us = r.wall_s / r.ticks * 1e6
        out.append(
            f"re-run of a {n:.0f} s log, {label:<28} {r.realtime_factor:6.1f}x real time"
            f"  {us:6.1f} us/tick  engine {r.engine:<8} (target 50x)"
        )
    # A 60 s log for the report figure, and its re-runs.
    long = log.with_name("long.mcap")
    asyncio.run(run_lockstep(RigConfig(), 60.0, long))
    long_new = long.with_suffix(".rerun.mcap")
    long_runs: tuple[tuple[str, dict[str, Any]], ...] = (
        ("no new log, compiled kernel", dict(out=None)),
        ("no new log, Python", dict(out=None, compiled=False)),
        ("new log, compiled kernel", dict(out=long_new)),
        ("new log, Python", dict(out=long_new, compiled=False)),
    )
    for label, kw in long_runs:
        # the compiled ones (about a second each) three times: the median, and the range
        repeats = 1 if kw.get("compiled") is False else 3
        got = [asyncio.run(rerun(long, **kw)) for _ in range(repeats)]
        r = sorted(got, key=lambda x: x.realtime_factor)[len(got) // 2]
        spread = (
            f"  (median of {repeats}: {min(x.realtime_factor for x in got):.1f}"
            f"-{max(x.realtime_factor for x in got):.1f}x)"
            if repeats > 1
            else ""
        )
        out.append(
            f"re-run of a 60 s log, {label:<28} {r.realtime_factor:6.1f}x real time"
            f"  {r.wall_s / r.ticks * 1e6:6.1f} us/tick  engine {r.engine:<8} (target 50x)" + spread
        )
    # What the kernel's module costs a fresh process to load (numba and its cached kernels):
    # `rig replay --rerun --no-log` pays it once, outside the re-run's own wall time.
    code = (
        "import time; t = time.perf_counter(); import control.compiled;"
        " print(f'{time.perf_counter() - t:.2f}')"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    loaded = p.stdout.strip() or p.stderr.strip().splitlines()[-1]
    out.append(f"loading control.compiled in a new process  {loaded} s")
    t = time.perf_counter()
    report([long], long.parent / "report")
    took = time.perf_counter() - t
    out.append(f"report of a 60 s log                    {took:6.2f} s (target <= 10 s)")
    # As a user runs it: `rig report` in a new process, its imports (matplotlib) included.
    cmd = [sys.executable, "-m", "rig", "report", str(long), "--out", str(long.parent / "rep2")]
    t = time.perf_counter()
    subprocess.run(cmd, capture_output=True, check=True)
    took = time.perf_counter() - t
    out.append(f"rig report of a 60 s log, new process   {took:6.2f} s (target <= 10 s)")
    return out


def run() -> list[str]:
    lines = [t.line() for t in bench_tick()]
    lines += bench_wind_before_command()
    lock, log = bench_lockstep(float(os.environ.get("FLOWRIG_BENCH_LOCKSTEP_S", "10")))
    lines += lock
    lines += bench_rerun_and_report(log)
    return lines
