"""When each IMU frame reached the host's serial port, from kernel trace events (tracefs).

A write to a pty does not hand its bytes to the reader, and neither does a USB-serial driver's
receive: both queue kernel work (``flush_to_ldisc``, on an unbound worker under ordinary
scheduling), and that work moves the bytes into the port and wakes the reader. The loop stamps
a frame when its read returns and the VN-100 twin notes when it wrote it; neither sees when
the frame was in the port, wholly received on the host's side. With root and tracefs,
:class:`PortTrace` records beside a real-time run:

- ``workqueue_queue_work``, ``workqueue_execute_start`` and ``workqueue_execute_end`` of
  ``flush_to_ldisc`` (filtered by its address in /proc/kallsyms);
- ``sched_waking`` of the tasks at the loop's kernel priority (99 minus its SCHED_FIFO
  priority: the loop's thread is the only one of them that sleeps on the ports).

:func:`port_arrivals` then dates each frame's arrival in the port:

- the first time after the frame's write and no later than its read that a worker running
  the IMU port's work woke the loop: the loop slept on the port, and that work had just put
  bytes in it;
- else (the loop was busy, or waiting in the kernel) the earliest the frame can have been in
  the port: its write, when the port's work was running then (it takes bytes written during
  its run), or the first start of that work after the write. The time from there to the read
  counts against the rig.

The IMU port's work is the one queued within 50 us after the twin's frame writes most often.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TRACEFS_DIRS = (Path("/sys/kernel/tracing"), Path("/sys/kernel/debug/tracing"))
KALLSYMS = Path("/proc/kallsyms")
#: A queued work counts as following a frame's write when queued this soon after it.
FOLLOWS_WRITE_NS = 50_000
#: Ring buffer per CPU: at least this much, and this much more per second of run. A 20 s
#: real-time run here (800 Hz) put 4.2 and 3.7 MB in the two CPUs' buffers, about 170 KB a
#: second each. Allocating 1 MB a second for 600 s stalled the machine 1.8 s before the run
#: (the stall witnesses saw it).
BUFFER_MIN_KB = 32_768
BUFFER_KB_PER_S = 512

_WORK_EVENTS = ("workqueue_queue_work", "workqueue_execute_start", "workqueue_execute_end")
_LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+(\d+)\.(\d+): (\w+): (.*)$")


def tracefs() -> Path | None:
    """The tracefs directory, if this process can trace the events :class:`PortTrace` needs."""
    for d in TRACEFS_DIRS:
        needed = [d / "tracing_on", d / "events/sched/sched_waking/enable"]
        needed += [d / f"events/workqueue/{e}/enable" for e in _WORK_EVENTS]
        if all(p.exists() and os.access(p, os.W_OK) for p in needed):
            return d
    return None


def symbol_address(name: str, kallsyms: Path = KALLSYMS) -> int | None:
    """The kernel address of a function, None when unknown or hidden (kptr_restrict)."""
    try:
        text = kallsyms.read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[2] == name and parts[1] in "tT":
            addr = int(parts[0], 16)
            return addr or None
    return None


class PortTrace:
    """The trace events of :mod:`benchmarks.port_trace` for one run; :meth:`start` before
    it, :meth:`stop` after (returns the trace's text). Every setting it touches is put back
    as it was by :meth:`stop`, which is safe to call twice."""

    def __init__(
        self, loop_priority: int, duration_s: float, root: Path, flush_to_ldisc: int
    ) -> None:
        if not 1 <= loop_priority <= 99:
            raise ValueError(f"loop_priority must be 1-99 (SCHED_FIFO), got {loop_priority}")
        self.root = root
        self.kernel_prio = 99 - loop_priority
        self.buffer_kb = max(BUFFER_MIN_KB, round(BUFFER_KB_PER_S * duration_s))
        self.flush_to_ldisc = flush_to_ldisc
        self._saved: dict[Path, str] = {}
        self.overruns = 0

    def _files(self) -> dict[Path, str]:
        """Each file this trace writes and what it writes there."""
        r = self.root
        out = {
            r / "tracing_on": "0",
            r / "trace_clock": "mono",
            r / "buffer_size_kb": str(self.buffer_kb),
        }
        for e in _WORK_EVENTS:
            out[r / f"events/workqueue/{e}/filter"] = f"function == 0x{self.flush_to_ldisc:x}"
            out[r / f"events/workqueue/{e}/enable"] = "1"
        out[r / "events/sched/sched_waking/filter"] = f"prio == {self.kernel_prio}"
        out[r / "events/sched/sched_waking/enable"] = "1"
        return out

    def start(self) -> None:
        """Set the events up and start tracing. An OSError (a value the kernel refused)
        leaves every setting as it was, and is raised."""
        files = self._files()
        for path in files:
            self._saved[path] = _setting(path)
        try:
            for path, value in files.items():
                path.write_text(value + "\n", encoding="ascii")
            (self.root / "trace").write_text("", encoding="ascii")  # clears the buffer
            (self.root / "tracing_on").write_text("1\n", encoding="ascii")
        except OSError:
            self.stop()
            raise

    def stop(self) -> str:
        """Stop tracing, read the events, put every setting back; the trace's text."""
        if not self._saved:
            return ""
        (self.root / "tracing_on").write_text("0\n", encoding="ascii")
        try:
            text = (self.root / "trace").read_text(encoding="utf-8", errors="replace")
            self.overruns = _overruns(self.root)
        finally:
            saved, self._saved = self._saved, {}
            for path, value in reversed(list(saved.items())):
                # A value the kernel will not take back as it printed it stays as it is.
                with contextlib.suppress(OSError):
                    path.write_text(value + "\n", encoding="ascii")
            (self.root / "trace").write_text("", encoding="ascii")
        return text


def _setting(path: Path) -> str:
    """A tracefs file's value in the form it is written back: a filter reads "none" when
    there is none (written back as "0", which clears it), trace_clock reads "local [mono]"."""
    text = path.read_text(encoding="ascii", errors="replace").strip()
    if path.name == "filter":
        return "0" if text in ("", "none") else text
    if path.name == "trace_clock":
        m = re.search(r"\[(\w+)\]", text)
        return m.group(1) if m else "local"
    if path.name == "buffer_size_kb":
        return text.split()[0] if text else str(BUFFER_MIN_KB)  # "7 (expanded: 1408)"
    return text


def _overruns(root: Path) -> int:
    """Events the ring buffer lost (``overrun:`` of each CPU's stats)."""
    n = 0
    for stats in sorted((root / "per_cpu").glob("cpu*/stats")):
        for line in stats.read_text(encoding="ascii", errors="replace").splitlines():
            if line.startswith("overrun:"):
                n += int(line.split(":")[1])
    return n


@dataclass(slots=True)
class TraceEvents:
    """What :func:`parse_events` keeps: by work struct, when it was queued and each run;
    by (work struct, task id), when a worker running that work woke the task."""

    queued: dict[str, list[int]] = field(default_factory=dict)
    runs: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    wakes: dict[tuple[str, int], list[int]] = field(default_factory=dict)
    first_ns: int | None = None
    last_ns: int | None = None


def _ns(sec: str, frac: str) -> int:
    return int(sec) * 1_000_000_000 + int(frac.ljust(9, "0")[:9])


def parse_events(lines: Iterable[str]) -> TraceEvents:
    """The events of a :class:`PortTrace` from the trace's text lines (others are skipped)."""
    ev = TraceEvents()
    running: dict[int, tuple[str, int]] = {}  # worker pid -> (work, start)
    for line in lines:
        m = _LINE.match(line)
        if m is None:
            continue
        _comm, pid_s, _cpu, sec, frac, name, rest = m.groups()
        t = _ns(sec, frac)
        pid = int(pid_s)
        if ev.first_ns is None:
            ev.first_ns = t
        ev.last_ns = t
        if name == "workqueue_queue_work":
            w = re.search(r"struct=(\w+)", rest)
            if w:
                ev.queued.setdefault(w.group(1), []).append(t)
        elif name == "workqueue_execute_start":
            w = re.search(r"struct (\w+):", rest)
            if w:
                running[pid] = (w.group(1), t)
        elif name == "workqueue_execute_end":
            started = running.pop(pid, None)
            if started is not None:
                ev.runs.setdefault(started[0], []).append((started[1], t))
        elif name == "sched_waking" and pid in running:
            woken = re.search(r"\bpid=(\d+)", rest)
            if woken:
                ev.wakes.setdefault((running[pid][0], int(woken.group(1))), []).append(t)
    return ev


@dataclass(frozen=True, slots=True)
class Arrivals:
    """Each frame's arrival in the port (ns, CLOCK_MONOTONIC; NaN outside the trace) and how
    it was dated (:func:`port_arrivals`)."""

    ns: np.ndarray
    woken: int
    running_at_write: int
    started_after_write: int
    not_found: int
    imu_work: str
    loop_tid: int


def port_arrivals(ev: TraceEvents, writes_ns: np.ndarray, reads_ns: np.ndarray) -> Arrivals | None:
    """The arrival in the port of the frames written at ``writes_ns`` and read (the read that
    completed each) at ``reads_ns``; None when no work follows the writes or none woke a task."""
    order = np.sort(writes_ns)

    def follows(times: list[int]) -> float:
        t = np.asarray(times, dtype=np.float64)
        i = np.searchsorted(order, t, side="right") - 1
        ok = i >= 0
        if ok.sum() < 10:
            return 0.0
        return float(np.mean(t[ok] - order[i[ok]] < FOLLOWS_WRITE_NS))

    if not ev.queued:
        return None
    imu = max(ev.queued, key=lambda w: follows(ev.queued[w]))
    if follows(ev.queued[imu]) < 0.5:
        return None
    woken_by_imu = [(tid, len(ts)) for (w, tid), ts in ev.wakes.items() if w == imu]
    if not woken_by_imu:
        return None
    loop_tid = max(woken_by_imu, key=lambda x: x[1])[0]
    wakes = sorted(ev.wakes[(imu, loop_tid)])
    runs = sorted(ev.runs.get(imu, []))
    starts = [a for a, _ in runs]
    out = np.full(len(writes_ns), np.nan)
    counts = {"woken": 0, "running": 0, "started": 0, "none": 0}
    lo = ev.first_ns if ev.first_ns is not None else 0
    hi = ev.last_ns if ev.last_ns is not None else 0
    for k, (w, r) in enumerate(zip(writes_ns.tolist(), reads_ns.tolist(), strict=True)):
        if w < lo or r > hi:
            continue  # outside the trace
        i = bisect.bisect_right(wakes, w)
        if i < len(wakes) and wakes[i] <= r:
            out[k] = wakes[i]
            counts["woken"] += 1
            continue
        j = bisect.bisect_right(starts, w) - 1
        if j >= 0 and runs[j][1] > w:
            out[k] = w
            counts["running"] += 1
            continue
        if j + 1 < len(starts) and starts[j + 1] <= r:
            out[k] = starts[j + 1]
            counts["started"] += 1
            continue
        out[k] = w  # no run of the work seen between: the earliest it can have been there
        counts["none"] += 1
    return Arrivals(
        out,
        counts["woken"],
        counts["running"],
        counts["started"],
        counts["none"],
        imu,
        loop_tid,
    )
