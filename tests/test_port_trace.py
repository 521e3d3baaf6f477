"""benchmarks.port_trace: the trace's settings, its parsing, and the dating of each frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import bench_latency, port_trace
from benchmarks.port_trace import PortTrace, parse_events, port_arrivals, symbol_address

IMU_WORK = "00000000aaaa0001"
CAN_WORK = "00000000bbbb0002"
LOOP = 4242
OTHER = 4343


def _t(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000 // 1000:06d}"


def _queue(ns: int, work: str, pid: int = 900) -> str:
    return (
        f"          python-{pid}   [000] d..1. {_t(ns)}: workqueue_queue_work: work struct={work}"
        " function=flush_to_ldisc workqueue=events_unbound req_cpu=256 cpu=-1"
    )


def _start(ns: int, work: str, worker: int = 77) -> str:
    return (
        f"    kworker/u8:3-{worker}   [001] ..... {_t(ns)}: workqueue_execute_start:"
        f" work struct {work}: function flush_to_ldisc"
    )


def _end(ns: int, work: str, worker: int = 77) -> str:
    return (
        f"    kworker/u8:3-{worker}   [001] ..... {_t(ns)}: workqueue_execute_end:"
        f" work struct {work}: function flush_to_ldisc"
    )


def _wake(ns: int, tid: int, worker: int = 77) -> str:
    return (
        f"    kworker/u8:3-{worker}   [001] d..5. {_t(ns)}: sched_waking: comm=python"
        f" pid={tid} prio=49 target_cpu=000"
    )


def _frames() -> tuple[list[str], np.ndarray, np.ndarray, list[int]]:
    """20 frames a period apart, in three kinds; the expected arrival of each."""
    lines: list[str] = []
    writes, reads, expected = [], [], []
    period = 1_250_000
    for k in range(20):
        w = 10_000_000_000 + k * period
        writes.append(w)
        kind = k % 3
        if kind == 0:  # the loop slept: the IMU work's wake is the arrival
            lines += [_queue(w + 3_000, IMU_WORK), _start(w + 50_000, IMU_WORK)]
            lines += [_wake(w + 52_000, LOOP), _end(w + 60_000, IMU_WORK)]
            reads.append(w + 70_000)
            expected.append(w + 52_000)
        elif kind == 1:  # the loop was busy: no wake; the work's start is the earliest
            lines += [_queue(w + 2_000, IMU_WORK), _start(w + 40_000, IMU_WORK)]
            lines += [_end(w + 45_000, IMU_WORK)]
            reads.append(w + 300_000)
            expected.append(w + 40_000)
        else:  # the work was running at the write (it takes the bytes in that run)
            lines += [_queue(w - 20_000, IMU_WORK), _start(w - 10_000, IMU_WORK)]
            lines += [_queue(w + 1_000, IMU_WORK), _end(w + 100_000, IMU_WORK)]
            reads.append(w + 120_000)
            expected.append(w)
        # The CAN port's work, at other times, wakes the loop too; an IMU run wakes another
        # task once: neither is the frame's arrival.
        lines += [_queue(w + 600_000, CAN_WORK, 901), _start(w + 610_000, CAN_WORK, 78)]
        lines += [_wake(w + 611_000, LOOP, 78), _end(w + 620_000, CAN_WORK, 78)]
    lines.insert(1, _wake(writes[0] + 51_000, OTHER))
    lines.insert(0, _queue(writes[0] - 1_000_000, CAN_WORK, 901))  # the trace began before
    lines.insert(0, "# tracer: nop")
    lines.append(_queue(writes[-1] + 1_000_000, CAN_WORK, 901))  # the trace goes on after
    return lines, np.array(writes, float), np.array(reads, float), expected


def test_parse_events_keeps_runs_and_the_wakes_made_in_them() -> None:
    lines, *_ = _frames()
    ev = parse_events(lines)
    assert len(ev.queued[IMU_WORK]) == 20 + 6  # the third kind queues twice
    assert len(ev.runs[IMU_WORK]) == 20 and len(ev.runs[CAN_WORK]) == 20
    assert all(a < b for a, b in ev.runs[IMU_WORK])
    assert len(ev.wakes[(IMU_WORK, LOOP)]) == 7
    assert len(ev.wakes[(CAN_WORK, LOOP)]) == 20
    assert (IMU_WORK, OTHER) not in ev.wakes  # woken outside any run of the worker
    assert ev.first_ns is not None and ev.last_ns is not None and ev.first_ns < ev.last_ns


def test_parse_events_reads_microsecond_and_nanosecond_stamps() -> None:
    ev = parse_events(
        [
            _queue(5_000_000_000, IMU_WORK).replace("5.000000", "5.000001"),
            _queue(5_000_000_000, IMU_WORK).replace("5.000000", "5.000001234"),
        ]
    )
    assert ev.queued[IMU_WORK] == [5_000_001_000, 5_000_001_234]


def test_each_frame_is_dated_by_the_wake_or_the_earliest_it_can_have_arrived() -> None:
    lines, writes, reads, expected = _frames()
    arr = port_arrivals(parse_events(lines), writes, reads)
    assert arr is not None
    assert arr.imu_work == IMU_WORK and arr.loop_tid == LOOP
    assert arr.ns.tolist() == expected
    assert (arr.woken, arr.started_after_write, arr.running_at_write) == (7, 7, 6)
    assert arr.not_found == 0


def test_frames_outside_the_trace_are_not_dated() -> None:
    lines, writes, reads, _ = _frames()
    writes = np.append(writes, writes[-1] + 5e9)
    reads = np.append(reads, reads[-1] + 5e9)
    arr = port_arrivals(parse_events(lines), writes, reads)
    assert arr is not None
    assert np.isnan(arr.ns[-1]) and not np.isnan(arr.ns[:-1]).any()


def test_no_work_follows_the_writes_gives_none() -> None:
    lines, writes, reads, _ = _frames()
    only_can = [x for x in lines if IMU_WORK not in x]
    assert port_arrivals(parse_events(only_can), writes, reads) is None
    assert port_arrivals(parse_events([]), writes, reads) is None


def test_port_line_gives_the_figure_and_its_parts() -> None:
    lines, writes, reads, expected = _frames()
    lat = np.full(len(reads), 100.0)
    trace = PortTrace(50, 10.0, Path("/nonexistent"), 0x1234)
    line = bench_latency._port_line((reads, writes, lat), trace, "\n".join(lines), "", 300.0)
    port_cmd = sorted((r - e) * 1e-3 + 100.0 for r, e in zip(reads, expected, strict=True))
    assert line.startswith("in the port -> ESC command (20 of 20 ticks; tracefs)")
    assert f"max {port_cmd[-1]:.0f} us" in line
    assert "arrival dated by the loop's wake 7, by the port's work (loop busy) 13" in line
    off = bench_latency._port_line((reads, writes, lat), None, "", "no writable tracefs", 300.0)
    assert off == "in the port -> ESC command: not traced (no writable tracefs)"


def _fake_tracefs(root: Path) -> None:
    files = {
        "tracing_on": "1\n",
        "trace_clock": "[local] global counter mono\n",
        "buffer_size_kb": "7 (expanded: 1408)\n",
        "trace": "# tracer: nop\nold events\n",
        "per_cpu/cpu0/stats": "entries: 5\noverrun: 3\ncommit overrun: 0\n",
        "per_cpu/cpu1/stats": "entries: 5\noverrun: 2\n",
        "events/sched/sched_waking/filter": "none\n",
        "events/sched/sched_waking/enable": "0\n",
    }
    for e in ("workqueue_queue_work", "workqueue_execute_start", "workqueue_execute_end"):
        files[f"events/workqueue/{e}/filter"] = "common_pid == 1\n"
        files[f"events/workqueue/{e}/enable"] = "0\n"
    for name, text in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_the_trace_sets_its_events_and_puts_every_setting_back(tmp_path: Path) -> None:
    _fake_tracefs(tmp_path)
    trace = PortTrace(50, 600.0, tmp_path, 0xFFFFFFFF81EB7780)
    trace.start()
    read = lambda name: (tmp_path / name).read_text().strip()  # noqa: E731
    assert read("tracing_on") == "1" and read("trace_clock") == "mono"
    assert read("trace") == ""  # cleared
    assert int(read("buffer_size_kb")) >= 600 * port_trace.BUFFER_KB_PER_S
    assert read("events/sched/sched_waking/filter") == "prio == 49"
    assert read("events/sched/sched_waking/enable") == "1"
    start = "events/workqueue/workqueue_execute_start"
    assert read(f"{start}/filter") == "function == 0xffffffff81eb7780"
    assert read(f"{start}/enable") == "1"
    (tmp_path / "trace").write_text("the run's events\n")
    assert trace.stop() == "the run's events\n"
    assert trace.overruns == 5
    assert read("tracing_on") == "1" and read("trace_clock") == "local"
    assert read("buffer_size_kb") == "7"
    assert read("events/sched/sched_waking/filter") == "0"  # "none": cleared
    assert read(f"{start}/filter") == "common_pid == 1"
    assert read(f"{start}/enable") == "0" and read("events/sched/sched_waking/enable") == "0"
    assert trace.stop() == ""  # a second stop does nothing


def test_only_a_real_time_loop_is_traced() -> None:
    with pytest.raises(ValueError, match="1-99"):
        PortTrace(0, 10.0, Path("/x"), 1)
    trace, why = bench_latency._port_trace(0, 10.0)
    assert trace is None and "real-time priority" in why


def test_tracefs_needs_every_file_writable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(port_trace, "TRACEFS_DIRS", (tmp_path,))
    assert port_trace.tracefs() is None
    _fake_tracefs(tmp_path)
    assert port_trace.tracefs() == tmp_path


def test_symbol_address(tmp_path: Path) -> None:
    k = tmp_path / "kallsyms"
    k.write_text(
        "ffffffff81eb7a40 t tty_port_default_receive_buf\nffffffff81eb7780 t flush_to_ldisc\n"
    )
    assert symbol_address("flush_to_ldisc", k) == 0xFFFFFFFF81EB7780
    assert symbol_address("missing", k) is None
    k.write_text("0000000000000000 t flush_to_ldisc\n")  # kptr_restrict hides addresses
    assert symbol_address("flush_to_ldisc", k) is None
    assert symbol_address("flush_to_ldisc", tmp_path / "absent") is None


def test_a_refused_setting_puts_back_the_ones_made(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _fake_tracefs(tmp_path)
    waking = tmp_path / "events/sched/sched_waking/filter"
    write = Path.write_text

    def refuse(self: Path, text: str, *args: object, **kwargs: object) -> int:
        if self == waking and text.startswith("prio"):
            raise OSError(22, "Invalid argument")  # as the kernel refuses a filter
        return write(self, text, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "write_text", refuse)
    trace = PortTrace(50, 10.0, tmp_path, 0x1234)
    with pytest.raises(OSError):
        trace.start()
    start = tmp_path / "events/workqueue/workqueue_execute_start"
    assert (start / "filter").read_text().strip() == "common_pid == 1"
    assert (start / "enable").read_text().strip() == "0"
    assert (tmp_path / "tracing_on").read_text().strip() == "1"
    assert (tmp_path / "buffer_size_kb").read_text().strip() == "7"
