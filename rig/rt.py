"""Real-time scheduling of the processes that keep time (``loop.realtime_priority``).

A control loop woken by its IMU frames only keeps its latency while the kernel runs it as soon
as the frame is complete. Under the default time-sharing policy any other busy process on the
machine (a compile, a plotting job, a second suite) gets its share of the cores first; under
``SCHED_FIFO`` the loop preempts every ordinary process the moment it is runnable. The control
process asks for it at start, and so does the twin of a real-time dry run, one priority below
(it stands for the devices, which have their own clocks; :func:`twin_priority`); the threads
they start (CAN readers, the twin's clock) inherit it. The I/O process that records and
publishes goes back to ordinary scheduling when it starts (:func:`ordinary_scheduling`).
(``SCHED_RESET_ON_FORK`` would also reset every new thread, which is why it is not used.)

The loop sleeps between frames, so it cannot hog a core; the kernel also keeps 5 % of every
second for ordinary processes (``/proc/sys/kernel/sched_rt_runtime_us``).

A real-time process also locks its pages in memory (``loop.lock_memory``, :func:`lock_memory`)
once its libraries are loaded. Priority does not help a thread that touches a page the kernel
dropped from the page cache: it waits for the disk (a major page fault). On this project's CI
machine, whose page cache stays near 300 MB, a real-time dry run's control process took 7-26
such faults while it started and a few later (docs/architecture.md, session 14).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import platform
import struct
from collections.abc import Iterator

from drivers.errors import RigError


class SchedulingError(RigError):
    """The requested real-time priority cannot be had."""


def apply_realtime_priority(priority: int, what: str) -> str:
    """Run the calling thread (and the threads it starts) under SCHED_FIFO at ``priority``
    (1-99); 0 leaves the scheduling alone. Returns a one-line description of what was set.
    :class:`SchedulingError` when the system does not allow it."""
    if priority == 0:
        return f"{what}: ordinary scheduling (loop.realtime_priority = 0)"
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        raise SchedulingError(
            "loop.realtime_priority: this system has no SCHED_FIFO",
            hint="set loop.realtime_priority = 0",
        )
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    if not 1 <= priority <= top:
        raise SchedulingError(f"loop.realtime_priority: must be within 1..{top}, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as err:
        raise SchedulingError(
            f"loop.realtime_priority: {what} may not use SCHED_FIFO priority {priority} "
            f"({err.strerror})",
            hint="run as root, grant CAP_SYS_NICE (setcap cap_sys_nice+ep on the interpreter) "
            "or raise RLIMIT_RTPRIO (limits.conf rtprio), or set loop.realtime_priority = 0",
        ) from err
    except OSError as err:
        raise SchedulingError(
            f"loop.realtime_priority: SCHED_FIFO priority {priority} refused: {err.strerror}",
            hint="set loop.realtime_priority = 0",
        ) from err
    return f"{what}: SCHED_FIFO priority {priority}"


def twin_priority(loop_priority: int) -> int:
    """The SCHED_FIFO priority of a real-time dry run's twin: one below the loop's (1 at
    least), so the loop wins a CPU they both want; 0 (ordinary) when the loop is ordinary.

    At the same priority neither preempts the other. Beside a CPU hog the loop's p99 latency
    was 0.9-1.4 ms with the twin at the loop's priority and 0.33-0.75 ms with it one below
    (five alternating 20 s pairs at 50; docs/architecture.md)."""
    return max(1, loop_priority - 1) if loop_priority > 0 else 0


# The time slice the I/O process asks for when it leaves a real-time policy (Linux >= 6.12
# takes a fair task's slice from sched_setattr's sched_runtime, 0.1-100 ms; the default is
# 0.7-3 ms). See ordinary_scheduling.
RECORDER_SLICE_NS = 20_000_000
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}  # syscall numbers


def ordinary_scheduling() -> None:
    """Back to SCHED_OTHER if this process inherited a real-time policy (always permitted),
    with a long time slice (:data:`RECORDER_SLICE_NS`) where the kernel takes one.

    The I/O process is the busiest ordinary process beside a real-time loop, and the kernel
    work that hands an IMU frame from the serial port (or the dry run's pty) to the loop runs
    under ordinary scheduling too. Queued on the CPU where the I/O process was running, that
    work waited for the end of its slice (a kernel trace: hundreds of microseconds while the
    other CPU idled). A task woken beside one with a longer slice preempts it sooner (EEVDF).
    Real-time dry runs, SCHED_FIFO 50, 60 s each, p99 from the twin's write of a frame to the
    ESC command: 410-433 us in five runs with the default slice, 320-387 us in three with
    20 ms (317 us in one with 100 ms)."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) == os.SCHED_OTHER:
        return
    nr = _SCHED_SETATTR.get(platform.machine())
    if nr is not None:
        # struct sched_attr (SCHED_ATTR_SIZE_VER1, 56 bytes): size, policy, flags, nice,
        # priority, runtime (ns), deadline, period, util_min, util_max.
        attr = struct.pack("=IIQiIQQQII", 56, 0, 0, 0, 0, RECORDER_SLICE_NS, 0, 0, 0, 0)
        buf = ctypes.create_string_buffer(attr, len(attr))
        if ctypes.CDLL(None, use_errno=True).syscall(nr, 0, buf, 0) == 0:
            return
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # an older kernel


_MCL_CURRENT = 1


def lock_memory(what: str) -> str:
    """Lock every page the calling process has mapped now in RAM (``mlockall(MCL_CURRENT)``):
    its code, its libraries and its heap are never read back from disk. Returns what was
    locked ("320 MB locked in memory"); :class:`SchedulingError` (naming ``loop.lock_memory``
    and ``what``) when it is refused, with nothing left locked.

    Call it once the process has imported what it runs: pages mapped later (a library loaded
    afterwards, a new heap arena) are not locked. ``MCL_FUTURE`` is left out on purpose: with
    it, an allocation beyond ``RLIMIT_MEMLOCK`` fails (a MemoryError in the loop), while pages
    allocated later are anonymous memory, which comes back from no disk on a machine without
    swap."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(_MCL_CURRENT) != 0:
        code = ctypes.get_errno()
        libc.munlockall()  # a refusal part-way may have locked some pages
        raise SchedulingError(
            f"loop.lock_memory: {what} could not lock its memory ({os.strerror(code)}; "
            f"{_mapped_mb():.0f} MB mapped)",
            hint="run as root, grant CAP_IPC_LOCK or raise RLIMIT_MEMLOCK (limits.conf memlock)"
            " above the mapped size, or set loop.lock_memory = false",
        )
    return f"{_locked_mb():.0f} MB locked in memory"


def _status_kb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return float(line.split()[1])
    return float("nan")


def _mapped_mb() -> float:
    return _status_kb("VmSize") / 1024.0


def _locked_mb() -> float:
    return _status_kb("VmLck") / 1024.0


def current_policy() -> tuple[str, int]:
    """The calling thread's policy name and priority, e.g. ``("SCHED_FIFO", 50)``."""
    policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    names = {
        getattr(os, n): n
        for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
        if hasattr(os, n)
    }
    return names.get(policy, str(policy)), os.sched_getparam(0).sched_priority


# The kernel's CPU latency request (PM QoS): while a process holds this device open with a
# value written to it, no idle CPU enters a sleep state that takes longer than that to leave.
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def cpus_awake(what: str, device: str = CPU_LATENCY_DEVICE) -> Iterator[str]:
    """Keep every idle CPU ready to run at once while inside (``loop.keep_cpus_awake``): a
    CPU latency request of 0 us to the kernel (PM QoS), held for as long as the device stays
    open. Yields what was requested ("idle CPUs kept awake (PM QoS 0 us)").

    A frame's way to the loop wakes CPUs twice: the serial driver's (or the pty's) kernel work
    that moves the bytes to the port, then the loop. A sleeping CPU takes a while to wake: on
    this project's virtual machine each wake of an idle CPU cost about 25 us (a kernel trace),
    a physical computer's deep idle states can take 100 us or more. Idle CPUs then poll
    instead of sleeping, which costs power; on a virtual machine whose host caps its CPU time
    it also spends that time (here: stalls of about 8 ms, so ``loop.keep_cpus_awake`` is off
    by default). :class:`SchedulingError` (naming ``loop.keep_cpus_awake``) when the device
    cannot be opened."""
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as err:
        raise SchedulingError(
            f"loop.keep_cpus_awake: {what} could not open {device} ({err.strerror})",
            hint="run as root (the device is root's), or set loop.keep_cpus_awake = false",
        ) from err
    try:
        os.write(fd, struct.pack("=i", 0))  # a native s32, in microseconds
        yield "idle CPUs kept awake (PM QoS 0 us)"
    finally:
        os.close(fd)  # the request ends with the last descriptor


@contextlib.contextmanager
def quiet_collector() -> Iterator[None]:
    """Keep the garbage collector's pauses out of a process that keeps time, while inside.

    A full collection of the interpreter's startup objects (numba, scipy, zenoh) takes tens of
    milliseconds (42 ms measured in a dry run's control process), so it happens once, here, and
    what exists now is frozen out of later collections; full collections are then rare (the
    ticks' garbage is freed by reference counting; the collector still runs for cycles).
    Enter it before the devices are opened: an IMU streams from the moment its port opens, and
    frames that arrive during the collection wait for the first tick and reach it late.
    """
    threshold = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 100)
    try:
        yield
    finally:
        gc.set_threshold(*threshold)
        gc.unfreeze()


__all__ = [
    "SchedulingError",
    "apply_realtime_priority",
    "cpus_awake",
    "current_policy",
    "lock_memory",
    "ordinary_scheduling",
    "quiet_collector",
    "twin_priority",
]
