"""DroneCAN drivers: the air-data probe nodes (:class:`DroneCanProbes`) and the four ESCs
(:class:`DroneCanEscs`), both registered as ``"dronecan"``.

Wire format and message fields: :mod:`drivers.dronecan.codec`. The bus is shared between the
two drivers (:mod:`drivers.canbus`); each polls it from its non-blocking ``_poll_internal``.

Probes: every probe ``i`` of ``[[probe]]`` is one node, ``probe[i].node_id``, publishing
``uavcan.equipment.air_data.RawAirData`` (1027). The sample's ``differential_pressure_Pa`` is
the message's ``differential_pressure`` (float32, Pa); ``temperature_K`` is the first finite
of ``differential_pressure_sensor_temperature`` and ``static_air_temperature`` (float16, K;
ArduPilot AP_Periph airspeed nodes fill only the latter), else 293.15 K with a note in the
health detail. RawAirData from other nodes is ignored and counted.

ESCs: each :meth:`~drivers.base.EscBank.command` broadcasts one ``uavcan.equipment.esc.RawCommand``
(1030) with four int14 values, ESC ``i`` reading ``cmd[i]``; the transfer id increments mod 32
per command. Thrust (N) becomes a command through :class:`ThrustCurve`. Telemetry is
``uavcan.equipment.esc.Status`` (1034), matched to ESCs by its ``esc_index``.

Both drivers watch ``uavcan.protocol.NodeStatus`` (341) of their nodes (health, mode, uptime;
a drop in uptime is a node restart) and report, in :meth:`health` ``detail``, nodes that are
silent (no frame within ``node_timeout_s``), not OK or not operational. The ESC driver also
publishes our own NodeStatus (``local_node_id``) at 1 Hz, as every DroneCAN node should.

Config selection: ``interface = "twin"`` is valid only in a dry run, whose
:class:`drivers.twins.WireTwins` rewrites it to the twin's virtual bus before the drivers are
built; otherwise :meth:`from_config` raises :class:`~drivers.errors.DriverUnavailable`
("... 'twin' is only available in dry runs").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final

from drivers.base import Clock, DeviceHealth, EscBank, ProbeArray
from drivers.canbus import DEFAULT_POOL, CanBusPool, CanConfig, SharedCanBus, Subscription
from drivers.dronecan.codec import (
    PRIORITY_HIGH,
    PRIORITY_LOW,
    Decoder,
    DecoderStats,
    EscStatus,
    NodeStatus,
    RawAirData,
    RawCommand,
    encode,
    raw_command_can_id,
    raw_command_data,
)
from drivers.errors import DriverIOError, DriverUnavailable
from drivers.registry import DeviceContext
from drivers.samples import EscTelemetry, ProbeSample

__all__ = [
    "DEFAULT_TEMPERATURE_K",
    "DroneCanEscs",
    "DroneCanProbes",
    "NodeWatch",
    "ThrustCurve",
]

#: Temperature reported when a probe node sends no temperature (20 °C).
DEFAULT_TEMPERATURE_K: Final = 293.15
_HEALTH = ("OK", "WARNING", "ERROR", "CRITICAL")
_MODE = (
    "OPERATIONAL",
    "INITIALIZATION",
    "MAINTENANCE",
    "SOFTWARE_UPDATE",
    "4",
    "5",
    "6",
    "OFFLINE",
)
_NODE_STATUS_PERIOD_NS: Final = 1_000_000_000


def _decoder_errors(st: DecoderStats) -> int:
    """Frames/transfers the decoder rejected for a defect (not for being of another type)."""
    return (
        st.crc_errors
        + st.malformed
        + st.toggle_errors
        + st.transfer_id_errors
        + st.missing_start
        + st.timeouts
        + st.restarts
        + st.internal_errors
    )


# --------------------------------------------------------------------------------------------
# Thrust curve
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ThrustCurve:
    """Thrust (N) <-> RawCommand value (0..8191), shared by the driver and the ESC twin.

    Static thrust is proportional to the square of rotor speed (T = k ω²), and a DroneCAN ESC
    in speed-governed mode holds ω proportional to the command, so
    ``cmd = 8191 * sqrt(T / full_thrust_N)``: ``full_thrust_N`` is the thrust at full command.
    Any thrust > 0 maps to at least ``min_command`` (below it the motor does not spin
    reliably); thrust <= 0 and NaN map to 0, "stop". The result is clipped to [0, 8191].
    """

    full_thrust_N: float = 2.6
    min_command: int = 400
    CMD_MAX: ClassVar[int] = RawCommand.CMD_MAX

    def __post_init__(self) -> None:
        if not (self.full_thrust_N > 0.0 and math.isfinite(self.full_thrust_N)):
            raise ValueError(f"full_thrust_N: must be > 0, got {self.full_thrust_N!r}")
        if not 0 <= self.min_command <= self.CMD_MAX:
            raise ValueError(f"min_command: must be 0..{self.CMD_MAX}, got {self.min_command!r}")

    def command(self, thrust_N: float) -> int:
        """The RawCommand value for ``thrust_N`` (N)."""
        if not thrust_N > 0.0:  # also NaN: never send a value we cannot interpret
            return 0
        c = int(8191.0 * math.sqrt(thrust_N / self.full_thrust_N) + 0.5)
        if c < self.min_command:
            return self.min_command
        return c if c < 8191 else 8191

    def thrust(self, command: int) -> float:
        """The inverse: the still-air thrust (N) an ESC holding ``command`` produces."""
        if command <= 0:
            return 0.0
        r = min(command, self.CMD_MAX) / self.CMD_MAX
        return self.full_thrust_N * r * r


# --------------------------------------------------------------------------------------------
# Node status watch
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _NodeState:
    label: str
    last_frame_ns: int | None = None
    status: NodeStatus | None = None
    restarts: int = 0


class NodeWatch:
    """Liveness and NodeStatus of a set of nodes, on the injected clock.

    ``nodes`` maps node id -> label (e.g. ``"fore"``); ``timeout_ns``: a node whose last
    frame of any kind is older is *silent*.
    """

    def __init__(self, nodes: Mapping[int, str], timeout_ns: int) -> None:
        self._nodes = {n: _NodeState(label) for n, label in nodes.items()}
        self._timeout_ns = timeout_ns

    def __contains__(self, node: int) -> bool:
        return node in self._nodes

    def frame(self, node: int, now_ns: int) -> None:
        st = self._nodes.get(node)
        if st is not None:
            st.last_frame_ns = now_ns

    def status(self, node: int, msg: NodeStatus, now_ns: int) -> None:
        st = self._nodes.get(node)
        if st is None:
            return
        if st.status is not None and msg.uptime_sec < st.status.uptime_sec:
            st.restarts += 1
        st.status = msg
        st.last_frame_ns = now_ns

    def node_status(self, node: int) -> NodeStatus | None:
        """The last NodeStatus of ``node`` (None before the first)."""
        return self._nodes[node].status

    def silent(self, now_ns: int) -> list[int]:
        """Nodes with no frame within the timeout (or none yet), in id order."""
        return [
            n
            for n, st in sorted(self._nodes.items())
            if st.last_frame_ns is None or now_ns - st.last_frame_ns > self._timeout_ns
        ]

    def summary(self, now_ns: int) -> str:
        """One clause per node needing attention, ``"nodes 20, 21 ok"`` when none does."""
        bad: list[str] = []
        for n, st in sorted(self._nodes.items()):
            name = f"node {n} ({st.label})"
            if st.last_frame_ns is None:
                bad.append(f"{name} silent (no frames yet)")
                continue
            age = now_ns - st.last_frame_ns
            if age > self._timeout_ns:
                bad.append(f"{name} silent {age * 1e-9:.2f} s")
                continue
            s = st.status
            if s is not None and (s.health != 0 or s.mode != 0):
                bad.append(f"{name} {_HEALTH[s.health]} {_MODE[s.mode]}")
            if st.restarts:
                bad.append(f"{name} restarted {st.restarts}x")
        if bad:
            return "; ".join(bad)
        return "nodes " + ", ".join(str(n) for n in sorted(self._nodes)) + " ok"


# --------------------------------------------------------------------------------------------
# Shared plumbing
# --------------------------------------------------------------------------------------------


class _CanLink:
    """The bus side of one DroneCAN driver: subscription, decoder and error accounting."""

    def __init__(self, who: str, config: CanConfig, pool: CanBusPool, types: tuple[int, ...]):
        self.who = who
        self.config = config
        self.pool = pool
        self.types = types
        self.bus: SharedCanBus | None = None
        self.sub: Subscription | None = None
        self.decoder = Decoder(types)
        self._seen_errors = 0

    def open(self) -> None:
        bus = self.pool.acquire(self.config, who=self.who)
        self.bus = bus
        self.sub = bus.subscribe(self.types)

    def close(self) -> None:
        bus, sub = self.bus, self.sub
        self.bus = self.sub = None
        if bus is not None:
            if sub is not None:
                bus.unsubscribe(sub)
            self.pool.release(bus)

    def receive(self, note_bad: Callable[[int, str], None]) -> list[Any]:
        """Poll the shared bus and take this driver's frames; new defects go to ``note_bad``."""
        bus, sub = self.bus, self.sub
        if bus is None or sub is None:
            return []
        bus.poll()
        frames = sub.drain()
        delta, what = self.error_delta()
        if delta:
            note_bad(delta, what)
        return frames

    def error_delta(self) -> tuple[int, str]:
        """New defects since the last call (decoder, error frames, overflow, receive errors)
        and a short description of the latest kind."""
        sub = self.sub
        total = _decoder_errors(self.decoder.stats)
        what = ""
        if sub is not None:
            total += sub.error_frames + sub.bus_errors + sub.dropped
        delta = total - self._seen_errors
        if delta:
            self._seen_errors = total
            st = self.decoder.stats
            if sub is not None and sub.bus_errors and self.bus is not None:
                what = self.bus.stats.last_error
            if sub is not None and sub.error_frames:
                what = f"CAN error frames: {sub.error_frames}"
            if st.crc_errors or st.malformed or st.toggle_errors or st.missing_start:
                what = (
                    f"bad transfers: {st.crc_errors} CRC, {st.malformed} malformed, "
                    f"{st.toggle_errors + st.missing_start} framing"
                )
        return delta, what

    def fileno(self) -> int | None:
        """The bus interface's file descriptor, if it has one (SLCAN, SocketCAN)."""
        bus = self.bus
        if bus is None:
            return None
        try:
            fd = bus.bus.fileno()
        except (NotImplementedError, AttributeError, OSError, ValueError):
            return None  # python-can's virtual bus, and interfaces without one
        return fd if isinstance(fd, int) and fd >= 0 else None

    @property
    def frames_seen(self) -> int:
        """Frames of our types received since open (any node), defects included."""
        return self.decoder.stats.frames


def _check_twin(name: str, config: CanConfig) -> None:
    if config.is_twin:
        raise DriverUnavailable(
            f"{name}: interface 'twin' is only available in dry runs",
            hint="set interface and channel of the real CAN adapter, or run `rig sim`",
        )


# --------------------------------------------------------------------------------------------
# Probes
# --------------------------------------------------------------------------------------------


class DroneCanProbes(ProbeArray):
    """Differential-pressure probes, one DroneCAN air-data node each (see the module doc)."""

    driver_name = "dronecan"

    @dataclass(frozen=True, slots=True)
    class Config(CanConfig):
        """CAN options (:class:`~drivers.canbus.CanConfig`) plus:

        * ``rate_hz`` (float; 100; Hz): RawAirData rate of each node; preflight expects it.
        * ``node_timeout_s`` (float; 0.5; s): a node without a frame this long is silent.
        """

        rate_hz: float = field(
            default=100.0,
            metadata={
                "unit": "Hz",
                "doc": "RawAirData rate per probe node",
                "gt": 0.0,
                "le": 1000.0,
            },
        )
        node_timeout_s: float = field(
            default=0.5,
            metadata={
                "unit": "s",
                "doc": "a probe node without frames this long is reported silent",
                "gt": 0.0,
                "le": 60.0,
            },
        )

    def __init__(
        self,
        name: str,
        clock: Clock,
        config: Config,
        geometry: tuple[Any, ...],
        *,
        pool: CanBusPool | None = None,
    ) -> None:
        super().__init__(name, clock, len(geometry))
        self.config = config
        self.geometry = geometry
        node_ids = [int(g.node_id) for g in geometry]
        if len(set(node_ids)) != len(node_ids):
            raise DriverUnavailable(f"{name}: probe node ids must be unique, got {node_ids}")
        if config.local_node_id in node_ids:
            raise DriverUnavailable(
                f"{name}: local_node_id {config.local_node_id} is also a probe node id"
            )
        self._node_to_probe = {n: i for i, n in enumerate(node_ids)}
        self._watch = NodeWatch(
            {
                n: str(getattr(g, "name", f"probe {i}"))
                for i, (n, g) in enumerate(zip(node_ids, geometry, strict=True))
            },
            round(config.node_timeout_s * 1e9),
        )
        self._link = _CanLink(
            name,
            config,
            pool if pool is not None else DEFAULT_POOL,
            (RawAirData.DATA_TYPE_ID, NodeStatus.DATA_TYPE_ID),
        )
        self._seq = 0
        self.foreign_frames = 0
        """RawAirData transfers from nodes that are not configured probes (ignored)."""
        self._foreign_nodes: set[int] = set()
        self.temperature_defaults = 0
        """Samples whose node sent no temperature (reported as 293.15 K)."""

    @classmethod
    def from_config(cls, name: str, config: Config, ctx: DeviceContext) -> DroneCanProbes:
        _check_twin(name, config)
        return cls(name, ctx.clock, config, tuple(ctx.probe_geometry))

    @property
    def node_watch(self) -> NodeWatch:
        return self._watch

    @property
    def frames_seen(self) -> int:
        """RawAirData/NodeStatus frames received from any node since open."""
        return self._link.frames_seen

    @property
    def bus(self) -> SharedCanBus | None:
        return self._link.bus

    async def _open_internal(self) -> None:
        self._link.open()

    async def _close_internal(self) -> None:
        self._link.close()

    def readable_fds(self) -> list[tuple[int, Callable[[], object]]]:
        fd = self._link.fileno() if self._open else None
        return [] if fd is None else [(fd, self.latest)]

    def _poll_internal(self) -> list[ProbeSample]:
        frames = self._link.receive(self._note_bad)
        return self.decode_frames(frames, self.clock.now_ns()) if frames else []

    def decode_frames(self, frames: list[Any], now_ns: int) -> list[ProbeSample]:
        """Received CAN frames -> the probe samples they complete, stamped ``now_ns``."""
        out: list[ProbeSample] = []
        feed = self._link.decoder.feed
        to_probe = self._node_to_probe
        watch = self._watch
        for f in frames:
            d = feed(f)
            if d is None:
                continue
            msg = d.msg
            src = d.source_node
            if type(msg) is RawAirData:
                idx = to_probe.get(src)
                if idx is None:
                    self.foreign_frames += 1
                    self._foreign_nodes.add(src)
                    continue
                watch.frame(src, now_ns)
                dp = msg.differential_pressure_Pa
                if not math.isfinite(dp):
                    self._note_bad(1, f"node {src}: differential pressure is {dp}")
                    continue
                temp = msg.differential_pressure_sensor_temperature_K
                if not math.isfinite(temp):
                    temp = msg.static_air_temperature_K
                    if not math.isfinite(temp):
                        temp = DEFAULT_TEMPERATURE_K
                        self.temperature_defaults += 1
                self._seq += 1
                out.append(ProbeSample(now_ns, self._seq, idx, dp, temp))
            elif type(msg) is NodeStatus:
                watch.status(src, msg, now_ns)
        return out

    def health(self) -> DeviceHealth:
        h = super().health()
        parts = [self._watch.summary(self.clock.now_ns())] if self._open else []
        if self._foreign_nodes:
            nodes = ", ".join(str(n) for n in sorted(self._foreign_nodes))
            parts.append(f"ignored {self.foreign_frames} RawAirData from unknown node(s) {nodes}")
        if self.temperature_defaults:
            parts.append(f"no sensor temperature: {DEFAULT_TEMPERATURE_K} K assumed")
        if h.detail:
            parts.append(h.detail)
        return dataclasses.replace(h, detail="; ".join(parts))


# --------------------------------------------------------------------------------------------
# ESCs
# --------------------------------------------------------------------------------------------


class DroneCanEscs(EscBank):
    """Four DroneCAN ESCs driven by RawCommand broadcasts (see the module doc)."""

    driver_name = "dronecan"

    @dataclass(frozen=True, slots=True)
    class Config(CanConfig):
        """CAN options (:class:`~drivers.canbus.CanConfig`) plus:

        * ``esc_node_ids`` (4 ints; [30, 31, 32, 33]): node ids of ESC 0..3, whose NodeStatus
          is watched (commands are broadcast; telemetry is matched by ``esc_index``).
        * ``full_thrust_N`` (float; 2.6; N): thrust at command 8191 (:class:`ThrustCurve`).
        * ``min_command`` (int; 400): lowest command that spins a motor; thrust > 0 never maps
          below it.
        * ``telemetry_rate_hz`` (float; 50; Hz): esc.Status rate of each ESC.
        * ``node_timeout_s`` (float; 0.5; s): an ESC node without frames this long is silent.
        """

        esc_node_ids: tuple[int, ...] = field(
            default=(30, 31, 32, 33),
            metadata={"unit": "", "doc": "DroneCAN node ids of ESC 0..3", "ge": 1, "le": 127},
        )
        full_thrust_N: float = field(
            default=2.6,
            metadata={"unit": "N", "doc": "static thrust at command 8191", "gt": 0.0, "le": 100.0},
        )
        min_command: int = field(
            default=400,
            metadata={"unit": "", "doc": "lowest spinning command (0..8191)", "ge": 0, "le": 8191},
        )
        telemetry_rate_hz: float = field(
            default=50.0,
            metadata={"unit": "Hz", "doc": "esc.Status rate per ESC", "gt": 0.0, "le": 1000.0},
        )
        node_timeout_s: float = field(
            default=0.5,
            metadata={
                "unit": "s",
                "doc": "an ESC node without frames this long is reported silent",
                "gt": 0.0,
                "le": 60.0,
            },
        )

        def __post_init__(self) -> None:
            CanConfig.__post_init__(self)
            ids = self.esc_node_ids
            if len(ids) != 4:
                raise ValueError(f"esc_node_ids: must list 4 node ids, got {list(ids)}")
            if len(set(ids)) != 4:
                raise ValueError(f"esc_node_ids: must be unique, got {list(ids)}")
            if self.local_node_id in ids:
                raise ValueError(
                    f"local_node_id: {self.local_node_id} is also an ESC node id {list(ids)}"
                )

        @property
        def curve(self) -> ThrustCurve:
            return ThrustCurve(self.full_thrust_N, self.min_command)

    def __init__(
        self, name: str, clock: Clock, config: Config, *, pool: CanBusPool | None = None
    ) -> None:
        super().__init__(name, clock)
        self.config = config
        self.curve = config.curve
        self._link = _CanLink(
            name,
            config,
            pool if pool is not None else DEFAULT_POOL,
            (EscStatus.DATA_TYPE_ID, NodeStatus.DATA_TYPE_ID),
        )
        self._watch = NodeWatch(
            {n: f"esc {i}" for i, n in enumerate(config.esc_node_ids)},
            round(config.node_timeout_s * 1e9),
        )
        self._tid = 0
        self._command_id = raw_command_can_id(config.local_node_id, PRIORITY_HIGH)
        self._status_tid = 0
        self._opened_ns = 0
        self._next_status_ns = 0
        self.commands_sent = 0
        self.send_failures = 0
        self.last_raw_command: tuple[int, int, int, int] = (0, 0, 0, 0)

    @classmethod
    def from_config(cls, name: str, config: Config, ctx: DeviceContext) -> DroneCanEscs:
        _check_twin(name, config)
        return cls(name, ctx.clock, config)

    @property
    def node_watch(self) -> NodeWatch:
        return self._watch

    @property
    def frames_seen(self) -> int:
        """esc.Status/NodeStatus frames received from any node since open."""
        return self._link.frames_seen

    @property
    def bus(self) -> SharedCanBus | None:
        return self._link.bus

    async def _open_internal(self) -> None:
        self._link.open()
        self._opened_ns = self._next_status_ns = self.clock.now_ns()

    async def _close_internal(self) -> None:
        try:
            self._send_command((0, 0, 0, 0))  # motors stop before we let go of the bus
        finally:
            self._link.close()

    def encode_command(self, thrust_N: tuple[float, float, float, float]) -> list[Any]:
        """The CAN frames of the RawCommand for these thrusts (N); advances the transfer id."""
        cmd = self._raw(thrust_N)
        return encode(RawCommand(cmd), self.config.local_node_id, self._next(cmd), PRIORITY_HIGH)

    def _raw(self, thrust_N: tuple[float, float, float, float]) -> tuple[int, int, int, int]:
        c = self.curve.command
        return (c(thrust_N[0]), c(thrust_N[1]), c(thrust_N[2]), c(thrust_N[3]))

    def _next(self, cmd: tuple[int, int, int, int]) -> int:
        """Note ``cmd`` as the last command sent; the transfer id to send it with."""
        self.last_raw_command = cmd
        tid = self._tid
        self._tid = (tid + 1) & 31
        return tid

    def _send(self, bus: SharedCanBus, cmd: tuple[int, int, int, int]) -> None:
        """Send ``cmd`` as encode_command's frame, built and written without a can.Message
        (one a tick, before the rest of the tick: python -m benchmarks drivers times both).
        A failure is counted, not raised: the loop must keep running (and keep commanding).
        A dead bus also silences the ESC telemetry, which the supervisor's watchdog acts on;
        the ESCs themselves stop on their own command timeout."""
        try:
            bus.send_frame(self._command_id, raw_command_data(cmd, self._next(cmd)))
            self.commands_sent += 1
        except DriverIOError as err:
            self.send_failures += 1
            self._note_bad(1, f"RawCommand not sent: {err}")

    def _send_command(self, cmd: tuple[int, int, int, int]) -> None:
        """Send raw commands, counting (not raising) a failure; used on close."""
        bus = self._link.bus
        if bus is not None:
            self._send(bus, cmd)

    def _command_internal(self, thrust_N: tuple[float, float, float, float]) -> None:
        bus = self._link.bus
        if bus is None:
            raise DriverIOError(f"{self.name}: command while not open")
        self._send(bus, self._raw(thrust_N))
        now = self.clock.now_ns()
        if now >= self._next_status_ns:
            self._publish_node_status(bus, now)

    def _publish_node_status(self, bus: SharedCanBus, now: int) -> None:
        self._next_status_ns = now + _NODE_STATUS_PERIOD_NS
        uptime = max(0, (now - self._opened_ns) // 1_000_000_000)
        msg = NodeStatus(uptime_sec=int(uptime) & 0xFFFFFFFF)
        try:
            bus.send(encode(msg, self.config.local_node_id, self._status_tid, PRIORITY_LOW))
        except DriverIOError:
            self.send_failures += 1  # our own status matters less than the command
        self._status_tid = (self._status_tid + 1) & 31

    def readable_fds(self) -> list[tuple[int, Callable[[], object]]]:
        fd = self._link.fileno() if self._open else None
        return [] if fd is None else [(fd, self.telemetry)]

    def _poll_internal(self) -> list[EscTelemetry]:
        frames = self._link.receive(self._note_bad)
        return self.decode_frames(frames, self.clock.now_ns()) if frames else []

    def decode_frames(self, frames: list[Any], now_ns: int) -> list[EscTelemetry]:
        """Received CAN frames -> the ESC telemetry they complete, stamped ``now_ns``."""
        out: list[EscTelemetry] = []
        feed = self._link.decoder.feed
        watch = self._watch
        for f in frames:
            d = feed(f)
            if d is None:
                continue
            msg = d.msg
            if type(msg) is EscStatus:
                watch.frame(d.source_node, now_ns)
                if msg.esc_index >= self.N_MOTORS:
                    self._note_bad(1, f"esc.Status for esc_index {msg.esc_index}")
                    continue
                out.append(
                    EscTelemetry(
                        now_ns,
                        msg.esc_index,
                        float(msg.rpm),
                        msg.voltage_V,
                        msg.current_A,
                        msg.temperature_K,
                        msg.error_count,
                    )
                )
            elif type(msg) is NodeStatus:
                watch.status(d.source_node, msg, now_ns)
        return out

    def health(self) -> DeviceHealth:
        h = super().health()
        parts = [self._watch.summary(self.clock.now_ns())] if self._open else []
        if self.send_failures:
            parts.append(f"{self.send_failures} send failures")
        if h.detail:
            parts.append(h.detail)
        return dataclasses.replace(h, detail="; ".join(parts))
