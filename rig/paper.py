"""Reproduce the paper's figures and numbers: Fig. 2 and Figs. 3-7 (Craig & Paley, DSCC 2017).

One command (``rig paper --out DIR``) runs the shipped paper scenarios in lockstep, keeps their
logs, and writes PNG figures and ``paper.json`` with the figures' numbers side by side with
what the paper reports.

The seven scenarios are independent lockstep runs, each seeded by its file: they run across
the machine's cores (``--workers``, one process each, as ``rig experiment`` runs its matrix),
and Fig. 2 and Fig. 3 are drawn meanwhile. A run's log does not depend on the process it ran
in, so the figures and numbers are those of a run one after another (``--workers 1``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.experiment import cancel_on_failure
from rig.report import RunData, _pyplot, load_run, summarize
from rig.scenario import Scenario, load_scenario
from sim import flapping
from sim.wind import build_wind

GUST = ("paper-gust", "paper-gust-noflow", "paper-gust-unsat", "paper-gust-noflow-unsat")
RATES = ("paper-rates-unsat", "paper-rates", "paper-rates-prioritized")
LABELS = {
    "paper-gust": "flow sensing, saturated",
    "paper-gust-noflow": "inertial only, saturated",
    "paper-gust-unsat": "flow sensing, unsaturated",
    "paper-gust-noflow-unsat": "inertial only, unsaturated",
    "paper-rates-unsat": "unsaturated",
    "paper-rates": "saturated (clip)",
    "paper-rates-prioritized": "saturated (prioritized)",
}


def scenario_dir() -> Path:
    return Path(__file__).resolve().parent.parent / "scenarios"


def fig2(cfg: RigConfig, out: Path) -> dict[str, Any]:
    plt = _pyplot()
    v = np.linspace(0.0, 40.0, 161)
    beta, phi = flapping.flapping_table(cfg.plant, v)
    bound = flapping.beta_max_bound_rad(cfg.plant)
    v_bound = flapping.wind_speed_for_beta_max(cfg.plant)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(v, np.degrees(beta), label="β_max (flowrig model)")
    ax.axhline(math.degrees(bound), color="k", ls="--", lw=0.8, label="ℓT'/(4k_β)")
    ax.axvline(v_bound, color="0.5", ls=":", lw=0.8)
    ax.set_xlabel("in-plane wind speed [m/s]")
    ax.set_ylabel("β_max [deg]")
    ax.set_title("Maximum flap angle against wind (Fig. 2)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig2_beta_max.png", dpi=110)
    plt.close(fig)
    return {
        "beta_max_bound_deg": math.degrees(bound),
        "wind_at_bound_m_s": v_bound,
        "paper_wind_at_bound_m_s": 35.0,
        "beta_max_deg_at_20_m_s": float(np.degrees(np.interp(20.0, v, beta))),
        "phi_D_deg_at_20_m_s": float(np.degrees(np.interp(20.0, v, phi))),
    }


def _overlay(runs: list[RunData], out: Path, name: str, title: str, *, psi: bool) -> None:
    plt = _pyplot()
    if psi:
        fig, ax = plt.subplots(figsize=(8, 4))
        for r in runs:
            ax.semilogy(r.t_s, np.maximum(r.psi, 1e-16), label=LABELS.get(r.name, r.name), lw=1.1)
        ax.set_ylabel("Ψ(R, R_d)")
        ax.set_xlabel("t [s]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(title)
    else:
        fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
        for j, ax in enumerate(axes.flat):
            for r in runs:
                # The unsaturated runs show their demand: what an ideal actuator would give.
                y = r.thrust_demand_N[:, j] if "unsat" in r.name else r.thrust_N[:, j]
                ax.plot(r.t_s, y, label=LABELS.get(r.name, r.name), lw=1.0)
            ax.axhline(runs[0].max_thrust_N, color="k", ls="--", lw=0.8)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(f"T{j + 1}")
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        axes[1, 0].set_xlabel("t [s]")
        axes[1, 1].set_xlabel("t [s]")
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    plt.close(fig)


def fig3(cfg: RigConfig, out: Path) -> None:
    plt = _pyplot()
    sc = load_scenario(scenario_dir() / "paper-gust.toml", cfg)
    w = build_wind(sc.config.wind, np.random.default_rng(0), sc.duration_s)
    t = np.linspace(0.0, sc.duration_s, 2001)
    v = w.velocity_W_array(t)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t, np.linalg.norm(v, axis=1))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wind speed [m/s]")
    ax.set_title("Repeated edgewise 1-cosine gust (Fig. 3)")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig3_gust.png", dpi=110)
    plt.close(fig)


def _run_scenario(sc: Scenario, log: Path, inline_sink: bool) -> None:
    """One paper scenario in lockstep, logged to ``log`` (in a worker process, the sink is
    inline: the worker is the parallelism)."""
    asyncio.run(run_lockstep(sc.config, sc.duration_s, log, scenario=sc, inline_sink=inline_sink))


def reproduce(
    out: Path,
    cfg: RigConfig | None = None,
    *,
    progress: Any = None,
    workers: int | None = None,
) -> dict[str, Any]:
    """Run the paper scenarios and write figures and numbers into ``out``.

    ``workers``: processes for the scenarios (default: one per core, at most one per
    scenario); 1 runs them one after another in this process."""
    cfg = cfg or RigConfig()
    names = (*GUST, *RATES)  # the 10 s runs first: the 3 s ones fill in behind them
    # All loaded first: a broken scenario file fails before any CPU is spent.
    scenarios = {name: load_scenario(scenario_dir() / f"{name}.toml", cfg) for name in names}
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(names)))
    result: dict[str, Any] = {}
    if n_workers == 1:
        result["fig2"] = fig2(cfg, out)
        fig3(cfg, out)
        for name in names:
            _run_scenario(scenarios[name], logs / f"{name}.mcap", False)
            if progress is not None:
                progress(name)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn")) as pool:
            futs: list[Future[None]] = [
                pool.submit(_run_scenario, scenarios[name], logs / f"{name}.mcap", True)
                for name in names
            ]
            cancel_on_failure(futs)
            result["fig2"] = fig2(cfg, out)
            fig3(cfg, out)
            for name, fut in zip(names, futs, strict=True):
                fut.result()
                if progress is not None:
                    progress(name)
    runs = {name: load_run(logs / f"{name}.mcap", name) for name in names}
    _overlay(
        [runs[n] for n in GUST], out, "fig4_gust_psi", "20 m/s gust response (Fig. 4)", psi=True
    )
    _overlay(
        [runs[n] for n in GUST],
        out,
        "fig5_gust_thrust",
        "20 m/s gust control effort (Fig. 5)",
        psi=False,
    )
    _overlay(
        [runs[n] for n in RATES],
        out,
        "fig6_rates_psi",
        "Ω(0) = [5, 5, 5], no wind (Fig. 6)",
        psi=True,
    )
    _overlay(
        [runs[n] for n in RATES],
        out,
        "fig7_rates_thrust",
        "Control effort, Ω(0) = [5, 5, 5] (Fig. 7)",
        psi=False,
    )
    summaries = {n: summarize(r) for n, r in runs.items()}
    g, gi = summaries["paper-gust"], summaries["paper-gust-noflow"]
    ru, rc, rp = (summaries[n] for n in RATES)
    t_max = cfg.plant.max_thrust_N
    result.update(
        {
            "runs": summaries,
            "gust": {
                "peak_error_deg_flow": g["peak_error_deg"],
                "peak_error_deg_inertial": gi["peak_error_deg"],
                "paper_error_deg_flow": 0.3,
                "paper_error_deg_inertial": 2.0,
                "rms_wind_error_m_s": g["rms_wind_error_m_s"],
                "saturated_equals_unsaturated": g["peak_error_deg"]
                == summaries["paper-gust-unsat"]["peak_error_deg"],
            },
            "rates": {
                "unsaturated_peak_demand_over_T_max": ru["peak_thrust_demand_N"] / t_max,
                "paper_demand_over_realisable": ">5",
                "peak_error_deg_clip": rc["peak_error_deg"],
                "peak_error_deg_prioritized": rp["peak_error_deg"],
                "peak_error_deg_unsaturated": ru["peak_error_deg"],
                "settle_time_s_clip": rc["settle_time_s"],
                "settle_time_s_prioritized": rp["settle_time_s"],
                "settle_time_s_unsaturated": ru["settle_time_s"],
            },
            "figures": sorted(str(p.name) for p in out.glob("*.png")),
        }
    )
    (out / "paper.json").write_text(json.dumps(result, indent=2))
    return result
