"""The run summary (rig.summary.SummaryTracker) holds a bounded number of errors in memory
(the rest in a spool file) yet gives the figures of the full series: the steady error over the
last 10 % of the ticks, the settle time."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.summary import SummaryTracker


def reference(times: list[float], errors: list[float]) -> tuple[float, float]:
    """The definitions over the whole series: mean of the last max(1, n // 10) errors; the
    time from the first tick to the tick after the last one outside the band (inf if the last
    is outside)."""
    n = len(errors)
    tail = errors[n - max(1, n // 10) :]
    steady = sum(tail) / len(tail)
    settle = 0.0
    for i in range(n - 1, -1, -1):
        if errors[i] > SummaryTracker.SETTLE_BAND_DEG:
            settle = math.inf if i == n - 1 else times[i + 1] - times[0]
            break
    return steady, settle


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(0.0, 5.0, allow_nan=False), min_size=1, max_size=5000),
    st.integers(1, 5000),
    st.sampled_from([0.0, 1.0476166, 3600.0]),
)
def test_tracker_matches_the_full_series(errors: list[float], every: int, t0: float) -> None:
    # t0: the first controlled tick (0 in lockstep; a live run's comes when the controller is
    # given the motors, e.g. 1.05 s into a real-time dry run)
    tr = SummaryTracker()
    tr.IN_MEMORY = 97  # type: ignore[misc]  # small: most of the series goes to the spool
    times = [t0 + i * 1.25e-3 for i in range(len(errors))]
    for k, (t, e) in enumerate(zip(times, errors, strict=True), 1):
        tr.add(t, e)
        if k % every == 0 or k == len(errors):  # asked at any point, not only at the end
            steady, settle = reference(times[:k], errors[:k])
            assert tr.steady_error_deg() == steady
            assert tr.settle_time_s() == settle
    tr.close()  # the figures stay
    assert tr.steady_error_deg() == reference(times, errors)[0]


def test_tracker_memory_is_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SummaryTracker, "IN_MEMORY", 4096)
    tr = SummaryTracker()
    n = 400_000
    for i in range(n):
        tr.add(i * 1.25e-3, 0.05 if i % 1000 else 0.2)
        assert tr.kept_bytes < 8 * 4096
    assert tr.ticks == n
    assert tr.settle_time_s() == (n - 1000 + 1) * 1.25e-3
    tail = [0.05 if i % 1000 else 0.2 for i in range(n - n // 10, n)]
    assert tr.steady_error_deg() == sum(tail) / len(tail)
    tr.close()
    assert SummaryTracker().steady_error_deg() != SummaryTracker().steady_error_deg()  # NaN
