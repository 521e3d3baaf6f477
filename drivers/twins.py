"""Wire twins of the stand's devices, fed by the simulator: the real drivers read them.

:class:`WireTwins` is the one object a dry run owns. From the device configs it creates

* a VN-100 twin on a pseudo-terminal (:class:`~drivers.vectornav.pty.Vn100PtyTwin` around a
  :class:`~drivers.vectornav.emulator.Vn100Emulator`), fed by ``world.imu_reading()``; the
  driver opens it with pyserial through a stable symlink (``imu_port``), so that an
  "unplugged" twin can vanish and come back under the same path, as a USB adapter under
  ``/dev/serial/by-id`` does;
* a private python-can ``virtual`` channel (``channel``) with one
  :class:`~drivers.dronecan.twins.AirDataNodeTwin` per probe (``probe_geometry[i].node_id``)
  and an :class:`~drivers.dronecan.twins.EscBankTwin` of four ESC nodes; optionally the same
  channel over SLCAN on a pty (``slcan_path``) for another process's python-can ``slcan`` bus;

and returns the configs rewritten to point at them (:attr:`WireTwins.imu_options` ...).

Config selection: the real drivers accept ``port = "twin"`` (VN-100) and ``interface =
"twin"`` (DroneCAN). Such a config is only valid in a dry run: WireTwins rewrites it (``port``
= the pty symlink; ``interface = "virtual"``, ``channel`` = a unique name) before the drivers
are built, and a driver built from an unrewritten one raises DriverUnavailable ("... 'twin' is
only available in dry runs"). Configs of other drivers (``memory``) or of real ports pass
through unchanged. Typical dry-run use::

    twins = WireTwins(imu_options=cfg.devices.imu.options, probe_options=...,
                      esc_options=..., probe_geometry=cfg.probe, world=stand, clock=clock,
                      rng=rng, faults=TwinFaults())
    # build the drivers from twins.imu_options, twins.probe_options, twins.esc_options
    for each plant step:                      # lockstep, at the IMU rate (800 Hz)
        twins.step()                          # commands -> world; due frames -> wire
        await loop.tick()                     # the drivers read the frames
        twins.apply_commands()                # optional: this tick's RawCommand acts now
        world.advance(dt); clock.advance(dt_ns)
    twins.close()

``step()`` (1) answers the VN-100 host commands, (2) reads the RawCommand frames the host sent
and sets the stand's rotor speed setpoints (ESC command timeouts included), (3) emits the
IMU frame if due and the RawAirData / esc.Status / NodeStatus frames that are due. Timing uses
the injected clock only: with a ManualClock and a seeded generator the frames are the same on
every run. ``start_realtime()`` runs the same in a thread against a wall clock (and advances
the stand), ``stop()`` ends it. One thread always runs while a VN-100 twin exists: it answers
host commands as they arrive (a driver configures the sensor while opening, before any step).

Faults: every twin has runtime knobs (``imu_faults``: :class:`Vn100Faults`; each node's
``faults``: :class:`~drivers.dronecan.twins.NodeFaults`; ``bus_faults``: :class:`CanBusFaults`;
``disconnect_imu()``/``reconnect_imu()``, ``bus_off_for()``), initialised from a
:class:`TwinFaults` config. The random faults draw from ``rng`` only (split into one stream per
twin), never from a global generator.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import select
import shutil
import tempfile
import threading
import time
import uuid
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

import can
import numpy as np

from drivers.base import Clock, ManualClock
from drivers.canbus import CanConfig
from drivers.dronecan.drivers import DroneCanEscs, DroneCanProbes, ThrustCurve
from drivers.dronecan.twins import (
    AirDataNodeTwin,
    EscBankTwin,
    EscNodeTwin,
    NodeFaults,
    WorldCache,
)
from drivers.slcan import SlcanPtyBridge
from drivers.vectornav.driver import TWIN, VectorNavImu
from drivers.vectornav.emulator import Vn100Emulator, Vn100Faults, VnSample
from drivers.vectornav.protocol import IMU_RATE_HZ
from drivers.vectornav.pty import PtyLink, Vn100PtyTwin
from drivers.virtualcan import FastVirtualBus

__all__ = [
    "AirDataNodeTwin",
    "BusFaultsConfig",
    "CanBusFaults",
    "EscBankTwin",
    "EscNodeTwin",
    "ImuTwinFaults",
    "NodeFaults",
    "NodeFaultsConfig",
    "TwinFaults",
    "WireTwins",
]

#: Base ticks the VN-100 twin emits at most per step after the clock jumped (older are lost).
MAX_CATCH_UP_TICKS: Final = 80
#: How long the real-time thread sleeps after writing a VN-100 frame before it goes on with
#: the step (the CAN nodes, the plant; it holds the twins' lock meanwhile). The pty hands the
#: frame to the host in kernel work queued on the writer's CPU under ordinary scheduling:
#: behind a SCHED_FIFO twin that keeps computing it waited there until the pass ended (a
#: kernel trace: a median 144 us when it stayed on the twin's CPU). A device does not take the
#: host's CPU after it sends. In 40 s runs (idle CPUs kept awake) the p99 from the write to the
#: ESC command was 489 us without, 323 and 299 us with; one 10-minute run each way did not
#: show it (554 us at a6c4dd8, 534 us with it; docs/architecture.md, session 21).
FRAME_YIELD_S: Final = 40e-6
#: SocketCAN error classes (linux/can/error.h) used for the injected error frames.
CAN_ERR_ACK: Final = 0x20
CAN_ERR_BUSOFF: Final = 0x40
_RX_DRAIN_MAX: Final = 10_000
#: Bytes the VN-100 twin holds for a host that does not read (a sensor's UART buffer is
#: small: older output is lost rather than delivered late).
VN_TX_BUFFER: Final = 4096


# --------------------------------------------------------------------------------------------
# Fault configuration (loadable with rig.schema.load)
# --------------------------------------------------------------------------------------------


def _p(doc: str) -> Any:
    return field(default=0.0, metadata={"unit": "", "doc": doc, "ge": 0.0, "le": 1.0})


@dataclass(frozen=True, slots=True)
class ImuTwinFaults:
    """Faults of the VN-100 twin (its :class:`Vn100Faults` plus a scheduled disconnect).

    * ``drop_probability`` (0..1; 0; per due frame): start a burst of dropped frames.
    * ``drop_burst_frames`` (int >= 1; 1): frames per drop burst.
    * ``corrupt_probability`` (0..1; 0; per frame): flip one bit (the CRC rejects the frame).
    * ``truncate_probability`` (0..1; 0; per frame): send only the first 1..n-1 bytes.
    * ``garbage_probability`` (0..1; 0; per 800 Hz tick): random bytes before the output.
    * ``garbage_max_bytes`` (int >= 1; 16): longest garbage run.
    * ``stuck`` (bool; false): repeat the last sample (time keeps counting unless
      ``stuck_freezes_time``).
    * ``latency_ticks`` (int >= 0; 0; 1/800 s): hold the output back this long.
    * ``disconnect_at_s`` (s; -1 = never): twin time (since the first step) at which the
      cable is pulled; ``disconnect_for_s`` (s; 0.5): for how long; ``disconnect_mode``:
      ``unplug`` (the port vanishes: the driver sees EOF and reopens) or ``silent`` (the port
      stays, the sensor neither answers nor streams).
    """

    drop_probability: float = _p("per due frame: start a burst of dropped frames")
    drop_burst_frames: int = field(
        default=1, metadata={"unit": "frames", "doc": "frames per drop burst", "ge": 1}
    )
    corrupt_probability: float = _p("per frame: flip one bit (CRC fails)")
    truncate_probability: float = _p("per frame: send only a prefix")
    garbage_probability: float = _p("per 800 Hz tick: random bytes before the output")
    garbage_max_bytes: int = field(
        default=16, metadata={"unit": "B", "doc": "longest garbage run", "ge": 1, "le": 4096}
    )
    stuck: bool = field(default=False, metadata={"unit": "", "doc": "repeat the last sample"})
    stuck_freezes_time: bool = field(
        default=False, metadata={"unit": "", "doc": "a stuck sample also freezes TimeStartup"}
    )
    latency_ticks: int = field(
        default=0,
        metadata={"unit": "1/800 s", "doc": "output delay in base ticks", "ge": 0, "le": 8000},
    )
    disconnect_at_s: float = field(
        default=-1.0,
        metadata={"unit": "s", "doc": "twin time of a cable pull; < 0: never"},
    )
    disconnect_for_s: float = field(
        default=0.5, metadata={"unit": "s", "doc": "how long the cable stays out", "ge": 0.0}
    )
    disconnect_mode: str = field(
        default="unplug",
        metadata={
            "unit": "",
            "doc": "unplug: the port vanishes; silent: the port stays, the sensor is mute",
            "choices": ("unplug", "silent"),
        },
    )


@dataclass(frozen=True, slots=True)
class NodeFaultsConfig:
    """Faults of a group of CAN node twins (the probes' or the ESCs').

    * ``nodes`` (node ids; []): the nodes these faults apply to; empty: every node of the group.
    * ``drop_probability`` (0..1; 0; per transfer), ``corrupt_probability`` (0..1; 0; per
      transfer: the CRC or the tail byte is broken), ``latency_steps`` (int; 0; steps),
      ``stuck`` (bool), ``silent`` (bool): see :class:`~drivers.dronecan.twins.NodeFaults`.
    """

    nodes: tuple[int, ...] = field(
        default=(),
        metadata={"unit": "", "doc": "node ids affected; empty: all of the group", "ge": 1},
    )
    drop_probability: float = _p("per transfer: not sent")
    corrupt_probability: float = _p("per transfer: transfer CRC or tail byte broken")
    latency_steps: int = field(
        default=0, metadata={"unit": "steps", "doc": "frames leave this late", "ge": 0, "le": 8000}
    )
    stuck: bool = field(default=False, metadata={"unit": "", "doc": "repeat the last values"})
    silent: bool = field(default=False, metadata={"unit": "", "doc": "send no frames at all"})

    def applies_to(self, node_id: int) -> bool:
        return not self.nodes or node_id in self.nodes

    def runtime(self) -> NodeFaults:
        return NodeFaults(
            drop_probability=self.drop_probability,
            corrupt_probability=self.corrupt_probability,
            latency_steps=self.latency_steps,
            stuck=self.stuck,
            silent=self.silent,
        )


@dataclass(frozen=True, slots=True)
class BusFaultsConfig:
    """Faults of the twin CAN bus.

    * ``error_frame_probability`` (0..1; 0; per step): inject one CAN error frame.
    * ``bus_off_at_s`` (s; -1 = never): twin time at which the twin side goes bus-off: it
      neither sends nor takes frames (the host's sends then fail once its queue is full) and
      the host sees error frames; ``bus_off_for_s`` (s; 0.5): for how long.
    """

    error_frame_probability: float = _p("per step: one CAN error frame")
    bus_off_at_s: float = field(
        default=-1.0, metadata={"unit": "s", "doc": "twin time of a bus-off; < 0: never"}
    )
    bus_off_for_s: float = field(
        default=0.5, metadata={"unit": "s", "doc": "duration of the bus-off", "ge": 0.0}
    )


@dataclass(frozen=True, slots=True)
class TwinFaults:
    """Every fault knob of the wire twins, as configuration (all off by default)."""

    imu: ImuTwinFaults = field(default_factory=ImuTwinFaults)
    probes: NodeFaultsConfig = field(default_factory=NodeFaultsConfig)
    escs: NodeFaultsConfig = field(default_factory=NodeFaultsConfig)
    bus: BusFaultsConfig = field(default_factory=BusFaultsConfig)


@dataclass(slots=True)
class CanBusFaults:
    """Runtime knobs of the twin bus (validated on assignment).

    * ``error_frame_probability`` (0..1; per step): inject a CAN error frame.
    * ``bus_off`` (bool): the twin side is off the bus (see :class:`BusFaultsConfig`).
    """

    error_frame_probability: float = 0.0
    bus_off: bool = False

    def __setattr__(self, name: str, value: object) -> None:
        if name == "error_frame_probability" and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1
        ):
            raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if name == "bus_off" and not isinstance(value, bool):
            raise ValueError(f"bus_off must be a bool, got {value!r}")
        object.__setattr__(self, name, value)


@dataclass(slots=True)
class CanTwinStats:
    """Counters of the twin side of the CAN bus (monotonic)."""

    steps: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    error_frames: int = 0
    bus_off_discarded: int = 0
    send_errors: int = 0


def _vn_faults(cfg: ImuTwinFaults, target: Vn100Faults) -> None:
    for name in (
        "drop_probability",
        "drop_burst_frames",
        "corrupt_probability",
        "truncate_probability",
        "garbage_probability",
        "garbage_max_bytes",
        "stuck",
        "stuck_freezes_time",
        "latency_ticks",
    ):
        setattr(target, name, getattr(cfg, name))


# --------------------------------------------------------------------------------------------
# The twins
# --------------------------------------------------------------------------------------------


class WireTwins:
    """The wire twins of one dry run (see the module docstring).

    Parameters
    ----------
    imu_options, probe_options, esc_options
        The device configs (the drivers' ``Config`` objects). Those selecting a twin
        (``VectorNavImu.Config(port="twin")``, ``DroneCan*.Config(interface="twin")``) get one;
        any other value is passed through unchanged.
    probe_geometry
        ``[[probe]]`` entries (``node_id``, ``name``): one air-data node each.
    world
        The simulated stand (``sim.stand.Stand``).
    clock
        The injected clock; twin timing reads only it.
    rng
        Seeded generator; split into one stream per twin.
    faults
        Initial fault settings (all off by default).
    slcan
        Also expose the CAN channel as an SLCAN adapter on a pty (``slcan_path``).
    channel
        The virtual CAN channel name (default: unique per instance).
    esc_command_timeout_s
        The ESC twins' command timeout (s).
    rx_queue_frames
        Frames the twin side buffers between steps; when it is full (bus-off), the host's
        sends fail.
    """

    def __init__(
        self,
        *,
        imu_options: Any = None,
        probe_options: Any = None,
        esc_options: Any = None,
        probe_geometry: Sequence[Any] = (),
        world: Any,
        clock: Clock,
        rng: np.random.Generator,
        faults: TwinFaults | None = None,
        slcan: bool = False,
        channel: str | None = None,
        esc_command_timeout_s: float = 0.1,
        rx_queue_frames: int = 256,
    ) -> None:
        if rx_queue_frames < 16:
            raise ValueError(f"rx_queue_frames must be >= 16, got {rx_queue_frames}")
        self.world = world
        self.clock = clock
        self.fault_config = faults or TwinFaults()
        fc = self.fault_config
        streams = rng.spawn(2 + len(probe_geometry) + 4)
        self._bus_rng = streams[1]
        self._lock = threading.RLock()
        self._t0_ns: int | None = None
        self._closed = False
        self.imu_options = imu_options
        self.probe_options = probe_options
        self.esc_options = esc_options

        # --- VN-100 ------------------------------------------------------------------------
        self._emulator: Vn100Emulator | None = None
        self._vn: Vn100PtyTwin | None = None
        self._vn_lock = threading.Lock()
        self._vn_ticks = 0
        self._vn_sample: VnSample | None = None
        self._port_dir: str | None = None
        self._port_link: str | None = None
        self._unplugged = False
        self._scheduled_reconnect_ns: int | None = None
        self._imu_disconnect_done = False
        self.vn_ticks_skipped = 0
        self._sleep = time.sleep  # the real-time thread's yield after a frame (tests spy on it)
        self.imu_write_times: array[int] | None = None
        """With an ``array("q")`` here, each VN-100 frame wholly written to the pty appends
        its TimeStartup (ns) and the CLOCK_MONOTONIC time just before the write that completed
        it (ns): at the latest, when the frame was fully received on the host's side of the
        line (benchmarks; a latency from it can only be overstated, by the write itself)."""
        self._responder: threading.Thread | None = None
        self._responder_stop = threading.Event()
        self._wake_r, self._wake_w = -1, -1

        # --- CAN ---------------------------------------------------------------------------
        self.air_nodes: tuple[AirDataNodeTwin, ...] = ()
        self.esc_bank: EscBankTwin | None = None
        self.bus_faults = CanBusFaults(error_frame_probability=fc.bus.error_frame_probability)
        self.can_stats = CanTwinStats()
        self._bus: can.BusABC | None = None
        self._bus_off_until_ns: int | None = None
        self._bus_off_active = False
        self._bus_off_done = False
        self.channel: str | None = None
        self.slcan: SlcanPtyBridge | None = None
        self._slcan_bus: can.BusABC | None = None

        # --- realtime ----------------------------------------------------------------------
        self._rt_thread: threading.Thread | None = None
        self._rt_stop = threading.Event()
        self.realtime_overruns = 0

        try:
            if isinstance(imu_options, VectorNavImu.Config) and imu_options.port == TWIN:
                self._make_imu(imu_options, streams[0])
            can_twin = [
                o for o in (probe_options, esc_options) if isinstance(o, CanConfig) and o.is_twin
            ]
            if can_twin:
                self._make_can(
                    channel or f"flowrig-twin-{uuid.uuid4().hex[:12]}",
                    probe_geometry,
                    streams[2:],
                    esc_command_timeout_s,
                    rx_queue_frames,
                    slcan,
                )
        except BaseException:
            self.close()
            raise

    # --- construction ----------------------------------------------------------------------

    def _make_imu(self, opts: VectorNavImu.Config, rng: np.random.Generator) -> None:
        emu = Vn100Emulator(rng, serial_port=opts.async_port)
        _vn_faults(self.fault_config.imu, emu.faults)
        self._emulator = emu
        self._vn = Vn100PtyTwin(emu, PtyLink(max_backlog=VN_TX_BUFFER))
        self._port_dir = tempfile.mkdtemp(prefix="flowrig-vn100-")
        self._port_link = os.path.join(self._port_dir, "vn100")
        os.symlink(self._vn.device_path, self._port_link)
        self.imu_options = dataclasses.replace(opts, port=self._port_link)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._responder = threading.Thread(target=self._respond, name="vn100-twin-responder")
        self._responder.daemon = True
        self._responder.start()

    def _make_can(
        self,
        channel: str,
        geometry: Sequence[Any],
        streams: Sequence[np.random.Generator],
        command_timeout_s: float,
        rx_queue_frames: int,
        slcan: bool,
    ) -> None:
        fc = self.fault_config
        self.channel = channel
        self._bus = FastVirtualBus(
            channel=channel,
            receive_own_messages=False,
            preserve_timestamps=True,  # frames carry the injected clock's time
            rx_queue_size=rx_queue_frames,
        )
        po, eo = self.probe_options, self.esc_options
        if isinstance(po, DroneCanProbes.Config) and po.is_twin:
            nodes = []
            for i, g in enumerate(geometry):
                node_id = int(g.node_id)
                faults = fc.probes.runtime() if fc.probes.applies_to(node_id) else NodeFaults()
                nodes.append(
                    AirDataNodeTwin(node_id, i, rate_hz=po.rate_hz, rng=streams[i], faults=faults)
                )
            self.air_nodes = tuple(nodes)
            self.probe_options = dataclasses.replace(po, interface="virtual", channel=channel)
        if isinstance(eo, DroneCanEscs.Config) and eo.is_twin:
            curve = ThrustCurve(eo.full_thrust_N, eo.min_command)
            escs = []
            for i, node_id in enumerate(eo.esc_node_ids):
                faults = fc.escs.runtime() if fc.escs.applies_to(node_id) else NodeFaults()
                escs.append(
                    EscNodeTwin(
                        i,
                        node_id,
                        command_timeout_s,
                        rate_hz=eo.telemetry_rate_hz,
                        rng=streams[len(geometry) + i],
                        faults=faults,
                        curve=curve,
                    )
                )
            self.esc_bank = EscBankTwin(escs, self.world)
            self.esc_options = dataclasses.replace(eo, interface="virtual", channel=channel)
        if slcan:
            self._slcan_bus = FastVirtualBus(channel=channel, receive_own_messages=False)
            self.slcan = SlcanPtyBridge(self._slcan_bus)
            self.slcan.start()

    # --- properties ------------------------------------------------------------------------

    @property
    def imu_port(self) -> str | None:
        """The serial path the VN-100 driver opens (a symlink to the current pty)."""
        return self._port_link

    @property
    def emulator(self) -> Vn100Emulator | None:
        """The VN-100 state machine (configuration, statistics)."""
        return self._emulator

    @property
    def imu_faults(self) -> Vn100Faults | None:
        """The VN-100 twin's runtime fault knobs."""
        return None if self._emulator is None else self._emulator.faults

    @property
    def imu_frames_sent(self) -> int | None:
        """Frames the VN-100 twin has put on the line (None without a VN-100 twin)."""
        return None if self._emulator is None else self._emulator.stats.frames_sent

    @property
    def imu_intact_frames(self) -> int | None:
        """Frames sent undamaged (not corrupted, not truncated), None without a VN-100 twin."""
        if self._emulator is None:
            return None
        st = self._emulator.stats
        return st.frames_sent - st.frames_corrupted - st.frames_truncated

    @property
    def imu_connected(self) -> bool:
        return self._emulator is not None and self._emulator.connected and not self._unplugged

    @property
    def slcan_path(self) -> str | None:
        """The pty a python-can ``slcan`` bus opens to reach the twin bus (``slcan=True``)."""
        return None if self.slcan is None else self.slcan.slave_path

    @property
    def esc_nodes(self) -> tuple[EscNodeTwin, ...]:
        return () if self.esc_bank is None else self.esc_bank.nodes

    @property
    def bus_off_active(self) -> bool:
        return self._bus_off_active

    def options_for(self, role: str) -> Any:
        """The config the driver of ``role`` ("imu", "probes", "escs") must be built from in
        this dry run: rewritten to the twin, or the original if it selected no twin."""
        table = {"imu": self.imu_options, "probes": self.probe_options, "escs": self.esc_options}
        if role not in table:
            raise ValueError(f"unknown device role {role!r}; valid: imu, probes, escs")
        return table[role]

    # --- VN-100 faults ---------------------------------------------------------------------

    def disconnect_imu(self, mode: str = "unplug") -> None:
        """Pull the VN-100 cable. ``unplug``: the pty and its path vanish (the driver sees EOF
        and retries the path); ``silent``: the port stays but the sensor neither answers
        nor streams."""
        if mode not in ("unplug", "silent"):
            raise ValueError(f"mode must be 'unplug' or 'silent', got {mode!r}")
        emu = self._emulator
        if emu is None:
            raise RuntimeError("no VN-100 twin")
        with self._vn_lock:
            emu.disconnect()
            if mode == "unplug" and not self._unplugged:
                self._unplugged = True
                if self._port_link is not None:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(self._port_link)
                vn, self._vn = self._vn, None
                if vn is not None:
                    vn.close()
        self._wake()

    def reconnect_imu(self, *, power_cycle: bool = False) -> None:
        """Plug the cable back in (a new pty under the same path). ``power_cycle``: the sensor
        also restarted, so it comes back with binary output off until reconfigured."""
        emu = self._emulator
        if emu is None:
            raise RuntimeError("no VN-100 twin")
        with self._vn_lock:
            if self._unplugged:
                vn = Vn100PtyTwin(emu, PtyLink(max_backlog=VN_TX_BUFFER))
                assert self._port_link is not None
                tmp = self._port_link + ".new"
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                os.symlink(vn.device_path, tmp)
                os.replace(tmp, self._port_link)
                self._vn = vn
                self._unplugged = False
            if power_cycle:
                emu.power_cycle()
            emu.reconnect()
        self._wake()

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")

    def _respond(self) -> None:
        """Thread: answer host commands on the VN-100 pty as soon as they arrive."""
        stop = self._responder_stop
        while not stop.is_set():
            vn = self._vn
            fds = [self._wake_r]
            if vn is not None and not vn.link.closed:
                with contextlib.suppress(ValueError):
                    fds.append(vn.link.fileno())
            try:
                readable, _, _ = select.select(fds, [], [], 0.05)
            except (OSError, ValueError):  # an fd closed under us by unplug/close: look again
                readable = []
                stop.wait(0.001)
            if self._wake_r in readable:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            if len(readable) > (self._wake_r in readable):
                with self._vn_lock:
                    cur = self._vn
                    if cur is not None and not cur.link.closed:
                        cur.pump()

    def _vn_reading(self) -> VnSample:
        r = self.world.imu_reading()
        return VnSample(
            # The sensor's own clock: 1/800 s per base tick since the first step, whatever
            # the stand's time (which a realtime thread advances in coarser steps).
            time_startup_ns=self._vn_ticks * 1_000_000_000 // IMU_RATE_HZ,
            quaternion_xyzw=r.quaternion_xyzw,
            angular_rate_rad_s=r.omega_B_rad_s,
            accel_m_s2=r.accel_B_m_s2,
            imu_accel_m_s2=r.accel_B_m_s2,
            imu_gyro_rad_s=r.gyro_raw_B_rad_s,
        )

    def _step_imu(self, now_ns: int, t0_ns: int) -> None:
        emu = self._emulator
        assert emu is not None
        with self._vn_lock:
            vn = self._vn
            if vn is not None:
                vn.pump()
            due = (now_ns - t0_ns) * IMU_RATE_HZ // 1_000_000_000  # ticks 0..due are due
            n = due + 1 - self._vn_ticks
            if n <= 0:
                return
            if n > MAX_CATCH_UP_TICKS:
                self.vn_ticks_skipped += n - MAX_CATCH_UP_TICKS
                self._vn_ticks += n - MAX_CATCH_UP_TICKS
                n = MAX_CATCH_UP_TICKS
            for _ in range(n):
                # A fresh reading only for a tick that carries a frame: each read advances
                # the IMU noise model by one output sample.
                if self._vn_sample is None or emu.due(emu.base_tick):
                    self._vn_sample = self._vn_reading()
                if vn is not None:
                    times = self.imu_write_times
                    sent = emu.stats.frames_sent
                    vn.emit(self._vn_sample)
                    if times is not None and emu.stats.frames_sent != sent and not vn.link.pending:
                        times.append(self._vn_sample.time_startup_ns)
                        times.append(vn.link.last_write_ns)  # the write that completed it
                else:
                    emu.tick(self._vn_sample)  # unplugged: time passes, output is lost
                self._vn_ticks += 1

    # --- CAN faults ------------------------------------------------------------------------

    def bus_off_for(self, duration_s: float) -> None:
        """Put the twin side bus-off now for ``duration_s`` seconds of the injected clock."""
        if not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        with self._lock:
            self._bus_off_until_ns = self.clock.now_ns() + round(duration_s * 1e9)
            self.bus_faults.bus_off = True

    def _error_frame(self, error_class: int, now_ns: int) -> can.Message:
        return can.Message(
            arbitration_id=error_class,
            is_extended_id=False,
            is_error_frame=True,
            data=bytes(8),
            timestamp=now_ns * 1e-9,
        )

    def _receive(self) -> list[can.Message]:
        bus = self._bus
        if bus is None or self._bus_off_active:
            return []  # bus-off: nothing is taken off the bus (the queue fills)
        out = []
        for _ in range(_RX_DRAIN_MAX):
            msg = bus.recv(timeout=0)
            if msg is None:
                break
            out.append(msg)
        self.can_stats.frames_received += len(out)
        return out

    def _send(self, frames: list[can.Message], now_ns: int) -> None:
        bus = self._bus
        assert bus is not None
        ts = now_ns * 1e-9
        st = self.can_stats
        for f in frames:
            f.timestamp = ts
            try:
                bus.send(f, timeout=0)
            except can.CanError:
                st.send_errors += 1  # a receiver's queue is full; the others got it
            if f.is_error_frame:
                st.error_frames += 1
            else:
                st.frames_sent += 1

    def _update_bus_off(self, now_ns: int) -> list[can.Message]:
        """Enter/leave bus-off; the error frames the host sees this step."""
        bf = self.bus_faults
        if self._bus_off_until_ns is not None and now_ns >= self._bus_off_until_ns:
            self._bus_off_until_ns = None
            bf.bus_off = False
        out: list[can.Message] = []
        if bf.bus_off and not self._bus_off_active:
            self._bus_off_active = True
            out.append(self._error_frame(CAN_ERR_BUSOFF, now_ns))
        elif not bf.bus_off and self._bus_off_active:
            self._bus_off_active = False
            # What the host sent meanwhile never arrived.
            self.can_stats.bus_off_discarded += len(self._receive())
        if self._bus_off_active:
            out.append(self._error_frame(CAN_ERR_ACK, now_ns))  # nobody acknowledges the host
        return out

    def _apply_commands(self, now_ns: int) -> None:
        bank = self.esc_bank
        rx = self._receive()
        if bank is not None:
            bank.receive(rx, now_ns)
            bank.apply(now_ns)

    def _step_can(self, now_ns: int) -> None:
        self.can_stats.steps += 1
        out = self._update_bus_off(now_ns)
        self._apply_commands(now_ns)
        bf = self.bus_faults
        if bf.error_frame_probability > 0.0 and self._bus_rng.random() < bf.error_frame_probability:
            out.append(self._error_frame(CAN_ERR_ACK, now_ns))
        cache = WorldCache(self.world)
        frames: list[can.Message] = []
        for node in self.air_nodes:
            frames.extend(node.step(now_ns, cache))
        if self.esc_bank is not None:
            frames.extend(self.esc_bank.step(now_ns, cache))
        if self._bus_off_active:
            frames = []  # produced (the nodes' clocks run) but not delivered
        self._send(out + frames, now_ns)

    # --- scheduled faults from the config ---------------------------------------------------

    def _scheduled(self, now_ns: int, t0_ns: int) -> None:
        fc = self.fault_config
        t = (now_ns - t0_ns) * 1e-9
        imu = fc.imu
        if (
            self._emulator is not None
            and imu.disconnect_at_s >= 0.0
            and not self._imu_disconnect_done
            and t >= imu.disconnect_at_s
        ):
            self._imu_disconnect_done = True
            self.disconnect_imu(imu.disconnect_mode)
            self._scheduled_reconnect_ns = now_ns + round(imu.disconnect_for_s * 1e9)
        if self._scheduled_reconnect_ns is not None and now_ns >= self._scheduled_reconnect_ns:
            self._scheduled_reconnect_ns = None
            self.reconnect_imu()
        bus = fc.bus
        if (
            self._bus is not None
            and bus.bus_off_at_s >= 0.0
            and not self._bus_off_done
            and t >= bus.bus_off_at_s
        ):
            self._bus_off_done = True
            self._bus_off_until_ns = now_ns + round(bus.bus_off_for_s * 1e9)
            self.bus_faults.bus_off = True

    # --- stepping --------------------------------------------------------------------------

    def step(self, at_ns: int | None = None, *, yield_after_frame_s: float = 0.0) -> None:
        """One plant step of every twin at ``at_ns`` (default ``clock.now_ns()``; the realtime
        thread passes the step's due time); see the module docstring. With
        ``yield_after_frame_s``, a step that wrote a VN-100 frame sleeps that long after the
        write, before the CAN nodes' step (the realtime thread: :data:`FRAME_YIELD_S`)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("WireTwins is closed")
            now = self.clock.now_ns() if at_ns is None else at_ns
            if self._t0_ns is None:
                self._t0_ns = now
            t0 = self._t0_ns
            self._scheduled(now, t0)
            if self._emulator is not None:
                sent = self._emulator.stats.frames_sent
                self._step_imu(now, t0)
                if yield_after_frame_s > 0.0 and self._emulator.stats.frames_sent != sent:
                    self._sleep(yield_after_frame_s)
            if self._bus is not None:
                self._step_can(now)

    def apply_commands(self) -> None:
        """Apply the RawCommand frames sent since the last step to the stand now (call right
        after the control tick to remove the one-step actuator delay; ``step()`` does it too)."""
        with self._lock:
            if self._bus is not None and not self._closed:
                self._apply_commands(self.clock.now_ns())

    # --- free-running ----------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """True while the realtime thread runs."""
        return self._rt_thread is not None and self._rt_thread.is_alive()

    def start_realtime(
        self, rate_hz: float = float(IMU_RATE_HZ), *, advance_world: bool = True
    ) -> None:
        """Step the twins at ``rate_hz`` (Hz) from a thread, timed by the injected clock, which
        must then be a wall clock (e.g. ``MonotonicClock``); ``advance_world``: the thread
        also advances the stand to the clock's time before each step. Only the thread touches
        the stand meanwhile (use wire drivers, not the ``memory`` ones). Stop with
        :meth:`stop`."""
        if self._closed:
            raise RuntimeError("WireTwins is closed")
        if self.running:
            raise RuntimeError("realtime twins already running")
        if isinstance(self.clock, ManualClock):
            raise ValueError("start_realtime needs a wall clock, not a ManualClock")
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self._rt_stop.clear()
        self._rt_thread = threading.Thread(
            target=self._run_realtime,
            args=(round(1e9 / rate_hz), advance_world),
            name="wire-twins-realtime",
            daemon=True,
        )
        self._rt_thread.start()

    def _run_realtime(self, period_ns: int, advance_world: bool) -> None:
        # Each pass steps the twins at a due time and then advances the stand to the next one,
        # so a frame's sample is ready when the frame falls due and goes out first thing. The
        # twins' own work (CAN nodes, the plant) comes after it: a pass that takes longer than
        # a period delays the next frame by the excess only, instead of making it wait behind
        # the plant and go out together with the frame after it.
        clock, stop = self.clock, self._rt_stop
        due_ns = world_ns = clock.now_ns()
        while not stop.is_set():
            now = clock.now_ns()
            if now < due_ns:
                stop.wait(min(0.002, (due_ns - now) * 1e-9))
                continue
            if (now - due_ns) // period_ns > MAX_CATCH_UP_TICKS:
                self.realtime_overruns += 1
                due_ns = now
                if advance_world:
                    self._advance_world(world_ns, now, period_ns)
                    world_ns = now
            try:
                self.step(due_ns, yield_after_frame_s=FRAME_YIELD_S)
            except RuntimeError:
                return  # closed under us
            due_ns += period_ns
            if advance_world:
                self._advance_world(world_ns, due_ns, period_ns)
                world_ns = due_ns

    def _advance_world(self, from_ns: int, to_ns: int, period_ns: int) -> None:
        remaining = to_ns - from_ns
        while remaining > 0:
            h = min(remaining, period_ns)
            self.world.advance(h * 1e-9)
            remaining -= h

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the realtime thread (no-op if not running)."""
        self._rt_stop.set()
        thread, self._rt_thread = self._rt_thread, None
        if thread is not None:
            thread.join(timeout_s)

    # --- lifecycle -------------------------------------------------------------------------

    def close(self) -> None:
        """Stop every thread, close the ptys and shut the buses down. Safe to call twice."""
        self.stop()
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._responder_stop.set()
        self._wake()
        if self._responder is not None:
            self._responder.join(2.0)
            self._responder = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._vn is not None:
            self._vn.close()
            self._vn = None
        if self._port_dir is not None:
            shutil.rmtree(self._port_dir, ignore_errors=True)
            self._port_dir = None
        if self._bus is not None:
            # A full twin queue would block an SLCAN bridge that is sending into it.
            self._bus_off_active = False
            self._receive()
        if self.slcan is not None:
            self.slcan.close()
        for bus in (self._slcan_bus, self._bus):
            if bus is not None:
                bus.shutdown()
        self._slcan_bus = self._bus = None

    def __enter__(self) -> WireTwins:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
