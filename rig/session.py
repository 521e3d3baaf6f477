"""Live sessions: `rig run` on the physical stand, `rig sim --realtime`, and `rig twin`.

A real-time dry run is the hardware path with the stand replaced by another process: ``rig
twin`` runs the simulated stand and its wire twins in real time, exposing the VN-100 on a pty
and the CAN bus as an SLCAN adapter on another pty. The rig process then opens those with the
real drivers (pyserial, python-can ``slcan``) exactly as it opens the hardware, so the timing
of the loop is measured on real bytes, and the simulator's CPU use never holds the control
process's GIL.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from control.estimator import CalibrationError, WindEstimator, ZeroCalibrator
from drivers.base import MonotonicClock
from drivers.errors import DriverUnavailable, RigError
from drivers.registry import DeviceContext
from rig.calibration import calibration_path, load_calibration, offsets_for
from rig.config import DevicesConfig, DeviceSpec, RigConfig, load_config
from rig.dryrun import (
    build_stand,
    build_twins,
    feedforward_for,
    open_sink,
    probe_models,
    stand_class,
)
from rig.faults import FaultInjector
from rig.iosink import SinkError
from rig.live import LiveResult, LiveRunner
from rig.preflight import preflight
from rig.rt import (
    apply_realtime_priority,
    cpus_awake,
    lock_memory,
    quiet_collector,
    twin_priority,
)
from rig.runtime import Loop, build_devices
from rig.supervisor import Mode, Supervisor
from sim.truth import TruthSender, truth_pair

REALTIME_TWIN_IMU_TIMEOUT_S = 0.02


class _ReleasableStand:
    """The stand seen by the twin thread; ``release()`` from another thread takes effect at
    the start of the thread's next step (the stand is only ever touched by one thread)."""

    def __init__(self, stand: Any, truth: TruthSender | None = None) -> None:
        self._stand = stand
        self.release_requested = False
        self._truth = truth

    def advance(self, dt: float) -> None:
        if self.release_requested:
            self.release_requested = False
            self._stand.release()
        self._stand.advance(dt)
        if self._truth is not None:
            self._truth.write(self._stand.relative_wind_B())

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stand, name)


def _serve_twin_commands(
    world: _ReleasableStand, injector: FaultInjector, stop: threading.Event
) -> None:
    """Thread of `rig twin`: one command per stdin line from the rig process (release, or
    fault / gust with JSON); sets ``stop`` when stdin closes."""
    for line in sys.stdin:
        word, _, arg = line.strip().partition(" ")
        try:
            if word == "release":
                world.release_requested = True
            elif word == "fault":
                f = json.loads(arg)
                t = max(0.0, world.t_s - world.t_release_s)
                injector.apply(t, f["device"], f["kind"], f["value"], f["duration_s"])
            elif word == "gust":
                g = json.loads(arg)
                t = max(0.0, world.t_s - world.t_release_s)
                world.add_gust(t, g["amplitude_m_s"], g["duration_s"], tuple(g["direction_W"]))
        except (ValueError, KeyError, RigError) as err:
            print(f"rig twin: ignored {word}: {err}", file=sys.stderr, flush=True)
    stop.set()


# `rig twin` saves here (a .npy of int64 rows: TimeStartup ns, CLOCK_MONOTONIC ns) when each
# VN-100 frame's last write to the pty began: where the host's latency begins (benchmarks).
FRAME_TIMES_ENV = "FLOWRIG_TWIN_FRAME_TIMES"


def twin_main(config: str | None, truth_fd: int | None = None) -> int:
    """`rig twin`: the simulated stand in real time behind a pty (VN-100) and SLCAN (CAN).

    Prints one JSON line {"imu_port", "can_channel"} when ready, then serves until stdin
    closes or SIGTERM. The line ``release`` on stdin lets the held stand go (t = 0). With
    ``truth_fd`` (a datagram socket from the rig process, sim.truth) the stand's true relative
    wind is sent there after every step.
    """
    from sim.wind import build_wind

    cfg = load_config(config)
    # The twin keeps the devices' time: it runs real-time too (its threads inherit it), one
    # priority below the loop.
    scheduling = apply_realtime_priority(twin_priority(cfg.loop.realtime_priority), "twin")
    if cfg.loop.realtime_priority:
        print(f"rig {scheduling}", file=sys.stderr, flush=True)
    if (
        cfg.devices.imu.driver != "vectornav"
        or cfg.devices.probes.driver != "dronecan"
        or cfg.devices.escs.driver != "dronecan"
    ):
        raise DriverUnavailable("rig twin serves the wire drivers only (vectornav + dronecan)")
    root = np.random.default_rng(cfg.sim.seed)
    g_world, g_wind, g_dev = root.spawn(3)
    wind = build_wind(cfg.wind, g_wind, 600.0, 1.0 / cfg.loop.rate_hz)
    truth_out = TruthSender.from_fd(truth_fd) if truth_fd is not None else None
    world = _ReleasableStand(build_stand(cfg, g_world, wind), truth_out)
    twins = build_twins(cfg, world, MonotonicClock(), g_dev, slcan=True)
    frame_times = os.environ.get(FRAME_TIMES_ENV)
    if frame_times:
        twins.imu_write_times = array("q")
    if cfg.loop.realtime_priority and cfg.loop.lock_memory:
        print(f"rig twin: {lock_memory('the twin')}", file=sys.stderr, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the rig process decides when we stop
    try:
        with quiet_collector():  # no long collections while the twins keep time
            twins.start_realtime(cfg.loop.rate_hz, advance_world=True)
            print(
                json.dumps({"imu_port": twins.imu_options.port, "can_channel": twins.slcan_path}),
                flush=True,
            )

            injector = FaultInjector(twins, [p.name for p in cfg.probe], world)
            threading.Thread(
                target=_serve_twin_commands, args=(world, injector, stop), daemon=True
            ).start()
            while not stop.wait(0.2):
                pass
    finally:
        twins.close()
        if truth_out is not None:
            truth_out.close()
        if frame_times and twins.imu_write_times is not None:
            np.save(frame_times, np.frombuffer(twins.imu_write_times, np.int64).reshape(-1, 2))
    return 0


class TwinProcess:
    """A `rig twin` child process and the device configuration that reaches it."""

    def __init__(self, config: str | None, truth: socket.socket | None = None) -> None:
        cmd = [sys.executable, "-m", "rig", "twin"]
        if config:
            cmd += ["--config", config]
        fds: tuple[int, ...] = ()
        if truth is not None:
            fds = (truth.fileno(),)
            cmd += ["--truth-fd", str(fds[0])]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
            pass_fds=fds,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            self.close()
            raise DriverUnavailable("the twin process did not start (see its error above)")
        info = json.loads(line)
        self.imu_port: str = info["imu_port"]
        self.can_channel: str = info["can_channel"]

    def devices(self, cfg: RigConfig) -> DevicesConfig:
        d = cfg.devices
        can = {"interface": "slcan", "channel": self.can_channel, "open_delay_s": 0.0}
        return DevicesConfig(
            imu=DeviceSpec(d.imu.driver, replace(d.imu.options, port=self.imu_port)),
            probes=DeviceSpec(d.probes.driver, replace(d.probes.options, **can)),
            escs=DeviceSpec(d.escs.driver, replace(d.escs.options, **can)),
        )

    def release(self) -> None:
        self._send("release")

    def _send(self, line: str) -> None:
        if self.proc.stdin is not None and self.proc.poll() is None:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()

    def dry_run_command(self, name: str, cmd: Any, t_s: float) -> str:
        """A validated fault or gust command, carried out by the twin process."""
        if name == "fault":
            if not (
                cmd.device in ("imu", "probes", "escs", "bus") or cmd.device.startswith("probe:")
            ):
                raise RigError(f"fault: unknown device {cmd.device!r}")
            payload = {
                "device": cmd.device,
                "kind": cmd.kind,
                "value": cmd.value,
                "duration_s": cmd.duration_s if math.isfinite(cmd.duration_s) else 1e9,
            }
            self._send("fault " + json.dumps(payload))
            return f"fault {cmd.kind} on {cmd.device} sent to the twin"
        self._send(
            "gust "
            + json.dumps(
                {
                    "amplitude_m_s": cmd.amplitude_m_s,
                    "duration_s": cmd.duration_s,
                    "direction_W": list(cmd.direction_W),
                }
            )
        )
        return f"gust {cmd.amplitude_m_s:g} m/s for {cmd.duration_s:g} s sent to the twin"

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                if self.proc.stdin is not None:
                    self.proc.stdin.close()
                self.proc.wait(3.0)
            except (subprocess.TimeoutExpired, BrokenPipeError, OSError):
                self.proc.kill()
                self.proc.wait(3.0)


class AutoPilot:
    """A dry run's operator: zero the probes, arm, activate and release, end after ``duration``."""

    def __init__(
        self, session: Session, duration_s: float, warmup_s: float, on_release: Any
    ) -> None:
        self.s = session
        self.duration_s = duration_s
        self.warmup_s = warmup_s
        self.on_release = on_release
        self.phase = "zeroing"
        self.t_release: float | None = None
        self._zero = ZeroCalibrator(
            len(session.cfg.probe), replace(session.cfg.estimator, zero_window_s=0.8 * warmup_s)
        )
        self._seen: dict[int, int] = {}
        self._t0: float | None = None  # the first tick: opening the devices can take a while

    def __call__(self, runner: LiveRunner) -> None:
        loop = self.s.loop
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        if self.phase == "zeroing":
            for p in loop.probes.latest():
                if p is not None and self._seen.get(p.probe) != p.seq:
                    self._seen[p.probe] = p.seq
                    self._zero.add(p.probe, p.t_ns * 1e-9, p.differential_pressure_Pa)
            if now - self._t0 >= self.warmup_s:
                try:
                    loop.set_probe_offsets(self._zero.result(), source="warm-up window")
                except CalibrationError as err:
                    runner.request_stop(f"probe zeroing failed: {err}")
                    return
                rep = runner.handle_local("arm", b'{"confirm": true}')
                if not rep.accepted:
                    runner.request_stop(f"could not arm: {rep.reason}")
                    return
                self.on_release()
                runner.handle_local("activate", b"{}")
                self.t_release = now
                self.phase = "active"
        elif (
            self.phase == "active"
            and self.t_release is not None
            and (now - self.t_release >= self.duration_s or loop.supervisor.mode is not Mode.ACTIVE)
        ):
            sup = loop.supervisor
            ended = "duration reached" if sup.mode is Mode.ACTIVE else _left_active(sup)
            runner.handle_local("idle", b"{}")
            runner.handle_local("disarm", b"{}")
            runner.request_stop(ended)


def _left_active(sup: Supervisor) -> str:
    """Why a dry run's supervisor is no longer ACTIVE: the reason of the transition into its
    present mode ("e-stop: dashboard", "failsafe: IMU silent ...", "idle: ...")."""
    for ev in reversed(sup.events):
        if ev.kind == "transition" and ev.mode == sup.mode.value:
            return ev.reason
    return f"left ACTIVE for {sup.mode}"


class Session:
    """The devices, the loop and the sink of a live run."""

    def __init__(
        self,
        cfg: RigConfig,
        log_path: Path | None,
        *,
        dry_run: bool,
        truth_wind_B: Callable[[], tuple[float, float, float]] | None = None,
    ) -> None:
        self.cfg = cfg
        self.dry_run = dry_run
        # Threads started from here on inherit it; the I/O process resets itself to ordinary.
        self.scheduling = apply_realtime_priority(cfg.loop.realtime_priority, "the control loop")
        self.clock = MonotonicClock()
        self.log_path = log_path
        ctx = DeviceContext(clock=self.clock, probe_geometry=cfg.probe)
        self.imu, self.probes, self.escs = build_devices(cfg, ctx)
        models = probe_models(cfg)
        self.estimator = WindEstimator(models, cfg.estimator)
        self.sink = open_sink(
            cfg, log_path, "realtime" if dry_run else "run", block=False, bus=cfg.bus.enabled
        )
        try:
            self.loop = Loop(
                cfg,
                self.imu,
                self.probes,
                self.escs,
                clock=self.clock,
                sink=self.sink,
                wind=self.estimator,
                feedforward=feedforward_for(cfg.plant),
                preflight=self.preflight,
                truth_wind_B=truth_wind_B,
            )
            self.supervisor = self.loop.supervisor
            if cfg.loop.realtime_priority and cfg.loop.lock_memory:
                # Everything the loop runs is imported and built by now (the devices open later).
                self.scheduling += "; " + lock_memory("the control loop")
            self.loop.set_time_origin(self.clock.now_ns())
            self.supervisor.note(0.0, "scheduling", self.scheduling)
            if not dry_run:
                cal = load_calibration(calibration_path(cfg.source, cfg.calibration))
                self.loop.gyro_bias = cal.gyro_bias_rad_s
                offsets = offsets_for(cal, [p.name for p in cfg.probe])
                if offsets is not None:
                    self.loop.set_probe_offsets(offsets, source="calibration file")
        except BaseException:
            # Nothing ran yet, but the I/O process is up (and the log begun): end it cleanly.
            if self.sink is not None:
                with contextlib.suppress(Exception):
                    self.sink.close()
            raise

    def preflight(self) -> Any:
        opts = self.cfg.devices.probes.options
        return preflight(
            self.cfg.supervisor,
            self.imu,
            self.cfg.loop.rate_hz,
            self.probes,
            float(getattr(opts, "rate_hz", 100.0)),
            self.loop.probes_zeroed or not self.cfg.probe,
            self.escs,
        )

    def runner(self) -> LiveRunner:
        """A live runner wired to this session's bus (commands in, replies and status out)."""
        sink: Any = self.sink
        if sink is not None and getattr(sink, "bus", None) is not None:
            return LiveRunner(
                self.loop,
                commands=sink.poll_commands,
                reply=sink.reply,
                refusals=sink.poll_refusals,
                status=lambda d: sink.set_status(
                    {
                        **d,
                        "rig_id": self.cfg.rig.id,
                        "dry_run": self.dry_run,
                        "nominal_thrust_N": self.cfg.plant.nominal_thrust_N,
                        "max_thrust_N": self.cfg.plant.max_thrust_N,
                    }
                ),
            )
        return LiveRunner(self.loop)

    async def run(self, runner: LiveRunner, max_duration_s: float = math.inf) -> LiveResult:
        """Run to the end; :class:`~rig.iosink.SinkError` if the recorder failed (the run
        then ended early, in FAILSAFE, and the message says when the log stopped)."""
        try:
            with quiet_collector(), contextlib.ExitStack() as held:
                # Both before the IMU opens: it streams from then on.
                if self.cfg.loop.realtime_priority and self.cfg.loop.keep_cpus_awake:
                    said = held.enter_context(cpus_awake("the control loop"))
                    self.supervisor.note(self.loop.t_s(self.clock.now_ns()), "scheduling", said)
                async with self.imu, self.probes, self.escs:
                    return await runner.run(max_duration_s=max_duration_s)
        finally:
            if self.sink is not None:
                try:
                    self.sink.close()
                except SinkError as err:
                    if runner.sink_failure is None:
                        raise
                    raise SinkError(
                        f"{runner.sink_failure}; motors stopped (FAILSAFE)", hint=err.hint
                    ) from err


async def realtime_dry_run(
    cfg: RigConfig, config_path: str | None, duration_s: float, log_path: Path | None
) -> tuple[LiveResult, Loop]:
    """`rig sim --realtime`: the twin process + the hardware path, operated automatically."""
    stand_class(cfg)  # a plant core the twin process cannot load is a ConfigError here
    # The twin sends the stand's true wind, logged beside the estimate as in lockstep runs
    # (sim.truth).
    truth, theirs = truth_pair()
    try:
        twin = TwinProcess(config_path, theirs)
    except BaseException:
        truth.close()
        raise
    finally:
        theirs.close()  # the twin has its own copy
    try:
        # The twin is a Python process sharing the host's cores, not a VN-100 with its own
        # clock: its frames can be a few milliseconds late when the machine is busy. A real-time
        # dry run therefore allows the IMU REALTIME_TWIN_IMU_TIMEOUT_S before it stops the motors
        # (the hardware keeps supervisor.imu_timeout_s).
        sup = replace(
            cfg.supervisor,
            imu_timeout_s=max(cfg.supervisor.imu_timeout_s, REALTIME_TWIN_IMU_TIMEOUT_S),
        )
        live_cfg = replace(cfg, devices=twin.devices(cfg), supervisor=sup)
        session = Session(live_cfg, log_path, dry_run=True, truth_wind_B=truth.read)
        session.loop.dry_run = twin.dry_run_command
        runner = session.runner()
        runner.on_tick = AutoPilot(session, duration_s, max(1.0, cfg.sim.warmup_s), twin.release)
        res = await session.run(runner, max_duration_s=duration_s + 30.0)
        return res, session.loop
    finally:
        twin.close()
        truth.close()


def run_hardware(cfg: RigConfig, log_path: Path | None) -> LiveResult:
    """`rig run`: the physical stand; commands from the console (and the bus)."""
    session = Session(cfg, log_path, dry_run=False)
    runner = session.runner()

    async def main() -> LiveResult:
        console = Console(runner)
        console.start()
        try:
            return await session.run(runner)
        finally:
            console.stop()

    return asyncio.run(main())


class Console:
    """Line commands on stdin: arm (asks for 'yes'), go, idle, disarm, x (e-stop), reset, quit."""

    HELP = "commands: arm, go, idle, disarm, x = E-STOP, reset, status, quit"

    def __init__(self, runner: LiveRunner) -> None:
        self.runner = runner
        self._pending_arm = False

    def start(self) -> None:
        if not sys.stdin or not sys.stdin.readable() or sys.stdin.closed:
            return
        try:
            asyncio.get_running_loop().add_reader(sys.stdin.fileno(), self._line)
        except (ValueError, OSError, NotImplementedError):
            return
        print(self.HELP, file=sys.stderr)

    def stop(self) -> None:
        with contextlib.suppress(ValueError, OSError, RuntimeError):
            asyncio.get_running_loop().remove_reader(sys.stdin.fileno())

    def _line(self) -> None:
        line = sys.stdin.readline()
        if not line:
            self.stop()
            return
        word = line.strip().lower()
        table = {
            "go": "activate",
            "x": "estop",
            "e": "estop",
            "estop": "estop",
            "idle": "idle",
            "disarm": "disarm",
            "reset": "reset",
        }
        if self._pending_arm:
            self._pending_arm = False
            if word == "yes":
                self._say(self.runner.handle_local("arm", b'{"confirm": true}'))
            else:
                print("not armed", file=sys.stderr)
            return
        if word == "arm":
            self._pending_arm = True
            print("arming spins the motors: type yes to confirm", file=sys.stderr)
        elif word in table:
            payload = b'{"source": "console"}' if table[word] == "estop" else b"{}"
            self._say(self.runner.handle_local(table[word], payload))
        elif word == "status":
            sup = self.runner.loop.supervisor
            ev = sup.last_event
            print(
                f"{sup.mode} (degraded: {sup.degraded}); last: {ev.reason if ev else '-'}",
                file=sys.stderr,
            )
        elif word in ("quit", "q"):
            self.runner.handle_local("estop", b'{"source": "console quit"}')
            self.runner.request_stop("quit")
        elif word:
            print(f"unknown command {word!r}; {self.HELP}", file=sys.stderr)

    def _say(self, rep: Any) -> None:
        state = "ok" if rep.accepted else "REJECTED"
        print(f"{rep.command}: {state}: {rep.reason} [{rep.mode}]", file=sys.stderr)


__all__ = [
    "AutoPilot",
    "Console",
    "Session",
    "TwinProcess",
    "realtime_dry_run",
    "run_hardware",
    "twin_main",
]
