"""SLCAN pty twin: pure parser/formatter, command set, python-can slcan end to end, cross-process."""

from __future__ import annotations

import os
import queue
import select
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.slcan import (
    BELL,
    CR,
    SlcanCommand,
    SlcanFrame,
    SlcanMalformed,
    SlcanPtyBridge,
    _parse_strict,
    format_slcan_frame,
    frame_message,
    parse_slcan_line,
)

# ----------------------------------------------------------------------------- pure functions


def same_frame(a: can.Message, b: can.Message) -> bool:
    """Same CAN frame on the wire (``Message.equals`` also compares channel and direction)."""
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.dlc == b.dlc
        and (a.is_remote_frame or bytes(a.data) == bytes(b.data))
    )


def test_format_examples() -> None:
    std = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\xab")
    ext = can.Message(arbitration_id=0x1404060A, data=bytes.fromhex("0003A03FF3FFDFC0"))
    assert format_slcan_frame(std) == b"t123201AB\r"
    assert format_slcan_frame(ext) == b"T1404060A80003A03FF3FFDFC0\r"
    assert format_slcan_frame(ext, timestamp_ms=0xEA5F).endswith(b"C0EA5F\r")
    rtr = can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=3)
    assert format_slcan_frame(rtr) == b"r7FF3\r"
    ertr = can.Message(arbitration_id=1, is_remote_frame=True, dlc=0)
    assert format_slcan_frame(ertr) == b"R000000010\r"


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(is_error_frame=True),
        can.Message(arbitration_id=1, is_fd=True, data=bytes(12)),
        can.Message(arbitration_id=0x800, is_extended_id=False),
        can.Message(arbitration_id=0x20000000),
        can.Message(arbitration_id=1, data=bytes(9)),
    ],
)
def test_format_rejects_what_slcan_cannot_carry(msg: can.Message) -> None:
    with pytest.raises(ValueError):
        format_slcan_frame(msg)


frames = st.one_of(
    st.builds(
        lambda i, d: can.Message(arbitration_id=i, is_extended_id=False, data=d),
        st.integers(0, 0x7FF),
        st.binary(max_size=8),
    ),
    st.builds(
        lambda i, d: can.Message(arbitration_id=i, is_extended_id=True, data=d),
        st.integers(0, 0x1FFFFFFF),
        st.binary(max_size=8),
    ),
    st.builds(
        lambda i, e, n: can.Message(
            arbitration_id=i & (0x1FFFFFFF if e else 0x7FF),
            is_extended_id=e,
            is_remote_frame=True,
            dlc=n,
        ),
        st.integers(0, 0x1FFFFFFF),
        st.booleans(),
        st.integers(0, 8),
    ),
)


@settings(max_examples=300, deadline=None)
@given(msg=frames, ts=st.one_of(st.none(), st.integers(0, 0xFFFF)))
def test_parse_format_round_trip(msg: can.Message, ts: int | None) -> None:
    line = format_slcan_frame(msg, ts)
    assert line.endswith(CR) and line.isascii()
    parsed = parse_slcan_line(line)
    assert parsed == SlcanFrame.from_message(msg, ts)
    assert parse_slcan_line(line[:-1]) == parsed  # CR optional
    assert isinstance(parsed, SlcanFrame)
    back = parsed.to_message()
    assert same_frame(back, msg)
    assert format_slcan_frame(back, ts) == line


near_miss = st.text(alphabet="tTrRSOCVNFZ0123456789ABCDEFabcdefxG_ +-\r\n\a", max_size=40)


@settings(max_examples=400, deadline=None)
@given(line=st.one_of(st.binary(max_size=40), near_miss.map(str.encode)))
def test_garbage_never_raises(line: bytes) -> None:
    parsed = parse_slcan_line(line)
    assert isinstance(parsed, SlcanFrame | SlcanCommand | SlcanMalformed)
    if isinstance(parsed, SlcanFrame):  # anything accepted as a frame re-formats identically
        ts = parsed.timestamp_ms
        body = line[:-1] if line.endswith(CR) else line
        assert format_slcan_frame(parsed.to_message(), ts).upper() == body.strip(b"\n").upper() + CR


frame_like = st.builds(
    lambda kind, ident, dlc, digits, cr: kind + ident + dlc + digits + cr,
    st.sampled_from([b"t", b"T", b"r", b"R", b"x"]),
    st.text(alphabet="0123456789ABCDEFabcdefG", min_size=0, max_size=10).map(str.encode),
    st.sampled_from([b"0", b"1", b"4", b"8", b"9", b""]),
    st.text(alphabet="0123456789abcdefABCDEF_ ", max_size=24).map(str.encode),
    st.sampled_from([b"", b"\r", b"\n", b"\r\n"]),
)


@settings(max_examples=3000, deadline=None)
@given(line=st.one_of(frame_like, near_miss.map(str.encode), st.binary(max_size=30)))
def test_fast_path_parses_as_the_strict_parser(line: bytes) -> None:
    """parse_slcan_line's regular-expression path gives what the strict parser gives, and
    the host's frame_message is the frame's to_message (or None where it is no frame)."""
    fast, strict = parse_slcan_line(line), _parse_strict(line)
    assert fast == strict
    msg = frame_message(line, 1.5)
    if msg is not None:
        assert isinstance(strict, SlcanFrame)
        assert same_frame(msg, strict.to_message(1.5)) and msg.timestamp == 1.5


@pytest.mark.parametrize(
    "line",
    [
        b"t12",  # too short
        b"t8000",  # 11-bit id out of range
        b"T200000000",  # 29-bit id out of range
        b"t1239",  # dlc 9
        b"t123201",  # too few data digits
        b"t12320102A",  # one stray character
        b"tG230",  # not hex
        b"t1_30",  # int(..., 16) would accept the underscore
        b"t 230",  # nor a space
        b"r12310",  # remote frames carry no data digits
        b"t123\x00",  # non-printable
        b"7",  # not a command letter
    ],
)
def test_malformed_lines(line: bytes) -> None:
    assert isinstance(parse_slcan_line(line), SlcanMalformed)


def test_commands_parse() -> None:
    assert parse_slcan_line(b"S8\r") == SlcanCommand("S", "8")
    assert parse_slcan_line(b"\r") == SlcanCommand("", "")
    assert parse_slcan_line(b"\nO\r") == SlcanCommand("O", "")


# ----------------------------------------------------------------------------- fixtures


def channel_name() -> str:
    return f"slcan-test-{uuid.uuid4().hex}"


@pytest.fixture
def rig() -> Iterator[tuple[SlcanPtyBridge, can.BusABC]]:
    """A started bridge on a fresh virtual channel, and a peer bus on the same channel."""
    channel = channel_name()
    twin = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=channel)
    bridge = SlcanPtyBridge(twin)
    bridge.start()
    try:
        yield bridge, peer
    finally:
        bridge.close()
        twin.shutdown()
        peer.shutdown()


@pytest.fixture
def idle_bridge() -> Iterator[tuple[SlcanPtyBridge, can.BusABC]]:
    """A bridge whose thread is not running, to drive ``handle_line`` directly."""
    channel = channel_name()
    twin = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=channel)
    bridge = SlcanPtyBridge(twin)
    try:
        yield bridge, peer
    finally:
        bridge.close()
        twin.shutdown()
        peer.shutdown()


def open_host(bridge: SlcanPtyBridge) -> can.BusABC:
    # sleep_after_open=0: python-can's slcan sleeps 2 s after opening the port by default.
    host = can.Bus(
        interface="slcan", channel=bridge.slave_path, bitrate=1_000_000, sleep_after_open=0
    )
    assert bridge.wait_until_open(2.0)
    return host


def read_lines(fd: int, count: int, timeout_s: float = 2.0) -> list[bytes]:
    """Read until ``count`` CR- or BELL-terminated replies arrived on a raw slave fd."""
    buf = b""
    deadline = time.monotonic() + timeout_s
    while buf.count(CR) + buf.count(BELL) < count and time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            buf += os.read(fd, 4096)
    out, cur = [], b""
    for byte in buf:
        cur += bytes([byte])
        if bytes([byte]) in (CR, BELL):
            out.append(cur)
            cur = b""
    return out


# ----------------------------------------------------------------------------- command set


def test_command_set_and_state_machine(idle_bridge: tuple[SlcanPtyBridge, can.BusABC]) -> None:
    bridge, peer = idle_bridge
    h = bridge.handle_line
    assert h(b"t1230") == BELL  # channel closed
    assert h(b"C") == BELL  # already closed
    assert h(b"F") == BELL  # flags only while open
    assert h(b"S9") == BELL and h(b"Sx") == BELL
    assert h(b"S6") == CR and bridge.bitrate == 500_000
    assert h(b"S8") == CR and bridge.bitrate == 1_000_000
    assert h(b"Z1") == CR and bridge.timestamps_enabled
    assert h(b"Z2") == BELL
    assert h(b"M00000000") == CR and h(b"mFFFFFFFF") == CR
    assert h(b"M12345678") == BELL  # the twin does not filter, so it refuses to pretend
    assert h(b"V") == b"V1013\r" and h(b"v") == b"v1013\r" and h(b"N") == b"NFR01\r"
    assert h(b"") == CR
    assert h(b"O") == CR and bridge.is_open and not bridge.listen_only
    assert h(b"O") == BELL and h(b"S4") == BELL and h(b"Z0") == BELL  # not while open
    assert h(b"F") == b"F00\r"
    assert h(b"T1404060A80003A03FF3FFDFC0") == CR
    got = peer.recv(1.0)
    assert got is not None and got.arbitration_id == 0x1404060A and got.is_extended_id
    assert bytes(got.data) == bytes.fromhex("0003A03FF3FFDFC0")
    assert h(b"r1232") == CR
    got = peer.recv(1.0)
    assert got is not None and got.is_remote_frame and got.dlc == 2
    assert h(b"t12320102ABCD") == BELL  # a host does not send timestamps
    assert h(b"X1") == BELL and h(b"d1230") == BELL  # unsupported: auto-poll, CAN FD
    assert h(b"\x00garbage\xff") == BELL
    assert h(b"C") == CR and not bridge.is_open
    assert h(b"L") == CR and bridge.listen_only
    assert h(b"t1230") == BELL  # listen-only cannot transmit
    s = bridge.stats
    assert s.frames_to_bus == 2 and s.malformed_lines == 1
    assert (s.lines, s.rejected_commands) == (30, 14)


def test_validation_and_lifecycle() -> None:
    channel = channel_name()
    twin = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        with pytest.raises(ValueError, match="serial_number"):
            SlcanPtyBridge(twin, serial_number="TOO-LONG")
        with pytest.raises(ValueError, match="poll_interval_s"):
            SlcanPtyBridge(twin, poll_interval_s=0)
        with SlcanPtyBridge(twin) as bridge:
            assert bridge.slave_path.startswith("/dev/")
            with pytest.raises(RuntimeError, match="already"):
                bridge.start()
            bridge.stop()
            bridge.stop()
            bridge.start()  # restartable until closed
        bridge.close()  # second close is harmless
        with pytest.raises(RuntimeError, match="closed"):
            bridge.start()
    finally:
        twin.shutdown()


# ----------------------------------------------------------------------------- through the pty


def test_python_can_slcan_bus_both_directions(rig: tuple[SlcanPtyBridge, can.BusABC]) -> None:
    bridge, peer = rig
    host = open_host(bridge)
    try:
        assert bridge.bitrate == 1_000_000
        sent = can.Message(arbitration_id=0x1404060A, data=bytes.fromhex("0003A03FF3FFDFC0"))
        host.send(sent)
        got = peer.recv(2.0)
        assert got is not None and same_frame(got, sent)

        for msg in (
            can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
            can.Message(arbitration_id=0x1F0A0B0C, data=b""),
            can.Message(arbitration_id=0x456, is_extended_id=False, is_remote_frame=True, dlc=4),
        ):
            peer.send(msg)
            rx = host.recv(2.0)
            assert rx is not None and same_frame(rx, msg), (rx, msg)
        assert host.get_version(1.0) == (10, 13)
        assert host.get_serial_number(1.0) == "FR01"
    finally:
        host.shutdown()
    deadline = time.monotonic() + 2.0
    while bridge.is_open and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not bridge.is_open  # shutdown sent C
    assert bridge.stats.frames_to_bus == 1 and bridge.stats.frames_from_bus == 3
    assert bridge.stats.malformed_lines == 0


def test_raw_pty_timestamps_garbage_and_dropping(rig: tuple[SlcanPtyBridge, can.BusABC]) -> None:
    bridge, peer = rig
    fd = os.open(bridge.slave_path, os.O_RDWR | os.O_NOCTTY)
    try:
        peer.send(can.Message(arbitration_id=1))  # channel closed: dropped, not queued
        os.write(fd, b"\x00\xff\xfegarbage\rt12\r" + b"x" * 100)  # 2 bad lines + overlong junk
        assert read_lines(fd, 3) == [BELL, BELL, BELL]
        os.write(fd, b"\rZ1\rS8\rO\r")
        assert read_lines(fd, 4) == [CR] * 4
        assert bridge.wait_until_open(1.0)
        peer.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\xaa"))
        (line,) = read_lines(fd, 1)
        parsed = parse_slcan_line(line)
        assert isinstance(parsed, SlcanFrame)
        assert (parsed.arbitration_id, parsed.data) == (0x42, b"\xaa")
        assert parsed.timestamp_ms is not None and 0 <= parsed.timestamp_ms < 60_000
        os.write(fd, b"F\rC\r")
        assert read_lines(fd, 2) == [b"F00\r", CR]
    finally:
        os.close(fd)
    s = bridge.stats
    assert s.malformed_lines == 3 and s.frames_dropped == 1 and s.frames_from_bus == 1


CHILD = r"""
import sys
import can

bus = can.Bus(interface="slcan", channel=sys.argv[1], bitrate=1000000, sleep_after_open=0)
try:
    print("READY", flush=True)
    msg = bus.recv(timeout=5.0)
    if msg is None:
        print("TIMEOUT", flush=True)
    else:
        print(f"{msg.arbitration_id:08X} {msg.is_extended_id} {msg.data.hex()}", flush=True)
        reply = can.Message(arbitration_id=msg.arbitration_id + 1, data=bytes(msg.data[::-1]))
        bus.send(reply)
finally:
    bus.shutdown()
"""


def test_cross_process_link(rig: tuple[SlcanPtyBridge, can.BusABC]) -> None:
    bridge, peer = rig
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, bridge.slave_path],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for out_line in proc.stdout:
            lines.put(out_line.strip())

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        assert lines.get(timeout=10.0) == "READY"
        assert bridge.wait_until_open(5.0)
        peer.send(can.Message(arbitration_id=0x1404060A, data=bytes.fromhex("0003A03FF3FFDFC0")))
        assert lines.get(timeout=5.0) == "1404060A True 0003a03ff3ffdfc0"
        reply = peer.recv(5.0)
        assert reply is not None and reply.arbitration_id == 0x1404060B
        assert bytes(reply.data) == bytes.fromhex("C0DFFFF33FA00300")
        assert proc.wait(timeout=10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=2.0)
        if proc.stderr is not None:
            proc.stderr.close()
        if proc.stdout is not None:
            proc.stdout.close()
