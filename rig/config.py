"""rig.toml -> typed, frozen configuration.

Every section is a frozen dataclass whose fields document their unit and bounds (see
:mod:`rig.schema`). A missing file section takes its defaults; the defaults are exactly the
shipped ``rig.toml`` (a test keeps the two equal), so running without any file is a dry run.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from control.estimator import EstimatorParams
from control.geometric import ControllerParams
from drivers.errors import ConfigError
from drivers.registry import driver_class
from drivers.twins import TwinFaults
from rig import schema
from rig.bus import BusConfig
from rig.calibration import CalibrationConfig
from rig.messages import DEFAULT_TF_RATE_HZ
from rig.supervisor import SupervisorLimits
from sim.params import StandParams
from sim.sensors import SensorsConfig
from sim.stand import InitialCondition
from sim.wind import WindConfig


@dataclass(frozen=True, slots=True)
class RigSection:
    id: str = field(
        default="stand1", metadata={"unit": "", "doc": "rig id: Zenoh keys are rig/<id>/..."}
    )
    description: str = field(
        default="3-DOF attitude stand, Craig & Paley DSCC 2017",
        metadata={"unit": "", "doc": "free text for logs"},
    )

    def __post_init__(self) -> None:
        if not self.id or not all(c.isalnum() or c in "-_" for c in self.id):
            raise ValueError(f"id: must be letters, digits, '-' or '_', got {self.id!r}")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    rate_hz: float = field(
        default=800.0,
        metadata={
            "unit": "Hz",
            "doc": "control rate; one tick per IMU sample",
            "gt": 0.0,
            "le": 2000.0,
        },
    )
    realtime_priority: int = field(
        default=0,
        metadata={
            "unit": "-",
            "doc": "SCHED_FIFO priority (1-99) of the control process (a real-time dry "
            "run's twin runs one below it); 0 = ordinary scheduling. Needs root or "
            "CAP_SYS_NICE; 50 is a sensible value on the stand's computer (docs/operating.md)",
            "ge": 0,
            "le": 99,
        },
    )
    lock_memory: bool = field(
        default=True,
        metadata={
            "unit": "-",
            "doc": "with realtime_priority > 0, lock the real-time processes' pages in RAM "
            "(mlockall) once loaded, so the loop never waits for the disk to read back a page "
            "(needs root, CAP_IPC_LOCK or RLIMIT_MEMLOCK above about 600 MB); ignored when "
            "realtime_priority = 0",
        },
    )
    keep_cpus_awake: bool = field(
        default=False,
        metadata={
            "unit": "-",
            "doc": "with realtime_priority > 0, ask the kernel to keep idle CPUs out of sleep "
            "states while the loop runs (a CPU latency request of 0 us on /dev/cpu_dma_latency), "
            "so a frame's arrival does not wait for a CPU to wake; needs root; ignored when "
            "realtime_priority = 0. Off by default: on a virtual machine whose host caps its CPU "
            "time the polling CPUs spend it (docs/operating.md)",
        },
    )


@dataclass(frozen=True, slots=True)
class SetpointConfig:
    axis_angle_deg: tuple[float, ...] = field(
        default=(0.0, 0.0, 1.0, 0.0),
        metadata={
            "unit": "(-, -, -, deg)",
            "doc": "desired attitude R_d as axis (x, y, z) and angle",
        },
    )

    def __post_init__(self) -> None:
        InitialCondition(axis_angle_deg=self.axis_angle_deg)  # same checks


PLANT_CORES = ("python", "compiled")
"""Values of ``sim.plant_core``: the simulated stand of dry runs in pure Python, or in the
compiled kernels of :mod:`sim.fast` (:class:`sim.fast.CompiledStand`)."""


@dataclass(frozen=True, slots=True)
class SimConfig:
    seed: int = field(
        default=1, metadata={"unit": "", "doc": "seed of every random source", "ge": 0}
    )
    substeps: int = field(
        default=1, metadata={"unit": "", "doc": "plant steps per control tick", "ge": 1, "le": 100}
    )
    rotor_model: str = field(
        default="bemt",
        metadata={
            "unit": "",
            "doc": "bemt: blade-element rotors with inflow and flapping; static: T = k ω²",
            "choices": ("bemt", "static"),
        },
    )
    plant_core: str = field(
        default="python",
        metadata={
            "unit": "",
            "doc": "dry runs' plant: python (sim.stand.Stand); compiled: motor lag, rotors and "
            "plant step in numba kernels (sim.fast)",
            "choices": PLANT_CORES,
        },
    )
    warmup_s: float = field(
        default=0.3,
        metadata={
            "unit": "s",
            "doc": "stand held before release: preflight, probe zeroing, arming",
            "ge": 0.05,
            "le": 10.0,
        },
    )
    initial: InitialCondition = field(
        default_factory=lambda: InitialCondition(
            axis_angle_deg=(1.0, 1.0, 0.0, 30.0), omega_B_rad_s=(1.0, -1.0, 0.5)
        ),
        metadata={"unit": "", "doc": "initial attitude and rate of the simulated stand"},
    )


@dataclass(frozen=True, slots=True)
class ProbeGeometry:
    name: str = field(default="fore", metadata={"unit": "", "doc": "probe name"})
    direction_B: tuple[float, ...] = field(
        default=(1.0, 0.0, 0.0),
        metadata={"unit": "", "doc": "body-frame direction the probe faces (normalised on load)"},
    )
    position_B_m: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.05), metadata={"unit": "m", "doc": "body-frame position of the ports"}
    )
    coefficient: float = field(
        default=1.0,
        metadata={"unit": "", "doc": "calibration C in dp = ½ρC v|v|", "gt": 0.0, "le": 10.0},
    )
    node_id: int = field(
        default=20,
        metadata={"unit": "", "doc": "DroneCAN node id of the probe", "ge": 1, "le": 127},
    )

    def __post_init__(self) -> None:
        if len(self.direction_B) != 3 or math.hypot(*self.direction_B) < 1e-9:
            raise ValueError(
                f"direction_B: must be a non-zero 3-vector, got {list(self.direction_B)}"
            )
        if len(self.position_B_m) != 3:
            raise ValueError(f"position_B_m: must be a 3-vector, got {list(self.position_B_m)}")
        n = math.hypot(*self.direction_B)
        object.__setattr__(self, "direction_B", tuple(d / n for d in self.direction_B))


def _default_probes() -> tuple[ProbeGeometry, ...]:
    return (
        ProbeGeometry("fore", (1.0, 0.0, 0.0), (0.0, 0.0, 0.05), 1.0, 20),
        ProbeGeometry("aft", (-1.0, 0.0, 0.0), (0.0, 0.0, 0.05), 1.0, 21),
        ProbeGeometry("left", (0.0, 1.0, 0.0), (0.0, 0.0, 0.05), 1.0, 22),
        ProbeGeometry("right", (0.0, -1.0, 0.0), (0.0, 0.0, 0.05), 1.0, 23),
    )


@dataclass(frozen=True, slots=True)
class DeviceSpec:
    """One device role: the registered driver name and that driver's own options."""

    driver: str
    options: Any


# The defaults are the real drivers pointed at their wire twins ("twin" port and interface),
# so that a dry run on the defaults runs the real driver code on the real bytes.
_DEFAULT_DRIVERS = {"imu": "vectornav", "probes": "dronecan", "escs": "dronecan"}


def _default_device(role: str) -> DeviceSpec:
    name = _DEFAULT_DRIVERS[role]
    cls = driver_class(role, name)
    return DeviceSpec(name, cls.Config())  # type: ignore[attr-defined]


@dataclass(frozen=True, slots=True)
class DevicesConfig:
    imu: DeviceSpec = field(default_factory=lambda: _default_device("imu"))
    probes: DeviceSpec = field(default_factory=lambda: _default_device("probes"))
    escs: DeviceSpec = field(default_factory=lambda: _default_device("escs"))


@dataclass(frozen=True, slots=True)
class LogConfig:
    enabled: bool = field(default=True, metadata={"unit": "", "doc": "record an MCAP log"})
    dir: str = field(
        default="logs", metadata={"unit": "", "doc": "directory for logs (relative: to the cwd)"}
    )
    raw_frames: bool = field(
        default=True,
        metadata={
            "unit": "",
            "doc": "also record the raw serial bytes and CAN frames (raw_imu, raw_can)",
        },
    )
    chunk_size_bytes: int = field(
        default=65536,
        metadata={
            "unit": "B",
            "doc": "MCAP chunk size; bounds what a killed process loses",
            "ge": 1024,
        },
    )
    encoding: str = field(
        default="cdr",
        metadata={
            "unit": "",
            "doc": "payloads of the high-rate topics (imu, state, control, wind, probes, esc,"
            " loop): cdr (ROS 2's binary encoding, ros2msg schemas: 0.37x the bytes of JSON,"
            " written and read in a fraction of the time), or json; Foxglove reads both",
            "choices": ("json", "cdr"),
        },
    )
    tf_rate_hz: float = field(
        default=DEFAULT_TF_RATE_HZ,
        metadata={
            "unit": "Hz",
            "doc": "rate of the /tf frame transforms for Foxglove's 3D panel (the state topic"
            " has every sample's attitude); 0 = none",
            "ge": 0.0,
        },
    )


@dataclass(frozen=True, slots=True)
class RigConfig:
    rig: RigSection = field(default_factory=RigSection)
    loop: LoopConfig = field(default_factory=LoopConfig)
    plant: StandParams = field(default_factory=StandParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    setpoint: SetpointConfig = field(default_factory=SetpointConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    twins: TwinFaults = field(default_factory=TwinFaults)
    probe: tuple[ProbeGeometry, ...] = field(default_factory=_default_probes)
    devices: DevicesConfig = field(default_factory=DevicesConfig)
    supervisor: SupervisorLimits = field(default_factory=SupervisorLimits)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    log: LogConfig = field(default_factory=LogConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    source: str = field(default="(defaults)", metadata={"unit": "", "doc": "where this came from"})


_SECTIONS: dict[str, Any] = {
    "rig": RigSection,
    "loop": LoopConfig,
    "plant": StandParams,
    "controller": ControllerParams,
    "estimator": EstimatorParams,
    "setpoint": SetpointConfig,
    "sim": SimConfig,
    "wind": WindConfig,
    "sensors": SensorsConfig,
    "twins": TwinFaults,
    "supervisor": SupervisorLimits,
    "calibration": CalibrationConfig,
    "log": LogConfig,
    "bus": BusConfig,
}


def _load_device(role: str, data: Any) -> DeviceSpec:
    path = f"devices.{role}"
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a table, got {data!r}")
    if "driver" not in data:
        raise ConfigError(f"{path}.driver: missing (required)")
    name = data["driver"]
    if not isinstance(name, str):
        raise ConfigError(f"{path}.driver: must be a string, got {name!r}")
    cls = driver_class(role, name)
    options = {k: v for k, v in data.items() if k != "driver"}
    return DeviceSpec(name, schema.load(cls.Config, options, path))  # type: ignore[attr-defined]


def from_dict(data: dict[str, Any], source: str = "(dict)") -> RigConfig:
    """Validate a parsed TOML document into a :class:`RigConfig`."""
    known = [*_SECTIONS, "probe", "devices"]
    for key in data:
        if key not in known:
            raise ConfigError(
                f"{schema.show_key(key)}: unknown section; valid sections: {', '.join(known)}"
            )
    kwargs: dict[str, Any] = {"source": source}
    for key, cls in _SECTIONS.items():
        if key in data:
            if not isinstance(data[key], dict):
                raise ConfigError(f"{key}: must be a table, got {data[key]!r}")
            kwargs[key] = schema.load(cls, data[key], key)
    if "probe" in data:
        probes = data["probe"]
        if not isinstance(probes, list) or not all(isinstance(p, dict) for p in probes):
            raise ConfigError("probe: must be an array of tables ([[probe]])")
        kwargs["probe"] = tuple(
            schema.load(ProbeGeometry, p, f"probe[{i}]") for i, p in enumerate(probes)
        )
        names = [p.name for p in kwargs["probe"]]
        if len(set(names)) != len(names):
            raise ConfigError(f"probe: names must be unique, got {names}")
        nodes = [p.node_id for p in kwargs["probe"]]
        if len(set(nodes)) != len(nodes):
            raise ConfigError(f"probe: node_id values must be unique, got {nodes}")
    if "devices" in data:
        dev = data["devices"]
        if not isinstance(dev, dict):
            raise ConfigError("devices: must be a table")
        for key in dev:
            if key not in ("imu", "probes", "escs"):
                raise ConfigError(
                    f"devices.{schema.show_key(key)}: unknown device role; valid: imu, probes, escs"
                )
        kwargs["devices"] = DevicesConfig(
            **{
                role: _load_device(role, dev[role])
                for role in ("imu", "probes", "escs")
                if role in dev
            }
        )
    return RigConfig(**kwargs)


DEFAULT_CONFIG_NAME = "rig.toml"


def load_config(path: str | Path | None = None) -> RigConfig:
    """Load ``path``; with None, ``./rig.toml`` if present, else the built-in defaults."""
    if path is None:
        local = Path(DEFAULT_CONFIG_NAME)
        if not local.is_file():
            return RigConfig()
        path = local
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: config file not found", hint="pass --config PATH") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config file: {err.strerror}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not UTF-8 text (byte {err.start}: {err.reason})") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    except ValueError as err:  # tomllib lets int()'s limit through: more than 4300 digits
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    except RecursionError as err:
        raise ConfigError(f"{p}: not valid TOML: arrays or tables nested too deeply") from err
    try:
        return from_dict(data, source=str(p))
    except ConfigError as err:
        raise ConfigError(f"{p}: {err}", hint=err.hint) from err


def to_dict(cfg: RigConfig) -> dict[str, Any]:
    """The resolved configuration as plain data (what is written into each log); the bus
    password is redacted."""
    out: dict[str, Any] = schema.to_dict(cfg)
    out["bus"] = schema.to_dict(cfg.bus.redacted())
    out["devices"] = {
        role: {"driver": spec.driver, **schema.to_dict(spec.options)}
        for role, spec in (
            ("imu", cfg.devices.imu),
            ("probes", cfg.devices.probes),
            ("escs", cfg.devices.escs),
        )
    }
    out.pop("source", None)
    return out


def config_hash(cfg: RigConfig, resolved: dict[str, Any] | None = None) -> str:
    """A short stable hash of the resolved configuration (``resolved``: its ``to_dict``, if
    taken already)."""
    data = to_dict(cfg) if resolved is None else resolved
    blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
