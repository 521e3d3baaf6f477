from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.errors import ConfigError
from rig.experiment import load_experiment

REPO = Path(__file__).resolve().parent.parent


def _write(tmp: Path, body: str) -> Path:
    p = tmp / "exp.toml"
    p.write_text(f'scenario = "{REPO / "scenarios" / "paper-gust.toml"}"\n' + body)
    return p


def test_matrix_expands_to_every_combination(tmp_path: Path) -> None:
    exp = load_experiment(
        _write(
            tmp_path,
            '[matrix]\n"controller.flow_sensing" = [true, false]\n'
            '"wind.gust[0].amplitude_m_s" = [5.0, 10.0, 15.0]\n',
        )
    )
    assert len(exp.variants) == 6
    amps = sorted({v.scenario["wind"]["gust"][0]["amplitude_m_s"] for v in exp.variants})
    assert amps == [5.0, 10.0, 15.0]
    assert len({v.name for v in exp.variants}) == 6


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ('[matrix]\n"wind.gust[3].amplitude_m_s" = [1.0]\n', r"has no gust\[3\]"),
        ("[matrix]\nx = []\n", "non-empty list"),
        ("colour = 1\n", "colour: unknown key"),
        ('[matrix]\n"controller.k_R" = [-1.0]\n', "controller.k_R: must be > 0"),
    ],
)
def test_bad_experiments_are_refused_before_running(tmp_path: Path, body: str, needle: str) -> None:
    p = _write(tmp_path, body)
    if "k_R" in body:
        from rig.experiment import run_experiment

        with pytest.raises(ConfigError, match=needle):
            run_experiment(load_experiment(p), tmp_path / "out", None, progress=False)
        assert not (tmp_path / "out" / "logs").exists() or not list(
            (tmp_path / "out" / "logs").iterdir()
        )
    else:
        with pytest.raises(ConfigError, match=needle):
            load_experiment(p)


def test_experiment_runs_in_parallel_and_reports(tmp_path: Path) -> None:
    p = _write(tmp_path, 'duration_s = 1.0\n[matrix]\n"controller.flow_sensing" = [true, false]\n')
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "rig", "experiment", str(p), "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["variants"] == 2 and len(d["runs"]) == 2
    rows = {r["matrix.controller.flow_sensing"]: r for r in d["runs"]}
    assert rows[True]["peak_error_deg"] < rows[False]["peak_error_deg"]
    assert len(list((out / "logs").glob("*.mcap"))) == 2
    assert (out / "psi.png").is_file() and (out / "experiment.json").is_file()


def test_a_failed_run_cancels_the_runs_not_yet_started() -> None:
    from concurrent.futures import Future

    from rig.experiment import cancel_on_failure

    futs: list[Future[str]] = [Future() for _ in range(4)]
    cancel_on_failure(futs)
    assert futs[0].set_running_or_notify_cancel() and futs[1].set_running_or_notify_cancel()
    futs[2].cancel()  # cancelled already: no second failure to report
    futs[0].set_result("ran")  # a run that succeeds cancels nothing
    assert not futs[3].cancelled()
    futs[1].set_exception(RuntimeError("a broken run"))
    assert futs[3].cancelled()  # not started: never will be
    assert futs[0].result() == "ran"  # the runs already done or going keep their results
