"""The new log of a compiled re-run: the reference's messages, built a whole log at a time.

``rig replay LOG --rerun`` writes what the Python re-run (rig/replay.py ``_FastTick`` and
:meth:`rig.runtime.Loop.put_tick`, recorded by the I/O process) writes, message for message
and byte for byte, from the arrays of :func:`rig.replay.compiled_run`:

- per tick, in the Loop's order: the IMU sample, the state (and its ``/tf`` where due), the control
  output, the tick's new probe and ESC samples, the wind estimate, the events of the probe
  watch, the loop statistics every ``Loop.STATS_EVERY`` ticks; the logged calibrations between
  ticks, where the reference applies them;
- each field from the value the reference has: the kernel's outputs (control.compiled
  ``OUT_*``), the logged values as the reference decodes them, the parameters in force;
- the probe watch's events and the loop statistics from the Loop's and LoopStats' own code, run
  at the ticks where they change;
- each message type encoded in one pass (CDR from columns by rig.cdr, JSON through the I/O
  process's msgspec structs), and the file
  written by :meth:`rig.recorder.Recorder.write_batch`, which cuts the same chunks as the
  recorder and compresses them on every core.

tests/test_rerun_log.py compares these logs with the Python re-run's, message for message.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from itertools import accumulate, repeat
from pathlib import Path
from typing import Any

import numpy as np

from rig.cdr import LAYOUTS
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
from rig.recorder import (
    TF_TOPIC,
    Payloads,
    Recorder,
    frame_transforms_json,
    tf_period_ns,
    transforms_due,
)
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
    """The messages of one topic: encoded payloads (and their lengths), log times and order
    keys."""

    def __init__(self) -> None:
        self.pieces: list[Any] = []
        self.lengths: list[Any] = []
        self.t_ns: list[Any] = []
        self.keys: list[Any] = []

    def add(self, datas: list[bytes] | _Joined, t_ns: Any, keys: Any) -> None:
        if isinstance(datas, _Joined):
            self.pieces.append(datas.buf)
            self.lengths.append(datas.lengths)
        else:
            self.pieces.extend(datas)
            self.lengths.append(np.fromiter(map(len, datas), dtype=np.int64, count=len(datas)))
        self.t_ns.append(np.asarray(t_ns, dtype=np.int64))
        self.keys.append(np.asarray(keys, dtype=np.int64))

    def __len__(self) -> int:
        return sum(len(x) for x in self.lengths)


class _Joined:
    """Payloads in one buffer, one after another, with their lengths (a CDR topic's)."""

    def __init__(self, buf: bytes, lengths: Any) -> None:
        self.buf, self.lengths = buf, lengths


def _encode_all(encoding: str, cls: type[Any], columns: list[Any]) -> list[bytes] | _Joined:
    """Each row of ``columns`` (one iterable per field of ``cls``) as the recorder of a log of
    ``encoding`` (log.encoding) encodes it: JSON as rig.messages.encode gives it, through the
    I/O process's struct of ``cls``; CDR by the layout's encoder (rig.cdr)."""
    lay = LAYOUTS.get(cls) if encoding == "cdr" else None
    if lay is None:
        return encode_many(map(_wire_class(cls), *columns))
    # CDR: the whole topic from columns at once (rig.cdr), its payloads in one buffer
    n = min(len(c) for c in columns if not isinstance(c, repeat))
    # a repeat()'s value is given once: encode_columns broadcasts it
    cols = {
        name: next(c) if isinstance(c, repeat) else c
        for name, c in zip(lay.order, columns, strict=True)
    }
    buf, _starts, lengths = lay.encode_columns(cols, n, fast=True)
    return _Joined(buf, lengths)


def _same(a: Any) -> Any:
    return a


def _tolist(a: Any) -> Any:
    return a.tolist()


def build_messages(
    run: KernelRun,
    cfg: RigConfig,
    topics: tuple[str, ...] | None = None,
    lo: int = 0,
    hi: int | None = None,
) -> dict[str, _Out]:
    """The messages of ticks ``lo`` to ``hi - 1`` (default all) of the re-run's log (of
    ``topics``, default all), by topic, encoded; with the calibrations after those ticks (and
    for ``lo`` 0 before the first). Blocks must be built in order (the probe watch's state)."""
    from control import compiled as cc
    from control.compiled import SATURATION_CODES

    assert run.full and run.loop is not None and run.imu is not None and run.out is not None
    assert run.cols is not None and run.modes is not None and run.q_d is not None
    assert run.cps is not None and run.captured is not None
    want = set(_KIND) if topics is None else set(topics)
    hi = len(run.imu) if hi is None else hi
    out, imu = run.out[lo:hi], run.imu[lo:hi]
    m = hi - lo
    t_ns = run.t_ns[lo:hi]
    cdr = cfg.log.encoding == "cdr"
    # Arrays for CDR (rig.cdr encodes columns), Python values for JSON
    py = _same if cdr else _tolist
    t_s = py(run.t_s[lo:hi])
    seq = py(np.arange(lo + 1, hi + 1, dtype=np.int64))
    tick_key = (np.arange(lo, hi, dtype=np.int64) + 1) * SLOTS
    got = {topic: _Out() for topic, _cls in _KINDS}
    seg = run.segment[lo:hi]
    cps = np.array(run.cps)

    # The logged IMU fields: arrays for CDR, else the values the reference decodes
    col = imu.column if cdr else imu.values

    def vec(at: int, k: int = 3) -> Any:
        """Each tick's ``k`` values from OUT_* index ``at`` on (rows of a list, or an array)."""
        return py(out[:, at : at + k])

    if "imu" in want:
        got["imu"].add(
            _encode_all(
                cfg.log.encoding,
                ImuMsg,
                [
                    t_s,
                    col("seq"),
                    col("device_time_ns"),
                    col("quaternion_xyzw"),
                    col("omega_B_rad_s"),
                    col("accel_B_m_s2"),
                ],
            ),
            t_ns,
            tick_key + SLOT_IMU,
        )
    quats = col("quaternion_xyzw")
    if "state" in want:
        # The rate the controller used: as logged unless a gyro bias was subtracted.
        gb = cps[:, [cc.CP_GB0, cc.CP_GB1, cc.CP_GB2]]
        has_gb = ~((gb[:, 0] == 0.0) & (gb[:, 1] == 0.0) & (gb[:, 2] == 0.0))
        omega: Any = col("omega_B_rad_s")
        if has_gb.any():
            tick_gb = has_gb[seg]
            computed = vec(cc.OUT_OMEGA)
            if cdr:
                omega = np.array(omega, dtype=np.float64)
                omega[tick_gb] = computed[tick_gb]
            else:
                omega = list(omega)
                for j in np.flatnonzero(tick_gb).tolist():
                    omega[j] = tuple(computed[j])
        got["state"].add(
            _encode_all(
                cfg.log.encoding,
                StateMsg,
                [
                    t_s,
                    seq,
                    quats,
                    omega,
                    py(run.q_d[lo:hi]),
                    vec(cc.OUT_E_R),
                    vec(cc.OUT_E_OMEGA),
                    py(out[:, cc.OUT_PSI]),
                    py(out[:, cc.OUT_THETA] * _RAD_TO_DEG),
                    run.modes[lo:hi],
                ],
            ),
            t_ns,
            tick_key + SLOT_STATE,
        )
    if TF_TOPIC in want:  # the states the recorder gives a frame transform (Recorder.write)
        period = tf_period_ns(cfg.log.tf_rate_hz)
        due = transforms_due(t_ns, period, int(run.t_ns[lo - 1]) if lo else None)
        tf_t = t_ns[due]
        got[TF_TOPIC].add(
            frame_transforms_json(imu.values("quaternion_xyzw", due), tf_t.tolist()),
            tf_t,
            tick_key[due] + SLOT_TF,
        )
    if "control" in want:
        names = {code: name for name, code in SATURATION_CODES.items()}
        seg_mode = [names[int(c)] for c in cps[:, cc.CP_SATURATION].tolist()]
        got["control"].add(
            _encode_all(
                cfg.log.encoding,
                ControlMsg,
                [
                    t_s,
                    seq,
                    vec(cc.OUT_THRUST, 4),
                    vec(cc.OUT_DEMAND, 4),
                    py(out[:, cc.OUT_SATURATED : cc.OUT_SATURATED + 4] != 0.0),
                    vec(cc.OUT_V),
                    vec(cc.OUT_V_APPLIED),
                    vec(cc.OUT_DELTA),
                    vec(cc.OUT_U),
                    py(out[:, cc.OUT_LEMMA1]),
                    py(out[:, cc.OUT_PROP2]),
                    vec(cc.OUT_M_FF),
                    [seg_mode[i] for i in seg.tolist()],
                    py(out[:, cc.OUT_USE_FF] != 0.0),
                    py(run.cmd[lo:hi]),
                    repeat(0.0, m),  # IMU sample to command: no time passes in a re-run
                ],
            ),
            t_ns,
            tick_key + SLOT_CONTROL,
        )
    if "probes" in want:
        _probes(run, cfg, got["probes"], lo, hi)
    if "esc" in want:
        _escs(run, cfg, got["esc"], lo, hi)
    if "wind" in want:
        status = [cc.STATUS_NAMES[int(c)] for c in out[:, cc.OUT_STATUS].tolist()]
        got["wind"].add(
            _encode_all(
                cfg.log.encoding,
                WindMsg,
                [
                    t_s,
                    seq,
                    vec(cc.OUT_WIND),
                    vec(cc.OUT_STD),
                    status,
                    py(out[:, cc.OUT_N_USED].astype(np.int64)),
                    py(out[:, cc.OUT_N_REJECTED].astype(np.int64)),
                    repeat(_NAN3, m),
                ],
            ),
            t_ns,
            tick_key + SLOT_WIND,
        )
    if "events" in want:
        _events(run, got["events"], lo, hi)
    if "loop" in want:
        _stats(run, cfg, got["loop"], lo, hi)
    if "calibration" in want:
        key_lo, key_hi = (lo + 1) * SLOTS if lo else 0, (hi + 1) * SLOTS
        for key, topic, msg, lt in run.captured:
            if not key_lo <= key < key_hi:
                continue
            if topic != CalibrationMsg.TOPIC:
                raise AssertionError(f"the re-run put {topic!r} while it was prepared")
            got[topic].add([encode(msg)], [lt], [key])
    return got


_I64 = np.dtype("<i8")


def _cat(parts: list[Any]) -> Any:
    return np.concatenate(parts) if parts else np.zeros(0, _I64)


def _pick(topic: Any, name: str, sel: Any, cdr: bool) -> Any:
    """Field ``name`` of a topic's messages ``sel``, as the new log takes it: an array of a
    CDR topic's column (its Python values for a JSON log), else the records' values, a None
    (a logged NaN, as the reference's _f reads it) as NaN."""
    if topic.cols is not None:
        v = topic.cols[name][sel]
        return v if cdr else v.tolist()
    recs = topic.recs
    nan = math.nan
    return [nan if x is None else x for x in (getattr(recs[i], name) for i in sel.tolist())]


def _probes(run: KernelRun, cfg: RigConfig, dst: _Out, lo: int, hi: int) -> None:
    """The new probe samples of ticks lo to hi - 1 (Loop.put_tick's ProbeMsg)."""
    assert run.cols is not None
    topic = run.cols["probes"]
    mine = (run.probe_row >= lo) & (run.probe_row < hi)
    sel_a, row_a, t_s_a = run.probe_sel[mine], run.probe_row[mine], run.probe_t_s[mine]
    if not sel_a.size:
        return
    cdr = cfg.log.encoding == "cdr"
    names = [p.name for p in cfg.probe]
    probe = np.asarray(_pick(topic, "probe", sel_a, cdr), dtype=np.int64).tolist()
    dst.add(
        _encode_all(
            cfg.log.encoding,
            ProbeMsg,
            [
                t_s_a if cdr else t_s_a.tolist(),
                _pick(topic, "seq", sel_a, cdr),
                probe,
                [names[i] for i in probe],
                _pick(topic, "differential_pressure_Pa", sel_a, cdr),
                _pick(topic, "temperature_K", sel_a, cdr),
            ],
        ),
        run.cols["probes"].t_ns[sel_a],
        (row_a + 1) * SLOTS + SLOT_PROBES + np.array(probe, dtype=np.int64),
    )


def _escs(run: KernelRun, cfg: RigConfig, dst: _Out, lo: int, hi: int) -> None:
    """The new ESC telemetry of ticks lo to hi - 1: of each ESC's samples in a tick the last,
    if its time differs from that ESC's sample of the last tick it had one (EscBank.telemetry
    and the Loop's filter), in ESC order (Loop.put_tick's EscMsg)."""
    assert run.cols is not None
    topic = run.cols["esc"]
    if not len(topic):
        return
    index = np.asarray(topic.column("index"), dtype=np.int64).reshape(-1)
    e_row = np.where(topic.tick >= 0, run.row[np.maximum(topic.tick, 0)], -1)
    if run.esc_sel is None:  # the whole log's, once
        run.esc_sel = new_per_tick(e_row, index, topic.t_ns, 4)
    sel = run.esc_sel
    sel = sel[(e_row[sel] >= lo) & (e_row[sel] < hi)]
    t = topic.t_ns
    if sel.size == 0:
        return
    cdr = cfg.log.encoding == "cdr"
    t_s = (t[sel] - run.t0) * 1e-9
    dst.add(
        _encode_all(
            cfg.log.encoding,
            EscMsg,
            [
                t_s if cdr else t_s.tolist(),
                _pick(topic, "index", sel, cdr),
                _pick(topic, "rpm", sel, cdr),
                _pick(topic, "voltage_V", sel, cdr),
                _pick(topic, "current_A", sel, cdr),
                _pick(topic, "temperature_K", sel, cdr),
                _pick(topic, "error_count", sel, cdr),
            ],
        ),
        t[sel],
        (e_row[sel] + 1) * SLOTS + SLOT_ESC + index[sel],
    )


def _events(run: KernelRun, dst: _Out, lo: int, hi: int) -> None:
    """The probe watch's events (Loop._watch_probes), from its own code, at each tick from lo
    to hi - 1 where a probe falls silent or comes back (blocks in order: the Loop keeps which
    probes are lost)."""
    assert run.loop is not None and run.clock is not None and run.modes is not None
    loop, clock = run.loop, run.clock
    sel = run.probe_sel
    if sel.size == 0:
        return
    assert run.cols is not None
    p_t = run.cols["probes"].t_ns[sel]
    p_idx = np.asarray(run.cols["probes"].column("probe"), dtype=np.int64).reshape(-1)[sel]
    p_row = run.probe_row
    now = run.t_ns
    limit_ns = loop.supervisor.limits.probe_timeout_s * 1e9
    a = max(lo - 1, 0)  # the tick before the block, for what changes at its first tick
    ticks = np.arange(a, hi)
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
        lost_cols.append(seen & (now[a:hi] - last > limit_ns))
    lost = np.stack(lost_cols, axis=1)
    before = lost[:1] if lo > 0 else np.zeros((1, len(probes)), bool)
    now_lost = lost[1:] if lo > 0 else lost
    previous = np.vstack([before, now_lost[:-1]])
    change = lo + np.flatnonzero((now_lost != previous).any(axis=1))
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
        loop._probe_last_ns = {i: int(last_of[i][j - a]) for i in order if first_row[i] <= j}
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


# The loop statistics' window sums are taken in int64 below this bound (2^63), exact.
INT64_SUMS_BELOW = 2**63


def _stats(run: KernelRun, cfg: RigConfig, dst: _Out, lo: int, hi: int) -> None:
    """Loop statistics every STATS_EVERY ticks: :func:`rig.runtime.stats_message` of the
    aggregates LoopStats.record keeps (the periods between the ticked samples in integer ns,
    their sequence gaps, and no time between sample and command)."""
    from rig.runtime import stats_message

    assert run.loop is not None and run.imu is not None
    loop = run.loop
    every = loop.STATS_EVERY
    at = np.arange(every - 1, hi, every)  # ticks whose seq is a multiple of STATS_EVERY
    at = at[at >= lo]
    if at.size == 0:
        return
    window = loop.stats.window
    a = max(0, lo - window)  # the periods of the first message's window start here
    per = np.diff(run.t_ns[a:hi])
    w_lo = np.maximum(0, at - window) - a
    w_hi = at - a
    full = w_hi > w_lo
    # Each window's sums and max (LoopStats keeps them in Python ints, exact): by reduceat
    # over (start, end) pairs (an end is the next pair's start or past it: the odd results),
    # in int64 where no window's sum of squares can reach 2^63; else from Python prefix sums.
    n_msg = len(at)
    w_sum: list[int] = [0] * n_msg
    w_sq: list[int] = [0] * n_msg
    w_max: list[Any] = [None] * n_msg
    if full.any():
        pairs = np.stack((w_lo[full], w_hi[full]), axis=1).reshape(-1)
        padded = np.append(per, 0)
        where = np.flatnonzero(full).tolist()
        biggest = int(np.abs(per).max()) if per.size else 0
        if biggest**2 * window < INT64_SUMS_BELOW:
            sums = np.add.reduceat(padded, pairs)[0::2].tolist()
            squares = np.add.reduceat(padded * padded, pairs)[0::2].tolist()
        else:  # a gap of over 0.1 s among a window of 800 periods
            periods = per.tolist()
            s1 = list(accumulate(periods, initial=0))
            s2 = list(accumulate((x * x for x in periods), initial=0))
            spans = list(zip(w_lo[full].tolist(), w_hi[full].tolist(), strict=True))
            sums = [s1[v] - s1[u] for u, v in spans]
            squares = [s2[v] - s2[u] for u, v in spans]
        maxima = np.maximum.reduceat(padded, pairs)[0::2].tolist()
        for i, v1, v2, mx in zip(where, sums, squares, maxima, strict=True):
            w_sum[i], w_sq[i], w_max[i] = v1, v2, mx
    if run.missed is None:  # the whole log's, once
        seqs = np.asarray(run.imu.column("seq"), dtype=np.int64)
        gaps = seqs[1:] - seqs[:-1] - 1
        run.missed = np.concatenate(([0], np.cumsum(np.where(gaps > 0, gaps, 0))))
    missed = run.missed
    lay = LAYOUTS.get(LoopStatsMsg) if cfg.log.encoding == "cdr" else None
    datas = []
    for i, (j, u, v) in enumerate(zip(at.tolist(), w_lo.tolist(), w_hi.tolist(), strict=True)):
        msg = stats_message(
            float(run.t_s[j]),
            ticks=j + 1,
            window=min(j + 1, window),
            n_periods=v - u,
            period_sum_ns=w_sum[i],
            period_sq_ns2=w_sq[i],
            period_max_ns=w_max[i],
            latency_p50_ns=0,
            latency_max_ns=0,
            compute_max_ns=0,
            overruns=0,
            missed_imu=int(missed[j]),
            dropped=0,
        )
        datas.append(encode(msg) if lay is None else lay.encode_msg(msg))
    dst.add(datas, run.t_ns[at], (at + 1) * SLOTS + SLOT_LOOP)


# Ticks built and written together: about 160 MB of messages at a time (82 s at 800 Hz), so
# that the memory a re-run needs besides the log's columns does not grow with the log.
BLOCK_TICKS = 1 << 16


def write_log(
    run: KernelRun, cfg: RigConfig, path: Path, revision: Callable[[], str] | None = None
) -> None:
    """Write the re-run's log at ``path`` (as ``open_sink(cfg, path, "rerun")`` would), a
    block of ticks at a time; ``revision``: its git revision's (dryrun.git_revision_started).
    Its one caller, the compiled re-run, has the cyclic collector paused (replay.gc_paused)."""
    from rig.dryrun import recorder_options

    assert run.imu is not None
    m = len(run.imu)
    try:
        rec = Recorder(path, **recorder_options(cfg, "rerun", revision))
    except OSError as err:
        raise LogError(f"{path}: cannot write the re-run's log: {err}") from err
    try:
        for lo in range(0, m, BLOCK_TICKS):
            hi = min(m, lo + BLOCK_TICKS)
            kind_of, payloads, log_times = _block(run, cfg, lo, hi)
            rec.write_batch(_KINDS, kind_of, payloads, log_times)
            del payloads  # before the next block is built
    except OSError as err:
        rec.abort()
        raise LogError(f"{path}: cannot write the re-run's log: {err}") from err
    except BaseException:
        rec.abort()
        raise
    try:
        rec.close()
    except OSError as err:
        raise LogError(f"{path}: cannot write the re-run's log: {err}") from err


class _Columns:
    """Per message of a block: its kind, where its payload is (offset, length), its log time
    and order key; gathered a topic at a time."""

    def __init__(self) -> None:
        self.kinds: list[Any] = []
        self.starts: list[Any] = []
        self.lengths: list[Any] = []
        self.times: list[Any] = []
        self.keys: list[Any] = []

    def joined(self, got: dict[str, _Out]) -> bytes:
        """The payloads of ``got`` in one buffer, their columns added."""
        pieces: list[Any] = []
        end = 0
        for topic, o in got.items():
            if not len(o):
                continue
            pieces.extend(o.pieces)
            size = _cat(o.lengths)
            self.kinds.append(np.full(len(size), _KIND[topic], dtype=np.int64))
            self.starts.append(end + np.cumsum(size) - size)
            self.lengths.append(size)
            self.times.append(_cat(o.t_ns))
            self.keys.append(_cat(o.keys))
            end += int(size.sum())
        return b"".join(pieces)


def _block(run: KernelRun, cfg: RigConfig, lo: int, hi: int) -> tuple[Any, Payloads, Any]:
    """Ticks lo to hi - 1's messages in log order: (kind of each, payloads, log times).

    All are built in this process. A forked child built the control and wind messages until
    their encoders were numba's: then a 60 s log's block (48000 ticks, 6 alternating builds)
    took 194-304 ms here (median 200) and 214-235 with the child (median 218), whose fork and
    copied pages cost more than its share."""
    cols = _Columns()
    buf = cols.joined(build_messages(run, cfg, None, lo, hi))
    order = np.argsort(_cat(cols.keys), kind="stable")
    payloads = Payloads(buf, _cat(cols.starts)[order], _cat(cols.lengths)[order])
    return _cat(cols.kinds)[order], payloads, _cat(cols.times)[order]


__all__ = ["build_messages", "write_log"]
