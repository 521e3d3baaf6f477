"""The two sinks of a run record the same log: the I/O process (which takes most of a tick's
messages as their fields, ``ProcessSink.put_values``) and the inline sink (which takes the
messages themselves)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.iosink import ProcessSink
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
