"""loop.realtime_priority: SCHED_FIFO for the processes that keep time, never for their
children; a refusal is one clear error naming the key."""

from __future__ import annotations

import json
import os
import platform
import re
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.errors import ConfigError
from drivers.registry import DeviceContext
from rig.config import RigConfig, from_dict
from rig.rt import (
    CPU_LATENCY_DEVICE,
    RECORDER_SLICE_NS,
    SchedulingError,
    apply_realtime_priority,
    cpus_awake,
    current_policy,
    twin_priority,
)

CHILD = r"""
import json, os, sys
from rig.rt import SchedulingError, apply_realtime_priority, current_policy
try:
    said = apply_realtime_priority(int(sys.argv[1]), "test")
except SchedulingError as err:
    print(json.dumps({"refused": str(err), "hint": err.hint}))
    sys.exit(0)
me = current_policy()
import threading
seen = []
t = threading.Thread(target=lambda: seen.append(current_policy()))
t.start(); t.join()
r, w = os.pipe()
pid = os.fork()
if pid == 0:
    from rig.rt import ordinary_scheduling
    ordinary_scheduling()  # what the I/O process does first
    with open("/proc/self/sched") as f:
        slice_ns = [int(l.split()[-1]) for l in f if l.startswith("se.slice")]
    os.write(w, json.dumps([*current_policy(), slice_ns]).encode())
    os._exit(0)
os.waitpid(pid, 0)
child = json.loads(os.read(r, 1000))
print(json.dumps({"said": said, "me": me, "thread": seen[0], "child": child}))
"""


def test_zero_leaves_scheduling_alone() -> None:
    before = current_policy()
    assert "ordinary" in apply_realtime_priority(0, "test")
    assert current_policy() == before


def test_fifo_for_the_process_and_its_threads_ordinary_for_the_io_process() -> None:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, "10"], capture_output=True, text=True, check=True
    ).stdout
    r = json.loads(out)
    if "refused" in r:  # not root and no CAP_SYS_NICE: the refusal must say what to do
        assert r["refused"].startswith("loop.realtime_priority:") and "0" in r["hint"]
        pytest.skip(f"SCHED_FIFO not permitted here: {r['refused']}")
    assert r["me"] == ["SCHED_FIFO", 10] and "SCHED_FIFO priority 10" in r["said"]
    assert r["thread"] == ["SCHED_FIFO", 10]  # CAN readers, the twin's clock thread
    policy, prio, slice_ns = r["child"]
    assert [policy, prio] == ["SCHED_OTHER", 0]  # the I/O process is not real-time
    # ... and takes a long slice where the kernel has per-task slices (Linux >= 6.12).
    release = tuple(int(x) for x in re.findall(r"\d+", platform.release())[:2])
    if slice_ns and release >= (6, 12) and platform.machine() in ("x86_64", "aarch64"):
        assert slice_ns == [RECORDER_SLICE_NS]


def test_out_of_range_priorities_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"loop.realtime_priority: must be <= 99, got 120"):
        from_dict({"loop": {"realtime_priority": 120}})
    with pytest.raises(ConfigError, match=r"loop.realtime_priority"):
        from_dict({"loop": {"realtime_priority": 1.5}})
    with pytest.raises(SchedulingError, match=r"must be within 1\.\.99"):
        apply_realtime_priority(100, "test")


def test_quiet_collector_collects_once_freezes_and_restores() -> None:
    import gc

    from rig.rt import quiet_collector

    before = gc.get_threshold()
    with quiet_collector():
        assert gc.get_freeze_count() > 0
        assert gc.get_threshold() == (50_000, 50, 100)
    assert gc.get_freeze_count() == 0 and gc.get_threshold() == before
    with pytest.raises(RuntimeError), quiet_collector():
        raise RuntimeError("a failing run")
    assert gc.get_freeze_count() == 0 and gc.get_threshold() == before


def test_the_twin_runs_one_priority_below_the_loop() -> None:
    assert twin_priority(50) == 49 and twin_priority(2) == 1
    assert twin_priority(1) == 1  # nothing lower is real-time
    assert twin_priority(0) == 0  # an ordinary loop: an ordinary twin


LOCK_CHILD = r"""
import json, sys
import numpy  # a library's pages, as in the loop's process
from rig.rt import SchedulingError, lock_memory
def locked_kb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmLck:"))
try:
    said = lock_memory("the test")
except SchedulingError as err:
    print(json.dumps({"refused": str(err), "hint": err.hint, "locked_kb": locked_kb()}))
    sys.exit(0)
print(json.dumps({"said": said, "locked_kb": locked_kb()}))
"""


def _lock_child(*prefix: str) -> dict[str, object]:
    out = subprocess.run(
        [*prefix, sys.executable, "-c", LOCK_CHILD], capture_output=True, text=True, check=True
    ).stdout
    return dict(json.loads(out))


def test_lock_memory_locks_what_the_process_has_mapped() -> None:
    r = _lock_child()
    if "refused" in r:  # an ordinary user's RLIMIT_MEMLOCK: the refusal must say what to do
        assert "loop.lock_memory = false" in str(r["hint"])
        pytest.skip(f"mlockall not permitted here: {r['refused']}")
    locked = int(str(r["locked_kb"]))
    assert locked > 10_000  # the interpreter and numpy, at least
    assert r["said"] == f"{locked / 1024:.0f} MB locked in memory"


def test_a_refused_memory_lock_names_the_key_and_leaves_nothing_locked() -> None:
    import shutil

    if shutil.which("prlimit") is None:
        pytest.skip("no prlimit(1) to lower RLIMIT_MEMLOCK with")
    prefix = ["prlimit", "--memlock=65536:65536"]
    if os.geteuid() == 0:  # root's CAP_IPC_LOCK ignores the limit: drop it for the child
        if shutil.which("setpriv") is None:
            pytest.skip("no setpriv(1) to drop CAP_IPC_LOCK with")
        prefix += ["setpriv", "--bounding-set=-ipc_lock"]
    r = _lock_child(*prefix)
    assert str(r["refused"]).startswith("loop.lock_memory: the test could not lock its memory")
    assert "MB mapped" in str(r["refused"]) and "loop.lock_memory = false" in str(r["hint"])
    assert r["locked_kb"] == 0


def test_a_session_whose_memory_lock_is_refused_ends_its_recorder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The lock comes after the I/O process started (everything is imported by then): a
    refusal must still leave a complete log and no process behind."""
    import multiprocessing

    from mcap.reader import make_reader

    from rig import session

    cfg = from_dict(
        {
            "loop": {"realtime_priority": 50},
            "bus": {"enabled": False},
            "devices": {r: {"driver": "memory"} for r in ("imu", "probes", "escs")},
        }
    )

    def refuse(what: str) -> str:
        raise SchedulingError(f"loop.lock_memory: {what} could not lock its memory (test)")

    import numpy as np

    from rig.dryrun import build_stand
    from rig.runtime import build_devices

    def with_a_world(cfg: RigConfig, ctx: DeviceContext) -> object:
        world = build_stand(cfg, np.random.default_rng(0))
        return build_devices(cfg, replace(ctx, world=world, rng=np.random.default_rng(1)))

    # Not this process's scheduling: only the lock is under test.
    monkeypatch.setattr(session, "apply_realtime_priority", lambda p, what: f"{what}: FIFO {p}")
    monkeypatch.setattr(session, "build_devices", with_a_world)
    monkeypatch.setattr(session, "lock_memory", refuse)
    log = tmp_path / "refused.mcap"
    with pytest.raises(SchedulingError, match="the control loop could not lock its memory"):
        session.Session(cfg, log, dry_run=True)
    assert multiprocessing.active_children() == []
    with log.open("rb") as f:  # a finished file: the recorder wrote its summary
        assert make_reader(f).get_summary() is not None


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_cpus_awake_holds_a_zero_latency_request_while_inside(tmp_path: Path) -> None:
    # A stand-in for /dev/cpu_dma_latency: the request is a native s32 of microseconds, and
    # it lasts as long as the descriptor is open.
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    before = _open_fds()
    with cpus_awake("the test", str(dev)) as said:
        assert said == "idle CPUs kept awake (PM QoS 0 us)"
        assert dev.read_bytes() == struct.pack("=i", 0)
        assert len(_open_fds() - before) == 1
    assert _open_fds() == before  # closed: the request has ended


def test_cpus_awake_refused_names_the_key_and_the_device(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-device"
    with pytest.raises(SchedulingError) as e, cpus_awake("the test", str(missing)):
        pytest.fail("entered without the request")
    assert str(e.value).startswith(f"loop.keep_cpus_awake: the test could not open {missing}")
    assert "loop.keep_cpus_awake = false" in str(e.value.hint)


@pytest.mark.skipif(
    not os.access(CPU_LATENCY_DEVICE, os.W_OK), reason="needs write access to the PM QoS device"
)
def test_cpus_awake_is_the_kernels_request_while_held() -> None:
    # Reading the device gives the request in force: ours (0) while inside, if nothing else
    # on the machine asks for 0 too.
    def current() -> int:
        with open(CPU_LATENCY_DEVICE, "rb") as f:
            return int(struct.unpack("=i", f.read(4))[0])

    if current() == 0:
        pytest.skip("another process already holds a 0 us request")
    with cpus_awake("the test"):
        assert current() == 0
    assert current() != 0
