"""Scenario files: a dry run's duration, seed, initial condition, overrides and schedule.

A scenario is TOML layered over the rig configuration::

    duration_s = 10.0
    seed = 1
    [initial]                 # R(0) and Ω(0) (sim.initial)
    [controller]              # overrides of [controller]
    [sensors]                 # overrides of [sensors], e.g. ideal = true
    [wind.steady] / [[wind.gust]] / [wind.dryden] / [wind.csv]   # replaces [wind] parts
    [estimator] [supervisor] [plant] [devices.*]   # overrides, as in rig.toml
    [[setpoint]]              # scheduled R_d steps: t_s, axis_angle_deg
    [[fault]]                 # scheduled twin faults (see rig.faults)

Unknown keys are errors that name the key; values are checked by the same rules as rig.toml.
Tables merge key by key into the configuration; arrays of tables (``[[wind.gust]]``) replace.
"""

from __future__ import annotations

import copy
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError
from rig import schema
from rig.config import RigConfig, from_dict, to_dict
from sim.stand import InitialCondition

_OVERRIDE_SECTIONS = (
    "controller",
    "sensors",
    "wind",
    "estimator",
    "supervisor",
    "plant",
    "devices",
    "loop",
)


@dataclass(frozen=True, slots=True)
class SetpointStep:
    t_s: float = field(metadata={"unit": "s", "doc": "time of the step (from release)", "ge": 0.0})
    axis_angle_deg: tuple[float, ...] = field(
        default=(0.0, 0.0, 1.0, 0.0),
        metadata={"unit": "(-, -, -, deg)", "doc": "new R_d as axis (x, y, z) and angle"},
    )

    def __post_init__(self) -> None:
        InitialCondition(axis_angle_deg=self.axis_angle_deg)


@dataclass(frozen=True, slots=True)
class FaultStep:
    t_s: float = field(
        metadata={"unit": "s", "doc": "when the fault starts (from release)", "ge": 0.0}
    )
    device: str = field(
        metadata={
            "unit": "",
            "doc": "imu | probes | probe:<name> | escs | esc:<index> | bus | loop | stand",
        }
    )
    kind: str = field(metadata={"unit": "", "doc": "fault kind, see docs/faults.md"})
    duration_s: float = field(
        default=math.inf, metadata={"unit": "s", "doc": "how long; inf: to the end", "gt": 0.0}
    )
    value: float = field(
        default=1.0, metadata={"unit": "", "doc": "intensity (probability, steps, …)"}
    )

    def __post_init__(self) -> None:
        ok = self.device in ("imu", "probes", "escs", "bus", "loop", "stand") or (
            self.device.startswith(("probe:", "esc:"))
        )
        if not ok:
            raise ValueError(
                "device: must be imu, probes, probe:<name>, escs, esc:<index>, bus, loop or"
                f" stand, got {self.device!r}"
            )


@dataclass(frozen=True, slots=True)
class Scenario:
    config: RigConfig
    duration_s: float
    setpoints: tuple[SetpointStep, ...]
    faults: tuple[FaultStep, ...]
    source: str


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _translate(msg: str) -> str:
    """Config key paths back to the scenario's own names."""
    for a, b in (("sim.initial", "initial"), ("sim.seed", "seed")):
        if msg.startswith(a):
            return b + msg[len(a) :]
    return msg


def scenario_from_dict(
    data: dict[str, Any], base: RigConfig, source: str = "(scenario)"
) -> Scenario:
    known = {
        "duration_s",
        "seed",
        "initial",
        "setpoint",
        "fault",
        "description",
        *_OVERRIDE_SECTIONS,
    }
    for key in data:
        if key not in known:
            raise ConfigError(f"{key}: unknown scenario key; valid: {', '.join(sorted(known))}")
    if "duration_s" not in data:
        raise ConfigError("duration_s: missing (required)")
    duration = schema.convert(float, data["duration_s"], "duration_s")
    if not duration > 0.0:
        raise ConfigError(f"duration_s: must be > 0, got {duration:g}")
    cfg_dict = to_dict(base)
    # The wind of a scenario is its own: it replaces the configuration's wind entirely.
    if "wind" in data:
        cfg_dict["wind"] = {}
    if cfg_dict.get("wind", {}).get("csv", 0) is None:
        cfg_dict["wind"].pop("csv")
    over: dict[str, Any] = {k: data[k] for k in _OVERRIDE_SECTIONS if k in data}
    # A device whose driver the scenario changes takes that driver's own options, not a merge
    # with the other driver's.
    for role, table in (data.get("devices") or {}).items():
        base_dev = cfg_dict.get("devices", {}).get(role, {})
        if isinstance(table, dict) and table.get("driver", base_dev.get("driver")) != base_dev.get(
            "driver"
        ):
            cfg_dict["devices"][role] = {}
    sim_over: dict[str, Any] = {}
    if "seed" in data:
        sim_over["seed"] = data["seed"]
    if "initial" in data:
        # A scenario states its initial condition in full (defaults: level, at rest).
        cfg_dict["sim"]["initial"] = {}
        sim_over["initial"] = data["initial"]
    if sim_over:
        over["sim"] = sim_over
    try:
        cfg = from_dict(_merge(cfg_dict, over), source=base.source)
    except ConfigError as err:
        raise ConfigError(_translate(str(err))) from err
    setpoints = data.get("setpoint", [])
    faults = data.get("fault", [])
    if not isinstance(setpoints, list) or not isinstance(faults, list):
        raise ConfigError("setpoint, fault: must be arrays of tables ([[setpoint]], [[fault]])")
    sp = tuple(schema.load(SetpointStep, s, f"setpoint[{i}]") for i, s in enumerate(setpoints))
    fs = tuple(schema.load(FaultStep, f, f"fault[{i}]") for i, f in enumerate(faults))
    if any(b.t_s < a.t_s for a, b in itertools.pairwise(sp)):
        raise ConfigError("setpoint: steps must be in time order")
    return Scenario(cfg, duration, sp, tuple(sorted(fs, key=lambda f: f.t_s)), source)


def load_scenario(path: str | Path, base: RigConfig) -> Scenario:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: scenario file not found") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    try:
        return scenario_from_dict(data, base, str(p))
    except ConfigError as err:
        raise ConfigError(f"{p}: {err}") from err
