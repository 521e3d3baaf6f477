"""`rig log info` and `rig log recover`: complete, damaged and SIGKILLed logs."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from rig.cdr import LAYOUTS
from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import LogError, is_complete, iter_messages, read_metadata
from rig.logtools import cmd_log_info, cmd_log_recover, log_info, recover
from rig.messages import StateMsg
from rig.recorder import FRAME_TRANSFORM_SCHEMA, TF_SCHEMA_NAME

WRITER = """
import sys, time
from pathlib import Path
from rig.messages import StateMsg
from rig.recorder import Recorder

rec = Recorder(Path(sys.argv[1]), chunk_size=2048, tf_rate_hz=800.0,  # a /tf for each state
               metadata={"flowrig": {"mode": "killed"}}, attachments={"rig.toml": b"[rig]"})
i = 0
while True:  # until SIGKILL
    i += 1
    rec.write("state", StateMsg(i * 1.25e-3, i, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0),
                                (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                0.0, 0.0, "ACTIVE"), i * 1_250_000)
    if i == 3000:
        print("ready", flush=True)
    if i % 50 == 0:
        time.sleep(0.001)
"""


async def test_info_of_a_dry_run_log_with_frame_transforms(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    s = await run_lockstep(RigConfig(), 0.3, log)
    info = log_info(log)
    assert info["complete"] and not info["truncated"] and info["lost_bytes"] == 0
    assert info["library"] == "flowrig" and {"flowrig", "config"} <= set(info["metadata"])
    ch = {c["topic"]: c for c in info["channels"]}
    warm = round(RigConfig().sim.warmup_s * 800)
    for topic in ("state", "imu", "control"):
        assert ch[topic]["messages"] == s.ticks + warm, topic
        assert ch[topic]["sequence_gaps"] == 0 and ch[topic]["time_gaps"] == 0
        assert ch[topic]["period_s"] == pytest.approx(1.25e-3)
    assert ch["probes"]["period_s"] == pytest.approx(0.01)  # four probes share each instant
    # One transform in each 10 ms of log time (log.tf_rate_hz = 100): the first state's.
    assert RigConfig().log.tf_rate_hz == 100.0
    assert ch["/tf"]["messages"] == (s.ticks + warm) // 8
    assert ch["/tf"]["sequence_gaps"] == 0 and ch["/tf"]["period_s"] == pytest.approx(0.01)
    assert (
        ch["/tf"]["schema"] == TF_SCHEMA_NAME
        and ch["state"]["schema"] == LAYOUTS[StateMsg].schema_name
    )
    assert info["messages"] == sum(c["messages"] for c in info["channels"])
    assert info["duration_s"] == pytest.approx((info["end_ns"] - info["start_ns"]) * 1e-9)
    # The transforms follow the states, stamped with their log time, in Foxglove's schema.
    states = {m.log_time_ns: m.data for m in iter_messages(log, ["state"])}
    tfs = list(iter_messages(log, ["/tf"]))
    spans = sorted(states)
    firsts = [t for i, t in enumerate(spans) if i == 0 or t // 10**7 != spans[i - 1] // 10**7]
    assert [m.log_time_ns for m in tfs] == firsts
    for m in tfs[::10]:
        tf = m.data
        assert set(tf) == set(FRAME_TRANSFORM_SCHEMA["required"])
        assert tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"] == m.log_time_ns
        r = tf["rotation"]
        assert [r["x"], r["y"], r["z"], r["w"]] == states[m.log_time_ns]["quaternion_xyzw"]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "stand")


@contextlib.contextmanager
def _mcap(path: Path, chunk_size: int) -> Iterator[tuple[Writer, int]]:
    """A log written by the mcap package's writer (zstd chunks), with one schema: the writer
    and the schema's id; finished when the block ends."""
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        yield w, w.register_schema("s", "jsonschema", b"{}")
        w.finish()


def _synthetic(path: Path) -> None:
    """100 Hz for 1 s with a 0.3 s pause and three lost sequence numbers."""
    with _mcap(path, 1024) as (w, sid):
        ch = w.register_channel("a", "json", sid)
        seq = 0
        for i in range(100):
            if 40 <= i < 70:
                continue  # the pause
            seq += 4 if i == 80 else 1
            t = i * 10_000_000
            w.add_message(ch, log_time=t, data=b"{}", publish_time=t, sequence=seq)
        w.add_metadata("note", {"k": "v"})


def test_info_finds_time_and_sequence_gaps(tmp_path: Path) -> None:
    log = tmp_path / "gaps.mcap"
    _synthetic(log)
    (a,) = log_info(log)["channels"]
    assert a["messages"] == 70 and a["period_s"] == pytest.approx(0.01)
    assert a["time_gaps"] == 1 and a["largest_time_gaps"][0]["gap_s"] == pytest.approx(0.31)
    assert a["largest_time_gaps"][0]["after_ns"] == 39 * 10_000_000
    assert a["sequence_gaps"] == 1 and a["missing_sequences"] == 3


def test_a_sigkilled_writer_leaves_a_log_that_recovers(tmp_path: Path, repo: Path) -> None:
    log = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(log)],
        stdout=subprocess.PIPE, cwd=repo, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(0.2)  # mid-run: it keeps writing
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert not is_complete(log)
    info = log_info(log)
    assert info["truncated"] and info["chunks"] > 10 and info["bad_chunks"] == 0
    reference = list(iter_messages(log))  # rig.logio's own reader of complete chunks
    assert len(reference) >= 3000
    out = recover(log)
    assert out == tmp_path / "killed.recovered.mcap" and is_complete(out)
    got = list(iter_messages(out))
    assert [(m.topic, m.sequence, m.log_time_ns, m.data) for m in got] == [
        (m.topic, m.sequence, m.log_time_ns, m.data) for m in reference
    ]
    for topic in ("state", "/tf"):
        seqs = [m.sequence for m in got if m.topic == topic]
        assert seqs == list(range(1, len(seqs) + 1)), topic  # contiguous from the start
    n_state = sum(m.topic == "state" for m in got)
    assert n_state >= 3000 and abs(n_state - sum(m.topic == "/tf" for m in got)) <= 1
    assert [m.data["seq"] for m in got if m.topic == "state"] == list(range(1, n_state + 1))
    assert read_metadata(out) == {"flowrig": {"mode": "killed"}}
    after = log_info(out)
    assert after["complete"] and after["attachments"] == ["rig.toml"]
    assert after["messages"] == info["messages"]


def test_a_damaged_chunk_is_skipped_and_the_rest_kept(tmp_path: Path) -> None:
    log = tmp_path / "gaps.mcap"
    _synthetic(log)
    good = log_info(log)
    ends = []  # where each chunk record ends
    with log.open("rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                ends.append(fh.tell())
    assert len(ends) >= 3
    data = bytearray(log.read_bytes())
    end = ends[1]  # damage the second chunk's compressed records, not its framing
    data[end - 6 : end - 2] = bytes(b ^ 0xFF for b in data[end - 6 : end - 2])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    info = log_info(bad)
    assert info["bad_chunks"] == 1 and info["chunks"] == good["chunks"] - 1
    assert 0 < info["messages"] < good["messages"]
    out = recover(bad, tmp_path / "fixed.mcap")
    assert log_info(out)["messages"] == info["messages"]


def test_cli_handlers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "gaps.mcap"
    _synthetic(log)
    assert cmd_log_info(argparse.Namespace(log=str(log), json=True)) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] and info["channels"][0]["topic"] == "a"
    assert cmd_log_info(argparse.Namespace(log=str(log), json=False)) == 0
    text = capsys.readouterr().out
    assert "complete" in text and "a " in text and "1 (3 missing)" in text
    ns = argparse.Namespace(log=str(log), out=None, force=False, json=True)
    assert cmd_log_recover(ns) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["was_complete"] and res["messages"] == 70
    assert Path(res["out"]) == tmp_path / "gaps.recovered.mcap"
    with pytest.raises(LogError, match="already exists"):
        cmd_log_recover(ns)
    ns.force, ns.json = True, False
    assert cmd_log_recover(ns) == 0
    assert "recovered 70 messages on 1 channels" in capsys.readouterr().out
    with pytest.raises(LogError, match="no such log file"):
        log_info(tmp_path / "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP file"):
        log_info(tmp_path / "junk.mcap")


def test_a_many_chunk_log_keeps_its_chunk_indexes_on_disk_and_reads(tmp_path: Path) -> None:
    """The writer spools its chunk indexes (its memory does not grow with the log); the
    summary it writes from the spool is what the mcap library reads."""
    from mcap.reader import make_reader

    from rig.messages import StateMsg
    from rig.recorder import Recorder

    path = tmp_path / "long.mcap"
    rec = Recorder(path, chunk_size=512, metadata={"flowrig": {"mode": "test"}})
    n = 4000
    for i in range(1, n + 1):
        msg = StateMsg(i * 1.25e-3, i, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0),
                       (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0, "ACTIVE")  # fmt: skip
        rec.write("state", msg, i * 1_250_000)
    writer = rec._writer
    assert not hasattr(writer, "_chunk_indexes")
    rec.close()
    chunks = writer._chunk_count
    assert chunks > 500
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) == chunks == summary.statistics.chunk_count
        assert summary.statistics.message_count >= n
        starts = [c.message_start_time for c in summary.chunk_indexes]
        assert starts == sorted(starts) and starts[0] == 1_250_000
        seqs = [m.sequence for _, ch, m in make_reader(fh).iter_messages() if ch.topic == "state"]
    assert seqs == list(range(1, n + 1))
    info = log_info(path)
    assert info["complete"] and info["chunks"] == chunks


def _info_both_ways(log: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict]:
    """log_info with chunks of messages taken whole, and with a Message record each."""
    import rig.logtools

    fast = log_info(log)
    monkeypatch.setattr(rig.logtools, "_BATCHED", False)
    slow = log_info(log)
    monkeypatch.setattr(rig.logtools, "_BATCHED", True)
    return fast, slow


_SEQ = st.one_of(
    st.integers(0, 3),
    st.integers(0xFFFFFFF0, 0xFFFFFFFF),  # about to wrap
    st.integers(0, 0xFFFFFFFF),
)


@given(
    msgs=st.lists(st.tuples(st.integers(0, 2), _SEQ, st.integers(0, 10**9)), max_size=80),
    step=st.booleans(),
)
def test_info_of_chunks_taken_whole_is_that_of_each_message(
    msgs: list[tuple[int, int, int]], step: bool, tmp_path_factory: pytest.TempPathFactory
) -> None:
    # Sequence numbers in any order (repeats, zeros, wrap-arounds, jumps) on three channels
    # declared as they come, in small chunks (so that chunks of messages only alternate with
    # chunks read message by message): the same counts, gaps and times as message by message.
    import rig.logtools

    log = tmp_path_factory.mktemp("batched") / "random.mcap"
    with _mcap(log, 256) as (w, sid):
        chans: dict[int, int] = {}
        for k, (c, seq, t) in enumerate(msgs):
            if c not in chans:  # declared when first used: a channel record in a later chunk
                chans[c] = w.register_channel(f"c{c}", "json", sid)
            t = k * 10_000_000 if step else t  # periodic (time gaps analysed) or not
            w.add_message(chans[c], log_time=t, data=b"{}", publish_time=t, sequence=seq)
    fast = log_info(log)
    fold = rig.logtools._FOLD
    rig.logtools._FOLD = 3  # sequences counted a few at a time, across chunks
    try:
        folded = log_info(log)
    finally:
        rig.logtools._FOLD = fold
    rig.logtools._BATCHED = False
    try:
        slow = log_info(log)
    finally:
        rig.logtools._BATCHED = True
    assert fast == slow and folded == slow


def test_info_of_flowrig_damaged_and_recovered_logs_is_the_same_either_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import asyncio

    dry = tmp_path / "dry.mcap"
    asyncio.run(run_lockstep(RigConfig(), 0.5, dry))
    gaps = tmp_path / "gaps.mcap"
    _synthetic(gaps)
    data = bytearray(dry.read_bytes())
    ends = []
    with dry.open("rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                ends.append(fh.tell())
    end = ends[len(ends) // 2]
    data[end - 6 : end - 2] = bytes(b ^ 0xFF for b in data[end - 6 : end - 2])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(dry.read_bytes()[: dry.stat().st_size * 2 // 3])
    fixed = recover(cut, tmp_path / "fixed.mcap")  # the mcap writer: channels inside chunks
    for log in (dry, gaps, bad, cut, fixed):
        fast, slow = _info_both_ways(log, monkeypatch)
        assert fast == slow, log.name
    assert _info_both_ways(bad, monkeypatch)[0]["bad_chunks"] == 1


def test_info_of_a_channel_declared_late_is_the_same_either_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Channel b is declared after 40 messages of a, inside a chunk that is read message by
    # message, between chunks of messages taken whole; a has a gap on each side of it.
    log = tmp_path / "late.mcap"
    with _mcap(log, 256) as (w, sid):
        a = w.register_channel("a", "json", sid)
        seq = 0
        for i in range(40):
            seq += 3 if i == 20 else 1
            w.add_message(a, log_time=i, data=b"{}", publish_time=i, sequence=seq)
        b = w.register_channel("b", "json", sid)
        for i in range(40):
            seq += 5 if i == 30 else 1
            ch = b if i % 2 else a
            w.add_message(ch, log_time=40 + i, data=b"{}", publish_time=i, sequence=seq)
    fast, slow = _info_both_ways(log, monkeypatch)
    assert fast == slow
    ca = fast["channels"][0]
    # a: 2 missing at i = 20; then every other number (19 gaps, 1 missing each), 5 at i = 30
    assert (ca["topic"], ca["sequence_gaps"], ca["missing_sequences"]) == ("a", 20, 25)
