"""loop.realtime_priority: SCHED_FIFO for the processes that keep time, never for their
children; a refusal is one clear error naming the key."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from drivers.errors import ConfigError
from rig.config import from_dict
from rig.rt import SchedulingError, apply_realtime_priority, current_policy, twin_priority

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
    os.write(w, json.dumps(current_policy()).encode())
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
    assert r["child"] == ["SCHED_OTHER", 0]  # the I/O process is not real-time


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
