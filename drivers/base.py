"""Device contracts: one per role (IMU, pressure probes, ESC bank).

Like python-can's ``BusABC``, the public methods here do the shared work — stamping from the
injected clock, counting good and bad frames, tracking rate and last-sample age — and each
implementation overrides only the ``_internal`` hooks that touch its transport. Lifecycle is an
async context manager; ``close()`` is safe to call twice.
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Protocol, Self

from drivers.errors import DriverIOError
from drivers.samples import EscTelemetry, ImuSample, ProbeSample

_INF = math.inf


class Clock(Protocol):
    """Source of host time in nanoseconds. Drivers never read the system clock themselves."""

    def now_ns(self) -> int: ...


class MonotonicClock:
    """Wall time (monotonic) for hardware and real-time dry runs."""

    def now_ns(self) -> int:
        return time.monotonic_ns()


class ManualClock:
    """Time set by its owner: the lockstep simulator advances it as it steps the plant."""

    __slots__ = ("t_ns",)

    def __init__(self, t_ns: int = 0) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns

    def advance(self, dt_ns: int) -> None:
        self.t_ns += dt_ns


@dataclass(frozen=True, slots=True)
class DeviceHealth:
    """A snapshot of a device's link quality."""

    name: str
    role: str
    driver: str
    is_open: bool
    rate_hz: float
    """Recent sample rate (exponentially weighted)."""
    last_age_s: float
    """Seconds since the last good sample; inf before the first."""
    good: int
    bad: int
    reconnects: int
    detail: str = ""


class Device(abc.ABC):
    """Shared lifecycle and health bookkeeping for every device role."""

    role: ClassVar[str] = "device"
    driver_name: ClassVar[str] = "abstract"
    _RATE_ALPHA: ClassVar[float] = 0.05
    raw_tap: Callable[[int, bytes], None] | None = None
    """Serial drivers call it with (t_ns, bytes) for every chunk read (raw logging); None: off."""

    def __init__(self, name: str, clock: Clock) -> None:
        self.name = name
        self.clock = clock
        self._open = False
        self._closed = False
        self._good = 0
        self._bad = 0
        self._reconnects = 0
        self._last_ns: int | None = None
        self._period_s = 0.0
        self._detail = ""

    def readable_fds(self) -> list[tuple[int, Callable[[], object]]]:
        """(file descriptor, callback) pairs for a real-time runner to call whenever the fd
        is readable, so that what arrives between ticks is received and decoded then, not in
        the next tick before its command. Empty (the default): polled in the tick only."""
        return []

    # --- lifecycle ----------------------------------------------------------------------
    async def open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.name}: cannot reopen a closed device")
        if not self._open:
            await self._open_internal()
            self._open = True

    async def close(self) -> None:
        """Release the device. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        was_open, self._open = self._open, False
        if was_open:
            await self._close_internal()

    @property
    def is_open(self) -> bool:
        return self._open

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @abc.abstractmethod
    async def _open_internal(self) -> None: ...

    @abc.abstractmethod
    async def _close_internal(self) -> None: ...

    # --- health -------------------------------------------------------------------------
    def _note_good(self, t_ns: int) -> None:
        if self._last_ns is not None and t_ns > self._last_ns:
            dt = (t_ns - self._last_ns) * 1e-9
            a = self._RATE_ALPHA
            self._period_s = dt if self._period_s == 0.0 else (1 - a) * self._period_s + a * dt
        self._last_ns = t_ns
        self._good += 1

    def _note_bad(self, n: int = 1, detail: str = "") -> None:
        self._bad += n
        if detail:
            self._detail = detail

    def _note_reconnect(self) -> None:
        self._reconnects += 1

    @property
    def reconnects(self) -> int:
        """Times the device was reopened after a loss."""
        return self._reconnects

    def health(self) -> DeviceHealth:
        now = self.clock.now_ns()
        age = float("inf") if self._last_ns is None else max(0.0, (now - self._last_ns) * 1e-9)
        rate = 1.0 / self._period_s if self._period_s > 0.0 else 0.0
        return DeviceHealth(
            name=self.name,
            role=self.role,
            driver=self.driver_name,
            is_open=self._open,
            rate_hz=rate,
            last_age_s=age,
            good=self._good,
            bad=self._bad,
            reconnects=self._reconnects,
            detail=self._detail,
        )


class ImuDriver(Device):
    """An attitude and rate sensor. ``read()`` returns the next sample, waiting for it.

    A driver that receives on its own (an event-loop reader: ``delivers_directly``) can
    instead hand each sample to ``on_sample`` from the callback that read it. The loop's tick
    then runs there, at once: a sample that wakes ``read()`` reaches its tick only in the
    event loop's next iteration, 29 us later at p50 and 67 us at p99 (measured in a real-time
    dry run here). While ``on_sample`` is set, samples do not queue and ``read()`` is not used.
    """

    role = "imu"
    delivers_directly: ClassVar[bool] = False

    def __init__(self, name: str, clock: Clock) -> None:
        super().__init__(name, clock)
        self._latest: ImuSample | None = None
        self.on_sample: Callable[[ImuSample], None] | None = None
        """Set by the loop (drivers with ``delivers_directly`` only); None: queue for read()."""

    def _deliver(self, sample: ImuSample) -> None:
        """Hand one new sample to ``on_sample`` (which must not raise), as read() would."""
        self._latest = sample
        self._note_good(sample.t_ns)
        assert self.on_sample is not None
        self.on_sample(sample)

    async def read(self) -> ImuSample:
        """The next sample; raises :class:`~drivers.errors.DeviceTimeout` if none arrives."""
        sample = await self._read_internal()
        self._latest = sample
        self._note_good(sample.t_ns)
        return sample

    def latest(self) -> ImuSample | None:
        return self._latest

    def sample_waiting(self) -> bool:
        """True while a received sample waits for :meth:`read` (the next tick's). Drivers
        that receive between reads say so; the default knows of none."""
        return False

    def take_waiting(self) -> bool:
        """Read what waits on the port now, if anything does, as the driver's own reader
        would (with ``on_sample`` set, a completed sample's tick runs from here); True if it
        read. For a caller about to do other work on the same thread (decoding a CAN burst),
        so that an IMU frame that arrived meanwhile is not left waiting behind it. The
        default has no port to look at."""
        return False

    @abc.abstractmethod
    async def _read_internal(self) -> ImuSample: ...


class ProbeArray(Device):
    """The fore/aft differential-pressure probes; sampled asynchronously to the loop."""

    role = "probes"

    def __init__(self, name: str, clock: Clock, n_probes: int) -> None:
        super().__init__(name, clock)
        self.n_probes = n_probes
        self._latest: list[ProbeSample | None] = [None] * n_probes
        self._period_each: list[float] = [0.0] * n_probes

    def latest(self) -> tuple[ProbeSample | None, ...]:
        """The newest sample of every probe (None where none arrived yet). Never blocks."""
        a = self._RATE_ALPHA
        for s in self._poll_internal():
            if 0 <= s.probe < self.n_probes:
                prev = self._latest[s.probe]
                if prev is not None and s.t_ns > prev.t_ns:
                    dt = (s.t_ns - prev.t_ns) * 1e-9
                    p = self._period_each[s.probe]
                    self._period_each[s.probe] = dt if p == 0.0 else (1 - a) * p + a * dt
                self._latest[s.probe] = s
                self._note_good(s.t_ns)
            else:
                self._note_bad(1, f"sample for unknown probe {s.probe}")
        return tuple(self._latest)

    def received(self) -> tuple[ProbeSample | None, ...]:
        """The newest sample of every probe received so far, as :meth:`latest` without
        polling the device: for a runner that receives between ticks (see
        ``rig.runtime.Loop.poll_probes_in_tick``)."""
        return tuple(self._latest)

    def probe_rates_hz(self) -> tuple[float, ...]:
        """Recent sample rate of each probe (0 before two samples)."""
        return tuple(1.0 / p if p > 0.0 else 0.0 for p in self._period_each)

    @abc.abstractmethod
    def _poll_internal(self) -> list[ProbeSample]:
        """Samples that arrived since the last poll, oldest first."""


class EscBank(Device):
    """The four ESCs. Thrust commands in newtons; 0 means stop."""

    role = "escs"
    N_MOTORS: ClassVar[int] = 4

    def __init__(self, name: str, clock: Clock) -> None:
        super().__init__(name, clock)
        self._last_cmd: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._telemetry: list[EscTelemetry | None] = [None] * self.N_MOTORS

    def command(self, thrust_N: tuple[float, float, float, float]) -> None:
        """Send one command to all four motors. Non-finite values raise ``ValueError``; a
        device that is not open raises :class:`~drivers.errors.DriverIOError`."""
        if not self._open:
            raise DriverIOError(f"{self.name}: command to an ESC bank that is not open")
        for t in thrust_N:
            if not -_INF < t < _INF:  # NaN compares false too
                raise ValueError(f"{self.name}: non-finite thrust command {thrust_N}")
        self._command_internal(thrust_N)
        self._last_cmd = thrust_N

    def stop(self) -> None:
        """Command every motor to stop (0). Always allowed, also when not open."""
        if self._open:
            self._command_internal((0.0, 0.0, 0.0, 0.0))
        self._last_cmd = (0.0, 0.0, 0.0, 0.0)

    @property
    def last_command(self) -> tuple[float, float, float, float]:
        return self._last_cmd

    def telemetry(self) -> tuple[EscTelemetry | None, ...]:
        """The newest telemetry of every ESC. Never blocks."""
        for s in self._poll_internal():
            if 0 <= s.index < self.N_MOTORS:
                self._telemetry[s.index] = s
                self._note_good(s.t_ns)
        return tuple(self._telemetry)

    @abc.abstractmethod
    def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None: ...

    @abc.abstractmethod
    def _poll_internal(self) -> list[EscTelemetry]: ...
