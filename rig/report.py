"""Run reports: figures like the paper's and a summary table, from one or more MCAP logs.

Figures (PNG): Ψ on a log scale, error angle, per-motor thrust with T0 and T_max, true and
estimated wind, and the Lemma 1 / Prop. 2 margins; several logs are overlaid on one figure.
The summary: peak and steady error, settling time, time saturated, RMS wind-estimate error.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from rig.cdr import CdrError
from rig.logcolumns import read_columns
from rig.logio import LogError, iter_messages, read_metadata
from rig.summary import SummaryTracker

FloatArray = np.ndarray[Any, np.dtype[np.float64]]


@dataclass(frozen=True, slots=True)
class RunData:
    """The controlled part (mode ACTIVE) of one run, as arrays. Times count from the first
    controlled tick (``t0_s`` in the log's time), so that runs overlay where their controllers
    took over: a lockstep run's t = 0 already is that tick; a live run's comes some time after
    its session started, when the operator (or the dry run's autopilot) gave the motors over."""

    name: str
    path: str
    t_s: FloatArray
    psi: FloatArray
    error_deg: FloatArray
    thrust_N: FloatArray  # (n, 4) sent to the ESCs
    thrust_demand_N: FloatArray  # (n, 4) before saturation
    saturated: np.ndarray[Any, np.dtype[np.bool_]]  # (n, 4)
    lemma1_slack_N: FloatArray
    prop2_slack_N: FloatArray
    wind_t_s: FloatArray
    wind_est_B: FloatArray  # (m, 3)
    wind_true_B: FloatArray  # (m, 3), NaN on hardware
    nominal_thrust_N: float
    max_thrust_N: float
    events: tuple[dict[str, Any], ...]
    t0_s: float = 0.0
    """The log time of the first controlled tick (events keep the log's times)."""


class _Span:
    """One ACTIVE span's series: lists as they are read message by message, arrays where
    they come from whole columns (:func:`_spans_from_columns`)."""

    def __init__(self) -> None:
        self.t: Any = []
        self.psi: Any = []
        self.err: Any = []
        self.thr: Any = []
        self.dem: Any = []
        self.sat: Any = []
        self.l1: Any = []
        self.p2: Any = []
        self.wt: Any = []
        self.we: Any = []
        self.wtrue: Any = []


def load_runs(path: str | Path, name: str | None = None) -> list[RunData]:
    """Read a flowrig log into arrays, one :class:`RunData` per span of ACTIVE ticks (works on
    truncated logs too). A dry run has one span; a session on the stand has one per ``go``
    (an ``idle`` or a stop ends it), and each is its own run: named ``NAME #k`` when there are
    several, its times and its settle time from its own first controlled tick."""
    p = Path(path)
    got = _spans_from_columns(p)
    spans, events = got if got is not None else _spans_from_messages(p)
    spans = [s for s in spans if min(len(s.t), len(s.thr)) > 0]
    if not spans:
        raise LogError(f"{p}: no controlled (ACTIVE) ticks in this log")
    T0, Tmax = 1.3, 2.4
    try:
        cfg = json.loads(read_metadata(p)["config"]["json"])
        T0, Tmax = cfg["plant"]["nominal_thrust_N"], cfg["plant"]["max_thrust_N"]
    except Exception:
        pass

    def arr(x: Sequence[Any], cols: int | None = None) -> FloatArray:
        a = np.asarray(x, dtype=float)
        if cols is not None and a.size == 0:
            a = a.reshape(0, cols)
        return a

    base = name or p.stem
    runs = []
    for k, sp in enumerate(spans, 1):
        n = min(len(sp.t), len(sp.thr))
        t0 = float(sp.t[0])
        runs.append(
            RunData(
                name=base if len(spans) == 1 else f"{base} #{k}",
                path=str(p),
                t_s=arr(sp.t[:n]) - t0,
                psi=arr(sp.psi[:n]),
                error_deg=arr(sp.err[:n]),
                thrust_N=arr(sp.thr[:n], 4),
                thrust_demand_N=arr(sp.dem[:n], 4),
                saturated=np.asarray(sp.sat[:n], dtype=bool).reshape(-1, 4),
                lemma1_slack_N=arr(sp.l1[:n]),
                prop2_slack_N=arr(sp.p2[:n]),
                wind_t_s=arr(sp.wt) - t0,
                wind_est_B=arr(sp.we, 3),
                wind_true_B=arr(sp.wtrue, 3),
                nominal_thrust_N=float(T0),
                max_thrust_N=float(Tmax),
                events=tuple(events),
                t0_s=t0,
            )
        )
    return runs


def _spans_from_messages(p: Path) -> tuple[list[_Span], list[dict[str, Any]]]:
    """The ACTIVE spans and the events of any log, message by message in file order."""
    spans: list[_Span] = []
    cur: _Span | None = None
    events = []
    for m in iter_messages(p, ["state", "control", "wind", "events"]):
        d = m.data
        if m.topic == "state":
            if d["mode"] == "ACTIVE":
                if cur is None:
                    cur = _Span()
                    spans.append(cur)
                cur.t.append(d["t_s"])
                cur.psi.append(d["psi"])
                cur.err.append(d["error_angle_deg"])
            else:
                cur = None
        elif m.topic == "control":
            if cur is not None:
                cur.thr.append(d["thrust_cmd_N"])
                cur.dem.append(d["thrust_demand_N"])
                cur.sat.append(d["saturated"])
                cur.l1.append(d["lemma1_slack_N"])
                cur.p2.append(d["prop2_slack_N"])
        elif m.topic == "wind":
            if cur is not None:
                cur.wt.append(d["t_s"])
                cur.we.append(d["wind_B_m_s"])
                cur.wtrue.append([math.nan if v is None else v for v in d["true_wind_B_m_s"]])
        elif m.topic == "events":
            events.append(d)
    return spans, events


class _StateRow(msgspec.Struct, gc=False):
    seq: int
    t_s: float
    psi: float | None
    error_angle_deg: float | None
    mode: str


class _ControlRow(msgspec.Struct, gc=False):
    seq: int
    thrust_cmd_N: tuple[float | None, ...]
    thrust_demand_N: tuple[float | None, ...]
    saturated: tuple[bool, ...]
    lemma1_slack_N: float | None
    prop2_slack_N: float | None


class _WindRow(msgspec.Struct, gc=False):
    seq: int
    t_s: float
    wind_B_m_s: tuple[float | None, ...]
    true_wind_B_m_s: tuple[float | None, ...]


_DECODERS: dict[str, Any] = {
    "state": msgspec.json.Decoder(list[_StateRow]).decode,
    "control": msgspec.json.Decoder(list[_ControlRow]).decode,
    "wind": msgspec.json.Decoder(list[_WindRow]).decode,
    "events": msgspec.json.decode,
}


def _spans_from_columns(p: Path) -> tuple[list[_Span], list[dict[str, Any]]] | None:
    """What :func:`_spans_from_messages` reads, from whole topics at once
    (:func:`rig.logcolumns.read_columns`): a tick's control and wind messages go with its
    state message by their ``seq``, as the loop puts them after it. None for a log this
    reader does not take (no complete indexes, other fields, a ``seq`` that does not rise).

    The series are cut out of the topics' columns: numpy arrays of a CDR log (no record is
    built), the records' values of a JSON one (None, JSON's NaN, becomes NaN either way).
    Built record by record, a 10-minute CDR log's report took 33 s and 1.3 GB."""
    try:
        cols = read_columns(p, tuple(_DECODERS), _DECODERS)  # LogError if there is no file
    except (msgspec.ValidationError, msgspec.DecodeError, CdrError):
        return None  # read message by message: its errors name the channel
    if cols is None:
        return None

    def col(topic: str, name: str, dtype: Any = float) -> Any:
        return np.asarray(cols[topic].column(name), dtype=dtype)

    seqs = col("state", "seq", np.int64)
    if seqs.size > 1 and not bool(np.all(seqs[1:] > seqs[:-1])):
        return None
    mode = cols["state"].column("mode")
    active = np.fromiter((m == "ACTIVE" for m in mode), dtype=bool, count=len(mode))
    starts = active & ~np.concatenate(([False], active[:-1]))
    span_of = np.where(active, np.cumsum(starts) - 1, -1)
    spans = [_Span() for _ in range(int(starts.sum()))]

    def owners(topic: str) -> Any:
        """The span of each message: that of the state message with its seq (-1: none)."""
        s = col(topic, "seq", np.int64)
        if not len(seqs):
            return np.full(len(s), -1)
        at = np.minimum(np.searchsorted(seqs, s), len(seqs) - 1)
        return np.where(seqs[at] == s, span_of[at], -1)

    t, psi, err = col("state", "t_s"), col("state", "psi"), col("state", "error_angle_deg")
    of_control = owners("control")
    thr, dem = col("control", "thrust_cmd_N"), col("control", "thrust_demand_N")
    sat = col("control", "saturated", bool)
    l1, p2 = col("control", "lemma1_slack_N"), col("control", "prop2_slack_N")
    of_wind = owners("wind")
    wt, we = col("wind", "t_s"), col("wind", "wind_B_m_s")
    wtrue = col("wind", "true_wind_B_m_s")
    for k, sp in enumerate(spans):
        at = span_of == k
        sp.t, sp.psi, sp.err = t[at], psi[at], err[at]
        at = of_control == k
        sp.thr, sp.dem, sp.sat, sp.l1, sp.p2 = thr[at], dem[at], sat[at], l1[at], p2[at]
        at = of_wind == k
        sp.wt, sp.we, sp.wtrue = wt[at], we[at], wtrue[at]
    return spans, list(cols["events"].recs)


def load_run(path: str | Path, name: str | None = None) -> RunData:
    """The first span of ACTIVE ticks of a log (:func:`load_runs`); a dry run has only one."""
    return load_runs(path, name)[0]


def summarize(run: RunData) -> dict[str, Any]:
    """Peak and steady error, settling time, time saturated, RMS wind-estimate error."""
    tracker = SummaryTracker()
    for t, e in zip(run.t_s.tolist(), run.error_deg.tolist(), strict=True):
        tracker.add(t, e)
    dt = float(np.median(np.diff(run.t_s))) if len(run.t_s) > 1 else 0.0
    settle = tracker.settle_time_s()
    out: dict[str, Any] = {
        "name": run.name,
        "log": run.path,
        "duration_s": float(run.t_s[-1] - run.t_s[0] + dt),
        "ticks": len(run.t_s),
        "peak_error_deg": float(run.error_deg.max()),
        "steady_error_deg": tracker.steady_error_deg(),
        "settle_time_s": settle if math.isfinite(settle) else None,
        "time_saturated_s": float(run.saturated.any(axis=1).sum() * dt),
        "peak_thrust_demand_N": float(run.thrust_demand_N.max()),
        "min_lemma1_slack_N": float(run.lemma1_slack_N.min()),
        "min_prop2_slack_N": float(run.prop2_slack_N.min()),
        "rms_wind_error_m_s": None,
    }
    # Over the ticks that have the truth: all of a lockstep run's, nearly all of a real-time
    # dry run's (its twin's truth reads NaN while stale), none on hardware.
    known = np.isfinite(run.wind_true_B).all(axis=1) if len(run.wind_t_s) else np.zeros(0, bool)
    if known.any():
        e = run.wind_est_B[known, :2] - run.wind_true_B[known, :2]  # in-plane: the probes' view
        out["rms_wind_error_m_s"] = float(np.sqrt((e * e).sum(axis=1).mean()))
    return out


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int) -> list[Any]:
    """A colour for each of ``n`` runs, all different: matplotlib's ten for up to ten runs (the
    default), its twenty paired ones for up to twenty, then ``n`` along the turbo colour map."""
    from matplotlib import colormaps

    if n <= 20:
        listed = colormaps["tab10" if n <= 10 else "tab20"]
        return [listed(i) for i in range(n)]  # a listed map's i-th colour
    cmap = colormaps["turbo"]
    return [cmap(x) for x in np.linspace(0.05, 0.95, n).tolist()]


def plot_runs(runs: Sequence[RunData], out_dir: Path, prefix: str = "") -> list[Path]:
    """Write the figures for ``runs`` (overlaid) into ``out_dir``; returns the paths."""
    plt = _pyplot()
    from cycler import cycler

    # Every run the same colour in every figure, and no two runs alike however many there are
    # (the default cycle repeats after ten: an experiment's matrix can have more).
    with plt.rc_context({"axes.prop_cycle": cycler(color=_colours(max(1, len(runs))))}):
        return _plot_runs(plt, runs, out_dir, prefix)


def _plot_runs(plt: Any, runs: Sequence[RunData], out_dir: Path, prefix: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out_dir / f"{prefix}{name}.png"
        fig.tight_layout()
        # "tight": the figure grows to hold a legend placed beside the axes (_legend)
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(8, 4))
    for r in runs:
        ax.semilogy(*_for_plot(r.t_s, np.maximum(r.psi, 1e-16)), label=r.name, lw=1.2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("Ψ(R, R_d)")
    ax.set_title("Configuration error (Eq. 4)")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, 8)
    save(fig, "psi")

    fig, ax = plt.subplots(figsize=(8, 4))
    for r in runs:
        ax.plot(*_for_plot(r.t_s, r.error_deg), label=r.name, lw=1.2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error angle [deg]")
    ax.grid(True, alpha=0.3)
    _legend(ax, 8)
    save(fig, "error")

    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for j, ax in enumerate(axes.flat):
        for r in runs:
            ax.plot(*_for_plot(r.t_s, r.thrust_N[:, j]), label=r.name, lw=1.0)
        r0 = runs[0]
        ax.axhline(r0.max_thrust_N, color="k", ls="--", lw=0.8, label="T_max")
        ax.axhline(r0.nominal_thrust_N, color="0.5", ls=":", lw=0.8, label="T0")
        ax.set_title(f"motor {j + 1}")
        ax.set_ylabel("thrust [N]")
        ax.grid(True, alpha=0.3)
    axes[1, 0].set_xlabel("t [s]")
    axes[1, 1].set_xlabel("t [s]")
    _legend(axes[0, 0], 7, beside=axes[0, 1])
    save(fig, "thrust")

    if any(len(r.wind_t_s) for r in runs):
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for i, ax in enumerate(axes):
            drawn_truth = False
            for r in runs:
                if not len(r.wind_t_s):
                    continue
                ax.plot(
                    *_for_plot(r.wind_t_s, r.wind_est_B[:, i]), label=f"{r.name} estimate", lw=1.0
                )
                if not drawn_truth and np.isfinite(r.wind_true_B[:, i]).any():
                    ax.plot(
                        *_for_plot(r.wind_t_s, r.wind_true_B[:, i]), "k--", lw=1.0, label="true"
                    )
                    drawn_truth = True
            ax.set_ylabel(f"wind b{i + 1} [m/s]")
            ax.grid(True, alpha=0.3)
        axes[1].set_xlabel("t [s]")
        _legend(axes[0], 7)
        save(fig, "wind")

    fig, ax = plt.subplots(figsize=(8, 4))
    for r in runs:
        (line,) = ax.plot(*_for_plot(r.t_s, r.lemma1_slack_N), label=f"{r.name} Lemma 1", lw=1.0)
        # a run's two margins in one colour, told apart by the line style
        ax.plot(
            *_for_plot(r.t_s, r.prop2_slack_N),
            ls="--",
            color=line.get_color(),
            label=f"{r.name} Prop. 2",
            lw=1.0,
        )
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("slack [N]")
    ax.set_title("Margins: Lemma 1 (Eq. 19) and Prop. 2 (Eq. 24)")
    ax.grid(True, alpha=0.3)
    _legend(ax, 7)
    save(fig, "margins")
    return paths


# A curve longer than this is drawn as its envelope (_for_plot): the minimum and the maximum
# of each of PLOT_BINS runs of samples, in their order. A figure is about 1000 pixels wide:
# two bins a pixel column keep every peak and trough the full curve shows there.
PLOT_BINS = 2000
PLOT_FULL_MAX = 10 * PLOT_BINS


def _for_plot(t: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(t, y)`` to draw: as they are up to PLOT_FULL_MAX samples (a 25 s run at 800 Hz),
    else the envelope. A 10-minute log's five figures took 16.8 s with every sample drawn.
    NaN (a value the log did not have) is kept where a bin is all NaN, a gap as before."""
    n = len(t)
    if n <= PLOT_FULL_MAX:
        return t, y
    size = -(-n // PLOT_BINS)  # samples a bin
    pad = PLOT_BINS * size - n
    lo = np.concatenate((np.where(np.isnan(y), np.inf, y), np.full(pad, np.inf)))
    hi = np.concatenate((np.where(np.isnan(y), -np.inf, y), np.full(pad, -np.inf)))
    base = np.arange(PLOT_BINS) * size
    i_lo = base + lo.reshape(PLOT_BINS, size).argmin(axis=1)
    i_hi = base + hi.reshape(PLOT_BINS, size).argmax(axis=1)
    at = np.sort(np.stack((i_lo, i_hi), axis=1), axis=1).reshape(-1)
    at = np.unique(at[at < n])  # a bin's one index when its minimum is its maximum
    return t[at], y[at]


# Entries a legend may have inside the axes; more go beside them, where they hide no curve.
_LEGEND_INSIDE = 4
_LEGEND_ROWS = 16  # entries a column beside the axes holds


def _legend(ax: Any, fontsize: int, beside: Any = None) -> None:
    """The legend of ``ax``'s curves: inside it, where it hides the least, for a few entries;
    for more (an experiment's matrix of runs), right of ``beside`` (default ``ax``), where it
    hides no curve."""
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) <= _LEGEND_INSIDE:
        ax.legend(handles, labels, fontsize=fontsize)
        return
    (beside or ax).legend(
        handles,
        labels,
        fontsize=fontsize,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0.0,
        ncols=1 + (len(handles) - 1) // _LEGEND_ROWS,  # no taller than the figure
    )


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    cols = [
        ("name", "run", "{}"),
        ("peak_error_deg", "peak [deg]", "{:.4f}"),
        ("steady_error_deg", "steady [deg]", "{:.4f}"),
        ("settle_time_s", "settle [s]", "{:.3f}"),
        ("time_saturated_s", "saturated [s]", "{:.3f}"),
        ("rms_wind_error_m_s", "wind RMS [m/s]", "{:.3f}"),
    ]
    cells = [[h for _, h, _ in cols]]
    for r in rows:
        cells.append(["-" if r.get(k) is None else f.format(r[k]) for k, _, f in cols])
    widths = [max(len(c[i]) for c in cells) for i in range(len(cols))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(cols))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def report(logs: Sequence[str | Path], out_dir: Path) -> dict[str, Any]:
    """Figures and summary of ``logs`` in ``out_dir``: returns the summary (also summary.json)."""
    runs = [r for p in logs for r in load_runs(p)]
    rows = [summarize(r) for r in runs]
    figs = plot_runs(runs, out_dir)
    result = {"runs": rows, "figures": [str(f) for f in figs]}
    (out_dir / "summary.json").write_text(json.dumps(result, indent=2))
    (out_dir / "summary.txt").write_text(format_table(rows) + "\n")
    return result
