"""The Zenoh bus: telemetry, commands, status, authentication; loopback only.

Every session opened here is closed (a process with callback subscribers otherwise hangs at
exit), and every endpoint is on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import json
import math
import operator
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import typing
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import zenoh

from drivers.errors import ConfigError
from rig import schema
from rig.bus import (
    DEFAULT_LISTEN,
    BusConfig,
    BusError,
    CommandServer,
    RigClient,
    TelemetryPublisher,
    is_loopback,
    open_session,
    zenoh_config,
)
from rig.commands import CommandReply, decode_command, encode_reply
from rig.errors import CommandRejected
from rig.iosink import ProcessSink, SinkError, _wire_class
from rig.logio import iter_messages
from rig.messages import MESSAGE_TYPES, EscMsg, EventMsg, ImuMsg, ProbeMsg, StateMsg, encode

RIG = "t1"


# --- helpers ----------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def local_cfg(**kw: Any) -> BusConfig:
    return BusConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), **kw)


def _decode_addr(hexaddr: str) -> tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]:
    host, port = hexaddr.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        return ipaddress.IPv4Address(raw[::-1]), int(port, 16)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
    return ipaddress.IPv6Address(words), int(port, 16)


def bound_sockets(pid: int) -> list[tuple[str, Any, int]]:
    """(protocol, address, port) of every TCP listener and UDP socket of a process (/proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with contextlib.suppress(FileNotFoundError):
            for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
                parts = line.split()
                local, state, inode = parts[1], parts[3], parts[9]
                if inode in inodes and (proto.startswith("udp") or state == "0A"):
                    addr, port = _decode_addr(local)
                    out.append((proto, addr, port))
    return out


def assert_loopback_only(pid: int, port: int) -> None:
    socks = bound_sockets(pid)
    listeners = [s for s in socks if s[0].startswith("tcp")]
    assert any(p == port for _, _, p in listeners), socks
    assert all(addr.is_loopback for _, addr, _ in socks), socks
    if shutil.which("ss"):
        out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, timeout=10).stdout
        mine = [ln.split()[3] for ln in out.splitlines() if f"pid={pid}," in ln]
        assert mine, out
        assert all(a.startswith(("127.", "[::1]", "[::ffff:127.")) for a in mine), mine


def reply_for(name: str, payload: bytes) -> bytes:
    """What a control loop would answer: decode_command's verdict."""
    try:
        decode_command(name, payload)
    except CommandRejected as err:
        return encode_reply(CommandReply(name, False, str(err), "DISARMED"))
    return encode_reply(CommandReply(name, True, "ok", "DISARMED"))


@contextlib.contextmanager
def serving(
    cfg: BusConfig,
    handler: Callable[[str, bytes, bool], Any] | None = None,
    **kw: Any,
) -> Iterator[tuple[zenoh.Session, CommandServer, list[tuple[str, bool]]]]:
    """A rig's bus side in this process: a session and a CommandServer."""
    seen: list[tuple[str, bool]] = []

    def default(name: str, payload: bytes, authenticated: bool) -> bytes:
        seen.append((name, authenticated))
        return reply_for(name, payload)

    session = open_session(cfg, role="rig")
    server = CommandServer(
        session,
        RIG,
        handler or default,
        lambda: {"mode": "DISARMED"},
        require_auth=cfg.commands_require_auth,
        rate_limit_hz=cfg.command_rate_limit_hz,
        **kw,
    )
    try:
        yield session, server, seen
    finally:
        server.close()
        session.close()


def state(i: int) -> StateMsg:
    c, s = 0.9, 0.1 * (i % 4)
    return StateMsg(
        i * 1.25e-3, i, (s, 0.0, 0.0, c), (0.1, -0.2, 0.3), (0.0, 0.0, 0.0, 1.0),
        (0.01, 0.0, 0.0), (0.0, 0.0, 0.0), 0.02, 3.0, "ACTIVE",
    )  # fmt: skip


def imu(i: int) -> ImuMsg:
    return ImuMsg(i * 1.25e-3, i, i * 1_250_000, (0.0, 0.0, 0.0, 1.0), (0.1, 0.2, 0.3), (0, 0, 9.8))


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# --- configuration ----------------------------------------------------------------------------


def test_defaults_are_loopback_quiet_and_open() -> None:
    cfg = BusConfig()
    assert cfg.listen == DEFAULT_LISTEN == ("tcp/127.0.0.1:7447",)
    assert cfg.connect == () and not cfg.multicast_scouting and cfg.mode == "peer"
    assert cfg.telemetry_rate_hz == 50.0 and cfg.command_rate_limit_hz == 20.0
    assert not cfg.commands_require_auth and all(map(is_loopback, cfg.listen))
    zc = zenoh_config(cfg)
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(zc.get_json("connect/endpoints")) == []
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zc.get_json("scouting/gossip/enabled")) is False
    # A client with the same section connects to the rig on loopback and listens nowhere.
    cc = zenoh_config(cfg, role="client")
    assert json.loads(cc.get_json("mode")) == "client"
    assert json.loads(cc.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cc.get_json("listen/endpoints")) == []


def test_the_default_session_listens_on_loopback_only() -> None:
    try:
        session = open_session(BusConfig())
    except BusError as err:
        pytest.skip(f"the default port 7447 is taken on this machine: {err}")
    try:
        assert_loopback_only(os.getpid(), 7447)
    finally:
        session.close()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"listen": ["tcp/0.0.0.0"]},
            "bus.listen[0]: 'tcp/0.0.0.0': the address must be HOST:PORT",
        ),
        ({"listen": ["tpc/127.0.0.1:1"]}, "unknown protocol 'tpc'"),
        ({"listen": ["tcp/127.0.0.1:70000"]}, "port 70000 is out of range"),
        (
            {"connect": ["tcp/300.1.1.1:7447"]},
            "bus.connect[0]: 'tcp/300.1.1.1:7447': '300.1.1.1' is not",
        ),
        ({"tls_root_ca": "/nonexistent/ca.pem"}, "bus.tls_root_ca: no such file"),
        ({"tls_cert": __file__}, "bus.tls_key: give tls_cert and tls_key together"),
        ({"listen": ["tls/127.0.0.1:7447"]}, "bus.tls_cert: a tls/ or quic/ listen endpoint needs"),
        ({"password": "x"}, "bus.user: a password needs a user"),
        ({"user": "op"}, "bus.password_file: give exactly one of password and password_file"),
        ({"user": "a:b", "password": "x"}, "bus.user: no ':'"),
        ({"commands_require_auth": True}, "bus.commands_require_auth: no peer could ever command"),
        ({"mode": "client"}, "bus.connect: client mode needs the router's endpoint"),
        (
            {"mode": "client", "connect": ["tcp/127.0.0.1:1"], "listen": ["tcp/127.0.0.1:2"]},
            "bus.listen: a client does not listen",
        ),
        ({"mode": "broker"}, "bus.mode: must be one of peer, client"),
        ({"telemetry_rate_hz": -1}, "bus.telemetry_rate_hz: must be >= 0"),
        ({"command_rate_limit_hz": 0}, "bus.command_rate_limit_hz: must be > 0"),
        ({"command_cert_common_names": ["op"]}, "bus.command_cert_common_names: needs tls_mutual"),
        ({"colour": "red"}, "bus.colour: unknown key"),
    ],
)
def test_bad_sections_name_the_key(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        schema.load(BusConfig, data, "bus")
    assert message in str(exc.value)


def test_password_is_kept_out_of_repr_and_redacted() -> None:
    cfg = BusConfig(user="op", password="hunter2")
    assert "hunter2" not in repr(cfg)
    assert cfg.redacted().password == "***" and cfg.resolved_password() == "hunter2"


# --- telemetry --------------------------------------------------------------------------------


class _FakePublisher:
    def __init__(self) -> None:
        self.puts: list[tuple[bytes, bytes]] = []

    def put(self, payload: bytes, attachment: bytes) -> None:
        self.puts.append((payload, attachment))


def test_decimation_is_per_topic_and_instance_on_sample_time() -> None:
    pub = TelemetryPublisher(None, RIG, 50.0)  # type: ignore[arg-type]
    fake = _FakePublisher()
    pub._publishers["state"] = typing.cast(Any, fake)  # no session: record the puts
    tick = 1_250_000
    sent = [i for i in range(800) if pub.publish("state", b"{}", i * tick)]
    assert sent == list(range(0, 800, 16))  # 50 Hz of 800 Hz, exactly
    probes = [(i, k) for i in range(0, 800, 8) for k in range(4) if pub.due("probes", i * tick, k)]
    assert len(probes) == 4 * 50 and {k for _, k in probes} == {0, 1, 2, 3}
    assert all(pub.due("events", 5) for _ in range(10))  # never throttled
    assert pub.due("state", 0)  # time went back a second: re-aligned, not muted
    again = TelemetryPublisher(None, RIG, 0.0)  # type: ignore[arg-type]
    assert all(again.due("state", 7) for _ in range(5))  # rate 0: everything
    assert pub.decimated == 800 - 50 and int.from_bytes(fake.puts[1][1], "little") == 16 * tick


def test_processsink_publishes_everything_it_records(tmp_path: Path) -> None:
    """The I/O process records every message (no sequence gap), adds /tf (for the first state
    in each 10 ms), and publishes to a RigClient in this process; it listens on loopback
    only."""
    cfg = local_cfg(telemetry_rate_hz=0.0)
    port = int(cfg.listen[0].rsplit(":", 1)[1])
    log = tmp_path / "bus.mcap"
    sink = ProcessSink(
        log, chunk_size=8192, metadata={"flowrig": {"mode": "test"}}, attachments={},
        block_when_full=True, bus=cfg, rig_id=RIG, tf_rate_hz=100.0,
    )  # fmt: skip
    got: Counter[str] = Counter()
    states: list[dict[str, Any]] = []
    try:
        assert sink.pid is not None
        assert_loopback_only(sink.pid, port)
        with RigClient(cfg, RIG) as client:
            client.subscribe("*", lambda topic, d: got.update([topic]))
            client.subscribe(["state"], lambda topic, d: states.append(d))
            time.sleep(0.3)  # the subscriptions reach the rig
            n = 4000
            for i in range(1, n + 1):
                t_ns = i * 1_250_000
                sink.put("imu", imu(i), t_ns)
                sink.put("state", state(i), t_ns)
                if i % 8 == 0:
                    for k in range(4):
                        sink.put("probes", ProbeMsg(i * 1.25e-3, i, k, "p", 1.0, 290.0), t_ns)
                if i % 16 == 0:
                    for k in range(4):
                        sink.put("esc", EscMsg(i * 1.25e-3, k, 9000.0, 12.0, 3.0, 300.0, 0), t_ns)
                if i in (10, 20):
                    sink.put("events", EventMsg(i * 1.25e-3, "DISARMED", "ARMED", "t", "x"), t_ns)
                sink.flush()
                if i % 200 == 0:
                    time.sleep(0.002)  # let the subscriber breathe: publishing drops, never blocks
            assert wait_for(lambda: got["state"] > 0 and got["events"] == 2)
    finally:
        sink.close()
    assert sink.dropped == 0
    by_topic: dict[str, list[int]] = {}
    tf: list[dict[str, Any]] = []
    for m in iter_messages(log):
        by_topic.setdefault(m.topic, []).append(m.sequence)
        if m.topic == "/tf":
            tf.append(m.data)
    # states at 1.25 ms .. 5 s: the 10 ms spans 0 to 500 each have a first
    n_tf = n * 1_250_000 // 10_000_000 + 1
    for topic, count in (
        ("imu", n), ("state", n), ("/tf", n_tf), ("probes", n // 2), ("esc", n // 4)
    ):  # fmt: skip
        assert by_topic[topic] == list(range(1, count + 1)), topic
    assert tf[0]["parent_frame_id"] == "world" and tf[0]["child_frame_id"] == "stand"
    assert tf[0]["timestamp"] == {"sec": 0, "nsec": 1_250_000}
    assert tf[0]["rotation"] == {"x": 0.1, "y": 0.0, "z": 0.0, "w": 0.9}
    assert set(got) >= {"imu", "state", "tf", "probes", "esc", "events"}
    assert states[0]["quaternion_xyzw"] == list(state(states[0]["seq"]).quaternion_xyzw)


def test_processsink_reports_a_bus_that_cannot_open(tmp_path: Path) -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        cfg = BusConfig(listen=(f"tcp/127.0.0.1:{blocker.getsockname()[1]}",))
        with pytest.raises(SinkError, match="could not open the Zenoh session"):
            ProcessSink(
                tmp_path / "x.mcap", chunk_size=4096, metadata={}, attachments={},
                block_when_full=True, bus=cfg,
            )  # fmt: skip


# --- commands ---------------------------------------------------------------------------------


def test_command_round_trip_and_rejections() -> None:
    cfg = local_cfg()
    refused: list[tuple[str, str]] = []
    with (
        serving(cfg, on_refused=lambda n, r: refused.append((n, r))) as (_, server, seen),
        RigClient(cfg, RIG) as client,
    ):
        ok = client.command("arm", {"confirm": True})
        assert ok == CommandReply("arm", True, "ok", "DISARMED")
        assert seen == [("arm", False)]  # no ACL: the peer is not identified
        r = client.command("warp", {})
        assert not r.accepted and "unknown command 'warp'" in r.reason
        r = client.command("nudge", {"roll_deg": 50.0})
        assert not r.accepted and "nudge.roll_deg: must be within ±10 deg, got 50" in r.reason
        r = client.command("setpoint", {"axis_angle_deg": [1, 0, 0, 30], "extra": 1})
        assert not r.accepted and "extra" in r.reason

        def raw(key: str, payload: bytes) -> CommandReply:
            replies = [
                rep.ok.payload.to_bytes()
                for rep in client.session.get(key, payload=payload, timeout=2.0)
                if rep.ok is not None
            ]
            assert len(replies) == 1, replies
            return CommandReply(**json.loads(replies[0]))

        r = raw(f"rig/{RIG}/cmd/arm", b'{"confirm": tru')
        assert not r.accepted and "payload is not valid JSON" in r.reason
        r = raw(f"rig/{RIG}/cmd/arm", b"[1, 2]")
        assert not r.accepted and "must be a JSON object" in r.reason
        big = json.dumps({"source": "x" * 5000}).encode()
        r = raw(f"rig/{RIG}/cmd/estop", big)
        assert not r.accepted and f"payload of {len(big)} bytes exceeds 4096" in r.reason
        r = raw(f"rig/{RIG}/cmd/*", b"{}")  # globs never reach the handler
        assert not r.accepted and "literal key" in r.reason
        status = client.status()
        assert status is not None and status["mode"] == "DISARMED" and status["rig_id"] == RIG
        assert status["commands_require_auth"] is False and status["format_version"] == 1
        assert [n for n, _ in seen] == ["arm", "warp", "nudge", "setpoint"]
        assert server.counts["accepted"] == 1
        # what the server refused itself (the handler refused the rest) is told, once each
        assert [n for n, _ in refused] == ["arm", "arm", "estop", "*"]
        assert "not valid JSON" in refused[0][1] and "literal key" in refused[3][1]


def test_rate_limit_rejects_excess_but_never_estop() -> None:
    cfg = local_cfg(command_rate_limit_hz=5.0)
    refused: list[tuple[str, str]] = []
    with (
        serving(cfg, clock=lambda: 100.0, on_refused=lambda n, r: refused.append((n, r))) as _,
        RigClient(cfg, RIG) as client,
    ):
        replies = [client.command("disarm") for _ in range(8)]
        assert [r.accepted for r in replies] == [True] * 5 + [False] * 3
        assert "rate limit: at most 5 commands per second" in replies[-1].reason
        assert [n for n, _ in refused] == ["disarm"] * 3
        assert all(client.command("estop", {"source": "test"}).accepted for _ in range(3))


def test_an_unanswered_command_is_rejected_after_the_reply_timeout() -> None:
    cfg = local_cfg()
    never: list[Future[bytes]] = []

    def stalled(name: str, payload: bytes, authenticated: bool) -> Future[bytes]:
        never.append(Future())
        return never[-1]

    with serving(cfg, stalled, reply_timeout_s=0.3) as _, RigClient(cfg, RIG) as client:
        t0 = time.monotonic()
        r = client.command("disarm", timeout_s=2.0)
        assert not r.accepted and r.reason.startswith("rig did not answer within 0.3 s")
        assert 0.25 < time.monotonic() - t0 < 1.5
        late = Future[bytes]()
        with serving(local_cfg(), lambda *_: late) as _s2:
            pass  # closing with a command in flight is fine
    assert len(never) == 1


def test_processsink_forwards_commands_and_times_out_a_stalled_loop(tmp_path: Path) -> None:
    cfg = local_cfg()
    sink = ProcessSink(
        None, chunk_size=4096, metadata={}, attachments={}, block_when_full=False,
        bus=cfg, rig_id=RIG,
    )  # fmt: skip
    stop = threading.Event()
    served: list[tuple[str, bool]] = []

    def loop() -> None:  # the control loop: one poll per tick
        while not stop.is_set():
            for rid, name, payload, authenticated in sink.poll_commands():
                served.append((name, authenticated))
                sink.reply(rid, reply_for(name, payload))
            time.sleep(0.00125)

    try:
        with RigClient(cfg, RIG) as client:
            assert client.status() == {
                "mode": None, "status_age_s": None, "telemetry_rate_hz": 50.0, "rig_id": RIG,
                "format_version": 1, "commands_require_auth": False, "command_rate_limit_hz": 20.0,
            }  # fmt: skip
            sink.set_status({"mode": "ARMED", "t_s": 1.5})
            assert wait_for(lambda: (client.status() or {}).get("mode") == "ARMED")
            th = threading.Thread(target=loop)
            th.start()
            try:
                assert client.command("arm", {"confirm": True}).accepted
                r = client.command("gains", {"k_R": -1.0})
                assert not r.accepted and "gains.k_R: must be in" in r.reason
            finally:
                stop.set()
                th.join()
            # The loop stalls: the I/O process answers for it, and the stale command is not
            # handed to the loop afterwards; a stale estop still is.
            t0 = time.monotonic()
            r = client.command("disarm")
            assert not r.accepted and r.reason.startswith("rig did not answer within 1 s")
            assert time.monotonic() - t0 < 1.8
            e = client.command("estop", {"source": "test"})
            assert not e.accepted and e.reason.startswith("rig did not answer")
            assert [c[1] for c in sink.poll_commands()] == ["estop"]
    finally:
        sink.close()
    assert served == [("arm", False), ("gains", False)]


async def test_asyncio_bridge_and_async_command() -> None:
    cfg = local_cfg(telemetry_rate_hz=0.0)
    with serving(cfg) as (session, _, _seen), RigClient(cfg, RIG) as client:
        queue = client.subscribe_asyncio(["state", "events"], asyncio.get_running_loop())
        await asyncio.sleep(0.3)
        pub = TelemetryPublisher(session, RIG, 0.0)
        for i in range(1, 4):
            pub.publish("state", encode(state(i)), i * 1_250_000)
        pub.publish("events", encode(EventMsg(0.1, "ARMED", "ACTIVE", "t", "")), 99)
        items = [await asyncio.wait_for(queue.get(), 5.0) for _ in range(4)]
        assert sorted(t for t, _ in items) == ["events"] + ["state"] * 3
        assert [d["seq"] for t, d in items if t == "state"] == [1, 2, 3]  # in order per key
        reply = await client.acommand("disarm", {})
        assert reply.accepted
        pub.close()


# --- a client with no flowrig code ------------------------------------------------------------


def _doc_snippet(repo: Path) -> str:
    text = (repo / "docs" / "bus.md").read_text()
    m = re.search(r"<!-- bare-zenoh-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/bus.md lost its bare-zenoh example"
    return m.group(1)


def test_a_bare_zenoh_client_reads_state_as_documented(repo: Path, tmp_path: Path) -> None:
    code = _doc_snippet(repo)
    assert "import rig" not in code and "from rig" not in code
    code += (
        "\nimport sys as _s\n"
        "assert not [m for m in _s.modules if m == 'rig' or m.startswith('rig.')], 'flowrig used'\n"
    )
    cfg = local_cfg(telemetry_rate_hz=0.0)
    with serving(cfg) as (session, _, _seen):
        pub = TelemetryPublisher(session, RIG, 0.0)
        proc = subprocess.Popen(
            [sys.executable, "-I", "-c", code, cfg.listen[0], RIG, "3"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        )  # fmt: skip
        try:
            i = 0
            while proc.poll() is None and i < 4000:
                i += 1
                pub.publish("state", encode(state(i)), 1_700_000_000_000_000_000 + i)
                time.sleep(0.005)
            out, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
            pub.close()
    assert proc.returncode == 0, err
    lines = [json.loads(ln) for ln in out.splitlines()]
    assert len(lines) == 3
    first = lines[0]
    assert first["mode"] == "ACTIVE" and first["t_ns"] > 1_700_000_000_000_000_000
    seq = first["seq"]
    assert first["quaternion_xyzw"] == list(state(seq).quaternion_xyzw)
    assert first["t_ns"] == 1_700_000_000_000_000_000 + seq


# --- authentication ---------------------------------------------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A throwaway CA and certificates for 127.0.0.1/localhost: rig, operator, intruder."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=flowrig test CA", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d,
    )  # fmt: skip
    (d / "leaf.ext").write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    for name in ("rig", "operator", "intruder"):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        _openssl(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.ext", cwd=d,
        )  # fmt: skip
    return d


def test_tls_user_password_operators_command_others_cannot(pki: Path, tmp_path: Path) -> None:
    (tmp_path / "op.pw").write_text("s3cret:with colon\n")
    (tmp_path / "users").write_text("# viewers\nviewer:look-only\n")
    tls = f"tls/127.0.0.1:{free_port()}"
    rig_cfg = BusConfig(
        listen=(tls,), tls_cert=str(pki / "rig.pem"), tls_key=str(pki / "rig.key"),
        user="operator", password_file=str(tmp_path / "op.pw"),
        users_file=str(tmp_path / "users"), commands_require_auth=True,
    )  # fmt: skip
    ca = str(pki / "ca.pem")
    operator = BusConfig(
        connect=(tls,), tls_root_ca=ca, user="operator", password="s3cret:with colon"
    )
    viewer = BusConfig(connect=(tls,), tls_root_ca=ca, user="viewer", password="look-only")
    with serving(rig_cfg) as (session, _, seen):
        pub = TelemetryPublisher(session, RIG, 0.0)
        with RigClient(operator, RIG) as op:
            r = op.command("arm", {"confirm": True})
            assert r.accepted, r
            assert seen == [("arm", True)]
        with RigClient(viewer, RIG) as v:
            got: list[str] = []
            v.subscribe("state", lambda t, d: got.append(t))
            time.sleep(0.3)
            pub.publish("state", encode(state(1)), 1)
            assert wait_for(lambda: got == ["state"])  # a viewer sees telemetry and status...
            assert (v.status() or {}).get("commands_require_auth") is True
            r = v.command("disarm", timeout_s=1.0)  # ...but its commands never reach the rig
            assert not r.accepted and "accepts commands only from operators" in r.reason
        assert seen == [("arm", True)]
        wrong = replace(operator, password="guess")
        for peer in (wrong, BusConfig(connect=(tls,), tls_root_ca=ca)):
            with pytest.raises(BusError, match="could not open the Zenoh session"):
                RigClient(peer, RIG)  # no valid credentials: no transport at all
        pub.close()


def test_mutual_tls_common_names_decide_who_commands(pki: Path) -> None:
    plain, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    ca = str(pki / "ca.pem")

    def certs(name: str) -> dict[str, Any]:
        return {"tls_root_ca": ca, "tls_cert": str(pki / f"{name}.pem"),
                "tls_key": str(pki / f"{name}.key"), "tls_mutual": True}  # fmt: skip

    rig_cfg = BusConfig(
        listen=(plain, tls), commands_require_auth=True,
        command_cert_common_names=("operator",), **certs("rig"),
    )  # fmt: skip
    with serving(rig_cfg) as (_, _server, seen):
        with RigClient(BusConfig(connect=(tls,), **certs("operator")), RIG) as op:
            assert op.command("disarm").accepted
        for peer in (BusConfig(connect=(tls,), **certs("intruder")), BusConfig(connect=(plain,))):
            with RigClient(peer, RIG) as other:  # authenticated or not, not an operator
                assert other.status() is not None
                t0 = time.monotonic()
                r = other.command("disarm", timeout_s=1.0)
                assert not r.accepted and "accepts commands only from operators" in r.reason
                assert time.monotonic() - t0 < 1.5
        assert seen == [("disarm", True)]
        with pytest.raises(BusError):
            RigClient(BusConfig(connect=(tls,), tls_root_ca=ca), RIG)  # no client certificate


def _sample(cls: type[Any]) -> Any:
    """An instance of a message class with a value of the right type in every field."""

    def value(tp: Any, i: int) -> Any:
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            return tuple(value(a, i + k) for k, a in enumerate(args) if a is not Ellipsis)
        return {
            float: math.nan if i == 3 else 0.1 * i,
            int: i,
            bool: i % 2 == 0,
            str: f"s{i}",
            bytes: bytes(range(i, i + 5)),
        }[tp]

    hints = typing.get_type_hints(cls)
    return cls(*(value(hints[f.name], i) for i, f in enumerate(dataclasses.fields(cls))))


def test_the_io_process_encodes_exactly_like_rig_messages() -> None:
    """The I/O process builds msgspec structs instead of the dataclasses (faster); the JSON
    must be the same bytes."""
    for cls in MESSAGE_TYPES:
        msg = _sample(cls)
        values = operator.attrgetter(*(f.name for f in dataclasses.fields(cls)))(msg)
        assert encode(_wire_class(cls)(*values)) == encode(msg), cls.__name__


def test_commands_are_answered_while_the_recorder_is_stuck(tmp_path: Path) -> None:
    """Replies and status reach the bus however far behind the recorder is: here it is stuck
    opening the log (a FIFO nobody reads: a disk that blocks), and nothing on the main pipe is
    being read at all."""
    cfg = local_cfg()
    log = tmp_path / "stuck.mcap"
    os.mkfifo(log)
    sink = ProcessSink(
        log, chunk_size=4096, metadata={}, attachments={}, block_when_full=False,
        bus=cfg, rig_id=RIG,
    )  # fmt: skip
    stop = threading.Event()

    def loop() -> None:  # the control loop: a tick's telemetry, then its commands
        while not stop.is_set():
            sink.put("imu", ImuMsg(0.0, 1, 0, (0.0, 0.0, 0.0, 1.0), (0.0,) * 3, (0.0,) * 3), 0)
            for rid, name, payload, _auth in sink.poll_commands():
                sink.reply(rid, reply_for(name, payload))
            sink.flush()
            time.sleep(0.00125)

    drained: list[int] = []
    th = threading.Thread(target=loop)
    try:
        with RigClient(cfg, RIG) as client:
            published: list[str] = []
            client.subscribe(["imu"], lambda topic, _data: published.append(topic))
            sink.set_status({"mode": "ARMED", "t_s": 1.5})
            th.start()  # from here on only the loop's thread uses the sink, as in the rig
            assert wait_for(lambda: (client.status() or {}).get("mode") == "ARMED")
            for _ in range(3):
                r = client.command("arm", {"confirm": True}, timeout_s=2.0)
                assert r.accepted, r.reason
            assert published == []  # the I/O process's main loop never ran
    finally:
        stop.set()
        if th.is_alive():
            th.join()
        # Unstick the recorder (read what it writes) and let it finish.
        reader = threading.Thread(target=lambda: drained.append(len(log.read_bytes())))
        reader.start()
        with contextlib.suppress(SinkError):
            sink.close()
        reader.join(10.0)
    assert drained and drained[0] > 0
