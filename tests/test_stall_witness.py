"""The latency benchmark's witness of machine stalls (benchmarks/stall_witness.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.bench_latency import _gaps, _stall_line, _window_line
from benchmarks.stall_witness import Stall, Witnesses

ROOT = Path(__file__).resolve().parents[1]


def test_a_stall_overlaps_the_spans_it_shares_time_with() -> None:
    s = Stall(cpu=0, start_s=10.0, late_ms=12.0)  # 10.000 .. 10.012
    assert s.span == (10.0, 10.012)
    assert s.overlaps(10.011, 10.05)
    assert s.overlaps(9.9, 10.001)
    assert s.overlaps(10.002, 10.003)  # inside
    assert not s.overlaps(10.013, 10.05)
    assert not s.overlaps(9.0, 9.999)


def test_gaps_are_the_spans_between_reads_longer_than_the_limit() -> None:
    reads = [0.0, 0.00125, 0.0025, 0.0205, 0.02175, 0.0348]
    assert _gaps(reads, 0.010) == [(0.0025, 0.0205), (0.02175, 0.0348)]
    assert _gaps(reads, 0.020) == []


def test_the_report_counts_shared_stalls_and_the_gaps_inside_them() -> None:
    w = Witnesses()
    w.reports = [{"policy": "SCHED_FIFO 99", "stalls": [], "worst_ms_by_s": []}]
    stalls = [Stall(0, 110.0, 12.0), Stall(1, 110.005, 8.0), Stall(1, 150.0, 6.0)]
    line = _stall_line(stalls, [(109.99, 110.02), (130.0, 131.0)], w, t0_s=100.0)
    assert "SCHED_FIFO 99 sleeper" in line
    assert ": 3, 2 of them shared by another CPU" in line
    assert "12.0 ms on cpu 0 at t = 10.0 s" in line
    assert "IMU gaps > 10 ms: 2, 1 of them inside a machine stall" in line
    quiet = _stall_line([], [], w, t0_s=100.0)
    assert ": 0, 0 of them shared" in quiet and "longest" not in quiet
    # Without witnesses the line says nothing was watched, not that nothing stalled.
    unwatched = _stall_line([], [(109.99, 110.02)], Witnesses(), t0_s=100.0)
    assert unwatched == "machine stalls: not watched (no witness ran); IMU gaps > 10 ms: 1"


def test_the_witness_notes_every_wake_up_later_than_its_threshold() -> None:
    # A negative threshold makes every wake-up a stall: each is recorded, with its lateness.
    cpu = min(os.sched_getaffinity(0))
    args = ["--cpu", str(cpu), "--duration", "0.2", "--threshold-ms", "-1"]
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks.stall_witness", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        check=True,
    )
    r = json.loads(p.stdout)
    assert r["cpu"] == cpu and r["wakes"] > 20
    assert len(r["stalls"]) == r["wakes"]
    assert all(late_ms >= 0.0 for _t, late_ms in r["stalls"])
    now = time.time()
    assert all(now - 60 < t < now for t, _late in r["stalls"])


def test_witnesses_run_one_per_cpu_until_stopped() -> None:
    w = Witnesses(threshold_ms=1000.0)
    w.start()
    time.sleep(0.3)
    stalls = w.stop()
    assert stalls == []
    assert sorted(r["cpu"] for r in w.reports) == sorted(os.sched_getaffinity(0))
    assert all(r["wakes"] > 10 for r in w.reports)


def test_latency_is_split_by_whether_the_machine_ran_on_time_in_each_window() -> None:
    w = Witnesses()
    # Seconds 100-119 on time on both CPUs but for second 112 on cpu 1 (a 6 ms stall).
    on_time = [[sec, 0.2] for sec in range(100, 120)]
    late = [[sec, 6.0 if sec == 112 else 0.3] for sec in range(100, 120)]
    w.reports = [{"worst_ms_by_s": on_time}, {"worst_ms_by_s": late}]
    assert w.worst_ms(100.0, 109.9) == 0.3
    assert w.worst_ms(110.0, 119.9) == 6.0
    assert w.worst_ms(200.0, 201.0) is None
    t = [100.0 + 0.01 * k for k in range(2000)]  # 20 s of ticks, two 10 s windows
    lat = [150.0] * 1000 + [5000.0] * 1000  # the second window is the slow one
    line = _window_line(t, lat, w)
    assert "no witness woke more than 1 ms late: 150 us (1 of 2 windows)" in line
    assert "over the others: 5000 us" in line
    # Another figure of the run split by the same windows: its ticks are a subset, on their
    # own times (here the first window's last second and the second window's first).
    t2 = [109.0 + 0.01 * k for k in range(200)]
    more = [("written -> command", t2, [300.0] * 100 + [7000.0] * 100)]
    assert _window_line(t, lat, w, more).endswith(
        "; written -> command: 300 us in them, 7000 us in the others"
    )
    assert _window_line(t, lat, Witnesses()) == "latency by window: no witness ran"
