"""The true wind of a real-time dry run: the twin process's stand, shared with the rig
process through sim.truth's board, and logged beside the estimate."""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rtconfig import patient_rig_toml, realtime_dry_run

from rig.logio import iter_messages
from rig.report import load_run, summarize
from sim.truth import TruthSender, truth_pair


def _nan(v: tuple[float, float, float]) -> bool:
    return all(math.isnan(x) for x in v)


def test_the_latest_value_reaches_the_other_end() -> None:
    rx, theirs = truth_pair()
    tx = TruthSender(theirs)
    assert _nan(rx.read())  # nothing sent yet
    tx.write((1.5, -2.0, 0.25))
    assert rx.read() == (1.5, -2.0, 0.25)
    assert rx.read() == (1.5, -2.0, 0.25)  # kept until a newer one comes
    for k in range(5):  # several arrived since the last tick: the last one counts
        tx.write((float(k), 0.0, 0.0))
    assert rx.read() == (4.0, 0.0, 0.0)
    tx.close()
    assert rx.read() == (4.0, 0.0, 0.0)  # the twin gone: the last value, until it is stale
    rx.close()


def test_a_stale_truth_reads_nan() -> None:
    rx, theirs = truth_pair()
    rx.max_age_ns = 50_000_000
    tx = TruthSender(theirs)
    tx.write((1.0, 2.0, 3.0), t_ns=time.monotonic_ns() - 60_000_000)  # 60 ms old
    assert _nan(rx.read())
    tx.write((1.0, 2.0, 3.0))
    assert rx.read() == (1.0, 2.0, 3.0)


def test_a_datagram_of_another_size_is_ignored() -> None:
    rx, theirs = truth_pair()
    TruthSender(theirs).write((1.0, 2.0, 3.0))
    theirs.send(b"\x00" * 7)
    theirs.send(struct.pack("<qdddd", time.monotonic_ns(), 9.0, 9.0, 9.0, 9.0))
    assert rx.read() == (1.0, 2.0, 3.0)


def test_the_twin_never_waits_for_the_rig() -> None:
    """A rig process that stops reading fills the socket: the twin drops values instead of
    blocking its real-time thread; once the rig reads again, the newest sent value wins."""
    rx, theirs = truth_pair()
    tx = TruthSender(theirs)
    t0 = time.monotonic()
    for k in range(100_000):
        tx.write((float(k), 0.0, 0.0))
        if tx.dropped:
            break
    assert tx.dropped == 1 and time.monotonic() - t0 < 5.0
    last = float(k - 1)
    assert rx.read() == (last, 0.0, 0.0)
    tx.write((-1.0, 0.0, 0.0))
    assert rx.read() == (-1.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def windy_realtime(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A 2 s real-time dry run in steady wind of 3 m/s: its log and its JSON summary."""
    tmp = tmp_path_factory.mktemp("windy")
    text = patient_rig_toml()  # the test is of the truth, not of the watchdogs
    still = "[wind.steady]\nvelocity_W_m_s = [0.0, 0.0, 0.0]\n"
    assert still in text
    windy = text.replace(still, "[wind.steady]\nvelocity_W_m_s = [3.0, 0.0, 0.0]\n")
    # A run that a starved machine ended early: two more tries, then the run's own error.
    p, log = realtime_dry_run(windy, tmp, 2.0, "--json", tries=3)
    assert p.returncode == 0, p.stderr[-2000:]
    return log, json.loads(p.stdout.strip().splitlines()[-1])


def test_a_realtime_dry_run_logs_the_true_wind(
    windy_realtime: tuple[Path, dict[str, Any]],
) -> None:
    """The relative wind the log carries is the twin stand's wind turned into the body frame
    (its length 3 m/s once the stand is released, 0 while it is held), as in lockstep runs."""
    log, _summary = windy_realtime
    truth = np.array([m.data["true_wind_B_m_s"] for m in iter_messages(log, ["wind"])], dtype=float)
    assert len(truth) > 1000
    finite = np.isfinite(truth).all(axis=1)
    assert finite.mean() > 0.99, f"{(~finite).sum()} of {len(truth)} ticks without the truth"
    norm = np.linalg.norm(truth[finite], axis=1)
    moving = norm > 0.0
    assert moving.any() and np.allclose(norm[moving], 3.0, rtol=1e-9)
    assert not np.allclose(truth[finite][moving], truth[finite][moving][0])  # the stand turns
    assert summarize(load_run(log))["rms_wind_error_m_s"] is not None


def test_a_live_runs_settle_time_counts_from_its_first_controlled_tick(
    windy_realtime: tuple[Path, dict[str, Any]],
) -> None:
    """The autopilot gives the controller the motors after the warm-up (about 1 s into the
    session): the settle time counts from there, in the run's summary and in the report, whose
    times start there too. It is checked against the logged errors, not against how fast the
    stand settled: on a starved machine a stall can push the error out of the band late (a
    run here took 1.85 s where the stand settles in about 0.55 s)."""
    log, summary = windy_realtime
    run = load_run(log)
    assert run.t0_s > 0.5 and run.t_s[0] == 0.0
    rep = summarize(run)
    # From 30 deg, out of the 0.1 deg band at first; settled at the first tick back inside it
    # after the last one outside, counted from the first controlled tick (t_s = 0).
    outside = np.flatnonzero(run.error_deg > 0.1)
    assert outside.size and outside[0] == 0 and outside[-1] + 1 < len(run.t_s), "never settled"
    expected = float(run.t_s[outside[-1] + 1])
    assert summary["settle_time_s"] == pytest.approx(expected, abs=1e-6)
    assert rep["settle_time_s"] == pytest.approx(summary["settle_time_s"], abs=1e-6)
