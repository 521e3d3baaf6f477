"""The re-run's fast path (rig.replay._FastTick, its log reader) against the reference: the
full Loop driven through its devices and asyncio, and rig.logio.iter_messages."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from rough import ROUGH, VARIANTS, variant_config

from control.aero import _interp
from control.so3 import R_flat_from_quat, R_from_quat
from rig.config import RigConfig
from rig.dryrun import feedforward_for, run_lockstep
from rig.logio import iter_messages
from rig.replay import _TOPICS, _read_log, rerun
from rig.scenario import scenario_from_dict


@pytest.fixture(scope="module")
def rough(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = scenario_from_dict(ROUGH, RigConfig())
    log = tmp_path_factory.mktemp("fast") / "rough.mcap"
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc))
    return log


def _messages(log: Path) -> list[tuple[str, int, object]]:
    return [(m.topic, m.log_time_ns, m.data) for m in iter_messages(log)]


def test_the_rough_log_has_what_it_should(rough: Path) -> None:
    events = [m.data for m in iter_messages(rough, ["events"])]
    kinds = {e["kind"] for e in events}
    assert {"degraded", "recovered", "fault"} <= kinds
    q_d = {tuple(m.data["quaternion_d_xyzw"]) for m in iter_messages(rough, ["state"])}
    assert len(q_d) >= 2  # the setpoint changed


@pytest.mark.parametrize("variant", sorted(VARIANTS))
async def test_fast_path_equals_the_loop(rough: Path, tmp_path: Path, variant: str) -> None:
    cfg = None if variant == "logged" else variant_config(tmp_path, variant, *VARIANTS[variant])
    ref = await rerun(rough, tmp_path / "ref.mcap", config=cfg, fast=False)
    fast = await rerun(rough, tmp_path / "fast.mcap", config=cfg, fast=True)
    assert fast.ticks == ref.ticks > 1000
    assert fast.identical == ref.identical
    assert fast.max_abs_thrust_diff_N == ref.max_abs_thrust_diff_N
    if variant == "logged":
        # Not bit for bit here even on the Loop: the scheduled setpoint step is not a logged
        # command, so the re-run rebuilds R_d from the logged quaternion (rounding).
        assert ref.max_abs_thrust_diff_N < 1e-12
    elif variant in ("gains", "noflow", "integral"):
        assert ref.max_abs_thrust_diff_N > 1e-6
    assert fast.rms_thrust_diff_N == ref.rms_thrust_diff_N
    # The new logs are the same, message for message (NaN is null in both).
    a, b = _messages(tmp_path / "ref.mcap"), _messages(tmp_path / "fast.mcap")
    assert len(a) == len(b) and a == b
    topics = {t for t, _, _ in a}
    assert {"imu", "state", "control", "probes", "esc", "wind", "events", "loop"} <= topics


async def test_fast_path_without_a_log_gives_the_same_commands(rough: Path) -> None:
    ref = await rerun(rough, None, fast=False)
    fast = await rerun(rough, None, fast=True)
    assert fast.max_abs_thrust_diff_N == ref.max_abs_thrust_diff_N
    assert fast.rms_thrust_diff_N == ref.rms_thrust_diff_N


def _plain(d: object) -> object:
    """A decoded struct as the dict a plain JSON decode gives (its tuples as lists)."""
    if isinstance(d, msgspec.Struct):
        d = msgspec.structs.asdict(d)
    if isinstance(d, dict):
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
    return d


def _same_as_reference(log: Path) -> None:
    ours = list(_read_log(log))
    ref = list(iter_messages(log, _TOPICS))
    assert [(t, n) for t, n, _ in ours] == [(m.topic, m.log_time_ns) for m in ref]
    for (_t, _n, d), m in zip(ours, ref, strict=True):
        plain = _plain(d)
        assert isinstance(plain, dict)
        assert plain == {k: m.data[k] for k in plain}


def test_reader_yields_what_iter_messages_yields(rough: Path) -> None:
    _same_as_reference(rough)


@pytest.mark.parametrize("fraction", [0.3, 0.77])
def test_reader_on_a_truncated_log(rough: Path, tmp_path: Path, fraction: float) -> None:
    cut = tmp_path / "cut.mcap"
    data = rough.read_bytes()
    cut.write_bytes(data[: int(len(data) * fraction)])
    _same_as_reference(cut)


def test_R_flat_from_quat_is_R_from_quat() -> None:
    rng = np.random.default_rng(3)
    qs = [*rng.normal(size=(2000, 4)).tolist(), [0.0, 0.0, 0.0, 1.0], [1e-3, 0.0, 0.0, 1.0]]
    for q in qs:
        assert R_flat_from_quat(q) == tuple(R_from_quat(q).reshape(9).tolist())
    with pytest.raises(ValueError):
        R_flat_from_quat((0.0, 0.0, 0.0, 0.0))


def test_feedforward_interpolation_is_numpys_bit_for_bit() -> None:
    ff = feedforward_for(RigConfig().plant)
    xp = ff._speed_t
    rng = np.random.default_rng(4)
    xs = rng.uniform(-1.0, 45.0, 20000).tolist() + list(xp) + [0.0, 40.0, math.inf]
    xs += [math.nextafter(x, math.inf) for x in xp] + [math.nextafter(x, -math.inf) for x in xp]
    for fp, fpt in ((ff._beta, ff._beta_t), (ff._phi, ff._phi_t)):
        for x in xs:
            assert _interp(x, xp, fpt) == float(np.interp(x, ff._speed, fp))
    assert math.isnan(_interp(math.nan, xp, ff._beta_t))
