"""The process-level fault campaign (rig.campaign_proc) and what it needs of the runtime: a
recorder that dies or fills its disk stops the motors, bus refusals are logged.

The first tests are quick (the pieces, one I/O process at a time); the last ones run real
``rig`` processes (marked slow). On a loaded machine a real-time run may not get to ACTIVE;
the campaign then tries again, and a case that still could not run is skipped here, not failed
(its fault was never injected). Timings are asserted with generous bounds only.
"""

from __future__ import annotations

import asyncio
import base64
import math
import os
import signal
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
from fakes import NoProbes, QueueImu, RecordingEscs

from drivers.base import MonotonicClock
from drivers.dronecan.codec import RawCommand, encode
from rig import campaign_proc
from rig.bus import BusConfig, RigClient
from rig.campaign_types import CaseResult
from rig.config import RigConfig, from_dict, load_config
from rig.iosink import FSIZE_LIMIT_ENV, ProcessSink, SinkError
from rig.live import LiveRunner
from rig.logio import LoggedMessage, iter_messages
from rig.messages import EventMsg, ImuMsg
from rig.runtime import Loop
from rig.supervisor import Mode, Preflight, PreflightCheck

REPO = Path(__file__).resolve().parent.parent


def _imu(i: int) -> ImuMsg:
    return ImuMsg(i * 1.25e-3, i, i * 1_250_000, (0.0, 0.0, 0.0, 1.0), (0.1, 0.2, 0.3), (0, 0, 9.8))


def _sink(path: Path | None, *, block: bool, bus: BusConfig | None = None) -> ProcessSink:
    return ProcessSink(
        path, chunk_size=4096, metadata={"flowrig": {"mode": "test"}}, attachments={},
        block_when_full=block, bus=bus, rig_id="t1",
    )  # fmt: skip


def _wait(cond: Any, timeout_s: float = 5.0) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    return cond()


# --- the pieces -------------------------------------------------------------------------------


def test_campaign_config_round_trips_through_toml() -> None:
    base = load_config(REPO / "rig.toml")
    cfg = campaign_proc.campaign_config(base, 40123, warmup_s=2.5)
    back = from_dict(tomllib.loads(campaign_proc.to_toml(campaign_proc.to_dict(cfg))), cfg.source)
    assert back == cfg
    assert cfg.bus.listen == ("tcp/127.0.0.1:40123",) and not cfg.bus.multicast_scouting
    assert cfg.log.raw_frames and cfg.sim.warmup_s == 2.5


def test_raw_commands_are_read_from_can_frames() -> None:
    def frame(cmd: tuple[int, ...], tid: int, direction: str = "tx") -> dict[str, Any]:
        (f,) = encode(RawCommand(cmd), source_node=10, transfer_id=tid)
        return {
            "direction": direction, "can_id": f.arbitration_id, "error_frame": False,
            "data": base64.b64encode(bytes(f.data)).decode(),
        }  # fmt: skip

    assert campaign_proc._raw_command(frame((100, 2000, -5, 8191), 3)) == (100, 2000, -5, 8191)
    assert campaign_proc._raw_command(frame((0, 0, 0, 0), 4, "rx")) is None
    view = campaign_proc.LogView(Path("x"))
    view.commands = [(10, (5, 5, 5, 5)), (20, (6, 6, 6, 6)), (30, (0, 0, 0, 0)), (40, (0,) * 4)]
    safe, last_zero, running, last = campaign_proc._stop_on_wire(view, 25)
    assert safe == pytest.approx(5e-6) and last_zero and running == 2 and last == (0, 0, 0, 0)
    view.commands.append((50, (1, 0, 0, 0)))  # running again after the stop: not stopped
    assert campaign_proc._stop_on_wire(view, 25)[:2] == (None, False)


def test_a_killed_recorder_is_a_failure_the_realtime_sink_never_blocks_on(tmp_path: Path) -> None:
    log = tmp_path / "k.mcap"
    sink = _sink(log, block=False)
    for i in range(1, 200):
        sink.put("imu", _imu(i), i)
        sink.flush()
    assert _wait(lambda: log.is_file() and log.stat().st_size > 0)
    assert sink.check() is None
    assert sink.pid is not None
    os.kill(sink.pid, signal.SIGKILL)
    t0 = time.monotonic()

    def tick() -> str | None:
        sink.put("imu", _imu(1), 1)
        sink.flush()
        return sink.check()

    assert _wait(tick)
    assert time.monotonic() - t0 < 2.0  # no blocking, no exception from flush
    assert "killed by SIGKILL" in (sink.check() or "")
    n = sink.dropped
    sink.put("imu", _imu(2), 2)
    sink.flush()
    assert sink.dropped == n + 1  # dropped and counted
    with pytest.raises(SinkError, match="killed by SIGKILL") as err:
        sink.close()
    assert "rig log recover" in err.value.hint


def test_a_killed_recorder_raises_in_a_lockstep_sink(tmp_path: Path) -> None:
    sink = _sink(tmp_path / "l.mcap", block=True)
    sink.put("imu", _imu(1), 1)
    sink.flush()
    assert sink.pid is not None
    os.kill(sink.pid, signal.SIGKILL)
    with pytest.raises(SinkError, match="recorder process"):
        for i in range(2, 400):
            sink.put("imu", _imu(i), i)
            sink.flush()
            time.sleep(0.005)
    with pytest.raises(SinkError):
        sink.close()


def test_a_full_disk_is_reported_and_the_written_part_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """RLIMIT_FSIZE on the I/O process (EFBIG, as ENOSPC): the recorder says so and stops
    recording, without dying (it would go on publishing); the file reads up to there."""
    monkeypatch.setenv(FSIZE_LIMIT_ENV, "20000")
    log = tmp_path / "full.mcap"
    sink = _sink(log, block=False)
    try:
        reason = None
        for i in range(1, 20000):
            sink.put("imu", _imu(i), i * 1_250_000)
            sink.flush()
            if i % 100 == 0:
                reason = sink.check()
                if reason:
                    break
                time.sleep(0.01)
        assert reason is not None
        assert "log write to disk failed" in reason and "EFBIG" in reason, reason
        assert str(log) in reason and "file size limit" in reason
        assert sink.failure_ns is not None and sink._proc.is_alive()
    finally:
        with pytest.raises(SinkError, match="log write to disk failed"):
            sink.close()
    assert sink._proc.exitcode == 1
    assert log.stat().st_size <= 20000
    seqs = [m.data["seq"] for m in iter_messages(log, ["imu"])]
    assert seqs and seqs == list(range(1, len(seqs) + 1))


def test_commands_refused_on_the_bus_reach_the_loop_to_be_logged(tmp_path: Path) -> None:
    port = campaign_proc._free_port()
    cfg = BusConfig(listen=(f"tcp/127.0.0.1:{port}",))
    sink = _sink(None, block=False, bus=cfg)
    try:
        with RigClient(cfg, "t1") as client:
            for payload in (b'{"roll_deg": 1', b"[1]", b'{"roll_deg": NaN}'):
                replies = list(client.session.get("rig/t1/cmd/nudge", payload=payload, timeout=2))
                assert len(replies) == 1 and replies[0].ok is not None
            got: list[str] = []

            def polled() -> bool:
                got.extend(sink.poll_refusals())
                return len(got) >= 3

            assert _wait(polled)
        assert sum("not valid JSON" in r for r in got) == 2, got
        assert any("must be a JSON object" in r for r in got), got
        assert sink.poll_commands() == []  # none of them was handed to the loop
    finally:
        sink.close()


# --- the live runner on a failing recorder ----------------------------------------------------


class _FailingSink:
    """A sink whose recorder fails on request (what ProcessSink.check reports)."""

    def __init__(self) -> None:
        self.failure: str | None = None
        self.failure_ns: int | None = None
        self.events: list[Any] = []

    def put(self, topic: str, msg: Any, t_ns: int) -> None:
        if isinstance(msg, EventMsg):
            self.events.append(msg)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    @property
    def dropped(self) -> int:
        return 0

    def check(self) -> str | None:
        return self.failure


async def test_a_failing_recorder_stops_the_motors_and_ends_the_run() -> None:
    cfg = RigConfig()
    clock = MonotonicClock()
    imu, probes, escs = QueueImu(clock, device_clock=True), NoProbes(clock), RecordingEscs(clock)
    sink = _FailingSink()
    pf = Preflight((PreflightCheck("test", True, "ok"),))
    loop = Loop(cfg, imu, probes, escs, clock=clock, sink=sink, preflight=lambda: pf)
    for dev in (imu, probes, escs):
        dev._open = True
    runner = LiveRunner(loop)
    run = asyncio.create_task(runner.run(max_duration_s=5.0))

    async def feed(n: int) -> None:
        for _ in range(n):
            imu.push()
            await asyncio.sleep(1 / 800)

    await feed(5)
    assert runner.handle_local("arm", b'{"confirm": true}').accepted
    assert runner.handle_local("activate", b"{}").accepted
    await feed(20)
    assert loop.supervisor.mode is Mode.ACTIVE and escs.sent[-1] != (0.0, 0.0, 0.0, 0.0)
    sink.failure_ns = clock.now_ns()
    sink.failure = "log write to disk failed: x.mcap: No space left on device (the disk is full)"
    n_before = len(escs.sent)
    await feed(3)
    res = await asyncio.wait_for(run, 2.0)
    assert res.final_mode == "FAILSAFE" and res.reason.startswith("recorder failed:")
    # The tick in which the failure came was already commanded; every one after is a stop.
    after = escs.sent[n_before + 1 :]
    assert after and all(c == (0.0, 0.0, 0.0, 0.0) for c in after)
    ev = next(e for e in sink.events if e.mode == "FAILSAFE")
    assert "recorder failed at t = " in ev.reason and "disk is full" in ev.reason
    assert runner.sink_failure is not None and "the log stopped at t = " in runner.sink_failure


# --- real rig processes -----------------------------------------------------------------------


def _run(tmp_path: Path, only: str, **loose: Any) -> list[CaseResult]:
    base = load_config(REPO / "rig.toml")
    results = campaign_proc.process_cases(base, tmp_path, only=only)
    for r in results:
        if r.observed == "error" and "StartFailed" in r.detail:
            pytest.skip(f"the rig never got to the fault on this machine: {r.detail}")
    return results


def _explain(r: CaseResult) -> str:
    return "\n".join(f"{k}: {v}" for k, v in r.as_dict().items())


@pytest.mark.slow
def test_recorder_killed_in_a_lockstep_run(tmp_path: Path) -> None:
    (r,) = _run(tmp_path, "recorder-kill-lockstep")
    assert r.passed, _explain(r)
    assert "recorder process" in r.event and r.log_reads
    assert r.safe_ms is not None and r.safe_ms < 10_000


@pytest.mark.slow
def test_sigint_during_a_realtime_run_stops_the_motors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The stop is measured on the logged CAN frames; here only a generous bound (a loaded
    # 2-core machine), the campaign itself judges against 2 IMU periods.
    monkeypatch.setattr(campaign_proc, "IMU_PERIODS_TO_STOP", 400)
    (r,) = _run(tmp_path, "sigint")
    assert r.passed, _explain(r)
    assert "SIGINT received" in r.event and r.observed.startswith("stopped")
    assert r.safe_ms is not None and r.safe_ms < 500 and r.log_reads


@pytest.mark.slow
def test_a_killed_recorder_and_a_full_disk_stop_a_realtime_run(tmp_path: Path) -> None:
    (kill,) = _run(tmp_path, "recorder-kill")
    (full,) = _run(tmp_path, "disk-full")
    for r in (kill, full):
        assert r.passed, _explain(r)
        assert r.log_reads and r.safe_ms is not None and r.safe_ms < 20_000
    assert "FAILSAFE" in kill.event and "killed by SIGKILL" in kill.event
    assert "disk" in full.event and full.event.startswith("transition ACTIVE->FAILSAFE")


@pytest.mark.slow
def test_bus_faults_in_one_realtime_run(tmp_path: Path) -> None:
    stopped = "; the run stopped "  # what bus_cases adds to each result of a run that stopped
    for attempt in (1, 2):
        results = {r.case: r for r in _run(tmp_path / f"try{attempt}", "bus")}
        assert len(results) == 4, list(results)
        failed = [r for r in results.values() if not r.passed]  # they share a run: all of them
        # One more run if the rig stopped itself after the first fault: here 6 of 108 real-time
        # runs did, before or after their fault, all within half an hour (an IMU 100-110 ms
        # stale, silent ESCs, the tilt limit: the machine starved the twin or the loop; in one
        # the loop went on answering commands while the twin sent nothing for 107 ms). Twice
        # is a failure, whatever the cause (docs/architecture.md, session 14).
        if not failed or attempt == 2 or not all(stopped in r.detail for r in failed):
            break
    assert not failed, f"run {attempt}:\n" + "\n\n".join(_explain(r) for r in failed)


def test_unknown_case_names_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown case"):
        campaign_proc.process_cases(RigConfig(), tmp_path, only="nonsense")


def test_logged_messages_helpers() -> None:
    ms = [LoggedMessage("loop", t, 0, {"missed_imu": t, "overruns": 0, "latency_max_us": 5.0})
          for t in (1, 2, 3)]  # fmt: skip
    view = campaign_proc.LogView(Path("x"), loop=ms)
    assert campaign_proc._loop_delta(view, 1, 3)["missed_imu"] == 2


def test_a_stop_before_the_first_fault_is_found_for_the_run_to_be_tried_again() -> None:
    """The shared bus run is tried again (StartFailed) when the rig stopped on its own before
    the first fault of its ACTIVE phase; a stop from then on is the cases' to judge."""

    def event(t: int, kind: str, mode: str, reason: str) -> LoggedMessage:
        return LoggedMessage("events", t, 0, {"kind": kind, "mode": mode, "reason": reason})

    view = campaign_proc.LogView(
        Path("x"),
        events=[
            event(10, "rejected", "DISARMED", "arm: needs explicit confirmation"),
            event(20, "transition", "ACTIVE", "active: controller drives the motors"),
            event(30, "transition", "FAILSAFE", "failsafe: IMU silent or stale for 106.1 ms"),
            event(40, "transition", "ESTOP", "estop: operator"),
        ],
    )

    def stop(before: float) -> str | None:
        m = campaign_proc._first_stop(view, before_ns=before)
        return None if m is None else str(m.data["reason"])

    failsafe = "failsafe: IMU silent or stale for 106.1 ms"
    assert stop(25) is None  # rejections and ACTIVE are no stop
    assert stop(30) is None  # the fault went out first
    assert stop(31) == failsafe and stop(math.inf) == failsafe
    assert campaign_proc._first_stop(view) is view.events[2]
    view.events.reverse()  # not in time order: still the first stop
    assert stop(50) == failsafe
    view.events = view.events[:1]
    assert stop(50) == "estop: operator"
