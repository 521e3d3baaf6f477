"""One shared python-can bus per (interface, channel), polled without threads.

The pressure probes and the ESCs sit on one physical CAN bus, and an SLCAN adapter's serial
port can be opened by one process only once, so the CAN drivers do not own buses: they
:meth:`CanBusPool.acquire` a reference-counted :class:`SharedCanBus` and release it on close.
The last release shuts the python-can bus down.

Reception needs no thread: every driver calls :meth:`SharedCanBus.poll` from its own
``_poll_internal``; a poll drains what the interface has received (``bus.recv(timeout=0)``
until it returns None) and appends each frame to the queue of every :class:`Subscription`
whose DroneCAN data type ids match. Whichever driver polls first, each gets its own frames.

Dispatch key (DroneCAN / UAVCAN v0 message frames, 29-bit id)::

    bits 28..24 priority | bits 23..8 data type id | bit 7 service (0) | bits 6..0 source node

Error frames (``can.Message.is_error_frame``) are counted on the bus and on every
subscription, not delivered. Receive failures (``can.CanError``/``OSError`` from ``recv``)
are counted and end the poll; they never raise. Send failures (bus-off, a full transmit
queue, a closed adapter) are counted and raised as :class:`~drivers.errors.DriverIOError`
(retryable). Frames are sent with ``timeout=0``: a control loop never blocks on CAN.

Configuration fields shared by the CAN drivers are :class:`CanConfig`. ``interface = "twin"``
selects the simulator's CAN twin: it is only valid in a dry run, which rewrites it to
``interface = "virtual"`` and a private channel before the drivers are built
(:class:`drivers.twins.WireTwins`); a driver built from a config that still says ``"twin"``
raises :class:`~drivers.errors.DriverUnavailable`.

The pool is process-wide (:data:`DEFAULT_POOL`) because what it shares is: an OS-level
device (a serial port, a SocketCAN interface) is one per process. Tests may pass their own.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, NamedTuple

import can

from drivers.errors import DriverIOError, DriverUnavailable

__all__ = [
    "BITRATES",
    "DEFAULT_POOL",
    "TWIN",
    "CanBusPool",
    "CanBusStats",
    "CanConfig",
    "SharedCanBus",
    "Subscription",
]

#: The config value that selects a wire twin (replaced by the dry run before use).
TWIN: Final = "twin"
#: Classic CAN bit rates (bit/s) every common adapter supports.
BITRATES: Final = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)

_SERVICE_BIT: Final = 0x80
_MAX_POLL: Final = 10_000  # frames per poll: bounded so a flood cannot stall a tick


@dataclass(frozen=True, slots=True)
class CanConfig:
    """Bus options shared by the DroneCAN drivers (the ``[devices.probes]``/``[devices.escs]``
    keys besides ``driver``). Probes and ESCs naming the same interface and channel share one
    bus; they must then agree on the bit rate.

    * ``interface`` (str; "twin"): any python-can interface name: ``virtual``, ``slcan``,
      ``socketcan``, ``pcan``, ``gs_usb``, ...; ``"twin"`` = the simulator's bus (dry runs).
    * ``channel`` (str; ""): the interface's channel: ``/dev/ttyACM0`` (slcan), ``can0``
      (socketcan), ``PCAN_USBBUS1`` (pcan); required unless ``interface = "twin"``.
    * ``bitrate`` (int; 1000000; bit/s): nominal CAN bit rate.
    * ``local_node_id`` (int; 100): our DroneCAN node id (1..127), source of what we send.
    * ``open_delay_s`` (float; 0; s): slcan only: pause after opening the serial port, for
      adapters that reset when the port opens (Arduino-based ones need about 2 s).
    """

    interface: str = field(
        default=TWIN,
        metadata={
            "unit": "",
            "doc": "python-can interface (slcan, socketcan, pcan, gs_usb, virtual, ...); "
            "twin: the simulator's bus (dry runs only)",
        },
    )
    channel: str = field(
        default="",
        metadata={"unit": "", "doc": "channel: /dev/ttyACM0 (slcan), can0 (socketcan), ..."},
    )
    bitrate: int = field(
        default=1_000_000,
        metadata={"unit": "bit/s", "doc": "CAN bit rate", "choices": BITRATES},
    )
    local_node_id: int = field(
        default=100,
        metadata={"unit": "", "doc": "our DroneCAN node id", "ge": 1, "le": 127},
    )
    open_delay_s: float = field(
        default=0.0,
        metadata={
            "unit": "s",
            "doc": "slcan only: wait after opening the port (adapters that reset on open)",
            "ge": 0.0,
            "le": 10.0,
        },
    )

    def __post_init__(self) -> None:
        if not self.interface or not self.interface.replace("_", "").isalnum():
            raise ValueError(
                f"interface: must be a python-can interface name or 'twin', got {self.interface!r}"
            )
        if self.interface != TWIN and not self.channel:
            raise ValueError(
                f"channel: required for interface {self.interface!r} "
                "(e.g. /dev/ttyACM0 for slcan, can0 for socketcan)"
            )

    @property
    def is_twin(self) -> bool:
        """True while the config still selects the dry-run twin (not yet rewritten)."""
        return self.interface == TWIN

    @property
    def bus_name(self) -> str:
        """``interface:channel``, as printed in messages."""
        return f"{self.interface}:{self.channel}"


@dataclass(slots=True)
class CanBusStats:
    """Counters of one :class:`SharedCanBus` (monotonic)."""

    frames_rx: int = 0
    frames_tx: int = 0
    error_frames: int = 0
    recv_errors: int = 0
    send_errors: int = 0
    last_error: str = ""


class Subscription:
    """A receive queue on a :class:`SharedCanBus` for some DroneCAN data type ids.

    ``data_type_ids`` None receives every data frame (also non-DroneCAN ones). The queue keeps
    at most ``maxlen`` frames; older ones are discarded and counted in ``dropped``. The
    counters ``error_frames`` and ``bus_errors`` (receive failures) are monotonic: a driver
    compares them with the values it saw last.
    """

    __slots__ = ("_queue", "bus_errors", "data_type_ids", "dropped", "error_frames", "maxlen")

    def __init__(self, data_type_ids: frozenset[int] | None, maxlen: int) -> None:
        self.data_type_ids = data_type_ids
        self.maxlen = maxlen
        self._queue: deque[can.Message] = deque()
        self.dropped = 0
        self.error_frames = 0
        self.bus_errors = 0

    def __len__(self) -> int:
        return len(self._queue)

    def _put(self, msg: can.Message) -> None:
        q = self._queue
        if len(q) >= self.maxlen:
            q.popleft()
            self.dropped += 1
        q.append(msg)

    def drain(self) -> list[can.Message]:
        """Every queued frame, oldest first; the queue is left empty."""
        q = self._queue
        if not q:
            return []
        out = list(q)
        q.clear()
        return out


class TxFrame(NamedTuple):
    """A data frame with a 29-bit identifier sent by :meth:`SharedCanBus.send_frame`, as the
    raw-frame tap sees it: the fields of a ``can.Message`` it reads, without building one."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = True
    is_error_frame: bool = False


class SharedCanBus:
    """A python-can bus shared by several drivers; see the module docstring.

    Obtain one from :meth:`CanBusPool.acquire`; do not construct it directly.
    """

    tap: Callable[[str, can.Message | TxFrame], None] | None = None
    """Called with ("rx" | "tx", frame) for every frame (raw-frame logging); None: off."""

    between_frames: Callable[[], object] | None = None
    """Called after every :attr:`BETWEEN_EVERY` frames a poll dispatches; None: off. The
    real-time runner reads an IMU frame that arrived meanwhile here, and runs its tick: a
    burst of probe and ESC transfers (12-24 frames, 11 us each in a real-time dry run) would
    otherwise keep it waiting in the port for up to a few hundred microseconds. The tick may
    poll this bus again: that nested poll returns at once, leaving the frames dispatched so
    far to the subscriptions' drains and the rest to this poll."""

    BETWEEN_EVERY: ClassVar[int] = 4

    def __init__(self, key: tuple[str, str], bus: can.BusABC, bitrate: int) -> None:
        self.key = key
        self.bus = bus
        self.bitrate = bitrate
        self.refs = 0
        self.stats = CanBusStats()
        self._subs: list[Subscription] = []
        self._by_type: dict[int, list[Subscription]] = {}
        self._catch_all: list[Subscription] = []
        self._closed = False
        self._polling = False
        self._send_data: Callable[[int, bytes], None] | None = getattr(bus, "send_data", None)

    @property
    def name(self) -> str:
        return f"{self.key[0]}:{self.key[1]}"

    @property
    def closed(self) -> bool:
        return self._closed

    def subscribe(
        self, data_type_ids: Iterable[int] | None = None, *, maxlen: int = 4096
    ) -> Subscription:
        """A new queue receiving frames of these DroneCAN data type ids (None: all frames)."""
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        ids = None if data_type_ids is None else frozenset(data_type_ids)
        sub = Subscription(ids, maxlen)
        self._subs.append(sub)
        self._rebuild()
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        """Stop delivering to ``sub`` (no-op if it is not subscribed)."""
        if sub in self._subs:
            self._subs.remove(sub)
            self._rebuild()

    def _rebuild(self) -> None:
        self._catch_all = [s for s in self._subs if s.data_type_ids is None]
        by_type: dict[int, list[Subscription]] = {}
        for s in self._subs:
            for dtid in s.data_type_ids or ():
                by_type.setdefault(dtid, []).append(s)
        for dtid, subs in by_type.items():
            by_type[dtid] = subs + self._catch_all
        self._by_type = by_type

    def poll(self) -> int:
        """Drain the interface and dispatch; returns the number of frames received. Never
        raises: receive errors are counted (``stats.recv_errors``, ``Subscription.bus_errors``).
        A poll from inside :attr:`between_frames` returns 0 and reads nothing."""
        if self._closed or self._polling:
            return 0
        self._polling = True
        try:
            return self._poll()
        finally:
            self._polling = False

    def _poll(self) -> int:
        recv = self.bus.recv
        st = self.stats
        by_type = self._by_type
        catch_all = self._catch_all
        between, every = self.between_frames, self.BETWEEN_EVERY
        n = 0
        while n < _MAX_POLL:
            try:
                msg = recv(timeout=0)
            except (can.CanError, OSError, ValueError) as err:
                st.recv_errors += 1
                st.last_error = f"receive failed: {err}"
                for s in self._subs:
                    s.bus_errors += 1
                break
            if msg is None:
                break
            n += 1
            if self.tap is not None:
                self.tap("rx", msg)
            if msg.is_error_frame:
                st.error_frames += 1
                for s in self._subs:
                    s.error_frames += 1
                continue
            aid = msg.arbitration_id
            if msg.is_extended_id and not aid & _SERVICE_BIT:
                subs = by_type.get((aid >> 8) & 0xFFFF, catch_all)
            else:
                subs = catch_all
            for s in subs:
                s._put(msg)
            if between is not None and n % every == 0:
                between()
                if self._closed:  # the tick ended the run and let go of the bus
                    break
        st.frames_rx += n
        return n

    def send(self, frames: Sequence[can.Message]) -> None:
        """Send the frames of one transfer, in order, without blocking.

        Raises :class:`~drivers.errors.DriverIOError` (counted in ``stats.send_errors``) when
        the interface refuses a frame: bus-off, transmit queue full, adapter gone.
        """
        if self._closed:
            raise DriverIOError(f"CAN bus {self.name} is closed")
        send = self.bus.send
        for f in frames:
            try:
                send(f, timeout=0)
            except (can.CanError, OSError, ValueError) as err:
                raise self._send_failed(err) from err
            self.stats.frames_tx += 1
            if self.tap is not None:
                self.tap("tx", f)

    def send_frame(self, can_id: int, data: bytes) -> None:
        """Send one data frame with a 29-bit identifier, without blocking: the control loop's
        command, one a tick, before the rest of the tick's work. An interface with a
        ``send_data(can_id, data)`` (:class:`drivers.slcan_host.FastSlcanBus`) writes it
        without a ``can.Message``; others are sent one. Errors as :meth:`send`."""
        if self._closed:
            raise DriverIOError(f"CAN bus {self.name} is closed")
        try:
            if self._send_data is not None:
                self._send_data(can_id, data)
            else:
                self.bus.send(
                    can.Message(arbitration_id=can_id, is_extended_id=True, data=data), timeout=0
                )
        except (can.CanError, OSError, ValueError) as err:
            raise self._send_failed(err) from err
        self.stats.frames_tx += 1
        if self.tap is not None:
            self.tap("tx", TxFrame(can_id, data))

    def _send_failed(self, err: BaseException) -> DriverIOError:
        """Count a frame the interface refused; the error for the caller to raise."""
        self.stats.send_errors += 1
        self.stats.last_error = f"send failed: {err}"
        return DriverIOError(f"CAN bus {self.name}: send failed: {err}")

    def _shutdown(self) -> None:
        self._closed = True
        self._subs.clear()
        self._rebuild()
        with contextlib.suppress(Exception):  # vendor shutdown may raise anything; we are done
            self.bus.shutdown()


def _channel_key(interface: str, channel: str) -> tuple[str, str]:
    # /dev/serial/by-id/... and /dev/ttyACM0 are the same adapter: key by the real path.
    if channel.startswith("/"):
        channel = os.path.realpath(channel)
    return (interface, channel)


def _open_hint(reason: str) -> str:
    low = reason.lower()
    if "no such file" in low or "no such device" in low:
        return "port not found: is the adapter plugged in, and is the channel right?"
    if "permission denied" in low:
        return "permission denied (add the user to dialout?)"
    if "unknown interface" in low:
        return "interface: use a python-can interface name (slcan, socketcan, pcan, ...)"
    if "address family not supported" in low:
        return "this machine has no SocketCAN; use slcan, or interface = 'twin' in a dry run"
    return "check devices.*.interface and channel"


class CanBusPool:
    """Reference-counted shared buses keyed by (interface, channel). Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._buses: dict[tuple[str, str], SharedCanBus] = {}

    def __len__(self) -> int:
        return len(self._buses)

    def acquire(self, config: CanConfig, *, who: str) -> SharedCanBus:
        """The shared bus for ``config`` (opened on first use); ``who`` names the device in
        errors. Raises :class:`~drivers.errors.DriverUnavailable` if the bus cannot be opened
        (with python-can's reason), if ``config`` still says ``"twin"``, or if the bus is
        already open at another bit rate."""
        if config.is_twin:
            raise DriverUnavailable(
                f"{who}: interface 'twin' is only available in dry runs",
                hint="set interface and channel of the real CAN adapter",
            )
        key = _channel_key(config.interface, config.channel)
        with self._lock:
            shared = self._buses.get(key)
            if shared is not None:
                if shared.bitrate != config.bitrate:
                    raise DriverUnavailable(
                        f"{who}: CAN bus {config.bus_name} is already open at "
                        f"{shared.bitrate} bit/s, not {config.bitrate}",
                        hint="give every device on one bus the same bitrate",
                    )
                shared.refs += 1
                return shared
            kwargs: dict[str, Any] = {
                "interface": config.interface,
                "channel": config.channel,
                "bitrate": config.bitrate,
            }
            if config.interface == "slcan":
                kwargs["sleep_after_open"] = config.open_delay_s
            try:
                if config.interface == "slcan":
                    # python-can's slcan reads a byte per call; ours reads in chunks.
                    from drivers.slcan_host import FastSlcanBus

                    if config.open_delay_s > 0:
                        import time

                        time.sleep(config.open_delay_s)
                    bus: can.BusABC = FastSlcanBus(config.channel, config.bitrate)
                elif config.interface == "virtual":
                    # python-can's virtual bus, with a cheaper copy of each frame
                    from drivers.virtualcan import FastVirtualBus

                    bus = FastVirtualBus(channel=config.channel, bitrate=config.bitrate)
                else:
                    bus = can.Bus(**kwargs)
            except Exception as err:  # vendor backends raise anything: CanError, OSError, ...
                reason = str(err) or type(err).__name__
                raise DriverUnavailable(
                    f"{who}: cannot open CAN bus {config.bus_name}: {reason}",
                    hint=_open_hint(reason),
                ) from err
            shared = SharedCanBus(key, bus, config.bitrate)
            shared.refs = 1
            self._buses[key] = shared
            return shared

    def release(self, shared: SharedCanBus) -> None:
        """Drop one reference; the last one shuts the bus down. Safe to call on a closed bus."""
        with self._lock:
            if shared.closed:
                return
            shared.refs -= 1
            if shared.refs > 0:
                return
            self._buses.pop(shared.key, None)
        shared._shutdown()


#: The process-wide pool the CAN drivers use unless given another.
DEFAULT_POOL: Final = CanBusPool()
