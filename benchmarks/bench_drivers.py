"""Per-frame costs of the device drivers: the paths that run once per sample or command.

* VN-100: bytes of one binary frame (78 B, fields 0x0331) -> ImuSample, through the stream
  parser, as the driver's reader callback does it; also per frame when a read brings 8.
* DroneCAN: the CAN frames of one RawAirData (3 frames) / esc.Status (3 frames) transfer ->
  ProbeSample / EscTelemetry, through the drivers' reassembly and decoding.
* RawCommand: a thrust tuple (N) -> thrust curve -> the can.Message list of one broadcast.
* A poll of an empty in-process CAN bus (``recv(timeout=0)``, as the lockstep readers and the
  SLCAN bridge drain it), python-can's VirtualBus and drivers.virtualcan.FastVirtualBus side
  by side, with their ratio.

No I/O is timed: the bytes and frames are prepared in memory. Run
``python -m benchmarks.bench_drivers``.
"""

from __future__ import annotations

import asyncio
import functools
from itertools import cycle

from benchmarks.common import time_call
from drivers.base import ManualClock
from drivers.dronecan.codec import EscStatus, RawAirData
from drivers.dronecan.drivers import DroneCanEscs, DroneCanProbes
from drivers.dronecan.twins import encode_esc_status, encode_raw_air_data
from drivers.vectornav.driver import ImuFrameDecoder
from drivers.vectornav.protocol import MASK_USUAL, encode_common

GEOMETRY_NODE_IDS = (20, 21, 22, 23)


class _Probe:
    def __init__(self, name: str, node_id: int) -> None:
        self.name = name
        self.node_id = node_id


def _vn_frames(n: int) -> list[bytes]:
    return [
        encode_common(
            {
                "time_startup_ns": 1_250_000 * k,
                "quaternion_xyzw": (0.1, 0.2, 0.3, 0.927),
                "angular_rate_rad_s": (0.01 * k, -0.02, 0.03),
                "accel_m_s2": (0.1, -0.2, -9.8),
                "imu_accel_m_s2": (0.1, -0.2, -9.8),
                "imu_gyro_rad_s": (0.01, -0.02, 0.03),
            },
            MASK_USUAL,
        )
        for k in range(n)
    ]


def bench_vn() -> list[str]:
    dec = ImuFrameDecoder()
    one = cycle(_vn_frames(64))
    t = [0]

    def feed_one() -> None:
        t[0] += 1_250_000
        dec.feed(next(one), t[0])

    burst = b"".join(_vn_frames(8))

    def feed_burst() -> None:
        t[0] += 10_000_000
        dec.feed(burst, t[0])

    # The parser's path for the same reads (the whole-frame path off): what a read of one
    # frame cost before ImuFrameDecoder decoded it without a VnFrame.
    ref = ImuFrameDecoder()
    ref.parser.take_whole = lambda data: None  # type: ignore[method-assign]

    def feed_one_parser() -> None:
        t[0] += 1_250_000
        ref.feed(next(one), t[0])

    whole = time_call("VN-100 frame bytes -> ImuSample (1 per read)", feed_one, n=20000)
    parsed = time_call("  the same through the parser (VnFrame)", feed_one_parser, n=20000)
    lines = [
        whole.line(),
        parsed.line(),
        f"{'  = the whole-frame path, speed-up':<44} {parsed.median_us / whole.median_us:9.2f}x",
    ]
    b = time_call("VN-100 8 frames per read -> 8 ImuSample", feed_burst, n=5000)
    lines.append(b.line())
    lines.append(f"{'  = per frame':<44} median {b.median_us / 8:9.2f} us")
    assert dec.bad_events == 0 and dec.incomplete == 0
    assert ref.bad_events == 0 and ref.incomplete == 0
    return lines


def bench_can() -> list[str]:
    clock = ManualClock(0)
    geometry = tuple(_Probe(f"p{i}", n) for i, n in enumerate(GEOMETRY_NODE_IDS))
    probes = DroneCanProbes("probes", clock, DroneCanProbes.Config(), geometry)
    escs = DroneCanEscs("escs", clock, DroneCanEscs.Config())
    air = [
        encode_raw_air_data(
            RawAirData(differential_pressure_Pa=12.5, static_air_temperature_K=293.15), 20, tid
        )
        for tid in range(32)
    ]
    status = [
        encode_esc_status(EscStatus(1, 0, 16.2, 3.5, 301.0, 12000, 40), 31, tid)
        for tid in range(32)
    ]
    air_cycle, status_cycle = cycle(air), cycle(status)

    def air_once() -> None:
        out = probes.decode_frames(next(air_cycle), 0)
        assert out

    def status_once() -> None:
        out = escs.decode_frames(next(status_cycle), 0)
        assert out

    thrust = (1.1, 1.2, 1.3, 1.4)
    return [
        time_call("RawAirData 3 frames -> ProbeSample", air_once, n=20000).line(),
        time_call("esc.Status 3 frames -> EscTelemetry", status_once, n=20000).line(),
        time_call(
            "RawCommand thrust (N) -> [can.Message]", lambda: escs.encode_command(thrust), n=20000
        ).line(),
        *bench_command_write(),
    ]


def bench_command_write() -> list[str]:
    """The loop's command, thrust to the SLCAN write (to /dev/null, so only our work is
    timed): the driver's per-tick path (an identifier and 8 bytes, no can.Message) against
    the frames of ``encode_command`` through ``SharedCanBus.send``, its path before."""
    escs = DroneCanEscs(
        "escs", ManualClock(0), DroneCanEscs.Config(interface="slcan", channel="/dev/null")
    )
    asyncio.run(escs.open())
    try:
        bus = escs.bus
        assert bus is not None
        thrust = (1.1, 1.2, 1.3, 1.4)
        escs.command(thrust)  # the first one also sends the NodeStatus
        old = time_call(
            "command, [can.Message] -> SLCAN write",
            lambda: bus.send(escs.encode_command(thrust)),
            n=20000,
        )
        new = time_call("command, (id, data) -> SLCAN write", lambda: escs.command(thrust), n=20000)
        assert escs.send_failures == 0
    finally:
        asyncio.run(escs.close())
    return [
        old.line(),
        new.line(),
        f"{'  = the per-tick path, speed-up':<44} {old.median_us / new.median_us:9.2f}x",
    ]


def bench_virtual_poll() -> list[str]:
    import uuid

    from can.interfaces.virtual import VirtualBus

    from drivers.virtualcan import FastVirtualBus

    lines = []
    medians = []
    for cls in (VirtualBus, FastVirtualBus):
        bus = cls(channel=f"bench-poll-{uuid.uuid4().hex}")
        try:
            poll = functools.partial(bus.recv, 0.0)
            t = time_call(f"{cls.__name__}.recv(timeout=0), empty", poll, n=20000)
        finally:
            bus.shutdown()
        lines.append(t.line())
        medians.append(t.median_us)
    ratio = medians[0] / medians[1]
    lines.append(f"  empty poll, VirtualBus / FastVirtualBus (median): {ratio:.1f}x")
    return lines


def run() -> list[str]:
    return [*bench_vn(), *bench_can(), *bench_virtual_poll()]


if __name__ == "__main__":
    for line in run():
        print(line)
