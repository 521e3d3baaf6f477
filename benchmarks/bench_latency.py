"""Sensor-to-command latency of the full runtime on the wire-level twins, in real time.

``rig sim --realtime`` runs the stand and its twins in another process behind a pty (VN-100 at
800 Hz) and an SLCAN pty (DroneCAN), recording and the I/O process on. For every tick the log
holds the time from the IMU frame being complete to the ESC command being handed to the CAN
bus; this prints p50/p99/max and the missed IMU samples, idle and with one CPU-bound process
beside it, each with ordinary scheduling and with ``loop.realtime_priority = 50`` (SCHED_FIFO
for the rig and the twin; skipped with a note where the system refuses it), side by side.
Each run also gives the latency from the VN-100 twin's write of the frame to the pty: the
loop stamps a frame when its read returns, and cannot see how long the frame waited in the
port before that; the twin notes its writes (FLOWRIG_TWIN_FRAME_TIMES) on the same monotonic
clock. As root, with tracefs, the real-time runs also date each frame's arrival in the port
from kernel trace events (:mod:`benchmarks.port_trace`; FLOWRIG_BENCH_PORT_TRACE=0 leaves it
out) and give the latency from there, with the three parts of the written -> command figure.
FLOWRIG_BENCH_LATENCY_S sets the length of each run (default 60 s; the target is stated over
600 s); FLOWRIG_BENCH_LATENCY_PRIORITIES the priorities to run (default "0,50").
FLOWRIG_BENCH_KEEP_CPUS_AWAKE=1 runs with ``loop.keep_cpus_awake`` on (off, as in rig.toml).

Beside each run a witness per CPU (:mod:`benchmarks.stall_witness`, SCHED_FIFO 99) notes the
times the machine itself did not run; each IMU gap longer than 10 ms is reported with whether
such a stall covers it. FLOWRIG_BENCH_WITNESS=0 runs without the witnesses.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import cpu_hog
from benchmarks.common import quantile as _pct
from benchmarks.host_floor import FloorUnavailable, floor_line, run_floor
from benchmarks.port_trace import PortTrace, parse_events, port_arrivals, symbol_address, tracefs
from benchmarks.stall_witness import Stall, Witnesses
from rig.logio import iter_messages, read_metadata
from rig.session import FRAME_TIMES_ENV

# An IMU gap this long (between the reads that delivered frames) is reported with whether a
# machine stall (benchmarks.stall_witness) covers it.
GAP_S = 0.010
# The windows of a run over which latency is also given split by whether the machine ran on
# time in them: no witness woke more than CLEAN_MS late (idle or beside a hog, their wake-ups
# here are at most about 0.9 ms late while the machine runs).
WINDOW_S = 10.0
CLEAN_MS = 1.0


def _run(duration_s: float, busy: bool, priority: int) -> str:
    tmp = Path(tempfile.mkdtemp(prefix="flowrig-lat-"))
    log = tmp / "rt.mcap"
    config = tmp / "rig.toml"
    awake = os.environ.get("FLOWRIG_BENCH_KEEP_CPUS_AWAKE", "0") == "1"
    config.write_text(
        f"[loop]\nrealtime_priority = {priority}\nkeep_cpus_awake = {str(awake).lower()}\n",
        encoding="utf-8",
    )
    frame_times = tmp / "imu_frame_times.npy"
    env = {**os.environ, FRAME_TIMES_ENV: str(frame_times)}
    trace, why_not = _port_trace(priority, duration_s)
    if trace is not None:
        # Before the witnesses: allocating the trace's ring buffer stalls the machine (1.2 s
        # for 300 MB a CPU here), which they would report beside the run.
        try:
            trace.start()
        except OSError as err:  # a setting the kernel refused; those made are put back
            trace, why_not = None, f"tracefs refused a setting: {err}"
    witnesses = Witnesses()
    try:
        if os.environ.get("FLOWRIG_BENCH_WITNESS", "1") != "0":
            witnesses.start()
        with cpu_hog(busy):
            p = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "rig",
                    "sim",
                    "--realtime",
                    "--duration",
                    str(duration_s),
                    "--log",
                    str(log),
                    "--config",
                    str(config),
                    "--json",
                ],
                capture_output=True,
                text=True,
                timeout=duration_s + 120,
                env=env,
            )
    finally:
        stalls = witnesses.stop()
        trace_text = trace.stop() if trace is not None else ""
    sched = f"SCHED_FIFO {priority}" if priority else "ordinary    "
    label = ("with a CPU hog" if busy else "idle          ") + "  " + sched
    if not log.exists():
        return f"latency {label}: did not run ({p.stderr.strip()[-300:]})"
    ctl = [m for m in iter_messages(log, ["control"]) if m.data["t_s"] >= 0.0]
    lat = [m.data["latency_us"] for m in ctl]
    imu_msgs = list(iter_messages(log, ["imu"]))
    imu = [m.data for m in imu_msgs]
    seqs = [d["seq"] for d in imu]
    # decoded but not ticked on (seq gaps), and not decoded at all (the device clock jumps)
    skipped = sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)
    period_ns = 1e9 / 800.0
    dev = [d["device_time_ns"] for d in imu if d["device_time_ns"] >= 0]
    lost = sum(max(0, round((b - a) / period_ns) - 1) for a, b in itertools.pairwise(dev))
    missed = f"{lost} (of which {skipped} decoded, not ticked on)"
    # Reads of the VN-100 port that completed two or more frames: the earlier frame is stamped
    # back to when it was due (ImuFrameDecoder), so its latency is a period longer. These
    # make the tail on this machine (docs/architecture.md).
    frame = _usual_frame_bytes()
    raw = [m for m in iter_messages(log, ["raw_imu"]) if m.data["t_s"] >= 0.0]
    reads = [len(base64.b64decode(m.data["data"])) for m in raw]  # bytes travel base64 in JSON
    gaps = _gaps([m.log_time_ns * 1e-9 for m in raw], GAP_S)
    multi = sum(n >= 2 * frame for n in reads)
    bursts = f"{100.0 * multi / len(reads):.2f} %" if reads else "n/a (raw frames not logged)"
    if not lat:
        return f"latency {label}: no controlled ticks ({p.stderr.strip()[-200:]})"
    target = 1000.0 if busy else 300.0
    end = "completed" if p.returncode == 0 else f"ended early: {p.stderr.strip().splitlines()[-1]}"
    p50, p99 = _pct(lat, 0.5), _pct(lat, 0.99)
    offset = _clock_offset_ns(log)
    ticks = _written_ticks(offset, ctl, imu_msgs, frame_times)
    floors = _floor_lines(duration_s, busy, priority, p50, ticks)
    more = []
    if not isinstance(ticks, str) and offset is not None:
        # its reads are on CLOCK_MONOTONIC, the windows on the log's clock
        on_log = ((ticks[0] + offset) * 1e-9).tolist()
        more.append(("written -> command", on_log, _written_to_command(ticks)))
    return (
        f"latency {label} {len(lat):7d} ticks  p50 {p50:7.0f} us  p99 {p99:7.0f} us"
        f"  max {max(lat):8.0f} us  (p99 target {target:.0f} us, ratio {p99 / target:.2f})"
        f"  missed IMU samples {missed}  reads of 2+ frames {bursts}  {end}"
        f"\n    {_stall_line(stalls, gaps, witnesses, ctl[0].log_time_ns * 1e-9)}"
        f"\n    {_window_line([m.log_time_ns * 1e-9 for m in ctl], lat, witnesses, more)}"
        f"\n    {_before_can_line(p.stdout, len(imu))}"
        f"\n    {_written_line(ticks, len(ctl), target)}"
        f"\n    {_port_line(ticks, trace, trace_text, why_not, target)}"
        + "".join(f"\n    {line}" for line in floors)
    )


def _floor_lines(
    duration_s: float,
    busy: bool,
    priority: int,
    loop_p50_us: float,
    ticks: tuple[Any, Any, Any] | str,
) -> list[str]:
    """The host's floor for the same path (benchmarks.host_floor), run after the rig under the
    same conditions: with no work, and with the rig's median tick as each frame's work; each
    against the rig's written -> command p99. FLOWRIG_BENCH_FLOOR=0 leaves them out;
    FLOWRIG_BENCH_FLOOR_S sets their length (default: the run's, at most 60 s)."""
    if os.environ.get("FLOWRIG_BENCH_FLOOR", "1") == "0":
        return ["host floor: not measured (FLOWRIG_BENCH_FLOOR=0)"]
    seconds = float(os.environ.get("FLOWRIG_BENCH_FLOOR_S", str(min(duration_s, 60.0))))
    rig_p99 = None if isinstance(ticks, str) else _pct(_written_to_command(ticks), 0.99)
    lines = []
    for work in (0.0, round(loop_p50_us)):
        try:
            f = run_floor(
                seconds,
                priority=priority,
                frame_bytes=_usual_frame_bytes(),
                work_us=work,
                busy=busy,
            )
        except FloorUnavailable as err:
            return [f"host floor: not measured ({err})"]
        lines.append(floor_line(f, rig_p99))
    return lines


def _clock_offset_ns(log: Path) -> int | None:
    """The log's times minus CLOCK_MONOTONIC (ns), from its metadata; None without it."""
    try:
        return int(read_metadata(log)["flowrig"]["log_time_minus_monotonic_ns"])
    except (KeyError, ValueError):
        return None


def _written_ticks(
    offset: int | None, ctl: list[Any], imu: list[Any], frame_times: Path
) -> tuple[Any, Any, Any] | str:
    """For each tick whose frame the VN-100 twin noted writing: the read that completed the
    frame, the twin's write of it to the pty (both ns, CLOCK_MONOTONIC) and the loop's
    latency (us); or why there are none. The twin's write times (FLOWRIG_TWIN_FRAME_TIMES)
    and the loop's stamps share that clock; ``offset`` (:func:`_clock_offset_ns`) takes the
    log's times there."""
    import numpy as np

    if not frame_times.exists():
        return "the twin saved no write times"
    if offset is None:
        return "no clock offset in the log"
    written = dict(np.load(frame_times).tolist())  # TimeStartup ns -> monotonic ns
    device = {m.log_time_ns: m.data["device_time_ns"] for m in imu}
    rows = []
    for m in ctl:  # a tick's control and imu messages share its sample's time
        w = written.get(device.get(m.log_time_ns, -1))
        if w is not None:
            rows.append((m.log_time_ns - offset, w, m.data["latency_us"]))
    if not rows:
        return "no tick matched a written frame"
    a = np.array(rows, dtype=np.float64)
    return a[:, 0], a[:, 1], a[:, 2]


def _written_to_command(ticks: tuple[Any, Any, Any]) -> list[float]:
    """Each tick's latency (us) from the twin's write of its frame to its ESC command."""
    read, written, lat = ticks
    total: list[float] = ((read - written) * 1e-3 + lat).tolist()
    return total


def _written_line(ticks: tuple[Any, Any, Any] | str, n_ticks: int, target: float) -> str:
    """The latency from the VN-100 twin's write of each frame to the pty (when the frame was
    wholly on the host's side of the line) to the tick's ESC command: the loop's figure plus
    the time the frame took to reach the port and waited there before the loop read it."""
    if isinstance(ticks, str):
        return f"written to the pty -> ESC command: n/a ({ticks})"
    total = _written_to_command(ticks)
    p99 = _pct(total, 0.99)
    return (
        f"written to the pty -> ESC command ({len(total)} of {n_ticks} ticks):"
        f" p50 {_pct(total, 0.5):.0f} us  p99 {p99:.0f} us  max {max(total):.0f} us"
        f"  (ratio to the p99 target {p99 / target:.2f})"
    )


def _port_trace(priority: int, duration_s: float) -> tuple[PortTrace | None, str]:
    """The kernel trace of the frames' arrival in the port for a run, or why there is none."""
    if os.environ.get("FLOWRIG_BENCH_PORT_TRACE", "1") == "0":
        return None, "FLOWRIG_BENCH_PORT_TRACE=0"
    if priority <= 0:
        return None, "traced only with a real-time priority"
    root = tracefs()
    if root is None:
        return None, "no writable tracefs (needs root)"
    addr = symbol_address("flush_to_ldisc")
    if addr is None:
        return None, "flush_to_ldisc's address is hidden (/proc/kallsyms)"
    return PortTrace(priority, duration_s, root, addr), ""


def _port_line(
    ticks: tuple[Any, Any, Any] | str,
    trace: PortTrace | None,
    text: str,
    why_not: str,
    target: float,
) -> str:
    """From the frame's arrival in the host's port (benchmarks.port_trace) to the ESC command,
    and the three parts of the written -> command figure: write -> port, port -> read (the
    loop woke, or finished what it was doing) and read -> command (the loop's figure)."""
    import numpy as np

    name = "in the port -> ESC command"
    if trace is None:
        return f"{name}: not traced ({why_not})"
    if isinstance(ticks, str):
        return f"{name}: n/a ({ticks})"
    read, written, lat = ticks
    # Line by line: a 600 s trace is millions of lines, and a list of them doubles its memory.
    arr = port_arrivals(parse_events(io.StringIO(text)), written, read)
    if arr is None:
        return f"{name}: n/a (the trace holds no work that follows the twin's writes)"
    ok = ~np.isnan(arr.ns)
    if not ok.any():
        return f"{name}: n/a (no tick inside the trace)"
    to_port = ((arr.ns - written) * 1e-3)[ok].tolist()
    to_read = ((read - arr.ns) * 1e-3)[ok].tolist()
    port_cmd = ((read - arr.ns) * 1e-3 + lat)[ok].tolist()
    loop = lat[ok].tolist()
    p99 = _pct(port_cmd, 0.99)

    def pp(xs: list[float]) -> str:
        return f"{_pct(xs, 0.5):.0f}/{_pct(xs, 0.99):.0f}"

    lost = f", {trace.overruns} events lost" if trace.overruns else ""
    return (
        f"{name} ({int(ok.sum())} of {len(read)} ticks; tracefs{lost}):"
        f" p50 {_pct(port_cmd, 0.5):.0f} us  p99 {p99:.0f} us  max {max(port_cmd):.0f} us"
        f"  (ratio to the p99 target {p99 / target:.2f})"
        f"\n    p50/p99 us: written -> in the port {pp(to_port)},"
        f" in the port -> read {pp(to_read)},"
        f" read -> command {pp(loop)}; arrival dated by the loop's wake {arr.woken},"
        f" by the port's work (loop busy) {arr.started_after_write + arr.running_at_write},"
        f" by the write (no work seen) {arr.not_found}"
    )


def _before_can_line(stdout: str, frames: int) -> str:
    """How many IMU frames the CAN readers read first (the run's --json summary), of the
    ``frames`` the log holds."""
    try:
        n = json.loads(stdout.strip().splitlines()[-1])["imu_reads_before_can"]
    except (IndexError, KeyError, ValueError):
        return "IMU frames read by the CAN readers before decoding: n/a (no summary)"
    return (
        f"IMU reads by the CAN readers before decoding: {n}, against {frames} IMU frames"
        f" logged ({100.0 * n / max(1, frames):.1f} %)"
    )


def _window_line(
    t_s: list[float],
    lat: list[float],
    w: Witnesses,
    more: Sequence[tuple[str, list[float], list[float]]] = (),
) -> str:
    """p99 over the windows of the run in which the machine ran on time (no witness woke more
    than CLEAN_MS late) and over the others: how much of the tail the machine's stalls make.
    ``more``: other figures of the same run (a name, their times on the log's clock in s and
    their values in us), split by the same windows, whose origin is the first of ``t_s``."""
    if not w.reports or not t_s:
        return "latency by window: no witness ran"
    t0 = t_s[0]

    def split(ts: list[float], xs: list[float]) -> tuple[list[float], list[float], int, int]:
        windows: dict[int, list[float]] = {}
        for t, x in zip(ts, xs, strict=True):
            windows.setdefault(int((t - t0) // WINDOW_S), []).append(x)
        clean: list[float] = []
        other: list[float] = []
        n_clean = 0
        for k, v in windows.items():
            a = t0 + k * WINDOW_S
            worst = w.worst_ms(a, a + WINDOW_S)
            ok = worst is not None and worst <= CLEAN_MS
            (clean if ok else other).extend(v)
            n_clean += ok
        return clean, other, n_clean, len(windows)

    def p99(xs: list[float]) -> str:
        return f"{_pct(xs, 0.99):.0f} us" if xs else "-"

    clean, other, n_clean, n_all = split(t_s, lat)
    line = (
        f"p99 over the {WINDOW_S:g} s windows in which no witness woke more than {CLEAN_MS:g} ms"
        f" late: {p99(clean)} ({n_clean} of {n_all} windows); over the others: {p99(other)}"
    )
    for name, ts, xs in more:
        clean, other, _, _ = split(ts, xs)
        line += f"; {name}: {p99(clean)} in them, {p99(other)} in the others"
    return line


def _gaps(times_s: list[float], longer_than_s: float) -> list[tuple[float, float]]:
    """The spans between consecutive reads longer than ``longer_than_s``."""
    return [(a, b) for a, b in itertools.pairwise(times_s) if b - a > longer_than_s]


def _stall_line(
    stalls: list[Stall], gaps: list[tuple[float, float]], w: Witnesses, t0_s: float
) -> str:
    """What the witnesses saw, and how many of the run's IMU gaps fall in a machine stall.
    Stall times are given from ``t0_s`` (wall clock): the release, the log's t = 0."""
    if not w.reports:  # FLOWRIG_BENCH_WITNESS=0, or the witnesses could not start
        return (
            f"machine stalls: not watched (no witness ran); IMU gaps > {GAP_S * 1e3:g} ms:"
            f" {len(gaps)}"
        )
    covered = sum(any(s.overlaps(a, b) for s in stalls) for a, b in gaps)
    # A stall that another CPU's witness shared: the whole machine stood still.
    shared = [s for s in stalls if any(o.cpu != s.cpu and o.overlaps(*s.span) for o in stalls)]
    longest = sorted(stalls, key=lambda s: -s.late_ms)[:5]
    listed = ", ".join(
        f"{s.late_ms:.1f} ms on cpu {s.cpu} at t = {s.start_s - t0_s:.1f} s" for s in longest
    )
    return (
        f"machine stalls (a {w.policies()} sleeper per CPU woke > {w.threshold_ms:g} ms late):"
        f" {len(stalls)}, {len(shared)} of them shared by another CPU"
        f"{' (longest: ' + listed + ')' if stalls else ''};"
        f" IMU gaps > {GAP_S * 1e3:g} ms: {len(gaps)}, {covered} of them inside a machine stall"
    )


def _usual_frame_bytes() -> int:
    """The length of one VN-100 frame of the fields the driver configures."""
    from drivers.vectornav.protocol import MASK_USUAL, common_frame_length

    n = common_frame_length(MASK_USUAL)
    assert n is not None
    return n


def bench_tick_to_command(n: int = 4000) -> list[str]:
    """The work of one tick from its IMU sample to its ESC command (``Loop.process``, the
    default configuration, devices that hand over what they are given), on ticks that bring
    a burst of the four probes' samples and on ticks that bring none: with the burst polled
    and fused in the tick, as lockstep runs do, and fused before the tick, as the real-time
    runner does (``Loop.fuse_received_probes`` on receipt), side by side."""
    import time

    from control.estimator import WindEstimator
    from drivers.base import EscBank, ImuDriver, MonotonicClock, ProbeArray
    from drivers.samples import EscTelemetry, ImuSample, ProbeSample
    from rig.config import RigConfig
    from rig.dryrun import probe_models
    from rig.runtime import Loop

    pc = time.perf_counter_ns

    class Imu(ImuDriver):
        async def _open_internal(self) -> None: ...
        async def _close_internal(self) -> None: ...
        async def _read_internal(self) -> ImuSample:
            raise NotImplementedError

    class Probes(ProbeArray):
        def __init__(self, clock: MonotonicClock) -> None:
            super().__init__("probes", clock, 4)
            self.burst: list[ProbeSample] = []

        async def _open_internal(self) -> None: ...
        async def _close_internal(self) -> None: ...
        def _poll_internal(self) -> list[ProbeSample]:
            out, self.burst = self.burst, []
            return out

    class Escs(EscBank):
        t_cmd = 0

        async def _open_internal(self) -> None: ...
        async def _close_internal(self) -> None: ...
        def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None:
            self.t_cmd = pc()

        def _poll_internal(self) -> list[EscTelemetry]:
            return []

    cfg = RigConfig()
    lines = []
    burst_median: dict[bool, float] = {}
    for in_tick in (True, False):
        clock = MonotonicClock()
        imu, probes, escs = Imu("imu", clock), Probes(clock), Escs("escs", clock)
        wind = WindEstimator(probe_models(cfg), cfg.estimator)
        loop = Loop(cfg, imu, probes, escs, clock=clock, sink=None, wind=wind)
        loop.poll_probes_in_tick = in_tick
        for dev in (imu, probes, escs):
            dev._open = True
        got: dict[bool, list[float]] = {True: [], False: []}
        for k in range(n):
            burst = k % 8 == 0  # 100 Hz probes, 800 Hz IMU
            now = clock.now_ns()
            if burst:
                dp = 30.0 + 1e-3 * (k % 97)
                probes.burst = [
                    ProbeSample(now, k, i, dp * (1, -1, 0.1, -0.1)[i], 293.0) for i in range(4)
                ]
                if not in_tick:  # received between ticks
                    probes.latest()
                    loop.fuse_received_probes()
            w = (0.01 + 1e-6 * (k % 7), 0.0, 0.0)
            sample = ImuSample(clock.now_ns(), k + 1, -1, (0.0, 0.0, 0.0, 1.0), w, (0.0, 0.0, 9.8))
            t0 = pc()
            loop.process(sample)
            if k >= 400:  # warm
                got[burst].append((escs.t_cmd - t0) / 1e3)
        how = "fused in the tick (lockstep)" if in_tick else "fused on receipt (real time)"
        burst_median[in_tick] = statistics.median(got[True])
        for burst in (True, False):
            xs = sorted(got[burst])
            lines.append(
                f"tick, IMU sample to ESC command, {'probe burst' if burst else 'no probes  '},"
                f" {how:<29} median {statistics.median(xs):7.1f} us"
                f"  p99 {_pct(xs, 0.99):7.1f} us"
            )
    lines.append(
        "tick with a probe burst, fused on receipt / fused in the tick (median):"
        f" {burst_median[False] / burst_median[True]:.2f}"
    )
    return lines


def run() -> list[str]:
    lines = bench_tick_to_command()
    d = float(os.environ.get("FLOWRIG_BENCH_LATENCY_S", "60"))
    prios = [int(x) for x in os.environ.get("FLOWRIG_BENCH_LATENCY_PRIORITIES", "0,50").split(",")]
    return lines + [_run(d, busy=busy, priority=p) for p in prios for busy in (False, True)]
