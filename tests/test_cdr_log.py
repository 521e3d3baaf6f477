"""Logs with ``log.encoding = "cdr"``: the high-rate channels are CDR with ros2msg schemas, a ROS
2 decoder (mcap-ros2-support, what Foxglove-style tools use) reads them, every flowrig reader
gets the values a JSON log of the same run gives, re-runs and reports take them, and bad CDR
is an error naming the channel."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rough import ROUGH, variant_config

from rig.cdr import LAYOUTS
from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import LogError, iter_messages, iter_messages_reference
from rig.messages import StateMsg
from rig.recorder import Recorder
from rig.replay import rerun
from rig.report import load_run, summarize
from rig.scenario import scenario_from_dict

_CDR_TOPICS = {"imu", "state", "control", "wind", "probes", "esc", "loop"}


def _encoded(cfg: RigConfig, encoding: str) -> RigConfig:
    return replace(cfg, log=replace(cfg.log, encoding=encoding))


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The same rough run (gusts, probe drop-outs, ESC faults, calibrations) logged as JSON
    and as CDR."""
    spec = {**ROUGH, "duration_s": 1.2}
    sc = scenario_from_dict(spec, RigConfig())
    d = tmp_path_factory.mktemp("cdrlog")
    json_log, cdr_log = d / "json.mcap", d / "cdr.mcap"
    for enc, log in (("json", json_log), ("cdr", cdr_log)):
        sc2 = replace(sc, config=_encoded(sc.config, enc))
        asyncio.run(run_lockstep(sc2.config, sc2.duration_s, log, scenario=sc2))
    return json_log, cdr_log


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b)


def test_channels_are_cdr_and_a_ros2_decoder_reads_them(pair: tuple[Path, Path]) -> None:
    _json_log, cdr_log = pair
    seen: dict[str, int] = {}
    with cdr_log.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            if ch.topic in _CDR_TOPICS:
                assert (ch.message_encoding, schema.encoding) == ("cdr", "ros2msg")
                assert schema.name.startswith("flowrig/msg/")
            else:
                assert ch.message_encoding == "json"
        mine = {m.log_time_ns: m.data for m in iter_messages(cdr_log, ["state"])}
        for _schema, ch, msg, ros in reader.iter_decoded_messages(topics=sorted(_CDR_TOPICS)):
            seen[ch.topic] = seen.get(ch.topic, 0) + 1
            if ch.topic == "state":
                want = mine[msg.log_time]
                assert ros.mode == want["mode"] and ros.seq == want["seq"]
                assert list(ros.quaternion_xyzw) == want["quaternion_xyzw"]
                assert list(ros.omega_b_rad_s) == want["omega_B_rad_s"]
    assert set(seen) == _CDR_TOPICS and seen["state"] > 900


def test_every_reader_gets_what_the_json_log_gives(pair: tuple[Path, Path]) -> None:
    json_log, cdr_log = pair
    a = list(iter_messages(json_log))
    b = list(iter_messages(cdr_log))
    assert len(a) == len(b) > 5000
    for x, y in zip(a, b, strict=True):
        assert (x.topic, x.log_time_ns, x.sequence) == (y.topic, y.log_time_ns, y.sequence)
        if x.topic != "calibration":  # its source names the run
            assert _same(x.data, y.data), x.topic
    ref = list(iter_messages_reference(cdr_log))
    assert len(ref) == len(b) and all(
        (r.topic, r.log_time_ns) == (m.topic, m.log_time_ns) and _same(r.data, m.data)
        for r, m in zip(ref, b, strict=True)
    )
    assert cdr_log.stat().st_size < json_log.stat().st_size


def test_report_summary_is_the_json_log_s(pair: tuple[Path, Path]) -> None:
    json_log, cdr_log = pair
    sj, sc = summarize(load_run(json_log)), summarize(load_run(cdr_log))
    for k in ("name", "log"):  # the files' own
        assert sj.pop(k) != sc.pop(k)
    assert sj.keys() == sc.keys() and len(sj) > 5
    for k in sj:
        assert _same(sj[k], sc[k]), k


async def test_rerun_of_a_cdr_log_and_a_cdr_rerun_log(
    pair: tuple[Path, Path], tmp_path: Path
) -> None:
    json_log, cdr_log = pair

    def raw(p: Path) -> list[tuple[Any, ...]]:
        with p.open("rb") as fh:
            return [
                (ch.topic, m.sequence, m.log_time, m.data, ch.message_encoding)
                for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False)
            ]

    # A CDR log through the column reader and the compiled kernel, and through the reference
    # (message by message): the same result, and the same new log byte for byte.
    a = await rerun(cdr_log, tmp_path / "a.mcap")
    a2 = await rerun(cdr_log, tmp_path / "a2.mcap", compiled=False)
    assert (a.engine, a2.engine) == ("compiled", "python")
    assert a.identical and a.max_abs_thrust_diff_N == 0.0 and a.ticks == a2.ticks > 900
    ra = raw(tmp_path / "a.mcap")
    assert ra == raw(tmp_path / "a2.mcap")
    assert {t for t, _q, _lt, _d, enc in ra if enc == "cdr"} == _CDR_TOPICS
    # A JSON log re-run with a configuration that logs CDR: both writers, byte for byte.
    assert RigConfig().log.encoding == "cdr"
    cdr_toml = variant_config(tmp_path, "cdr")  # the shipped rig.toml logs CDR
    b = await rerun(json_log, tmp_path / "b.mcap", config=cdr_toml)
    c = await rerun(json_log, tmp_path / "c.mcap", config=cdr_toml, compiled=False)
    assert (b.engine, c.engine) == ("compiled", "python")
    assert b.identical and c.identical and b.ticks == c.ticks == a.ticks
    rb = raw(tmp_path / "b.mcap")
    assert rb == raw(tmp_path / "c.mcap")
    # and what they hold is what the CDR log's re-run holds
    ma, mb = list(iter_messages(tmp_path / "a.mcap")), list(iter_messages(tmp_path / "b.mcap"))
    assert len(ma) == len(mb) and all(
        x.topic == y.topic and (x.topic == "calibration" or _same(x.data, y.data))
        for x, y in zip(ma, mb, strict=True)
    )


def test_a_damaged_cdr_payload_names_its_channel(tmp_path: Path) -> None:
    p = tmp_path / "bad.mcap"
    rec = Recorder(p, encoding="cdr")
    msg = StateMsg(0.0, 1, (0, 0, 0, 1.0), (0, 0, 0), (0, 0, 0, 1.0), (0, 0, 0), (0, 0, 0),
                   0.0, 0.0, "ACTIVE")  # fmt: skip
    rec.write("state", msg, 1)
    rec.write_encoded("state", StateMsg, rec.encode(msg)[:-3], 2)
    rec.close()
    with pytest.raises(LogError, match=r"channel 'state': .*StateMsg"):
        list(iter_messages(p))
    with pytest.raises(LogError, match="channel 'state'"):
        list(iter_messages_reference(p))
    assert LAYOUTS[StateMsg].decode(rec.encode(msg)) == msg


def test_a_value_cdr_cannot_hold_stops_the_recording_with_a_reason(tmp_path: Path) -> None:
    import time

    from rig.iosink import ProcessSink, SinkError

    log = tmp_path / "x.mcap"
    sink = ProcessSink(
        log, chunk_size=1024, metadata={}, attachments={}, block_when_full=True, encoding="cdr"
    )
    good = StateMsg(0.0, 1, (0, 0, 0, 1.0), (0, 0, 0), (0, 0, 0, 1.0), (0, 0, 0), (0, 0, 0),
                    0.0, 0.0, "ACTIVE")  # fmt: skip
    sink.put("state", good, 1)
    sink.put("state", replace(good, seq=1.5), 2)  # type: ignore[arg-type]  # not an int
    sink.flush()
    deadline = time.monotonic() + 20.0
    while sink.check() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    reason = sink.check()
    assert reason is not None and "a state message has no CDR encoding" in reason
    with pytest.raises(SinkError):
        sink.close()
    got = list(iter_messages(log, ["state"]))  # what reached the log reads
    assert [(m.topic, m.data.get("seq")) for m in got] == [("state", 1)], got
