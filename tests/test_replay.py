from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import iter_messages
from rig.replay import rerun
from rig.scenario import scenario_from_dict

GUST = {
    "duration_s": 1.5,
    "initial": {"axis_angle_deg": [1.0, 0.0, 0.0, 10.0]},
    "wind": {"gust": [{"amplitude_m_s": 12.0, "duration_s": 0.6, "start_s": 0.2}]},
}


@pytest.fixture(scope="module")
def logged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import asyncio

    sc = scenario_from_dict(GUST, RigConfig())
    log = tmp_path_factory.mktemp("replay") / "run.mcap"
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc))
    return log


async def test_same_config_reproduces_the_commands_bit_for_bit(
    logged: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rerun.mcap"
    r = await rerun(logged, out)
    assert r.identical and r.max_abs_thrust_diff_N == 0.0
    n_logged = sum(1 for _ in iter_messages(logged, ["control"]))
    assert r.ticks == n_logged
    # The new log has the same controller outputs and the same wind estimates.
    a = [m.data["thrust_cmd_N"] for m in iter_messages(logged, ["control"])]
    b = [m.data["thrust_cmd_N"] for m in iter_messages(out, ["control"])]
    assert a == b
    wa = [m.data["wind_B_m_s"] for m in iter_messages(logged, ["wind"])]
    wb = [m.data["wind_B_m_s"] for m in iter_messages(out, ["wind"])]
    assert wa == wb and any(abs(w[0]) > 5 for w in wa)  # the gust is in the estimate


async def test_other_gains_change_the_commands(logged: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.toml"
    other.write_text(
        (Path(__file__).parent.parent / "rig.toml")
        .read_text()
        .replace("k_R = 400.0", "k_R = 150.0")
    )
    r = await rerun(logged, None, config=other)
    assert not r.identical and r.max_abs_thrust_diff_N > 1e-3


async def test_flow_sensing_off_is_visible_in_the_diff(logged: Path, tmp_path: Path) -> None:
    other = tmp_path / "noflow.toml"
    other.write_text(
        (Path(__file__).parent.parent / "rig.toml")
        .read_text()
        .replace("flow_sensing = true", "flow_sensing = false")
    )
    r = await rerun(logged, None, config=other)
    assert r.max_abs_thrust_diff_N > 1e-3


def test_cli_rerun_json(logged: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    p = subprocess.run(
        [sys.executable, "-m", "rig", "replay", str(logged), "--rerun", "-o", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["max_abs_thrust_diff_N"] == 0.0 and d["ticks"] > 1000 and out.is_file()


def test_cli_rerun_without_a_new_log(logged: Path, tmp_path: Path) -> None:
    def rig(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "rig", "replay", str(logged), "--rerun", *extra],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )

    p = rig("--no-log", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["log"] is None and d["identical"] and d["ticks"] > 1000
    assert d["engine"] in ("compiled", "python")  # compiled where numba is installed
    assert not logged.with_suffix(".rerun.mcap").exists()
    p = rig("--no-log")
    assert p.returncode == 0 and "none (--no-log)" in p.stdout and "computed by" in p.stdout
    p = rig("--no-log", "-o", str(tmp_path / "x.mcap"))
    assert p.returncode == 2 and "--no-log and --out" in p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_cli_rerun_truncated_log_says_what_to_do(logged: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(logged.read_bytes()[: logged.stat().st_size // 2])
    p = subprocess.run(
        [sys.executable, "-m", "rig", "replay", str(cut), "--rerun"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 1
    assert "rig log recover" in p.stderr
