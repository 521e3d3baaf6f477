"""benchmarks.host_floor: the C probe of the frame path, its figures, and its line in the
latency benchmark."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import bench_latency, host_floor
from benchmarks.host_floor import Floor, FloorUnavailable, floor_line, run_floor, stamps_to_floor

FRAME = bench_latency._usual_frame_bytes()
needs_cc = pytest.mark.skipif(host_floor.compiler() is None, reason="no C compiler here")


def test_stamps_give_each_part_and_leave_out_frames_never_read() -> None:
    stamps = np.array(
        [
            [1_000_000, 1_050_000, 1_070_000],  # 50 us to the read, 20 us to the command
            [2_000_000, 0, 0],  # never read
            [3_000_000, 3_200_000, 3_230_000],
        ],
        dtype=np.int64,
    )
    f = stamps_to_floor(stamps, seconds=1.0, priority=50, work_us=0.0, busy=False)
    assert f.frames == 3 and f.received == 2
    assert f.written_to_read_us.tolist() == [50.0, 200.0]
    assert f.read_to_command_us.tolist() == [20.0, 30.0]
    assert f.written_to_command_us.tolist() == [70.0, 230.0]


def _floor(values: list[float]) -> Floor:
    a = np.array(values, dtype=np.float64)
    return Floor(1.0, 50, 100.0, True, len(values) + 1, a / 2, a / 2, a)


def test_line_names_the_conditions_and_the_rigs_ratio() -> None:
    line = floor_line(_floor([100.0] * 98 + [300.0, 400.0]), rig_written_p99_us=600.0)
    assert "work 100 us a frame" in line and "SCHED_FIFO 50" in line
    assert "beside a CPU hog" in line and "100 of 101 frames read" in line
    # the benchmark's quantile: the lower value around it, here the 99th of 100 (0-based 98)
    assert "written -> command 100/300" in line
    assert "/ this 2.00" in line
    assert "max 400" in line


def test_line_when_nothing_was_read() -> None:
    f = Floor(1.0, 0, 0.0, False, 800, np.array([]), np.array([]), np.array([]))
    assert floor_line(f).endswith("no frame was read")


@needs_cc
def test_the_probe_reads_every_frame_and_spins_the_work_before_each_command() -> None:
    f = run_floor(0.5, priority=0, frame_bytes=FRAME, work_us=200.0)
    assert f.frames == 400 and f.received == 400
    assert (f.written_to_read_us > 0).all()
    # the command follows each read by at least the work (the spin runs from the read)
    assert (f.read_to_command_us >= 200.0).all()
    assert np.allclose(f.written_to_command_us, f.written_to_read_us + f.read_to_command_us)


@needs_cc
def test_arguments_the_probe_refuses_are_a_clear_error() -> None:
    with pytest.raises(FloorUnavailable, match="out of range"):
        run_floor(0.1, priority=0, frame_bytes=4)  # no room for the frame's index


def test_without_a_compiler_it_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "no-such-compiler-flowrig")
    with pytest.raises(FloorUnavailable, match="no C compiler"):
        run_floor(0.1, priority=0, frame_bytes=FRAME)


def test_the_benchmark_says_why_there_is_no_floor(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLOWRIG_BENCH_FLOOR", "0")
    assert bench_latency._floor_lines(60.0, False, 50, 100.0, "none") == [
        "host floor: not measured (FLOWRIG_BENCH_FLOOR=0)"
    ]
    monkeypatch.setenv("FLOWRIG_BENCH_FLOOR", "1")
    monkeypatch.setenv("CC", "no-such-compiler-flowrig")
    assert bench_latency._floor_lines(60.0, False, 50, 100.0, "none") == [
        "host floor: not measured (no C compiler (cc, or $CC) on the path)"
    ]


def test_the_benchmark_runs_the_floor_bare_and_with_the_rigs_median_tick(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[tuple[float, float, bool, int]] = []

    def fake(seconds: float, *, priority: int, frame_bytes: int, work_us: float, busy: bool):
        calls.append((seconds, work_us, busy, priority))
        return _floor([200.0] * 10)

    monkeypatch.delenv("FLOWRIG_BENCH_FLOOR", raising=False)
    monkeypatch.delenv("FLOWRIG_BENCH_FLOOR_S", raising=False)
    monkeypatch.setattr(bench_latency, "run_floor", fake)
    read = np.array([1_100_000.0, 2_100_000.0])
    written = np.array([1_000_000.0, 2_000_000.0])
    lat = np.array([300.0, 300.0])  # written -> command: 400 us each
    lines = bench_latency._floor_lines(600.0, True, 50, 117.4, (read, written, lat))
    assert calls == [(60.0, 0.0, True, 50), (60.0, 117, True, 50)]  # at most 60 s by default
    assert all("/ this 2.00" in line for line in lines)
    monkeypatch.setenv("FLOWRIG_BENCH_FLOOR_S", "5")
    calls.clear()
    bench_latency._floor_lines(600.0, False, 0, 90.0, (read, written, lat))
    assert [c[0] for c in calls] == [5.0, 5.0]
