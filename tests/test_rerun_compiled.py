"""The compiled re-run (control.compiled.rerun_ticks behind rig.replay.compiled_commands)
against the reference: the commands of the Python re-run, bit for bit, on a log that goes
through every branch the kernel has (warm-up modes, gusts, a setpoint step off level, probe
drop-outs and the degraded mode, ESC faults, a kick), under other gains and modes."""

from __future__ import annotations

import asyncio
import math
import random
import re
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from rough import ROUGH, variant_config
from rough import VARIANTS as BASE_VARIANTS

from control import compiled as cc
from control.aero import _interp
from rig.config import RigConfig, load_config
from rig.dryrun import feedforward_for, run_lockstep
from rig.logio import iter_messages
from rig.replay import compiled_commands, logged_config, rerun
from rig.scenario import scenario_from_dict

VARIANTS = {
    **BASE_VARIANTS,
    "estimator": (
        ("innovation_gate_sigma = 5.0", "innovation_gate_sigma = 1.5"),
        ("gate_reopen_count = 10", "gate_reopen_count = 3"),
        ("min_probes = 3", "min_probes = 2"),
    ),
}


@pytest.fixture(scope="module")
def rough(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = scenario_from_dict(ROUGH, RigConfig())
    log = tmp_path_factory.mktemp("compiled") / "rough.mcap"
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc))
    return log


@pytest.mark.parametrize("variant", sorted(VARIANTS))
async def test_commands_equal_the_python_rerun(rough: Path, tmp_path: Path, variant: str) -> None:
    config = None if variant == "logged" else variant_config(tmp_path, variant, *VARIANTS[variant])
    # The reference: the Python re-run's new log holds every command it sent.
    ref = await rerun(rough, tmp_path / "ref.mcap", config=config, compiled=False)
    assert ref.engine == "python"
    expected = np.array(
        [m.data["thrust_cmd_N"] for m in iter_messages(tmp_path / "ref.mcap", ["control"])]
    )
    cfg = logged_config(rough) if config is None else load_config(config)
    got = compiled_commands(rough, cfg)
    assert got is not None
    cmd, logged, dt = got
    assert dt == 1.0 / cfg.loop.rate_hz
    assert cmd.shape == expected.shape and len(cmd) > 1000
    assert np.array_equal(cmd, expected)
    assert len(logged) == len(cmd)
    # The result the command prints comes from the compiled path and says the same.
    res = await rerun(rough, None, config=config)
    assert res.engine == "compiled" and res.log is None
    assert (res.ticks, res.identical) == (ref.ticks, ref.identical)
    assert res.max_abs_thrust_diff_N == ref.max_abs_thrust_diff_N
    assert res.rms_thrust_diff_N == ref.rms_thrust_diff_N
    if variant in ("gains", "noflow", "integral", "estimator"):
        assert res.max_abs_thrust_diff_N > 1e-6  # the variant changed the commands


async def test_compiled_off_uses_the_python_path(rough: Path) -> None:
    a = await rerun(rough, None, compiled=False)
    b = await rerun(rough, None)
    assert (a.engine, b.engine) == ("python", "compiled")
    assert a.as_dict() | {"engine": "", "wall_s": 0, "realtime_factor": 0} == b.as_dict() | {
        "engine": "",
        "wall_s": 0,
        "realtime_factor": 0,
    }


def test_a_log_cut_short_is_not_for_the_kernel(rough: Path, tmp_path: Path) -> None:
    data = rough.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    # Its last chunk's message indexes may be incomplete: the reference reader handles it.
    assert compiled_commands(cut, logged_config(rough)) is None


def test_hypot_is_cpythons() -> None:
    rng = random.Random(7)
    values = [0.0, -0.0, 1e-300, 5e-324, 2.2250738585072014e-308, 1e300, 1.7e308, 3.0, 4.0]
    pairs = [(a, b) for a in values for b in values]
    for _ in range(200_000):
        s = 10.0 ** rng.uniform(-8, 3)
        pairs.append((rng.gauss(0, s), rng.gauss(0, s)))
    for a, b in pairs:
        h = cc._hypot(a, b)
        ref = math.hypot(a, b)
        if max(abs(a), abs(b)) < 2.2250738585072014e-308 and ref != 0.0:
            assert h < 1e-6  # subnormal: only the threshold matters (module docstring)
        else:
            assert h == ref, (a, b)
    assert cc._hypot(math.inf, math.nan) == math.inf == math.hypot(math.inf, math.nan)
    assert math.isnan(cc._hypot(1.0, math.nan))


def test_interp_is_the_feedforwards() -> None:
    speed, beta, _phi = feedforward_for(RigConfig().plant).table_rows()
    xp, fp = np.array(speed), np.array(beta)
    rng = random.Random(3)
    xs = [*speed, -1.0, 0.0, 40.0, 41.0, math.nan, math.inf, -math.inf]
    xs += [rng.uniform(-2.0, 45.0) for _ in range(20_000)]
    for x in xs:
        a, b = cc._interp(x, xp, fp), _interp(x, speed, beta)
        assert a == b or (math.isnan(a) and math.isnan(b)), x


def test_import_without_numba_is_an_import_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "numba", None)
    monkeypatch.delitem(sys.modules, "control.compiled")
    with pytest.raises(ImportError, match=re.escape("pip install 'numba>=0.60'")):
        import control.compiled  # noqa: F401


def test_a_re_run_s_imports_leave_out_the_dsdl_and_the_root_finders(
    python_out: Callable[[str], str],
) -> None:
    """`rig replay --rerun` needs neither the dronecan package (its import compiles the DSDL
    definitions) nor scipy.optimize (sim.flapping's root finder): both cost a re-run's
    process about 0.3-0.5 s to import, which is most of a 60 s log's re-run."""
    code = (
        "import sys\n"
        "import rig.cli, rig.config, rig.dryrun, rig.replay, rig.rerun_log, control.compiled\n"
        "print(sorted(m for m in ('dronecan', 'scipy.optimize') if m in sys.modules))\n"
    )
    out = python_out(code)
    assert out == "[]", out


COMMANDS = [
    (0.30, "gains", b'{"k_R": 250, "k_Omega": 30}'),
    (0.55, "saturation", b'{"mode": "prioritized"}'),
    (0.80, "flow_sensing", b'{"enabled": false}'),
    (1.00, "nudge", b'{"roll_deg": 4, "pitch_deg": -2}'),
    (1.20, "setpoint", b'{"axis_angle_deg": [0, 1, 0, 5]}'),
    (1.40, "flow_sensing", b'{"enabled": true}'),
    (1.50, "gains", b'{"k_I": 300}'),
]


async def test_a_scheduled_setpoint_step_reruns_bit_for_bit(rough: Path) -> None:
    # The loop holds the attitude of the quaternion it logs (Loop.set_setpoint): a re-run,
    # which has only the quaternion, gives the logged commands exactly after the step off level
    # too (it differed by 4.4e-16 N from the step on, when the loop held the step's own R_d).
    held = {tuple(m.data["quaternion_d_xyzw"]) for m in iter_messages(rough, ["state"])}
    assert len(held) == 2
    for compiled in (True, False):
        r = await rerun(rough, None, compiled=compiled)
        assert r.engine == ("compiled" if compiled else "python")
        assert r.identical and r.max_abs_thrust_diff_N == 0.0 and r.ticks > 1000


@pytest.fixture(scope="module")
def commanded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A lockstep log with commands accepted mid-run (gains, saturation mode, flow sensing,
    a nudge and a setpoint off level), each logged as an event and applied between ticks."""
    # No scheduled setpoint here: the commands bring their own (the step of ROUGH is
    # test_a_scheduled_setpoint_step_reruns_bit_for_bit's).
    spec = {k: v for k, v in ROUGH.items() if k != "setpoint"}
    sc = scenario_from_dict({**spec, "duration_s": 1.8}, RigConfig())
    log = tmp_path_factory.mktemp("commanded") / "commanded.mcap"
    pending = list(COMMANDS)

    def monitor(t_s: float, loop: object) -> None:
        while pending and pending[0][0] <= t_s:
            _t, name, payload = pending.pop(0)
            assert loop.handle_command(name, payload, t_s).accepted  # type: ignore[attr-defined]

    asyncio.run(
        run_lockstep(sc.config, sc.duration_s, log, scenario=sc, monitor=monitor, monitor_every=40)
    )
    assert not pending
    return log


async def test_commands_applied_mid_run(commanded: Path, tmp_path: Path) -> None:
    reasons = [m.data["reason"] for m in iter_messages(commanded, ["events"])]
    for _t, name, _p in COMMANDS:
        assert any(r.startswith(name) for r in reasons), name
    ref = await rerun(commanded, tmp_path / "ref.mcap", compiled=False)
    assert ref.engine == "python" and ref.identical  # the reference reproduces the log
    expected = np.array(
        [m.data["thrust_cmd_N"] for m in iter_messages(tmp_path / "ref.mcap", ["control"])]
    )
    got = compiled_commands(commanded, logged_config(commanded))
    assert got is not None
    assert np.array_equal(got[0], expected)
    res = await rerun(commanded, None)
    assert res.engine == "compiled" and res.identical and res.max_abs_thrust_diff_N == 0.0


@pytest.fixture(scope="module")
def rough_json(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rough run logged with log.encoding = "json"."""
    sc = scenario_from_dict(ROUGH, RigConfig())
    cfg = replace(sc.config, log=replace(sc.config.log, encoding="json"))
    log = tmp_path_factory.mktemp("compiled_json") / "rough.mcap"
    asyncio.run(run_lockstep(cfg, sc.duration_s, log, scenario=replace(sc, config=cfg)))
    return log


async def test_a_cdr_log_s_commands_are_read_without_a_fork(
    rough: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    assert logged_config(rough).log.encoding == "cdr"

    def no_fork() -> int:
        raise AssertionError("forked")

    monkeypatch.setattr(os, "fork", no_fork)
    got = await rerun(rough, None)
    assert got.engine == "compiled" and got.identical


async def test_logged_commands_without_the_forked_decoder(
    rough_json: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A JSON log's control channel is decoded in a forked child; without fork, or when the
    child dies, the parent decodes it itself and the result is the same."""
    import os

    import rig.replay as rp

    rough = rough_json
    forks = []
    real_fork = os.fork

    def counted() -> int:
        forks.append(1)
        return real_fork()

    monkeypatch.setattr(os, "fork", counted)
    want = await rerun(rough, None)
    assert forks == [1] and want.engine == "compiled"
    monkeypatch.undo()

    def no_fork() -> int:
        raise OSError("no fork here")

    monkeypatch.setattr(os, "fork", no_fork)  # rig.forked forks
    a = await rerun(rough, None)
    monkeypatch.undo()

    parent = os.getpid()
    real = rp._logged_commands

    def dies_in_the_child(path: Path, plan: object) -> object:
        if os.getpid() != parent:
            raise RuntimeError("the child fails")
        return real(path, plan)  # type: ignore[arg-type]

    monkeypatch.setattr(rp, "_logged_commands", dies_in_the_child)
    b = await rerun(rough, None)
    for r in (a, b):
        assert r.engine == "compiled"
        assert (r.ticks, r.identical, r.max_abs_thrust_diff_N, r.rms_thrust_diff_N) == (
            want.ticks,
            want.identical,
            want.max_abs_thrust_diff_N,
            want.rms_thrust_diff_N,
        )
