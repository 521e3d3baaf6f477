"""Soak test (issue #10): one long lockstep dry run with gusts and injected faults, watched for
sequence gaps, memory growth and leaked tasks, threads and file handles (``rig soak``).

The run is one :func:`rig.dryrun.run_lockstep` of a scenario built here (:func:`soak_scenario`)
on the configured devices, which must be the wire-level twins of the shipped ``rig.toml`` (the
real drivers reading a VN-100 twin on a pty and DroneCAN twins on a virtual bus), recorded to
MCAP by the I/O process as every dry run is:

* wind: two trains of 1-cosine gusts (``[[wind.gust]]`` with a large ``count``), along x and y,
  over the whole run;
* faults (``[[fault]]``, seeded): the run is cut into rounds (about 2 min each in a 1 h soak,
  one round in a short one); in every round each episode of two independent lanes happens
  once, in random order and at a random time inside its slot, so that the same twin knob is
  never touched by two faults at once (an undo restores the value seen at the start):

  - probe lane: drop / corrupt / latency bursts on every probe node, one probe silent, all
    probes silent (the supervisor's degraded mode: inertial-only control, then recovered);
  - device lane: IMU frames corrupted / garbage on the line / frames truncated at a low
    probability, ESC telemetry dropped;

  plus CAN error frames on the twin bus at a low probability per step for the whole run
  (``twins.bus.error_frame_probability``; the FaultInjector has no error-frame kind).
  Every episode is one the rig must ride through with the motors running.

The monitor (``run_lockstep(monitor=...)``, once per simulated second) samples the RSS of this
process and of the I/O process (``loop.sink.pid``), the open file descriptors
(``/proc/self/fd``), the threads (``threading.active_count()`` and ``/proc/self/task``) and the
asyncio tasks. The first 10 % of the run (at least 60 s, at most half the run) is warm-up; the
memory growth is (end - warm-up end) / warm-up end, and the largest value after warm-up is
reported too. Before the run and after it (the event loop closed, garbage collected) the
threads, descriptors and tasks are counted again: they must be back where they were.

After the run the log is read back: the payload ``seq`` of every per-tick topic (``state``,
``control``, ``wind``) must run 1, 2, 3 ... without a gap; the recorder's per-channel MCAP
sequence must have no gap on any channel; the log must be complete; the supervisor must never
have left ACTIVE during the run (every ``state`` of the run ACTIVE, no FAILSAFE or E-STOP
transition in ``events``); degraded / recovered events must match the all-probes-silent
episodes; and the ticks must add up: run ticks + IMU frames lost = duration x rate. IMU frames
lost to the injected faults are counted from the device time (VN-100 TimeStartup) of the
``imu`` topic (the driver numbers only the frames it decoded, so ``imu.seq`` has no gaps) and
attributed to the IMU fault windows; a frame lost outside every IMU fault window fails.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import multiprocessing
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import ConfigError
from rig.config import RigConfig, from_dict, to_dict
from rig.scenario import Scenario, scenario_from_dict

DEFAULT_DURATION_S = 3600.0
MEMORY_GROWTH_LIMIT = 0.05
"""Largest accepted RSS growth after warm-up (fraction of the warm-up value)."""
WARMUP_FRACTION = 0.1
MIN_WARMUP_S = 60.0
PER_TICK_TOPICS = ("state", "control", "wind")
"""Topics with one message per processed tick, numbered by the loop's ``seq``."""
READ_TOPICS = (*PER_TICK_TOPICS, "imu", "events")
CAN_ERROR_FRAME_PROBABILITY = 0.002
"""Per 800 Hz twin step: about 1.6 CAN error frames a second for the whole run."""
ROUND_S = 120.0
GAP_S = 1.0
"""Quiet time at least between two episodes of one lane (the rig recovers)."""


# --- the scenario ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Episode:
    """One kind of fault episode; ``device = "probe:*"`` is one probe chosen at random."""

    label: str
    device: str
    kind: str
    value: float
    duration_s: float


PROBE_LANE: tuple[Episode, ...] = (
    Episode("probe drop burst", "probes", "drop", 0.2, 2.0),
    Episode("probe corrupt burst", "probes", "corrupt", 0.2, 2.0),
    Episode("probe latency burst", "probes", "latency", 20, 2.0),
    Episode("one probe silent", "probe:*", "silent", 1.0, 3.0),
    Episode("all probes silent", "probes", "silent", 1.0, 3.0),
)
DEVICE_LANE: tuple[Episode, ...] = (
    Episode("IMU corrupt", "imu", "corrupt", 0.004, 4.0),
    Episode("IMU garbage", "imu", "garbage", 0.004, 4.0),
    Episode("IMU truncate", "imu", "truncate", 0.004, 4.0),
    Episode("ESC telemetry drop", "escs", "drop", 0.2, 3.0),
)
ALL_PROBES_SILENT = "all probes silent"
IMU_LABELS = ("IMU corrupt", "IMU garbage", "IMU truncate")


@dataclass(frozen=True, slots=True)
class PlannedFault:
    t_s: float
    label: str
    device: str
    kind: str
    value: float
    duration_s: float

    def as_step(self) -> dict[str, Any]:
        """The scenario's ``[[fault]]`` table."""
        return {
            "t_s": self.t_s,
            "device": self.device,
            "kind": self.kind,
            "value": float(self.value),
            "duration_s": self.duration_s,
        }


def _margins(duration_s: float) -> tuple[float, float]:
    """Quiet time at the start and at the end of the run (the end: every fault undone and
    recovered before the run stops)."""
    return min(5.0, 0.05 * duration_s), min(5.0, 0.1 * duration_s)


def min_duration_s() -> float:
    """The shortest run that holds one round of both lanes."""
    need = max(
        len(lane) * (max(e.duration_s for e in lane) + GAP_S) for lane in (PROBE_LANE, DEVICE_LANE)
    )
    # start + end margins are 5 % + 10 % of a short run
    return math.ceil(need / 0.85 + 0.5)


def plan_faults(
    duration_s: float, probe_names: Sequence[str], seed: int, *, round_s: float = ROUND_S
) -> tuple[PlannedFault, ...]:
    """The seeded fault schedule of a soak of ``duration_s`` (see the module docstring)."""
    if not probe_names:
        raise ConfigError("soak: needs at least one [[probe]]")
    start, end = _margins(duration_s)
    avail = duration_s - start - end
    n_rounds = max(1, math.floor(avail / round_s))
    round_len = avail / n_rounds
    rng = np.random.default_rng([seed, 0x50AC])
    out: list[PlannedFault] = []
    for lane in (PROBE_LANE, DEVICE_LANE):
        slot = round_len / len(lane)
        longest = max(e.duration_s for e in lane)
        if slot < longest + GAP_S:
            raise ConfigError(
                f"--duration: at least {min_duration_s():g} s for one round of the fault plan,"
                f" got {duration_s:g}",
                hint="every fault episode needs its own slot; the issue's soak is --duration 3600",
            )
        for r in range(n_rounds):
            order = rng.permutation(len(lane))
            for i, k in enumerate(order):
                ep = lane[int(k)]
                t0 = start + r * round_len + i * slot
                t = t0 + float(rng.uniform(0.0, slot - ep.duration_s - GAP_S))
                device = ep.device
                if device == "probe:*":
                    device = f"probe:{probe_names[int(rng.integers(len(probe_names)))]}"
                out.append(
                    PlannedFault(round(t, 4), ep.label, device, ep.kind, ep.value, ep.duration_s)
                )
    out.sort(key=lambda f: f.t_s)
    return tuple(out)


def gust_trains(duration_s: float) -> list[dict[str, Any]]:
    """Two trains of 1-cosine gusts over the whole run: 10 m/s along x every 10 s, 6 m/s
    along y every 13 s."""
    trains = []
    for amp, dur, gap, start, direction in (
        (10.0, 1.0, 9.0, 1.0, [1.0, 0.0, 0.0]),
        (6.0, 2.0, 11.0, 4.0, [0.0, 1.0, 0.0]),
    ):
        count = max(1, math.floor((duration_s - start) / (dur + gap)) + 1)
        trains.append(
            {
                "amplitude_m_s": amp,
                "duration_s": dur,
                "gap_s": gap,
                "count": count,
                "start_s": start,
                "direction_W": direction,
            }
        )
    return trains


def gust_count(duration_s: float) -> int:
    """Gusts that start inside the run."""
    n = 0
    for g in gust_trains(duration_s):
        period = g["duration_s"] + g["gap_s"]
        n += sum(1 for i in range(g["count"]) if g["start_s"] + i * period < duration_s)
    return n


def require_wire_twins(cfg: RigConfig) -> None:
    """A soak exercises the real drivers on the twins' bytes: refuse other devices."""
    imu, probes, escs = cfg.devices.imu, cfg.devices.probes, cfg.devices.escs
    ok = (
        imu.driver == "vectornav"
        and getattr(imu.options, "port", None) == "twin"
        and all(
            d.driver == "dronecan" and getattr(d.options, "interface", None) == "twin"
            for d in (probes, escs)
        )
    )
    if not ok:
        raise ConfigError(
            'soak: needs the wire-level twins (devices.imu: vectornav on port "twin";'
            ' devices.probes and devices.escs: dronecan on interface "twin"), as in the shipped'
            " rig.toml",
            hint="run it with the shipped rig.toml's [devices] sections",
        )


def soak_scenario(
    cfg: RigConfig, duration_s: float, seed: int
) -> tuple[Scenario, tuple[PlannedFault, ...]]:
    """The soak's scenario over ``cfg`` and its fault plan."""
    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        raise ConfigError(
            f"--duration: must be a positive number of seconds, got {duration_s}", hint="seconds"
        )
    require_wire_twins(cfg)
    plan = plan_faults(duration_s, [p.name for p in cfg.probe], seed)
    base = to_dict(cfg)
    base.setdefault("twins", {}).setdefault("bus", {})["error_frame_probability"] = (
        CAN_ERROR_FRAME_PROBABILITY
    )
    if base.get("wind", {}).get("csv", 0) is None:
        base["wind"].pop("csv")
    base_cfg = from_dict(base, source=cfg.source)
    data = {
        "description": f"soak: {duration_s:g} s, gusts and faults (seed {seed})",
        "duration_s": duration_s,
        "seed": seed,
        "wind": {"gust": gust_trains(duration_s)},
        "fault": [f.as_step() for f in plan],
    }
    return scenario_from_dict(data, base_cfg, source=f"(soak seed {seed})"), plan


def _priority() -> str:
    """This process's scheduling as measured at report time: nice value and Linux autogroup."""
    text = f"nice {os.nice(0)}"
    try:
        group = Path("/proc/self/autogroup").read_text().split()
        text += f" (autogroup nice {group[-1]})"
    except (OSError, IndexError):
        pass
    return text


def warmup_for(duration_s: float) -> float:
    """The warm-up of the measurements: 10 % of the run, at least 60 s, at most half."""
    return min(max(WARMUP_FRACTION * duration_s, MIN_WARMUP_S), 0.5 * duration_s)


# --- resources ---------------------------------------------------------------------------------


def rss_kib(pid: int | str = "self") -> int | None:
    """VmRSS of a process in KiB (None if it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return None


def fd_targets() -> dict[int, str]:
    """This process's open file descriptors and what they point at."""
    out: dict[int, str] = {}
    for name in os.listdir("/proc/self/fd"):
        try:
            out[int(name)] = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue  # the descriptor listdir itself used, closed by now
    return out


def os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def _tasks() -> int | None:
    try:
        return len(asyncio.all_tasks())
    except RuntimeError:  # no running event loop
        return None


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Threads, descriptors and tasks at one moment (outside the run: ``tasks`` None)."""

    fds: int
    threads: int
    os_threads: int
    tasks: int | None
    rss_kib: int | None
    children: int = 0
    """Live child processes (multiprocessing's; the I/O process during a run)."""

    @classmethod
    def take(cls) -> Snapshot:
        return cls(
            len(fd_targets()),
            threading.active_count(),
            os_threads(),
            _tasks(),
            rss_kib(),
            len(multiprocessing.active_children()),
        )


@dataclass(frozen=True, slots=True)
class Sample:
    """What the monitor saw at simulated time ``t_s`` (``wall_s`` since the run started)."""

    t_s: float
    wall_s: float
    rss_kib: int | None
    io_rss_kib: int | None
    fds: int
    threads: int
    os_threads: int
    tasks: int | None
    mode: str
    summary_bytes: int
    """Bytes held by the loop's run-summary arrays (they grow with every ACTIVE tick)."""
    imu_crc_failures: int
    imu_bytes_skipped: int
    can_error_frames: int


def _get(obj: Any, path: str, default: int = 0) -> int:
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return default
    return int(obj)


class Monitor:
    """The ``monitor(t_s, loop)`` of the run: one :class:`Sample` per call."""

    def __init__(
        self, duration_s: float, progress: Callable[[Sample, float], None] | None = None
    ) -> None:
        self.duration_s = duration_s
        self.samples: list[Sample] = []
        self.io_pid: int | None = None
        self.progress = progress
        self._wall0 = time.perf_counter()
        self._next_report = 0.05 * duration_s

    def __call__(self, t_s: float, loop: Any) -> None:
        pid = getattr(loop.sink, "pid", None)
        if pid is not None:
            self.io_pid = pid
        summary = loop.summary
        s = Sample(
            t_s=t_s,
            wall_s=time.perf_counter() - self._wall0,
            rss_kib=rss_kib(),
            io_rss_kib=rss_kib(pid) if pid is not None else None,
            fds=len(fd_targets()),
            threads=threading.active_count(),
            os_threads=os_threads(),
            tasks=_tasks(),
            mode=loop.supervisor.mode.value,
            summary_bytes=getattr(summary, "kept_bytes", 0),
            imu_crc_failures=_get(loop.imu, "decoder.parser.stats.crc_failures"),
            imu_bytes_skipped=_get(loop.imu, "decoder.parser.stats.bytes_skipped"),
            can_error_frames=_get(loop.probes, "bus.stats.error_frames"),
        )
        self.samples.append(s)
        if self.progress is not None and t_s >= self._next_report:
            self._next_report += 0.05 * self.duration_s
            self.progress(s, self.duration_s)


@dataclass(frozen=True, slots=True)
class Growth:
    """RSS of one process: at the end of warm-up, at the end, the largest after warm-up."""

    warmup_t_s: float
    warmup_kib: int
    end_kib: int
    max_kib: int
    growth: float
    """(end - warm-up) / warm-up"""
    max_growth: float
    """(max after warm-up - warm-up) / warm-up"""

    @property
    def ok(self) -> bool:
        return self.growth < MEMORY_GROWTH_LIMIT


def memory_growth(series: Sequence[tuple[float, int | None]], warmup_s: float) -> Growth | None:
    """The growth of a ``(t_s, rss_kib)`` series after ``warmup_s`` (None: no sample then)."""
    pts = [(t, v) for t, v in series if v is not None]
    after = [(t, v) for t, v in pts if t >= warmup_s - 1e-9]
    if not after:
        return None
    t_w, warm = after[0]
    end = after[-1][1]
    peak = max(v for _, v in after)
    return Growth(
        warmup_t_s=t_w,
        warmup_kib=warm,
        end_kib=end,
        max_kib=peak,
        growth=(end - warm) / warm,
        max_growth=(peak - warm) / warm,
    )


@dataclass(frozen=True, slots=True)
class LeakCheck:
    """Threads, descriptors and tasks: before and after the run, at warm-up end and at the end
    of the run and their largest value during it."""

    before: Snapshot
    after: Snapshot
    tasks_before: int
    tasks_after: int
    warmup: Sample | None
    end: Sample | None
    max_fds: int
    max_threads: int
    max_os_threads: int
    max_tasks: int
    new_fds: tuple[str, ...]
    """What the descriptors open after the run but not before it point at."""

    @property
    def leaks(self) -> list[str]:
        out = []
        b, a = self.before, self.after
        for what, x, y in (
            ("file descriptors", b.fds, a.fds),
            ("threads", b.threads, a.threads),
            ("OS threads", b.os_threads, a.os_threads),
            ("asyncio tasks", self.tasks_before, self.tasks_after),
            ("child processes", b.children, a.children),
        ):
            if y > x:
                out.append(f"{y - x} {what} more after the run than before ({x} -> {y})")
        w, e = self.warmup, self.end
        if w is not None and e is not None:
            for what, x2, y2 in (
                ("file descriptors", w.fds, e.fds),
                ("threads", w.threads, e.threads),
                ("OS threads", w.os_threads, e.os_threads),
                ("asyncio tasks", w.tasks or 0, e.tasks or 0),
            ):
                if y2 > x2:
                    out.append(f"{what} grew during the run ({x2} at warm-up end -> {y2})")
        return out


def leak_check(
    before: Snapshot,
    after: Snapshot,
    tasks_before: int,
    tasks_after: int,
    samples: Sequence[Sample],
    warmup_s: float,
    new_fds: Iterable[str] = (),
) -> LeakCheck:
    after_w = [s for s in samples if s.t_s >= warmup_s - 1e-9]
    return LeakCheck(
        before=before,
        after=after,
        tasks_before=tasks_before,
        tasks_after=tasks_after,
        warmup=after_w[0] if after_w else None,
        end=samples[-1] if samples else None,
        max_fds=max((s.fds for s in samples), default=0),
        max_threads=max((s.threads for s in samples), default=0),
        max_os_threads=max((s.os_threads for s in samples), default=0),
        max_tasks=max((s.tasks or 0 for s in samples), default=0),
        new_fds=tuple(new_fds),
    )


# --- the log -----------------------------------------------------------------------------------


@dataclass(slots=True)
class SeqCheck:
    """The payload ``seq`` of one topic: 1, 2, 3, ... expected."""

    topic: str
    messages: int = 0
    first: int | None = None
    last: int | None = None
    gaps: int = 0
    missing: int = 0
    out_of_order: int = 0
    _prev: int | None = None

    def add(self, seq: int) -> None:
        self.messages += 1
        if self.first is None:
            self.first = seq
        prev = self._prev
        if prev is not None:
            if seq == prev + 1:
                pass
            elif seq > prev + 1:
                self.gaps += 1
                self.missing += seq - prev - 1
            else:
                self.out_of_order += 1
        self._prev = seq if prev is None else max(prev, seq)
        self.last = self._prev

    @property
    def ok(self) -> bool:
        return self.first == 1 and self.gaps == 0 and self.out_of_order == 0

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("topic", "messages", "first", "last", "gaps")}
        d.update(missing=self.missing, out_of_order=self.out_of_order, ok=self.ok)
        return d


@dataclass(slots=True)
class LogAnalysis:
    """What the log says about the run (from :func:`analyse_messages`)."""

    seqs: dict[str, SeqCheck]
    imu_messages: int = 0
    imu_lost_frames: int = 0
    imu_losses: list[tuple[float, int]] = field(default_factory=list)
    """(time of the first lost frame, frames lost in a row)"""
    run_states: int = 0
    """``state`` messages of the run proper (0 <= t_s < duration)."""
    run_active_states: int = 0
    first_not_active: tuple[float, str] | None = None
    transitions: list[tuple[float, str, str, str]] = field(default_factory=list)
    degraded: list[float] = field(default_factory=list)
    recovered: list[float] = field(default_factory=list)
    fault_notes: int = 0
    probe_silent_notes: int = 0
    probe_back_notes: int = 0
    kinds: Counter[str] = field(default_factory=Counter)


def analyse_messages(messages: Iterable[Any], *, rate_hz: float, duration_s: float) -> LogAnalysis:
    """One pass over decoded log messages (:class:`rig.logio.LoggedMessage`: ``topic``,
    ``data``) of the topics :data:`READ_TOPICS`."""
    a = LogAnalysis({t: SeqCheck(t) for t in PER_TICK_TOPICS})
    period_ns = 1e9 / rate_hz
    end = duration_s - 0.5 / rate_hz
    prev_dev: int | None = None
    seqs = a.seqs
    for m in messages:
        topic, d = m.topic, m.data
        sc = seqs.get(topic)
        if sc is not None:
            sc.add(int(d["seq"]))
            if topic == "state" and 0.0 <= d["t_s"] < end:
                a.run_states += 1
                if d["mode"] == "ACTIVE":
                    a.run_active_states += 1
                elif a.first_not_active is None:
                    a.first_not_active = (d["t_s"], d["mode"])
        elif topic == "imu":
            a.imu_messages += 1
            dev = int(d["device_time_ns"])
            if prev_dev is not None and dev >= 0:
                lost = round((dev - prev_dev) / period_ns) - 1
                if lost > 0:
                    a.imu_lost_frames += lost
                    a.imu_losses.append((d["t_s"] - lost * period_ns * 1e-9, lost))
            if dev >= 0:
                prev_dev = dev
        elif topic == "events":
            kind = d["kind"]
            a.kinds[kind] += 1
            t = d["t_s"]
            if kind == "transition":
                a.transitions.append((t, d["previous"], d["mode"], d["reason"]))
            elif kind == "degraded":
                a.degraded.append(t)
            elif kind == "recovered":
                a.recovered.append(t)
            elif kind == "fault":
                a.fault_notes += 1
            elif kind == "device" and d["reason"].startswith("probe "):
                if " silent for " in d["reason"]:
                    a.probe_silent_notes += 1
                elif d["reason"].endswith(" back"):
                    a.probe_back_notes += 1
    return a


def attribute_losses(
    losses: Sequence[tuple[float, int]],
    plan: Sequence[PlannedFault],
    rate_hz: float,
) -> dict[str, int]:
    """IMU frames lost, by the IMU fault episode active then (``"outside IMU faults"``: none)."""
    slack = 2.0 / rate_hz
    windows = [(f.t_s, f.t_s + f.duration_s, f.label) for f in plan if f.device == "imu"]
    out: Counter[str] = Counter()
    for t, n in losses:
        label = next(
            (lab for t0, t1, lab in windows if t0 - slack <= t <= t1 + slack), "outside IMU faults"
        )
        out[label] += n
    return dict(out)


# --- the result --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Criterion:
    name: str
    ok: bool
    detail: str


EXPECTED_TRANSITIONS = (("DISARMED", "ARMED"), ("ARMED", "ACTIVE"), ("ACTIVE", "ARMED"))


def evaluate(
    *,
    analysis: LogAnalysis,
    info: dict[str, Any],
    plan: Sequence[PlannedFault],
    memory: dict[str, Growth | None],
    leaks: LeakCheck,
    ticks: int,
    steps: int,
    duration_s: float,
    rate_hz: float,
    losses_by_fault: dict[str, int],
) -> list[Criterion]:
    """Pass / fail per criterion."""
    crit: list[Criterion] = []
    # 1. sequence gaps
    bad = [s for s in analysis.seqs.values() if not s.ok]
    mcap_gaps = {
        c["topic"]: c["sequence_gaps"] for c in info.get("channels", []) if c["sequence_gaps"]
    }
    detail = ", ".join(
        f"{s.topic}: {s.messages} messages, seq {s.first}..{s.last}, {s.gaps} gaps" for s in bad
    ) or ", ".join(f"{s.topic} 1..{s.last}" for s in analysis.seqs.values())
    if mcap_gaps:
        detail += "; MCAP sequence gaps: " + ", ".join(f"{k} {v}" for k, v in mcap_gaps.items())
    else:
        detail += "; no MCAP sequence gap on any channel"
    crit.append(Criterion("no sequence gaps", not bad and not mcap_gaps, detail))
    # 2. memory
    parts, ok = [], True
    for name, g in memory.items():
        if g is None:
            ok = False
            parts.append(f"{name}: not measured")
            continue
        ok = ok and g.ok
        parts.append(
            f"{name} {g.growth * 100:+.2f} % (max {g.max_growth * 100:+.2f} %)"
            f" {'<' if g.ok else '>='} {MEMORY_GROWTH_LIMIT * 100:g} %"
        )
    crit.append(Criterion("memory growth < 5 % after warm-up", ok, "; ".join(parts)))
    # 3. leaks
    lk = leaks.leaks
    b, a = leaks.before, leaks.after
    crit.append(
        Criterion(
            "no leaked tasks, threads or file descriptors",
            not lk,
            "; ".join(lk)
            or (
                f"fds {b.fds} -> {a.fds}, threads {b.threads} -> {a.threads}"
                f" (OS {b.os_threads} -> {a.os_threads}), asyncio tasks"
                f" {leaks.tasks_before} -> {leaks.tasks_after}, child processes"
                f" {b.children} -> {a.children}; steady during the run"
            ),
        )
    )
    # 4. no failsafe: never left ACTIVE
    unexpected = [
        tr
        for tr in analysis.transitions
        if (tr[1], tr[2]) not in EXPECTED_TRANSITIONS and (tr[1], tr[2]) != ("ARMED", "DISARMED")
    ]
    left = [
        tr for tr in analysis.transitions if tr[1] == "ACTIVE" and tr[0] < duration_s - 2 / rate_hz
    ]
    fa = analysis.first_not_active
    ok = not unexpected and not left and fa is None and analysis.run_states > 0
    if ok:
        detail = (
            f"all {analysis.run_active_states} states of the run ACTIVE; transitions: "
            + ", ".join(f"{p}->{m}" for _, p, m, _ in analysis.transitions)
        )
    else:
        first = (unexpected or left)[0] if unexpected or left else None
        if first is not None:
            detail = f"left ACTIVE: {first[1]}->{first[2]} at {first[0]:.3f} s ({first[3]})"
        elif fa is not None:
            detail = f"state not ACTIVE at {fa[0]:.3f} s ({fa[1]})"
        else:
            detail = "no state in the run"

    crit.append(Criterion("no failsafe (ACTIVE throughout)", ok, detail))
    # 5. log complete and the ticks add up
    counts = {s.topic: s.messages for s in analysis.seqs.values()}
    problems = []
    if not info.get("complete"):
        problems.append(f"log not complete ({info.get('truncation') or 'no footer'})")
    if info.get("bad_chunks") or info.get("orphan_messages"):
        problems.append(
            f"{info.get('bad_chunks')} bad chunks, {info.get('orphan_messages')} orphan messages"
        )
    if len(set(counts.values())) != 1 or analysis.imu_messages != counts.get("state"):
        problems.append(f"per-tick topics disagree: {counts}, imu {analysis.imu_messages}")
    run_lost = sum(n for t, n in analysis.imu_losses if t >= 0.0)
    if analysis.run_states + run_lost != steps:
        problems.append(
            f"run states {analysis.run_states} + IMU frames lost {run_lost} != {steps} steps"
        )
    if ticks != analysis.run_active_states:
        problems.append(
            f"loop ticks {ticks} != ACTIVE states in the log {analysis.run_active_states}"
        )
    crit.append(
        Criterion(
            "log complete",
            not problems,
            "; ".join(problems)
            or (
                f"complete, {info.get('messages', 0):,} messages in {info.get('chunks', 0):,}"
                f" chunks; {analysis.run_states:,} ticks + {run_lost} IMU frames lost ="
                f" {steps:,} = {duration_s:g} s x {rate_hz:g} Hz"
            ),
        )
    )
    # 6. events match the faults
    n_all = sum(1 for f in plan if f.label == ALL_PROBES_SILENT)
    deg = [t for t in analysis.degraded if t >= 0.0]
    rec = [t for t in analysis.recovered if t >= 0.0]
    ok = len(deg) == len(rec) == n_all and analysis.fault_notes == len(plan)
    crit.append(
        Criterion(
            "events match the faults",
            ok,
            f"{len(deg)} degraded / {len(rec)} recovered for {n_all} all-probes-silent episodes;"
            f" {analysis.fault_notes} fault events for {len(plan)} faults scheduled",
        )
    )
    # 7. every IMU frame lost is explained by an IMU fault
    outside = losses_by_fault.get("outside IMU faults", 0)
    crit.append(
        Criterion(
            "IMU frames lost only to IMU faults",
            outside == 0,
            f"{analysis.imu_lost_frames} frames lost: "
            + (", ".join(f"{k} {v}" for k, v in sorted(losses_by_fault.items())) or "none"),
        )
    )
    return crit


@dataclass(slots=True)
class SoakResult:
    duration_s: float
    seed: int
    rate_hz: float
    warmup_s: float
    log: str
    log_bytes: int
    wall_s: float
    realtime_factor: float
    ticks: int
    steps: int
    final_mode: str
    peak_error_deg: float
    steady_error_deg: float
    plan: tuple[PlannedFault, ...]
    gusts: int
    memory: dict[str, Growth | None]
    leaks: LeakCheck
    samples: list[Sample]
    analysis: LogAnalysis
    info: dict[str, Any]
    losses_by_fault: dict[str, int]
    criteria: list[Criterion]
    analysis_wall_s: float
    git_revision: str = ""
    created_utc: str = ""

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.criteria)

    def as_dict(self) -> dict[str, Any]:
        a = self.analysis
        last = self.samples[-1] if self.samples else None
        lk = self.leaks
        return {
            "ok": self.ok,
            "criteria": [asdict(c) for c in self.criteria],
            "duration_s": self.duration_s,
            "seed": self.seed,
            "rate_hz": self.rate_hz,
            "warmup_s": self.warmup_s,
            "ticks": self.ticks,
            "steps": self.steps,
            "wall_s": self.wall_s,
            "realtime_factor": self.realtime_factor,
            "final_mode": self.final_mode,
            "peak_error_deg": self.peak_error_deg,
            "steady_error_deg": self.steady_error_deg,
            "log": self.log,
            "log_bytes": self.log_bytes,
            "log_messages": self.info.get("messages"),
            "log_chunks": self.info.get("chunks"),
            "memory": {
                k: (asdict(g) | {"ok": g.ok}) if g is not None else None
                for k, g in self.memory.items()
            },
            "summary_arrays_bytes_end": last.summary_bytes if last else None,
            "resources": {
                "before": asdict(lk.before),
                "after": asdict(lk.after),
                "tasks_before": lk.tasks_before,
                "tasks_after": lk.tasks_after,
                "warmup": _res(lk.warmup),
                "end": _res(lk.end),
                "max": {
                    "fds": lk.max_fds,
                    "threads": lk.max_threads,
                    "os_threads": lk.max_os_threads,
                    "tasks": lk.max_tasks,
                },
                "new_fds": list(lk.new_fds),
                "leaks": lk.leaks,
            },
            "sequences": {t: s.as_dict() for t, s in a.seqs.items()},
            "mcap_sequence_gaps": {
                c["topic"]: c["sequence_gaps"] for c in self.info.get("channels", [])
            },
            "imu": {
                "messages": a.imu_messages,
                "frames_lost": a.imu_lost_frames,
                "loss_events": len(a.imu_losses),
                "longest_loss_frames": max((n for _, n in a.imu_losses), default=0),
                "lost_by_fault": self.losses_by_fault,
                "driver_crc_failures": last.imu_crc_failures if last else None,
                "driver_bytes_skipped": last.imu_bytes_skipped if last else None,
            },
            "can_error_frames_seen": last.can_error_frames if last else None,
            "events": {
                "by_kind": dict(a.kinds),
                "transitions": [
                    {"t_s": t, "previous": p, "mode": m, "reason": r}
                    for t, p, m, r in a.transitions
                ],
                "degraded": len(a.degraded),
                "recovered": len(a.recovered),
                "fault": a.fault_notes,
                "probe_silent": a.probe_silent_notes,
                "probe_back": a.probe_back_notes,
            },
            "faults": dict(Counter(f.label for f in self.plan)),
            "faults_scheduled": len(self.plan),
            "gusts": self.gusts,
            "can_error_frame_probability": CAN_ERROR_FRAME_PROBABILITY,
            "analysis_wall_s": self.analysis_wall_s,
            "git_revision": self.git_revision,
            "created_utc": self.created_utc,
        }


def _res(s: Sample | None) -> dict[str, Any] | None:
    if s is None:
        return None
    return {
        "t_s": s.t_s,
        "fds": s.fds,
        "threads": s.threads,
        "os_threads": s.os_threads,
        "tasks": s.tasks,
    }


# --- the run -----------------------------------------------------------------------------------


def run_soak(
    cfg: RigConfig,
    duration_s: float = DEFAULT_DURATION_S,
    log_path: Path | None = None,
    *,
    seed: int = 1,
    progress: Callable[[Sample, float], None] | None = None,
) -> SoakResult:
    """Run the soak (see the module docstring) and check it."""
    import multiprocessing.resource_tracker as resource_tracker

    from rig.dryrun import _git_revision, default_log_path, run_lockstep
    from rig.logio import iter_messages
    from rig.logtools import log_info

    scenario, plan = soak_scenario(cfg, duration_s, seed)
    run_cfg = scenario.config
    rate = run_cfg.loop.rate_hz
    if log_path is None:
        log_path = default_log_path(run_cfg, "soak")
    warmup_s = warmup_for(duration_s)
    every = max(1, round(rate))  # one sample per simulated second
    # The I/O process is spawned, which starts multiprocessing's resource tracker (one per
    # interpreter, for good) the first time: start it before the baseline is taken.
    resource_tracker.ensure_running()
    gc.collect()
    fds0 = fd_targets()
    before = Snapshot.take()
    monitor = Monitor(duration_s, progress)

    async def main() -> tuple[Any, int, int]:
        n0 = len(asyncio.all_tasks())
        summary = await run_lockstep(
            run_cfg, duration_s, log_path, scenario=scenario, monitor=monitor, monitor_every=every
        )
        await asyncio.sleep(0)  # let what the run cancelled finish
        return summary, n0, len(asyncio.all_tasks())

    summary, tasks0, tasks1 = asyncio.run(main())
    gc.collect()
    after = Snapshot.take()
    fds1 = fd_targets()
    new_fds = [f"{fd} -> {t}" for fd, t in sorted(fds1.items()) if fds0.get(fd) != t]
    samples = monitor.samples
    memory = {
        "rig": memory_growth([(s.t_s, s.rss_kib) for s in samples], warmup_s),
        "I/O": memory_growth([(s.t_s, s.io_rss_kib) for s in samples], warmup_s),
    }
    leaks = leak_check(before, after, tasks0, tasks1, samples, warmup_s, new_fds)
    t_an = time.perf_counter()
    info = log_info(log_path)
    analysis = analyse_messages(
        iter_messages(log_path, list(READ_TOPICS)), rate_hz=rate, duration_s=duration_s
    )
    losses = attribute_losses(analysis.imu_losses, plan, rate)
    steps = max(1, round(duration_s * rate))
    criteria = evaluate(
        analysis=analysis,
        info=info,
        plan=plan,
        memory=memory,
        leaks=leaks,
        ticks=summary.ticks,
        steps=steps,
        duration_s=duration_s,
        rate_hz=rate,
        losses_by_fault=losses,
    )
    return SoakResult(
        duration_s=duration_s,
        seed=seed,
        rate_hz=rate,
        warmup_s=warmup_s,
        log=str(log_path),
        log_bytes=int(info.get("bytes", 0)),
        wall_s=summary.wall_s,
        realtime_factor=summary.realtime_factor,
        ticks=summary.ticks,
        steps=steps,
        final_mode=summary.final_mode,
        peak_error_deg=summary.peak_error_deg,
        steady_error_deg=summary.steady_error_deg,
        plan=plan,
        gusts=gust_count(duration_s),
        memory=memory,
        leaks=leaks,
        samples=samples,
        analysis=analysis,
        info=info,
        losses_by_fault=losses,
        criteria=criteria,
        analysis_wall_s=time.perf_counter() - t_an,
        git_revision=_git_revision(),
        created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )


# --- output ------------------------------------------------------------------------------------


def _mib(kib: int | None) -> str:
    return "-" if kib is None else f"{kib / 1024:.1f}"


def format_text(r: SoakResult) -> str:
    """The human summary of ``rig soak``."""
    lines = [
        f"soak             {r.duration_s:g} s simulated, seed {r.seed}: "
        + ("PASS" if r.ok else "FAIL"),
        f"wall time        {r.wall_s:.1f} s (real-time factor {r.realtime_factor:.2f}x)",
        f"ticks            {r.ticks:,} ACTIVE of {r.steps:,} steps;"
        f" IMU frames lost {r.analysis.imu_lost_frames}",
        f"faults           {len(r.plan)} scheduled, {r.gusts} gusts, CAN error frames"
        f" p = {CAN_ERROR_FRAME_PROBABILITY:g}/step",
    ]
    for name, g in r.memory.items():
        if g is None:
            lines.append(f"RSS {name:<12} not measured")
            continue
        lines.append(
            f"RSS {name:<12} {_mib(g.warmup_kib)} MiB at {g.warmup_t_s:.0f} s -> "
            f"{_mib(g.end_kib)} MiB at the end ({g.growth * 100:+.2f} %, max"
            f" {_mib(g.max_kib)} MiB, {g.max_growth * 100:+.2f} %)"
        )
    lk = r.leaks
    lines.append(
        f"before/after     fds {lk.before.fds}/{lk.after.fds}, threads"
        f" {lk.before.threads}/{lk.after.threads}, OS threads"
        f" {lk.before.os_threads}/{lk.after.os_threads}, asyncio tasks"
        f" {lk.tasks_before}/{lk.tasks_after}"
    )
    lines.append(f"log              {r.log} ({r.log_bytes:,} bytes)")
    for c in r.criteria:
        lines.append(f"{'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}")
    return "\n".join(lines)


def render_markdown(r: SoakResult, command: str = "") -> str:
    """The report ``rig soak --out FILE.md`` writes."""
    d = r.as_dict()
    a = r.analysis
    lk = r.leaks
    hours = r.duration_s / 3600.0
    span = f"{hours:g} h" if hours >= 1.0 else f"{r.duration_s:g} s"
    out = [
        f"# Soak: {span} of simulated time in lockstep, with gusts and injected faults",
        "",
        "Generated by `rig soak` (`rig/soak.py`, which describes the method) on"
        f" {r.created_utc}, git revision `{r.git_revision or '?'}`"
        + (f", with `{command}`" if command else "")
        + ". Every figure below was measured in that run.",
        "",
        f"**Result: {'PASS' if r.ok else 'FAIL'}** ({sum(c.ok for c in r.criteria)} of"
        f" {len(r.criteria)} criteria).",
        "",
        "| criterion | result | measured |",
        "| --- | --- | --- |",
    ]
    for c in r.criteria:
        out.append(f"| {c.name} | {'pass' if c.ok else '**FAIL**'} | {c.detail} |")
    out += [
        "",
        "## The run",
        "",
        "| | |",
        "| --- | --- |",
        f"| simulated time | {r.duration_s:g} s at {r.rate_hz:g} Hz = {r.steps:,} steps"
        f" (seed {r.seed}) |",
        f"| wall time | {r.wall_s:.1f} s (real-time factor {r.realtime_factor:.2f}x) on a"
        f" {os.cpu_count()}-CPU machine, {_priority()} |",
        "| devices | the real VN-100 and DroneCAN drivers on their wire-level twins (pty,"
        " virtual CAN bus) |",
        f"| ACTIVE ticks | {r.ticks:,} (+ {a.imu_lost_frames} IMU frames lost) |",
        f"| final mode | {r.final_mode} (after the end-of-run idle and disarm) |",
        f"| peak / steady error | {r.peak_error_deg:.3f} deg (the release from R(0) included) /"
        f" {r.steady_error_deg:.4f} deg (mean of the last 10 %) |",
        f"| log | {r.log_bytes / 1e6:,.1f} MB, {d['log_messages']:,} messages in"
        f" {d['log_chunks']:,} chunks; read back in {r.analysis_wall_s:.0f} s |",
        f"| warm-up (not counted for growth) | the first {r.warmup_s:g} s |",
        "",
        "## Injected",
        "",
        f"- {r.gusts} gusts: 1-cosine, 10 m/s along x (1 s, every 10 s) and 6 m/s along y"
        " (2 s, every 13 s).",
        f"- CAN error frames on the twin bus with probability {CAN_ERROR_FRAME_PROBABILITY:g}"
        f" per step for the whole run: {d['can_error_frames_seen']:,} seen by the host driver.",
        f"- {len(r.plan)} scheduled faults, in rounds, each episode once per round at a random"
        " time:",
        "",
        "| episode | device | kind | value | duration | count |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    counts = Counter(f.label for f in r.plan)
    for ep in (*PROBE_LANE, *DEVICE_LANE):
        dev = "one probe at random" if ep.device == "probe:*" else ep.device
        out.append(
            f"| {ep.label} | {dev} | {ep.kind} | {ep.value:g} | {ep.duration_s:g} s |"
            f" {counts.get(ep.label, 0)} |"
        )
    out += [
        "",
        "## Memory (RSS)",
        "",
        "| process | at warm-up end | at the end | largest after warm-up | growth | largest"
        " growth |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, g in r.memory.items():
        if g is None:
            out.append(f"| {name} | - | - | - | - | - |")
            continue
        out.append(
            f"| {name} | {_mib(g.warmup_kib)} MiB ({g.warmup_t_s:.0f} s) | {_mib(g.end_kib)} MiB"
            f" | {_mib(g.max_kib)} MiB | {g.growth * 100:+.2f} % | {g.max_growth * 100:+.2f} % |"
        )
    last = r.samples[-1] if r.samples else None
    warm = lk.warmup
    if last is not None and warm is not None:
        out += [
            "",
            "Per-tick data the rig keeps: the loop's run summary"
            " (`rig.summary.SummaryTracker`) holds at most 4,096 errors in memory (for the"
            " steady error) and spools the rest to an unlinked temporary file:"
            f" {warm.summary_bytes / 2**20:.2f} MiB in memory at warm-up end,"
            f" {last.summary_bytes / 2**20:.2f} MiB at the end. The MCAP writer"
            " (`rig.recorder.McapWriter`) spools its chunk indexes the same way, so the I/O"
            " process does not grow with the log.",
        ]
    out += [
        "",
        "Over the run (one row per tenth):",
        "",
        "| sim time (s) | wall (s) | rig RSS (MiB) | I/O RSS (MiB) | fds | threads (OS) |"
        " asyncio tasks | summary arrays (MiB) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in _tenths(r.samples, r.duration_s):
        out.append(
            f"| {s.t_s:.0f} | {s.wall_s:.0f} | {_mib(s.rss_kib)} | {_mib(s.io_rss_kib)} |"
            f" {s.fds} | {s.threads} ({s.os_threads}) | {s.tasks} |"
            f" {s.summary_bytes / 2**20:.1f} |"
        )
    out += [
        "",
        "## Threads, file descriptors, tasks",
        "",
        "| | before the run | warm-up end | end of the run | largest | after the run |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| file descriptors | {lk.before.fds} | {_v(warm, 'fds')} | {_v(lk.end, 'fds')} |"
        f" {lk.max_fds} | {lk.after.fds} |",
        f"| threads (threading) | {lk.before.threads} | {_v(warm, 'threads')} |"
        f" {_v(lk.end, 'threads')} | {lk.max_threads} | {lk.after.threads} |",
        f"| OS threads (/proc/self/task) | {lk.before.os_threads} | {_v(warm, 'os_threads')} |"
        f" {_v(lk.end, 'os_threads')} | {lk.max_os_threads} | {lk.after.os_threads} |",
        f"| asyncio tasks | {lk.tasks_before} | {_v(warm, 'tasks')} | {_v(lk.end, 'tasks')} |"
        f" {lk.max_tasks} | {lk.tasks_after} |",
        f"| child processes | {lk.before.children} | - | - | - | {lk.after.children} |",
        "",
        "Before and after: outside the run's event loop (before: `asyncio.run` not yet called;"
        " after: it returned, garbage collected); tasks: inside the event loop, before"
        " `run_lockstep` and after it returned.",
        "",
        "## The log read back",
        "",
        "| topic | messages | seq | gaps | missing |",
        "| --- | --- | --- | --- | --- |",
    ]
    for q in a.seqs.values():
        out.append(f"| {q.topic} | {q.messages:,} | {q.first}..{q.last} | {q.gaps} | {q.missing} |")
    gaps = d["mcap_sequence_gaps"]
    out += [
        "",
        f"MCAP sequence gaps per channel: {sum(gaps.values())} in all ("
        + ", ".join(f"{k} {v}" for k, v in sorted(gaps.items()))
        + ").",
        "",
        f"IMU: {a.imu_messages:,} frames decoded, {a.imu_lost_frames} lost in"
        f" {len(a.imu_losses)} events (longest {d['imu']['longest_loss_frames']} in a row),"
        " counted from the VN-100 device time; by the fault active then: "
        + (", ".join(f"{k} {v}" for k, v in sorted(r.losses_by_fault.items())) or "none")
        + f". The driver counted {d['imu']['driver_crc_failures']} CRC failures and"
        f" {d['imu']['driver_bytes_skipped']:,} bytes skipped. A lost frame is a tick without"
        " a sample: no `state`, `control` or `wind` message, so their `seq` stays gapless.",
        "",
        "Events: "
        + ", ".join(f"{k} {v}" for k, v in sorted(a.kinds.items()))
        + f". Degraded {len(a.degraded)} / recovered {len(a.recovered)}; probe-silent notes"
        f" {a.probe_silent_notes} / back {a.probe_back_notes}. Transitions: "
        + "; ".join(f"{t:.3f} s {p} -> {m} ({why})" for t, p, m, why in a.transitions)
        + ".",
        "",
    ]
    return "\n".join(out)


def _v(s: Sample | None, name: str) -> str:
    return "-" if s is None else str(getattr(s, name))


def _tenths(samples: Sequence[Sample], duration_s: float) -> list[Sample]:
    out: list[Sample] = []
    for k in range(11):
        t = k * duration_s / 10
        pick = min(samples, key=lambda s: abs(s.t_s - t), default=None)
        if pick is not None and (not out or pick is not out[-1]):
            out.append(pick)
    return out


def _progress(s: Sample, duration_s: float) -> None:
    print(
        f"soak: {s.t_s:7.0f}/{duration_s:g} s sim, {s.wall_s:6.0f} s wall, RSS rig"
        f" {_mib(s.rss_kib)} MiB, I/O {_mib(s.io_rss_kib)} MiB, fds {s.fds}, threads"
        f" {s.threads}, tasks {s.tasks}, {s.mode}",
        file=sys.stderr,
        flush=True,
    )


def cmd_soak(args: argparse.Namespace) -> int:
    """``rig soak``: exit 0 when every criterion passes, 1 otherwise."""
    from rig.config import load_config

    cfg = load_config(args.config)
    duration = float(args.duration)
    if not (duration > 0.0 and math.isfinite(duration)):
        raise ConfigError(f"--duration: must be > 0, got {args.duration}", hint="seconds")
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() != ".md":
        raise ConfigError(f"--out: a markdown file (.md), got {args.out}", hint="e.g. soak.md")
    res = run_soak(
        cfg,
        duration,
        Path(args.log) if args.log else None,
        seed=args.seed,
        progress=None if args.quiet else _progress,
    )
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        command = " ".join(
            ["rig soak", f"--duration {duration:g}", f"--seed {args.seed}"]
            + ([f"--config {args.config}"] if args.config else [])
        )
        out.write_text(render_markdown(res, command), encoding="utf-8")
    if args.json:
        print(json.dumps(res.as_dict()))
    else:
        print(format_text(res))
        if out is not None:
            print(f"report           {out}")
    return 0 if res.ok else 1


__all__ = [
    "Criterion",
    "Growth",
    "LogAnalysis",
    "PlannedFault",
    "Sample",
    "SeqCheck",
    "Snapshot",
    "SoakResult",
    "analyse_messages",
    "attribute_losses",
    "cmd_soak",
    "evaluate",
    "format_text",
    "gust_trains",
    "leak_check",
    "memory_growth",
    "plan_faults",
    "render_markdown",
    "run_soak",
    "soak_scenario",
]
