"""The simulated stand's true relative wind, passed on by a real-time dry run's twin process.

In a lockstep dry run the loop asks the simulated stand for the true wind at every tick and
logs it beside the estimate (``WindMsg.true_wind_B_m_s``). In a real-time dry run the stand
lives in the ``rig twin`` process, so the truth crosses over a datagram socket pair: after
every step the twin sends the stand's relative wind (:class:`TruthSender`); at every tick the
rig process takes the latest that has arrived (:class:`TruthReceiver`). Neither side waits:
both ends are non-blocking, a datagram arrives whole or not at all, and a full socket drops
the new value (the receiver keeps the last one it has).

A value is ``(t_ns, wx, wy, wz)``: ``t_ns`` on the sender's monotonic clock, which both
processes share on one machine. A value older than ``max_age_s`` (a stalled or finished twin)
reads as NaN, as does a receiver that has had nothing yet.

The truth read at a tick is the stand's state one twin step (1/800 s) after the IMU sample the
tick runs on (the twin advances the stand right after it sends a frame); wind changes far more
slowly than that.

(A shared mapped file would save the two system calls, but CPython's ``struct.pack_into``
zeroes a record before it fills it in, so a reader in the other process can catch a value
half written; the first version of this module did, in a few ticks per 2 s run.)
"""

from __future__ import annotations

import math
import socket
import struct
import time

_VALUE = struct.Struct("<qddd")
_NAN3 = (math.nan, math.nan, math.nan)


def truth_pair() -> tuple[TruthReceiver, socket.socket]:
    """A receiver here and the socket to hand to the twin process (``pass_fds``; close this
    process's copy once the child has it)."""
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    return TruthReceiver(mine), theirs


class TruthSender:
    """The twin's end: :meth:`write` after every step of the stand."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self._sock = sock
        self.dropped = 0
        """Values not sent: the socket was full (the rig process not reading) or gone."""

    @classmethod
    def from_fd(cls, fd: int) -> TruthSender:
        return cls(socket.socket(fileno=fd))

    def write(self, wind_B: tuple[float, float, float], t_ns: int | None = None) -> None:
        """Send the true relative wind (body frame, m/s) as of ``t_ns`` (default now)."""
        t = time.monotonic_ns() if t_ns is None else t_ns
        try:
            self._sock.send(_VALUE.pack(t, wind_B[0], wind_B[1], wind_B[2]))
        except OSError:  # full (BlockingIOError) or the rig process gone
            self.dropped += 1

    def close(self) -> None:
        self._sock.close()


class TruthReceiver:
    """The rig process's end: :meth:`read` at every tick."""

    def __init__(self, sock: socket.socket, *, max_age_s: float = 0.1) -> None:
        sock.setblocking(False)
        self._sock = sock
        self.max_age_ns = round(max_age_s * 1e9)
        self._buf = bytearray(64)
        self._t_ns: int | None = None
        self._value = _NAN3

    def read(self) -> tuple[float, float, float]:
        """The latest truth that has arrived; NaN if none yet or the latest is stale."""
        recv_into, buf = self._sock.recv_into, self._buf
        while True:
            try:
                n = recv_into(buf)
            except OSError:  # nothing more (BlockingIOError), or the twin's end is gone
                break
            if n == _VALUE.size:
                t, wx, wy, wz = _VALUE.unpack_from(buf)
                self._t_ns, self._value = t, (wx, wy, wz)
            elif n == 0:
                break
        if self._t_ns is None or time.monotonic_ns() - self._t_ns > self.max_age_ns:
            return _NAN3
        return self._value

    def close(self) -> None:
        self._sock.close()


__all__ = ["TruthReceiver", "TruthSender", "truth_pair"]
