"""python-can's in-process ``virtual`` bus, with a cheaper copy of each frame it delivers.

The dry runs' wire twins and the drivers reading them meet on a ``virtual`` channel. python-can's
:class:`~can.interfaces.virtual.VirtualBus` hands every receiver its own copy of a sent frame
(so that no one sees another's changes) through ``copy.deepcopy``: 8.4 us a frame here, the
largest single cost of the bus in a lockstep dry run, which sends about 3.3 frames a tick. A
new :class:`can.Message` with the same fields is the same copy in about 1 us (its data a new
bytearray: Message keeps a bytearray it is given, so it gets bytes). Nothing else changes: the
same channels (buses of both classes on one channel see each other), queues, timestamps and
flags.

``rig sim`` on the wire twins, 10 s without a log, 4 pairs against VirtualBus: 3.47-3.57 s ->
3.10-3.36 s.

The readers drain the bus by polling (``recv(timeout=0)`` until None), about 4.75 empty polls
per lockstep tick; VirtualBus answers an empty poll through the queue's timed wait and an
``Empty`` exception (6.84 us here), FastVirtualBus by looking at the queue first (1.74 us).
"""

from __future__ import annotations

import queue
import time

import can
from can.interfaces.virtual import VirtualBus


class FastVirtualBus(VirtualBus):
    """A :class:`VirtualBus` whose :meth:`send` copies frames field by field."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=bytes(msg.data),  # a copy for each receiver (see the module docstring)
                is_fd=msg.is_fd,
                is_rx=bus_queue is not own,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout != 0:
            return super()._recv_internal(timeout)
        # A poll (the readers drain the bus with timeout 0 until it is empty): the frame that
        # is there, or None, without the queue's timed wait and its Empty exception.
        self._check_if_open()
        q = self.queue
        if not q.queue:
            return None, False
        try:
            return q.get_nowait(), False
        except queue.Empty:  # taken meanwhile by another thread
            return None, False


__all__ = ["FastVirtualBus"]
