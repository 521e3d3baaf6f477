"""Devices for tests of the loop and the live runner: an IMU fed from a queue, no probes, ESCs
that record every command. They go through the driver contract (drivers.base) like any other."""

from __future__ import annotations

import asyncio

from drivers.base import EscBank, ImuDriver, MonotonicClock, ProbeArray
from drivers.samples import EscTelemetry, ImuSample, ProbeSample

LEVEL = (0.0, 0.0, 0.0, 1.0)


class QueueImu(ImuDriver):
    """``push()`` one sample; the loop reads them in order."""

    driver_name = "test-queue"

    def __init__(self, clock: MonotonicClock, *, device_clock: bool = False) -> None:
        super().__init__("imu", clock)
        self.q: asyncio.Queue[ImuSample] = asyncio.Queue()
        self.seq = 0
        self.device_clock = device_clock
        """Stamp samples with a device time (the host time); else -1, no device clock."""

    def push(self, omega: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.seq += 1
        now = self.clock.now_ns()
        # A real gyro is never bit-exact twice (the rig treats a frozen IMU as stuck).
        w = (omega[0] + 1e-6 * (self.seq % 7), omega[1], omega[2])
        dev = now if self.device_clock else -1
        self.q.put_nowait(ImuSample(now, self.seq, dev, LEVEL, w, (0.0, 0.0, 9.8)))

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    async def _read_internal(self) -> ImuSample:
        return await self.q.get()


class DirectImu(QueueImu):
    """A :class:`QueueImu` that hands samples to the loop's ``on_sample`` when it is set, as
    the VN-100 driver does from its reader callback (``delivers_directly``)."""

    driver_name = "test-direct"
    delivers_directly = True

    def push(self, omega: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        super().push(omega)
        if self.on_sample is not None:
            self._deliver(self.q.get_nowait())

    def sample_waiting(self) -> bool:
        return not self.q.empty()


class NoProbes(ProbeArray):
    driver_name = "test-none"

    def __init__(self, clock: MonotonicClock) -> None:
        super().__init__("probes", clock, 0)

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    def _poll_internal(self) -> list[ProbeSample]:
        return []


class RecordingEscs(EscBank):
    """Four ESCs that report healthy telemetry and keep every command in ``sent``."""

    driver_name = "test-rec"

    def __init__(self, clock: MonotonicClock) -> None:
        super().__init__("escs", clock)
        self.sent: list[tuple[float, float, float, float]] = []

    async def _open_internal(self) -> None:
        pass

    async def _close_internal(self) -> None:
        pass

    def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None:
        self.sent.append(thrust_N)

    def _poll_internal(self) -> list[EscTelemetry]:
        now = self.clock.now_ns()
        return [EscTelemetry(now, i, 12000.0, 16.0, 1.0, 300.0, 0) for i in range(4)]
