"""The real-time runner: IMU-driven ticks, IMU watchdog, signals, errors, commands."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from fakes import DirectImu, NoProbes, QueueImu, RecordingEscs

from control.estimator import WindEstimate, WindEstimator
from drivers.base import MonotonicClock, ProbeArray
from drivers.samples import ProbeSample
from rig.config import RigConfig
from rig.dryrun import probe_models
from rig.live import LiveRunner
from rig.messages import EventMsg, ProbeMsg, WindMsg
from rig.runtime import Loop
from rig.supervisor import Mode, Preflight, PreflightCheck, Supervisor


def make(
    pre_ok: bool = True, imu_timeout_s: float = 0.005, direct: bool = False
) -> tuple[Loop, QueueImu, RecordingEscs]:
    """``direct``: an IMU that ticks the loop from its own callback (``on_sample``), as the
    VN-100 driver does; else the loop awaits ``read()``."""
    cfg = RigConfig()
    cfg = replace(cfg, supervisor=replace(cfg.supervisor, imu_timeout_s=imu_timeout_s))
    clock = MonotonicClock()
    imu = DirectImu(clock) if direct else QueueImu(clock)
    probes, escs = NoProbes(clock), RecordingEscs(clock)
    loop: Loop | None = None
    sup = Supervisor(cfg.supervisor, on_event=lambda e: loop.on_event(e) if loop else None)
    pf = Preflight((PreflightCheck("test", pre_ok, "ok" if pre_ok else "no"),))
    loop = Loop(
        cfg, imu, probes, escs, clock=clock, sink=None, supervisor=sup, preflight=lambda: pf
    )
    for dev in (imu, probes, escs):
        dev._open = True  # these fakes need no I/O to open
    return loop, imu, escs


# The runner's tests run with an IMU that is awaited (read) and one that ticks the loop from
# its own callback (on_sample), as the VN-100 driver does.
BOTH_WAYS = pytest.mark.parametrize("direct", [False, True], ids=["read", "on_sample"])


async def _feed(imu: QueueImu, n: int, period_s: float = 1 / 800) -> None:
    for _ in range(n):
        imu.push()
        await asyncio.sleep(period_s)


@BOTH_WAYS
async def test_commands_arm_activate_and_the_motors_follow(direct: bool) -> None:
    # A loaded machine must not trip the IMU first.
    loop, imu, escs = make(imu_timeout_s=1.0, direct=direct)
    runner = LiveRunner(loop)
    run = asyncio.create_task(runner.run(max_duration_s=5.0))
    await _feed(imu, 5)
    assert not runner.handle_local("arm", b"{}").accepted  # no confirmation
    assert runner.handle_local("arm", b'{"confirm": true}').accepted
    assert runner.handle_local("activate", b"{}").accepted
    await _feed(imu, 20)
    assert loop.supervisor.mode is Mode.ACTIVE
    assert escs.sent[-1] != (0.0, 0.0, 0.0, 0.0)  # the controller drives the motors
    runner.request_stop("test")
    res = await run
    assert res.reason == "test"
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)  # stopped on the way out


async def test_each_go_of_a_session_has_its_own_figures(tmp_path: Path) -> None:
    # Two gos with an idle gap between them: two sets of figures, the second counted from its
    # own first controlled tick, the same as the report's runs of the session's log; and the
    # table `rig run` prints at the end has a row for each.
    from rig.cli import format_gos
    from rig.dryrun import open_sink
    from rig.report import load_runs, summarize

    loop, imu, _escs = make(imu_timeout_s=1.0)
    log = tmp_path / "two-gos.mcap"
    sink = open_sink(loop.cfg, log, "run", block=True, inline=True)
    assert sink is not None
    loop.sink = sink
    runner = LiveRunner(loop)
    run = asyncio.create_task(runner.run(max_duration_s=5.0))
    await _feed(imu, 5)
    assert runner.handle_local("arm", b'{"confirm": true}').accepted
    ticks_before = loop.summary.ticks
    for _go in range(2):
        assert runner.handle_local("activate", b"{}").accepted
        await _feed(imu, 30)
        assert runner.handle_local("idle", b"{}").accepted
        await _feed(imu, 10)
    runner.request_stop("test")
    res = await run
    sink.close()
    assert ticks_before == 0
    assert len(loop.gos) == 2 and loop.summary is loop.gos[1]
    first, second = res.gos
    assert first is loop.gos[0] and second is loop.gos[1]
    assert first.ticks > 0 and second.ticks > 0
    assert first.ticks + second.ticks < loop.stats.ticks  # the idle ticks count in neither
    # the second go starts after the first's last tick and the idle gap
    assert second.t_first_s > first.t_first_s + first.ticks * loop.dt
    for g in res.gos:
        assert 0.0 <= g.settle_time_s() <= g.ticks * loop.dt or g.settle_time_s() == float("inf")
    table = format_gos(res.gos, loop.dt).splitlines()
    assert len(table) == 3 and table[1].split()[0] == "1" and table[2].split()[0] == "2"
    assert float(table[2].split()[1]) == pytest.approx(second.t_first_s, abs=1e-3)
    runs = load_runs(log)
    assert [r.name for r in runs] == ["two-gos #1", "two-gos #2"]
    for g, r in zip(res.gos, runs, strict=True):
        row = summarize(r)
        assert row["ticks"] == g.ticks
        assert row["peak_error_deg"] == g.peak_error_deg
        assert row["steady_error_deg"] == pytest.approx(g.steady_error_deg(), rel=1e-12)
        assert r.t0_s == g.t_first_s


def test_rig_run_ends_with_a_row_per_go_and_the_log(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # What `rig run` prints when the session ends (the stand itself replaced by its result).
    import rig.session
    from rig.cli import main
    from rig.live import LiveResult
    from rig.summary import SummaryTracker

    gos = []
    for start, err in ((2.0, 3.0), (9.5, 1.5)):
        g = SummaryTracker()
        for k in range(400):
            g.add(start + k / 800, err if k < 40 else 0.01)
        gos.append(g)
    monkeypatch.setattr(
        rig.session,
        "run_hardware",
        lambda cfg, log: LiveResult(1, 1.0, "quit", "DISARMED", None, tuple(gos)),
    )
    log = tmp_path / "session.mcap"
    assert main(["run", "--log", str(log)]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in out if line.split() and line.split()[0] in ("1", "2")]
    assert [r[:3] for r in rows] == [["1", "2.000", "0.500"], ["2", "9.500", "0.500"]]
    assert [r[3] for r in rows] == ["3.000", "1.500"]  # peak error
    assert [r[5] for r in rows] == ["0.050", "0.050"]  # settle, from each go's own start
    assert out[-1].startswith(f"log: {log}")


class _OrderedProbes(ProbeArray):
    """Four probes: every poll hands out a new sample of probe 0 and is noted in ``order``."""

    driver_name = "test-ordered"

    def __init__(self, clock: MonotonicClock, order: list[str]) -> None:
        super().__init__("probes", clock, 4)
        self.order = order
        self.polls = 0

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    def _poll_internal(self) -> list[ProbeSample]:
        self.order.append("poll")
        self.polls += 1
        return [ProbeSample(self.clock.now_ns(), self.polls, 0, 1.0, 293.15)]


class _OrderedEscs(RecordingEscs):
    def __init__(self, clock: MonotonicClock, order: list[str]) -> None:
        super().__init__(clock)
        self.order = order

    def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None:
        self.order.append("command")
        super()._command_internal(thrust_N)


def _ordered(direct: bool) -> tuple[Loop, QueueImu, list[str]]:
    order: list[str] = []
    clock = MonotonicClock()
    imu = DirectImu(clock) if direct else QueueImu(clock)
    probes, escs = _OrderedProbes(clock, order), _OrderedEscs(clock, order)
    # A patient IMU watchdog: a starved machine (add loop 4 s here) let 20 ms pass between
    # two fed samples, and the stop it commanded broke the order these tests look at.
    cfg = RigConfig()
    cfg = replace(cfg, supervisor=replace(cfg.supervisor, imu_timeout_s=1.0))
    loop = Loop(cfg, imu, probes, escs, clock=clock, sink=None)
    for dev in (imu, probes, escs):
        dev._open = True
    return loop, imu, order


async def _run_fed(loop: Loop, imu: QueueImu, n: int) -> LiveRunner:
    """A real-time run of ``loop`` fed ``n`` IMU samples, then stopped."""
    runner = LiveRunner(loop)
    run = asyncio.create_task(runner.run(max_duration_s=5.0))
    await _feed(imu, n)
    runner.request_stop("test")
    await run
    return runner


async def _started_active(
    loop: Loop, imu: QueueImu, runner: LiveRunner | None = None
) -> tuple[LiveRunner, asyncio.Task[Any]]:
    """A real-time run of ``loop`` (by ``runner``, or a new one) fed five samples, then armed
    and made ACTIVE; the caller feeds it on and stops it."""
    runner = runner or LiveRunner(loop)
    run = asyncio.create_task(runner.run(max_duration_s=5.0))
    await _feed(imu, 5)
    runner.handle_local("arm", b'{"confirm": true}')
    runner.handle_local("activate", b"{}")
    return runner, run


def test_in_lockstep_the_probes_are_polled_before_the_command() -> None:
    loop, imu, order = _ordered(direct=False)
    imu.push()
    loop.process(imu.q.get_nowait())
    assert order == ["poll", "command"]
    assert loop._probe_seen == {0: 1}  # the tick's own sample


@BOTH_WAYS
async def test_in_real_time_the_probes_are_received_after_the_command(direct: bool) -> None:
    """Nothing is polled between an IMU sample and its command (a burst of probe frames
    decoded there made the latency tail): a sample that comes during a tick reaches the
    next one."""
    loop, imu, order = _ordered(direct)
    ticks = (await _run_fed(loop, imu, 6)).ticks
    assert ticks >= 2 and order.count("poll") == ticks
    assert all(order[i - 1] == "command" for i, x in enumerate(order) if x == "poll")
    assert loop._probe_seen == {0: ticks}  # the last one noted after the last command
    assert loop.poll_probes_in_tick  # as it was, after the run


class _SpyEstimator(WindEstimator):
    """A wind estimator that notes in ``order`` each prediction of the wind (``wind_at``) and
    how many samples each update fuses; ``fail`` breaks the updates that fuse samples,
    ``fail_empty`` those that fuse none."""

    def __init__(self, order: list[str], fail: bool = False, fail_empty: bool = False) -> None:
        super().__init__(probe_models(RigConfig()), RigConfig().estimator)
        self.order = order
        self.fail = fail
        self.fail_empty = fail_empty

    def wind_at(self, *args: Any, **kw: Any) -> Any:
        self.order.append("predict")
        return super().wind_at(*args, **kw)

    def update(self, t_s: float, samples: Any = (), *args: Any, **kw: Any) -> WindEstimate:
        self.order.append(f"fuse {len(samples)}")
        if self.fail if samples else self.fail_empty:
            raise ArithmeticError("a test's broken filter")
        return super().update(t_s, samples, *args, **kw)


class _Sink:
    def __init__(self) -> None:
        self.got: list[tuple[str, Any]] = []
        self.dropped = 0

    def put(self, topic: str, msg: Any, t_ns: int) -> None:
        self.got.append((topic, msg))

    def flush(self) -> None:
        pass


@BOTH_WAYS
async def test_in_real_time_each_probe_sample_is_fused_once_outside_the_tick(
    direct: bool,
) -> None:
    """The tick between an IMU sample and its command only predicts the wind (its mean: no
    sample is fused there, and the covariance's prediction waits for the command); each
    sample is fused once, as it is received, and logged with the next tick, whose wind message
    counts it. The last tick's sample, which no tick follows, is logged when the run ends."""
    loop, imu, order = _ordered(direct)
    loop.wind = _SpyEstimator(order)
    loop.sink = sink = _Sink()
    ticks = (await _run_fed(loop, imu, 6)).ticks
    assert ticks >= 2
    # Each tick: the wind predicted, the command, the predict-only update, the poll and the
    # fusion of its sample; then the stop on the way out.
    n = 5 * ticks
    assert order[:n] == ["predict", "command", "fuse 0", "poll", "fuse 1"] * ticks
    assert set(order[n:]) == {"command"}
    probes = [m for t, m in sink.got if t == ProbeMsg.TOPIC]
    winds = [m for t, m in sink.got if t == WindMsg.TOPIC]
    # Each once: by the next tick, and the last one at the end of the run, after everything
    # the last tick logged.
    assert [p.seq for p in probes] == list(range(1, ticks + 1))
    assert sink.got.index((ProbeMsg.TOPIC, probes[-1])) > sink.got.index((WindMsg.TOPIC, winds[-1]))
    assert [w.n_used + w.n_rejected for w in winds] == [0] + [1] * (ticks - 1)


@BOTH_WAYS
async def test_an_estimator_error_between_ticks_stops_the_motors(direct: bool) -> None:
    loop, imu, order = _ordered(direct)
    loop.wind = _SpyEstimator(order, fail=True)
    loop.sink = sink = _Sink()
    await _run_fed(loop, imu, 3)
    assert loop.supervisor.mode is Mode.FAILSAFE
    ev = next(e for e in loop.supervisor.events if e.mode == "FAILSAFE")
    assert ev.reason.endswith("wind estimator error: ArithmeticError: a test's broken filter")
    assert any(t == EventMsg.TOPIC and m.reason == ev.reason for t, m in sink.got)  # logged


@BOTH_WAYS
async def test_an_estimator_error_after_the_command_stops_the_motors(direct: bool) -> None:
    """The tick's own update comes after its command: an error there fails safe as one in
    the tick would, and the next command is a stop."""
    loop, imu, escs = make(imu_timeout_s=1.0, direct=direct)
    loop.sink = sink = _Sink()
    runner, run = await _started_active(loop, imu)
    await _feed(imu, 3)
    assert loop.supervisor.mode is Mode.ACTIVE and escs.sent[-1] != (0.0, 0.0, 0.0, 0.0)
    spy = _SpyEstimator([], fail_empty=True)
    spy.reset(loop.wind.wind_B_m_s if loop.wind is not None else (0.0, 0.0, 0.0))
    loop.wind = spy
    await _feed(imu, 2)
    assert loop.supervisor.mode is Mode.FAILSAFE
    ev = next(e for e in loop.supervisor.events if e.mode == "FAILSAFE")
    assert ev.reason.endswith("wind estimator error: ArithmeticError: a test's broken filter")
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)
    assert any(t == EventMsg.TOPIC and m.reason == ev.reason for t, m in sink.got)  # logged
    assert not run.done()
    runner.request_stop("test")
    await run


@BOTH_WAYS
async def test_imu_silence_stops_the_motors_within_the_timeout(direct: bool) -> None:
    loop, imu, escs = make(direct=direct)
    runner, run = await _started_active(loop, imu)
    await _feed(imu, 10)
    assert loop.supervisor.mode is Mode.ACTIVE  # no false alarm while the samples flow
    n_before = len(escs.sent)
    t0 = loop.clock.now_ns()
    await asyncio.sleep(0.05)  # the IMU goes silent
    assert loop.supervisor.mode is Mode.FAILSAFE
    stops = escs.sent[n_before:]
    assert stops and all(s == (0.0, 0.0, 0.0, 0.0) for s in stops)
    ev = next(e for e in loop.supervisor.events if e.mode == "FAILSAFE")
    assert "IMU silent" in ev.reason
    # The failsafe came within the timeout plus scheduling slack, measured on the event time.
    assert (ev.t_s - loop.t_s(t0)) < loop.supervisor.limits.imu_timeout_s + 0.02
    # The IMU coming back does not re-enable the motors (latched).
    await _feed(imu, 10)
    assert loop.supervisor.mode is Mode.FAILSAFE and escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)
    runner.request_stop("test")
    await run


@BOTH_WAYS
async def test_sigterm_estops_and_ends_the_run(direct: bool) -> None:
    loop, imu, escs = make(direct=direct)
    _, run = await _started_active(loop, imu)
    await _feed(imu, 5)
    os.kill(os.getpid(), signal.SIGTERM)
    res = await asyncio.wait_for(run, 2.0)
    assert res.reason == "SIGTERM" and res.final_mode == "ESTOP"
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)


@BOTH_WAYS
async def test_a_signal_while_the_run_ends_is_logged(direct: bool) -> None:
    # The run is already ending (a dry run's operator asked it to stop after a FAILSAFE) when
    # SIGINT arrives: asyncio queues its handler behind the runner, and the e-stop it makes is
    # still an event in the log, as every transition is.
    loop, imu, escs = make(imu_timeout_s=1.0, direct=direct)
    loop.sink = sink = _Sink()
    runner = LiveRunner(loop)
    ticks = 0

    def end_with_a_signal(r: LiveRunner) -> None:
        nonlocal ticks
        ticks += 1
        if ticks == 10:
            r.loop.supervisor.failsafe(r._now_s(), "a test's failsafe")
            r.request_stop("failsafe")
            os.kill(os.getpid(), signal.SIGINT)  # pending: its handler has not run yet

    runner.on_tick = end_with_a_signal
    runner, run = await _started_active(loop, imu, runner)
    await _feed(imu, 10)
    res = await asyncio.wait_for(run, 2.0)
    assert res.reason == "failsafe" and res.final_mode == "ESTOP"
    logged = [(m.mode, m.reason) for t, m in sink.got if t == EventMsg.TOPIC]
    assert ("FAILSAFE", "failsafe: a test's failsafe") in logged, logged
    assert ("ESTOP", "e-stop: SIGINT received") in logged, logged
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)


@BOTH_WAYS
async def test_a_controller_error_failsafes_on_that_tick_and_the_loop_goes_on(direct: bool) -> None:
    # A loaded machine must not trip the IMU first.
    loop, imu, escs = make(imu_timeout_s=1.0, direct=direct)
    runner, run = await _started_active(loop, imu)
    await _feed(imu, 3)
    assert escs.sent[-1] != (0.0, 0.0, 0.0, 0.0)

    loop.feedforward = None
    loop.model = None  # type: ignore[assignment]  # the next tick fails inside control_step
    await _feed(imu, 2)
    assert loop.supervisor.mode is Mode.FAILSAFE
    assert "controller error: AttributeError" in loop.supervisor.events[-1].reason
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)
    assert not run.done()  # the rig stays up to show the operator why
    runner.request_stop("test")
    await run


@BOTH_WAYS
async def test_an_error_in_the_loop_stops_the_motors_and_is_raised(direct: bool) -> None:
    loop, imu, escs = make(direct=direct)
    _, run = await _started_active(loop, imu)

    loop.summary = None  # type: ignore[assignment]  # the next tick fails after the command
    await _feed(imu, 2)
    with pytest.raises(AttributeError):
        await asyncio.wait_for(run, 2.0)
    assert loop.supervisor.mode is Mode.FAILSAFE
    assert "unhandled error" in loop.supervisor.events[-1].reason
    assert escs.sent[-1] == (0.0, 0.0, 0.0, 0.0)


def test_command_rejections_name_the_problem() -> None:
    loop, _, _ = make(pre_ok=False)
    cases = {
        ("arm", b'{"confirm": true}'): "preflight failed: test: no",
        ("activate", b"{}"): "only from ARMED",
        ("gains", b'{"k_R": "x"}'): "Expected `float | null`",
        ("saturation", b'{"mode": "none"}'): "needs ideal simulated actuators",
        ("fault", b'{"device": "imu", "kind": "drop"}'): "only available in dry runs",
        ("nudge", b'{"roll_deg": 30}'): "within",
        ("launch", b"{}"): "unknown command",
    }
    for (name, payload), needle in cases.items():
        rep = loop.handle_command(name, payload, 0.0)
        assert not rep.accepted and needle in rep.reason, (name, rep.reason)
    assert loop.supervisor.mode is Mode.DISARMED
    rejected = [e for e in loop.supervisor.events if e.kind == "rejected"]
    assert len(rejected) == len(cases)  # each refusal is an event, once


def test_runtime_switches_apply() -> None:
    loop, _, _ = make()
    assert loop.handle_command(
        "flow_sensing", json.dumps({"enabled": False}).encode(), 0.0
    ).accepted
    assert loop.params.flow_sensing is False
    assert loop.handle_command("saturation", b'{"mode": "prioritized"}', 0.0).accepted
    assert loop.params.saturation == "prioritized"
    assert loop.handle_command("gains", b'{"k_R": 200, "k_Omega": 30}', 0.0).accepted
    assert (loop.params.k_R, loop.params.k_Omega) == (200.0, 30.0)
    assert loop.handle_command("nudge", b'{"roll_deg": 5}', 0.0).accepted
    assert loop.setpoint.R_d[2, 1] == pytest.approx(0.0871557, rel=1e-5)  # sin(5 deg)
    assert loop.handle_command("estop", b'{"source": "test"}', 0.0).accepted
    assert loop.supervisor.mode is Mode.ESTOP
