"""drivers.virtualcan.FastVirtualBus delivers what python-can's VirtualBus delivers (its copy of
a frame is built field by field instead of by deepcopy)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.virtualcan import FastVirtualBus

_FIELDS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)
_names = itertools.count()


def _fields(m: can.Message) -> tuple[object, ...]:
    return tuple(getattr(m, f) for f in _FIELDS)


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"test-virtualcan-{next(_names)}"


frames = st.builds(
    lambda ext, ident, data, fd, brs, esi, t: can.Message(
        timestamp=t,
        arbitration_id=ident & (0x1FFFFFFF if ext else 0x7FF),
        is_extended_id=ext,
        data=data if fd else data[:8],
        is_fd=fd,
        bitrate_switch=brs and fd,
        error_state_indicator=esi and fd,
    ),
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.binary(max_size=64).filter(lambda b: len(b) <= 8 or len(b) in (12, 16, 20, 24, 32, 48, 64)),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.floats(0.0, 1e6, allow_nan=False),
)


@settings(max_examples=200, deadline=None)
@given(msgs=st.lists(frames, min_size=1, max_size=5), preserve=st.booleans())
def test_the_same_frames_as_the_virtual_bus(msgs: list[can.Message], preserve: bool) -> None:
    name = f"test-virtualcan-{next(_names)}"
    got = []
    for cls in (VirtualBus, FastVirtualBus):
        tx = cls(channel=name, preserve_timestamps=preserve)
        rx = VirtualBus(channel=name)
        try:
            for m in msgs:
                tx.send(m)
            out = [rx.recv(0) for _ in msgs]
            assert rx.recv(0) is None
        finally:
            tx.shutdown()
            rx.shutdown()
        assert all(o is not None for o in out)
        got.append([_fields(o) for o in out if o is not None])
    if preserve:
        assert got[0] == got[1]
    else:  # the time of sending: everything else the same
        assert [f[1:] for f in got[0]] == [f[1:] for f in got[1]]


def test_a_remote_and_an_error_frame(channel: str) -> None:
    tx, rx = FastVirtualBus(channel=channel, preserve_timestamps=True), VirtualBus(channel=channel)
    same = [f for f in _FIELDS if f not in ("channel", "is_rx")]
    try:
        for m in (
            can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4),
            can.Message(is_error_frame=True, timestamp=5.0),
        ):
            tx.send(m)
            r = rx.recv(0)
            assert r is not None and r.is_rx and r.channel == channel
            assert [getattr(r, f) for f in same] == [getattr(m, f) for f in same]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_every_receiver_gets_its_own_copy(channel: str) -> None:
    tx = FastVirtualBus(channel=channel, receive_own_messages=True)
    a, b = FastVirtualBus(channel=channel), VirtualBus(channel=channel)
    try:
        m = can.Message(arbitration_id=0x10, data=b"\x01\x02\x03")
        tx.send(m)
        ra, rb, own = a.recv(0), b.recv(0), tx.recv(0)
        assert ra is not None and rb is not None and own is not None
        assert ra.is_rx and rb.is_rx and not own.is_rx  # its own frame, reflected
        ra.data[0] = 0xFF
        assert rb.data == own.data == m.data == bytearray(b"\x01\x02\x03")
        # and the other way: the stock bus reaches the fast one
        b.send(can.Message(arbitration_id=0x11, data=b"\x09"))
        r = a.recv(0)
        assert r is not None and r.arbitration_id == 0x11 and r.data == bytearray(b"\x09")
    finally:
        for bus in (tx, a, b):
            bus.shutdown()


def test_a_full_receiver_is_an_error_as_on_the_virtual_bus(channel: str) -> None:
    full = VirtualBus(channel=channel, rx_queue_size=1)
    try:
        for cls in (VirtualBus, FastVirtualBus):
            tx = cls(channel=channel)
            try:
                tx.send(can.Message(arbitration_id=1), timeout=0)
                with pytest.raises(can.CanOperationError):
                    tx.send(can.Message(arbitration_id=2), timeout=0)
                assert full.recv(0) is not None and full.recv(0) is None
            finally:
                tx.shutdown()
    finally:
        full.shutdown()


def test_polls_of_an_empty_and_a_closed_bus_as_on_the_virtual_bus(channel: str) -> None:
    for cls in (VirtualBus, FastVirtualBus):
        rx, tx = cls(channel=channel), VirtualBus(channel=channel)
        try:
            assert rx.recv(0) is None
            tx.send(can.Message(arbitration_id=7))
            r = rx.recv(0)
            assert r is not None and r.arbitration_id == 7
            assert rx.recv(0) is None
            tx.send(can.Message(arbitration_id=8))
            r = rx.recv(0.5)  # a wait still waits for the queue
            assert r is not None and r.arbitration_id == 8
        finally:
            tx.shutdown()
        rx.shutdown()
        with pytest.raises(can.CanOperationError):
            rx.recv(0)


def test_polls_take_every_frame_another_thread_sends_in_order(channel: str) -> None:
    # The poll looks at the queue without its lock first: a frame put meanwhile is taken by
    # the next poll, none is lost or reordered.
    import threading
    import time

    rx, tx = FastVirtualBus(channel=channel), FastVirtualBus(channel=channel)
    n = 5000

    def send() -> None:
        for i in range(n):
            tx.send(can.Message(arbitration_id=i & 0x7FF, data=i.to_bytes(4, "little")))

    t = threading.Thread(target=send)
    got: list[int] = []
    try:
        t.start()
        deadline = time.monotonic() + 60.0
        while len(got) < n:
            assert time.monotonic() < deadline, f"{len(got)} of {n} frames taken"
            m = rx.recv(0)
            if m is not None:
                got.append(int.from_bytes(m.data, "little"))
        t.join()
        assert got == list(range(n)) and rx.recv(0) is None
    finally:
        rx.shutdown()
        tx.shutdown()
