"""CAN received between ticks: the DroneCAN drivers on an SLCAN adapter name its descriptor
(drivers.base.Device.readable_fds), the Loop groups the callbacks by descriptor, and the
real-time runner calls them when the descriptor is readable, so a probe sample is decoded (and
stamped) when it arrives, not in the next tick."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np

from control.probes import ProbeModel
from drivers.base import ManualClock
from drivers.canbus import CanBusPool
from drivers.dronecan.drivers import DroneCanEscs, DroneCanProbes
from drivers.twins import WireTwins
from rig.config import _default_probes
from rig.runtime import Loop
from sim.params import StandParams
from sim.sensors import SensorsConfig
from sim.stand import InitialCondition, Stand

GEOMETRY = _default_probes()


def _twins(clock: ManualClock) -> WireTwins:
    world = Stand(
        StandParams(),
        InitialCondition(axis_angle_deg=(1.0, 0.0, 0.0, 5.0)),
        sensors=SensorsConfig(ideal=True),
        probes=tuple(ProbeModel.from_geometry(g) for g in GEOMETRY),
        rng=np.random.default_rng(1),
        rotor_model="static",
    )
    world.hold()
    return WireTwins(
        probe_options=DroneCanProbes.Config(),
        esc_options=DroneCanEscs.Config(),
        probe_geometry=GEOMETRY,
        world=world,
        clock=clock,
        rng=np.random.default_rng(1),
        slcan=True,
    )


async def _slcan_drivers(
    clock: ManualClock, twins: WireTwins
) -> tuple[DroneCanProbes, DroneCanEscs, CanBusPool]:
    """The DroneCAN probes and ESCs on the twins' SLCAN port, open, the bridge up."""
    path = twins.slcan_path
    assert path is not None
    pool = CanBusPool()
    cfg: dict[str, Any] = {"interface": "slcan", "channel": path}
    probes = DroneCanProbes("probes", clock, DroneCanProbes.Config(**cfg), GEOMETRY, pool=pool)
    escs = DroneCanEscs("escs", clock, DroneCanEscs.Config(**cfg), pool=pool)
    assert probes.readable_fds() == [] and escs.readable_fds() == []  # not open yet
    await probes.open()
    await escs.open()
    assert twins.slcan is not None and twins.slcan.wait_until_open(5.0)
    return probes, escs, pool


async def test_slcan_drivers_share_one_descriptor_and_decode_on_arrival() -> None:
    clock = ManualClock(0)
    twins = _twins(clock)
    try:
        probes, escs, pool = await _slcan_drivers(clock, twins)
        (fd_p, call_p), (fd_e, call_e) = probes.readable_fds()[0], escs.readable_fds()[0]
        assert fd_p == fd_e  # one adapter, one bus
        loop = Loop.__new__(Loop)  # only readable_fds is under test
        loop.probes, loop.escs = probes, escs
        assert loop.readable_fds() == {fd_p: [call_p, call_e]}
        # A frame from the twin makes the descriptor readable; the callback decodes it.
        aloop = asyncio.get_running_loop()
        hits: list[int] = []

        def on_readable() -> None:
            hits.append(clock.now_ns())
            for call in (call_p, call_e):
                call()

        aloop.add_reader(fd_p, on_readable)
        try:
            deadline = time.monotonic() + 10.0
            while all(s is None for s in probes._latest):
                assert time.monotonic() < deadline, "no probe sample decoded by the reader"
                clock.advance(1_250_000)
                twins.step()
                await asyncio.sleep(0.002)
        finally:
            aloop.remove_reader(fd_p)
        assert hits
        stamped = [s.t_ns for s in probes._latest if s is not None]
        assert min(stamped) >= hits[0]  # stamped by the reader's call, on arrival
        await probes.close()
        await escs.close()
        assert len(pool) == 0
    finally:
        twins.close()


async def test_virtual_bus_drivers_have_no_descriptor() -> None:
    clock = ManualClock(0)
    pool = CanBusPool()
    cfg: dict[str, Any] = {"interface": "virtual", "channel": "readable-fds-test"}
    probes = DroneCanProbes("probes", clock, DroneCanProbes.Config(**cfg), GEOMETRY, pool=pool)
    await probes.open()
    try:
        assert probes.readable_fds() == []  # python-can's virtual bus: polled in the tick
    finally:
        await probes.close()


async def test_can_decoding_waits_behind_a_tick_whose_imu_sample_is_in() -> None:
    """A CAN reader that becomes ready while an IMU sample waits for its tick decodes after
    the tick (which was woken first), not between the sample and its command; otherwise at
    once; each receive is followed by the Loop's fusion of what it brought. After the run has
    ended, a reader that was waiting does nothing."""
    from rig.live import _Receivers

    aloop = asyncio.get_running_loop()
    order: list[str] = []
    waiting = [False]
    rx = _Receivers(aloop, lambda: waiting[0], lambda: order.append("fuse"))
    rx.on_readable([lambda: order.append("decode now")])
    assert order == ["decode now", "fuse"] and rx.deferred == 0

    # The IMU sample is in and its tick's task has been woken (scheduled) already.
    waiting[0] = True
    tick = aloop.create_future()
    tick.add_done_callback(lambda _f: order.append("tick"))
    aloop.call_soon(tick.set_result, None)
    await asyncio.sleep(0)  # the tick's wake-up is now queued
    rx.on_readable([lambda: order.append("decode after")])
    assert rx.deferred == 1 and order == ["decode now", "fuse"]
    await asyncio.sleep(0.01)
    assert order == ["decode now", "fuse", "tick", "decode after", "fuse"]

    rx.on_readable([lambda: order.append("too late")])
    rx.active = False
    await asyncio.sleep(0.01)
    assert order == ["decode now", "fuse", "tick", "decode after", "fuse"]


def _vn_frame(rate_rad_s: tuple[float, float, float]) -> bytes:
    """A VN-100 binary frame with Quaternion, AngularRate and Accel: what a sample needs."""
    from drivers.vectornav.protocol import encode_common

    quat_rate_accel = (1 << 4) | (1 << 5) | (1 << 8)
    fields = {"quaternion_xyzw": (0, 0, 0, 1), "angular_rate_rad_s": rate_rad_s}
    return encode_common({**fields, "accel_m_s2": (0, 0, -9.81)}, quat_rate_accel)


def test_the_vectornav_driver_says_when_a_sample_waits() -> None:
    import os

    from drivers.vectornav.driver import VectorNavImu

    frame = _vn_frame((0, 0, 0))
    imu = VectorNavImu("imu", ManualClock(0), VectorNavImu.Config(port="/dev/null"))
    r, w = os.pipe()
    try:
        os.set_blocking(r, False)
        imu._fd = r
        assert not imu.sample_waiting()
        os.write(w, frame[:10])
        imu._on_readable()  # part of a frame: nothing yet
        assert not imu.sample_waiting()
        os.write(w, frame[10:])
        imu._on_readable()
        assert imu.sample_waiting()
        imu._queue.popleft()  # what read() does
        assert not imu.sample_waiting()
    finally:
        imu._fd = None
        os.close(r)
        os.close(w)


def test_an_imu_frame_that_arrives_during_a_can_burst_is_ticked_before_the_rest() -> None:
    """Before each reader's call (and before the fusion) the receivers read an IMU frame
    that arrived meanwhile: delivered directly, its tick runs there, between the calls,
    instead of after the whole burst; nothing arrived, nothing is read."""
    from rig.live import _Receivers

    order: list[str] = []
    arrived: list[str] = []  # an IMU frame on the port, read by the next take

    def take() -> bool:
        if not arrived:
            return False
        order.append(arrived.pop())  # the tick, from the IMU driver's reader
        return True

    def probes() -> None:
        order.append("probes")
        arrived.append("tick")  # came in while the probes decoded

    aloop = asyncio.new_event_loop()
    try:
        rx = _Receivers(aloop, lambda: False, lambda: order.append("fuse"), take)
        rx.on_readable([probes, lambda: order.append("escs")])
        assert order == ["probes", "tick", "escs", "fuse"]
        assert rx.imu_reads_before_can == 1 and rx.deferred == 0
        order.clear()
        rx.on_readable([lambda: order.append("escs")])
        assert order == ["escs", "fuse"] and rx.imu_reads_before_can == 1
    finally:
        aloop.close()


async def test_a_queued_imu_sample_read_during_a_burst_puts_the_rest_behind_its_tick() -> None:
    """A driver that queues its samples for read(): once the frame read between two calls is
    queued, the remaining calls wait for the tick it woke (once: the resumed calls do not
    wait again, even if nobody has read the sample yet)."""
    from rig.live import _Receivers

    aloop = asyncio.get_running_loop()
    order: list[str] = []
    queued: list[bool] = [False]
    arrived = [False]
    tick = aloop.create_future()
    tick.add_done_callback(lambda _f: order.append("tick"))

    def take() -> bool:
        if not arrived[0]:
            return False
        arrived[0] = False
        queued[0] = True
        tick.set_result(None)  # the reader wakes the tick's task (scheduled now)
        return True

    def probes() -> None:
        order.append("probes")
        arrived[0] = True

    rx = _Receivers(aloop, lambda: queued[0], lambda: order.append("fuse"), take)
    rx.on_readable([probes, lambda: order.append("escs")])
    assert order == ["probes"] and rx.imu_reads_before_can == 1 and rx.deferred == 1
    await asyncio.sleep(0.01)
    assert order == ["probes", "tick", "escs", "fuse"]  # the sample is still queued


def test_the_vectornav_driver_reads_a_waiting_frame_on_request() -> None:
    """take_waiting reads what is on the port (a sample completes and is delivered as by the
    reader callback) and says whether there was anything; an empty port is left alone. The
    reader callback the event loop still runs for the readiness take_waiting consumed finds
    an empty port, whose read gives b"" (a tty with VMIN = VTIME = 0, as pyserial sets it):
    not the end of file of a device that is gone."""
    import os
    import termios
    import tty

    from drivers.vectornav.driver import VectorNavImu

    frame = _vn_frame((0.1, 0, 0))
    imu = VectorNavImu("imu", ManualClock(0), VectorNavImu.Config(port="/dev/null"))
    got: list[Any] = []
    assert not imu.take_waiting()  # not open: no port
    master, port = os.openpty()
    try:
        tty.setraw(port)
        attrs = termios.tcgetattr(port)
        attrs[6][termios.VMIN] = 0
        attrs[6][termios.VTIME] = 0
        termios.tcsetattr(port, termios.TCSANOW, attrs)
        os.set_blocking(port, False)
        imu._fd = port
        imu.on_sample = got.append
        assert not imu.take_waiting() and got == []
        os.write(master, frame)
        time.sleep(0.05)  # through the pty
        assert imu.take_waiting()
        assert len(got) == 1 and got[0].omega_B_rad_s[0] == np.float32(0.1)
        imu._on_readable()  # the event loop's call for the readiness consumed above
        assert imu.stats.port_losses == 0 and imu._fd == port
        assert not imu.take_waiting() and len(got) == 1
        os.write(master, frame)
        time.sleep(0.05)
        imu._on_readable()  # the ordinary path
        assert len(got) == 2 and imu.stats.port_losses == 0
    finally:
        imu._fd = None
        os.close(port)
        os.close(master)


def test_a_bus_poll_lets_a_tick_in_between_its_frames_and_reads_nothing_nested() -> None:
    """drivers.canbus.SharedCanBus.between_frames: called after every BETWEEN_EVERY frames
    of a poll; a poll from inside it (the tick's own polls) returns 0 and takes nothing off
    the interface, so the frames dispatched so far are the subscriptions' and the rest
    follow, in order."""
    import can

    from drivers.canbus import SharedCanBus

    tx = can.Bus(interface="virtual", channel="between-frames-test")
    rx = can.Bus(interface="virtual", channel="between-frames-test")
    try:
        shared = SharedCanBus(("virtual", "between-frames-test"), rx, 1_000_000)
        sub = shared.subscribe(None)
        for i in range(10):
            tx.send(can.Message(arbitration_id=0x100 + i, is_extended_id=True, data=[i]))
        seen: list[list[int]] = []

        def between() -> None:
            assert shared.poll() == 0
            seen.append([m.data[0] for m in sub.drain()])

        shared.between_frames = between
        assert shared.poll() == 10
        assert seen == [[0, 1, 2, 3], [4, 5, 6, 7]]  # SharedCanBus.BETWEEN_EVERY = 4
        assert [m.data[0] for m in sub.drain()] == [8, 9]
        shared.between_frames = None
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x100, is_extended_id=True, data=[i]))
        assert shared.poll() == 5 and len(seen) == 2
    finally:
        tx.shutdown()
        rx.shutdown()


async def test_a_tick_between_the_frames_of_a_burst_leaves_its_transfers_whole() -> None:
    """The DroneCAN drivers over the twins' SLCAN port: a tick that runs between a burst's
    frames polls the probes and the ESCs (nested polls) and decodes what was dispatched so
    far; the poll it interrupted decodes the rest. Every probe and ESC comes through and no
    transfer is broken."""
    clock = ManualClock(0)
    twins = _twins(clock)
    try:
        probes, escs, _pool = await _slcan_drivers(clock, twins)
        bus = probes.bus
        assert bus is not None and bus is escs.bus
        for _ in range(24):  # 30 ms: three probe bursts, ESC status, node status
            clock.advance(1_250_000)
            twins.step()
        await asyncio.sleep(0.1)  # the twin's bridge writes them to the port
        ticks: list[int] = []

        def tick() -> None:
            ticks.append(sum(s is not None for s in probes.latest()))
            escs.telemetry()

        bus.between_frames = tick
        probes.latest()
        escs.telemetry()
        assert len(ticks) >= 3
        assert ticks[-1] >= 1  # the tick saw samples decoded from the frames before it
        assert all(s is not None for s in probes.received())
        assert all(t is not None for t in escs.telemetry())
        for link in (probes._link, escs._link):
            st = link.decoder.stats
            assert (st.crc_errors, st.malformed, st.toggle_errors, st.missing_start) == (0,) * 4
        bus.between_frames = None
        await probes.close()
        await escs.close()
    finally:
        twins.close()


def test_the_receivers_read_an_imu_frame_between_a_bursts_frames_while_the_run_lasts() -> None:
    """_Receivers.between_frames reads the IMU only inside a reader's call, never inside the
    tick that read starts (which polls the buses itself), and not after the run."""
    from rig.live import _Receivers

    pending: list[int] = []  # IMU frames on the port
    depth = [0]
    nested_takes = [0]

    def take() -> bool:
        if depth[0]:
            nested_takes[0] += 1
        if not pending:
            return False
        pending.pop()
        depth[0] += 1
        rx.between_frames()  # the tick's own poll of a bus
        depth[0] -= 1
        return True

    aloop = asyncio.new_event_loop()
    try:
        rx = _Receivers(aloop, lambda: False, lambda: None, take)
        pending.append(1)
        rx.between_frames()  # not inside a reader's call: a tick's own poll
        assert pending == [1] and rx.imu_reads_before_can == 0
        pending.clear()

        def reader() -> None:  # a poll: two frames arrive during its burst
            pending.extend((1, 1))
            rx.between_frames()
            assert rx.armed  # armed again once the tick is done

        rx.on_readable([reader])
        # one read between the frames, one before the fusion (after the reader's call)
        assert pending == [] and rx.imu_reads_before_can == 2 and not rx.armed
        assert nested_takes == [0]
        rx.active = False  # the run ended: the devices are closing, nothing is read
        pending.append(1)
        rx.on_readable([rx.between_frames])
        assert pending == [1] and rx.imu_reads_before_can == 2
    finally:
        aloop.close()
