"""Offline replay: re-run a log's sensor samples through the estimator and controller.

``rig replay LOG --rerun [--config OTHER.toml]`` rebuilds the loop from the log's own
configuration (or another one), feeds it the logged IMU and probe samples tick by tick through
replay devices that implement the same contracts as the real drivers, applies the logged
calibration and the accepted commands at the ticks they happened, follows the logged
supervisor modes (the watchdogs already did their work in the original run), and records a
new log. It reports how far the new thrust commands are from the logged ones: with the same
configuration a lockstep log reproduces its commands bit for bit.

By default the ticks run through :class:`_FastTick`, a synchronous copy of what
``Loop.process`` computes on the same Loop object (no devices or asyncio per tick), fed by a
reader that decodes only the channels and fields a re-run needs; ``rerun(..., fast=False)``
drives the Loop itself, the reference (tests/test_replay_fast.py compares the two).
"""

from __future__ import annotations

import asyncio
import gc
import json
import math
import operator
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import chain, repeat
from pathlib import Path
from typing import Any

import msgspec

from control.estimator import ProbeReading, WindEstimator, ZeroOffsets
from control.geometric import control_step_flat
from control.so3 import R_flat_from_quat
from drivers.base import EscBank, ImuDriver, ManualClock, ProbeArray
from drivers.errors import ConfigError
from drivers.samples import EscTelemetry, ImuSample, ProbeSample
from rig.commands import decode_command
from rig.config import RigConfig, from_dict, load_config
from rig.dryrun import feedforward_for, log_metadata, open_sink, probe_models
from rig.forked import Forked
from rig.logcolumns import (
    _ENTRY,
    _I64,
    _MSG_DATA,
    _OP_CHANNEL,
    _OP_MESSAGE,
    _U16,
    _U64,
    _column_plan,
    _Plan,
    _plan,
    _Topic,
    python_values,
    read_columns,
)
from rig.logio import (
    _CHUNK,
    _MSG,
    LogError,
    _decompress,
    _records,
    _string,
    _Unsupported,
    iter_messages,
    read_metadata,
)
from rig.runtime import Loop, _failed_output
from rig.supervisor import Mode, Supervisor, Watch


class _Imu(ImuDriver):
    driver_name = "replay"

    def __init__(self, clock: ManualClock) -> None:
        super().__init__("imu", clock)
        self.next: ImuSample | None = None

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    async def _read_internal(self) -> ImuSample:
        assert self.next is not None
        s, self.next = self.next, None
        return s


class _Probes(ProbeArray):
    driver_name = "replay"

    def __init__(self, clock: ManualClock, n: int) -> None:
        super().__init__("probes", clock, n)
        self.pending: list[ProbeSample] = []

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    def _poll_internal(self) -> list[ProbeSample]:
        out, self.pending = self.pending, []
        return out


class _Escs(EscBank):
    driver_name = "replay"

    def __init__(self, clock: ManualClock) -> None:
        super().__init__("escs", clock)
        self.commands: list[tuple[float, float, float, float]] = []
        self.pending: list[EscTelemetry] = []

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None:
        self.commands.append(thrust_N)

    def _poll_internal(self) -> list[EscTelemetry]:
        out, self.pending = self.pending, []
        return out


class _FollowingSupervisor(Supervisor):
    """Takes the mode of each tick from the log instead of deciding it."""

    def check(self, t_s: float, w: Watch) -> None:
        pass


@dataclass(frozen=True, slots=True)
class RerunResult:
    ticks: int
    max_abs_thrust_diff_N: float
    rms_thrust_diff_N: float
    identical: bool
    log: str | None
    config_source: str
    wall_s: float
    realtime_factor: float
    engine: str = "python"
    """Which path computed the commands: "compiled" (control.compiled, no new log), "python"
    (_FastTick) or "loop" (the Loop itself)."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "engine": self.engine,
            "ticks": self.ticks,
            "max_abs_thrust_diff_N": self.max_abs_thrust_diff_N,
            "rms_thrust_diff_N": self.rms_thrust_diff_N,
            "identical": self.identical,
            "log": self.log,
            "config": self.config_source,
            "wall_s": self.wall_s,
            "realtime_factor": self.realtime_factor,
        }


def logged_config(path: Path) -> RigConfig:
    try:
        data = json.loads(read_metadata(path)["config"]["json"])
    except (KeyError, ValueError) as err:
        raise LogError(f"{path}: the log holds no configuration") from err
    except Exception as err:
        raise LogError(
            f"{path}: cannot read its metadata ({err})", hint="recover it first: rig log recover"
        ) from err
    if data.get("wind", {}).get("csv", 0) is None:
        data["wind"].pop("csv")
    return from_dict(data, source=f"{path} (logged configuration)")


_TOPICS = ["imu", "state", "control", "probes", "esc", "wind", "events", "calibration"]


# --- reading the log --------------------------------------------------------------------------
# The re-run reads about one message in four of a log (not /tf, wind, loop, raw_imu, raw_can),
# and of those only a few fields: typed msgspec structs skip the rest while decoding, and the
# chunks' message indexes (MCAP MessageIndex records) locate the wanted messages without
# walking every record of every chunk. Field types are Any: the values are what a plain JSON
# decode gives (None for a logged NaN), as rig.logio.iter_messages yields them, with the
# arrays the re-run turns into tuples decoded as tuples. gc=False: decoded JSON holds no
# cycles, so the collector need not track (and walk) tens of thousands of records.


class _ImuRec(msgspec.Struct, gc=False):
    t_s: Any
    seq: Any
    device_time_ns: Any
    quaternion_xyzw: tuple[Any, ...]
    omega_B_rad_s: tuple[Any, ...]
    accel_B_m_s2: tuple[Any, ...]


class _StateRec(msgspec.Struct, gc=False):
    mode: Any
    quaternion_d_xyzw: tuple[Any, ...]


class _ControlRec(msgspec.Struct, gc=False):
    thrust_cmd_N: tuple[Any, ...]


class _ProbeRec(msgspec.Struct, gc=False):
    seq: Any
    probe: Any
    differential_pressure_Pa: Any
    temperature_K: Any


class _EscRec(msgspec.Struct, gc=False):
    index: Any
    rpm: Any
    voltage_V: Any
    current_A: Any
    temperature_K: Any
    error_count: Any


class _Mark(msgspec.Struct, gc=False):
    """A message the re-run only places (the wind estimate: see :func:`_late_probes`)."""


_DECODERS: dict[str, Callable[[Any], Any]] = {
    "imu": msgspec.json.Decoder(_ImuRec).decode,
    "state": msgspec.json.Decoder(_StateRec).decode,
    "control": msgspec.json.Decoder(_ControlRec).decode,
    "probes": msgspec.json.Decoder(_ProbeRec).decode,
    "esc": msgspec.json.Decoder(_EscRec).decode,
    "wind": msgspec.json.Decoder(_Mark).decode,
    "events": msgspec.json.decode,
    "calibration": msgspec.json.decode,
}

_LIST_DECODERS: dict[str, Callable[[Any], Any]] = {
    "imu": msgspec.json.Decoder(list[_ImuRec]).decode,
    "state": msgspec.json.Decoder(list[_StateRec]).decode,
    "control": msgspec.json.Decoder(list[_ControlRec]).decode,
    "probes": msgspec.json.Decoder(list[_ProbeRec]).decode,
    "esc": msgspec.json.Decoder(list[_EscRec]).decode,
    "wind": msgspec.json.Decoder(list[_Mark]).decode,
    "events": msgspec.json.decode,
    "calibration": msgspec.json.decode,
}


_OFFSET = operator.itemgetter(0)


def _read_log_by_message(path: Path) -> Iterator[tuple[str, int, Any]]:
    for m in iter_messages(path, _TOPICS):
        d = m.data
        dec = _DECODERS[m.topic]
        if dec is not msgspec.json.decode:
            d = dec(msgspec.json.encode(d))
        yield m.topic, m.log_time_ns, d


def _read_log(path: Path) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time, decoded payload) of every message of :data:`_TOPICS` in file order,
    the same sequence as ``rig.logio.iter_messages(path, _TOPICS)`` (a test compares them)."""
    try:
        plan = _plan(path)
    except _Unsupported:
        plan = None
    if plan is None:
        yield from _read_log_by_message(path)
        return
    buf, channels, chunks, layouts = plan
    if layouts:  # CDR channels: message by message, as JSON values (the reference's way)
        yield from _read_log_by_message(path)
        return
    want = {cid: (t, _DECODERS[t]) for cid, t in channels.items() if t in _DECODERS}
    unpack_msg = _MSG.unpack_from
    unpack_len = _U64.unpack_from
    for a, b, indexes, trusted in chunks:
        _start, _end, usize, _crc = _CHUNK.unpack_from(buf, a)
        kind, off = _string(buf, a + _CHUNK.size)
        (rlen,) = _U64.unpack_from(buf, off)
        off += 8
        if off + rlen > b:
            return
        inner = memoryview(_decompress(kind, buf[off : off + rlen], usize))
        if trusted:
            # The wanted messages from the chunk's message indexes: each channel's payloads
            # decoded in one call (as a JSON array), then all of them in file order.
            entries: list[tuple[int, str, int, Any]] = []
            for cid, ia, ib in indexes:
                w = want.get(cid)
                if w is None:
                    continue
                topic = w[0]
                index = list(_ENTRY.iter_unpack(buf[ia:ib]))
                parts = [
                    inner[o + _MSG_DATA : o + 9 + unpack_len(inner, o + 1)[0]] for _t, o in index
                ]
                recs = _LIST_DECODERS[topic](b"[" + b",".join(parts) + b"]")
                entries.extend((o, topic, t, r) for (t, o), r in zip(index, recs, strict=True))
            entries.sort(key=_OFFSET)  # offsets are unique within a chunk
            for _o, topic, t, r in entries:
                yield topic, t, r
            continue
        for op, ra, rb in _records(inner, 0, len(inner)):
            if op == _OP_CHANNEL:
                (cid,) = _U16.unpack_from(inner, ra)
                name, _ = _string(inner, ra + 4)
                if name in _DECODERS:
                    want[cid] = (name, _DECODERS[name])
            elif op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_msg(inner, ra)
                w = want.get(cid)
                if w is not None:
                    yield w[0], log_time, w[1](inner[ra + _MSG.size : rb])


# --- the re-run's tick --------------------------------------------------------------------------


class _FastTick:
    """:meth:`rig.runtime.Loop.process` for a re-run, without the devices and asyncio.

    The same computation in the same order on the same Loop's state (wind estimator,
    feed-forward, ``control_step_flat`` — what ``control_step`` runs — setpoint, gains,
    integrator, supervisor mode and gate, probe-loss events, loop statistics, messages), minus
    what a re-run does not use: the watchdog inputs (the supervisor follows the log) and the
    run summary. ``rerun(..., fast=False)`` drives the Loop itself, the reference that
    tests/test_replay.py compares this with, command for command and message for message.
    """

    def __init__(self, loop: Loop, n_probes: int) -> None:
        self.loop = loop
        self.n_probes = n_probes
        self.probe_latest: list[ProbeSample | None] = [None] * n_probes
        self.esc_latest: list[EscTelemetry | None] = [None, None, None, None]
        self.commands: list[tuple[float, float, float, float]] = []
        self.limit_ns = loop.supervisor.limits.probe_timeout_s * 1e9
        self.oldest_probe_ns = 0  # min(loop._probe_last_ns.values()), kept as they change

    def tick(self, imu: ImuSample, probes: list[ProbeSample], escs: list[EscTelemetry]) -> None:
        loop = self.loop
        now = loop.clock.now_ns()
        t_start = now
        t0 = loop._t0_ns
        if t0 is None:
            t_s = loop.t_s(imu.t_ns)
            t0 = loop._t0_ns
            assert t0 is not None
        else:
            t_s = (imu.t_ns - t0) * 1e-9  # Loop.t_s
        R = R_flat_from_quat(imu.quaternion_xyzw)
        gb = loop.gyro_bias
        w_meas = imu.omega_B_rad_s
        if gb != (0.0, 0.0, 0.0):
            w_meas = (w_meas[0] - gb[0], w_meas[1] - gb[1], w_meas[2] - gb[2])

        # Probes and ESC telemetry that arrived since the last tick (ProbeArray.latest and
        # EscBank.telemetry, then the Loop's filter on what it has seen).
        new_probes: list[ProbeSample] = []
        if probes:
            latest = self.probe_latest
            for s in probes:
                if 0 <= s.probe < self.n_probes:
                    latest[s.probe] = s
            seen = loop._probe_seen
            new_probes = [s for s in latest if s is not None and seen.get(s.probe) != s.seq]
            last_ns = loop._probe_last_ns
            for s in new_probes:
                seen[s.probe] = s.seq
                last_ns[s.probe] = s.t_ns
                loop._last_probe_ns = (
                    s.t_ns if loop._last_probe_ns is None else max(loop._last_probe_ns, s.t_ns)
                )
            self.oldest_probe_ns = min(last_ns.values())
        if loop._probe_last_ns and (
            loop._probes_lost or now - self.oldest_probe_ns > self.limit_ns
        ):
            loop._watch_probes(t_s)  # otherwise it has nothing to say
        new_esc: list[EscTelemetry] = []
        if escs:
            tel = self.esc_latest
            for x in escs:
                if 0 <= x.index < 4:
                    tel[x.index] = x
            esc_seen = loop._esc_seen
            for i, e in enumerate(tel):
                if e is not None and e.t_ns != esc_seen[i]:
                    esc_seen[i] = e.t_ns
                    new_esc.append(e)

        sup = loop.supervisor
        params = loop.params
        est = None
        try:
            if loop.wind is not None:
                readings = [
                    ProbeReading(p.probe, (p.t_ns - t0) * 1e-9, p.differential_pressure_Pa)
                    for p in new_probes
                ]
                est = loop.wind.update(t_s, readings, w_meas)
                loop.last_wind = est
            use_ff = (
                params.flow_sensing
                and loop.feedforward is not None
                and est is not None
                and est.status == "ok"
                and not sup.degraded
            )
            M_ff = (
                loop.feedforward.moment(est.wind_B_m_s)  # type: ignore[union-attr]
                if use_ff
                else (0.0, 0.0, 0.0)
            )
            out, new_state = control_step_flat(
                R,
                (float(w_meas[0]), float(w_meas[1]), float(w_meas[2])),
                loop.setpoint,
                M_ff,
                loop.model,
                params,
                loop.cstate,
                loop.dt,
            )
        except Exception as err:  # as the Loop: any controller error stops the motors
            sup.failsafe(t_s, f"controller error: {type(err).__name__}: {err}")
            out, new_state = _failed_output(loop.last_output), loop.cstate
            use_ff = False
        if sup.mode is Mode.ACTIVE:
            loop.cstate = new_state
        cmd = sup.gate(out.thrust_N)
        c0, c1, c2, c3 = cmd
        if not (_INF_N < c0 < _INF and _INF_N < c1 < _INF and _INF_N < c2 < _INF):
            _non_finite(cmd)  # EscBank.command refuses it (NaN fails the comparisons too)
        if not _INF_N < c3 < _INF:
            _non_finite(cmd)
        self.commands.append(cmd)
        t_cmd = loop.clock.now_ns()
        loop.last_output = out

        loop._seq += 1
        seq = loop._seq
        sink = loop.sink
        if sink is None:
            if loop._pending_events:
                loop._pending_events.clear()
            return
        loop.stats.record(imu, t_start, t_cmd)
        state, control = loop.tick_messages(imu, t_s, seq, w_meas, out, use_ff, cmd, t_cmd)
        loop.put_tick(sink, imu, t_s, seq, state, control, new_probes, new_esc, est)


_INF, _INF_N = math.inf, -math.inf


def _non_finite(cmd: tuple[float, float, float, float]) -> None:
    raise ValueError(f"escs: non-finite thrust command {cmd}")


_MODES = {m.value: m for m in Mode}
# Ticks per hand-over to the I/O process when the re-run writes a log (the log is the same).
_FLUSH_EVERY = 64


async def rerun(
    log: str | Path,
    out: Path | None,
    *,
    config: str | Path | None = None,
    fast: bool = True,
    compiled: bool = True,
) -> RerunResult:
    """Re-run ``log``; see the module docstring. ``fast=False`` drives the full Loop (its
    devices, asyncio and Loop.process) instead of :class:`_FastTick`: the same result. With or
    without a new log, ``fast`` runs the compiled kernel (:func:`_compiled_rerun`) where it
    applies (numba importable, a log its columns hold, at most 16 probes), unless ``compiled``
    is False."""
    import time

    path = Path(log)
    cfg = logged_config(path) if config is None else load_config(config)
    if config is not None:
        base = logged_config(path)
        if len(base.probe) != len(cfg.probe):
            raise ConfigError(
                f"{config}: {len(cfg.probe)} probes configured, the log has {len(base.probe)}"
            )
    if fast and compiled:
        try:
            import control.compiled  # noqa: F401  # numba loads its cached kernels here
        except ImportError:
            pass
        else:
            res = _compiled_rerun(path, cfg, time.perf_counter(), out)
            if res is not None:
                return res
    clock = ManualClock(0)
    imu, probes, escs = _Imu(clock), _Probes(clock, len(cfg.probe)), _Escs(clock)
    estimator = WindEstimator(probe_models(cfg), cfg.estimator)
    sink = open_sink(cfg, out, "rerun", block=True) if out is not None else None
    loop = Loop(
        cfg,
        imu,
        probes,
        escs,
        clock=clock,
        sink=sink,
        supervisor_cls=_FollowingSupervisor,
        wind=estimator,
        feedforward=feedforward_for(cfg.plant),
        allow_unsaturated=True,
    )
    loop.flush_every = _FLUSH_EVERY
    fast_tick = _FastTick(loop, len(cfg.probe)) if fast else None
    sup = loop.supervisor
    wall0 = time.perf_counter()
    origin_set = False
    logged_cmd: list[tuple[float, ...]] = []
    # One tick's group in the log: imu, state, control, probes, esc, wind, events; then,
    # between ticks, calibration. A group is complete when the next imu message arrives.
    # Probe samples after the group's wind estimate are no tick's (see _late_probes).
    sample: ImuSample | None = None
    late = False
    mode: str | None = None
    q_d: tuple[float, ...] = ()
    g_probes: list[ProbeSample] = []
    g_esc: list[EscTelemetry] = []
    g_events: list[dict[str, Any]] = []
    g_cal: list[tuple[int, dict[str, Any]]] = []

    def begin() -> None:
        # Commands were applied between ticks, before this one (their events are flushed with
        # this tick).
        for ev in g_events:
            if ev["kind"] == "command":
                _apply_command(loop, ev)
        assert sample is not None and mode is not None
        sup.mode = _MODES[mode] if mode in _MODES else Mode(mode)
        loop.set_setpoint_quaternion(q_d)
        clock.t_ns = sample.t_ns

    def end() -> None:
        # Degradation was decided during this tick, for the next one.
        for ev in g_events:
            if ev["kind"] == "degraded":
                sup.degraded = True
            elif ev["kind"] == "recovered":
                sup.degraded = False
        for cal in g_cal:
            _apply_calibration(loop, clock, cal)

    async def run_group() -> None:
        if sample is None or mode is None:
            return
        begin()
        if fast_tick is not None:
            fast_tick.tick(sample, g_probes, g_esc)
        else:
            probes.pending = g_probes
            escs.pending = g_esc
            imu.next = sample
            await loop.tick()
        end()

    try:
        async with imu, probes, escs:
            for topic, t_ns, d in _read_log(path):
                if topic == "imu":
                    if fast_tick is None:
                        await run_group()
                    elif sample is not None and mode is not None:
                        begin()  # run_group without a coroutine per tick
                        fast_tick.tick(sample, g_probes, g_esc)
                        end()
                    if not origin_set:
                        loop.set_time_origin(t_ns - round(d.t_s * 1e9))
                        origin_set = True
                    sample = ImuSample(  # t_ns, seq, device_time_ns, q, omega, accel
                        t_ns,
                        d.seq,
                        d.device_time_ns,
                        d.quaternion_xyzw,
                        d.omega_B_rad_s,
                        d.accel_B_m_s2,
                    )
                    mode = None
                    q_d = ()
                    late = False
                    g_probes, g_esc, g_events, g_cal = [], [], [], []
                elif topic == "control":
                    logged_cmd.append(d.thrust_cmd_N)
                elif sample is None:
                    if topic == "calibration":
                        _apply_calibration(loop, clock, (t_ns, d))
                elif topic == "state":
                    mode = d.mode
                    q_d = d.quaternion_d_xyzw
                elif topic == "wind":
                    late = True
                elif topic == "probes" and not late:
                    g_probes.append(
                        ProbeSample(
                            t_ns,
                            d.seq,
                            d.probe,
                            _f(d.differential_pressure_Pa),
                            _f(d.temperature_K),
                        )
                    )
                elif topic == "esc":
                    g_esc.append(
                        EscTelemetry(
                            t_ns,
                            d.index,
                            _f(d.rpm),
                            _f(d.voltage_V),
                            _f(d.current_A),
                            _f(d.temperature_K),
                            d.error_count,
                        )
                    )
                elif topic == "events":
                    g_events.append(d)
                elif topic == "calibration":
                    g_cal.append((t_ns, d))
            await run_group()
    finally:
        if sink is not None:
            sink.close()
    new = fast_tick.commands if fast_tick is not None else escs.commands
    n = min(len(new), len(logged_cmd))
    if n == 0:
        raise LogError(f"{path}: no ticks to re-run")
    same = new[:n] == logged_cmd[:n]
    diffs = (
        None
        if same
        else [max(abs(a - b) for a, b in zip(new[i], logged_cmd[i], strict=True)) for i in range(n)]
    )
    return _result(
        diffs,
        n,
        same and len(new) == len(logged_cmd),
        loop.dt,
        wall0,
        cfg,
        str(out) if out is not None else None,
        "python" if fast_tick is not None else "loop",
    )


def _result(
    diffs: list[float] | None,
    n: int,
    identical: bool,
    dt: float,
    wall0: float,
    cfg: RigConfig,
    log: str | None,
    engine: str,
) -> RerunResult:
    """The comparison of ``n`` ticks: ``diffs`` the largest |difference| of each tick's four
    thrusts, None where the commands were equal (finite: the ESC check refused others, so
    every difference is 0.0)."""
    import time

    if diffs is None:
        max_diff = rms_diff = 0.0
    else:
        max_diff = max(diffs)
        rms_diff = math.sqrt(sum(x * x for x in diffs) / n)
    wall = time.perf_counter() - wall0
    return RerunResult(
        ticks=n,
        max_abs_thrust_diff_N=max_diff,
        rms_thrust_diff_N=rms_diff,
        identical=identical,
        log=log,
        config_source=cfg.source,
        wall_s=wall,
        realtime_factor=n * dt / wall if wall > 0 else math.inf,
        engine=engine,
    )


# --- the compiled re-run -------------------------------------------------------------------------
# A re-run that writes no new log needs only the commands. The log is read into columns (the
# ticks' samples, modes and setpoints, their new probe samples, the logged commands), a Python
# pass applies what the reference applies between ticks (commands, setpoints, calibration,
# degradation) to the same Loop object and cuts the ticks into runs of equal parameters, and
# control.compiled.rerun_ticks computes each run's commands in one call. Anything this path
# does not cover returns None before any result is reported, and the re-run goes the reference
# way (_FastTick), which also raises the reference's errors.

_COLUMN_TOPICS = ("imu", "state", "control", "probes", "events", "calibration")


class _ImuCol(msgspec.Struct, gc=False):
    t_s: float
    quaternion_xyzw: tuple[float, float, float, float]
    omega_B_rad_s: tuple[float, float, float]


class _ControlCol(msgspec.Struct, gc=False):
    thrust_cmd_N: tuple[float, float, float, float]


class _StateCol(msgspec.Struct, gc=False):
    mode: str
    quaternion_d_xyzw: tuple[float, float, float, float]


class _ProbeCol(msgspec.Struct, gc=False):
    seq: int
    probe: int
    differential_pressure_Pa: float | None


class _ProbeLogCol(msgspec.Struct, gc=False):
    seq: int
    probe: int
    differential_pressure_Pa: float | None
    temperature_K: float | None


class _EscCol(msgspec.Struct, gc=False):
    index: int
    rpm: float | None
    voltage_V: float | None
    current_A: float | None
    temperature_K: float | None
    error_count: int


# Typed where the kernel takes numbers: a null (a logged NaN) or a wrong type is a
# msgspec.ValidationError, and the log goes the reference way. gc=False: these hold numbers
# only (no cycles), and untracked they cost the collector nothing while a log is decoded.
_COLUMN_DECODERS: dict[str, Callable[[Any], Any]] = {
    "imu": msgspec.json.Decoder(list[_ImuCol]).decode,
    "state": msgspec.json.Decoder(list[_StateCol]).decode,
    "control": msgspec.json.Decoder(list[_ControlCol]).decode,
    "probes": msgspec.json.Decoder(list[_ProbeCol]).decode,
    "events": msgspec.json.decode,
    "calibration": msgspec.json.decode,
}
# For a new log, the records the messages are rebuilt from: IMU and state as the reference
# decodes them (their values are logged again as they are), probe and ESC samples typed where
# the reference turns them into numbers (a null is NaN, as its _f gives).
_LOG_DECODERS: dict[str, Callable[[Any], Any]] = {
    **_COLUMN_DECODERS,
    "imu": msgspec.json.Decoder(list[_ImuRec]).decode,
    "state": msgspec.json.Decoder(list[_StateRec]).decode,
    "probes": msgspec.json.Decoder(list[_ProbeLogCol]).decode,
    "esc": msgspec.json.Decoder(list[_EscCol]).decode,
}


def _read_columns(
    path: Path,
    topics: tuple[str, ...] = _COLUMN_TOPICS,
    plan: _Plan | None = None,
    decoders: dict[str, Callable[[Any], Any]] | None = None,
    located: tuple[str, ...] = (),
) -> dict[str, _Topic] | None:
    """:func:`rig.logcolumns.read_columns` with the re-run's decoders by default (and its
    payloads gathered by numba, which the compiled re-run loads)."""
    chosen = _COLUMN_DECODERS if decoders is None else decoders
    return read_columns(path, topics, chosen, plan, compiled=True, located=located)


def _late_probes(probes: _Topic, wind: _Topic) -> Any:
    """Which probe messages are no tick's: those after their tick's wind estimate. A tick logs
    its samples before its estimate; the samples received after a real-time run's last tick
    are logged at the end of the run (rig.runtime.Loop.flush_probes), after it. The live run
    fused them after its last command, so no command the re-run compares used them."""
    import numpy as np

    if not len(wind.key):
        return np.zeros(len(probes.key), dtype=np.bool_)
    before = np.searchsorted(wind.key, probes.key) - 1  # the last wind message before each
    return (before >= 0) & (wind.tick[np.maximum(before, 0)] == probes.tick)


def _logged_commands(path: Path, plan: _Plan) -> Any:
    """The logged commands (thrust_cmd_N of every control message in file order) as a
    (messages, 4) float64 array; None if the log's control channel cannot be decoded so."""
    import numpy as np

    try:
        cols = _read_columns(path, ("control",), plan)
    except msgspec.ValidationError:
        return None
    if cols is None:
        return None
    recs = cols["control"].recs
    if not recs:
        return np.zeros((0, 4))
    return np.array([r.thrust_cmd_N for r in recs], dtype=np.float64)


class _CommandsChild:
    """:func:`_logged_commands` in a forked process (rig.forked), so that the other core
    decodes the control channel (about a third of the reading) while this one reads the rest
    and runs the kernel. Anything unexpected (no fork, the child failing) means decoding them
    here."""

    def __init__(self, path: Path, plan: _Plan) -> None:
        self.path, self.plan = path, plan
        # (the global looked up in the child, at call time)
        self._child = Forked(lambda: _pack_commands(_logged_commands(path, plan)))

    def result(self) -> Any:
        got = self._child.result(_unpack_commands)
        if got is None:  # no child, or it died: decode them here
            return _logged_commands(self.path, self.plan)
        return got[0]

    def close(self) -> None:
        self._child.close()


def _pack_commands(arr: Any) -> bytes:
    """(count, -1 for None) and the float64 values of :func:`_logged_commands`'s result."""
    return _I64.pack(-1 if arr is None else len(arr)) + (b"" if arr is None else arr.tobytes())


def _unpack_commands(data: memoryview) -> tuple[Any] | None:
    """The inverse of :func:`_pack_commands`, as a 1-tuple; None if incomplete."""
    import numpy as np

    if len(data) < 8:
        return None
    (n,) = _I64.unpack_from(data)
    if n < 0:
        return (None,)
    if len(data) != 8 + 32 * n:
        return None
    return (np.frombuffer(data, dtype=np.float64, offset=8).reshape(n, 4).copy(),)


def compiled_commands(path: Path, cfg: RigConfig) -> tuple[Any, Any, float] | None:
    """(the re-run's commands, the logged commands, the tick period) from the compiled
    kernel, as float64 arrays of shape (ticks, 4); None where it does not apply."""
    run = compiled_run(path, cfg, full=False)
    return None if run is None else (run.cmd, run.logged, run.dt)


@dataclass(slots=True)
class KernelRun:
    """What the compiled kernel computed from a log, and (``full``) what a new log of the
    re-run needs besides: rig.rerun_log builds the reference's messages from it."""

    cmd: Any
    """(ticks, 4) the commands."""
    logged: Any
    """(messages, 4) the logged commands."""
    dt: float
    full: bool = False
    out: Any = None
    """(ticks, control.compiled.OUT_SIZE): the rest of each tick's ControlOutput and estimate."""
    loop: Loop | None = None
    clock: ManualClock | None = None
    cols: dict[str, _Topic] | None = None
    imu: _Ticks | None = None
    """The runnable ticks' IMU messages."""
    t_ns: Any = None
    """(ticks,) the samples' log times."""
    t_s: Any = None
    t0: int = 0
    modes: list[str] | None = None
    q_d: Any = None
    """(ticks, 4) the setpoint quaternion each tick logs (Loop._q_d)."""
    segment: Any = None
    """(ticks,) the parameter segment of each tick: an index into ``cps``."""
    cps: list[Any] | None = None
    row: Any = None
    """(IMU messages,) each one's tick, -1 for the ones not run."""
    probe_sel: Any = None
    """Positions in cols["probes"] of each tick's new probe samples, as (tick, probe index)."""
    probe_row: Any = None
    probe_t_s: Any = None
    esc_sel: Any = None
    """rig.rerun_log's cache: positions in cols["esc"] of each tick's new ESC samples."""
    missed: Any = None
    """rig.rerun_log's cache: the IMU samples missed up to each tick."""
    captured: list[tuple[int, str, Any, int]] | None = None
    """(order key, topic, message, log time) the Loop put while the run was prepared: the
    logged calibrations, at their place between ticks."""


class _Ticks:
    """A topic's messages at the runnable ticks (positions ``at`` in it; None: all), from tick
    ``lo`` to ``hi``: its fields as columns (:meth:`_Topic.column`) or as the values the
    reference decodes (:meth:`values`)."""

    def __init__(self, topic: _Topic, at: Any, lo: int = 0, hi: int | None = None) -> None:
        self.topic, self.at = topic, at
        n = len(topic) if at is None else len(at)
        self.lo, self.hi = lo, n if hi is None else hi

    def __len__(self) -> int:
        return self.hi - self.lo

    def __getitem__(self, span: slice) -> _Ticks:
        a, b, _step = span.indices(len(self))
        return _Ticks(self.topic, self.at, self.lo + a, self.lo + b)

    def column(self, name: str) -> Any:
        """The field at these ticks: an array for a CDR topic, else a list."""
        v = self.topic.column(name)
        if self.at is not None:
            v = v[self.at] if not isinstance(v, list) else [v[i] for i in self.at.tolist()]
        return v[self.lo : self.hi]

    def values(self, name: str, where: Any = None) -> list[Any]:
        """The field as Python values (tuples for a tuple field), of the ticks ``where`` (a
        boolean mask over these ticks) or all."""
        import numpy as np

        v = self.column(name)
        if where is not None:
            v = v[where] if not isinstance(v, list) else [v[i] for i in np.flatnonzero(where)]
        return python_values(v)


class _Capture:
    """A sink that keeps what the Loop puts, each with the order key in force."""

    def __init__(self) -> None:
        self.key = 0
        self.items: list[tuple[int, str, Any, int]] = []
        self.dropped = 0

    def put(self, topic: str, msg: Any, t_ns: int) -> None:
        self.items.append((self.key, topic, msg, t_ns))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


# Where a tick's messages go in a new log: key (tick + 1) * SLOTS + slot (tick -1: before the
# first), the order Loop.put_tick and the calibrations between ticks give.
SLOTS = 128
SLOT_IMU, SLOT_STATE, SLOT_TF, SLOT_CONTROL = 0, 1, 2, 3
SLOT_PROBES = 4  # + probe index (< 16)
SLOT_ESC = 20  # + ESC index
SLOT_WIND = 24
SLOT_EVENTS = 25  # + event number (< 32)
SLOT_LOOP = 57
SLOT_CALIBRATION = 58  # + calibration number (< 70)


def new_per_tick(row: Any, index: Any, stamp: Any, n_index: int) -> Any:
    """What a driver's latest-per-device table and the Loop's "seen" filter pass on: of the
    samples (each of a tick ``row``, -1 for none, and a device ``index`` below ``n_index``)
    the last of each device in a tick, if its ``stamp`` (probe seq, ESC time) differs from
    that device's sample of the last tick it had one. Positions, ordered by tick and device."""
    import numpy as np

    sel = np.flatnonzero((row >= 0) & (index >= 0) & (index < n_index))
    key = row[sel] * n_index + index[sel]
    sel = sel[np.argsort(key, kind="stable")]
    key = row[sel] * n_index + index[sel]
    sel = sel[np.r_[key[1:] != key[:-1], True]] if sel.size else sel  # last per (tick, device)
    by_device = sel[np.lexsort((row[sel], index[sel]))]
    fresh = np.ones(by_device.size, dtype=np.bool_)
    if by_device.size > 1:
        same = index[by_device[1:]] == index[by_device[:-1]]
        fresh[1:] = ~(same & (stamp[by_device[1:]] == stamp[by_device[:-1]]))
    sel = by_device[fresh]
    return sel[np.lexsort((index[sel], row[sel]))]


def compiled_run(path: Path, cfg: RigConfig, *, full: bool) -> KernelRun | None:
    """The compiled kernel's run over ``path`` (with what a new log needs when ``full``);
    None where it does not apply."""
    if len(cfg.probe) > 16:
        return None  # the kernel tabulates the 2^n sets of live probes
    plan = _column_plan(path)
    if plan is None:
        return None
    # A CDR log's commands are columns read with the rest; a JSON log's take longer to decode
    # than the kernel takes to run, and a forked child decodes them meanwhile.
    cdr_commands = any(plan[1][cid] == "control" for cid in plan[3])
    child = None if cdr_commands else _CommandsChild(path, plan)
    try:
        return _compiled_run(path, cfg, plan, child, full)
    finally:
        if child is not None:
            child.close()


def _compiled_run(
    path: Path, cfg: RigConfig, plan: _Plan, child: _CommandsChild | None, full: bool
) -> KernelRun | None:
    """The kernel's run; the logged commands from ``child``, or when it is None from the log's
    CDR control columns, read with the other topics."""
    import numpy as np

    from control import compiled as cc
    from control.geometric import _is_level_hold

    n_probes = len(cfg.probe)
    topics = (*(t for t in _COLUMN_TOPICS if t != "control" or child is None), "wind")
    if full:
        topics += ("esc",)
    try:
        cols = _read_columns(
            path, topics, plan, _LOG_DECODERS if full else None, located=("wind",)
        )  # the wind estimates only placed, for _late_probes
    except msgspec.ValidationError:
        return None
    if cols is None or not len(cols["imu"]):
        return None
    clock = ManualClock(0)
    capture = _Capture() if full else None
    estimator = WindEstimator(probe_models(cfg), cfg.estimator)
    feedforward = feedforward_for(cfg.plant)
    loop = Loop(
        cfg,
        _Imu(clock),
        _Probes(clock, n_probes),
        _Escs(clock),
        clock=clock,
        sink=capture,
        supervisor_cls=_FollowingSupervisor,
        wind=estimator,
        feedforward=feedforward,
        allow_unsaturated=True,
    )
    sup = loop.supervisor
    imu_all, state = cols["imu"], cols["state"]
    n_imu = len(imu_all)
    # The mode and setpoint of each tick: its (last) state message; a tick without one is not
    # run (the reference skips it, with its events and calibration).
    s_mode, s_qd = list(state.column("mode")), state.tuples("quaternion_d_xyzw")
    if np.array_equal(state.tick, np.arange(n_imu)):
        mode_of: list[Any] = s_mode
        qd_of: list[Any] = s_qd
        runnable = list(range(n_imu))
    else:
        mode_of, qd_of = [None] * n_imu, [()] * n_imu
        for k, md, qd in zip(state.tick.tolist(), s_mode, s_qd, strict=True):
            if k >= 0:
                mode_of[k], qd_of[k] = md, qd
        runnable = [k for k in range(n_imu) if mode_of[k] is not None]
    if not runnable:
        return None
    events: dict[int, list[dict[str, Any]]] = {}
    for k, ev in zip(cols["events"].tick.tolist(), cols["events"].recs, strict=True):
        if k >= 0:
            events.setdefault(k, []).append(ev)
    cals: dict[int, list[tuple[int, dict[str, Any]]]] = {}
    cal_topic = cols["calibration"]
    n_before = 0
    for k, t, d in zip(
        cal_topic.tick.tolist(), cal_topic.t_ns.tolist(), cal_topic.recs, strict=True
    ):
        if k < 0:
            if capture is not None:
                capture.key = SLOT_CALIBRATION + n_before
                n_before += 1
            _apply_calibration(loop, clock, (t, d))  # before the first sample, as it comes
        else:
            cals.setdefault(k, []).append((t, d))
    imu_t_ns = imu_all.t_ns
    t0 = int(imu_t_ns[0]) - round(float(imu_all.column("t_s")[0]) * 1e9)
    loop.set_time_origin(t0)

    # New probe samples of each runnable tick (ProbeArray.latest, then the Loop's filter):
    # of each probe's arrivals in a tick the last one, and only if its seq is not the one the
    # loop saw last for that probe; in probe order within the tick.
    m = len(runnable)
    row = np.full(n_imu, -1, dtype=np.int64)
    row[runnable] = np.arange(m)
    pr_all = cols["probes"]
    p_tick = pr_all.tick
    p_probe = np.asarray(pr_all.column("probe"), dtype=np.int64).reshape(-1)
    p_seq = np.asarray(pr_all.column("seq"), dtype=np.int64).reshape(-1)
    p_dp = np.asarray(pr_all.column("differential_pressure_Pa"), dtype=np.float64).reshape(-1)
    p_row = np.where(
        (p_tick >= 0) & ~_late_probes(pr_all, cols["wind"]), row[np.maximum(p_tick, 0)], -1
    )
    sel = new_per_tick(p_row, p_probe, p_seq, n_probes)
    pptr = np.concatenate(([0], np.cumsum(np.bincount(p_row[sel], minlength=m), dtype=np.int64)))
    pidx_a = p_probe[sel]
    pt_a = (pr_all.t_ns[sel] - t0) * 1e-9
    pdp_a = p_dp[sel]

    imu = _Ticks(imu_all, None if m == n_imu else np.array(runnable, dtype=np.int64))
    quat = np.array(imu.column("quaternion_xyzw"), dtype=np.float64)  # a C-contiguous copy
    omega = np.array(imu.column("omega_B_rad_s"), dtype=np.float64)
    if quat.shape != (m, 4) or omega.shape != (m, 3):
        return None
    if not (np.isfinite(quat).all() and np.isfinite(omega).all()):
        return None  # inf or worse: the reference's errors are its own
    t_s = ((imu_t_ns if m == n_imu else imu_t_ns[runnable]) - t0) * 1e-9
    mode_code = np.zeros(m, dtype=np.int64)
    degraded = np.zeros(m, dtype=np.bool_)
    level = np.ones(m, dtype=np.bool_)
    sp = np.zeros((m, 15), dtype=np.float64)

    def vector() -> tuple[Any, Any]:
        params = loop.params
        model = loop.model
        cp = cc.controller_vector(
            k_R=params.k_R,
            k_Omega=params.k_Omega,
            k_I=params.k_I,
            integral_limit=params.integral_limit,
            saturation=params.saturation,
            flow_sensing=params.flow_sensing,
            inertia=model.inertia_kg_m2,
            arm_m=model.arm_m,
            torque_coefficient_m=model.torque_coefficient_m,
            nominal_thrust_N=model.nominal_thrust_N,
            max_thrust_N=model.max_thrust_N,
            idle_thrust_N=sup.limits.idle_thrust_N,
            dt=loop.dt,
            gyro_bias=loop.gyro_bias,
            feedforward=loop.feedforward,
            epsilon_N=params.epsilon_N,
        )
        return cp, estimator.compiled_probe_rows()

    # Per tick: the mode as a kernel code (Mode() refuses an unknown one, as the reference).
    codes = {Mode.ACTIVE.value: cc.MODE_ACTIVE, Mode.ARMED.value: cc.MODE_ARMED}
    modes: list[Any] = mode_of if m == n_imu else [mode_of[k] for k in runnable]
    for name in set(modes):
        Mode(name)
    mode_code[:] = np.fromiter(map(codes.get, modes, repeat(cc.MODE_OTHER)), np.int64, m)
    # The ticks where the reference changes something between ticks: commands and degradation
    # (events), calibration, a new setpoint quaternion; and every tick of a setpoint other
    # than the level hold (its R_dᵀR products are numpy's, per tick).
    busy = set(events) | set(cals)
    qs = qd_of if m == n_imu else [qd_of[k] for k in runnable]
    changed = np.fromiter(map(operator.ne, qs, chain((None,), qs)), np.bool_, m)
    busy.update(runnable[j] for j in np.flatnonzero(changed).tolist())
    segments: list[tuple[int, Any, Any]] = []
    current = vector()
    segments.append((0, *current))
    level_now = True
    degraded_now = False
    qd_changes: list[tuple[int, Any]] = [(0, loop._q_d)]  # (tick, Loop._q_d from then on)
    for j, k in enumerate(runnable):
        if k not in busy and level_now:
            continue
        evs = events.get(k, ())
        if evs:
            for ev in evs:
                if ev["kind"] == "command":
                    _apply_command(loop, ev)
            new = vector()
            if not (np.array_equal(new[0], current[0]) and np.array_equal(new[1], current[1])):
                current = new
                segments.append((j, *current))
        loop.set_setpoint_quaternion(qd_of[k])
        if full and loop._q_d is not qd_changes[-1][1]:
            qd_changes.append((j, loop._q_d))
        setpoint = loop.setpoint
        level_now = _is_level_hold(setpoint)
        if not level_now:
            level[j] = False
            try:
                R = R_flat_from_quat(tuple(quat[j].tolist()))
            except ValueError:
                return None
            E = setpoint.R_d.T @ np.array(R, dtype=float).reshape(3, 3)
            Et = E.T
            sp[j, 0:9] = E.reshape(9).tolist()
            sp[j, 9:12] = (Et @ setpoint.omega_d).tolist()
            sp[j, 12:15] = (Et @ setpoint.domega_d).tolist()
        for ev in evs:
            if ev["kind"] == "degraded":
                degraded_now = True
            elif ev["kind"] == "recovered":
                degraded_now = False
        if j + 1 < m and degraded_now != bool(degraded[j + 1]):
            degraded[j + 1 :] = degraded_now  # decided during this tick, for the next ones
        if k in cals:
            if capture is not None and len(cals[k]) > SLOTS - SLOT_CALIBRATION:
                return None
            for c, cal in enumerate(cals[k]):
                if capture is not None:
                    capture.key = (j + 1) * SLOTS + SLOT_CALIBRATION + c
                _apply_calibration(loop, clock, cal)
            new = vector()
            if not (np.array_equal(new[0], current[0]) and np.array_equal(new[1], current[1])):
                current = new
                segments.append((j + 1, *current))

    ep, _pr, inplane, es, last_ok, streak, counts = estimator.compiled_arrays()
    table = cc.feedforward_table(loop.feedforward)
    e_I = np.array(loop.cstate.e_I, dtype=np.float64)
    cmd = np.zeros((m, 4), dtype=np.float64)
    out = np.zeros((m if full else 0, cc.OUT_SIZE), dtype=np.float64)
    for si, (start, cp, pr) in enumerate(segments):
        stop = segments[si + 1][0] if si + 1 < len(segments) else m
        if stop <= start:
            continue
        bad = cc.rerun_ticks(
            start, stop, t_s, quat, omega, mode_code, degraded, level, sp, pptr, pidx_a,
            pt_a, pdp_a, cp, ep, pr, inplane, table, es, last_ok, streak, counts, e_I, cmd,
            out,
        )  # fmt: skip
        if bad >= 0:
            return None
    logged = (
        child.result()
        if child is not None
        else np.array(cols["control"].column("thrust_cmd_N"), dtype=np.float64)
    )
    if logged is None or logged.ndim != 2 or logged.shape[1] != 4 or not np.isfinite(logged).all():
        return None
    run = KernelRun(cmd, logged, loop.dt)
    if not full:
        return run
    # Which segment (parameters) and setpoint quaternion each tick had.
    starts = np.array([a for a, _cp, _pr in segments], dtype=np.int64)
    run.segment = np.searchsorted(starts, np.arange(m), side="right") - 1
    q_at = np.array([j for j, _q in qd_changes], dtype=np.int64)
    q_idx = np.searchsorted(q_at, np.arange(m), side="right") - 1
    q_vals = [q for _j, q in qd_changes]
    run.full, run.out, run.loop, run.clock, run.cols, run.imu = True, out, loop, clock, cols, imu
    run.t_ns = imu_t_ns if m == n_imu else imu_t_ns[runnable]
    run.t_s, run.t0, run.modes = t_s, t0, modes
    run.q_d = np.array(q_vals, dtype=np.float64).reshape(-1, 4)[q_idx]
    run.cps = [cp for _a, cp, _pr in segments]
    run.row, run.probe_sel, run.probe_row, run.probe_t_s = row, sel, p_row[sel], pt_a
    run.captured = capture.items if capture is not None else []
    return run


@contextmanager
def gc_paused() -> Iterator[None]:
    """The cyclic garbage collector off within (and as it was after): a re-run makes hundreds
    of thousands of small objects and no cycles, and a full collection among them took 98-122
    ms of a 10 s log's 250-480 ms re-run."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _compiled_rerun(
    path: Path, cfg: RigConfig, wall0: float, out: Path | None = None
) -> RerunResult | None:
    """The re-run's result from the compiled kernel (and its new log at ``out``, by
    rig.rerun_log), or None where it does not apply."""
    from rig.dryrun import git_revision_started

    # The new log's git revision is asked for now, and read when the log is written.
    revision = None if out is None else git_revision_started()
    try:
        with gc_paused():
            return _compiled_result(path, cfg, wall0, out, revision)
    finally:
        if revision is not None:
            revision()  # its process reaped, whatever happened


def _compiled_result(
    path: Path, cfg: RigConfig, wall0: float, out: Path | None, revision: Callable[[], str] | None
) -> RerunResult | None:
    import numpy as np

    try:
        run = compiled_run(path, cfg, full=out is not None)
    except (ValueError, TypeError, OverflowError):
        # A log the columns cannot hold (a seq beyond int64, a mode the supervisor does not
        # know, a command the loop refuses): the reference path raises what it raises.
        return None
    if run is None:
        return None
    cmd, logged, dt = run.cmd, run.logged, run.dt
    m = len(cmd)
    n = min(m, len(logged))
    if n == 0:
        raise LogError(f"{path}: no ticks to re-run")
    if out is not None:
        from rig.rerun_log import write_log

        write_log(run, cfg, out, revision)
    same = bool((cmd[:n] == logged[:n]).all())
    diffs = None if same else np.abs(cmd[:n] - logged[:n]).max(axis=1).tolist()
    return _result(
        diffs,
        n,
        same and m == len(logged),
        dt,
        wall0,
        cfg,
        None if out is None else str(out),
        "compiled",
    )


def _f(x: Any) -> float:
    return math.nan if x is None else float(x)


def _apply_command(loop: Loop, ev: dict[str, Any]) -> None:
    name, _, payload = ev["reason"].partition(" ")
    if name in ("flow_sensing", "saturation", "gains", "setpoint", "nudge"):
        loop._apply(name, decode_command(name, payload.encode()), ev["t_s"])


def _apply_calibration(loop: Loop, clock: ManualClock, item: tuple[int, dict[str, Any]]) -> None:
    t_ns, d = item
    n = len(d["probe_offsets_Pa"])
    offsets = ZeroOffsets(
        offsets_Pa=tuple(d["probe_offsets_Pa"]),
        std_Pa=(0.0,) * n,
        counts=(0,) * n,
        window_s=0.0,
    )
    clock.t_ns = t_ns
    g = d["gyro_bias_rad_s"]
    loop.gyro_bias = (float(g[0]), float(g[1]), float(g[2]))
    loop.set_probe_offsets(offsets, source=f"logged ({d['source']})")


def run_rerun(
    log: str, out: str | None, config: str | None, *, log_out: bool = True
) -> RerunResult:
    """``rig replay LOG --rerun``: the new log at ``out`` (default LOG.rerun.mcap), or none."""
    p = Path(log)
    o = (Path(out) if out else p.with_suffix(".rerun.mcap")) if log_out else None
    return asyncio.run(rerun(p, o, config=config))


__all__ = ["RerunResult", "compiled_commands", "log_metadata", "rerun", "run_rerun"]
