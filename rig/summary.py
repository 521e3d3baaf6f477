"""The figures of a run as its ticks come: peak, final and steady error, settle time, peak
thrust (what `rig sim` prints, `rig run` prints per go, and `rig report` tabulates).

Apart from :mod:`rig.runtime`, so that reading a log for a report does not import the
runtime, its devices and the simulator.
"""

from __future__ import annotations

import math
import tempfile
from array import array
from typing import IO, TYPE_CHECKING, ClassVar

if TYPE_CHECKING:
    from rig.messages import ControlMsg, StateMsg


class SummaryTracker:
    """Running figures of a run, updated every ACTIVE tick (what `rig sim` prints).

    Memory does not grow with the run (an hour at 800 Hz is 2.9M ticks): the settle time is
    followed as the ticks come, and the errors, needed for the steady error (the mean over the
    last 10 % of a run whose end is not known in advance), go to an unlinked temporary file in
    blocks of :data:`IN_MEMORY`, from which the steady error reads back only the last 10 %. The
    file is opened with the first tick, so that a run's descriptors stay the same while it
    runs. The figures are the same, bit for bit, as over the full series in memory (the same sum
    over the same values). ``close()`` releases the file; the figures stay available.
    """

    SETTLE_BAND_DEG: ClassVar[float] = 0.1
    IN_MEMORY: ClassVar[int] = 4096
    """Errors kept in memory before they go to the spool file (32 KiB)."""

    def __init__(self) -> None:
        self.ticks = 0
        self.peak_error_deg = 0.0
        self.final_error_deg = math.nan
        self.peak_thrust_N = [0.0, 0.0, 0.0, 0.0]
        self._buf = array("d")  # the errors not yet spooled
        self._spool: IO[bytes] | None = None
        self._spooled = 0  # errors in the spool file
        self._settle_s: float | None = None  # back inside the band (None: never outside)
        self._t_first = 0.0  # the first controlled tick: where settling starts
        self._outside = False
        self._closed_steady: float | None = None

    def steady_error_deg(self) -> float:
        """Mean error over the last 10 % of the controlled ticks."""
        if self._closed_steady is not None:
            return self._closed_steady
        n = self.ticks
        if n == 0:
            return math.nan
        first = n - max(1, n // 10)
        if first >= self._spooled:
            tail = self._buf[first - self._spooled :]
        else:
            spool = self._spool
            assert spool is not None
            spool.flush()
            spool.seek(first * 8)
            tail = array("d")
            tail.frombytes(spool.read((self._spooled - first) * 8))
            spool.seek(0, 2)
            tail.extend(self._buf)
        return sum(tail) / len(tail)

    def settle_time_s(self) -> float:
        """Time after which the error stays inside the band, from the first controlled tick:
        to the first tick back inside it after the last tick outside (0 if never outside, inf
        if still outside). A lockstep run's first controlled tick is its t = 0 (the release);
        a live run's comes when the controller is given the motors, however long after the
        session started."""
        if self._outside:
            return math.inf
        if self._settle_s is None:
            return 0.0
        return self._settle_s - self._t_first

    @property
    def t_first_s(self) -> float:
        """Loop time of the first controlled tick (NaN before it)."""
        return self._t_first if self.ticks else math.nan

    @property
    def kept_bytes(self) -> int:
        """Bytes of per-tick data held in memory (at most IN_MEMORY errors)."""
        return len(self._buf) * self._buf.itemsize

    def add(self, t_s: float, error_deg: float) -> None:
        """One controlled tick's error (``update`` calls this; reports feed logged series)."""
        self.ticks += 1
        e = error_deg
        if self.ticks == 1:
            self._t_first = t_s
        if self._outside:
            self._settle_s = t_s
            self._outside = False
        if e > self.SETTLE_BAND_DEG:
            self._outside = True
        buf = self._buf
        buf.append(e)
        if len(buf) >= self.IN_MEMORY or self._spool is None:
            self._spill()
        if e > self.peak_error_deg:
            self.peak_error_deg = e
        self.final_error_deg = e

    def _spill(self) -> None:
        if self._spool is None:
            self._spool = tempfile.TemporaryFile(prefix="flowrig-summary-")  # noqa: SIM115 (close())
        self._spool.write(self._buf.tobytes())
        self._spooled += len(self._buf)
        self._buf = array("d")

    def close(self) -> None:
        """Release the spool file; the figures stay (no more ticks may be added)."""
        if self._spool is not None:
            self._closed_steady = self.steady_error_deg()
            self._spool.close()
            self._spool = None

    def __del__(self) -> None:
        spool = getattr(self, "_spool", None)
        if spool is not None:
            spool.close()

    def update(self, state: StateMsg, control: ControlMsg) -> None:
        if state.mode != "ACTIVE":
            return  # the figures of a run are those of the controlled stand
        self.add(state.t_s, state.error_angle_deg)
        pk = self.peak_thrust_N
        for i, t in enumerate(control.thrust_cmd_N):
            if t > pk[i]:
                pk[i] = t
