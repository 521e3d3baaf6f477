"""The VN-100 twin on a pseudo-terminal: the driver opens ``device_path`` with pyserial.

:class:`PtyLink` is a raw pty pair (POSIX only). The twin owns the master side; the slave
side is a tty device path. The slave fd stays open inside the link so the master never sees
EIO when the driver closes and reopens the port. Writes never block: what the pty does not
take at once waits in a bounded backlog (flushed on the next write, :meth:`PtyLink.flush` or
:meth:`Vn100PtyTwin.pump`); past ``max_backlog`` bytes the oldest output is lost, as a UART
with a full transmit buffer loses it, and counted in ``bytes_dropped``.

:class:`Vn100PtyTwin` glues a :class:`~drivers.vectornav.emulator.Vn100Emulator` to a link:
lockstep callers ``pump()`` (answer commands) and ``emit(sample)`` (one 800 Hz tick of
output); ``start_realtime`` runs the same from a background thread against a clock.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty
from collections.abc import Callable
from types import TracebackType

from drivers.vectornav.emulator import Vn100Emulator, VnSample

__all__ = ["PtyLink", "Vn100PtyTwin"]


class PtyLink:
    """A raw-mode pty pair; the owner reads and writes the master, non-blocking."""

    def __init__(self, *, max_backlog: int = 1 << 16) -> None:
        if max_backlog < 1:
            raise ValueError(f"max_backlog must be >= 1, got {max_backlog}")
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no CR/LF translation, byte-at-a-time reads
            os.set_blocking(master, False)
            self._path = os.ttyname(slave)
        except OSError:
            os.close(master)
            os.close(slave)
            raise
        self._master: int | None = master
        self._slave: int | None = slave
        self._backlog = bytearray()
        self._max_backlog = max_backlog
        self.bytes_written = 0
        self.bytes_dropped = 0
        self.last_write_ns = 0
        """CLOCK_MONOTONIC just before the last write to the pty (ns): no later than the bytes
        it wrote reached the other side (a time taken after the write could be late by the
        wait for the GIL; benchmarks use this one)."""

    @property
    def device_path(self) -> str:
        """The slave tty path, e.g. ``/dev/pts/3``, for ``serial.Serial(path, 115200)``."""
        return self._path

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._master is None

    @property
    def pending(self) -> int:
        """Bytes written but not yet taken by the pty."""
        return len(self._backlog)

    def fileno(self) -> int:
        """The master fd (readable when the driver has written), e.g. for ``add_reader``."""
        if self._master is None:
            raise ValueError("PtyLink is closed")
        return self._master

    def write(self, data: bytes) -> int:
        """Queue ``data`` and push as much as the pty takes now; returns bytes pushed."""
        if self._master is None:
            raise ValueError("PtyLink is closed")
        self._backlog += data
        excess = len(self._backlog) - self._max_backlog
        if excess > 0:
            del self._backlog[:excess]
            self.bytes_dropped += excess
        return self.flush()

    def flush(self) -> int:
        """Push backlog bytes to the pty without blocking; returns bytes pushed."""
        if self._master is None or not self._backlog:
            return 0
        try:
            self.last_write_ns = time.monotonic_ns()
            n = os.write(self._master, self._backlog)
        except (BlockingIOError, InterruptedError):
            return 0
        del self._backlog[:n]
        self.bytes_written += n
        return n

    def read_available(self) -> bytes:
        """Everything the driver has written so far (b"" if nothing), without blocking."""
        if self._master is None:
            raise ValueError("PtyLink is closed")
        chunks: list[bytes] = []
        while True:
            try:
                chunk = os.read(self._master, 65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # EIO: no slave open (cannot happen while we hold it) -> nothing
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def close(self) -> None:
        """Close both ends; safe to call twice."""
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            if fd is not None:
                setattr(self, attr, None)
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._backlog.clear()

    def __enter__(self) -> PtyLink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Vn100PtyTwin:
    """A VN-100 twin behind a pty: the driver sees a serial port speaking the sensor's bytes.

    Lockstep use (no threads): write to the port from the driver, ``pump()`` to answer,
    ``emit(sample)`` once per 800 Hz base tick. The emulator stays reachable as ``emulator``
    for fault knobs. Calls are serialised by a lock, so knobs may be changed while the
    realtime thread runs.
    """

    def __init__(self, emulator: Vn100Emulator, link: PtyLink | None = None) -> None:
        self.emulator = emulator
        self.link = link if link is not None else PtyLink()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.realtime_overruns = 0

    @property
    def device_path(self) -> str:
        """The serial device path the driver opens."""
        return self.link.device_path

    def pump(self) -> int:
        """Answer every command received so far; returns reply bytes pushed to the pty."""
        with self._lock:
            data = self.link.read_available()
            reply = self.emulator.handle_input(data) if data else b""
            return self.link.write(reply) if reply else self.link.flush()

    def emit(self, sample: VnSample) -> int:
        """One 800 Hz base tick of sensor output (a frame if due); returns bytes pushed."""
        with self._lock:
            out = self.emulator.tick(sample)
            return self.link.write(out) if out else self.link.flush()

    def step(self, sample: VnSample) -> int:
        """``pump()`` then ``emit(sample)``: one tick of a sensor that also listens."""
        return self.pump() + self.emit(sample)

    # -- free-running -----------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """True while the realtime thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start_realtime(
        self,
        sample_fn: Callable[[int], VnSample],
        rate_hz: float = 800.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_catch_up: int = 80,
    ) -> None:
        """Run ``step(sample_fn(k))`` for base ticks k = 0, 1, ... at ``rate_hz`` in a thread.

        ``sample_fn`` gets the tick index (k / rate_hz seconds since start). When the thread
        falls more than ``max_catch_up`` ticks behind ``clock`` it skips ahead and counts
        ``realtime_overruns``, as a sensor does not output stale ticks. Stop with
        :meth:`stop_realtime` or :meth:`close`.
        """
        if self.running:
            raise RuntimeError("realtime output already running")
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run,
            args=(sample_fn, rate_hz, clock, max_catch_up),
            name="vn100-twin",
            daemon=True,
        )
        self._thread.start()

    def _run(
        self,
        sample_fn: Callable[[int], VnSample],
        rate_hz: float,
        clock: Callable[[], float],
        max_catch_up: int,
    ) -> None:
        period = 1.0 / rate_hz
        t0 = clock()
        k = 0  # ticks done; tick k is due at t0 + k * period
        while not self._stop.is_set():
            todo = int((clock() - t0) / period) + 1 - k
            if todo <= 0:
                self._stop.wait(min(max(t0 + k * period - clock(), 0.0), 0.002))
                continue
            if todo > max_catch_up:
                self.realtime_overruns += 1
                k += todo - max_catch_up
                todo = max_catch_up
            for _ in range(todo):
                self.step(sample_fn(k))
                k += 1

    def stop_realtime(self, timeout: float = 1.0) -> None:
        """Stop the realtime thread (no-op if not running)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout)

    def close(self) -> None:
        """Stop the thread and close the pty; safe to call twice."""
        self.stop_realtime()
        self.link.close()

    def __enter__(self) -> Vn100PtyTwin:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
