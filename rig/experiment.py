"""Experiments: a matrix of scenario variants run in lockstep across the machine's cores.

An experiment file::

    name = "flow-vs-saturation"
    scenario = "../scenarios/paper-gust.toml"   # the base (relative to this file)
    workers = 0                                  # 0: one per core
    [matrix]                                     # every combination is one run
    "controller.flow_sensing" = [true, false]
    "controller.saturation" = ["clip", "prioritized"]
    "wind.gust[0].amplitude_m_s" = [10.0, 20.0]

Keys are paths into the scenario (tables by name, arrays of tables by ``[index]``). Each run
writes its log; the experiment writes a report over all of them (figures overlaid, summary
table with the matrix values as columns) into the output directory.
"""

from __future__ import annotations

import asyncio
import copy
import itertools
import json
import os
import re
import time
import tomllib
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError
from rig.config import RigConfig, load_config

_INDEX = re.compile(r"^(\w+)\[(\d+)\]$")


@dataclass(frozen=True, slots=True)
class Variant:
    name: str
    values: dict[str, Any]
    scenario: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Experiment:
    name: str
    variants: tuple[Variant, ...]
    workers: int
    source: str
    base_dir: Path


def _set(doc: dict[str, Any], path: str, value: Any) -> None:
    parts = path.split(".")
    node: Any = doc
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        m = _INDEX.match(part)
        if m:
            key, idx = m.group(1), int(m.group(2))
            arr = node.get(key) if isinstance(node, dict) else None
            if not isinstance(arr, list) or idx >= len(arr):
                raise ConfigError(f"matrix.{path}: the scenario has no {key}[{idx}]")
            if last:
                arr[idx] = value
            else:
                node = arr[idx]
        elif last:
            if not isinstance(node, dict):
                raise ConfigError(f"matrix.{path}: {'.'.join(parts[:i])} is not a table")
            node[part] = value
        else:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"matrix.{path}: {part} is not a table")


def _slug(v: Any) -> str:
    s = str(v).lower().replace(".", "p").replace("-", "m")
    return re.sub(r"[^a-z0-9p]+", "", s) or "x"


def load_experiment(path: str | Path) -> Experiment:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: experiment file not found") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    known = {"name", "scenario", "workers", "matrix", "duration_s"}
    for k in data:
        if k not in known:
            raise ConfigError(f"{p}: {k}: unknown key; valid: {', '.join(sorted(known))}")
    if "scenario" not in data or not isinstance(data["scenario"], str):
        raise ConfigError(f"{p}: scenario: missing (the base scenario file)")
    base_path = (p.parent / data["scenario"]).resolve()
    try:
        base = tomllib.loads(base_path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: scenario: {base_path} not found") from err
    if "duration_s" in data:
        base["duration_s"] = data["duration_s"]
    matrix = data.get("matrix", {})
    if not isinstance(matrix, dict) or not all(isinstance(v, list) and v for v in matrix.values()):
        raise ConfigError(f"{p}: matrix: each key needs a non-empty list of values")
    workers = data.get("workers", 0)
    if not isinstance(workers, int) or workers < 0:
        raise ConfigError(f"{p}: workers: must be an integer >= 0, got {workers!r}")
    keys = list(matrix)
    variants = []
    for combo in itertools.product(*(matrix[k] for k in keys)):
        doc = copy.deepcopy(base)
        values = dict(zip(keys, combo, strict=True))
        for k, v in values.items():
            _set(doc, k, v)
        name = "-".join(f"{k.split('.')[-1]}_{_slug(v)}" for k, v in values.items()) or "base"
        variants.append(Variant(name, values, doc))
    name = str(data.get("name", p.stem))
    return Experiment(name, tuple(variants), workers, str(p), base_path.parent)


def _run_one(cfg_path: str | None, variant: Variant, log: str) -> dict[str, Any]:
    """One run in a worker process (records in-process: the worker is the parallelism)."""
    from rig.dryrun import run_lockstep
    from rig.scenario import scenario_from_dict

    cfg = load_config(cfg_path) if cfg_path else RigConfig()
    sc = scenario_from_dict(variant.scenario, cfg, variant.name)
    s = asyncio.run(
        run_lockstep(sc.config, sc.duration_s, Path(log), scenario=sc, inline_sink=True)
    )
    return s.as_dict()


def cancel_on_failure(futs: Sequence[Future[Any]]) -> None:
    """When one of ``futs`` fails, cancel those not yet started: a batch with a broken run
    ends after the runs already going, not after all of them."""

    def done(fut: Future[Any]) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            for other in futs:
                other.cancel()

    for fut in futs:
        fut.add_done_callback(done)


def run_experiment(
    exp: Experiment, out: Path, cfg_path: str | None, *, progress: bool = True
) -> dict[str, Any]:
    """Validate every variant, run them across cores, write the logs and a report."""
    from rig.report import format_table, report
    from rig.scenario import scenario_from_dict

    cfg = load_config(cfg_path) if cfg_path else RigConfig()
    for v in exp.variants:  # fail before spending any CPU
        try:
            scenario_from_dict(v.scenario, cfg, v.name)
        except ConfigError as err:
            raise ConfigError(f"{exp.source}: variant {v.name}: {err}") from err
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    workers = exp.workers or os.cpu_count() or 1
    results: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    bar = _Progress(len(exp.variants), enabled=progress)
    import multiprocessing as mp

    with ProcessPoolExecutor(
        max_workers=min(workers, len(exp.variants)), mp_context=mp.get_context("spawn")
    ) as pool:
        futs = {
            pool.submit(_run_one, cfg_path, v, str(logs / f"{v.name}.mcap")): v
            for v in exp.variants
        }
        cancel_on_failure(list(futs))
        for fut in as_completed(futs):
            v = futs[fut]
            results[v.name] = fut.result()
            bar.step(v.name)
    bar.close()
    rep = report([logs / f"{v.name}.mcap" for v in exp.variants], out)
    for row, v in zip(rep["runs"], exp.variants, strict=True):
        row.update({f"matrix.{k}": val for k, val in v.values.items()})
    summary = {
        "experiment": exp.name,
        "variants": len(exp.variants),
        "workers": workers,
        "wall_s": time.perf_counter() - t0,
        "runs": rep["runs"],
        "figures": rep["figures"],
    }
    (out / "experiment.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.txt").write_text(format_table(rep["runs"]) + "\n")
    return summary


class _Progress:
    """A one-line progress bar on stderr (rich, which Textual brings along)."""

    def __init__(self, total: int, *, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, 0, enabled
        self._p: Any = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self._p = Progress(
                TextColumn("[bold]runs"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.description}"),
                transient=False,
            )
            self._p.start()
            self._task = self._p.add_task("", total=total)

    def step(self, name: str) -> None:
        self.done += 1
        if self._p is not None:
            self._p.update(self._task, advance=1, description=name)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
