"""rig soak: a short soak passes every criterion; the checks catch gaps, growth, leaks, failsafes."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from drivers.errors import ConfigError
from rig.cli import main
from rig.config import RigConfig, from_dict, to_dict
from rig.logio import LoggedMessage
from rig.soak import (
    ALL_PROBES_SILENT,
    DEVICE_LANE,
    PROBE_LANE,
    Sample,
    Snapshot,
    analyse_messages,
    attribute_losses,
    evaluate,
    leak_check,
    memory_growth,
    min_duration_s,
    plan_faults,
    require_wire_twins,
)

RATE = 800.0
PERIOD_NS = 1_250_000


def test_a_short_soak_passes_every_criterion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "soak.md"
    code = main(
        [
            "soak",
            "--duration",
            "30",
            "--log",
            str(tmp_path / "soak.mcap"),
            "--out",
            str(report),
            "--json",
            "--quiet",
        ]
    )
    res = json.loads(capsys.readouterr().out)
    failed = [c for c in res["criteria"] if not c["ok"]]
    assert code == 0 and res["ok"], failed
    assert len(res["criteria"]) == 7
    assert res["steps"] == 24_000
    assert res["ticks"] + res["imu"]["frames_lost"] == 24_000
    assert all(s["gaps"] == 0 and s["first"] == 1 for s in res["sequences"].values())
    assert res["events"]["degraded"] == res["events"]["recovered"] == 1
    assert res["faults_scheduled"] == len(PROBE_LANE) + len(DEVICE_LANE)
    assert res["can_error_frames_seen"] > 0
    assert res["imu"]["lost_by_fault"].get("outside IMU faults", 0) == 0
    for proc in ("rig", "I/O"):
        assert res["memory"][proc]["warmup_kib"] > 0
    r = res["resources"]
    assert (
        r["after"]["fds"] == r["before"]["fds"] and r["after"]["threads"] == r["before"]["threads"]
    )
    assert r["tasks_after"] == r["tasks_before"]
    text = report.read_text()
    assert "**Result: PASS** (7 of 7 criteria)" in text
    assert "| all probes silent | probes | silent |" in text


# --- the pure checks, fed a synthetic run -------------------------------------------------------


def _log(
    n: int, *, drop: tuple[int, ...] = (), skip_seq: tuple[int, ...] = ()
) -> list[LoggedMessage]:
    """A run of n steps at 800 Hz: every step an IMU frame and state/control/wind, except the
    frames in ``drop`` (lost on the wire: no tick); ``skip_seq``: loop seqs missing in the log."""
    out: list[LoggedMessage] = []

    def msg(topic: str, **data: Any) -> None:
        out.append(LoggedMessage(topic, 0, len(out) + 1, data))

    msg("events", t_s=0.0, previous="DISARMED", mode="ARMED", kind="transition", reason="armed")
    msg("events", t_s=0.0, previous="ARMED", mode="ACTIVE", kind="transition", reason="active")
    seq = 0
    for k in range(n):
        if k in drop:
            continue
        seq += 1
        t = k / RATE
        msg("imu", t_s=t, seq=seq, device_time_ns=10**9 + k * PERIOD_NS)
        if seq in skip_seq:
            continue
        msg("state", t_s=t, seq=seq, mode="ACTIVE")
        msg("control", t_s=t, seq=seq)
        msg("wind", t_s=t, seq=seq)
    end = n / RATE
    msg("events", t_s=1.0, previous="ACTIVE", mode="ACTIVE", kind="fault", reason="scheduled")
    msg("events", t_s=1.0, previous="ACTIVE", mode="ACTIVE", kind="degraded", reason="probes")
    msg("events", t_s=2.0, previous="ACTIVE", mode="ACTIVE", kind="recovered", reason="back")
    msg("events", t_s=end, previous="ACTIVE", mode="ARMED", kind="transition", reason="idle")
    msg("events", t_s=end, previous="ARMED", mode="DISARMED", kind="transition", reason="end")
    return out


def _inputs(n: int = 4000, **log_kw: Any) -> dict[str, Any]:
    """evaluate()'s arguments for a clean synthetic run of n steps (one fault: all probes
    silent, degraded and recovered)."""
    from rig.soak import PlannedFault

    duration = n / RATE
    plan = (PlannedFault(1.0, ALL_PROBES_SILENT, "probes", "silent", 1.0, 1.0),)
    a = analyse_messages(_log(n, **log_kw), rate_hz=RATE, duration_s=duration)
    samples = [_sample(t, 100_000, 30_000) for t in range(int(duration) + 1)]
    snap = Snapshot(fds=6, threads=1, os_threads=3, tasks=None, rss_kib=100_000)
    return {
        "analysis": a,
        "info": {"complete": True, "bad_chunks": 0, "orphan_messages": 0, "channels": []},
        "plan": plan,
        "memory": {
            "rig": memory_growth([(s.t_s, s.rss_kib) for s in samples], 1.0),
            "I/O": memory_growth([(s.t_s, s.io_rss_kib) for s in samples], 1.0),
        },
        "leaks": leak_check(snap, snap, 1, 1, samples, 1.0),
        "ticks": a.run_active_states,
        "steps": n,
        "duration_s": duration,
        "rate_hz": RATE,
        "losses_by_fault": attribute_losses(a.imu_losses, plan, RATE),
    }


def _sample(t: float, rss: int, io: int, fds: int = 22, threads: int = 2) -> Sample:
    return Sample(t, t / 2, rss, io, fds, threads, threads + 2, 1, "ACTIVE", 0, 0, 0, 0)


def _failed(kw: dict[str, Any]) -> list[str]:
    return [c.name for c in evaluate(**kw) if not c.ok]


def test_a_clean_synthetic_run_passes() -> None:
    assert _failed(_inputs()) == []


def test_a_sequence_gap_in_a_per_tick_topic_fails() -> None:
    kw = _inputs(skip_seq=(1234,))
    a = kw["analysis"]
    assert a.seqs["state"].gaps == 1 and a.seqs["state"].missing == 1
    assert "no sequence gaps" in _failed(kw)


def test_an_mcap_sequence_gap_fails() -> None:
    kw = _inputs()
    kw["info"]["channels"] = [{"topic": "raw_can", "sequence_gaps": 2}]
    assert _failed(kw) == ["no sequence gaps"]


def test_ten_percent_memory_growth_fails() -> None:
    kw = _inputs()
    series = [(float(t), 100_000 + 2_000 * t) for t in range(6)]  # warm-up at t = 1
    g = memory_growth(series, 1.0)
    assert g is not None and g.warmup_kib == 102_000 and g.end_kib == 110_000
    assert g.growth == pytest.approx(8_000 / 102_000) and not g.ok
    kw["memory"]["I/O"] = memory_growth([(0.0, 30_000), (1.0, 30_000), (5.0, 33_000)], 1.0)
    assert kw["memory"]["I/O"].growth == pytest.approx(0.10)
    assert _failed(kw) == ["memory growth < 5 % after warm-up"]
    # a peak that comes back down counts in max_growth, not in growth
    g2 = memory_growth([(1.0, 100), (2.0, 200), (3.0, 101)], 1.0)
    assert g2 is not None and g2.ok and g2.max_growth == pytest.approx(1.0)


def test_leaked_descriptors_threads_and_tasks_fail() -> None:
    kw = _inputs()
    before = Snapshot(fds=6, threads=1, os_threads=3, tasks=None, rss_kib=1)
    samples = [_sample(0.0, 1, 1), _sample(1.0, 1, 1), _sample(2.0, 1, 1, fds=23, threads=3)]
    lk = leak_check(before, replace(before, fds=7), 1, 2, samples, 1.0, ["7 -> /dev/ptmx"])
    # fds and tasks after the run; fds, threads and OS threads during it
    assert len(lk.leaks) == 5
    kw["leaks"] = lk
    assert _failed(kw) == ["no leaked tasks, threads or file descriptors"]


def test_a_failsafe_fails() -> None:
    kw = _inputs()
    a = kw["analysis"]
    a.transitions.insert(2, (3.0, "ACTIVE", "FAILSAFE", "failsafe: IMU silent"))
    assert "no failsafe (ACTIVE throughout)" in _failed(kw)
    kw2 = _inputs()
    kw2["analysis"].first_not_active = (3.0, "FAILSAFE")
    assert "no failsafe (ACTIVE throughout)" in _failed(kw2)


def test_lost_imu_frames_are_counted_and_must_fall_in_imu_fault_windows() -> None:
    kw = _inputs(drop=(1000, 1001, 3000))
    a = kw["analysis"]
    assert a.imu_lost_frames == 3 and len(a.imu_losses) == 2
    # the ticks still add up (3997 ticks + 3 lost = 4000) and the seqs are gapless ...
    assert _failed(kw) == ["IMU frames lost only to IMU faults"]
    # ... and inside an IMU fault window the losses are explained
    from rig.soak import PlannedFault

    imu = PlannedFault(1.0, "IMU corrupt", "imu", "corrupt", 0.01, 3.0)
    kw["losses_by_fault"] = attribute_losses(a.imu_losses, [*kw["plan"], imu], RATE)
    assert kw["losses_by_fault"] == {"IMU corrupt": 3}
    assert _failed(kw) == []


def test_an_incomplete_log_or_missing_ticks_fail() -> None:
    kw = _inputs()
    kw["info"]["complete"] = False
    assert _failed(kw) == ["log complete"]
    kw = _inputs()
    kw["steps"] += 1
    assert _failed(kw) == ["log complete"]


def test_events_must_match_the_faults() -> None:
    kw = _inputs()
    kw["analysis"].degraded.append(3.0)
    assert _failed(kw) == ["events match the faults"]


# --- the plan ----------------------------------------------------------------------------------


def test_the_fault_plan_is_seeded_spread_and_never_overlaps_within_a_lane() -> None:
    names = ["fore", "aft", "left", "right"]
    plan = plan_faults(3600.0, names, 1)
    assert plan == plan_faults(3600.0, names, 1) and plan != plan_faults(3600.0, names, 2)
    labels = [f.label for f in plan]
    rounds = labels.count(ALL_PROBES_SILENT)
    assert rounds >= 25
    assert all(labels.count(e.label) == rounds for e in (*PROBE_LANE, *DEVICE_LANE))
    assert plan[0].t_s >= 5.0 and max(f.t_s + f.duration_s for f in plan) <= 3600.0 - 5.0
    assert max(f.t_s for f in plan) > 3400.0
    for lane in (PROBE_LANE, DEVICE_LANE):
        mine = {e.label for e in lane}
        faults = sorted((f for f in plan if f.label in mine), key=lambda f: f.t_s)
        for a, b in itertools.pairwise(faults):
            assert a.t_s + a.duration_s + 1.0 <= b.t_s + 1e-9
    assert {f.device for f in plan if f.label == "one probe silent"} <= {
        f"probe:{n}" for n in names
    }
    with pytest.raises(ConfigError, match="--duration: at least"):
        plan_faults(min_duration_s() - 5.0, names, 1)


def test_soak_needs_the_wire_twins_and_a_long_enough_run(
    capsys: pytest.CaptureFixture[str],
) -> None:
    d = to_dict(RigConfig())
    d["devices"]["imu"] = {"driver": "memory"}
    with pytest.raises(ConfigError, match="wire-level twins"):
        require_wire_twins(from_dict(d))
    assert main(["soak", "--duration", "5", "--quiet"]) == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert lines[0].startswith("rig: error: --duration: at least") and len(lines) == 2
    assert lines[1].startswith("rig: hint: ")
