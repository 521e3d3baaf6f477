from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import iter_messages
from rig.report import load_run, report, summarize
from rig.scenario import scenario_from_dict


@pytest.fixture(scope="module")
def gust_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import asyncio

    sc = scenario_from_dict(
        {
            "duration_s": 2.0,
            "initial": {},
            "wind": {"gust": [{"amplitude_m_s": 10.0, "duration_s": 0.5, "start_s": 0.2}]},
        },
        RigConfig(),
    )
    log = tmp_path_factory.mktemp("rep") / "gust.mcap"
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc))
    return log


def test_summary_matches_the_log(gust_log: Path) -> None:
    run = load_run(gust_log)
    s = summarize(run)
    states = [m.data for m in iter_messages(gust_log, ["state"]) if m.data["mode"] == "ACTIVE"]
    assert s["ticks"] == len(states) == 1600
    assert s["peak_error_deg"] == max(x["error_angle_deg"] for x in states)
    winds = [m.data for m in iter_messages(gust_log, ["wind"])]
    assert max(abs(w["true_wind_B_m_s"][0]) for w in winds) == pytest.approx(10.0, rel=0.02)
    assert 0.0 < s["rms_wind_error_m_s"] < 2.0
    assert s["time_saturated_s"] >= 0.0 and s["duration_s"] == pytest.approx(2.0, abs=2e-3)


def test_wind_error_over_the_ticks_that_have_the_truth(gust_log: Path) -> None:
    """A real-time dry run's truth has gaps (NaN while the twin's value is stale): the RMS
    error is over the other ticks; a run with no truth at all (hardware) has none."""
    from dataclasses import replace

    import numpy as np

    run = load_run(gust_log)
    full = summarize(run)["rms_wind_error_m_s"]
    gappy = run.wind_true_B.copy()
    gappy[::50] = np.nan
    known = np.isfinite(gappy).all(axis=1)
    e = run.wind_est_B[known, :2] - run.wind_true_B[known, :2]
    part = summarize(replace(run, wind_true_B=gappy))["rms_wind_error_m_s"]
    assert part == pytest.approx(float(np.sqrt((e * e).sum(axis=1).mean())), rel=1e-12)
    assert part != full and part == pytest.approx(full, rel=0.1)
    none = summarize(replace(run, wind_true_B=np.full_like(gappy, np.nan)))
    assert none["rms_wind_error_m_s"] is None


def _two_go_log(path: Path) -> None:
    """A session with two ``go``s: ACTIVE for 0.5 s from t = 0.2 s and from t = 1.5 s, ARMED in
    between and after; each time the error starts at 10 deg and decays with 0.1 s."""
    from rig.messages import ControlMsg, StateMsg, WindMsg
    from rig.recorder import Recorder

    dt = 1.25e-3
    z3, q = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    rec = Recorder(path)
    try:
        for k in range(2000):
            t = k * dt
            starts = [s for s in (0.2, 1.5) if s - 1e-9 <= t < s + 0.5 - 1e-9]
            mode = "ACTIVE" if starts else "ARMED"
            err = 10.0 * math.exp(-(t - starts[0]) / 0.1) if starts else 0.0
            t_ns = round(t * 1e9)
            rec.write("state", StateMsg(t, k, q, z3, q, z3, z3, err / 100, err, mode), t_ns)
            rec.write(
                "control",
                ControlMsg(
                    t,
                    k,
                    (1.3,) * 4,
                    (1.3,) * 4,
                    (False,) * 4,
                    z3,
                    z3,
                    z3,
                    z3,
                    1.0,
                    1.0,
                    z3,
                    "clip",
                    True,
                    (1.3,) * 4,
                    100.0,
                ),
                t_ns,
            )
            rec.write("wind", WindMsg(t, k, z3, z3, "ok", 4, 0, z3), t_ns)
    finally:
        rec.close()


def test_each_go_of_a_session_is_its_own_run(tmp_path: Path) -> None:
    from rig.report import load_runs

    log = tmp_path / "session.mcap"
    _two_go_log(log)
    runs = load_runs(log)
    assert [r.name for r in runs] == ["session #1", "session #2"]
    assert [r.t0_s for r in runs] == pytest.approx([0.2, 1.5], abs=1e-9)
    assert [len(r.t_s) for r in runs] == [400, 400] and all(r.t_s[0] == 0.0 for r in runs)
    # 10 exp(-t / 0.1) < 0.1 deg from t = 0.1 ln 100 = 0.4605 s: the next tick, 0.46125 s
    settle = [summarize(r)["settle_time_s"] for r in runs]
    assert settle == pytest.approx([0.46125, 0.46125], abs=1e-6)
    out = report([log], tmp_path / "rep")
    assert [row["name"] for row in out["runs"]] == ["session #1", "session #2"]


def _truncated(src: Path, dst: Path) -> Path:
    """``src`` cut in the middle of a chunk, as a killed writer leaves a log."""
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) * 2 // 3])
    return dst


@pytest.mark.parametrize("which", ["gust", "two gos", "gust, truncated"])
def test_the_column_reader_reads_what_the_message_reader_reads(
    which: str, gust_log: Path, tmp_path: Path
) -> None:
    # load_runs reads whole topics where the log has its indexes (rig.logcolumns), and falls
    # back to reading message by message: both give the same spans and events.
    from rig.report import _spans_from_columns, _spans_from_messages

    if which == "two gos":
        log = tmp_path / "session.mcap"
        _two_go_log(log)
    elif which == "gust":
        log = gust_log
    else:
        log = _truncated(gust_log, tmp_path / "cut.mcap")
    slow, slow_events = _spans_from_messages(log)
    fast = _spans_from_columns(log)
    if which.endswith("truncated"):
        assert fast is None  # its last chunk has no indexes: message by message
        runs = load_run(log)
        assert 0 < len(runs.t_s) < len(load_run(gust_log).t_s)
        return
    assert fast is not None
    spans, events = fast
    assert events == slow_events
    assert len(spans) == len(slow) == (2 if which == "two gos" else 1)
    for a, b in zip(spans, slow, strict=True):
        for field in ("t", "psi", "err", "thr", "dem", "sat", "l1", "p2", "wt", "we", "wtrue"):
            x, y = np.asarray(getattr(a, field), float), np.asarray(getattr(b, field), float)
            assert x.shape == y.shape and x.shape[0] > 0, field
            assert np.array_equal(x, y, equal_nan=True), field


def test_report_writes_figures_and_overlays(gust_log: Path, tmp_path: Path) -> None:
    res = report([gust_log, gust_log], tmp_path / "out")
    names = {Path(f).name for f in res["figures"]}
    assert {"psi.png", "error.png", "thrust.png", "wind.png", "margins.png"} <= names
    for f in res["figures"]:
        assert Path(f).stat().st_size > 5000
        assert Path(f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert len(summary["runs"]) == 2


@pytest.mark.parametrize("n_curves", [2, 8])
def test_a_legend_of_many_runs_sits_beside_the_curves(n_curves: int) -> None:
    # An experiment overlays 8 runs or more: their legend inside the axes hid the curves.
    # A few entries stay inside, where they hide the least.
    from rig.report import _LEGEND_INSIDE, _legend, _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    t = np.linspace(0.0, 10.0, 2000)
    for k in range(n_curves):
        ax.plot(t, np.sin(t + k), label=f"run {k}")
    _legend(ax, 8)
    fig.canvas.draw()
    box = ax.get_legend().get_window_extent()
    axes_box = ax.get_window_extent()
    plt.close(fig)
    if n_curves <= _LEGEND_INSIDE:
        assert axes_box.x0 <= box.x0 and box.x1 <= axes_box.x1
    else:
        assert box.x0 > axes_box.x1  # wholly right of the axes


def test_report_cli_errors_on_missing_log(tmp_path: Path) -> None:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "report",
            str(tmp_path / "nope.mcap"),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1 and "no such log file" in p.stderr


def test_paper_command_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    p = subprocess.run(
        [sys.executable, "-m", "rig", "paper", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    expected = {
        "fig2_beta_max.png",
        "fig3_gust.png",
        "fig4_gust_psi.png",
        "fig5_gust_thrust.png",
        "fig6_rates_psi.png",
        "fig7_rates_thrust.png",
    }
    assert expected <= set(d["figures"])
    assert d["gust"]["saturated_equals_unsaturated"] is True
    assert d["gust"]["peak_error_deg_flow"] < d["gust"]["peak_error_deg_inertial"]
    assert d["rates"]["unsaturated_peak_demand_over_T_max"] > 5.0
    assert d["rates"]["peak_error_deg_prioritized"] < d["rates"]["peak_error_deg_clip"]
    assert math.isfinite(d["fig2"]["wind_at_bound_m_s"])
    assert json.loads((out / "paper.json").read_text())["gust"] == d["gust"]


def test_paper_refuses_a_negative_worker_count(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "rig", "paper", "--out", str(tmp_path / "p"), "--workers", "-1"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert p.returncode == 2 and "--workers: must be >= 0, got -1" in p.stderr, p.stderr
    assert not (tmp_path / "p").exists()  # refused before anything ran or was written


@pytest.mark.parametrize("n_runs", [3, 12, 25])
def test_every_run_has_a_colour_of_its_own(
    n_runs: int, gust_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # matplotlib's default cycle repeats after ten curves; an experiment's matrix can have more.
    # Three runs keep the default colours.
    from dataclasses import replace

    from matplotlib.colors import to_hex

    from rig.report import _pyplot, plot_runs

    plt = _pyplot()
    base = load_run(gust_log)
    runs = [replace(base, name=f"run {k}") for k in range(n_runs)]
    figs: list = []
    monkeypatch.setattr(plt, "close", figs.append)
    plot_runs(runs, tmp_path)
    error_axes = figs[1].axes[0]
    colours = [to_hex(line.get_color()) for line in error_axes.get_lines()]
    assert len(colours) == n_runs and len(set(colours)) == n_runs
    thrust = [to_hex(line.get_color()) for line in figs[2].axes[3].get_lines()[:n_runs]]
    assert thrust == colours  # a run is the same colour in every figure
    if n_runs <= 10:
        default = plt.rcParams["axes.prop_cycle"].by_key()["color"][:n_runs]
        assert colours == [to_hex(c) for c in default]
    for fig in figs:
        fig.clf()


def test_a_long_curve_is_drawn_as_its_envelope() -> None:
    """Up to PLOT_FULL_MAX samples a curve is drawn as it is; a longer one as the minimum and
    the maximum of each of PLOT_BINS runs of samples, in time order: every bin's extremes
    (so every peak) are drawn, and a bin with no value stays a gap (NaN)."""
    from rig.report import PLOT_BINS, PLOT_FULL_MAX, _for_plot

    t = np.arange(PLOT_FULL_MAX) * 1e-3
    y = np.sin(t)
    assert all(a is b for a, b in zip(_for_plot(t, y), (t, y), strict=True))

    rng = np.random.default_rng(3)
    n = 480_007  # 10 minutes at 800 Hz, not a multiple of the bins
    t = np.arange(n) / 800.0
    y = rng.normal(size=n)
    y[1000:2000] = np.nan  # a stretch the log had no value for
    y[123_457] = 40.0  # one spike
    tp, yp = _for_plot(t, y)
    assert len(tp) == len(yp) <= 2 * PLOT_BINS
    assert bool(np.all(np.diff(tp) > 0))
    assert 40.0 in yp and np.nanmin(yp) == np.nanmin(y)
    size = -(-n // PLOT_BINS)
    for b in (0, 1, 7, PLOT_BINS // 2, (n - 1) // size):  # the last holds the rest
        part = y[b * size : (b + 1) * size]
        got = yp[(tp >= t[b * size]) & (tp <= t[min(n, (b + 1) * size) - 1])]
        if np.isnan(part).all():
            assert np.isnan(got).all()
        else:
            assert np.nanmin(part) in got and np.nanmax(part) in got
    nan_bin = 1500 // size
    assert np.isnan(yp[(tp >= t[nan_bin * size]) & (tp < t[(nan_bin + 1) * size])]).all()
