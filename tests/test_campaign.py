"""The fault campaign's in-loop cases: real lockstep runs judged from their logs, and the judge
itself on logs that must fail."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig import campaign
from rig.campaign import LOOP_CASES, T_FAULT_S, LogView, judge, run_loop_case
from rig.config import RigConfig

CFG = RigConfig()
PERIOD = 1.0 / CFG.loop.rate_hz


def _case(name: str) -> campaign.LoopCase:
    (c,) = [c for c in LOOP_CASES if c.name.startswith(name)]
    return c


@pytest.mark.parametrize(
    "name",
    [
        "IMU stale",
        "IMU disconnect",
        "all probes lost",
        "ESC status errors",
        "exception in the controller",
    ],
)
def test_in_loop_case_passes_on_the_wire(name: str, tmp_path: Path) -> None:
    r = run_loop_case(_case(name), CFG, tmp_path)
    assert r.passed, r
    assert r.log_reads
    assert r.event
    if r.expected == "stopped":
        assert r.safe_ms is not None and r.safe_ms <= 2 * PERIOD * 1e3
        assert r.detect_ms is not None


def test_every_issue_fault_has_a_case() -> None:
    names = " / ".join(c.name for c in LOOP_CASES).lower()
    for what in (
        "imu stale",
        "garbage",
        "disconnect",
        "one probe",
        "all probes",
        "esc node silent",
        "esc status errors",
        "bus-off",
        "envelope",
        "overruns",
        "exception",
    ):
        assert what in names, what


def _view(stop_at: float | None, zero_at: float | None, *, resume: bool = False) -> LogView:
    """A synthetic log: the motors run until ``zero_at``; a FAILSAFE event at ``stop_at``."""
    v = LogView(complete=True, state_seqs=list(range(1, 100)))
    t = 0.0
    while t < 1.9:
        cmd = (0, 0, 0, 0) if zero_at is not None and zero_at <= t else (4000, 4000, 4000, 4000)
        if resume and zero_at is not None and t > zero_at + 0.1:
            cmd = (4000, 4000, 4000, 4000)
        v.commands.append((t, cmd))
        t += PERIOD
    if stop_at is not None:
        v.events.append(
            {
                "t_s": stop_at,
                "previous": "ACTIVE",
                "mode": "FAILSAFE",
                "kind": "transition",
                "reason": "failsafe: test",
            }
        )
    return v


def test_the_judge_fails_a_late_detection_a_late_stop_and_a_restart() -> None:
    case = _case("IMU stale")
    limit = CFG.supervisor.imu_timeout_s
    on_time = T_FAULT_S + limit
    assert judge(case, CFG, _view(on_time, on_time)).passed
    # detection later than the watchdog allows
    late = T_FAULT_S + limit + 3 * PERIOD
    assert not judge(case, CFG, _view(late, late)).passed
    # the zero command 3 periods after the event
    assert not judge(case, CFG, _view(on_time, on_time + 3 * PERIOD)).passed
    # the motors spin again after the stop
    assert not judge(case, CFG, _view(on_time, on_time, resume=True)).passed
    # never stopped
    assert not judge(case, CFG, _view(None, None)).passed
    # a log with a gap in the tick sequence does not pass
    v = _view(on_time, on_time)
    v.state_seqs = [1, 2, 4]
    assert not judge(case, CFG, v).passed


def test_a_continues_case_that_stops_fails() -> None:
    case = _case("IMU garbage")
    assert judge(case, CFG, _view(None, None)).passed
    assert not judge(case, CFG, _view(T_FAULT_S + 0.01, T_FAULT_S + 0.01)).passed


def test_the_table_lists_every_case_with_its_verdict() -> None:
    r = campaign.CaseResult("c", "inj", "stopped", "stopped", False, 1.0, None, "ev | x", True, "d")
    text = campaign.render_table([r], command="rig campaign", wall_s=1.0)
    assert "0 of 1 cases pass" in text
    assert "**NO**" in text and "ev \\| x" in text
