"""The two sinks of a run record the same log: the I/O process (which takes most of a tick's
messages as their fields, ``ProcessSink.put_values``) and the inline sink (which takes the
messages themselves)."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.iosink import PIPE_BYTES, ProcessSink, SinkError
from rig.messages import ImuMsg, ProbeMsg


def _messages(path: Path) -> list[tuple[Any, ...]]:
    with path.open("rb") as fh:
        return [
            (c.topic, m.sequence, m.log_time, m.publish_time, m.data)
            for _s, c, m in make_reader(fh).iter_messages(log_time_order=False)
        ]


async def test_the_io_process_and_the_inline_sink_record_the_same_messages(
    tmp_path: Path,
) -> None:
    cfg = RigConfig()
    await run_lockstep(cfg, 0.5, tmp_path / "process.mcap")
    await run_lockstep(cfg, 0.5, tmp_path / "inline.mcap", inline_sink=True)
    a, b = _messages(tmp_path / "process.mcap"), _messages(tmp_path / "inline.mcap")
    assert a == b
    topics = {m[0] for m in a}
    assert {"imu", "state", "control", "probes", "esc", "wind", "/tf", "loop"} <= topics


def test_put_values_is_put_of_the_message(tmp_path: Path) -> None:
    """A message given as its fields is recorded as the message would be, on the same
    channel; the two ways mix on one topic."""
    logs = []
    imu = ImuMsg(0.5, 7, 123, (0.1, 0.2, 0.3, 0.9), (0.0, -1.5, 2.0), (9.81, 0.0, float("nan")))
    probe = ProbeMsg(0.5, 3, 2, "aft-left", -4.25, 291.5)
    for how in ("put", "values"):
        log = tmp_path / f"{how}.mcap"
        sink = ProcessSink(log, chunk_size=4096, metadata={}, attachments={}, block_when_full=True)
        for i, msg in enumerate((imu, probe, imu)):
            if how == "put" or i == 2:
                sink.put(type(msg).TOPIC, msg, 1000 + i)
            else:
                fields = tuple(getattr(msg, f.name) for f in dataclasses.fields(msg))
                sink.put_values(type(msg).TOPIC, type(msg), fields, 1000 + i)
        sink.flush()
        sink.close()
        logs.append(_messages(log))
    assert logs[0] == logs[1] and [m[0] for m in logs[0]] == ["imu", "probes", "imu"]


def _fill(sink: ProcessSink, n: int) -> None:
    imu = ImuMsg(0.5, 7, 123, (0.1, 0.2, 0.3, 0.9), (0.0, -1.5, 2.0), (9.81, 0.0, 0.5))
    for k in range(n):
        sink.put_values(ImuMsg.TOPIC, ImuMsg, (k * 1e-3, k, 123, *dataclasses.astuple(imu)[3:]), k)
        if k % 50 == 49:
            sink.flush()
    sink.flush()


def test_a_blocking_sink_goes_on_while_its_io_process_is_not_reading(tmp_path: Path) -> None:
    """Lockstep's sink never drops, but it does not wait on a full pipe either while what it
    holds is under BACKLOG_BYTES: a run goes on while its new I/O process still imports. The
    I/O process is stopped here, so it reads nothing until it is let go; then the log holds
    every message."""
    log = tmp_path / "held.mcap"
    sink = ProcessSink(log, chunk_size=65536, metadata={}, attachments={}, block_when_full=True)
    assert sink.pid is not None
    os.kill(sink.pid, signal.SIGSTOP)
    n = 40_000  # some 3 MB of batches, three times the pipe's megabyte
    filler = threading.Thread(target=_fill, args=(sink, n), daemon=True)
    try:
        filler.start()
        filler.join(30.0)
        assert not filler.is_alive(), "the sink waited on its stopped I/O process"
        assert len(sink._pending) > PIPE_BYTES  # held, not written
    finally:
        os.kill(sink.pid, signal.SIGCONT)
        filler.join(30.0)
    sink.close()
    got = _messages(log)
    assert [m[2] for m in got] == list(range(n))  # their log times


def test_a_far_behind_real_time_sink_drops_data_but_never_an_event(tmp_path: Path) -> None:
    """A real-time sink drops a tick's batch while its I/O process is more than PIPE_BYTES
    behind, but keeps the batch's events (every transition, an e-stop's too) for the next
    batch it sends, and sends what it kept when it closes: the log has every event, in the
    order they were put, and the data of the ticks that were not dropped."""
    from rig.messages import EventMsg

    log = tmp_path / "behind.mcap"
    sink = ProcessSink(log, chunk_size=65536, metadata={}, attachments={}, block_when_full=False)
    assert sink.pid is not None
    os.kill(sink.pid, signal.SIGSTOP)
    imu = ImuMsg(0.5, 7, 123, (0.1, 0.2, 0.3, 0.9), (0.0, -1.5, 2.0), (9.81, 0.0, 0.5))
    n, events = 40_000, []
    try:
        for k in range(n):
            sink.put_values(ImuMsg.TOPIC, ImuMsg, (k * 1e-3, k, *dataclasses.astuple(imu)[2:]), k)
            if k % 1000 == 999:
                ev = EventMsg(k * 1e-3, "ACTIVE", "ESTOP", "transition", f"e-stop {k}")
                sink.put(EventMsg.TOPIC, ev, k)
                events.append(ev.reason)
            if k % 50 == 49:
                sink.flush()
        assert sink.dropped > 0  # it did drop (the I/O process read nothing)
    finally:
        os.kill(sink.pid, signal.SIGCONT)
    sink.close()
    from rig.logio import iter_messages

    got = list(iter_messages(log, ["events", "imu"]))
    assert [m.data["reason"] for m in got if m.topic == "events"] == events
    kept = [m.data["seq"] for m in got if m.topic == "imu"]
    assert 0 < len(kept) < n and kept == sorted(kept)


def test_a_blocking_sink_whose_io_process_died_raises_rather_than_drops(tmp_path: Path) -> None:
    sink = ProcessSink(
        tmp_path / "dead.mcap", chunk_size=65536, metadata={}, attachments={}, block_when_full=True
    )
    assert sink.pid is not None
    os.kill(sink.pid, signal.SIGKILL)
    sink._proc.join(10)
    with pytest.raises(SinkError, match="recorder process"):
        _fill(sink, 20_000)
    with pytest.raises(SinkError):
        sink.close()


def test_an_inline_sink_reports_a_failed_write_as_the_io_process_does(tmp_path: Path) -> None:
    # A batch run's worker records inline: its failure must be the one-line SinkError the CLI
    # prints, not a bare OSError (rig paper printed a traceback for a log path that was a
    # directory).
    from rig.iosink import InlineSink

    where = tmp_path / "run.mcap"
    where.mkdir()
    with pytest.raises(SinkError, match=r"log write to disk failed: .*run\.mcap: .*\[EISDIR\]"):
        InlineSink.open(where)
    sink = InlineSink.open(tmp_path / "ok.mcap", chunk_size=512)
    sink.put(ImuMsg.TOPIC, ImuMsg(0.0, 7, 0, (0.0, 0.0, 0.0, 1.0), (0.0,) * 3, (0.0,) * 3), 1)
    sink.close()
    from rig.logio import iter_messages

    assert [m.data["seq"] for m in iter_messages(tmp_path / "ok.mcap", ["imu"])] == [7]
