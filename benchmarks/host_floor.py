"""The host's floor for the IMU-frame-to-ESC-command path: the same two ptys, no Python.

The latency benchmark's figures are the rig's plus whatever the machine adds on the way: the
kernel's work that moves a frame written to a pty into its reader's port, the wake-up of the
reader, the write of the command to the CAN adapter's port. ``host_floor.c`` does only that,
in C: a writer thread (``SCHED_FIFO`` priority - 1, where the twin runs) writes a frame of the
VN-100's length to one pty at the IMU's rate; a reader thread (the loop's priority) waits on
the other end with epoll as the loop does, reads once per wake, optionally spins a fixed time
for each frame (a stand-in for the tick's own work) and writes an SLCAN command's bytes to a
second pty, which a third thread drains. It is compiled with the system's C compiler for each
run (``cc``, or ``$CC``).

What it gives, beside the rig's figures of the same kind in one benchmark run
(:mod:`benchmarks.bench_latency`): the latency from the write to the read, from the read to
the command written, and from the write to the command. With no work it is what this host
itself costs on the path; with the rig's median tick as the work, what a loop that took that
long every time, and did nothing else, would get here.

``python -m benchmarks.host_floor [--seconds S] [--priority P] [--work-us W] [--busy]``
prints one line.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.common import cpu_hog
from benchmarks.common import quantile as _pct

SOURCE = Path(__file__).with_name("host_floor.c")
RATE_HZ = 800.0
SLCAN_COMMAND_BYTES = 27
"""An SLCAN line for an extended 8-byte frame (the RawCommand): "T", 8 hex digits of the id,
the length, 16 hex digits of data and the carriage return."""


class FloorUnavailable(RuntimeError):
    """The floor cannot be measured here (no C compiler, a refused priority, ...)."""


@dataclass(frozen=True, slots=True)
class Floor:
    """One floor run: the per-frame stamps' differences, in us, of the frames read."""

    seconds: float
    priority: int
    work_us: float
    busy: bool
    frames: int
    written_to_read_us: Any  # numpy float64 arrays, one value per frame read
    read_to_command_us: Any
    written_to_command_us: Any

    @property
    def received(self) -> int:
        return len(self.written_to_command_us)


def compiler() -> str | None:
    """The C compiler to build the probe with: ``$CC``, else ``cc``, if it is on the path."""
    name = os.environ.get("CC", "cc")
    return shutil.which(name)


def build(dest: Path) -> Path:
    """Compile ``host_floor.c`` into ``dest``; the executable's path."""
    cc = compiler()
    if cc is None:
        raise FloorUnavailable("no C compiler (cc, or $CC) on the path")
    exe = dest / "host_floor"
    p = subprocess.run(
        [cc, "-O2", "-pthread", "-o", str(exe), str(SOURCE)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if p.returncode != 0:
        raise FloorUnavailable(f"{cc} failed on {SOURCE.name}: {p.stderr.strip()[-300:]}")
    return exe


def stamps_to_floor(
    stamps: Any, *, seconds: float, priority: int, work_us: float, busy: bool
) -> Floor:
    """The floor of a run from its stamps (frames x 3 int64 ns: written, read, commanded; a
    read of 0 is a frame never read)."""
    import numpy as np

    a = np.asarray(stamps, dtype=np.int64).reshape(-1, 3)
    ok = (a[:, 1] > 0) & (a[:, 2] > 0)
    w, r, c = (a[ok, k].astype(np.float64) for k in range(3))
    return Floor(
        seconds=seconds,
        priority=priority,
        work_us=work_us,
        busy=busy,
        frames=len(a),
        written_to_read_us=(r - w) * 1e-3,
        read_to_command_us=(c - r) * 1e-3,
        written_to_command_us=(c - w) * 1e-3,
    )


def run_floor(
    seconds: float,
    *,
    priority: int,
    frame_bytes: int,
    work_us: float = 0.0,
    busy: bool = False,
    command_bytes: int = SLCAN_COMMAND_BYTES,
    rate_hz: float = RATE_HZ,
) -> Floor:
    """Build and run the probe for ``seconds`` (with a CPU-bound Python process beside it if
    ``busy``); :class:`FloorUnavailable` if it cannot be built or run."""
    import numpy as np

    with tempfile.TemporaryDirectory(prefix="flowrig-floor-") as tmp:
        exe = build(Path(tmp))
        out = Path(tmp) / "stamps.bin"
        args = [exe, seconds, rate_hz, priority, frame_bytes, command_bytes, work_us, out]
        with cpu_hog(busy):
            p = subprocess.run(
                [str(a) for a in args], capture_output=True, text=True, timeout=seconds + 60
            )
        if p.returncode != 0:
            raise FloorUnavailable(p.stderr.strip() or f"host_floor exited {p.returncode}")
        stamps = np.fromfile(out, dtype=np.int64)
    return stamps_to_floor(stamps, seconds=seconds, priority=priority, work_us=work_us, busy=busy)


def floor_line(f: Floor, rig_written_p99_us: float | None = None) -> str:
    """One line: the floor's three figures, and the rig's written -> command p99 against it."""

    def pp(xs: Any) -> str:
        return f"{_pct(xs, 0.5):.0f}/{_pct(xs, 0.99):.0f}"

    how = f"work {f.work_us:.0f} us a frame" if f.work_us else "no work"
    sched = f"SCHED_FIFO {f.priority}" if f.priority else "ordinary"
    hog = ", beside a CPU hog" if f.busy else ""
    if not f.received:
        return f"host floor (C, {how}, {sched}{hog}, {f.seconds:g} s): no frame was read"
    p99 = _pct(f.written_to_command_us, 0.99)
    ratio = ""
    if rig_written_p99_us is not None and p99 > 0:
        ratio = f"; the rig's written -> command p99 / this {rig_written_p99_us / p99:.2f}"
    return (
        f"host floor (C, {how}, {sched}{hog}, {f.seconds:g} s, {f.received} of {f.frames}"
        f" frames read): p50/p99 us written -> read {pp(f.written_to_read_us)},"
        f" read -> command {pp(f.read_to_command_us)},"
        f" written -> command {pp(f.written_to_command_us)}"
        f" (max {float(f.written_to_command_us.max()):.0f}){ratio}"
    )


def main(argv: list[str]) -> int:
    from benchmarks.bench_latency import _usual_frame_bytes

    ap = argparse.ArgumentParser(prog="python -m benchmarks.host_floor", description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--priority", type=int, default=50, help="the reader's SCHED_FIFO (0: none)")
    ap.add_argument("--work-us", type=float, default=0.0, help="spin this long for each frame")
    ap.add_argument("--busy", action="store_true", help="a CPU-bound process beside it")
    a = ap.parse_args(argv)
    try:
        f = run_floor(
            a.seconds,
            priority=a.priority,
            frame_bytes=_usual_frame_bytes(),
            work_us=a.work_us,
            busy=a.busy,
        )
    except FloorUnavailable as err:
        print(f"host floor: not measured ({err})", file=sys.stderr)
        return 1
    print(floor_line(f))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
