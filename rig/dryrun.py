"""Dry runs: the simulated stand with device twins, in lockstep.

A run has a warm-up, as on the physical stand: the stand is held at R(0) while the devices
stream, the supervisor runs its preflight, arms (a dry run is an explicit request) and, at
release, goes ACTIVE. t = 0 is the release; warm-up messages carry negative times.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from control.aero import FlappingTable, FlowFeedForward
from control.estimator import CalibrationError, WindEstimator, ZeroCalibrator
from control.probes import ProbeModel
from drivers.base import Clock, ManualClock
from drivers.errors import DeviceTimeout
from drivers.registry import DeviceContext
from drivers.twins import WireTwins
from rig.config import RigConfig, config_hash, to_dict
from rig.errors import ConfigError, SupervisorError
from rig.faults import FaultInjector
from rig.iosink import InlineSink, ProcessSink, Sink, SinkError
from rig.preflight import preflight
from rig.runtime import Loop, build_devices, setpoint_from
from rig.scenario import Scenario
from rig.supervisor import Mode
from sim import flapping
from sim.params import StandParams
from sim.stand import Stand
from sim.wind import WindField, build_wind


@dataclass(frozen=True, slots=True)
class RunSummary:
    ticks: int
    sim_s: float
    wall_s: float
    realtime_factor: float
    peak_error_deg: float
    final_error_deg: float
    peak_thrust_N: tuple[float, float, float, float]
    log: str | None
    final_mode: str
    events: int
    steady_error_deg: float
    settle_time_s: float
    scenario: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "steady_error_deg": self.steady_error_deg,
            "settle_time_s": self.settle_time_s if math.isfinite(self.settle_time_s) else None,
            "ticks": self.ticks,
            "sim_s": self.sim_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.realtime_factor,
            "peak_error_deg": self.peak_error_deg,
            "final_error_deg": self.final_error_deg,
            "peak_thrust_N": list(self.peak_thrust_N),
            "log": self.log,
            "final_mode": self.final_mode,
            "events": self.events,
        }


LOCKSTEP_READ_TIMEOUT_S = 10.0
"""Real time a lockstep tick may wait for an intact frame the twin has sent."""


def default_log_path(cfg: RigConfig, kind: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(cfg.log.dir) / f"{cfg.rig.id}-{kind}-{stamp}"
    path = base.with_suffix(".mcap")
    n = 1
    while path.exists():
        path = Path(f"{base}-{n}.mcap")
        n += 1
    return path


# The module each recorded package is imported as, where its name differs.
_MODULES = {"eclipse-zenoh": "zenoh", "python-can": "can"}


def git_revision_started() -> Callable[[], str]:
    """Start the git call that :func:`_git_revision` makes; the function returned waits for
    it and gives the revision (a re-run reads its log meanwhile: the call takes 8-13 ms)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        # One git: "# branch.oid <sha>" (or "(initial)"), then a line per changed tracked file.
        proc = subprocess.Popen(
            ["git", "-C", str(root), "status", "--porcelain=v2", "--branch", "-uno"],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
    except OSError:
        return lambda: ""

    got: list[str] = []  # the answer, once read (a second call gives it again)

    def revision() -> str:
        if got:
            return got[0]
        try:
            out, _err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            out = ""
        rev, dirty = "", False
        for line in out.splitlines():
            if line.startswith("# branch.oid "):
                rev = line.split()[2]
                rev = "" if rev == "(initial)" else rev
            elif line and not line.startswith("#"):
                dirty = True
        got.append(f"{rev}{'+dirty' if dirty and rev else ''}")
        return got[0]

    return revision


def _git_revision() -> str:
    """The source tree's git revision (and "+dirty"), or "" outside a checkout."""
    return git_revision_started()()


def log_metadata(
    cfg: RigConfig, mode: str, revision: Callable[[], str] | None = None
) -> dict[str, dict[str, str]]:
    """What every log says about where it came from: versions, revision, configuration.
    ``revision``: the git revision's, from :func:`git_revision_started` (default: asked now)."""
    import json
    import platform
    from importlib import metadata as md

    from rig import __version__

    def version(pkg: str) -> str:
        # A loaded module's own __version__ where it has one (importlib.metadata parses the
        # package's METADATA file: 3-4 ms each here, a tenth of a 10 s re-run's write).
        mod = sys.modules.get(_MODULES.get(pkg, pkg))
        v = getattr(mod, "__version__", None)
        if isinstance(v, str) and v:
            return v
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return ""

    resolved = to_dict(cfg)  # (3 ms; once, not three times)
    return {
        "flowrig": {
            "version": __version__,
            "git_revision": _git_revision() if revision is None else revision(),
            "mode": mode,
            "rig_id": cfg.rig.id,
            "config_hash": config_hash(cfg, resolved),
            "time_base": "sim" if mode in ("lockstep", "rerun") else "epoch",
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
        "versions": {
            "python": platform.python_version(),
            **{
                p: version(p)
                for p in (
                    "numpy",
                    "scipy",
                    "mcap",
                    "eclipse-zenoh",
                    "python-can",
                    "dronecan",
                    "msgspec",
                )
            },
        },
        "plant": {k: json.dumps(v) for k, v in resolved["plant"].items()},
        "config": {"json": json.dumps(resolved, sort_keys=True)},
    }


def _attachments(cfg: RigConfig) -> dict[str, bytes]:
    if cfg.source not in ("(defaults)", "(dict)") and Path(cfg.source).is_file():
        return {"rig.toml": Path(cfg.source).read_bytes()}
    return {}


def recorder_options(
    cfg: RigConfig, mode: str, revision: Callable[[], str] | None = None
) -> dict[str, Any]:
    """What a run's :class:`rig.recorder.Recorder` is made with, wherever it records (the I/O
    process, an inline sink, the compiled re-run's log): the configured chunk size, frame
    rate and encoding, the run's metadata (:func:`log_metadata`) and attachments."""
    return {
        "chunk_size": cfg.log.chunk_size_bytes,
        "metadata": log_metadata(cfg, mode, revision),
        "attachments": _attachments(cfg),
        "tf_rate_hz": cfg.log.tf_rate_hz,
        "encoding": cfg.log.encoding,
    }


def open_sink(
    cfg: RigConfig,
    log_path: Path | None,
    mode: str,
    *,
    block: bool,
    inline: bool = False,
    bus: bool = False,
) -> Sink | None:
    """The sink of a run: an I/O process, or the caller's thread with ``inline``. With
    ``bus`` the I/O process also publishes on Zenoh and serves commands (interactive runs only:
    batch runs in parallel would contend for the bus port)."""
    if log_path is None and not bus:
        return None
    if inline:
        if log_path is None:
            return None
        return InlineSink.open(log_path, **recorder_options(cfg, mode))
    options = recorder_options(cfg, mode)
    # Live runs log epoch nanoseconds; lockstep runs log simulated time from 0.
    live = mode not in ("lockstep", "rerun")
    offset = time.time_ns() - time.monotonic_ns() if live else 0
    if live:
        # A live log's times less this are the host's CLOCK_MONOTONIC, on which the loop
        # stamps samples and commands: other records of that clock line up with the log (the
        # VN-100 twin's write times, FLOWRIG_TWIN_FRAME_TIMES; benchmarks/bench_latency.py).
        options["metadata"]["flowrig"]["log_time_minus_monotonic_ns"] = str(offset)
    return ProcessSink(
        log_path,
        **options,
        block_when_full=block,
        bus=cfg.bus if bus else None,
        rig_id=cfg.rig.id,
        log_time_offset_ns=offset,
    )


def feedforward_for(params: StandParams, k_beta: float | None = None) -> FlowFeedForward:
    """The Eq. 2 feed-forward with β_max(V), φ_D(V) tabulated from the flapping model."""
    speeds = np.linspace(0.0, 40.0, 81)
    beta, phi = flapping.flapping_table(params, speeds)
    table = FlappingTable(tuple(speeds.tolist()), tuple(beta.tolist()), tuple(phi.tolist()))
    return FlowFeedForward(table, params.hinge_spring_Nm_rad if k_beta is None else k_beta)


def probe_models(cfg: RigConfig) -> tuple[ProbeModel, ...]:
    return tuple(ProbeModel.from_geometry(p) for p in cfg.probe)


def stand_class(cfg: RigConfig) -> type[Stand]:
    """The simulated stand's class for ``sim.plant_core``: :class:`sim.stand.Stand`, or
    :class:`sim.fast.CompiledStand` (the same stand with its step in numba kernels).

    Raises ConfigError (before anything is opened or commanded) if the compiled core is
    configured and numba cannot be imported."""
    if cfg.sim.plant_core != "compiled":
        return Stand
    try:
        from sim.fast import CompiledStand
    except ImportError as err:
        cause = err.__cause__ if isinstance(err.__cause__, ImportError) else err
        missing = isinstance(cause, ModuleNotFoundError) and cause.name == "numba"
        why = "is not installed" if missing else f"cannot be imported ({cause})"
        where = f"{cfg.source}: " if cfg.source not in ("(defaults)", "(dict)") else ""
        raise ConfigError(
            f'{where}sim.plant_core: "compiled" needs numba, which {why}'.splitlines()[0],
            hint='pip install "numba>=0.60", or set sim.plant_core = "python"',
        ) from err
    return CompiledStand


def build_stand(cfg: RigConfig, rng: np.random.Generator, wind: WindField | None = None) -> Stand:
    """The simulated stand of ``cfg`` (its class from ``sim.plant_core``, see
    :func:`stand_class`), held (see the module docstring)."""
    world = stand_class(cfg)(
        cfg.plant,
        cfg.sim.initial,
        wind=wind,
        sensors=cfg.sensors,
        probes=probe_models(cfg),
        imu_rate_hz=cfg.loop.rate_hz,
        rng=rng,
        rotor_model=cfg.sim.rotor_model,
    )
    world.hold()
    return world


def build_twins(
    cfg: RigConfig, world: Any, clock: Clock, rng: np.random.Generator, *, slcan: bool = False
) -> WireTwins:
    """The wire-level twins of the configured devices, fed by ``world``."""
    return WireTwins(
        imu_options=cfg.devices.imu.options,
        probe_options=cfg.devices.probes.options,
        esc_options=cfg.devices.escs.options,
        probe_geometry=cfg.probe,
        world=world,
        clock=clock,
        rng=rng,
        faults=cfg.twins,
        slcan=slcan,
    )


def _discard(sink: Sink | None, log_path: Path | None) -> None:
    """Close the sink of a run that failed before its first tick, and remove its log (which
    holds no message)."""
    if sink is None:
        return
    with contextlib.suppress(SinkError):
        sink.close()
    if log_path is not None:
        with contextlib.suppress(OSError):
            log_path.unlink()


async def run_lockstep(
    cfg: RigConfig,
    duration_s: float,
    log_path: Path | None,
    *,
    scenario: Scenario | None = None,
    inline_sink: bool = False,
    monitor: Callable[[float, Loop], None] | None = None,
    monitor_every: int = 800,
) -> RunSummary:
    """A dry run in lockstep; see the module docstring. With a scenario, its configuration,
    setpoint schedule and faults are used (``cfg`` is then ignored). ``monitor(t_s, loop)`` is
    called every ``monitor_every`` ticks of the run proper (soak and campaign measurements)."""
    if scenario is not None:
        cfg = scenario.config
    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        raise ValueError(f"duration must be a positive number of seconds, got {duration_s}")
    clock = ManualClock(0)
    dt_ns = round(1e9 / cfg.loop.rate_hz)
    n_warm = max(1, round(cfg.sim.warmup_s * cfg.loop.rate_hz))
    root = np.random.default_rng(cfg.sim.seed)
    g_world, g_wind, g_dev = root.spawn(3)
    # The I/O process first: a new interpreter, whose imports then overlap with the build of
    # the stand (numba loading the plant's kernels) instead of competing with the run for the
    # two cores. A 10 s lockstep run with a log went from 9.6x to 10.5x real time (rig sim).
    sink = open_sink(cfg, log_path, "lockstep", block=True, inline=inline_sink)
    try:
        base_dir = Path(cfg.source).parent if Path(cfg.source).is_file() else None
        wind = build_wind(cfg.wind, g_wind, duration_s, 1.0 / cfg.loop.rate_hz, base_dir=base_dir)
        models = probe_models(cfg)
        world = build_stand(cfg, g_world, wind)
        twins = build_twins(cfg, world, clock, g_dev)
        ctx = DeviceContext(clock=clock, world=world, rng=g_dev, probe_geometry=cfg.probe)
        imu, probes, escs = build_devices(cfg, ctx, twins)
        estimator = WindEstimator(models, cfg.estimator)
        ff = feedforward_for(cfg.plant)
        injector = FaultInjector(twins, [p.name for p in cfg.probe], world)

        def dry_run_command(name: str, cmd: Any, t_s: float) -> str:
            if name == "fault":
                return injector.apply(t_s, cmd.device, cmd.kind, cmd.value, cmd.duration_s)
            world.add_gust(t_s, cmd.amplitude_m_s, cmd.duration_s, cmd.direction_W)
            return f"gust {cmd.amplitude_m_s:g} m/s for {cmd.duration_s:g} s"

        loop = Loop(
            cfg,
            imu,
            probes,
            escs,
            clock=clock,
            sink=sink,
            wind=estimator,
            feedforward=ff,
            truth_wind_B=world.relative_wind_B,
            dry_run=dry_run_command,
        )
        injector.loop = loop
        supervisor = loop.supervisor
        loop.set_time_origin(n_warm * dt_ns)
        loop.flush_every = 32
        n_ticks = max(1, round(duration_s * cfg.loop.rate_hz))
        sub = cfg.sim.substeps
        h = dt_ns * 1e-9 / sub
        # Zero the probes on the warm-up window (motors stopped, wind tunnel off), as
        # `rig calibrate probes` does on the physical stand.
        zero_cfg = replace(cfg.estimator, zero_window_s=0.8 * cfg.sim.warmup_s)
        zero = ZeroCalibrator(len(models), zero_cfg)
    except BaseException:
        _discard(sink, log_path)
        raise

    async def step() -> None:
        # Twins first (frames that are due go on the wire), then the tick reads them; the
        # ESC twins take the new command before the plant moves (no extra actuator delay).
        intact = twins.imu_intact_frames
        twins.step()
        if intact is not None and twins.imu_intact_frames == intact:
            loop.no_sample()  # the VN-100 twin sent nothing usable this tick (a fault)
            await asyncio.sleep(0)  # the driver's reopen timer runs while the IMU is away
        elif not getattr(imu, "connected", True):
            loop.no_sample()  # the port is down (unplugged): nothing can be read
            await asyncio.sleep(0)
        else:
            # An intact frame is on the line: wait for the driver to read it, however long the
            # machine takes (the run stays deterministic; the driver's own timeout just makes
            # us ask again); the bound only turns a broken link into an error, not a hang.
            deadline = time.monotonic() + LOCKSTEP_READ_TIMEOUT_S
            reconnects = getattr(imu, "reconnects", 0)
            while True:
                try:
                    await loop.tick()
                    break
                except DeviceTimeout as err:
                    if (
                        not getattr(imu, "connected", True)
                        or getattr(imu, "reconnects", 0) != reconnects
                    ):
                        # The port went down, or came back and the frame was sent before the
                        # driver had reopened it: this tick has no sample.
                        loop.no_sample()
                        break
                    if time.monotonic() > deadline:
                        raise DeviceTimeout(
                            "lockstep: the IMU driver did not deliver an intact frame within "
                            f"{LOCKSTEP_READ_TIMEOUT_S:g} s"
                        ) from err
        twins.apply_commands()
        for _ in range(sub):
            world.advance(h)
        clock.advance(dt_ns)

    wall0 = time.perf_counter()
    try:
        async with imu, probes, escs:
            seen: dict[int, int] = {}
            for _ in range(n_warm):
                await step()
                for ps in probes.latest():
                    if ps is not None and seen.get(ps.probe) != ps.seq:
                        seen[ps.probe] = ps.seq
                        zero.add(ps.probe, loop.t_s(ps.t_ns), ps.differential_pressure_Pa)
            zeroed = True
            try:
                loop.set_probe_offsets(zero.result(), source="warm-up window")
            except CalibrationError as err:
                zeroed = False
                supervisor.failsafe(loop.t_s(clock.now_ns()), f"probe zeroing failed: {err}")
            pf = preflight(
                cfg.supervisor,
                imu,
                cfg.loop.rate_hz,
                probes,
                cfg.devices.probes.options.rate_hz,
                zeroed,
                escs,
            )
            decision = supervisor.request_arm(loop.t_s(clock.now_ns()), pf, confirmed=True)
            if not decision.accepted:
                raise SupervisorError(f"dry run could not arm: {decision.reason}")
            world.release()
            supervisor.request_activate(loop.t_s(clock.now_ns()))
            pending_sp = list(scenario.setpoints) if scenario is not None else []
            pending_faults = list(scenario.faults) if scenario is not None else []
            for k in range(n_ticks):
                t_now = k * dt_ns * 1e-9
                while pending_sp and pending_sp[0].t_s <= t_now + 1e-12:
                    loop.set_setpoint(setpoint_from(pending_sp.pop(0).axis_angle_deg))
                while pending_faults and pending_faults[0].t_s <= t_now + 1e-12:
                    f = pending_faults.pop(0)
                    what = injector.apply(t_now, f.device, f.kind, f.value, f.duration_s)
                    supervisor.note(t_now, "fault", f"scheduled {what}")
                injector.step(t_now)
                await step()
                if monitor is not None and (k + 1) % monitor_every == 0:
                    monitor(t_now, loop)
            if supervisor.mode is Mode.ACTIVE:
                supervisor.request_idle(loop.t_s(clock.now_ns()))
            supervisor.request_disarm(loop.t_s(clock.now_ns()), "end of run")
            escs.stop()
            loop.flush_events(clock.now_ns())
    finally:
        twins.close()
        if sink is not None:
            sink.close()
    wall = time.perf_counter() - wall0
    s = loop.summary
    sim_s = n_ticks * dt_ns * 1e-9
    result = RunSummary(
        ticks=s.ticks,
        sim_s=sim_s,
        wall_s=wall,
        realtime_factor=sim_s / wall if wall > 0 else math.inf,
        peak_error_deg=s.peak_error_deg,
        final_error_deg=s.final_error_deg,
        peak_thrust_N=(
            s.peak_thrust_N[0],
            s.peak_thrust_N[1],
            s.peak_thrust_N[2],
            s.peak_thrust_N[3],
        ),
        log=str(log_path) if log_path is not None else None,
        final_mode=supervisor.mode.value,
        events=len(supervisor.events),
        steady_error_deg=s.steady_error_deg(),
        settle_time_s=s.settle_time_s(),
        scenario=scenario.source if scenario is not None else None,
    )
    s.close()  # its spool file, if the run was long (the figures stay)
    return result
