"""The new log of a compiled re-run: the reference's messages, built a whole log at a time.

``rig replay LOG --rerun`` writes what the Python re-run (rig/replay.py ``_FastTick`` and
:meth:`rig.runtime.Loop.put_tick`, recorded by the I/O process) writes, message for message
and byte for byte, from the arrays of :func:`rig.replay.compiled_run`:

- per tick, in the Loop's order: the IMU sample, the state (and its ``/tf``), the control
  output, the tick's new probe and ESC samples, the wind estimate, the events of the probe
  watch, the loop statistics every ``Loop.STATS_EVERY`` ticks; the logged calibrations between
  ticks, where the reference applies them;
- each field from the value the reference has: the kernel's outputs (control.compiled
  ``OUT_*``), the logged values as the reference decodes them, the parameters in force;
- the probe watch's events and the loop statistics from the Loop's and LoopStats' own code, run
  at the ticks where they change;
- each message type encoded in one pass (the I/O process's msgspec structs), and the file
  written by :meth:`rig.recorder.Recorder.write_batch`, which cuts the same chunks as the
  recorder and compresses them on every core.

tests/test_rerun_log.py compares these logs with the Python re-run's, message for message.
"""

from __future__ import annotations

import contextlib
import gc
import math
import mmap
import os
import tempfile
from itertools import repeat
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.iosink import _wire_class
from rig.logio import LogError
from rig.messages import (
    CalibrationMsg,
    ControlMsg,
    EscMsg,
    EventMsg,
    ImuMsg,
    LoopStatsMsg,
    ProbeMsg,
    StateMsg,
    WindMsg,
    encode,
    encode_many,
)
from rig.recorder import TF_TOPIC, Recorder, frame_transforms_json
from rig.replay import (
    SLOT_CONTROL,
    SLOT_ESC,
    SLOT_EVENTS,
    SLOT_IMU,
    SLOT_LOOP,
    SLOT_PROBES,
    SLOT_STATE,
    SLOT_TF,
    SLOT_WIND,
    SLOTS,
    KernelRun,
    new_per_tick,
)

# The topics of a re-run's log, in the order a tick puts them.
_KINDS: list[tuple[str, type[Any] | None]] = [
    (ImuMsg.TOPIC, ImuMsg),
    (StateMsg.TOPIC, StateMsg),
    (TF_TOPIC, None),
    (ControlMsg.TOPIC, ControlMsg),
    (ProbeMsg.TOPIC, ProbeMsg),
    (EscMsg.TOPIC, EscMsg),
    (WindMsg.TOPIC, WindMsg),
    (EventMsg.TOPIC, EventMsg),
    (LoopStatsMsg.TOPIC, LoopStatsMsg),
    (CalibrationMsg.TOPIC, CalibrationMsg),
]
_KIND = {topic: i for i, (topic, _cls) in enumerate(_KINDS)}
_NAN3 = (math.nan, math.nan, math.nan)
_RAD_TO_DEG = 180.0 / math.pi  # math.degrees multiplies by this


class _Out:
    """The messages of one topic: encoded payloads, log times and order keys."""

    def __init__(self) -> None:
        self.datas: list[bytes] = []
        self.t_ns: list[Any] = []
        self.keys: list[Any] = []

    def add(self, datas: list[bytes], t_ns: Any, keys: Any) -> None:
        self.datas.extend(datas)
        self.t_ns.append(np.asarray(t_ns, dtype=np.int64))
        self.keys.append(np.asarray(keys, dtype=np.int64))


def _encode_all(cls: type[Any], columns: list[Any]) -> list[bytes]:
    """Each row of ``columns`` (one iterable per field of ``cls``) as rig.messages.encode
    gives it, through the I/O process's struct of ``cls``."""
    return encode_many(map(_wire_class(cls), *columns))


def _rows(a: Any) -> list[Any]:
    rows: list[Any] = np.ascontiguousarray(a).tolist()
    return rows


# The topics built in a forked child while this process builds the others (about half the
# numbers each); see write_log.
_CHILD_TOPICS = (ControlMsg.TOPIC, WindMsg.TOPIC)


def build_messages(
    run: KernelRun, cfg: RigConfig, topics: tuple[str, ...] | None = None
) -> dict[str, _Out]:
    """The messages of the re-run's log (of ``topics``, default all), by topic, encoded."""
    from control import compiled as cc
    from control.compiled import SATURATION_CODES

    assert run.full and run.loop is not None and run.imu is not None and run.out is not None
    assert run.cols is not None and run.modes is not None and run.q_d is not None
    assert run.cps is not None and run.captured is not None
    want = set(_KIND) if topics is None else set(topics)
    out, imu = run.out, run.imu
    m = len(imu)
    t_ns = run.t_ns
    t_s = run.t_s.tolist()
    seq = list(range(1, m + 1))
    tick_key = (np.arange(m, dtype=np.int64) + 1) * SLOTS
    got = {topic: _Out() for topic, _cls in _KINDS}
    seg = run.segment
    cps = np.array(run.cps)

    if "imu" in want:
        got["imu"].add(
            _encode_all(
                ImuMsg,
                [
                    t_s,
                    [d.seq for d in imu],
                    [d.device_time_ns for d in imu],
                    [d.quaternion_xyzw for d in imu],
                    [d.omega_B_rad_s for d in imu],
                    [d.accel_B_m_s2 for d in imu],
                ],
            ),
            t_ns,
            tick_key + SLOT_IMU,
        )
    quats = [d.quaternion_xyzw for d in imu]
    if "state" in want:
        # The rate the controller used: as logged unless a gyro bias was subtracted.
        gb = cps[:, [cc.CP_GB0, cc.CP_GB1, cc.CP_GB2]]
        has_gb = ~((gb[:, 0] == 0.0) & (gb[:, 1] == 0.0) & (gb[:, 2] == 0.0))
        omega: list[Any] = [d.omega_B_rad_s for d in imu]
        if has_gb.any():
            tick_gb = has_gb[seg]
            computed = _rows(out[:, cc.OUT_OMEGA : cc.OUT_OMEGA + 3])
            for j in np.flatnonzero(tick_gb).tolist():
                omega[j] = tuple(computed[j])
        got["state"].add(
            _encode_all(
                StateMsg,
                [
                    t_s,
                    seq,
                    quats,
                    omega,
                    run.q_d,
                    _rows(out[:, cc.OUT_E_R : cc.OUT_E_R + 3]),
                    _rows(out[:, cc.OUT_E_OMEGA : cc.OUT_E_OMEGA + 3]),
                    out[:, cc.OUT_PSI].tolist(),
                    (out[:, cc.OUT_THETA] * _RAD_TO_DEG).tolist(),
                    run.modes,
                ],
            ),
            t_ns,
            tick_key + SLOT_STATE,
        )
    if TF_TOPIC in want:
        got[TF_TOPIC].add(frame_transforms_json(quats, t_ns.tolist()), t_ns, tick_key + SLOT_TF)
    if "control" in want:
        names = {code: name for name, code in SATURATION_CODES.items()}
        seg_mode = [names[int(c)] for c in cps[:, cc.CP_SATURATION].tolist()]
        got["control"].add(
            _encode_all(
                ControlMsg,
                [
                    t_s,
                    seq,
                    _rows(out[:, cc.OUT_THRUST : cc.OUT_THRUST + 4]),
                    _rows(out[:, cc.OUT_DEMAND : cc.OUT_DEMAND + 4]),
                    _rows(out[:, cc.OUT_SATURATED : cc.OUT_SATURATED + 4] != 0.0),
                    _rows(out[:, cc.OUT_V : cc.OUT_V + 3]),
                    _rows(out[:, cc.OUT_V_APPLIED : cc.OUT_V_APPLIED + 3]),
                    _rows(out[:, cc.OUT_DELTA : cc.OUT_DELTA + 3]),
                    _rows(out[:, cc.OUT_U : cc.OUT_U + 3]),
                    out[:, cc.OUT_LEMMA1].tolist(),
                    out[:, cc.OUT_PROP2].tolist(),
                    _rows(out[:, cc.OUT_M_FF : cc.OUT_M_FF + 3]),
                    [seg_mode[i] for i in seg.tolist()],
                    (out[:, cc.OUT_USE_FF] != 0.0).tolist(),
                    _rows(run.cmd),
                    repeat(0.0, m),  # IMU sample to command: no time passes in a re-run
                ],
            ),
            t_ns,
            tick_key + SLOT_CONTROL,
        )
    if "probes" in want:
        _probes(run, cfg, got["probes"])
    if "esc" in want:
        _escs(run, got["esc"])
    if "wind" in want:
        status = [cc.STATUS_NAMES[int(c)] for c in out[:, cc.OUT_STATUS].tolist()]
        got["wind"].add(
            _encode_all(
                WindMsg,
                [
                    t_s,
                    seq,
                    _rows(out[:, cc.OUT_WIND : cc.OUT_WIND + 3]),
                    _rows(out[:, cc.OUT_STD : cc.OUT_STD + 3]),
                    status,
                    out[:, cc.OUT_N_USED].astype(np.int64).tolist(),
                    out[:, cc.OUT_N_REJECTED].astype(np.int64).tolist(),
                    repeat(_NAN3, m),
                ],
            ),
            t_ns,
            tick_key + SLOT_WIND,
        )
    if "events" in want:
        _events(run, got["events"])
    if "loop" in want:
        _stats(run, got["loop"])
    if "calibration" in want:
        for key, topic, msg, lt in run.captured:
            if topic != CalibrationMsg.TOPIC:
                raise AssertionError(f"the re-run put {topic!r} while it was prepared")
            got[topic].add([encode(msg)], [lt], [key])
    return got


_I64 = np.dtype("<i8")


class _Builder:
    """:func:`build_messages` of :data:`_CHILD_TOPICS` in a forked child, which leaves the
    payloads, log times and keys in a temporary file (written while this process builds the
    rest; a pipe would make the child wait for the reader). If there is no fork, or the child
    fails, :meth:`result` builds them here."""

    def __init__(self, run: KernelRun, cfg: RigConfig) -> None:
        self.run, self.cfg = run, cfg
        self.pid: int | None = None
        self.file: Any = None
        if not hasattr(os, "fork"):
            return
        self.file = tempfile.TemporaryFile(prefix="flowrig-rerun-")  # noqa: SIM115 (close())
        fd = self.file.fileno()
        try:
            pid = os.fork()
        except OSError:
            self.close()
            return
        if pid == 0:  # the child: build, write, leave without cleanup
            code = 1
            try:
                gc.disable()
                got = build_messages(run, cfg, _CHILD_TOPICS)
                parts: list[bytes] = []
                for topic in _CHILD_TOPICS:
                    o = got[topic]
                    lengths = np.fromiter(map(len, o.datas), dtype=_I64, count=len(o.datas))
                    t = np.concatenate(o.t_ns) if o.t_ns else np.zeros(0, _I64)
                    k = np.concatenate(o.keys) if o.keys else np.zeros(0, _I64)
                    parts += [
                        np.array([len(o.datas)], dtype=_I64).tobytes(),
                        lengths.tobytes(),
                        t.astype(_I64).tobytes(),
                        k.astype(_I64).tobytes(),
                        b"".join(o.datas),
                    ]
                data = memoryview(b"".join(parts))
                pos = 0
                while pos < len(data):
                    pos += os.pwrite(fd, data[pos:], pos)
                code = 0
            finally:
                os._exit(code)
        self.pid = pid

    def result(self) -> dict[str, _Out]:
        got: dict[str, _Out] | None = None
        if self.pid is not None:
            pid, self.pid = self.pid, None
            try:
                _pid, status = os.waitpid(pid, 0)
            except ChildProcessError:
                status = 1
            if status == 0:
                fd = self.file.fileno()
                size = os.fstat(fd).st_size
                if size:
                    with mmap.mmap(fd, size, access=mmap.ACCESS_READ) as mm:
                        got = _unpack(mm)
        self.close()
        if got is None:  # no child, or it failed: build them here
            got = build_messages(self.run, self.cfg, _CHILD_TOPICS)
        return got

    def close(self) -> None:
        if self.pid is not None:
            pid, self.pid = self.pid, None
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        if self.file is not None:
            self.file.close()
            self.file = None


def _unpack(blob: Any) -> dict[str, _Out] | None:
    """The child's output (see _Builder), or None if it is incomplete."""
    got: dict[str, _Out] = {}
    pos = 0
    view = memoryview(blob)
    for topic in _CHILD_TOPICS:
        if pos + 8 > len(blob):
            return None
        n = int(np.frombuffer(blob, _I64, 1, pos)[0])
        pos += 8
        if n < 0 or pos + 24 * n > len(blob):
            return None
        lengths = np.frombuffer(blob, _I64, n, pos)
        t = np.frombuffer(blob, _I64, n, pos + 8 * n)
        k = np.frombuffer(blob, _I64, n, pos + 16 * n)
        pos += 24 * n
        total = int(lengths.sum())
        if pos + total > len(blob):
            return None
        ends = (np.cumsum(lengths) + pos).tolist()
        starts = [pos, *ends[:-1]]
        o = _Out()
        o.datas = [view[a:b].tobytes() for a, b in zip(starts, ends, strict=True)]
        o.t_ns, o.keys = [t.copy()], [k.copy()]
        got[topic] = o
        pos += total
    return got if pos == len(blob) else None


def _probes(run: KernelRun, cfg: RigConfig, dst: _Out) -> None:
    """The new probe samples of each tick (Loop.put_tick's ProbeMsg)."""
    assert run.cols is not None
    recs = run.cols["probes"].recs
    sel = run.probe_sel.tolist()
    if not sel:
        return
    kept = [recs[i] for i in sel]
    names = [p.name for p in cfg.probe]
    probe = [r.probe for r in kept]
    dp = [
        math.nan if r.differential_pressure_Pa is None else r.differential_pressure_Pa for r in kept
    ]
    temp = [math.nan if r.temperature_K is None else r.temperature_K for r in kept]
    dst.add(
        _encode_all(
            ProbeMsg,
            [
                run.probe_t_s.tolist(),
                [r.seq for r in kept],
                probe,
                [names[i] for i in probe],
                dp,
                temp,
            ],
        ),
        run.cols["probes"].t_ns[run.probe_sel],
        (run.probe_row + 1) * SLOTS + SLOT_PROBES + np.array(probe, dtype=np.int64),
    )


def _escs(run: KernelRun, dst: _Out) -> None:
    """The new ESC telemetry of each tick: of each ESC's samples in a tick the last, if its
    time differs from that ESC's sample of the last tick it had one (EscBank.telemetry and
    the Loop's filter), in ESC order (Loop.put_tick's EscMsg)."""
    assert run.cols is not None
    topic = run.cols["esc"]
    if not topic.recs:
        return
    row = run.row
    index = np.array([r.index for r in topic.recs], dtype=np.int64)
    e_row = np.where(topic.tick >= 0, row[np.maximum(topic.tick, 0)], -1)
    t = topic.t_ns
    sel = new_per_tick(e_row, index, t, 4)
    if sel.size == 0:
        return
    kept = [topic.recs[i] for i in sel.tolist()]
    nan = math.nan

    def f(x: Any) -> float:
        return nan if x is None else x  # typed float already; None is a logged NaN

    dst.add(
        _encode_all(
            EscMsg,
            [
                ((t[sel] - run.t0) * 1e-9).tolist(),
                [r.index for r in kept],
                [f(r.rpm) for r in kept],
                [f(r.voltage_V) for r in kept],
                [f(r.current_A) for r in kept],
                [f(r.temperature_K) for r in kept],
                [r.error_count for r in kept],
            ],
        ),
        t[sel],
        (e_row[sel] + 1) * SLOTS + SLOT_ESC + index[sel],
    )


def _events(run: KernelRun, dst: _Out) -> None:
    """The probe watch's events (Loop._watch_probes), from its own code, at each tick where a
    probe falls silent or comes back."""
    assert run.loop is not None and run.clock is not None and run.modes is not None
    loop, clock = run.loop, run.clock
    sel = run.probe_sel
    if sel.size == 0:
        return
    assert run.cols is not None
    p_t = run.cols["probes"].t_ns[sel]
    p_idx = np.array([run.cols["probes"].recs[i].probe for i in sel.tolist()], dtype=np.int64)
    p_row = run.probe_row
    m = len(run.t_s)
    now = run.t_ns
    limit_ns = loop.supervisor.limits.probe_timeout_s * 1e9
    ticks = np.arange(m)
    lost_cols = []
    probes = sorted(set(p_idx.tolist()))
    last_of: dict[int, Any] = {}
    first_row: dict[int, int] = {}
    for i in probes:
        mine = np.flatnonzero(p_idx == i)  # in tick order
        rows = p_row[mine]
        at = np.searchsorted(rows, ticks, side="right") - 1
        seen = at >= 0
        last = np.where(seen, p_t[mine][np.maximum(at, 0)], 0)
        last_of[i] = last
        first_row[i] = int(rows[0])
        lost_cols.append(seen & (now - last > limit_ns))
    lost = np.stack(lost_cols, axis=1)
    change = np.flatnonzero(
        (lost != np.vstack([np.zeros((1, len(probes)), bool), lost[:-1]])).any(axis=1)
    )
    if change.size == 0:
        return
    # Loop._probe_last_ns holds the probes in the order they were first seen (within a tick,
    # probe order).
    order = sorted(probes, key=lambda i: (first_row[i], i))
    sup = loop.supervisor
    from rig.supervisor import Mode

    datas: list[bytes] = []
    times: list[int] = []
    keys: list[int] = []
    for j in change.tolist():
        loop._probe_last_ns = {i: int(last_of[i][j]) for i in order if first_row[i] <= j}
        clock.t_ns = int(now[j])
        sup.mode = Mode(run.modes[j])
        loop._watch_probes(float(run.t_s[j]))
        pending = loop._pending_events  # one event per probe at most: < SLOT_LOOP - SLOT_EVENTS
        for e, ev in enumerate(pending):
            datas.append(encode(EventMsg(ev.t_s, ev.previous, ev.mode, ev.kind, ev.reason)))
            times.append(int(now[j]))
            keys.append((j + 1) * SLOTS + SLOT_EVENTS + e)
        pending.clear()
    dst.add(datas, times, keys)


def _stats(run: KernelRun, dst: _Out) -> None:
    """Loop statistics every STATS_EVERY ticks: :func:`rig.runtime.stats_message` of the
    aggregates LoopStats.record keeps (the periods between the ticked samples in integer ns,
    their sequence gaps, and no time between sample and command)."""
    from rig.runtime import stats_message

    assert run.loop is not None and run.imu is not None
    loop = run.loop
    every = loop.STATS_EVERY
    m = len(run.imu)
    at = np.arange(every - 1, m, every)  # ticks whose seq is a multiple of STATS_EVERY
    if at.size == 0:
        return
    window = loop.stats.window
    periods = np.diff(run.t_ns).tolist()  # Python ints: sums of squares stay exact
    seqs = np.array([d.seq for d in run.imu], dtype=np.int64)
    gaps = seqs[1:] - seqs[:-1] - 1
    missed = np.concatenate(([0], np.cumsum(np.where(gaps > 0, gaps, 0))))
    datas = []
    for j in at.tolist():
        w = periods[max(0, j - window) : j]
        msg = stats_message(
            float(run.t_s[j]),
            ticks=j + 1,
            window=min(j + 1, window),
            n_periods=len(w),
            period_sum_ns=sum(w),
            period_sq_ns2=sum(x * x for x in w),
            period_max_ns=max(w) if w else None,
            latency_p50_ns=0,
            latency_max_ns=0,
            compute_max_ns=0,
            overruns=0,
            missed_imu=int(missed[j]),
            dropped=0,
        )
        datas.append(encode(msg))
    dst.add(datas, run.t_ns[at], (at + 1) * SLOTS + SLOT_LOOP)


def write_log(run: KernelRun, cfg: RigConfig, path: Path) -> None:
    """Write the re-run's log at ``path`` (as ``open_sink(cfg, path, "rerun")`` would)."""
    from rig.dryrun import _attachments, log_metadata

    enabled = gc.isenabled()
    gc.disable()  # hundreds of thousands of small objects, no cycles
    try:
        child = _Builder(run, cfg)
        try:
            got = build_messages(run, cfg, tuple(t for t in _KIND if t not in _CHILD_TOPICS))
            got.update(child.result())
        finally:
            child.close()
        datas: list[bytes] = []
        kinds, times, keys = [], [], []
        for topic, o in got.items():
            if not o.datas:
                continue
            datas.extend(o.datas)
            kinds.append(np.full(len(o.datas), _KIND[topic], dtype=np.int64))
            times.extend(o.t_ns)
            keys.extend(o.keys)
        key = np.concatenate(keys) if keys else np.zeros(0, dtype=np.int64)
        order = np.argsort(key, kind="stable")
        kind_of = np.concatenate(kinds)[order] if kinds else key
        log_times = np.concatenate(times)[order] if times else key
        ordered = [datas[i] for i in order.tolist()]
        del datas, got
        try:
            rec = Recorder(
                path,
                chunk_size=cfg.log.chunk_size_bytes,
                metadata=log_metadata(cfg, "rerun"),
                attachments=_attachments(cfg),
            )
            try:
                rec.write_batch(_KINDS, kind_of, ordered, log_times)
            finally:
                rec.close()
        except OSError as err:
            raise LogError(f"{path}: cannot write the re-run's log: {err}") from err
    finally:
        if enabled:
            gc.enable()


__all__ = ["build_messages", "write_log"]
