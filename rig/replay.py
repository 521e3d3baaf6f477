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
import json
import math
import operator
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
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
from rig.logio import (
    _CHUNK,
    _MAGIC,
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

    def as_dict(self) -> dict[str, Any]:
        return {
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


_TOPICS = ["imu", "state", "control", "probes", "esc", "events", "calibration"]


# --- reading the log --------------------------------------------------------------------------
# The re-run reads about one message in four of a log (not /tf, wind, loop, raw_imu, raw_can),
# and of those only a few fields: typed msgspec structs skip the rest while decoding, and the
# chunks' message indexes (MCAP MessageIndex records) locate the wanted messages without
# walking every record of every chunk. Field types are Any: the values are what a plain JSON
# decode gives (None for a logged NaN), as rig.logio.iter_messages yields them, with the
# arrays the re-run turns into tuples decoded as tuples.


class _ImuRec(msgspec.Struct):
    t_s: Any
    seq: Any
    device_time_ns: Any
    quaternion_xyzw: tuple[Any, ...]
    omega_B_rad_s: tuple[Any, ...]
    accel_B_m_s2: tuple[Any, ...]


class _StateRec(msgspec.Struct):
    mode: Any
    quaternion_d_xyzw: tuple[Any, ...]


class _ControlRec(msgspec.Struct):
    thrust_cmd_N: tuple[Any, ...]


class _ProbeRec(msgspec.Struct):
    seq: Any
    probe: Any
    differential_pressure_Pa: Any
    temperature_K: Any


class _EscRec(msgspec.Struct):
    index: Any
    rpm: Any
    voltage_V: Any
    current_A: Any
    temperature_K: Any
    error_count: Any


_DECODERS: dict[str, Callable[[Any], Any]] = {
    "imu": msgspec.json.Decoder(_ImuRec).decode,
    "state": msgspec.json.Decoder(_StateRec).decode,
    "control": msgspec.json.Decoder(_ControlRec).decode,
    "probes": msgspec.json.Decoder(_ProbeRec).decode,
    "esc": msgspec.json.Decoder(_EscRec).decode,
    "events": msgspec.json.decode,
    "calibration": msgspec.json.decode,
}

_LIST_DECODERS: dict[str, Callable[[Any], Any]] = {
    "imu": msgspec.json.Decoder(list[_ImuRec]).decode,
    "state": msgspec.json.Decoder(list[_StateRec]).decode,
    "control": msgspec.json.Decoder(list[_ControlRec]).decode,
    "probes": msgspec.json.Decoder(list[_ProbeRec]).decode,
    "esc": msgspec.json.Decoder(list[_EscRec]).decode,
    "events": msgspec.json.decode,
    "calibration": msgspec.json.decode,
}


_OFFSET = operator.itemgetter(0)


_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_INDEX = 0x04, 0x05, 0x06, 0x07
_OP_DATA_END, _OP_FOOTER = 0x0F, 0x02
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_ENTRY = struct.Struct("<QQ")
_MSG_DATA = 9 + _MSG.size  # a message record's payload starts here


def _read_log(path: Path) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time, decoded payload) of every message of :data:`_TOPICS` in file order,
    the same sequence as ``rig.logio.iter_messages(path, _TOPICS)`` (a test compares them)."""
    try:
        plan = _plan(path)
    except _Unsupported:
        plan = None
    if plan is None:
        for m in iter_messages(path, _TOPICS):
            d = m.data
            dec = _DECODERS[m.topic]
            if dec is not msgspec.json.decode:
                d = dec(msgspec.json.encode(d))
            yield m.topic, m.log_time_ns, d
        return
    buf, channels, chunks = plan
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


def _plan(
    path: Path,
) -> tuple[bytes, dict[int, str], list[tuple[int, int, list[tuple[int, int, int]], bool]]] | None:
    """The data section's chunks, each with its message indexes ((channel, start, end) of
    the entries) and whether they can be trusted: the chunk has some and a record other than
    a message index follows them (the writer finished that chunk's indexes). None when the log
    has what this reader leaves to iter_messages (no magic, messages outside chunks, an index
    naming a channel not declared at the top level)."""
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    buf = path.read_bytes()
    if not buf.startswith(_MAGIC):
        return None
    channels: dict[int, str] = {}
    chunks: list[tuple[int, int, list[tuple[int, int, int]], bool]] = []
    current: tuple[int, int, list[tuple[int, int, int]]] | None = None

    def close(trusted: bool) -> None:
        nonlocal current
        if current is not None:
            a, b, idx = current
            chunks.append((a, b, idx, trusted and bool(idx)))
            current = None

    for op, a, b in _records(buf, len(_MAGIC), len(buf)):
        if op == _OP_INDEX and current is not None:
            (cid,) = _U16.unpack_from(buf, a)
            (n,) = _U32.unpack_from(buf, a + 2)
            if a + 6 + n > b:
                return None
            current[2].append((cid, a + 6, a + 6 + n))
            continue
        close(True)
        if op == _OP_CHUNK:
            current = (a, b, [])
        elif op == _OP_CHANNEL:
            (cid,) = _U16.unpack_from(buf, a)
            channels[cid] = _string(buf, a + 4)[0]
        elif op == _OP_MESSAGE:
            return None
        elif op in (_OP_DATA_END, _OP_FOOTER):
            break  # the summary section repeats channels; the data section is complete
    close(False)  # the file ends after this chunk's indexes: they may be incomplete
    for _a, _b, idx, trusted in chunks:
        if trusted and any(cid not in channels for cid, _ia, _ib in idx):
            return None
    return buf, channels, chunks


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
    log: str | Path, out: Path | None, *, config: str | Path | None = None, fast: bool = True
) -> RerunResult:
    """Re-run ``log``; see the module docstring. ``fast=False`` drives the full Loop (its
    devices, asyncio and Loop.process) instead of :class:`_FastTick`: the same result."""
    import time

    path = Path(log)
    cfg = logged_config(path) if config is None else load_config(config)
    if config is not None:
        base = logged_config(path)
        if len(base.probe) != len(cfg.probe):
            raise ConfigError(
                f"{config}: {len(cfg.probe)} probes configured, the log has {len(base.probe)}"
            )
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
    sample: ImuSample | None = None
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
                    g_probes, g_esc, g_events, g_cal = [], [], [], []
                elif topic == "control":
                    logged_cmd.append(d.thrust_cmd_N)
                elif sample is None:
                    if topic == "calibration":
                        _apply_calibration(loop, clock, (t_ns, d))
                elif topic == "state":
                    mode = d.mode
                    q_d = d.quaternion_d_xyzw
                elif topic == "probes":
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
    if same:
        # Equal finite commands (the ESC check refused others): every difference is 0.0.
        max_diff = rms_diff = 0.0
    else:
        diffs = [
            max(abs(a - b) for a, b in zip(new[i], logged_cmd[i], strict=True)) for i in range(n)
        ]
        max_diff = max(diffs)
        rms_diff = math.sqrt(sum(x * x for x in diffs) / n)
    wall = time.perf_counter() - wall0
    sim_s = n * loop.dt
    return RerunResult(
        ticks=n,
        max_abs_thrust_diff_N=max_diff,
        rms_thrust_diff_N=rms_diff,
        identical=same and len(new) == len(logged_cmd),
        log=str(out) if out is not None else None,
        config_source=cfg.source,
        wall_s=wall,
        realtime_factor=sim_s / wall if wall > 0 else math.inf,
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


def run_rerun(log: str, out: str | None, config: str | None) -> RerunResult:
    p = Path(log)
    o = Path(out) if out else p.with_suffix(".rerun.mcap")
    return asyncio.run(rerun(p, o, config=config))


__all__ = ["RerunResult", "log_metadata", "rerun", "run_rerun"]
