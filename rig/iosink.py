"""Telemetry sinks: where the loop hands every message after the ESC command is out.

``InlineSink`` encodes and records in the calling thread (simple; used by tests and tools).
``ProcessSink`` moves encoding, MCAP recording and publishing on the Zenoh bus into a separate
I/O process, so that the control process spends ~2 µs per message and neither a chunk flush nor
a Zenoh thread ever holds the control loop's GIL (the control process opens no Zenoh session).
Messages cross a pipe as marshalled tuples, one batch per tick. When the pipe is full the sink
either blocks (lockstep: nothing may be lost) or drops the batch's data and counts it (real
time: the loop must not wait); topic declarations are never dropped.

With a bus, commands travel back on a second pipe: the I/O process serves
``rig/<rig_id>/cmd/*`` and forwards each admitted command; the loop collects them with
:meth:`ProcessSink.poll_commands` once per tick and answers each with
:meth:`ProcessSink.reply`. A command the loop does not answer within ~1 s is answered
"rig did not answer" by the I/O process, and the loop no longer sees it (an ``estop`` is
still delivered late: stopping late is better than not stopping). The status the I/O process
serves on ``rig/<rig_id>/status`` is whatever the loop last gave :meth:`ProcessSink.set_status`.
Replies and status go to the I/O process on a third pipe of their own, read by a thread there:
they never wait behind telemetry the recorder has not caught up with. (On the main pipe they
did: on a starved 2-core machine a client's commands were answered "rig did not answer" after
1 s while the loop had acted on each 1-32 ms after it was sent.)

While it keeps up, the I/O process reads the pipe every 10 ms rather than at every tick (the
wake-ups would cost more than the work); when behind, it reads continuously.

A recorder that fails is a stop, not a silent loss: when the I/O process dies (the pipe breaks
or closes) or reports that it cannot write the log (a full disk, a file size limit: it then stops
recording but keeps publishing and serving), :meth:`ProcessSink.check` returns the reason, and
the real-time loop stops the motors (FAILSAFE) and ends the run; :meth:`ProcessSink.close` then
raises :class:`SinkError` with it. A dead recorder never blocks a real-time loop: its messages
are dropped and counted. The I/O process ignores ``SIGXFSZ``, so a file size limit shows as a
write error (``EFBIG``) like a full disk (``ENOSPC``); ``FLOWRIG_IO_FSIZE_LIMIT_BYTES`` in its
environment sets such a limit at start (fault campaigns and tests).

Commands that the command server refuses before the loop sees them (not JSON, too large, over
the rate limit, a glob key) are reported back to the loop, which logs each as a ``rejected``
event (at most :data:`REFUSAL_EVENTS_PER_S` a second; the rest are counted in the next one).

Records on the main pipe: ``(-1, tid, topic, class)`` declares a topic, ``(tid, t_ns, values)``
is a message. Frames on the control pipe: ``(-2, request_id, reply)`` a command reply,
``(-3, status_json)`` a status.
Frames on the back pipe: ``(request_id, name, payload, authenticated, t_monotonic_ns)`` is a
command; request id -1 is a report of the I/O process (``("ready", "")`` once the bus is open,
``("error", text)`` when it cannot open the bus or write the log), -2 a command the bus refused
(``(name, reason)``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import marshal
import multiprocessing as mp
import operator
import os
import select
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import msgspec

from drivers.errors import RigError
from rig.messages import DEFAULT_TF_RATE_HZ

if TYPE_CHECKING:
    from rig.bus import BusConfig, CommandServer, TelemetryPublisher

_LEN = struct.Struct("<I")
_F_SETPIPE_SZ = 1031  # Linux fcntl; raises the pipe buffer from 64 KiB
PIPE_BYTES = 1 << 20
BACKLOG_BYTES = 64 << 20
"""What a blocking sink (lockstep, a re-run: nothing may be dropped) holds that the I/O process
has not taken yet, before it waits for it: the run goes on while the new I/O process imports
(a second or more here) instead of waiting on a full pipe."""
REC_DECLARE, REC_REPLY, REC_STATUS = -1, -2, -3
COMMAND_MAX_AGE_S = 0.8
"""Commands older than this are not handed to the loop: their querier is about to be told
"rig did not answer" (at 1 s), and must not see the command acted on after that."""
BUS_START_TIMEOUT_S = 20.0
_CMD_BACKLOG_BYTES = 256 * 1024
_COALESCE_S = 0.01
_COALESCE_BELOW_BYTES = 64 * 1024
REP_REPORT, REP_REFUSED = -1, -2
FSIZE_LIMIT_ENV = "FLOWRIG_IO_FSIZE_LIMIT_BYTES"
"""Environment of the I/O process: a file size limit (bytes) on the log, as if the disk filled
up there (fault campaigns and tests)."""
REFUSAL_EVENTS_PER_S = 50.0
"""Bus refusals logged as events per second at most (a flood must not flood the log)."""


class SinkError(RigError):
    """The recorder process failed or vanished."""


class Sink(Protocol):
    def put(self, topic: str, msg: Any, t_ns: int) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...
    @property
    def dropped(self) -> int: ...


class InlineSink:
    """Record in the caller's thread through a :class:`rig.recorder.Recorder`.

    A failed write (a full disk, a log path that is a directory) raises :class:`SinkError`
    with the one line the I/O process would report (:func:`_write_error`), not the bare
    OSError: a batch run's worker (``rig experiment``, ``rig paper``) hands it to a CLI that
    prints it as an error, not as a traceback."""

    def __init__(self, recorder: Any) -> None:
        self.recorder = recorder
        self._dropped = 0

    @classmethod
    def open(cls, path: Path, **recorder_options: Any) -> InlineSink:
        """A sink on a new :class:`rig.recorder.Recorder` of ``path``."""
        from rig.recorder import Recorder

        try:
            return cls(Recorder(path, **recorder_options))
        except OSError as err:
            raise SinkError(_write_error(str(path), err)) from err

    def put(self, topic: str, msg: Any, t_ns: int) -> None:
        try:
            self.recorder.write(topic, msg, t_ns)
        except OSError as err:
            raise SinkError(_write_error(str(self.recorder.path), err)) from err

    def flush(self) -> None:
        pass

    def close(self) -> None:
        try:
            self.recorder.close()
        except OSError as err:
            raise SinkError(_write_error(str(self.recorder.path), err)) from err

    @property
    def dropped(self) -> int:
        return self._dropped


def _class_path(cls: type[Any]) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _resolve(path: str) -> type[Any]:
    import importlib

    mod, _, name = path.partition(":")
    obj: Any = importlib.import_module(mod)
    for part in name.split("."):
        obj = getattr(obj, part)
    cls: type[Any] = obj
    return cls


def _wire_class(cls: type[Any]) -> type[Any]:
    """A msgspec Struct with the dataclass's fields, in order: built from the values in a tenth
    of the time, and encoded to the same JSON bytes as :func:`rig.messages.encode` gives."""
    fields = [(f.name, object) for f in dataclasses.fields(cls)]
    wire: type[Any] = msgspec.defstruct(f"Wire{cls.__name__}", fields)
    return wire


def _exit_text(code: int | None) -> str:
    if code is None:
        return "exited"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


# The topics a real-time sink whose I/O process is far behind keeps when it drops a tick's
# batch: the supervisor's events (every transition and its reason, an e-stop's too) and
# calibrations. They are few; they wait for the next batch that is sent. A dashboard beside a
# starved real-time dry run here put the I/O process that far behind, and the log of a run
# ended by its e-stop had no event after ACTIVE.
KEPT_TOPICS = frozenset({"events", "calibration"})


class ProcessSink:
    """Hand messages to an I/O process that records and publishes them (see the module doc).

    ``bus`` (with ``rig_id``) makes the I/O process open the Zenoh session, publish every
    message it records and serve commands and status; :class:`SinkError` if it cannot.

    One thread uses it (the loop's): its batch and pending bytes are not locked.
    """

    def __init__(
        self,
        log_path: Path | None,
        *,
        chunk_size: int,
        metadata: dict[str, dict[str, str]],
        attachments: dict[str, bytes],
        block_when_full: bool,
        bus: BusConfig | None = None,
        rig_id: str = "stand1",
        log_time_offset_ns: int = 0,
        tf_rate_hz: float = DEFAULT_TF_RATE_HZ,
        encoding: str = "json",
    ) -> None:
        self.block_when_full = block_when_full
        self.bus = bus if bus is not None and bus.enabled else None
        self.rig_id = rig_id
        # A spawned child (not forked: the parent may run threads) inherits no plain fds, so
        # the pipes travel as multiprocessing Connections; we use their fds with our framing.
        ctx = mp.get_context("spawn")
        r_conn, w_conn = ctx.Pipe(duplex=False)
        w = w_conn.fileno()
        with contextlib.suppress(OSError):  # keep the default size where not allowed
            fcntl.fcntl(w, _F_SETPIPE_SZ, PIPE_BYTES)
        os.set_blocking(w, False)
        # The back pipe: commands (with a bus) and the I/O process's reports (always).
        cmd_r, cmd_w = ctx.Pipe(duplex=False)
        if self.bus is not None:
            with contextlib.suppress(OSError):
                fcntl.fcntl(cmd_w.fileno(), _F_SETPIPE_SZ, PIPE_BYTES)
        os.set_blocking(cmd_r.fileno(), False)
        # The control pipe: replies and status, read by their own thread in the I/O process.
        rep_r: Any = None
        self._rep_conn: Any = None
        if self.bus is not None:
            rep_r, self._rep_conn = ctx.Pipe(duplex=False)
            os.set_blocking(self._rep_conn.fileno(), False)
        self._rep_pending = bytearray()
        self.log_path = log_path
        self._proc = ctx.Process(
            target=_io_main,
            args=(
                r_conn,
                str(log_path) if log_path else None,
                chunk_size,
                metadata,
                attachments,
                cmd_w,
                self.bus,
                rig_id,
                log_time_offset_ns,
                tf_rate_hz,
                rep_r,
                encoding,
            ),
            name="flowrig-io",
            daemon=True,
        )
        self._proc.start()
        r_conn.close()
        if rep_r is not None:
            rep_r.close()
        self._w_conn = w_conn
        self._w = w
        self._cmd_conn = cmd_r
        self._cmd_buf = bytearray()
        self._topics: dict[tuple[str, type[Any]], int] = {}
        self._kept: set[int] = set()
        """Ids of the topics a far-behind sink never drops (KEPT_TOPICS)."""
        self._getters: dict[type[Any], Callable[[Any], Any]] = {}
        # The last class put on each topic, with its id and getter: one lookup per message.
        self._last: dict[str, tuple[type[Any], int, Callable[[Any], Any]]] = {}
        self._batch: list[Any] = []
        self._pending = bytearray()
        self._dropped = 0
        self._closed = False
        self._commands: list[tuple[int, str, bytes, bool, int]] = []
        self._refusals: list[str] = []
        self.failure: str | None = None
        """Why the recorder failed (None while it works); see :meth:`check`."""
        self.failure_ns: int | None = None
        """When (monotonic ns) the failure happened or was noticed."""
        self._dead = False
        cmd_w.close()
        if self.bus is not None:
            try:
                self._await_bus()
            except BaseException:
                self._abort()
                raise

    @property
    def dropped(self) -> int:
        return self._dropped

    @property
    def pid(self) -> int | None:
        """The I/O process's pid (for resource accounting)."""
        return self._proc.pid

    def put(self, topic: str, msg: Any, t_ns: int) -> None:
        last = self._last.get(topic)
        if last is None or last[0] is not type(msg):
            last = self._declare(topic, type(msg))
        self._batch.append((last[1], t_ns, last[2](msg)))

    def put_values(self, topic: str, cls: type[Any], values: tuple[Any, ...], t_ns: int) -> None:
        """:meth:`put` of ``cls(*values)``, without building it: ``values`` are its fields in
        order (what the I/O process builds its message from)."""
        last = self._last.get(topic)
        if last is None or last[0] is not cls:
            last = self._declare(topic, cls)
        self._batch.append((last[1], t_ns, values))

    def _declare(self, topic: str, cls: type[Any]) -> tuple[type[Any], int, Callable[[Any], Any]]:
        """The id and getter of (topic, class), declared to the I/O process the first time."""
        key = (topic, cls)
        tid = self._topics.get(key)
        if tid is None:
            tid = len(self._topics)
            self._topics[key] = tid
            if topic in KEPT_TOPICS:
                self._kept.add(tid)
            names = tuple(f.name for f in dataclasses.fields(cls))
            self._getters[cls] = operator.attrgetter(*names)
            self._batch.append((REC_DECLARE, tid, topic, _class_path(cls)))
        last = (cls, tid, self._getters[cls])
        self._last[topic] = last
        return last

    def flush(self) -> None:
        """Send this tick's batch (a dead recorder's batches are dropped and counted)."""
        if self._rep_pending:
            self._drain_control()
        if not self._batch:
            return
        if self._dead:
            self._dropped += 1
            self._batch.clear()
            return
        if self._pending and not self.block_when_full and len(self._pending) > PIPE_BYTES:
            # The I/O process is far behind: drop this batch's data rather than grow without
            # bound, but keep its declarations and its events (KEPT_TOPICS) for the next batch.
            self._dropped += 1
            kept = self._kept
            self._batch = [rec for rec in self._batch if rec[0] < 0 or rec[0] in kept]
            return
        blob = marshal.dumps(self._batch)
        self._batch.clear()
        self._pending += _LEN.pack(len(blob))
        self._pending += blob
        self._drain(block=self.block_when_full and len(self._pending) > BACKLOG_BYTES)

    def _drain(self, *, block: bool) -> None:
        while self._pending:
            try:
                n = os.write(self._w, self._pending)
            except BlockingIOError:
                if not block:
                    return
                select.select([], [self._w], [], 1.0)
                if not self._proc.is_alive():
                    self._die(f"the recorder process {_exit_text(self._proc.exitcode)}")
                    raise SinkError(self.failure or "the recorder process died") from None
                continue
            except BrokenPipeError as err:
                self._die("the recorder process is gone (broken pipe)")
                if block or self.block_when_full:  # a blocking sink never drops in silence
                    raise SinkError(self.failure or "the recorder process is gone") from err
                return
            del self._pending[:n]

    # --- failures ---------------------------------------------------------------------------
    def _fail(self, reason: str, t_ns: int | None = None) -> None:
        if self.failure is None:
            self.failure = reason
            self.failure_ns = t_ns if t_ns else time.monotonic_ns()

    def _die(self, reason: str) -> None:
        """The I/O process is gone: keep what it said before it went, drop from now on."""
        self._read_back()  # its last report (e.g. a write error) says more than the pipe
        self._fail(reason)
        self._dead = True
        self._pending.clear()
        self._batch.clear()

    def check(self) -> str | None:
        """Why the recorder failed, or None while it works; never blocks (one read of the
        back pipe). A failure is the I/O process dying, or its report that it cannot write
        the log (it then goes on publishing and serving, without recording)."""
        if self.failure is None and not self._closed:
            self._read_back()
        return self.failure

    # --- the bus ----------------------------------------------------------------------------
    def poll_commands(self) -> list[tuple[int, str, bytes, bool]]:
        """Commands that arrived on the bus since the last call: ``(request_id, name, payload,
        authenticated)``. Never blocks; empty without a bus. Answer each with :meth:`reply`."""
        if self._closed:
            return []
        self._read_back()
        if self.bus is None or not self._commands:
            return []
        out: list[tuple[int, str, bytes, bool]] = []
        now = time.monotonic_ns()
        for rid, name, payload, authenticated, t_ns in self._commands:
            if now - t_ns > COMMAND_MAX_AGE_S * 1e9 and name != "estop":
                continue  # its querier is being told "rig did not answer"
            out.append((rid, name, payload, authenticated))
        self._commands.clear()
        return out

    def poll_refusals(self) -> list[str]:
        """Commands the bus refused before the loop could see them, since the last call: one
        reason each (``"nudge: payload is not valid JSON (...)"``), for the loop to log."""
        if not self._closed:
            self._read_back()
        if self._refusals:
            out, self._refusals = self._refusals, []
            return out
        return []

    def _read_back(self) -> None:
        """Take what the I/O process sent back: commands, refusals, reports; notice its exit."""
        conn = self._cmd_conn
        if conn is None:
            return
        eof = False
        while True:
            try:
                chunk = os.read(conn.fileno(), 65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not chunk:
                eof = True
                break
            self._cmd_buf += chunk
        if self._cmd_buf:
            for frame in self._frames():
                rid = frame[0]
                if rid >= 0:
                    self._commands.append(frame)
                elif rid == REP_REFUSED:
                    text = frame[2]
                    self._refusals.append(
                        text.decode(errors="replace") if isinstance(text, bytes) else str(text)
                    )
                elif rid == REP_REPORT and frame[1] == "error":
                    text = frame[2]
                    self._fail(
                        text.decode(errors="replace") if isinstance(text, bytes) else str(text),
                        frame[4],
                    )
        if eof and not self._closed and not self._dead:
            # Every writer of the back pipe is gone: the I/O process has exited, or is exiting
            # (its descriptors close before it can be reaped: wait that moment for its status).
            self._proc.join(timeout=0.1)
            self._fail(f"the recorder process {_exit_text(self._proc.exitcode)}")
            self._dead = True

    def _frames(self) -> list[tuple[int, str, bytes, bool, int]]:
        return _take_frames(self._cmd_buf)

    def reply(self, request_id: int, reply: bytes) -> None:
        """Answer a command from :meth:`poll_commands` (an encoded ``CommandReply``)."""
        if self.bus is None:
            return
        self._control((REC_REPLY, request_id, bytes(reply)))

    def set_status(self, status: dict[str, Any]) -> None:
        """Replace what ``rig/<rig_id>/status`` serves (JSON-able values; NaN becomes null).

        Call it on every supervisor transition and about once a second."""
        if self.bus is None:
            return
        self._control((REC_STATUS, msgspec.json.encode(status)))

    def _control(self, rec: tuple[Any, ...]) -> None:
        """A reply or status for the control pipe, out now (or at the next flush if full)."""
        if self._closed or self._dead:
            return
        blob = marshal.dumps(rec)
        self._rep_pending += _LEN.pack(len(blob))
        self._rep_pending += blob
        self._drain_control()

    def _drain_control(self) -> None:
        conn = self._rep_conn
        while self._rep_pending and conn is not None:
            try:
                n = os.write(conn.fileno(), self._rep_pending)
            except BlockingIOError:
                return  # 64 KiB of unread replies: the next flush tries again
            except OSError:  # the I/O process is gone; the main pipe says so
                self._rep_pending.clear()
                return
            del self._rep_pending[:n]

    def _close_control(self) -> None:
        if self._rep_conn is not None:
            with contextlib.suppress(OSError):
                self._rep_conn.close()
            self._rep_conn = None

    def _await_bus(self) -> None:
        """Wait for the I/O process to report whether its Zenoh session is open."""
        fd = self._cmd_conn.fileno()
        deadline = time.monotonic() + BUS_START_TIMEOUT_S
        while True:
            for rid, kind, text, _auth, _t in self._frames():
                if rid != -1:
                    continue
                if kind == "ready":
                    return
                self._proc.join(5.0)
                raise SinkError(text.decode() if isinstance(text, bytes) else str(text))
            left = deadline - time.monotonic()
            if left <= 0:
                raise SinkError("the I/O process did not open the bus in time")
            readable, _, _ = select.select([fd], [], [], min(left, 0.5))
            if not readable:
                if not self._proc.is_alive():
                    raise SinkError(f"the I/O process exited (code {self._proc.exitcode})")
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                self._proc.join(5.0)
                raise SinkError(f"the I/O process exited (code {self._proc.exitcode})")
            self._cmd_buf += chunk

    def _abort(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._w_conn.close()
        self._close_control()
        if self._cmd_conn is not None:
            with contextlib.suppress(OSError):
                self._cmd_conn.close()
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5.0)

    def close(self, timeout_s: float = 30.0) -> None:
        """Send what is left, let the I/O process finish the log, wait for it.

        :class:`SinkError` if the recorder failed at any time (the reason of :meth:`check`),
        did not finish in time, or exited with an error."""
        if self._closed:
            return
        try:
            self.flush()
            if self._proc.is_alive() and not self._dead:
                self._drain(block=True)
                # what a far-behind flush kept back (events), now that the pipe has room
                self.flush()
                self._drain(block=True)
        except SinkError:
            pass
        finally:
            self._closed = True
            self._w_conn.close()
            self._close_control()
        self._proc.join(timeout_s)
        hint = (
            f"what was written reads; `rig log recover {self.log_path}` makes a finished copy"
            if self.log_path is not None
            else ""
        )
        if self._cmd_conn is not None:
            with contextlib.suppress(OSError):
                self._read_back()  # a report it made while finishing the log
                self._cmd_conn.close()
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5.0)
            raise SinkError(
                "the recorder process did not finish in time; the log may be truncated", hint=hint
            )
        if self.failure is not None:
            raise SinkError(self.failure, hint=hint)
        if self._proc.exitcode not in (0, None):
            raise SinkError(
                f"the recorder process exited with code {self._proc.exitcode}", hint=hint
            )


class _Bridge:
    """The I/O process's side of the bus: the session, the publisher, the command server and
    the back pipe to the control process."""

    def __init__(self, cfg: BusConfig, rig_id: str, cmd_fd: int) -> None:
        from rig import bus, messages

        self._messages = messages
        self._fd = cmd_fd
        self._lock = threading.Lock()
        self._out = bytearray()
        self._pending: dict[int, Future[bytes]] = {}
        self._next_id = 1
        self._status: tuple[dict[str, Any], float] | None = None
        self._refusal_tokens = REFUSAL_EVENTS_PER_S
        self._refusal_t = time.monotonic()
        self._refusals_unlogged = 0
        self.session = bus.open_session(cfg, role="rig")
        try:
            self.publisher: TelemetryPublisher = bus.TelemetryPublisher(
                self.session, rig_id, cfg.telemetry_rate_hz
            )
            self.server: CommandServer = bus.CommandServer(
                self.session,
                rig_id,
                self._handle,
                self._status_now,
                require_auth=cfg.commands_require_auth,
                rate_limit_hz=cfg.command_rate_limit_hz,
                on_refused=self.refused,
            )
        except BaseException:
            self.session.close()
            raise
        self._reject = bus.reject
        self.telemetry_rate_hz = cfg.telemetry_rate_hz

    # Zenoh threads: a command the server refused itself (the loop never saw it).
    def refused(self, name: str, reason: str) -> None:
        """Tell the loop, to be logged as an event (at most REFUSAL_EVENTS_PER_S a second;
        the rest are counted into the next one)."""
        with self._lock:
            now = time.monotonic()
            self._refusal_tokens = min(
                REFUSAL_EVENTS_PER_S,
                self._refusal_tokens + (now - self._refusal_t) * REFUSAL_EVENTS_PER_S,
            )
            self._refusal_t = now
            if self._refusal_tokens < 1.0:
                self._refusals_unlogged += 1
                return
            self._refusal_tokens -= 1.0
            if self._refusals_unlogged:
                reason += f" (and {self._refusals_unlogged} more refusals not logged)"
                self._refusals_unlogged = 0
            frame = marshal.dumps((REP_REFUSED, name, reason.encode(), False, time.monotonic_ns()))
            self._out += _LEN.pack(len(frame)) + frame
            self._drain_locked()

    # Zenoh thread: forward an admitted command to the control process.
    def _handle(self, name: str, payload: bytes, authenticated: bool) -> Future[bytes]:
        fut: Future[bytes] = Future()
        with self._lock:
            if len(self._out) > _CMD_BACKLOG_BYTES:
                fut.set_result(
                    self._reject(name, "rig busy: the control loop is not taking commands")
                )
                return fut
            rid = self._next_id
            self._next_id += 1
            self._pending[rid] = fut
            frame = marshal.dumps((rid, name, payload, authenticated, time.monotonic_ns()))
            self._out += _LEN.pack(len(frame)) + frame
            self._drain_locked()
        fut.add_done_callback(lambda _f: self._forget(rid))
        return fut

    def _forget(self, rid: int) -> None:
        with self._lock:
            self._pending.pop(rid, None)

    def _drain_locked(self) -> None:
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except BlockingIOError:
                return
            except OSError:  # the control process is gone; its commands time out
                self._out.clear()
                return
            del self._out[:n]

    def send(self, frame: bytes) -> None:
        """A framed record for the control process, after what is queued already."""
        with self._lock:
            self._out += frame
            self._drain_locked()

    def drain(self) -> None:
        if self._out:
            with self._lock:
                self._drain_locked()

    def complete(self, rid: int, reply: bytes) -> None:
        with self._lock:
            fut = self._pending.pop(rid, None)
        if fut is not None:
            with contextlib.suppress(InvalidStateError):  # it timed out meanwhile
                fut.set_result(reply)

    def set_status(self, blob: bytes) -> None:
        try:
            status = msgspec.json.decode(blob)
        except msgspec.DecodeError:
            return
        if isinstance(status, dict):
            self._status = (status, time.monotonic())

    def _status_now(self) -> dict[str, Any]:
        st = self._status
        base = {"telemetry_rate_hz": self.telemetry_rate_hz}
        if st is None:
            return {**base, "mode": None, "status_age_s": None}
        status, t = st
        return {**status, **base, "status_age_s": round(time.monotonic() - t, 3)}

    def publish(self, topic: str, cls: type[Any], msg: Any, data: bytes, t_ns: int) -> None:
        m = self._messages
        instance = msg.probe if cls is m.ProbeMsg else msg.index if cls is m.EscMsg else None
        pub = self.publisher
        pub.publish(topic, data, t_ns, instance=instance)
        if cls is m.StateMsg and pub.due("tf", t_ns):
            from rig.recorder import frame_transform_json

            pub.put("tf", frame_transform_json(msg, t_ns), t_ns)

    def close(self) -> None:
        try:
            self.server.close()
            self.publisher.close()
        finally:
            self.session.close()


def _take_frames(buf: bytearray) -> list[Any]:
    """The complete frames (length-prefixed marshal) at the start of ``buf``, unmarshalled and
    cut from it; an incomplete last frame stays for the next read."""
    out: list[Any] = []
    pos = 0
    while len(buf) - pos >= _LEN.size:
        (n,) = _LEN.unpack_from(buf, pos)
        end = pos + _LEN.size + n
        if end > len(buf):
            break
        out.append(marshal.loads(buf[pos + _LEN.size : end]))
        pos = end
    del buf[:pos]
    return out


def _serve_control(fd: int, bridge: _Bridge) -> None:
    """The I/O process's reader of the control pipe: each reply completes its command's
    future (which sends it), each status replaces the served one; returns at EOF."""
    os.set_blocking(fd, True)
    buf = bytearray()
    while True:
        try:
            chunk = os.read(fd, 65536)
        except InterruptedError:
            continue
        except OSError:
            return
        if not chunk:
            return
        buf += chunk
        for rec in _take_frames(buf):
            if rec[0] == REC_REPLY:
                bridge.complete(rec[1], rec[2])
            elif rec[0] == REC_STATUS:
                bridge.set_status(rec[1])


def _report_frame(kind: str, text: str) -> bytes:
    frame = marshal.dumps((REP_REPORT, kind, text.encode(), False, time.monotonic_ns()))
    return _LEN.pack(len(frame)) + frame


def _report(fd: int, kind: str, text: str) -> None:
    """A report on the back pipe while no bridge writes to it (else :meth:`_Bridge.send`)."""
    with contextlib.suppress(OSError):
        os.write(fd, _report_frame(kind, text))


_DISK_ERRORS = {
    errno.ENOSPC: "the disk is full",
    errno.EFBIG: "the file size limit is reached",
    errno.EDQUOT: "the disk quota is used up",
    errno.EROFS: "the file system is read-only",
    errno.EIO: "the disk reports an I/O error",
}


def _write_error(path: str, err: OSError) -> str:
    """One line on a failed log write, naming the disk's condition."""
    what = _DISK_ERRORS.get(err.errno or 0, "")
    name = errno.errorcode.get(err.errno or 0, "")
    text = err.strerror or str(err)
    return (
        f"log write to disk failed: {path}: {text}"
        + (f" [{name}]" if name else "")
        + (f" ({what})" if what else "")
        + "; the log ends there"
    )


def _limit_file_size() -> None:
    """A file size limit makes writes fail with EFBIG instead of killing us with SIGXFSZ;
    ``FLOWRIG_IO_FSIZE_LIMIT_BYTES`` sets one (a full disk at that size)."""
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    value = os.environ.get(FSIZE_LIMIT_ENV, "").strip()
    if not value:
        return
    limit = int(value)
    _soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))


def _io_main(
    conn: Any,
    log_path: str | None,
    chunk_size: int,
    metadata: dict[str, dict[str, str]],
    attachments: dict[str, bytes],
    cmd_conn: Any = None,
    bus_cfg: BusConfig | None = None,
    rig_id: str = "stand1",
    log_time_offset_ns: int = 0,
    tf_rate_hz: float = DEFAULT_TF_RATE_HZ,
    rep_conn: Any = None,
    encoding: str = "json",
) -> None:
    """The I/O process: read batches until EOF, record and publish them, finish the log
    (replies and status from ``rep_conn``, the control pipe, in a thread of their own).

    ``log_time_offset_ns`` is added to every MCAP log time: live runs stamp samples on the
    monotonic clock and log epoch nanoseconds (the offset taken once at start, so log times
    keep the monotonic clock's spacing); lockstep runs log simulated time (offset 0)."""
    # Ctrl-C in the terminal reaches the whole process group: the parent decides when to stop,
    # and the recorder must outlive it long enough to finish the file.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _limit_file_size()
    from rig.rt import ordinary_scheduling

    ordinary_scheduling()  # the control process may be SCHED_FIFO; recording is not urgent
    from rig.messages import StateMsg, encode
    from rig.recorder import Recorder, frame_transform_json

    fd = conn.fileno()
    os.set_blocking(fd, True)
    bridge: _Bridge | None = None
    cmd_fd = cmd_conn.fileno() if cmd_conn is not None else -1
    if cmd_fd >= 0:
        os.set_blocking(cmd_fd, False)
    if bus_cfg is not None:
        try:
            bridge = _Bridge(bus_cfg, rig_id, cmd_fd)
        except Exception as err:
            text = str(err)
            hint = getattr(err, "hint", "")
            _report(cmd_fd, "error", f"{text} (hint: {hint})" if hint else text)
            conn.close()
            sys.exit(3)
        _report(cmd_fd, "ready", "")
    control: threading.Thread | None = None
    if bridge is not None and rep_conn is not None:
        # Before the log is opened: a disk that blocks must not keep commands unanswered.
        control = threading.Thread(
            target=_serve_control, args=(rep_conn.fileno(), bridge), name="flowrig-replies"
        )
        control.daemon = True
        control.start()
    recorder: Recorder | None = None
    failed = False

    def write_failed(err: OSError | str) -> None:
        # Stop recording (the file keeps what reached it), go on publishing and serving, and
        # tell the control process, which stops the motors. A message the log cannot encode
        # (str) leaves a disk that works: the log is finished, its open chunk kept.
        nonlocal recorder, failed
        failed = True
        if recorder is not None:
            try:
                if isinstance(err, str):
                    recorder.close()
                else:
                    recorder.abort()
            except OSError:
                recorder.abort()
        recorder = None
        text = err if isinstance(err, str) else _write_error(str(log_path), err)
        if bridge is not None:
            bridge.send(_report_frame("error", text))
        else:
            _report(cmd_fd, "error", text)

    if log_path:
        try:
            recorder = Recorder(
                Path(log_path),
                chunk_size=chunk_size,
                metadata=metadata,
                attachments=attachments,
                tf_rate_hz=tf_rate_hz,
                encoding=encoding,
            )
        except OSError as err:
            write_failed(err)
    # per topic id: topic, class, wire struct, and the CDR encoder of its values (None: JSON)
    topics: dict[int, tuple[str, type[Any], type[Any], Callable[[Any], bytes] | None]] = {}
    buf = bytearray()
    try:
        while True:
            try:
                chunk = os.read(fd, PIPE_BYTES)  # all that is there (blocks while empty)
            except InterruptedError:
                continue
            if not chunk:
                break
            buf += chunk
            for records in _take_frames(buf):
                for rec in records:
                    kind = rec[0]
                    if kind >= 0:
                        tid, t_ns, values = rec
                        topic, cls, wire, binary = topics[tid]
                        msg = wire(*values)
                        # JSON for the bus, and for the log unless it takes this topic as CDR
                        data = encode(msg) if binary is None or bridge is not None else b""
                        if recorder is not None:
                            lt = t_ns + log_time_offset_ns
                            try:
                                logged = data if binary is None else binary(values)
                            except (struct.error, TypeError, ValueError) as err:
                                write_failed(
                                    f"log write failed: {log_path}: a {topic} message has no"
                                    f" CDR encoding ({err}); the log ends there"
                                )
                                logged = None
                            try:
                                if logged is not None and recorder is not None:
                                    recorder.write_encoded(topic, cls, logged, lt)
                                    if cls is StateMsg and recorder.transform_due(lt):
                                        recorder.write_transform(frame_transform_json(msg, lt), lt)
                            except OSError as err:
                                write_failed(err)
                        if bridge is not None:
                            bridge.publish(topic, cls, msg, data, t_ns)
                    elif kind == REC_DECLARE:
                        _, tid, topic, path = rec
                        cls = _resolve(path)
                        lay = recorder.layout(cls) if recorder is not None else None
                        topics[tid] = (
                            topic,
                            cls,
                            _wire_class(cls),
                            None if lay is None else lay.encode,
                        )
            if bridge is not None:
                bridge.drain()
            if len(chunk) < _COALESCE_BELOW_BYTES:
                # Keeping up: let a few ticks' batches gather rather than wake for each one
                # (at 800 Hz the wake-ups cost more than the work). Never when behind.
                time.sleep(_COALESCE_S)
            if bridge is not None:
                bridge.drain()
    finally:
        try:
            if recorder is not None:
                try:
                    recorder.close()
                except OSError as err:  # the disk filled up with the summary
                    write_failed(err)
        finally:
            if control is not None:
                control.join(1.0)  # the control process closes the control pipe with the main
            if bridge is not None:
                bridge.close()
            conn.close()
            if cmd_conn is not None:
                cmd_conn.close()
            if rep_conn is not None:
                rep_conn.close()
    if failed:
        sys.exit(1)


__all__ = ["InlineSink", "ProcessSink", "Sink", "SinkError"]
