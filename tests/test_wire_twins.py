"""The real drivers against their wire twins: VN-100 over a pty, DroneCAN on a virtual bus,
fault injection, the shared bus, SLCAN to another process. Lockstep (ManualClock) throughout."""

from __future__ import annotations

import asyncio
import math
import os
import queue
import select
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import AsyncIterator, Callable
from dataclasses import replace
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from control.probes import ProbeModel
from drivers.base import ManualClock
from drivers.canbus import CanBusPool, CanConfig
from drivers.dronecan.codec import (
    PRIORITY_HIGH,
    EscStatus,
    NodeStatus,
    RawAirData,
    RawCommand,
    decode_transfer_reference,
    encode,
    raw_command_data,
)
from drivers.dronecan.drivers import DroneCanEscs, DroneCanProbes, ThrustCurve
from drivers.dronecan.twins import (
    AirDataNodeTwin,
    encode_esc_status,
    encode_node_status,
    encode_raw_air_data,
)
from drivers.errors import ConfigError, DeviceTimeout, DriverIOError, DriverUnavailable
from drivers.registry import DeviceContext
from drivers.samples import ImuSample
from drivers.twins import BusFaultsConfig, ImuTwinFaults, NodeFaultsConfig, TwinFaults, WireTwins
from drivers.vectornav.driver import VectorNavImu
from drivers.vectornav.protocol import MASK_USUAL, BinaryOutputConfig, build_error
from drivers.vectornav.pty import PtyLink
from rig import schema
from rig.config import ProbeGeometry, _default_probes
from sim.params import StandParams
from sim.sensors import SensorsConfig
from sim.stand import InitialCondition, Stand

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT_NS = 1_250_000  # 800 Hz
GEOMETRY = _default_probes()  # node ids 20..23


class Rig:
    """A held Stand, WireTwins and the wire drivers, stepped in lockstep on a ManualClock."""

    def __init__(
        self,
        *,
        imu: VectorNavImu.Config | None = None,
        probes: DroneCanProbes.Config | None = None,
        escs: DroneCanEscs.Config | None = None,
        geometry: tuple[Any, ...] = GEOMETRY,
        faults: TwinFaults | None = None,
        seed: int = 1,
        slcan: bool = False,
    ) -> None:
        self.clock = ManualClock(0)
        self.geometry = geometry
        self.world = Stand(
            StandParams(),
            InitialCondition(axis_angle_deg=(1.0, 1.0, 0.0, 30.0)),
            sensors=SensorsConfig(ideal=True),
            probes=tuple(ProbeModel.from_geometry(g) for g in geometry),
            rng=np.random.default_rng(seed),
            rotor_model="static",
        )
        self.world.hold()
        self.twins = WireTwins(
            imu_options=imu,
            probe_options=probes,
            esc_options=escs,
            probe_geometry=geometry,
            world=self.world,
            clock=self.clock,
            rng=np.random.default_rng(seed),
            faults=faults,
            slcan=slcan,
        )
        self.pool = CanBusPool()
        t = self.twins
        self.imu = VectorNavImu("imu", self.clock, t.imu_options) if imu else None
        self.probes = (
            DroneCanProbes("probes", self.clock, t.probe_options, geometry, pool=self.pool)
            if probes
            else None
        )
        self.escs = (
            DroneCanEscs("escs", self.clock, t.esc_options, pool=self.pool) if escs else None
        )

    async def open(self) -> Rig:
        for dev in (self.imu, self.probes, self.escs):
            if dev is not None:
                await dev.open()
        return self

    def advance(self, n: int = 1) -> None:
        for _ in range(n):
            self.world.advance(DT_NS * 1e-9)
            self.clock.advance(DT_NS)

    async def tick(self) -> ImuSample | None:
        """One step: twins, IMU read (None on timeout), probe/ESC polls, plant step."""
        self.twins.step()
        sample = None
        if self.imu is not None:
            try:
                sample = await self.imu.read()
            except DeviceTimeout:
                sample = None
        if self.probes is not None:
            self.probes.latest()
        if self.escs is not None:
            self.escs.telemetry()
        self.advance()
        return sample

    async def run(self, n: int) -> list[ImuSample | None]:
        return [await self.tick() for _ in range(n)]

    async def close(self) -> None:
        for dev in (self.imu, self.probes, self.escs):
            if dev is not None:
                await dev.close()
        self.twins.close()
        assert len(self.pool) == 0


@pytest.fixture
async def make_rig() -> AsyncIterator[Callable[..., Any]]:
    rigs: list[Rig] = []

    async def make(**kw: Any) -> Rig:
        rig = Rig(**kw)
        rigs.append(rig)
        return await rig.open()

    yield make
    for rig in rigs:
        await rig.close()


FAST_IMU = VectorNavImu.Config(timeout_s=0.02, reconnect_backoff_s=0.01)


# ------------------------------------------------------------------------------ config selection


def test_twin_configs_are_rewritten_and_refused_outside_dry_runs() -> None:
    ctx = DeviceContext(clock=ManualClock(0), probe_geometry=GEOMETRY)
    for cls in (VectorNavImu, DroneCanProbes, DroneCanEscs):
        with pytest.raises(DriverUnavailable, match="'twin' is only available in dry runs"):
            cls.from_config("dev", cls.Config(), ctx)  # type: ignore[attr-defined]
    rig = Rig(imu=VectorNavImu.Config(), probes=DroneCanProbes.Config(), escs=DroneCanEscs.Config())
    try:
        t = rig.twins
        assert t.imu_options.port == t.imu_port and os.path.islink(t.imu_port)
        assert t.probe_options.interface == t.esc_options.interface == "virtual"
        assert t.probe_options.channel == t.esc_options.channel == t.channel
        assert t.options_for("escs") is t.esc_options
        real = VectorNavImu.Config(port="/dev/ttyUSB7")
        other = WireTwins(
            imu_options=real, world=rig.world, clock=rig.clock, rng=np.random.default_rng(0)
        )
        assert other.imu_options is real and other.imu_port is None and other.channel is None
        other.close()
    finally:
        rig.twins.close()
    assert not os.path.exists(t.imu_port)


def test_config_validation_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"devices\.imu\.rate_divisor: must be <= 800"):
        schema.load(VectorNavImu.Config, {"rate_divisor": 801}, "devices.imu")
    with pytest.raises(ConfigError, match=r"devices\.escs\.esc_node_ids: must list 4"):
        schema.load(DroneCanEscs.Config, {"esc_node_ids": [30, 31]}, "devices.escs")
    with pytest.raises(
        ConfigError, match=r"devices\.probes\.channel: required for interface 'slcan'"
    ):
        schema.load(DroneCanProbes.Config, {"interface": "slcan"}, "devices.probes")
    with pytest.raises(ConfigError, match=r"devices\.probes\.bitrate: must be one of"):
        schema.load(DroneCanProbes.Config, {"bitrate": 999}, "devices.probes")
    faults = schema.load(
        TwinFaults,
        {"imu": {"garbage_probability": 0.1}, "probes": {"nodes": [21], "silent": True}},
        "twins.faults",
    )
    assert faults.imu.garbage_probability == 0.1 and faults.probes.applies_to(21)
    assert not faults.probes.applies_to(20)
    with pytest.raises(ConfigError, match=r"twins\.faults\.bus\.bus_of_at_s: unknown key"):
        schema.load(TwinFaults, {"bus": {"bus_of_at_s": 1.0}}, "twins.faults")


# ------------------------------------------------------------------------------------ VN-100


async def test_vn_driver_configures_the_twin_and_reads_800_hz(make_rig: Any) -> None:
    rig = await make_rig(imu=VectorNavImu.Config())
    emu = rig.twins.emulator
    assert emu.binary_output == BinaryOutputConfig(1, 1, MASK_USUAL)
    assert emu.ascii_output_type == 0  # register 6 written: the factory $VNYMR stream is off
    samples = await rig.run(800)
    assert all(s is not None for s in samples)
    assert [s.seq for s in samples] == list(range(1, 801))
    assert [s.t_ns for s in samples] == [k * DT_NS for k in range(800)]
    truth = rig.world.imu_reading()
    last = samples[-1]
    assert last.device_time_ns == 799 * DT_NS
    assert last.quaternion_xyzw == pytest.approx(truth.quaternion_xyzw, abs=1e-6)
    assert last.accel_B_m_s2 == pytest.approx(truth.accel_B_m_s2, abs=1e-5)
    h = rig.imu.health()
    assert h.good == 800 and h.bad == 0 and h.rate_hz == pytest.approx(800.0)
    assert rig.twins.emulator.stats.frames_sent == 800


async def test_vn_divisor_two_gives_400_hz(make_rig: Any) -> None:
    rig = await make_rig(imu=VectorNavImu.Config(rate_divisor=2, timeout_s=0.02))
    got = []
    for _ in range(200):  # two twin steps per read: the loop runs at 400 Hz
        rig.twins.step()
        rig.advance()
        got.append(await rig.tick())
    assert all(s is not None for s in got)
    assert rig.imu.health().rate_hz == pytest.approx(400.0)


async def test_garbage_and_corrupted_frames_are_counted_and_the_stream_recovers(
    make_rig: Any,
) -> None:
    rig = await make_rig(imu=FAST_IMU)
    f = rig.twins.imu_faults
    f.garbage_probability = 0.1
    f.corrupt_probability = 0.05
    f.truncate_probability = 0.02
    samples = await rig.run(400)
    stats = rig.twins.emulator.stats
    lost = stats.frames_corrupted + stats.frames_truncated
    assert stats.garbage_bytes > 0 and lost > 5
    h = rig.imu.health()
    got = sum(s is not None for s in samples)
    assert got == h.good
    assert 400 - got <= lost  # a damaged frame is lost, never a good one next to it
    assert h.bad >= 0.8 * lost  # each damaged frame or garbage run is a bad event
    assert "CRC failures" in h.detail
    f.garbage_probability = f.corrupt_probability = f.truncate_probability = 0.0
    bad = h.bad
    after = await rig.run(100)
    assert all(s is not None for s in after)
    assert rig.imu.health().bad == bad
    seqs = [s.seq for s in samples + after if s is not None]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


async def test_imu_timeout_raises_device_timeout(make_rig: Any) -> None:
    rig = await make_rig(imu=FAST_IMU)
    await rig.run(10)
    rig.twins.disconnect_imu("silent")
    rig.twins.step()
    rig.advance()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"no frame from .* within 20 ms"):
        await rig.imu.read()
    assert 0.015 < time.monotonic() - t0 < 0.5
    rig.twins.reconnect_imu()
    assert all(s is not None for s in await rig.run(20))


async def test_unplugged_port_is_reopened_and_counted(make_rig: Any) -> None:
    rig = await make_rig(imu=FAST_IMU)
    await rig.run(20)
    rig.twins.disconnect_imu("unplug")
    assert not os.path.exists(rig.twins.imu_port)
    for _ in range(5):  # EOF noticed, reopen fails: the path is gone
        assert await rig.tick() is None
    assert not rig.imu.connected and rig.imu.stats.port_losses == 1
    assert "port lost" in rig.imu.health().detail or "reconnecting" in rig.imu.health().detail
    rig.twins.reconnect_imu(power_cycle=True)  # it comes back with binary output off
    assert rig.twins.emulator.binary_output is None
    deadline = time.monotonic() + 5.0
    streak = 0
    while streak < 50:
        assert time.monotonic() < deadline, "the driver did not recover"
        streak = streak + 1 if await rig.tick() is not None else 0
    h = rig.imu.health()
    assert h.reconnects == 1 and rig.imu.connected
    assert rig.twins.emulator.binary_output == BinaryOutputConfig(1, 1, MASK_USUAL)


async def test_vn_open_errors_are_one_clear_line() -> None:
    clock = ManualClock(0)
    missing = VectorNavImu("imu", clock, VectorNavImu.Config(port="/dev/flowrig-no-such-port"))
    with pytest.raises(DriverUnavailable, match="port not found"):
        await missing.open()
    with PtyLink() as mute:  # a serial port where nothing answers
        imu = VectorNavImu("imu", clock, VectorNavImu.Config(port=mute.device_path))
        with pytest.raises(
            DriverUnavailable, match=r"no reply from .*wrong baud rate or not a VectorNav"
        ):
            await imu.open()
    with PtyLink() as link:  # a device that rejects everything
        stop = threading.Event()

        def nak() -> None:
            while not stop.is_set():
                if link.read_available():
                    link.write(build_error(7))
                stop.wait(0.002)

        th = threading.Thread(target=nak)
        th.start()
        try:
            imu = VectorNavImu("imu", clock, VectorNavImu.Config(port=link.device_path))
            with pytest.raises(DriverUnavailable, match=r"\$VNERR INVALID_PARAMETER \(07\)"):
                await imu.open()
        finally:
            stop.set()
            th.join()


def test_permission_error_mapping(monkeypatch: pytest.MonkeyPatch) -> None:
    import serial

    from drivers.vectornav import driver as vn

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise serial.SerialException(13, "could not open port /dev/ttyUSB0: Permission denied")

    monkeypatch.setattr(vn.serial, "Serial", refuse)
    imu = VectorNavImu("imu", ManualClock(0), VectorNavImu.Config(port="/dev/ttyUSB0"))
    with pytest.raises(DriverUnavailable, match=r"permission denied \(add the user to dialout\?\)"):
        imu._open_port()


# ------------------------------------------------------------------------------------ probes


GEOM_SHUFFLED = (
    ProbeGeometry("fore", (1.0, 0.0, 0.0), (0.0, 0.0, 0.05), 1.0, 41),
    ProbeGeometry("aft", (-1.0, 0.0, 0.0), (0.0, 0.0, 0.05), 1.0, 17),
    ProbeGeometry("left", (0.0, 1.0, 0.0), (0.0, 0.0, 0.05), 1.0, 99),
)


async def test_probe_driver_maps_node_ids_to_probes(make_rig: Any) -> None:
    rig = await make_rig(probes=DroneCanProbes.Config(), geometry=GEOM_SHUFFLED)
    rig.world.probe_dp = lambda: (12.5, -3.25, 0.75)  # type: ignore[method-assign]
    stranger = AirDataNodeTwin(55, 0, rate_hz=100.0)  # a node that is no configured probe
    twin_bus = rig.twins._bus
    for _ in range(80):
        await rig.tick()
        for f in stranger.step(rig.clock.now_ns(), _Cache((99.0,))):
            twin_bus.send(f)
    latest = rig.probes.latest()
    assert [s.differential_pressure_Pa for s in latest] == [12.5, -3.25, 0.75]
    assert [s.probe for s in latest] == [0, 1, 2]
    assert all(s.temperature_K == pytest.approx(293.15, abs=0.13) for s in latest)
    assert all(s.t_ns <= rig.clock.now_ns() for s in latest)
    assert rig.probes.probe_rates_hz() == pytest.approx((100.0, 100.0, 100.0))
    assert rig.probes.foreign_frames >= 9
    assert "unknown node(s) 55" in rig.probes.health().detail
    assert rig.probes.health().bad == 0


class _Cache:
    def __init__(self, dp: tuple[float, ...]) -> None:
        self._dp = dp

    def probe_dp(self) -> tuple[float, ...]:
        return self._dp


async def test_missing_temperature_defaults_with_a_note(make_rig: Any) -> None:
    rig = await make_rig(probes=DroneCanProbes.Config())
    for node in rig.twins.air_nodes:
        node.temperature_K = math.nan
    await rig.run(20)
    assert all(s.temperature_K == 293.15 for s in rig.probes.latest())
    assert "293.15 K assumed" in rig.probes.health().detail


async def test_node_status_is_watched_and_a_silent_node_shows_in_health(make_rig: Any) -> None:
    rig = await make_rig(probes=DroneCanProbes.Config())
    await rig.run(900)  # > 1 s: a second NodeStatus from every node
    watch = rig.probes.node_watch
    assert watch.node_status(20) is not None and watch.node_status(20).uptime_sec == 1
    assert rig.probes.health().detail.startswith("nodes 20, 21, 22, 23 ok")
    rig.twins.air_nodes[2].health = NodeStatus.HEALTH_WARNING
    rig.twins.air_nodes[1].faults.silent = True
    seq_aft = rig.probes.latest()[1].seq
    await rig.run(800)
    detail = rig.probes.health().detail
    assert "node 21 (aft) silent" in detail and "node 22 (left) WARNING OPERATIONAL" in detail
    latest = rig.probes.latest()
    assert latest[1].seq == seq_aft  # nothing new from the silent probe
    assert rig.clock.now_ns() - latest[0].t_ns <= 10_000_000
    assert watch.silent(rig.clock.now_ns()) == [21]


async def test_corrupted_and_dropped_can_transfers_are_rejected(make_rig: Any) -> None:
    faults = TwinFaults(
        probes=NodeFaultsConfig(nodes=(20,), corrupt_probability=0.3, drop_probability=0.2)
    )
    rig = await make_rig(probes=DroneCanProbes.Config(), faults=faults)
    rig.world.probe_dp = lambda: (5.0, 6.0, 7.0, 8.0)  # type: ignore[method-assign]
    values = set()
    for _ in range(800):
        await rig.tick()
        s = rig.probes.latest()[0]
        if s is not None:
            values.add(s.differential_pressure_Pa)
    node = rig.twins.air_nodes[0]
    assert node.stats.corrupted > 10 and node.stats.dropped > 10
    assert values == {5.0}  # a corrupted transfer never yields a wrong value
    st = rig.probes._link.decoder.stats
    assert st.crc_errors + st.missing_start + st.toggle_errors >= node.stats.corrupted
    assert rig.probes.health().bad >= node.stats.corrupted
    assert rig.twins.air_nodes[1].stats.corrupted == 0  # only node 20 was configured


async def test_can_error_frames_are_counted(make_rig: Any) -> None:
    faults = TwinFaults(bus=BusFaultsConfig(error_frame_probability=0.5))
    rig = await make_rig(probes=DroneCanProbes.Config(), faults=faults)
    await rig.run(100)
    n = rig.twins.can_stats.error_frames
    assert 25 < n < 75
    h = rig.probes.health()
    assert h.bad == n and "CAN error frames" in h.detail
    assert all(s is not None for s in rig.probes.latest())


# -------------------------------------------------------------------------------------- ESCs


async def test_thrust_commands_reach_the_world_and_the_escs_stop_on_timeout(make_rig: Any) -> None:
    rig = await make_rig(escs=DroneCanEscs.Config())
    esc = rig.escs
    thrust = (0.5, 1.0, 1.5, 2.0)
    for _ in range(40):
        rig.twins.step()
        esc.command(thrust)
        rig.advance()
    curve = ThrustCurve()
    expect = [rig.world.speed_for_thrust(curve.thrust(curve.command(t))) for t in thrust]
    assert rig.world.speed_cmd_rad_s == pytest.approx(expect, rel=1e-9)
    assert expect == pytest.approx([rig.world.speed_for_thrust(t) for t in thrust], rel=2e-3)
    assert esc.last_raw_command == tuple(curve.command(t) for t in thrust)
    # The host dies: no more commands. The ESCs keep the setpoint until their timeout.
    for _ in range(70):  # 87.5 ms < 100 ms
        rig.twins.step()
        rig.advance()
    assert min(rig.world.speed_cmd_rad_s) > 0.0
    for _ in range(20):
        rig.twins.step()
        rig.advance()
    assert rig.world.speed_cmd_rad_s == [0.0, 0.0, 0.0, 0.0]
    assert [n.timeouts for n in rig.twins.esc_nodes] == [1, 1, 1, 1]
    esc.command(thrust)  # commands resume: so do the motors
    rig.twins.step()
    assert rig.world.speed_cmd_rad_s == pytest.approx(expect)
    esc.stop()
    rig.twins.step()
    assert rig.world.speed_cmd_rad_s == [0.0, 0.0, 0.0, 0.0]
    assert esc.last_raw_command == (0, 0, 0, 0)


def test_thrust_curve_edges() -> None:
    c = ThrustCurve(full_thrust_N=2.6, min_command=400)
    assert c.command(0.0) == 0 and c.command(-1.0) == 0 and c.command(math.nan) == 0
    assert c.command(1e-9) == 400 and c.command(2.6) == 8191 and c.command(50.0) == 8191
    assert c.thrust(0) == 0.0 and c.thrust(8191) == pytest.approx(2.6)
    with pytest.raises(ValueError):
        ThrustCurve(full_thrust_N=0.0)


@given(st.floats(0.05, 2.6), st.floats(0.05, 2.6))
def test_thrust_curve_is_monotonic_and_inverts(a: float, b: float) -> None:
    c = ThrustCurve()
    lo, hi = min(a, b), max(a, b)
    assert c.command(lo) <= c.command(hi)
    assert c.thrust(c.command(a)) == pytest.approx(a, rel=2e-3, abs=1e-4)


async def test_esc_telemetry_arrives_by_index(make_rig: Any) -> None:
    rig = await make_rig(escs=DroneCanEscs.Config())
    for _ in range(200):
        rig.twins.step()
        rig.escs.command((1.0, 1.2, 1.4, 1.6))
        rig.escs.telemetry()
        rig.advance()
    tel = rig.escs.telemetry()
    assert [t.index for t in tel] == [0, 1, 2, 3]
    rpm = [w * 60.0 / (2.0 * math.pi) for w in rig.world.rotor_speed_rad_s]
    assert [t.rpm for t in tel] == pytest.approx(rpm, abs=30.0)  # one 20 ms period of lag
    assert tel[0].voltage_V == pytest.approx(16.8, rel=0.01)
    assert tel[0].temperature_K == 300.0 and tel[3].current_A > tel[0].current_A > 0.0
    assert rig.escs.health().detail.startswith("nodes 30, 31, 32, 33 ok")
    assert rig.escs.health().bad == 0


async def test_bus_off_on_the_twin_side_is_counted_not_raised(make_rig: Any) -> None:
    rig = await make_rig(probes=DroneCanProbes.Config(), escs=DroneCanEscs.Config())
    esc, probes = rig.escs, rig.probes

    async def steps(n: int) -> None:
        for _ in range(n):
            rig.twins.step()
            esc.command((1.0, 1.0, 1.0, 1.0))
            probes.latest()
            esc.telemetry()
            rig.advance()

    await steps(100)
    assert min(rig.world.speed_cmd_rad_s) > 0
    rig.twins.bus_off_for(0.5)
    await steps(400)  # nothing raised out of the polls or the commands
    assert rig.twins.bus_off_active
    assert probes.health().bad >= 390 and "CAN error frames" in probes.health().detail
    assert esc.send_failures > 50 and "send failures" in esc.health().detail
    assert rig.world.speed_cmd_rad_s == [0.0, 0.0, 0.0, 0.0]  # ESC timeout: motors stopped
    assert probes.health().last_age_s > 0.4
    await steps(100)
    assert not rig.twins.bus_off_active
    assert min(rig.world.speed_cmd_rad_s) > 0
    assert probes.health().last_age_s < 0.02 and esc.health().last_age_s < 0.03


# ------------------------------------------------------------------------------- shared bus


async def test_probes_and_escs_share_one_bus() -> None:
    pool = CanBusPool()
    channel = f"test-share-{uuid.uuid4().hex[:8]}"
    clock = ManualClock(0)
    pc = DroneCanProbes.Config(interface="virtual", channel=channel)
    probes = DroneCanProbes("probes", clock, pc, GEOMETRY, pool=pool)
    escs = DroneCanEscs(
        "escs", clock, DroneCanEscs.Config(interface="virtual", channel=channel), pool=pool
    )
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        await probes.open()
        await escs.open()
        assert probes.bus is escs.bus and probes.bus.refs == 2 and len(pool) == 1
        node = AirDataNodeTwin(20, 0)
        for f in node.step(0, _Cache((4.0,))):
            peer.send(f)
        for f in encode_esc_status(EscStatus(2, 0, 16.0, 1.0, 300.0, 9000, 10), 32, 0):
            peer.send(f)
        assert escs.telemetry()[2] is not None  # this poll also drains the probes' frames
        assert probes.latest()[0].differential_pressure_Pa == 4.0
        bad_rate = DroneCanEscs.Config(interface="virtual", channel=channel, bitrate=500_000)
        with pytest.raises(DriverUnavailable, match="already open at 1000000 bit/s"):
            pool.acquire(bad_rate, who="x")
        await probes.close()
        assert len(pool) == 1 and escs.bus is not None and not escs.bus.closed
        escs.command((0.1, 0.1, 0.1, 0.1))
        frames = [peer.recv(1.0), peer.recv(1.0)]  # the RawCommand and our NodeStatus
        assert {(f.arbitration_id >> 8) & 0xFFFF for f in frames} == {1030, 341}
        await escs.close()
        stop = peer.recv(1.0)  # close() sends zeros
        assert stop is not None and bytes(stop.data[:-1]) == bytes(7)
        assert len(pool) == 0
    finally:
        await probes.close()
        await escs.close()
        peer.shutdown()


async def test_the_escs_command_goes_out_as_encode_gives_it_without_a_message() -> None:
    """The per-tick path (SharedCanBus.send_frame; FastSlcanBus.send_data on SLCAN) puts on
    the wire what encode() gives for the RawCommand, on an SLCAN port byte for byte, and the
    raw-frame tap sees the frame."""
    import tty

    from drivers.canbus import TxFrame
    from drivers.slcan import format_slcan_frame

    master, slave = os.openpty()
    tty.setraw(master)
    pool = CanBusPool()
    cfg = DroneCanEscs.Config(interface="slcan", channel=os.ttyname(slave))
    escs = DroneCanEscs("escs", ManualClock(0), cfg, pool=pool)
    seen: list[tuple[str, Any]] = []

    def wire() -> bytes:
        got = b""
        while select.select([master], [], [], 0.2)[0]:
            got += os.read(master, 4096)
        return got

    try:
        await escs.open()
        assert wire().startswith(b"C\r")  # the adapter's set-up: close, bit rate, open
        assert escs.bus is not None
        escs.bus.tap = lambda direction, f: seen.append((direction, f))
        expected = b""
        for k, thrust in enumerate([(0.1, 0.2, 0.3, 0.4), (0.0, 2.6, 9.0, 1.3)] * 20):
            escs.command(thrust)
            cmd = escs.last_raw_command
            assert cmd == tuple(cfg.curve.command(t) for t in thrust)
            (f,) = encode(RawCommand(cmd), cfg.local_node_id, k, PRIORITY_HIGH)
            expected += format_slcan_frame(f)
            ours = [fr for d, fr in seen if d == "tx" and isinstance(fr, TxFrame)]
            assert len(ours) == k + 1  # the command's; NodeStatus goes as a can.Message
            assert (ours[-1].arbitration_id, ours[-1].data) == (f.arbitration_id, bytes(f.data))
        got = wire()
        # NodeStatus goes out from the first command on (once a second of the ESC clock)
        status = [
            ln + b"\r" for ln in got.split(b"\r") if ln and (int(ln[1:9], 16) >> 8) & 0xFFFF == 341
        ]
        assert len(status) == 1
        assert got.replace(status[0], b"") == expected
        assert escs.bus.stats.frames_tx == 41 and escs.send_failures == 0
    finally:
        await escs.close()
        os.close(master)
        os.close(slave)


def test_slcan_send_data_refuses_what_slcan_cannot_carry() -> None:
    from drivers.slcan_host import FastSlcanBus

    bus = FastSlcanBus("/dev/null")
    try:
        bus.send_data(0x1FFFFFFF, bytes(8))  # the largest identifier, a full frame
        with pytest.raises(can.CanOperationError, match="identifier 0x20000000 with 0 data"):
            bus.send_data(0x20000000, b"")
        with pytest.raises(can.CanOperationError, match="with 9 data bytes"):
            bus.send_data(0x123, bytes(9))
    finally:
        bus.shutdown()


async def test_a_command_frame_the_interface_refuses_is_counted_not_raised() -> None:
    channel = f"test-refuse-{uuid.uuid4().hex[:8]}"
    escs = DroneCanEscs(
        "escs",
        ManualClock(0),
        DroneCanEscs.Config(interface="virtual", channel=channel),
        pool=CanBusPool(),
    )
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        await escs.open()
        bus = escs.bus
        assert bus is not None
        escs.command((0.5, 0.5, 0.5, 0.5))
        f = peer.recv(1.0)
        assert f is not None and bytes(f.data) == raw_command_data(escs.last_raw_command, 0)

        def refuse(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("transmit buffer full")

        bus.bus.send = refuse  # type: ignore[method-assign]
        escs.command((0.5, 0.5, 0.5, 0.5))  # the loop goes on; the failure is counted
        assert escs.send_failures >= 1 and bus.stats.send_errors >= 1
        assert "transmit buffer full" in bus.stats.last_error
        bus._shutdown()
        with pytest.raises(DriverIOError, match="is closed"):
            bus.send_frame(0x123, b"\x00")
    finally:
        await escs.close()
        peer.shutdown()


async def test_can_open_errors_carry_python_can_s_reason() -> None:
    cfg = DroneCanProbes.Config(interface="slcan", channel="/dev/flowrig-no-adapter")
    probes = DroneCanProbes("probes", ManualClock(0), cfg, GEOMETRY, pool=CanBusPool())
    with pytest.raises(
        DriverUnavailable, match="cannot open CAN bus slcan:/dev/flowrig-no-adapter"
    ) as err:
        await probes.open()
    assert "port not found" in err.value.hint
    bogus = CanConfig(interface="nosuchcan", channel="x")
    with pytest.raises(DriverUnavailable, match="Unknown interface"):
        CanBusPool().acquire(bogus, who="probes")


# ----------------------------------------------------------------------- encoders, determinism


@given(
    st.integers(0, 31),
    st.integers(0, 2**32 - 1),
    st.floats(-100.0, 100.0),
    st.integers(-(2**17), 2**17 - 1),
    st.integers(0, 127),
)
def test_fast_encoders_decode_with_the_reference_library(
    index: int, errors: int, x: float, rpm: int, pct: int
) -> None:
    esc = EscStatus(index, errors, x, -x, 300.0 + x, rpm, pct)
    ref = decode_transfer_reference(encode_esc_status(esc, 33, 7)).msg
    assert isinstance(ref, EscStatus)
    assert (ref.esc_index, ref.error_count, ref.rpm, ref.power_rating_pct) == (
        index,
        errors,
        rpm,
        pct,
    )
    assert ref.voltage_V == pytest.approx(x, rel=1e-3, abs=0.05)
    air = RawAirData(differential_pressure_Pa=x * 10, static_air_temperature_K=293.15)
    got = decode_transfer_reference(encode_raw_air_data(air, 20, 31)).msg
    assert isinstance(got, RawAirData)
    assert got.differential_pressure_Pa == np.float32(x * 10) and math.isnan(got.static_pressure_Pa)
    ns = NodeStatus(errors, pct & 3, pct >> 4, pct & 7, rpm & 0xFFFF)
    assert decode_transfer_reference(encode_node_status(ns, 20, 3)).msg == ns


def _capture(seed: int, steps: int) -> tuple[list[tuple[int, bytes]], bytes]:
    faults = TwinFaults(
        probes=NodeFaultsConfig(drop_probability=0.1, corrupt_probability=0.1),
        escs=NodeFaultsConfig(latency_steps=3, corrupt_probability=0.1),
        bus=BusFaultsConfig(error_frame_probability=0.05),
    )
    faults = replace(
        faults, imu=replace(faults.imu, garbage_probability=0.2, corrupt_probability=0.1)
    )
    rig = Rig(
        imu=VectorNavImu.Config(),
        probes=DroneCanProbes.Config(),
        escs=DroneCanEscs.Config(),
        faults=faults,
        seed=seed,
    )
    listener = can.Bus(interface="virtual", channel=rig.twins.channel)
    fd = os.open(rig.twins.imu_port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.write(fd, b"$VNWRG,75,1,1,01,0331*XX\r\n")
        deadline = time.monotonic() + 2.0
        while rig.twins.emulator.binary_output is None:
            assert time.monotonic() < deadline
            time.sleep(0.001)
        serial_bytes = bytearray()

        def drain() -> int:
            n = 0
            while True:
                try:
                    chunk = os.read(fd, 65536)
                except BlockingIOError:
                    return n
                serial_bytes.extend(chunk)
                n += len(chunk)

        for _ in range(steps):
            rig.twins.step()
            rig.advance()
            drain()
        quiet_since = time.monotonic()
        while time.monotonic() - quiet_since < 0.05:  # the tty layer delivers asynchronously
            rig.twins._vn.link.flush()
            if drain():
                quiet_since = time.monotonic()
        assert rig.twins._vn.link.bytes_dropped == 0
        frames = []
        while (m := listener.recv(0)) is not None:
            frames.append((m.arbitration_id, bytes(m.data)))
        return frames, bytes(serial_bytes)
    finally:
        os.close(fd)
        listener.shutdown()
        rig.twins.close()


def test_same_seed_same_frames() -> None:
    a_can, a_vn = _capture(7, 400)
    b_can, b_vn = _capture(7, 400)
    c_can, _ = _capture(8, 400)
    assert len(a_can) > 300 and len(a_vn) > 400 * 70
    assert a_can == b_can and a_vn == b_vn
    assert a_can != c_can


# -------------------------------------------------------------------------------------- SLCAN

CHILD = r"""
import sys
import can
from drivers.dronecan.codec import Decoder
bus = can.Bus(interface="slcan", channel=sys.argv[1], bitrate=1_000_000, sleep_after_open=0)
try:
    print("READY", flush=True)
    dec = Decoder([1027])
    while True:
        msg = bus.recv(timeout=10.0)
        if msg is None:
            print("TIMEOUT", flush=True)
            break
        d = dec.feed(msg)
        if d is not None and d.source_node == 20:
            print(f"RawAirData {d.source_node} {d.msg.differential_pressure_Pa}", flush=True)
            break
finally:
    bus.shutdown()
"""


def test_slcan_bus_in_another_process_receives_the_twin_frames() -> None:
    rig = Rig(probes=DroneCanProbes.Config(), slcan=True)
    rig.world.probe_dp = lambda: (-7.5, 1.0, 2.0, 3.0)  # type: ignore[method-assign]
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, rig.twins.slcan_path],
        cwd=REPO,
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
        assert lines.get(timeout=15.0) == "READY"
        assert rig.twins.slcan.wait_until_open(5.0)
        deadline = time.monotonic() + 10.0
        while lines.empty():
            assert time.monotonic() < deadline, "no frame reached the slcan process"
            rig.twins.step()
            rig.advance()
            time.sleep(0.0005)
        assert lines.get() == "RawAirData 20 -7.5"
        assert proc.wait(timeout=10.0) == 0
        assert rig.twins.slcan.stats.frames_from_bus > 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=2.0)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
        rig.twins.close()


# ----------------------------------------------------------------------------------- realtime


def _ideal_stand() -> Stand:
    """The stand with ideal sensors and static rotors, for the realtime thread's tests."""
    return Stand(
        StandParams(),
        sensors=SensorsConfig(ideal=True),
        probes=tuple(ProbeModel.from_geometry(g) for g in GEOMETRY),
        rotor_model="static",
    )


async def test_realtime_twins_stream_on_the_wall_clock() -> None:
    from drivers.base import MonotonicClock

    clock = MonotonicClock()
    world = _ideal_stand()
    twins = WireTwins(
        imu_options=VectorNavImu.Config(),
        esc_options=DroneCanEscs.Config(),
        world=world,
        clock=clock,
        rng=np.random.default_rng(3),
    )
    pool = CanBusPool()
    imu = VectorNavImu("imu", clock, twins.imu_options)
    escs = DroneCanEscs("escs", clock, twins.esc_options, pool=pool)
    try:
        with pytest.raises(ValueError, match="wall clock"):
            WireTwins(
                world=world, clock=ManualClock(0), rng=np.random.default_rng(0)
            ).start_realtime()
        await imu.open()
        await escs.open()
        twins.start_realtime()
        t0 = time.monotonic()
        samples = [await imu.read() for _ in range(160)]  # 0.2 s at 800 Hz
        for _ in range(20):
            escs.command((1.0, 1.0, 1.0, 1.0))
            escs.telemetry()
            await asyncio.sleep(0.005)
        elapsed = time.monotonic() - t0
        assert 0.15 < elapsed < 2.0
        assert world.t_s > 0.2  # the thread advanced the stand
        assert [s.seq for s in samples] == list(range(1, 161))
        assert min(world.speed_cmd_rad_s) > 0
        twins.stop()
        assert not twins.running
    finally:
        await imu.close()
        await escs.close()
        twins.close()


def _realtime_imu_twins() -> tuple[WireTwins, VectorNavImu]:
    """VN-100 twins on the wall clock (an ideal stand) and the driver that reads them."""
    from drivers.base import MonotonicClock

    clock = MonotonicClock()
    twins = WireTwins(
        imu_options=VectorNavImu.Config(),
        world=_ideal_stand(),
        clock=clock,
        rng=np.random.default_rng(3),
    )
    return twins, VectorNavImu("imu", clock, twins.imu_options)


async def test_realtime_twins_note_when_each_imu_frame_was_written() -> None:
    # With imu_write_times, the VN-100 twin notes each frame's TimeStartup and the monotonic
    # time just before the write that completed it: every frame reaches the host after that
    # time. (A time taken after the write was, here, at times later than the host's read:
    # the twin's thread waited for the GIL the reading test held.)
    from array import array

    twins, imu = _realtime_imu_twins()
    twins.imu_write_times = array("q")
    got: list[tuple[int, int]] = []  # (TimeStartup, when the driver had handed the sample over)
    try:
        await imu.open()
        twins.start_realtime()
        for _ in range(80):
            s = await imu.read()
            got.append((s.device_time_ns, time.monotonic_ns()))
        twins.stop()
    finally:
        await imu.close()
        twins.close()
    written = np.frombuffer(twins.imu_write_times, np.int64).reshape(-1, 2)
    assert len(written) >= 80
    assert np.all(np.diff(written[:, 0]) == DT_NS)  # one row per frame, none missing
    assert np.all(np.diff(written[:, 1]) >= 0)
    at = dict(written.tolist())
    # (The sample's own stamp can be earlier than the write: the driver stamps the earlier
    # frames of one read back by their TimeStartup difference, ImuFrameDecoder.)
    assert all(at[dev] <= handed for dev, handed in got)


async def test_realtime_twins_give_up_the_cpu_after_each_imu_frame() -> None:
    # The pty hands a frame to the host in kernel work queued on the writer's CPU: the real-time
    # thread sleeps FRAME_YIELD_S right after each write, before the rest of its step. A
    # lockstep step (step() called directly) never sleeps.
    from drivers.twins import FRAME_YIELD_S

    twins, imu = _realtime_imu_twins()
    slept: list[tuple[float, int, int]] = []  # (how long, frames written, last write time)

    def sleep(s: float) -> None:
        emu = twins._emulator
        assert emu is not None and twins._vn is not None
        slept.append((s, emu.stats.frames_sent, twins._vn.link.last_write_ns))
        time.sleep(s)

    twins._sleep = sleep
    try:
        await imu.open()
        twins.step()
        assert slept == []
        twins.start_realtime()
        for _ in range(41):  # the first is the lockstep step's frame
            await imu.read()
        twins.stop()
    finally:
        await imu.close()
        twins.close()
    assert len(slept) >= 40
    assert all(s == FRAME_YIELD_S for s, _, _ in slept)
    frames = [n for _, n, _ in slept]
    assert frames == list(range(frames[0], frames[0] + len(frames)))  # once per frame
    writes = [w for _, _, w in slept]
    assert np.all(np.diff(writes) > 0)  # each after its own write


class _SlowRecordingStand:
    """A stand whose plant step takes most of a period, noting the stand time of each IMU read."""

    def __init__(self, stand: Stand, step_s: float) -> None:
        self._stand, self._step_s = stand, step_s
        self.read_at_s: list[float] = []

    def advance(self, dt: float) -> None:
        time.sleep(self._step_s)
        self._stand.advance(dt)

    def imu_reading(self) -> Any:
        self.read_at_s.append(self._stand.t_s)
        return self._stand.imu_reading()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stand, name)


async def test_realtime_twins_build_each_frame_from_the_stand_at_its_due_time() -> None:
    # The realtime thread advances the stand to the next frame's due time right after a step,
    # so a frame falls due with its sample ready and the plant's work never sits between the
    # two: the stand is at exactly k periods when frame k is built, however slow the plant.
    from drivers.base import MonotonicClock

    world = _SlowRecordingStand(_ideal_stand(), step_s=0.0008)
    clock = MonotonicClock()
    twins = WireTwins(
        imu_options=VectorNavImu.Config(), world=world, clock=clock, rng=np.random.default_rng(3)
    )
    imu = VectorNavImu("imu", clock, twins.imu_options)
    try:
        await imu.open()
        twins.start_realtime()
        samples = [await imu.read() for _ in range(80)]
        twins.stop()
        assert [s.seq for s in samples] == list(range(1, 81))
        reads = np.array(world.read_at_s)
        assert len(reads) >= 80
        periods = reads / (DT_NS * 1e-9)
        np.testing.assert_allclose(periods, np.round(periods), atol=1e-6)
        assert np.all(np.diff(np.round(periods)) >= 1)  # one reading per frame, in order
    finally:
        await imu.close()
        twins.close()


# ------------------------------------------------------------------ more faults, from config


async def test_scheduled_imu_disconnect_and_bus_off_from_the_fault_config(make_rig: Any) -> None:
    faults = TwinFaults(
        imu=ImuTwinFaults(disconnect_at_s=0.05, disconnect_for_s=0.05, disconnect_mode="silent"),
        bus=BusFaultsConfig(bus_off_at_s=0.1, bus_off_for_s=0.05),
    )
    rig = await make_rig(imu=FAST_IMU, probes=DroneCanProbes.Config(), faults=faults)
    got = [s is not None for s in await rig.run(200)]  # 0.25 s
    # frames 0..39 (< 50 ms), none while the cable is out, then back
    assert all(got[:40]) and not any(got[41:80]) and all(got[81:])
    assert rig.twins.can_stats.error_frames == 41  # 1 bus-off + 40 ACK error frames
    assert rig.probes.health().bad == 41
    assert all(s is not None for s in rig.probes.latest())


async def test_can_latency_and_stuck_values(make_rig: Any) -> None:
    rig = await make_rig(
        probes=DroneCanProbes.Config(),
        faults=TwinFaults(probes=NodeFaultsConfig(nodes=(21,), latency_steps=4)),
    )
    value = [1.0]
    rig.world.probe_dp = lambda: (value[0],) * 4  # type: ignore[method-assign]
    await rig.tick()  # t = 0: every node samples; node 21's frames leave 4 steps later
    first = rig.probes.latest()
    assert first[0] is not None and first[1] is None
    await rig.run(4)
    assert rig.probes.latest()[1].t_ns == 4 * DT_NS
    rig.twins.air_nodes[0].faults.stuck = True
    value[0] = 2.0
    await rig.run(16)
    latest = rig.probes.latest()
    assert latest[0].differential_pressure_Pa == 1.0  # stuck at the value before the fault
    assert latest[2].differential_pressure_Pa == 2.0
    assert latest[0].t_ns == latest[2].t_ns  # still streaming, just frozen
    with pytest.raises(ValueError):
        rig.twins.air_nodes[0].faults.latency_steps = -1
    with pytest.raises(AttributeError):
        rig.twins.air_nodes[0].faults.silnet = True  # type: ignore[attr-defined]


async def test_raw_command_transfer_ids_count_mod_32(make_rig: Any) -> None:
    rig = await make_rig(escs=DroneCanEscs.Config())
    listener = can.Bus(interface="virtual", channel=rig.twins.channel)
    try:
        for _ in range(40):
            rig.escs.command((0.5, 0.5, 0.5, 0.5))
        tids = []
        while (m := listener.recv(0)) is not None:
            if (m.arbitration_id >> 8) & 0xFFFF == 1030:
                assert m.arbitration_id & 0x7F == 100 and m.arbitration_id >> 24 == 8
                tids.append(m.data[-1] & 0x1F)
        assert tids == [k % 32 for k in range(40)]
    finally:
        listener.shutdown()


async def test_vn_port_is_exclusive_and_close_ends_a_pending_read(make_rig: Any) -> None:
    rig = await make_rig(imu=VectorNavImu.Config())
    second = VectorNavImu("imu2", rig.clock, rig.twins.imu_options)
    with pytest.raises(DriverUnavailable, match="port busy"):
        await second.open()
    pending = asyncio.create_task(rig.imu.read())
    await asyncio.sleep(0.01)
    await rig.imu.close()
    with pytest.raises(DriverIOError, match="closed while reading"):
        await pending
