"""A host-side SLCAN (Lawicel) bus for python-can that reads in chunks.

python-can's own ``slcan`` interface reads the serial port one byte per call (about 16 µs each
through pyserial here), so a 27-character frame line costs ~0.4 ms and a DroneCAN bus at a few
thousand frames per second saturates the control loop. This bus reads whatever is available
with one ``os.read``, splits lines on CR and parses them with :func:`drivers.slcan.parse_slcan_line`
(the same parser as the adapter twin). It opens a serial device or a pty by path, configures
the bitrate (``S0``..``S8``) and opens the channel (``O``), as python-can's interface does.
"""

from __future__ import annotations

import binascii
import contextlib
import os
import select
import termios
import time
import tty
from typing import Any

import can

from drivers.slcan import SlcanFrame, format_slcan_frame, frame_message, parse_slcan_line

_BITRATES = {
    10_000: "S0",
    20_000: "S1",
    50_000: "S2",
    100_000: "S3",
    125_000: "S4",
    250_000: "S5",
    500_000: "S6",
    800_000: "S7",
    1_000_000: "S8",
}
_MAX_LINE = 64
_EXT_ID_MAX = 0x1FFFFFFF


class FastSlcanBus(can.BusABC):
    """SLCAN over a serial device or pty, read in chunks; see the module docstring."""

    def __init__(self, channel: str, bitrate: int = 1_000_000, **kwargs: Any) -> None:
        if bitrate not in _BITRATES:
            raise ValueError(f"SLCAN bitrate must be one of {sorted(_BITRATES)}, got {bitrate}")
        self.channel_info = f"slcan {channel}"
        self._fd = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(self._fd):
                tty.setraw(self._fd, termios.TCSANOW)
            self._buf = bytearray()
            self._frames: list[can.Message] = []
            self.malformed = 0
            for cmd in ("C", _BITRATES[bitrate], "O"):
                self._write(cmd.encode() + b"\r")
        except Exception:
            os.close(self._fd)
            raise
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self._fd

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 0.1
        while view:
            try:
                n = os.write(self._fd, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise can.CanOperationError("SLCAN adapter is not accepting data") from None
                select.select([], [self._fd], [], 0.01)

    def _fill(self) -> None:
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                return
            except OSError as err:
                raise can.CanOperationError(f"SLCAN read failed: {err}") from err
            if not chunk:
                raise can.CanOperationError("SLCAN adapter closed")
            self._buf += chunk
            if len(chunk) < 65536:
                break
        now = time.time()
        while True:
            i = self._buf.find(b"\r")
            j = self._buf.find(b"\x07")  # BELL: a command was refused; nothing to parse
            if j != -1 and (i == -1 or j < i):
                del self._buf[: j + 1]
                continue
            if i == -1:
                if len(self._buf) > 4 * _MAX_LINE:  # garbage without a line end
                    self.malformed += 1
                    self._buf.clear()
                return
            line = bytes(self._buf[:i])
            del self._buf[: i + 1]
            msg = frame_message(line, now)
            if msg is not None:
                self._frames.append(msg)
                continue
            parsed = parse_slcan_line(line)
            if isinstance(parsed, SlcanFrame):
                self._frames.append(parsed.to_message(now))
            elif line and not line.startswith((b"z", b"Z")):
                self.malformed += 1 if type(parsed).__name__ == "SlcanMalformed" else 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._frames:
            self._fill()
        if not self._frames and timeout:
            select.select([self._fd], [], [], timeout)
            self._fill()
        if self._frames:
            return self._frames.pop(0), False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._write(format_slcan_frame(msg))
        except ValueError as err:
            raise can.CanOperationError(str(err)) from err

    def send_data(self, can_id: int, data: bytes) -> None:
        """One data frame with a 29-bit identifier, as its T line (the line
        :meth:`send` writes for the same ``can.Message``), without building the message:
        :meth:`drivers.canbus.SharedCanBus.send_frame`'s path. Raises
        ``can.CanOperationError`` for an identifier or a length SLCAN cannot carry, ``OSError``
        as :meth:`send`."""
        n = len(data)
        if not (0 <= can_id <= _EXT_ID_MAX and n <= 8):
            raise can.CanOperationError(
                f"SLCAN cannot send identifier 0x{can_id:X} with {n} data bytes"
            )
        line = b"T%08X%d%s\r" % (can_id, n, binascii.hexlify(data).upper())
        try:
            sent = os.write(self._fd, line)
        except BlockingIOError:
            sent = 0
        if sent < len(line):
            self._write(line[sent:])

    def shutdown(self) -> None:
        super().shutdown()
        with contextlib.suppress(OSError, can.CanError):
            self._write(b"C\r")
        os.close(self._fd)
