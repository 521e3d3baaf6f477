"""The walking skeleton: the closed loop from twin to ESC, headless, and its log."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest

from rig.config import RigConfig, SimConfig
from rig.dryrun import run_lockstep
from rig.logio import iter_messages, read_metadata
from sim.stand import InitialCondition
from sim.wind import CsvWindConfig, WindConfig, WindDataError


def _cfg(**controller: object) -> RigConfig:
    cfg = RigConfig()
    init = InitialCondition(axis_angle_deg=(1.0, 1.0, 0.0, 30.0), omega_B_rad_s=(1.0, -1.0, 0.5))
    return replace(
        cfg,
        sim=SimConfig(seed=1, initial=init),
        controller=replace(cfg.controller, **controller),  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("mode", ["clip", "prioritized", "none"])
async def test_recovers_from_30deg_and_rates_within_2s(tmp_path: Path, mode: str) -> None:
    log = tmp_path / "run.mcap"
    s = await run_lockstep(_cfg(saturation=mode), 2.0, log)
    assert s.ticks == 1600
    assert 29.9 < s.peak_error_deg < 30.5
    assert s.final_error_deg < 0.1
    # The error falls below 0.1 deg within 2 s and stays there.
    errs = [
        (m.data["t_s"], m.data["error_angle_deg"])
        for m in iter_messages(log, ["state"])
        if m.data["mode"] == "ACTIVE"
    ]
    assert errs[-1][1] < 0.1
    assert max(e for _, e in errs[int(0.9 * len(errs)) :]) < 0.1


async def test_loop_really_closes_the_loop(tmp_path: Path) -> None:
    """With the attitude gains nearly off, the same run must not converge."""
    s = await run_lockstep(_cfg(k_R=1e-3, k_Omega=1e-3), 2.0, None)
    assert s.final_error_deg > 1.0


async def test_log_has_one_message_per_tick_per_channel(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    s = await run_lockstep(_cfg(), 0.5, log)
    msgs = list(iter_messages(log))
    counts = Counter(m.topic for m in msgs)
    warm = round(RigConfig().sim.warmup_s * 800)
    for topic in ("state", "control", "imu"):
        assert counts[topic] == s.ticks + warm
        seqs = [m.sequence for m in msgs if m.topic == topic]
        assert seqs == list(range(1, s.ticks + warm + 1))
    data_seq = [m.data["seq"] for m in msgs if m.topic == "state"]
    assert data_seq == list(range(1, s.ticks + warm + 1))
    active = [m.data for m in msgs if m.topic == "state" and m.data["mode"] == "ACTIVE"]
    assert len(active) == s.ticks
    assert active[0]["t_s"] == 0.0
    # Probes at 100 Hz (4 of them) and ESC telemetry at 50 Hz (4 ESCs) over warm-up + run.
    assert abs(counts["probes"] - 4 * 100 * (0.5 + RigConfig().sim.warmup_s)) <= 8
    assert abs(counts["esc"] - 4 * 50 * (0.5 + RigConfig().sim.warmup_s)) <= 8
    modes = [(m.data["previous"], m.data["mode"]) for m in msgs if m.topic == "events"]
    assert modes == [
        ("DISARMED", "ARMED"),
        ("ARMED", "ACTIVE"),
        ("ACTIVE", "ARMED"),
        ("ARMED", "DISARMED"),
    ]
    meta = read_metadata(log)
    assert meta["flowrig"]["mode"] == "lockstep"
    assert json.loads(meta["config"]["json"])["controller"]["k_R"] == 400.0


async def test_a_run_that_fails_before_its_first_tick_leaves_no_log(tmp_path: Path) -> None:
    # The I/O process is started before the stand is built (its start overlaps the build);
    # when the build fails, the sink is closed and its empty log removed.
    import multiprocessing

    log = tmp_path / "never.mcap"
    cfg = replace(_cfg(), wind=WindConfig(csv=CsvWindConfig(path=str(tmp_path / "nope.csv"))))
    with pytest.raises(WindDataError, match="file not found"):
        await run_lockstep(cfg, 0.5, log)
    assert not log.exists()
    assert not [p for p in multiprocessing.active_children() if p.name == "flowrig-io"]


async def test_lockstep_is_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    await run_lockstep(_cfg(), 0.5, a)
    await run_lockstep(_cfg(), 0.5, b)
    ma = [(m.topic, m.log_time_ns, m.data) for m in iter_messages(a)]
    mb = [(m.topic, m.log_time_ns, m.data) for m in iter_messages(b)]
    assert ma == mb


def test_rig_sim_json_matches_the_log(tmp_path: Path, repo: Path) -> None:
    log = tmp_path / "cli.mcap"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "sim",
            "--duration",
            "1.5",
            "--json",
            "--log",
            str(log),
            "--config",
            str(repo / "rig.toml"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in (
        "peak_error_deg",
        "final_error_deg",
        "peak_thrust_N",
        "ticks",
        "wall_s",
        "realtime_factor",
        "log",
    ):
        assert key in out
    assert out["log"] == str(log)
    states = [m.data for m in iter_messages(log, ["state"]) if m.data["mode"] == "ACTIVE"]
    controls = [m.data for m in iter_messages(log, ["control"]) if m.data["t_s"] >= 0.0]
    assert out["ticks"] == len(states) == len(controls) == 1200
    assert math.isclose(out["peak_error_deg"], max(s["error_angle_deg"] for s in states))
    assert math.isclose(out["final_error_deg"], states[-1]["error_angle_deg"])
    for i in range(4):
        assert math.isclose(out["peak_thrust_N"][i], max(c["thrust_cmd_N"][i] for c in controls))
    assert out["realtime_factor"] > 0 and out["wall_s"] > 0


def test_rig_sim_human_summary(tmp_path: Path, repo: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "sim",
            "--duration",
            "0.2",
            "--no-log",
            "--config",
            str(repo / "rig.toml"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "peak error" in proc.stdout and "real-time factor" in proc.stdout


async def test_fast_log_reader_equals_the_mcap_reader(tmp_path: Path) -> None:
    from rig.logio import iter_messages_reference

    log = tmp_path / "r.mcap"
    await run_lockstep(_cfg(), 0.5, log)
    a = [(m.topic, m.log_time_ns, m.sequence, m.data) for m in iter_messages(log)]
    b = [(m.topic, m.log_time_ns, m.sequence, m.data) for m in iter_messages_reference(log)]
    assert a == b and len(a) > 1000
    sub = [(m.topic, m.sequence) for m in iter_messages(log, ["state", "wind"])]
    assert sub == [(m.topic, m.sequence) for m in iter_messages_reference(log, ["state", "wind"])]
    # A truncated copy: both readers stop at the last complete chunk, with the same messages.
    cut = tmp_path / "cut.mcap"
    blob = log.read_bytes()
    for frac in (0.3, 0.6, 0.9):
        cut.write_bytes(blob[: int(len(blob) * frac)])
        a = [(m.topic, m.sequence) for m in iter_messages(cut)]
        b = [(m.topic, m.sequence) for m in iter_messages_reference(cut)]
        assert a == b and 0 < len(a) < len(list(iter_messages(log)))


async def test_raw_device_bytes_are_recorded_on_their_own_channels(tmp_path: Path) -> None:
    """raw_imu holds the serial stream byte for byte, raw_can every CAN frame both ways."""
    import base64

    import can

    from drivers.dronecan.codec import Decoder, RawCommand
    from drivers.vectornav.protocol import BinaryStreamParser

    log = tmp_path / "raw.mcap"
    await run_lockstep(RigConfig(), 0.3, log)
    stream = b"".join(base64.b64decode(m.data["data"]) for m in iter_messages(log, ["raw_imu"]))
    frames = BinaryStreamParser().feed(stream)
    n_imu = sum(1 for _ in iter_messages(log, ["imu"]))
    assert len(frames) == n_imu > 400  # every sample the loop used came from these bytes
    dec = Decoder()
    commands = []
    for m in iter_messages(log, ["raw_can"]):
        d = m.data
        if d["direction"] == "tx":
            out = dec.feed(
                can.Message(
                    arbitration_id=d["can_id"],
                    is_extended_id=d["extended"],
                    data=base64.b64decode(d["data"]),
                )
            )
            if out is not None and isinstance(out.msg, RawCommand):
                commands.append(out.msg.cmd)
    controls = [m.data for m in iter_messages(log, ["control"])]
    # One RawCommand broadcast per tick, and the stop at the end of the run.
    assert len(commands) == len(controls) + 1
    assert commands[-1] == (0, 0, 0, 0)
    assert any(c != (0, 0, 0, 0) for c in commands)
