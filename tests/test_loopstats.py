"""LoopStats keeps its window's aggregates per tick (integer sums, sliding maxima, a sorted
list of latencies): its messages against the statistics computed from the whole window."""

from __future__ import annotations

import itertools
import math
import statistics
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.samples import ImuSample
from rig.runtime import LoopStats


def _sample(t_ns: int, seq: int) -> ImuSample:
    return ImuSample(t_ns, seq, -1, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 12),
    st.lists(
        st.tuples(
            st.integers(0, 5_000_000),  # period (ns)
            st.integers(1, 3),  # seq step
            st.integers(0, 3_000_000),  # compute (ns)
            st.integers(0, 2_000_000),  # command to... latency beyond compute
        ),
        min_size=1,
        max_size=60,
    ),
)
def test_messages_equal_the_window_statistics(window: int, ticks: list[Any]) -> None:
    stats = LoopStats(1.25e-3, window)
    t = 10**12
    seq = 0
    times: list[int] = []
    lats: list[int] = []
    comps: list[int] = []
    missed = overruns = 0
    for k, (period, step, compute, extra) in enumerate(ticks):
        if k:
            t += period
            seq += step
            missed += step - 1
        times.append(t)
        start = t + extra
        cmd = start + compute
        stats.record(_sample(t, seq), start, cmd)
        lats.append(cmd - t)
        comps.append(compute)
        overruns += compute * 1e-9 > 1.25e-3
        msg = stats.message(1.5, 3)
        periods = [b - a for a, b in itertools.pairwise(times)][-window:]
        lw, cw = lats[-window:], comps[-window:]
        assert msg.ticks == k + 1 and msg.window == len(lw) and msg.sink_dropped == 3
        assert msg.missed_imu == missed and msg.overruns == overruns
        if periods:
            assert math.isclose(msg.period_mean_ms, statistics.fmean(periods) * 1e-6, rel_tol=1e-12)
            jitter = statistics.pstdev(periods) * 1e-6
            assert math.isclose(msg.period_jitter_ms, jitter, rel_tol=1e-9, abs_tol=1e-12)
            assert msg.period_max_ms == max(periods) * 1e-6
        else:
            assert math.isnan(msg.period_mean_ms) and math.isnan(msg.period_max_ms)
        assert msg.latency_p50_us == sorted(lw)[len(lw) // 2] * 1e-3
        assert msg.latency_max_us == max(lw) * 1e-3
        assert msg.compute_max_us == max(cw) * 1e-3


def test_empty_window_is_nan() -> None:
    msg = LoopStats(1.25e-3, 800).message(0.0, 0)
    assert msg.ticks == 0 and msg.window == 0
    for v in (msg.period_mean_ms, msg.period_jitter_ms, msg.latency_p50_us, msg.compute_max_us):
        assert math.isnan(v)
