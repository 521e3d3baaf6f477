"""The VectorNav VN-100 IMU driver (registered as ``"vectornav"``): serial binary output.

Source: VN-100 User Manual UM001 rev 2.22 (firmware v2.1.0.0), mirrored at
https://manualshive.com/en/manual/vectornav/vn-100/3752294 : sec. 4.2-4.4 (p.36-43, binary
output frame and the Common group fields), p.63 (register 6, ASCII async output type),
p.73 (registers 75-77, binary output configuration), p.93 (quaternion, scalar last); the error
codes of ``$VNERR`` are those of UM004 sec. 4.5. The byte-level codec is
:mod:`drivers.vectornav.protocol`, which cites the pages field by field.

What travels on the wire, and what this driver makes of it::

    host -> sensor  $VNWRG,06,0*6C                      ASCII async output off (register 6)
    sensor -> host  $VNWRG,06,0*6C                      echo (checked numerically)
    host -> sensor  $VNWRG,75,<port>,<div>,01,0331*CS   binary output 1: Common group,
                                                        TimeStartup | Quaternion | AngularRate
                                                        | Accel | Imu, at 800 Hz / div
    sensor -> host  $VNWRG,75,<port>,<div>,01,0331*CS   echo (compared as numbers, not text)
    sensor -> host  0xFA 0x01 0x31 0x03 <72 B payload> <CRC16 BE>   78 bytes per frame

    frame field   unit      ImuSample field
    TimeStartup   u64 ns    device_time_ns (the sensor's clock since power-on)
    Quaternion    4 f32     quaternion_xyzw (R_WB, scalar last: x, y, z, w)
    AngularRate   3 f32     omega_B_rad_s (rad/s, body frame, bias-compensated)
    Accel         3 f32     accel_B_m_s2 (m/s², body frame, compensated specific force)
    Imu           6 f32     (uncompensated accel + gyro; decoded, not used)

Each frame becomes one :class:`~drivers.samples.ImuSample` stamped ``t_ns = clock.now_ns()``
when its last byte was read (the asyncio reader callback), with a per-driver ``seq``; frames
completed by one read (USB adapters deliver bursts) are stamped back from that time by their
TimeStartup differences (see :class:`ImuFrameDecoder`).

Options (``[devices.imu]`` with ``driver = "vectornav"``) are :class:`VectorNavImu.Config`.
``port = "twin"`` is valid only in a dry run, which replaces it with the pty of the VN-100
twin (:class:`drivers.twins.WireTwins`) before the driver is built; otherwise
:meth:`VectorNavImu.from_config` raises :class:`~drivers.errors.DriverUnavailable` ("... 'twin'
is only available in dry runs").

Link faults: CRC failures, truncated frames and garbage are skipped by the stream parser
(which resynchronises on the next valid frame) and counted as bad; a port that vanishes (read
error or EOF, e.g. a USB adapter unplugged) is closed and reopened with exponential back-off
from the event loop, and reconfigured; reads meanwhile raise
:class:`~drivers.errors.DeviceTimeout`. Nothing here raises out of the event loop's callbacks.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import select
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import serial

from drivers.base import Clock, ImuDriver
from drivers.errors import DeviceTimeout, DriverIOError, DriverUnavailable
from drivers.registry import DeviceContext
from drivers.samples import ImuSample
from drivers.vectornav.protocol import (
    IMU_RATE_HZ,
    MASK_USUAL,
    REG_ASYNC_OUTPUT_TYPE,
    REG_BINARY_OUTPUT_1,
    BinaryOutputConfig,
    BinaryStreamParser,
    ErrorReply,
    RegisterReply,
    build_async_output_off,
    parse_reply,
)

__all__ = ["TWIN", "VN_BAUD_RATES", "ImuFrameDecoder", "VectorNavImu", "VnLinkStats"]

#: The config value that selects the wire twin (replaced by the dry run before use).
TWIN: Final = "twin"
#: Serial baud rates of the VN-100 (UM001 register 5).
VN_BAUD_RATES: Final = (9600, 19200, 38400, 57600, 115200, 128000, 230400, 460800, 921600)
#: How long one configuration command waits for its echo, and how often it is sent.
REPLY_TIMEOUT_S: Final = 0.25
COMMAND_ATTEMPTS: Final = 2
MAX_BACKOFF_S: Final = 2.0
#: Frames kept for a reader that falls behind; older ones are discarded (and counted).
MAX_QUEUED_FRAMES: Final = 16
_READ_CHUNK: Final = 65536

_new = object.__new__
_set_t = ImuSample.__dict__["t_ns"].__set__
_set_seq = ImuSample.__dict__["seq"].__set__
_set_dev = ImuSample.__dict__["device_time_ns"].__set__
_set_q = ImuSample.__dict__["quaternion_xyzw"].__set__
_set_w = ImuSample.__dict__["omega_B_rad_s"].__set__
_set_a = ImuSample.__dict__["accel_B_m_s2"].__set__


@dataclass(slots=True)
class VnLinkStats:
    """Counters of the serial link (monotonic).

    ``frames``: samples produced; ``bad_events``: CRC failures plus runs of garbage (each
    counted once, a run being the bytes between two valid frames); ``incomplete``: frames
    without the fields the rig needs; ``overruns``: samples discarded because the reader fell
    ``MAX_QUEUED_FRAMES`` behind; ``port_losses`` / ``reopen_attempts``: the port vanished /
    reopen tries; ``reconfigures``: configuration re-sent after silence.
    """

    frames: int = 0
    bad_events: int = 0
    incomplete: int = 0
    overruns: int = 0
    port_losses: int = 0
    reopen_attempts: int = 0
    reconfigures: int = 0


class ImuFrameDecoder:
    """Bytes -> :class:`ImuSample`: the per-frame hot path, without any I/O.

    ``feed(data, t_ns)`` returns the samples of the frames ``data`` completes, numbered from
    ``seq`` on. ``t_ns`` is the host time the bytes were read: the last frame completed then;
    when one read completes several frames (USB-serial adapters deliver in bursts), each earlier
    frame is stamped earlier by its TimeStartup difference to the last one (ignored if
    implausible: negative or over 1 s), never before the previous sample. Frames lacking
    Quaternion, AngularRate or Accel are counted in ``incomplete`` and skipped. ``bad_events``
    grows by one per CRC failure and per run of skipped bytes not explained by one (garbage,
    truncation).
    """

    __slots__ = (
        "_seen_crc",
        "_seen_resyncs",
        "bad_events",
        "incomplete",
        "last_t_ns",
        "parser",
        "seq",
    )

    def __init__(self, parser: BinaryStreamParser | None = None) -> None:
        self.parser = parser or BinaryStreamParser()
        self.seq = 0
        self.bad_events = 0
        self.incomplete = 0
        self.last_t_ns = -(2**63)
        self._seen_crc = 0
        self._seen_resyncs = 0

    def feed(self, data: bytes, t_ns: int) -> list[ImuSample]:
        parser = self.parser
        whole = parser.take_whole(data)
        if whole is not None:  # one read, one frame: the usual case, without a VnFrame
            (it, iq, iw, ia), v = whole
            if iq < 0 or iw < 0 or ia < 0:
                self.incomplete += 1
                return []
            t = t_ns if t_ns >= self.last_t_ns else self.last_t_ns
            self.last_t_ns = t
            self.seq += 1
            dev = -1 if it < 0 else v[it]
            return [_sample(t, self.seq, dev, v[iq : iq + 4], v[iw : iw + 3], v[ia : ia + 3])]
        frames = parser.feed(data)
        st = parser.stats
        if st.resyncs != self._seen_resyncs or st.crc_failures != self._seen_crc:
            crc = st.crc_failures - self._seen_crc
            runs = st.resyncs - self._seen_resyncs
            # A CRC failure opens a run of skipped bytes; count such a run once.
            self.bad_events += crc + max(0, runs - crc)
            self._seen_crc = st.crc_failures
            self._seen_resyncs = st.resyncs
        if not frames:
            return []
        out: list[ImuSample] = []
        seq = self.seq
        last_dev = frames[-1].time_startup_ns if len(frames) > 1 else None
        prev_t = self.last_t_ns
        for f in frames:
            q = f.quaternion_xyzw
            w = f.angular_rate_rad_s
            a = f.accel_m_s2
            if q is None or w is None or a is None:
                self.incomplete += 1
                continue
            t_dev = f.time_startup_ns
            t = t_ns
            if last_dev is not None and t_dev is not None and 0 <= last_dev - t_dev < 1_000_000_000:
                t -= last_dev - t_dev
            if t < prev_t:
                t = prev_t
            prev_t = t
            seq += 1
            out.append(_sample(t, seq, -1 if t_dev is None else t_dev, q, w, a))
        self.seq = seq
        self.last_t_ns = prev_t
        return out


def _sample(t_ns: int, seq: int, device_time_ns: int, q: Any, w: Any, a: Any) -> ImuSample:
    # ImuSample is frozen: its generated __init__ costs one object.__setattr__ per field;
    # setting the slots directly halves the cost of this per-frame path.
    s = _new(ImuSample)
    _set_t(s, t_ns)
    _set_seq(s, seq)
    _set_dev(s, device_time_ns)
    _set_q(s, q)
    _set_w(s, w)
    _set_a(s, a)
    return s


def _unavailable(name: str, port: str, err: BaseException) -> DriverUnavailable:
    """A serial open error as one clear line."""
    code = getattr(err, "errno", None)
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return DriverUnavailable(
            f"{name}: {port}: port not found",
            hint="is the sensor plugged in? `ls /dev/serial/by-id/` lists serial adapters",
        )
    if code in (errno.EACCES, errno.EPERM):
        return DriverUnavailable(
            f"{name}: {port}: permission denied (add the user to dialout?)",
            hint="sudo usermod -aG dialout $USER, then log in again",
        )
    if code in (errno.EBUSY, errno.EAGAIN):
        return DriverUnavailable(
            f"{name}: {port}: port busy: another process has it open",
            hint="close the other program (`fuser -v PORT` shows it)",
        )
    return DriverUnavailable(f"{name}: {port}: cannot open: {err}")


class VectorNavImu(ImuDriver):
    """A VN-100 on a serial port, streaming binary output (see the module docstring)."""

    driver_name = "vectornav"
    delivers_directly = True  # frames are read by an event-loop reader (_on_readable)
    FIELD_MASK: Final = MASK_USUAL

    @dataclass(frozen=True, slots=True)
    class Config:
        """``[devices.imu]`` options of the VN-100 driver.

        * ``port`` (str; "twin"): serial device, e.g. ``/dev/serial/by-id/usb-FTDI_...``;
          ``"twin"``: the simulator's VN-100 (dry runs only).
        * ``baud`` (int; 921600; bit/s): the sensor's serial baud rate (register 5).
        * ``async_port`` (1 or 2; 1): which serial port of the sensor this cable is; the
          binary output is enabled on that port.
        * ``rate_divisor`` (int 1..800; 1): output rate = 800 Hz / divisor; ``loop.rate_hz``
          must equal it.
        * ``timeout_s`` (float; 0.1; s): a read without a frame this long raises DeviceTimeout.
        * ``configure`` (bool; true): write registers 6 and 75 at open (and again after a
          reconnect or a silence); false: use the sensor as it is configured.
        * ``reconnect_backoff_s`` (float; 0.05; s): first retry delay after the port
          vanished; doubled per failed try, up to 2 s.
        """

        port: str = field(
            default=TWIN,
            metadata={"unit": "", "doc": "serial device path; twin: the simulator's VN-100"},
        )
        baud: int = field(
            default=921600,
            metadata={"unit": "bit/s", "doc": "serial baud rate", "choices": VN_BAUD_RATES},
        )
        async_port: int = field(
            default=1,
            metadata={"unit": "", "doc": "sensor serial port of this cable", "choices": (1, 2)},
        )
        rate_divisor: int = field(
            default=1,
            metadata={"unit": "", "doc": "output rate = 800 Hz / divisor", "ge": 1, "le": 800},
        )
        timeout_s: float = field(
            default=0.1,
            metadata={
                "unit": "s",
                "doc": "no frame this long: DeviceTimeout",
                "gt": 0.0,
                "le": 10.0,
            },
        )
        configure: bool = field(
            default=True,
            metadata={"unit": "", "doc": "write the output registers at open and check echoes"},
        )
        reconnect_backoff_s: float = field(
            default=0.05,
            metadata={
                "unit": "s",
                "doc": "first reopen delay after the port vanished (doubles, max 2 s)",
                "gt": 0.0,
                "le": 10.0,
            },
        )

        @property
        def rate_hz(self) -> float:
            """The output rate this config asks for: 800 Hz / ``rate_divisor``."""
            return IMU_RATE_HZ / self.rate_divisor

        @property
        def binary_output(self) -> BinaryOutputConfig:
            """The register-75 contents written at open."""
            return BinaryOutputConfig(self.async_port, self.rate_divisor, MASK_USUAL)

    def __init__(self, name: str, clock: Clock, config: Config) -> None:
        super().__init__(name, clock)
        self.config = config
        self.decoder = ImuFrameDecoder()
        self.stats = VnLinkStats()
        self._queue: deque[ImuSample] = deque()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._serial: serial.Serial | None = None
        self._fd: int | None = None
        self._taken = False
        """take_waiting read the port since the reader callback last ran: the event loop may
        still run the callback for readiness it saw before that read."""
        self._waiter: asyncio.Future[None] | None = None
        self._reply: asyncio.Future[RegisterReply | ErrorReply | None] | None = None
        self._reply_register = -1
        self._reopen: asyncio.TimerHandle | None = None
        self._backoff_s = config.reconnect_backoff_s
        self._configuring = False
        self._last_reconfigure = -1e9
        self._seen_bad = 0
        self._seen_incomplete = 0
        self._seen_lines = 0

    @classmethod
    def from_config(cls, name: str, config: Config, ctx: DeviceContext) -> VectorNavImu:
        if config.port == TWIN:
            raise DriverUnavailable(
                f"{name}: port 'twin' is only available in dry runs",
                hint="set devices.imu.port to the sensor's serial device, or run `rig sim`",
            )
        return cls(name, ctx.clock, config)

    @property
    def connected(self) -> bool:
        """True while the serial port is open (False between a loss and the reopen)."""
        return self._fd is not None

    # --- port ---------------------------------------------------------------------------

    def _open_port(self) -> None:
        """Open the port non-blocking and start reading; DriverUnavailable on failure."""
        cfg = self.config
        if cfg.port == TWIN:
            raise DriverUnavailable(f"{self.name}: port 'twin' is only available in dry runs")
        try:
            ser = serial.Serial(cfg.port, cfg.baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError) as err:
            raise _unavailable(self.name, cfg.port, err) from err
        except ValueError as err:  # pyserial: a baud rate the port cannot do
            raise DriverUnavailable(f"{self.name}: {cfg.port}: {err}") from err
        try:
            fd = ser.fileno()
            os.set_blocking(fd, False)
            ser.reset_input_buffer()  # bytes from before we opened are of unknown age
        except (serial.SerialException, OSError) as err:
            ser.close()
            raise _unavailable(self.name, cfg.port, err) from err
        self.decoder.parser.reset()
        self._serial, self._fd = ser, fd
        assert self._loop is not None
        self._loop.add_reader(fd, self._on_readable)

    def _drop_port(self) -> None:
        fd, ser = self._fd, self._serial
        self._fd = self._serial = None
        if fd is not None and self._loop is not None:
            self._loop.remove_reader(fd)
        if ser is not None:
            with contextlib.suppress(Exception):  # the device may already be gone
                ser.close()

    def _write(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None:
            return False
        try:
            return os.write(fd, data) == len(data)
        except OSError:
            return False  # a full or vanished port; the reader notices a vanished one

    # --- reader callback (the per-frame path) -------------------------------------------

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        if self._taken:
            # A serial port read with nothing in it returns b"" (VMIN = VTIME = 0), which
            # below means the device is gone: after take_waiting, look before reading.
            self._taken = False
            if not _readable_now(fd):
                return
        try:
            data = os.read(fd, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._port_lost(f"read error: {err.strerror}")
            return
        if not data:
            self._port_lost("end of file (device gone)")
            return
        now = self.clock.now_ns()
        if self.raw_tap is not None:
            self.raw_tap(now, data)
        samples = self.decoder.feed(data, now)
        dec = self.decoder
        if dec.bad_events != self._seen_bad:
            self._note_bad(dec.bad_events - self._seen_bad, self._bad_detail())
            self._seen_bad = dec.bad_events
        if dec.incomplete != self._seen_incomplete:
            if not self._configuring:  # frames of the old setup may arrive while we configure
                self._note_bad(
                    dec.incomplete - self._seen_incomplete,
                    "frames lack Quaternion/AngularRate/Accel: set configure = true "
                    "or write register 75 with fields 0x0331",
                )
            self._seen_incomplete = dec.incomplete
        if dec.parser.stats.ascii_lines != self._seen_lines:
            self._seen_lines = dec.parser.stats.ascii_lines
            self._handle_lines()
        if samples:
            self.stats.frames += len(samples)
            if self.on_sample is not None:
                for s in samples:
                    self._deliver(s)
                return
            q = self._queue
            q.extend(samples)
            over = len(q) - MAX_QUEUED_FRAMES
            if over > 0:
                for _ in range(over):
                    q.popleft()
                self.stats.overruns += over
            w = self._waiter
            if w is not None and not w.done():
                w.set_result(None)

    def _bad_detail(self) -> str:
        st = self.decoder.parser.stats
        return f"{st.crc_failures} CRC failures, {st.bytes_skipped} bytes skipped"

    def _handle_lines(self) -> None:
        for line in self.decoder.parser.pop_ascii_lines():
            reply = parse_reply(line)
            if isinstance(reply, ErrorReply):
                fut = self._reply
                if fut is not None and not fut.done():
                    fut.set_result(reply)
                else:
                    self._note_bad(1, f"sensor replied $VNERR {reply.description}")
            elif isinstance(reply, RegisterReply) and reply.write:
                fut = self._reply
                if fut is not None and not fut.done() and reply.register == self._reply_register:
                    fut.set_result(reply)
                elif reply.register == REG_BINARY_OUTPUT_1 and not reply.confirms(
                    REG_BINARY_OUTPUT_1, self.config.binary_output
                ):
                    self._note_bad(1, f"register 75 echo {reply.values} is not what was sent")
            # other lines (async ASCII output such as $VNYMR) carry nothing we use

    # --- lifecycle ----------------------------------------------------------------------

    async def _open_internal(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._open_port()
        if self.config.configure:
            try:
                await self._configure()
            except BaseException:
                self._drop_port()
                raise
        self._queue.clear()  # samples of the old configuration

    async def _close_internal(self) -> None:
        if self._reopen is not None:
            self._reopen.cancel()
            self._reopen = None
        self._drop_port()
        for fut in (self._waiter, self._reply):
            if fut is not None:
                _wake(fut)  # a pending read() then raises DriverIOError, not CancelledError

    async def _configure(self) -> None:
        """Register 6 off, then register 75; each echo checked as numbers."""
        self._configuring = True
        try:
            await self._transact(
                build_async_output_off(),
                REG_ASYNC_OUTPUT_TYPE,
                lambda r: bool(r.values) and r.values[0].isdigit() and int(r.values[0]) == 0,
            )
            bo = self.config.binary_output
            await self._transact(
                bo.command(), REG_BINARY_OUTPUT_1, lambda r: r.confirms(REG_BINARY_OUTPUT_1, bo)
            )
        finally:
            self._configuring = False

    async def _transact(
        self, command: bytes, register: int, confirms: Callable[[RegisterReply], bool]
    ) -> None:
        loop = self._loop
        assert loop is not None
        port = self.config.port
        text = command.decode("ascii").strip()
        for _ in range(COMMAND_ATTEMPTS):
            fut: asyncio.Future[RegisterReply | ErrorReply | None] = loop.create_future()
            self._reply, self._reply_register = fut, register
            if not self._write(command):
                raise DriverUnavailable(f"{self.name}: {port}: cannot write {text}")
            handle = loop.call_later(REPLY_TIMEOUT_S, _wake, fut)
            try:
                reply = await fut
            finally:
                handle.cancel()
                self._reply = None
            if reply is None:
                continue  # no echo in time: send again
            if isinstance(reply, ErrorReply):
                raise DriverUnavailable(
                    f"{self.name}: {port}: the sensor answered {text} with "
                    f"$VNERR {reply.description}",
                    hint="check async_port and rate_divisor; is this a VN-100?",
                )
            if confirms(reply):
                return
            raise DriverUnavailable(
                f"{self.name}: {port}: the sensor echoed {text} as register {reply.register} "
                f"= {','.join(reply.values)}",
                hint="the sensor did not take the configuration; is this a VN-100?",
            )
        raise DriverUnavailable(
            f"no reply from {port}: wrong baud rate or not a VectorNav?",
            hint=f"devices.imu.baud is {self.config.baud}; the sensor's factory rate is 115200",
        )

    def _send_configuration(self) -> None:
        """Fire-and-forget configuration (after a reopen or a silence); echoes are checked
        by the line handler as they arrive."""
        self._write(build_async_output_off())
        self._write(self.config.binary_output.command())

    # --- loss and reopen ----------------------------------------------------------------

    def _port_lost(self, why: str) -> None:
        self._drop_port()
        self.stats.port_losses += 1
        self._detail = f"{self.config.port}: port lost ({why}); reconnecting"
        self._schedule_reopen(self._backoff_s)

    def _schedule_reopen(self, delay_s: float) -> None:
        if self._closed or self._loop is None:
            return
        self._reopen = self._loop.call_later(delay_s, self._try_reopen)

    def _try_reopen(self) -> None:
        self._reopen = None
        if self._closed or self._fd is not None:
            return
        self.stats.reopen_attempts += 1
        try:
            self._open_port()
        except DriverUnavailable as err:
            self._backoff_s = min(MAX_BACKOFF_S, 2.0 * self._backoff_s)
            self._detail = f"reconnecting: {err}"
            self._schedule_reopen(self._backoff_s)
            return
        self._backoff_s = self.config.reconnect_backoff_s
        self._note_reconnect()
        self._detail = f"{self.config.port}: reconnected"
        if self.config.configure:
            self._send_configuration()

    # --- read ---------------------------------------------------------------------------

    def sample_waiting(self) -> bool:
        return bool(self._queue)

    def take_waiting(self) -> bool:
        fd = self._fd
        if fd is None or not _readable_now(fd):
            return False
        self._on_readable()
        self._taken = True
        return True

    async def _read_internal(self) -> ImuSample:
        q = self._queue
        if q:
            return q.popleft()
        if not self._open or self._loop is None:
            raise DriverIOError(f"{self.name}: read while not open")
        if self._waiter is not None:
            raise RuntimeError(f"{self.name}: read() called concurrently")
        loop = self._loop
        fut: asyncio.Future[None] = loop.create_future()
        self._waiter = fut
        handle = loop.call_later(self.config.timeout_s, _wake, fut)
        try:
            await fut
        finally:
            handle.cancel()
            self._waiter = None
        if q:
            return q.popleft()
        if self._closed:
            raise DriverIOError(f"{self.name}: closed while reading")
        self._on_silence(loop.time())
        state = "port lost, reconnecting" if self._fd is None else "port open"
        raise DeviceTimeout(
            f"{self.name}: no frame from {self.config.port} within "
            f"{self.config.timeout_s * 1e3:.0f} ms ({state})",
            hint="check the cable, baud rate and the sensor's power",
        )

    def _on_silence(self, now_s: float) -> None:
        # A sensor that reset (power glitch) comes back with its factory output: binary off.
        # Re-sending the configuration costs two short lines; at most once a second.
        if self.config.configure and self._fd is not None and now_s - self._last_reconfigure >= 1.0:
            self._last_reconfigure = now_s
            self.stats.reconfigures += 1
            self._send_configuration()


def _readable_now(fd: int) -> bool:
    """Whether a read of ``fd`` would return at once (data, end of file or an error)."""
    try:
        ready, _, _ = select.select([fd], [], [], 0)
    except (OSError, ValueError):
        return True  # closed under us: the read says what happened
    return bool(ready)


def _wake(fut: asyncio.Future[Any]) -> None:
    """Timer callback: wake the waiter with None (a timeout; it then sees what it has)."""
    if not fut.done():
        fut.set_result(None)
