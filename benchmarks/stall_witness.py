"""A witness of machine stalls, for the latency benchmark: ``python -m benchmarks.stall_witness``.

One process per CPU, pinned to it and run at the highest ``SCHED_FIFO`` priority, sleeps a
millisecond at a time and notes every wake-up that comes later than a threshold. Nothing in
the operating system preempts it there (the rig runs at 50, its twin at 49), and its work is
a few microseconds a millisecond, so a wake-up it gets late means that CPU did not run: on a
virtual machine, the hypervisor did not run the virtual CPU or delivered its timer late. An
IMU gap in a real-time dry run that coincides with such a stall was the machine's, not the
rig's or the twin's.

It runs until SIGTERM, SIGINT or the end of ``--duration``, then prints one JSON object:
the CPU, the policy it got, the number of wake-ups, their p50/p99 lateness, the stalls as
``[wall-clock start in s, lateness in ms]`` and the latest wake-up of every wall-clock second.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SLEEP_S = 0.001


def watch(cpu: int, threshold_s: float, duration_s: float) -> dict[str, Any]:
    os.sched_setaffinity(0, {cpu})
    try:
        top = os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(top))
        policy = f"SCHED_FIFO {top}"
    except PermissionError:
        policy = "ordinary (SCHED_FIFO refused: the stalls include ordinary preemption)"
    stop = False

    def _stop(_sig: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    mono, wall, sleep = time.monotonic, time.time, time.sleep
    late_us: list[int] = []
    stalls: list[tuple[float, float]] = []
    worst: dict[int, float] = {}  # wall-clock second -> the latest wake-up in it (s)
    end = mono() + duration_s
    while not stop:
        t0 = mono()
        if t0 > end:
            break
        sleep(SLEEP_S)
        late = mono() - t0 - SLEEP_S
        late_us.append(int(late * 1e6))
        at = wall() - late  # when the sleep should have ended
        sec = int(at)
        if late > worst.get(sec, -1.0):
            worst[sec] = late
        if late > threshold_s:
            stalls.append((round(at, 6), round(late * 1e3, 3)))
    late_us.sort()
    n = len(late_us)
    return {
        "cpu": cpu,
        "policy": policy,
        "wakes": n,
        "p50_us": late_us[n // 2] if n else None,
        "p99_us": late_us[min(n - 1, int(0.99 * n))] if n else None,
        "max_ms": late_us[-1] / 1e3 if n else None,
        "stalls": stalls,
        "worst_ms_by_s": [[sec, round(v * 1e3, 3)] for sec, v in sorted(worst.items())],
    }


@dataclass(frozen=True, slots=True)
class Stall:
    cpu: int
    start_s: float  # wall clock
    late_ms: float

    @property
    def span(self) -> tuple[float, float]:
        return self.start_s, self.start_s + self.late_ms * 1e-3

    def overlaps(self, a_s: float, b_s: float) -> bool:
        start, end = self.span
        return start < b_s and end > a_s


class Witnesses:
    """One witness process per CPU, started by the benchmark around a run."""

    def __init__(self, threshold_ms: float = 5.0) -> None:
        self.threshold_ms = threshold_ms
        self._procs: list[subprocess.Popen[str]] = []
        self.reports: list[dict[str, Any]] = []

    def start(self) -> None:
        for cpu in sorted(os.sched_getaffinity(0)):
            self._procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "benchmarks.stall_witness",
                        "--cpu",
                        str(cpu),
                        "--threshold-ms",
                        str(self.threshold_ms),
                    ],
                    stdout=subprocess.PIPE,
                    text=True,
                    cwd=Path(__file__).resolve().parents[1],
                )
            )

    def stop(self) -> list[Stall]:
        for p in self._procs:
            p.send_signal(signal.SIGTERM)
        for p in self._procs:
            out, _ = p.communicate(timeout=30)
            if out.strip():
                self.reports.append(json.loads(out))
        self._procs.clear()
        return sorted(
            (Stall(r["cpu"], s, late) for r in self.reports for s, late in r["stalls"]),
            key=lambda s: s.start_s,
        )

    def worst_ms(self, a_s: float, b_s: float) -> float | None:
        """The latest wake-up of any witness in the wall-clock seconds that [a_s, b_s) touches
        (None if no witness ran then)."""
        lo, hi = int(a_s), int(b_s)
        got = [ms for r in self.reports for sec, ms in r["worst_ms_by_s"] if lo <= sec <= hi]
        return max(got) if got else None

    def policies(self) -> str:
        return ", ".join(sorted({r["policy"] for r in self.reports})) or "no witness ran"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.stall_witness", description=__doc__)
    ap.add_argument("--cpu", type=int, required=True, help="the CPU to pin to")
    ap.add_argument("--threshold-ms", type=float, default=5.0, help="a stall: a wake-up this late")
    ap.add_argument("--duration", type=float, default=86400.0, help="seconds (default: a day)")
    a = ap.parse_args(argv)
    print(json.dumps(watch(a.cpu, a.threshold_ms * 1e-3, a.duration)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
