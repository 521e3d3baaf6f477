"""The loop in real time: hardware (`rig run`) and real-time dry runs.

A tick is driven by the arrival of an IMU sample, not by a timer. If no sample arrives within
the supervisor's IMU timeout, the motors are stopped (FAILSAFE) and the loop keeps waiting,
commanding stop at the timeout rate, so the ESCs hear a stop whatever happens. Commands from
the bus are applied between ticks. SIGINT and SIGTERM stop the motors, close the log and end
the run; so does any unhandled error, and so does a recorder that fails (its process dies or
cannot write the log: data would be lost without a trace), as FAILSAFE with the reason. The
motors are stopped on every way out.

An IMU driver that reads on its own (the VN-100's event-loop reader) hands each sample over
from the callback that read it, and the tick runs there (``ImuDriver.on_sample``); others are
awaited. Callers enter :func:`rig.rt.quiet_collector` before they open the devices
(:meth:`rig.session.Session.run` does).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.errors import DeviceTimeout, DriverIOError
from drivers.samples import ImuSample
from rig.commands import CommandReply, encode_reply
from rig.runtime import Loop
from rig.summary import SummaryTracker


@dataclass(slots=True)
class LiveResult:
    ticks: int
    wall_s: float
    reason: str
    final_mode: str
    error: BaseException | None = None
    gos: tuple[SummaryTracker, ...] = ()
    """The figures of each go (:attr:`rig.runtime.Loop.gos`; none if the stand was never
    ACTIVE)."""
    imu_reads_before_can: int = 0
    """IMU reads made by the CAN readers' callback before a call (an IMU frame that had
    arrived was read first; see :class:`_Receivers`)."""


class LiveRunner:
    """Drive a :class:`~rig.runtime.Loop` in real time; see the module docstring.

    ``commands`` returns pending (request id, name, payload, authenticated) tuples and
    ``reply`` answers them (the I/O process's bus); ``on_tick`` runs after each tick (e.g. to
    arm a dry run automatically, or to end it).
    """

    def __init__(
        self,
        loop: Loop,
        *,
        commands: Callable[[], list[tuple[int, str, bytes, bool]]] | None = None,
        reply: Callable[[int, bytes], None] | None = None,
        on_tick: Callable[[LiveRunner], None] | None = None,
        status: Callable[[dict[str, Any]], None] | None = None,
        refusals: Callable[[], list[str]] | None = None,
    ) -> None:
        self.loop = loop
        self.commands = commands
        self.reply = reply
        self.on_tick = on_tick
        self.status = status
        self.refusals = refusals
        """Commands the bus refused before they reached the loop: each is logged as an event."""
        self.sink_failure: str | None = None
        """Set when the recorder failed: what happened and when (the run then ends)."""
        self._stop_reason = ""
        self._stop = asyncio.Event()
        self.ticks = 0
        self._last_status = 0.0
        self._last_mode = ""

    def request_stop(self, reason: str) -> None:
        """End the run after the current tick (motors are stopped on the way out)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop.set()

    def _now_s(self) -> float:
        return self.loop.t_s(self.loop.clock.now_ns())

    def _signal(self, signame: str) -> None:
        self.loop.supervisor.estop(self._now_s(), f"{signame} received")
        self.loop.escs.stop()
        self.request_stop(signame)

    def _service_commands(self) -> None:
        if self.commands is None:
            return
        for req, name, payload, _auth in self.commands():
            rep = self.loop.handle_command(name, payload, self._now_s())
            if self.reply is not None:
                self.reply(req, encode_reply(rep))
        if self.refusals is not None:
            for reason in self.refusals():
                self.loop.supervisor.reject(self._now_s(), f"refused by the bus: {reason}")
        self._push_status()

    def _check_sink(self, check: Callable[[], str | None]) -> None:
        """A recorder that failed: FAILSAFE with the reason, motors stopped, end of the run."""
        why = check()
        if why is None or self.sink_failure is not None:
            return
        loop = self.loop
        now = self._now_s()
        t_ns = getattr(loop.sink, "failure_ns", None)
        t_fail = loop.t_s(t_ns) if isinstance(t_ns, int) else now
        self.sink_failure = f"the log stopped at t = {t_fail:.3f} s: {why}"
        loop.supervisor.failsafe(
            now, f"recorder failed at t = {t_fail:.3f} s: {why}; data is not being recorded"
        )
        loop.escs.stop()
        loop.flush_events(loop.clock.now_ns())
        self.request_stop(f"recorder failed: {why}")

    def _push_status(self, force: bool = False) -> None:
        if self.status is None:
            return
        sup = self.loop.supervisor
        now = time.monotonic()
        if not force and sup.mode.value == self._last_mode and now - self._last_status < 1.0:
            return
        self._last_status, self._last_mode = now, sup.mode.value
        ev = sup.last_event
        self.status(
            {
                "mode": sup.mode.value,
                "degraded": sup.degraded,
                "last_event": None
                if ev is None
                else {"t_s": ev.t_s, "kind": ev.kind, "reason": ev.reason},
                "ticks": self.ticks,
                "flow_sensing": self.loop.params.flow_sensing,
                "saturation": self.loop.params.saturation,
                "k_R": self.loop.params.k_R,
                "k_Omega": self.loop.params.k_Omega,
            }
        )

    def _tick(self, imu: ImuSample, check_sink: Callable[[], str | None] | None) -> None:
        self.loop.process(imu)
        self.ticks += 1
        if check_sink is not None:
            self._check_sink(check_sink)
        self._service_commands()
        if self.on_tick is not None:
            self.on_tick(self)

    def _imu_silent(self, timeout: float, check_sink: Callable[[], str | None] | None) -> None:
        # No IMU: stop the motors now and say so; keep waiting for the link.
        loop, sup = self.loop, self.loop.supervisor
        if sup.motors_enabled:
            sup.failsafe(self._now_s(), f"IMU silent for more than {timeout * 1e3:.1f} ms")
        loop.escs.stop()
        loop.flush_events(loop.clock.now_ns())
        if check_sink is not None:
            self._check_sink(check_sink)
        self._service_commands()

    async def _serve_direct(
        self,
        timeout: float,
        check_sink: Callable[[], str | None] | None,
        wall0: float,
        max_duration_s: float,
    ) -> None:
        """Tick in the IMU driver's reader callback (``ImuDriver.on_sample``) until the run
        stops. A timer stands in for the read timeout: it fires ``timeout`` after the last
        tick (each tick only notes its time; the timer moves itself on when it finds a tick
        newer than it was set for), and then the IMU has been silent for ``timeout``: the
        motors stop as in :meth:`run`. An error in a tick ends the serving; :meth:`run`
        handles it as its own."""
        aloop = asyncio.get_running_loop()
        imu = self.loop.imu
        failed: list[BaseException] = []
        silence: asyncio.TimerHandle | None = None
        last = aloop.time()  # of the last tick, or of the last silence handled

        def stopping() -> bool:
            if failed or self._stop.is_set():
                return True
            if time.monotonic() - wall0 >= max_duration_s:
                self.request_stop("duration reached")
                return True
            return False

        def on_sample(sample: ImuSample) -> None:
            nonlocal last
            if stopping():
                return
            try:
                self._tick(sample, check_sink)
                last = aloop.time()
            except BaseException as err:  # handled by run(), as an error of its own loop
                failed.append(err)
                self._stop.set()

        def on_silent() -> None:
            nonlocal silence, last
            due = last + timeout
            if aloop.time() < due:  # a tick since the timer was set
                silence = aloop.call_at(due, on_silent)
                return
            silence = None
            if stopping():
                return
            try:
                self._imu_silent(timeout, check_sink)
                last = aloop.time()
                silence = aloop.call_at(last + timeout, on_silent)
            except BaseException as err:
                failed.append(err)
                self._stop.set()

        while imu.sample_waiting() and not stopping():
            on_sample(await imu.read())  # queued before the run began: returns at once
        imu.on_sample = on_sample
        last = aloop.time()
        silence = aloop.call_at(last + timeout, on_silent)
        try:
            await self._stop.wait()
        finally:
            imu.on_sample = None
            if silence is not None:
                silence.cancel()
        if failed:
            raise failed[0]

    def handle_local(self, name: str, payload: bytes) -> CommandReply:
        """A command from this process (console, dashboard in the same terminal)."""
        return self.loop.handle_command(name, payload, self._now_s())

    async def run(self, *, max_duration_s: float = math.inf) -> LiveResult:
        aloop = asyncio.get_running_loop()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                aloop.add_signal_handler(sig, self._signal, sig.name)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread: the caller handles signals
        loop = self.loop
        sup = loop.supervisor
        timeout = sup.limits.imu_timeout_s
        check_sink: Callable[[], str | None] | None = getattr(loop.sink, "check", None)
        wall0 = time.monotonic()
        loop.attach_raw_taps()  # the devices are open: record their bytes from the first one
        error: BaseException | None = None
        # CAN frames are received and decoded as they arrive, between ticks (one reader per
        # descriptor: the probes and the ESCs may share a bus), but never ahead of a tick whose
        # IMU sample is in.
        readers = loop.readable_fds()
        receiving = _Receivers(
            aloop, loop.imu.sample_waiting, loop.fuse_received_probes, loop.imu.take_waiting
        )
        polled_in_tick, loop.poll_probes_in_tick = loop.poll_probes_in_tick, False
        for fd, calls in readers.items():
            aloop.add_reader(fd, receiving.on_readable, calls)
        # A frame that arrives while a CAN burst is dispatched is read, and ticked on, between
        # the burst's frames (drivers.canbus.SharedCanBus.between_frames): only a driver that
        # delivers directly runs the tick there; a queued sample would wait for read() anyway.
        buses = loop.can_buses() if loop.imu.delivers_directly else []
        for bus in buses:
            bus.between_frames = receiving.between_frames
        try:
            if loop.imu.delivers_directly:
                await self._serve_direct(timeout, check_sink, wall0, max_duration_s)
            while not self._stop.is_set():
                if time.monotonic() - wall0 >= max_duration_s:
                    self.request_stop("duration reached")
                    break
                try:
                    # asyncio.timeout, not wait_for: no task per sample, so the tick starts in
                    # the loop iteration after the sample's, not two later.
                    async with asyncio.timeout(timeout):
                        imu = await loop.imu.read()
                except (TimeoutError, DeviceTimeout):
                    self._imu_silent(timeout, check_sink)
                    continue
                except DriverIOError as err:
                    if sup.motors_enabled:
                        sup.failsafe(self._now_s(), f"IMU link error: {err}")
                    loop.escs.stop()
                    loop.flush_events(loop.clock.now_ns())
                    await asyncio.sleep(timeout)
                    continue
                self._tick(imu, check_sink)
        except BaseException as err:
            error = err
            sup.failsafe(self._now_s(), f"unhandled error: {type(err).__name__}: {err}")
            self.request_stop(f"error: {type(err).__name__}")
        finally:
            receiving.active = False
            for bus in buses:
                bus.between_frames = None
            loop.poll_probes_in_tick = polled_in_tick
            for fd in readers:
                aloop.remove_reader(fd)
            loop.escs.stop()
            if installed:
                await _let_queued_signals_run()
            loop.flush_probes()  # the samples received after the last tick
            loop.flush_events(loop.clock.now_ns())
            self._push_status(force=True)
            for sig in installed:
                aloop.remove_signal_handler(sig)
        res = LiveResult(
            ticks=self.ticks,
            wall_s=time.monotonic() - wall0,
            reason=self._stop_reason or "stopped",
            final_mode=sup.mode.value,
            error=error,
            gos=tuple(g for g in self.loop.gos if g.ticks),
            imu_reads_before_can=receiving.imu_reads_before_can,
        )
        if error is not None and not isinstance(error, (KeyboardInterrupt, asyncio.CancelledError)):
            raise error
        return res


SIGNAL_GRACE_S = 0.001


async def _let_queued_signals_run() -> None:
    """Let the handler of a signal that arrived as the run ended run, before the last events
    are logged and the handlers removed.

    asyncio runs a signal's handler in a later loop iteration: the signal wakes the loop's
    self-pipe, whose reader queues the handler. A SIGINT that lands in the tick that ends a
    run (a dry run's operator stopping it after a FAILSAFE) would otherwise find its handler
    removed and be lost, its e-stop neither made nor logged. A short sleep, not a few
    ``sleep(0)``: the loop then waits in its selector, sees the self-pipe, and runs the queued
    handler before this timer is due. A second cancellation does not skip the logging."""
    with contextlib.suppress(asyncio.CancelledError):
        await asyncio.sleep(SIGNAL_GRACE_S)


class _Receivers:
    """The CAN readers' callback. The IMU comes first: a burst of probe and ESC transfers
    (four of each; their decoding took 0.5 ms at p90 and 1 ms at p99 in a real-time dry run
    here) must not stand between an IMU frame and its tick.

    - A reader that becomes ready in the same loop iteration as an IMU sample would decode
      its frames between the sample's arrival and its tick. While a sample waits, the
      decoding is queued behind the tick instead: the tick's task was woken first, so it runs
      (and commands the ESCs) before the frames are decoded, which then reach the next tick.
    - Before each reader's call, and before ``after``, ``take_imu`` reads an IMU frame that
      arrived while the last one ran (:meth:`drivers.base.ImuDriver.take_waiting`): its tick
      runs from there when the driver delivers directly, or the rest is queued behind it.
      Without this the frame waited in the port until the burst was decoded, unseen by the
      latency figures (the frame is stamped when read), and a frame kept past the next one
      was read with it, stamped a period back, and delayed that one's tick too.

    After the calls, ``after`` runs (the Loop fuses the probe samples they brought)."""

    def __init__(
        self,
        aloop: asyncio.AbstractEventLoop,
        imu_waiting: Callable[[], bool],
        after: Callable[[], None],
        take_imu: Callable[[], bool] = lambda: False,
    ) -> None:
        self.aloop = aloop
        self.imu_waiting = imu_waiting
        self.after = after
        self.take_imu = take_imu
        self.active = True
        self.deferred = 0
        """Times a reader waited for a tick (for tests and diagnostics)."""
        self.armed = False
        """True while a reader's call runs: :meth:`between_frames` may read the IMU."""
        self.imu_reads_before_can = 0
        """Times an IMU frame was read before a reader's call or between the frames of a bus
        poll (:meth:`between_frames`; for tests and diagnostics)."""

    def on_readable(self, calls: list[Callable[[], object]]) -> None:
        self._receive(calls, 0, True)

    def between_frames(self) -> None:
        """The buses' :attr:`drivers.canbus.SharedCanBus.between_frames`: read an IMU frame
        that arrived while a reader's poll dispatched a burst (its tick runs from here).

        Only inside a reader's call (:attr:`armed`), and not again until that tick is done: a
        tick polls the buses itself, and a frame read from there would start a tick inside
        the tick."""
        if self.active and self.armed:
            self.armed = False
            try:
                if self.take_imu():
                    self.imu_reads_before_can += 1
            finally:
                self.armed = True

    def _receive(self, calls: list[Callable[[], object]], start: int, may_defer: bool) -> None:
        """``calls[start:]``, then ``after``. Queued behind a waiting sample's tick once at
        most (``may_defer``): a sample nobody reads yet (the runner is not in read()) must
        not keep the readers going round the event loop."""
        if not self.active:  # the run ended while this waited: the devices are closing
            return
        for i in range(start, len(calls) + 1):
            if self.take_imu():
                self.imu_reads_before_can += 1
            if may_defer and self.imu_waiting():
                self.deferred += 1
                self.aloop.call_soon(self._receive, calls, i, False)
                return
            if i < len(calls):
                self.armed = True
                try:
                    calls[i]()
                finally:
                    self.armed = False
        self.after()


__all__ = ["LiveResult", "LiveRunner"]
