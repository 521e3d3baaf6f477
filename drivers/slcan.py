"""SLCAN (Lawicel ASCII) USB-CAN adapter twin on a pseudo-terminal.

:class:`SlcanPtyBridge` opens a pty pair and plays a Lawicel-style serial CAN adapter on the
master side; its CAN side is any python-can bus (normally ``interface="virtual"``). Another
thread or process then opens the pty *slave* path with python-can's ``slcan`` interface and
is on the twin bus, exactly as it would be through a CANable / CANUSB on ``/dev/ttyACM0``::

    twin = can.Bus(interface="virtual", channel="rig", receive_own_messages=False)
    with SlcanPtyBridge(twin) as bridge:
        host = can.Bus(interface="slcan", channel=bridge.slave_path, bitrate=1_000_000,
                       sleep_after_open=0)   # python-can otherwise sleeps 2 s after opening

Wire format (host -> adapter commands and adapter -> host replies are ASCII lines ending in
CR, 0x0D; the adapter answers every command with CR = OK or BELL, 0x07 = error)::

    Sn           bit rate n: 0=10k 1=20k 2=50k 3=100k 4=125k 5=250k 6=500k 7=800k 8=1M
                 (channel must be closed)
    sxxyy        SJA1000 BTR0/BTR1 register values (hex), channel closed
    O / L / C    open normal / open listen-only / close the CAN channel
    tiiiLdd..    send standard frame: iii 3 hex digits (000..7FF), L dlc digit 0..8,
                 then L data bytes as 2 hex digits each
    TiiiiiiiiLdd..  send extended frame: 8 hex id digits (00000000..1FFFFFFF)
    riiiL / RiiiiiiiiL  send standard / extended remote frame (no data bytes)
    V / v        version: reply "Vhhss" / "vhhss" (hh hardware, ss software, decimal digits)
    N            serial number: reply "Nxxxx"
    F            status flags (channel open): reply "Fxx", xx hex, cleared when read:
                 bit 3 data overrun (frames dropped because the host did not read),
                 bit 7 bus error (a frame could not be sent on the twin bus)
    Z0 / Z1      timestamps off / on (channel closed). With Z1 every received-frame line
                 gets 4 more hex digits: milliseconds 0000..EA5F, wrapping at 60000
    M / m        acceptance code / mask: only the accept-all values M00000000 and mFFFFFFFF
                 are acknowledged (the twin does not filter); others get BELL
    (empty line) OK; hosts send a few bare CRs to resynchronise

Frames received on the twin bus while the channel is open are written to the host with the
same t/T/r/R line syntax (data bytes uppercase hex). Transmit commands are acknowledged with
a bare CR (a real CANUSB in auto-poll mode answers "z"/"Z" + CR; python-can ignores both).
Anything unparseable gets BELL and is counted in :attr:`SlcanPtyBridge.stats`; no input can
stop the bridge thread. CAN FD (d/D/b/B) and error frames are not part of classic Lawicel and
are rejected/dropped (counted).
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import threading
import tty
from dataclasses import dataclass
from types import TracebackType
from typing import Final, TypeAlias

import can

from control.record import record

__all__ = [
    "BELL",
    "BITRATES",
    "CR",
    "FLAG_BUS_ERROR",
    "FLAG_DATA_OVERRUN",
    "SlcanBridgeStats",
    "SlcanCommand",
    "SlcanFrame",
    "SlcanLine",
    "SlcanMalformed",
    "SlcanPtyBridge",
    "format_slcan_frame",
    "frame_message",
    "parse_slcan_line",
]

CR: Final = b"\r"
BELL: Final = b"\a"

BITRATES: Final[dict[int, int]] = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 800_000,  # Lawicel; python-can maps 750000 to S7 (the CANable firmware's value)
    8: 1_000_000,
}

_HEX: Final = frozenset(b"0123456789abcdefABCDEF")
_STD_ID_MAX: Final = 0x7FF
_EXT_ID_MAX: Final = 0x1FFFFFFF
_TIMESTAMP_WRAP_MS: Final = 60_000
_MAX_LINE: Final = 64  # longest legal line is 27 chars ("T" + 8 + 1 + 16 + 4 timestamp)

# F status flag bits
FLAG_DATA_OVERRUN: Final = 0x08
FLAG_BUS_ERROR: Final = 0x80


def _is_hex(b: bytes) -> bool:
    return all(c in _HEX for c in b)


# --------------------------------------------------------------------------------------------
# Pure parser / formatter
# --------------------------------------------------------------------------------------------


@record
class SlcanFrame:
    """A t/T/r/R line: a classic CAN frame, optionally with the Z1 timestamp (ms, 0..0xFFFF)."""

    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    dlc: int
    data: bytes
    timestamp_ms: int | None = None

    @classmethod
    def from_message(cls, msg: can.Message, timestamp_ms: int | None = None) -> SlcanFrame:
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        dlc = msg.dlc if msg.is_remote_frame else len(data)
        return cls(
            msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, dlc, data, timestamp_ms
        )

    def to_message(self, timestamp: float = 0.0) -> can.Message:
        """The frame as a ``can.Message`` stamped ``timestamp`` (s)."""
        return can.Message(
            timestamp=timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            dlc=self.dlc,
            data=None if self.is_remote_frame else self.data,
        )


@dataclass(frozen=True, slots=True)
class SlcanCommand:
    """A non-frame line: ``command`` is its first letter ("" for an empty line)."""

    command: str
    argument: str


@dataclass(frozen=True, slots=True)
class SlcanMalformed:
    """A line that is not valid Lawicel syntax; ``reason`` says why."""

    line: bytes
    reason: str


SlcanLine: TypeAlias = SlcanFrame | SlcanCommand | SlcanMalformed


# A frame line as it comes off the wire: letter, identifier, dlc, hex digits (data and the
# optional timestamp, told apart by their count), the CR. Matching lines are parsed here; every
# other line, and a match the fast path cannot vouch for (a count or id out of range), goes to
# the strict parser, which says what is wrong. Both give the same result for every line
# (tests/test_slcan.py compares them on generated lines).
_FRAME_LINE: Final = re.compile(
    rb"([tTrR])([0-9A-Fa-f]{3}(?:[0-9A-Fa-f]{5})?)([0-8])([0-9A-Fa-f]*)\r?"
)


def _frame_fields(line: bytes) -> tuple[int, bool, bool, int, bytes, int | None] | None:
    """(id, extended, remote, dlc, data, timestamp ms) of a well-formed frame line by the
    fast path (:data:`_FRAME_LINE`); None for any other line."""
    m = _FRAME_LINE.fullmatch(line)
    if m is None:
        return None
    kind, ident, dlc_digit, digits = m.groups()
    extended = kind in b"TR"
    if len(ident) != (8 if extended else 3):
        return None
    can_id = int(ident, 16)
    if can_id > (_EXT_ID_MAX if extended else _STD_ID_MAX):
        return None
    remote = kind in b"rR"
    dlc = dlc_digit[0] - 0x30
    n_hex = 0 if remote else 2 * dlc
    n = len(digits)
    if n != n_hex and n != n_hex + 4:
        return None
    data = bytes.fromhex(digits[:n_hex].decode("ascii"))
    return can_id, extended, remote, dlc, data, int(digits[n_hex:], 16) if n > n_hex else None


def frame_message(line: bytes, timestamp: float) -> can.Message | None:
    """The ``can.Message`` (stamped ``timestamp``, s) of a well-formed frame line, or None for
    any other line (then :func:`parse_slcan_line` says what it is). The host's receive path."""
    f = _frame_fields(line)
    if f is None:
        return None
    can_id, extended, remote, dlc, data, _ts = f
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=dlc,
        data=None if remote else data,
    )


def parse_slcan_line(line: bytes) -> SlcanLine:
    """Parse one line (with or without its trailing CR; LFs around it are ignored).

    Never raises: anything that is not a well-formed Lawicel line comes back as
    :class:`SlcanMalformed`. Frame lines are checked strictly: exact id width and range,
    dlc digit 0..8, exactly 2*dlc hex data digits (none for r/R), optionally followed by a
    4-digit hex timestamp and nothing else.
    """
    f = _frame_fields(line)
    if f is not None:
        return SlcanFrame(*f)
    return _parse_strict(line)


def _parse_strict(line: bytes) -> SlcanLine:
    """:func:`parse_slcan_line` the long way: every check, and the reason for a refusal."""
    original = bytes(line)
    raw = original[:-1] if original.endswith(CR) else original
    raw = raw.strip(b"\n")
    if not raw:
        return SlcanCommand("", "")
    if any(c < 0x20 or c > 0x7E for c in raw):
        return SlcanMalformed(original, "non-printable byte")
    kind = chr(raw[0])
    if kind in "tTrR":
        return _parse_frame(raw, original)
    if not kind.isalpha():
        return SlcanMalformed(original, f"{kind!r} is not a command letter")
    return SlcanCommand(kind, raw[1:].decode("ascii"))


def _parse_frame(raw: bytes, original: bytes) -> SlcanFrame | SlcanMalformed:
    kind = chr(raw[0])
    extended = kind in "TR"
    remote = kind in "rR"
    id_len = 8 if extended else 3
    if len(raw) < 2 + id_len:
        return SlcanMalformed(original, "frame line too short")
    id_field = raw[1 : 1 + id_len]
    if not _is_hex(id_field):
        return SlcanMalformed(original, "identifier is not hex")
    can_id = int(id_field, 16)
    if can_id > (_EXT_ID_MAX if extended else _STD_ID_MAX):
        return SlcanMalformed(original, f"identifier 0x{can_id:X} out of range")
    dlc_char = raw[1 + id_len]
    if not 0x30 <= dlc_char <= 0x38:
        return SlcanMalformed(original, f"dlc {chr(dlc_char)!r} is not 0..8")
    dlc = dlc_char - 0x30
    pos = 2 + id_len
    n_hex = 0 if remote else 2 * dlc
    data_field = raw[pos : pos + n_hex]
    if len(data_field) < n_hex or not _is_hex(data_field):
        return SlcanMalformed(original, f"expected {n_hex} hex data digits")
    rest = raw[pos + n_hex :]
    timestamp_ms: int | None = None
    if rest:
        if len(rest) != 4 or not _is_hex(rest):
            return SlcanMalformed(original, "trailing characters after the data")
        timestamp_ms = int(rest, 16)
    return SlcanFrame(
        can_id, extended, remote, dlc, bytes.fromhex(data_field.decode("ascii")), timestamp_ms
    )


def format_slcan_frame(msg: can.Message, timestamp_ms: int | None = None) -> bytes:
    """The t/T/r/R line (ending in CR) for a classic frame; ``timestamp_ms`` 0..0xFFFF or None.

    Raises ``ValueError`` for frames Lawicel SLCAN cannot carry: error frames, CAN FD,
    more than 8 data bytes, identifiers out of range.
    """
    if msg.is_error_frame:
        raise ValueError("SLCAN has no error-frame line")
    if msg.is_fd:
        raise ValueError("CAN FD frames are not part of classic Lawicel SLCAN")
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        if not 0 <= can_id <= _EXT_ID_MAX:
            raise ValueError(f"extended identifier 0x{can_id:X} out of range")
        head = f"{'R' if msg.is_remote_frame else 'T'}{can_id:08X}"
    else:
        if not 0 <= can_id <= _STD_ID_MAX:
            raise ValueError(f"standard identifier 0x{can_id:X} out of range")
        head = f"{'r' if msg.is_remote_frame else 't'}{can_id:03X}"
    if msg.is_remote_frame:
        if not 0 <= msg.dlc <= 8:
            raise ValueError(f"remote frame dlc {msg.dlc} out of range 0..8")
        body = str(msg.dlc)
    else:
        data = bytes(msg.data)
        if len(data) > 8:
            raise ValueError(f"{len(data)} data bytes; classic CAN carries at most 8")
        body = f"{len(data)}{data.hex().upper()}"
    if timestamp_ms is not None:
        if not 0 <= timestamp_ms <= 0xFFFF:
            raise ValueError(f"timestamp_ms {timestamp_ms} out of range 0..0xFFFF")
        body += f"{timestamp_ms:04X}"
    return (head + body).encode("ascii") + CR


# --------------------------------------------------------------------------------------------
# The adapter twin
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class SlcanBridgeStats:
    """Counters of a :class:`SlcanPtyBridge` (updated by its thread only)."""

    lines: int = 0  # host lines processed, incl. bad ones
    malformed_lines: int = 0  # unparseable (or overlong) lines, answered with BELL
    rejected_commands: int = 0  # well-formed but unknown / not allowed now, answered with BELL
    frames_to_bus: int = 0  # host t/T/r/R lines sent on the twin bus
    frames_from_bus: int = 0  # twin-bus frames written to the host
    frames_dropped: int = 0  # twin-bus frames not written: channel closed, FD/error, overrun
    bus_errors: int = 0  # bus.send / bus.recv raised


class SlcanPtyBridge:
    """Lawicel SLCAN adapter twin: pty master <-> ``bus`` (see the module docstring).

    ``bus`` is not owned: the caller shuts it down after :meth:`close`. It should be created
    with ``receive_own_messages=False`` so frames the host sends are not echoed back to it.
    ``poll_interval_s`` (s, default 0.001) is how often the bus is polled when the host is
    silent. ``max_pending_bytes`` caps the bytes buffered for a host that does not read;
    frames beyond it are dropped and flag a data overrun. ``hardware_version`` and
    ``software_version`` (0..99) and ``serial_number`` (4 characters) answer V, v and N.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        poll_interval_s: float = 0.001,
        max_pending_bytes: int = 65_536,
        hardware_version: int = 10,
        software_version: int = 13,
        serial_number: str = "FR01",
    ) -> None:
        if not 0 < poll_interval_s <= 1.0:
            raise ValueError(f"poll_interval_s must be in (0, 1] s, got {poll_interval_s!r}")
        if max_pending_bytes < 64:
            raise ValueError(f"max_pending_bytes must be >= 64, got {max_pending_bytes!r}")
        for name, v in (
            ("hardware_version", hardware_version),
            ("software_version", software_version),
        ):
            if not 0 <= v <= 99:
                raise ValueError(f"{name} must be 0..99, got {v!r}")
        if len(serial_number) != 4 or not serial_number.isascii() or not serial_number.isalnum():
            raise ValueError(f"serial_number must be 4 ASCII letters/digits, got {serial_number!r}")
        self._bus = bus
        self._poll_s = float(poll_interval_s)
        self._max_pending = int(max_pending_bytes)
        self._version = f"{hardware_version:02d}{software_version:02d}"
        self._serial = serial_number

        self._master_fd, self._slave_fd = os.openpty()
        # Raw mode on the slave: no echo of our replies back to us, no CR/LF translation.
        tty.setraw(self._slave_fd)
        os.set_blocking(self._master_fd, False)
        self._slave_path = os.ttyname(self._slave_fd)

        self.stats = SlcanBridgeStats()
        self._channel_open = threading.Event()
        self._listen_only = False
        self._bitrate: int | None = None
        self._timestamps = False
        self._status_flags = 0
        self._rx = bytearray()
        self._tx = bytearray()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    # -- properties ---------------------------------------------------------------------------

    @property
    def slave_path(self) -> str:
        """Path of the pty slave, e.g. ``/dev/pts/7``: the "serial port" hosts open."""
        return self._slave_path

    @property
    def is_open(self) -> bool:
        """Whether a host has opened the CAN channel (O or L) and not closed it (C)."""
        return self._channel_open.is_set()

    @property
    def listen_only(self) -> bool:
        return self._listen_only

    @property
    def bitrate(self) -> int | None:
        """Bit rate (bit/s) last selected with Sn; None before that or after sxxyy."""
        return self._bitrate

    @property
    def timestamps_enabled(self) -> bool:
        return self._timestamps

    def wait_until_open(self, timeout_s: float) -> bool:
        """Block until a host opens the channel or ``timeout_s`` (s) passes; True if open."""
        return self._channel_open.wait(timeout_s)

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the bridge thread. Raises ``RuntimeError`` if closed or already running."""
        if self._closed:
            raise RuntimeError("SlcanPtyBridge is closed")
        if self._thread is not None:
            raise RuntimeError("SlcanPtyBridge already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="slcan-pty-bridge", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (idempotent); the pty stays open and :meth:`start` may follow."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()

    def close(self) -> None:
        """Stop and close both pty ends. Safe to call twice. Does not shut down the bus."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        self._channel_open.clear()
        for fd in (self._master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> SlcanPtyBridge:
        if self._thread is None:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- protocol -----------------------------------------------------------------------------

    def handle_line(self, line: bytes) -> bytes:
        """Execute one host line (without CR) and return the reply bytes.

        Called by the bridge thread; public so the command set can be tested without a pty.
        """
        st = self.stats
        st.lines += 1
        parsed = parse_slcan_line(line)
        if isinstance(parsed, SlcanMalformed):
            st.malformed_lines += 1
            return BELL
        if isinstance(parsed, SlcanFrame):
            return self._transmit(parsed)
        reply = self._command(parsed.command, parsed.argument)
        if reply is None:
            st.rejected_commands += 1
            return BELL
        return reply

    def _command(self, cmd: str, arg: str) -> bytes | None:
        """Reply for a non-frame command, or None for BELL (unknown / wrong state / bad arg)."""
        is_open = self._channel_open.is_set()
        if cmd == "":
            return CR
        if cmd == "S":
            if is_open or len(arg) != 1 or not arg.isdigit() or int(arg) not in BITRATES:
                return None
            self._bitrate = BITRATES[int(arg)]
            return CR
        if cmd == "s":
            if is_open or len(arg) != 4 or not _is_hex(arg.encode()):
                return None
            self._bitrate = None
            return CR
        if cmd in ("O", "L"):
            if is_open or arg:
                return None
            self._listen_only = cmd == "L"
            self._status_flags = 0
            self._channel_open.set()
            return CR
        if cmd == "C":
            if not is_open or arg:
                return None
            # Frames already queued for the host stay queued (as in a real adapter's FIFO);
            # pyserial flushes its input when the next host opens the port.
            self._channel_open.clear()
            return CR
        if cmd in ("V", "v") and not arg:
            return f"{cmd}{self._version}".encode() + CR
        if cmd == "N" and not arg:
            return f"N{self._serial}".encode() + CR
        if cmd == "F" and not arg:
            if not is_open:
                return None
            flags, self._status_flags = self._status_flags, 0
            return f"F{flags:02X}".encode() + CR
        if cmd == "Z":
            if is_open or arg not in ("0", "1"):
                return None
            self._timestamps = arg == "1"
            return CR
        if cmd == "M" and arg == "00000000" and not is_open:
            return CR
        if cmd == "m" and arg.upper() == "FFFFFFFF" and not is_open:
            return CR
        return None

    def _transmit(self, frame: SlcanFrame) -> bytes:
        st = self.stats
        if not self._channel_open.is_set() or self._listen_only or frame.timestamp_ms is not None:
            st.rejected_commands += 1
            return BELL
        try:
            self._bus.send(frame.to_message())
        except (can.CanError, OSError, ValueError):
            st.bus_errors += 1
            self._status_flags |= FLAG_BUS_ERROR
            return BELL
        st.frames_to_bus += 1
        return CR

    # -- thread -------------------------------------------------------------------------------

    def _run(self) -> None:
        fd = self._master_fd
        while not self._stop.is_set():
            wlist = [fd] if self._tx else []
            try:
                readable, _, _ = select.select([fd], wlist, [], self._poll_s)
            except (OSError, ValueError):
                return  # fd closed under us
            if readable:
                self._read_host()
            self._poll_bus()
            if self._tx:
                self._write_host()

    def _read_host(self) -> None:
        try:
            chunk = os.read(self._master_fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            self._stop.wait(self._poll_s)  # EIO while no slave is open: do not spin
            return
        self._rx += chunk
        while True:
            end = self._rx.find(CR)
            if end < 0:
                break
            line = bytes(self._rx[:end])
            del self._rx[: end + 1]
            self._tx += self.handle_line(line)
        if len(self._rx) > _MAX_LINE:  # garbage without CR: discard, answer once
            self._rx.clear()
            self.stats.lines += 1
            self.stats.malformed_lines += 1
            self._tx += BELL

    def _poll_bus(self) -> None:
        st = self.stats
        for _ in range(1024):  # bounded so the host side is serviced under a flood
            try:
                msg = self._bus.recv(timeout=0)
            except (can.CanError, OSError, ValueError):
                st.bus_errors += 1
                return
            if msg is None:
                return
            if not self._channel_open.is_set():
                st.frames_dropped += 1
                continue
            ts = int(msg.timestamp * 1000) % _TIMESTAMP_WRAP_MS if self._timestamps else None
            try:
                line = format_slcan_frame(msg, ts)
            except ValueError:
                st.frames_dropped += 1
                continue
            if len(self._tx) + len(line) > self._max_pending:
                st.frames_dropped += 1
                self._status_flags |= FLAG_DATA_OVERRUN
                continue
            self._tx += line
            st.frames_from_bus += 1

    def _write_host(self) -> None:
        try:
            n = os.write(self._master_fd, self._tx)
        except BlockingIOError:
            return
        except OSError:
            self._stop.wait(self._poll_s)
            return
        del self._tx[:n]
