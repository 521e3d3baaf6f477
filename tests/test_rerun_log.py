"""The compiled re-run's new log (rig/rerun_log.py) against the Python re-run's: the same
messages (topic, sequence, log and publish time, payload bytes), the same statistics and the
same chunks, on logs that go through every branch (gusts, a setpoint off level, probe
drop-outs with their events, ESC faults, calibrations, commands mid-run) under other
configurations."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("numba")

from rough import ROUGH, variant_config
from rtconfig import patient_rig_toml, realtime_dry_run
from test_rerun_compiled import VARIANTS, commanded  # noqa: F401  # commanded: the fixture

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import LogError
from rig.replay import rerun
from rig.scenario import scenario_from_dict


@pytest.fixture(scope="module")
def rough(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # A probe calibration before the run and one mid-run: logged CalibrationMsg between ticks.
    spec = {**ROUGH, "duration_s": 1.7}
    sc = scenario_from_dict(spec, RigConfig())
    log = tmp_path_factory.mktemp("rerunlog") / "rough.mcap"
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc))
    return log


def _contents(path: Path) -> tuple[list[tuple[Any, ...]], Any, list[tuple[int, int, int]]]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        reader = make_reader(fh)
        msgs = [
            (c.topic, m.sequence, m.log_time, m.publish_time, m.data)
            for _s, c, m in reader.iter_messages(log_time_order=False)
        ]
        summary = reader.get_summary()
        assert summary is not None
        chunks = [
            (ci.chunk_start_offset, ci.chunk_length, ci.uncompressed_size)
            for ci in summary.chunk_indexes
        ]
        return msgs, summary.statistics, chunks


def _same_log(a: Path, b: Path) -> list[tuple[Any, ...]]:
    ma, sa, ca = _contents(a)
    mb, sb, cb = _contents(b)
    assert len(ma) == len(mb)
    for x, y in zip(ma, mb, strict=True):
        assert x == y
    assert sa == sb
    assert ca == cb
    assert a.stat().st_size == b.stat().st_size  # only the creation time differs
    return ma


@pytest.mark.parametrize("variant", sorted(VARIANTS))
async def test_new_log_equals_the_python_reruns(rough: Path, tmp_path: Path, variant: str) -> None:
    config = None if variant == "logged" else variant_config(tmp_path, variant, *VARIANTS[variant])
    ref = await rerun(rough, tmp_path / "ref.mcap", config=config, compiled=False)
    got = await rerun(rough, tmp_path / "new.mcap", config=config)
    assert (ref.engine, got.engine) == ("python", "compiled")
    assert got.log == str(tmp_path / "new.mcap")
    assert (got.ticks, got.identical, got.max_abs_thrust_diff_N, got.rms_thrust_diff_N) == (
        ref.ticks,
        ref.identical,
        ref.max_abs_thrust_diff_N,
        ref.rms_thrust_diff_N,
    )
    msgs = _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")
    topics = {m[0] for m in msgs}
    assert {"imu", "state", "/tf", "control", "probes", "esc", "wind", "loop"} <= topics
    if variant == "logged":
        # The probe drop-outs' events are in the log (from the probe watch).
        events = [m[4] for m in msgs if m[0] == "events"]
        assert any(b"silent" in e for e in events) and any(b"back" in e for e in events)


@pytest.mark.parametrize("rate", ["0.0", "333.0"])
async def test_other_tf_rates(rough: Path, tmp_path: Path, rate: str) -> None:
    """log.tf_rate_hz: none, or a span that is not a whole number of ticks; the new log's
    /tf are the Python re-run's."""
    config = variant_config(tmp_path, "tf", ("tf_rate_hz = 100.0", f"tf_rate_hz = {rate}"))
    await rerun(rough, tmp_path / "ref.mcap", config=config, compiled=False)
    got = await rerun(rough, tmp_path / "new.mcap", config=config)
    assert got.engine == "compiled"
    msgs = _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")
    n_tf = sum(m[0] == "/tf" for m in msgs)
    n_state = sum(m[0] == "state" for m in msgs)
    if rate == "0.0":
        assert n_tf == 0
    else:  # about one state in 2.4 (800 Hz over 333 Hz)
        assert n_state / 3 < n_tf < n_state / 2


async def test_a_cdr_log_re_runs_into_a_new_log_without_a_fork(
    rough: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The new log is built in this process: a fork of it costs more than the work it would
    take over (rig.rerun_log._block)."""
    import os

    def no_fork() -> int:
        raise AssertionError("forked")

    monkeypatch.setattr(os, "fork", no_fork)
    got = await rerun(rough, tmp_path / "new.mcap")
    assert got.engine == "compiled" and got.log == str(tmp_path / "new.mcap")


async def test_commands_mid_run_and_calibration(commanded: Path, tmp_path: Path) -> None:  # noqa: F811
    ref = await rerun(commanded, tmp_path / "ref.mcap", compiled=False)
    got = await rerun(commanded, tmp_path / "new.mcap")
    assert got.engine == "compiled" and got.identical and ref.identical
    msgs = _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")
    assert any(m[0] == "calibration" for m in msgs)


def _encoding(log: Path) -> str:
    """The payload encoding of the high-rate topics of ``log`` (its log.encoding)."""
    from rig.replay import logged_config

    return logged_config(log).log.encoding


def _decoded(topic: str, data: bytes) -> Any:
    """A payload of ``topic`` as JSON values, whether it is JSON or CDR."""
    import json

    from rig.cdr import LAYOUTS
    from rig.messages import MESSAGE_TYPES

    if data[:1] == b"{":
        return json.loads(data)
    cls = next(c for c in MESSAGE_TYPES if topic == c.TOPIC)
    return LAYOUTS[cls].json_like(data)


def _with_gyro_bias(src: Path, dst: Path, bias: list[float]) -> None:
    """A copy of ``src`` (written by the recorder) whose calibrations carry ``bias``."""
    import json

    from mcap.reader import make_reader

    from rig.messages import MESSAGE_TYPES
    from rig.recorder import TF_TOPIC, Recorder

    classes = {cls.TOPIC: cls for cls in MESSAGE_TYPES}
    with src.open("rb") as fi:
        reader = make_reader(fi)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        rec = Recorder(dst, chunk_size=65536, metadata=meta, encoding=_encoding(src))
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            if channel.topic == "calibration":
                d = json.loads(data)
                d["gyro_bias_rad_s"] = bias
                data = json.dumps(d, separators=(",", ":")).encode()
            if channel.topic == TF_TOPIC:
                rec.write_transform(data, msg.log_time)
            else:
                rec.write_encoded(channel.topic, classes[channel.topic], data, msg.log_time)
        rec.close()


async def test_a_logged_gyro_bias(rough: Path, tmp_path: Path) -> None:
    """Calibrations with a gyro bias: the rate the controller used (the logged rate less the
    bias) is what the state messages carry, in both re-runs."""
    biased = tmp_path / "biased.mcap"
    _with_gyro_bias(rough, biased, [0.002, -0.001, 0.0005])
    ref = await rerun(biased, tmp_path / "ref.mcap", compiled=False)
    got = await rerun(biased, tmp_path / "new.mcap")
    assert got.engine == "compiled"
    assert ref.max_abs_thrust_diff_N == got.max_abs_thrust_diff_N > 0.0  # the bias matters
    _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")


def _with_probes_at_the_end(src: Path, dst: Path, *, before_the_last_wind: bool) -> None:
    """A copy of ``src`` with a sample of each probe after the last tick's messages (as a
    real-time run logs those it received after its last tick), or in the last tick, before
    its wind estimate (as that tick would have logged them)."""

    from mcap.reader import make_reader

    from rig.messages import MESSAGE_TYPES, ProbeMsg
    from rig.recorder import TF_TOPIC, Recorder

    classes = {cls.TOPIC: cls for cls in MESSAGE_TYPES}
    with src.open("rb") as fi:
        reader = make_reader(fi)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [(c.topic, m.data, m.log_time) for _s, c, m in reader.iter_messages()]
    last_wind = max(i for i, (topic, _d, _t) in enumerate(msgs) if topic == "wind")
    last_probe = {}
    for topic, data, _t in msgs:
        if topic == "probes":
            d = _decoded(topic, data)
            last_probe[d["probe"]] = d
    t_end = msgs[-1][2]
    rec = Recorder(dst, chunk_size=65536, metadata=meta, encoding=_encoding(src))
    extra = []
    for d in last_probe.values():  # a strong gust on every probe, with new sequence numbers
        d = d | {"seq": d["seq"] + 1, "t_s": d["t_s"] + 1e-4, "differential_pressure_Pa": 40.0}
        extra.append(("probes", rec.encode(ProbeMsg(**d)), t_end))
    at = last_wind if before_the_last_wind else len(msgs)
    for topic, data, t in [*msgs[:at], *extra, *msgs[at:]]:
        if topic == TF_TOPIC:
            rec.write_transform(data, t)
        else:
            rec.write_encoded(topic, classes[topic], data, t)
    rec.close()
    assert sum(topic == ProbeMsg.TOPIC for topic, _d, _t in extra) == len(last_probe) > 0


async def test_probe_samples_after_the_last_tick_are_no_ticks(rough: Path, tmp_path: Path) -> None:
    """The samples a real-time run logs after its last tick (rig.runtime.Loop.flush_probes)
    were fused after its last command: both re-runs leave them out, and give the result and
    the new log of the log without them. The same samples logged by the last tick are taken
    (the re-runs log them again)."""
    from rig.logio import iter_messages

    def n_probes(path: Path) -> int:
        return sum(1 for _ in iter_messages(path, ["probes"]))

    late, inside = tmp_path / "late.mcap", tmp_path / "inside.mcap"
    _with_probes_at_the_end(rough, late, before_the_last_wind=False)
    _with_probes_at_the_end(rough, inside, before_the_last_wind=True)
    base = await rerun(rough, tmp_path / "base.mcap")
    n_base, added = n_probes(tmp_path / "base.mcap"), n_probes(late) - n_probes(rough)
    assert added > 0
    for path in (late, inside):
        ref = await rerun(path, tmp_path / "ref.mcap", compiled=False)
        got = await rerun(path, tmp_path / "new.mcap")
        assert (ref.engine, got.engine) == ("python", "compiled")
        assert (got.ticks, got.max_abs_thrust_diff_N) == (ref.ticks, ref.max_abs_thrust_diff_N)
        _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")
        if path is late:
            assert got.as_dict() | {"log": "", "config": "", "wall_s": 0, "realtime_factor": 0} == (
                base.as_dict() | {"log": "", "config": "", "wall_s": 0, "realtime_factor": 0}
            )
            _same_log(tmp_path / "base.mcap", tmp_path / "new.mcap")
            fast = await rerun(path, None)  # the kernel without a new log
            assert fast.engine == "compiled"
            assert (fast.identical, fast.max_abs_thrust_diff_N, fast.rms_thrust_diff_N) == (
                base.identical,
                base.max_abs_thrust_diff_N,
                base.rms_thrust_diff_N,
            )
        else:
            assert n_probes(tmp_path / "new.mcap") == n_base + added


async def test_unwritable_log_is_a_clear_error(rough: Path, tmp_path: Path) -> None:
    target = tmp_path / "dir.mcap"
    target.mkdir()
    with pytest.raises((LogError, OSError)) as err:
        await rerun(rough, target)
    assert "dir.mcap" in str(err.value)


@pytest.mark.parametrize("block", [97, 800])
async def test_the_log_built_in_blocks_is_the_same(
    rough: Path, tmp_path: Path, block: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Blocks of ticks (odd sizes: boundaries inside probe drop-outs, statistics windows and
    chunks) write the file a whole-log build writes."""
    import rig.rerun_log as rl

    whole = await rerun(rough, tmp_path / "whole.mcap")
    monkeypatch.setattr(rl, "BLOCK_TICKS", block)
    blocks = await rerun(rough, tmp_path / "blocks.mcap")
    assert whole.engine == blocks.engine == "compiled" and whole.ticks > 10 * block // 8
    _same_log(tmp_path / "whole.mcap", tmp_path / "blocks.mcap")


@pytest.fixture(scope="module")
def realtime_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real-time dry run's log: host-clock periods (uneven), latencies, missed samples."""
    tmp = tmp_path_factory.mktemp("rt")
    # The test is of the re-run, not of the IMU watchdog; and a run that a starved machine
    # ended early leaves too short a log to test it on: two more tries, then the test fails
    # with the run's own error.
    p, log = realtime_dry_run(patient_rig_toml(), tmp, 2.5, tries=3)
    if not log.exists():
        pytest.fail(f"the real-time dry run wrote no log: {p.stderr.strip()[-300:]}")
    if p.returncode != 0:
        pytest.fail(f"the real-time dry run ended early, twice: {p.stderr.strip()[-300:]}")
    return log


@pytest.mark.parametrize(("block", "sums"), [(None, "int64"), (97, "int64"), (None, "Python")])
async def test_a_realtime_log(
    realtime_log: Path,
    tmp_path: Path,
    block: int | None,
    sums: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A real-time log's new log is the Python re-run's: built whole, in blocks, and with the
    statistics' window sums in Python ints (as after a gap of over 0.1 s), not int64."""
    import rig.rerun_log as rl

    if block is not None:
        monkeypatch.setattr(rl, "BLOCK_TICKS", block)
    if sums == "Python":
        monkeypatch.setattr(rl, "INT64_SUMS_BELOW", 0)
    ref = await rerun(realtime_log, tmp_path / "ref.mcap", compiled=False)
    got = await rerun(realtime_log, tmp_path / "new.mcap")
    assert (ref.engine, got.engine) == ("python", "compiled") and got.ticks > 1000
    msgs = _same_log(tmp_path / "ref.mcap", tmp_path / "new.mcap")
    periods = {_decoded("loop", m[4])["period_jitter_ms"] for m in msgs if m[0] == "loop"}
    assert len(periods) > 1  # uneven periods: the statistics windows are tested
