from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.errors import RigError
from rig import logio
from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import LoggedMessage
from rig.playback import Playback, PlaybackState, control_from


def _log(n_ticks: int = 10, period_ns: int = 1_250_000) -> list[LoggedMessage]:
    out = []
    for k in range(n_ticks):
        t = k * period_ns
        out.append(LoggedMessage("imu", t, k + 1, {"seq": k + 1}))
        out.append(LoggedMessage("state", t, k + 1, {"seq": k + 1}))
    return out


class FakeTime:
    def __init__(self) -> None:
        self.t = 0.0

    def clock(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_plays_in_order_with_the_recorded_spacing() -> None:
    ft = FakeTime()
    got: list[tuple[str, int, float]] = []
    pb = Playback(
        _log(), lambda topic, payload, t: got.append((topic, t, ft.t)), PlaybackState(speed=1.0)
    )
    assert pb.run(sleep=ft.sleep, clock=ft.clock) == 20
    assert [g[1] for g in got] == sorted(g[1] for g in got)
    assert abs(got[-1][2] - 9 * 1.25e-3) < 1e-3  # the last tick left after 9 periods of wall time
    ft2 = FakeTime()
    fast: list[float] = []
    Playback(_log(), lambda *_: fast.append(ft2.t), PlaybackState(speed=10.0)).run(
        sleep=ft2.sleep, clock=ft2.clock
    )
    assert abs(fast[-1] - 9 * 1.25e-4) < 2e-4


def test_seek_step_and_quit() -> None:
    st = PlaybackState(speed=0.0, seek_s=5 * 1.25e-3)
    got: list[int] = []
    Playback(_log(), lambda topic, payload, t: got.append(t), st).run(
        sleep=lambda _: None, clock=time.monotonic
    )
    assert got[0] == 5 * 1_250_000 and len(got) == 10  # ticks 5..9
    # Step while paused: exactly one tick (imu + state) per step.
    st = PlaybackState(speed=0.0, paused=True, step=2)
    pub: list[str] = []

    def stop_after(_dt: float) -> None:
        st.quit = True  # nothing more once the steps are used up

    Playback(_log(), lambda topic, payload, t: pub.append(topic), st).run(
        sleep=stop_after, clock=time.monotonic
    )
    assert pub == ["imu", "state", "imu", "state"]


def test_control_lines() -> None:
    st = PlaybackState()
    control_from(["p\n", "speed 4\n", "seek 2.5\n", "s\n", "q\n", "p\n"], st)
    assert st.paused and st.speed == 4.0 and st.seek_s == 2.5 and st.step == 1 and st.quit


def test_cli_replays_a_log_on_the_bus(tmp_path: Path) -> None:
    from rig.bus import RigClient
    from rig.config import load_config

    cfg_path = tmp_path / "rig.toml"
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    text = (Path(__file__).resolve().parent.parent / "rig.toml").read_text()
    cfg_path.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    log = tmp_path / "run.mcap"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "sim",
            "--duration",
            "2",
            "--config",
            str(cfg_path),
            "--log",
            str(log),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    cfg = load_config(cfg_path)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rig",
            "replay",
            str(log),
            "--config",
            str(cfg_path),
            "--speed",
            "1",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: list[dict] = []
    try:
        client = None
        deadline = time.monotonic() + 20
        while client is None and time.monotonic() < deadline:
            try:
                client = RigClient(cfg.bus, cfg.rig.id)
            except Exception:  # not listening yet
                time.sleep(0.2)
        assert client is not None
        with client:
            client.subscribe(["state"], lambda t, d: seen.append(d))
            status = client.status(timeout_s=1.0)
            reply = client.command("arm", {"confirm": True})
            time.sleep(1.0)
    finally:
        assert proc.stdin is not None
        proc.stdin.write("q\n")
        proc.stdin.flush()
        proc.wait(20)
    assert status is not None and status["mode"] == "REPLAY"
    assert not reply.accepted and "replay" in reply.reason
    assert len(seen) > 20 and all("error_angle_deg" in s for s in seen)
    assert [s["seq"] for s in seen] == sorted(s["seq"] for s in seen)


def test_a_seek_starts_a_new_pass_over_the_source() -> None:
    """A source function (as the log's reader) is opened again at each seek, from the log time
    sought; what plays is what the whole list from there would play."""
    log = _log()
    opened: list[int | None] = []

    def source(start_ns: int | None) -> Iterator[LoggedMessage]:
        opened.append(start_ns)
        return iter([m for m in log if start_ns is None or m.log_time_ns >= start_ns])

    st = PlaybackState(speed=0.0)
    got: list[int] = []

    def publish(topic: str, payload: bytes, t: int) -> None:
        got.append(t)
        if len(got) == 6:  # during tick 2: back to tick 1, and on to the end
            st.seek_s = 1.25e-3

    assert Playback(source, publish, st).run(sleep=lambda _: None, clock=time.monotonic) == 24
    assert opened == [None, 1_250_000]
    assert got[6:] == [m.log_time_ns for m in log[2:]]


def test_an_empty_source_is_an_error() -> None:
    with pytest.raises(RigError, match="no messages"):
        Playback(lambda start_ns: iter(()), print, PlaybackState())


@pytest.fixture(scope="module")
def dry_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = tmp_path_factory.mktemp("playback") / "dry.mcap"
    asyncio.run(run_lockstep(RigConfig(), 0.5, log))
    return log


@pytest.mark.parametrize("reader", ["parser", "mcap"])
def test_the_log_read_from_a_time_is_the_whole_log_from_there(
    dry_log: Path, reader: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """iter_messages(start_ns=, skip=) gives the messages from the first one of the rest logged
    at or after start_ns: the list the player held before, cut at the seek. Both readers: the
    log's own parser and the mcap package's (what takes a log the parser does not handle)."""
    if reader == "mcap":

        def unsupported(*_a: object) -> Iterator[LoggedMessage]:
            raise logio._Unsupported("for the test")
            yield  # a generator, as the parser

        monkeypatch.setattr(logio, "_fast_iter", unsupported)
    skip = ("raw_", "/")
    whole = [m for m in logio.iter_messages_reference(dry_log) if not m.topic.startswith(skip)]
    assert {m.topic for m in whole} >= {"imu", "state", "control", "probes", "esc", "wind"}
    t0 = whole[0].log_time_ns
    for start in (None, t0, t0 + 123_456_789, whole[-1].log_time_ns, whole[-1].log_time_ns + 1):
        i = (
            0
            if start is None
            else next((k for k, m in enumerate(whole) if m.log_time_ns >= start), len(whole))
        )
        got = list(logio.iter_messages(dry_log, start_ns=start, skip=skip))
        assert got == whole[i:], start
