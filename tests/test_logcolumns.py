"""rig.logcolumns gathers a topic's payloads into one JSON array: numba's copy
(rig.chunkjit.json_array, for the re-run) and Python's join give the same bytes and records."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logcolumns import _join_py, read_columns

chunkjit = pytest.importorskip("rig.chunkjit")  # numba is optional


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300), st.lists(st.tuples(st.integers(0, 300), st.integers(0, 40))))
def test_the_compiled_array_is_the_joined_one(blob: bytes, cuts: list[tuple[int, int]]) -> None:
    starts = np.array([min(a, len(blob)) for a, _n in cuts], dtype=np.int64)
    ends = np.array(
        [min(s + n, len(blob)) for s, (_a, n) in zip(starts.tolist(), cuts, strict=True)],
        dtype=np.int64,
    )
    data = np.frombuffer(blob, dtype=np.uint8)
    got = chunkjit.json_array(data, starts, ends)
    assert got.tobytes() == _join_py(data, memoryview(blob), starts, ends)


@pytest.mark.parametrize("encoding", ["json", "cdr"])
async def test_read_columns_gives_the_same_records_either_way(
    tmp_path: Path, encoding: str
) -> None:
    from dataclasses import replace

    from rig.replay import _LOG_DECODERS

    log = tmp_path / "run.mcap"
    cfg = RigConfig()
    await run_lockstep(replace(cfg, log=replace(cfg.log, encoding=encoding)), 0.5, log)
    topics = ("imu", "probes", "esc", "calibration", "events")
    a = read_columns(log, topics, _LOG_DECODERS)
    b = read_columns(log, topics, _LOG_DECODERS, compiled=True)
    assert a is not None and b is not None

    def rows(cols: dict[str, Any]) -> dict[str, Any]:
        return {t: (c.tick.tolist(), c.t_ns.tolist(), list(c.recs)) for t, c in cols.items()}

    assert rows(a) == rows(b)
    assert len(a["imu"].recs) > 600 and len(a["probes"].recs) > 100
