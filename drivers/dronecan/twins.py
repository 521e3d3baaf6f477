"""DroneCAN node twins: the probes' air-data nodes and the four ESCs, fed by the simulator.

They are peers of the real nodes: they put the same frames on a python-can bus as an
ArduPilot AP_Periph airspeed node and a DroneCAN ESC do, and the real drivers of
:mod:`drivers.dronecan.drivers` read them. Nothing here touches a bus: each twin's
``step(now_ns, world)`` returns the frames it sends in this step, and the owner
(:class:`drivers.twins.WireTwins`) puts them on the bus and hands received frames back. Time is
the owner's injected clock only, so the same seed and inputs give the same frames.

* :class:`AirDataNodeTwin` sends ``air_data.RawAirData`` at ``rate_hz`` with
  ``differential_pressure`` = ``world.probe_dp()[probe_index]`` (Pa), ``static_pressure`` NaN
  and the sensor temperature in ``static_air_temperature`` (K), as AP_Periph fills them, and
  ``protocol.NodeStatus`` at 1 Hz.
* :class:`EscNodeTwin` receives ``esc.RawCommand`` broadcasts (its ``esc_index`` entry), sends
  ``esc.Status`` at ``rate_hz`` from ``world.esc_readings()[esc_index]`` and NodeStatus at 1 Hz,
  and stops its motor (speed 0) when no RawCommand arrived for ``command_timeout_s``, as real
  DroneCAN ESCs do: the last line of defence when the host dies.
* :class:`EscBankTwin` holds the four ESC nodes, because the stand takes all four speed
  setpoints at once: ``world.command_speed((w1, w2, w3, w4))``. Command -> speed uses the
  inverse of the driver's :class:`~drivers.dronecan.drivers.ThrustCurve` (cmd/8191 =
  sqrt(T/full_thrust_N) -> T) and then ``world.speed_for_thrust(T)``.

Faults (:class:`NodeFaults`, per node, settable while running): dropped transfers, latency in
steps, corrupted frames (a payload bit of a multi-frame transfer: the transfer CRC fails; the
tail byte of a single frame: SOT cleared or toggle set), stuck values, a silent node.

Encoding: the payloads are packed with ``struct`` here (the ``dronecan`` library costs about
110 µs per transfer, which would dominate a lockstep run); tests check every frame against the
library's decoder. Float16 fields are rounded to nearest (the library, converting through
float32, can differ by one unit in the last place on exact ties).
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import can
import numpy as np

from drivers.dronecan.codec import (
    _BASE_CRC,
    PRIORITY_LOW,
    PRIORITY_MEDIUM,
    Decoder,
    EscStatus,
    NodeStatus,
    RawAirData,
    RawCommand,
    _frames_from_payload,
    _message_can_id,
    message_type,
    pack_node_status,
)
from drivers.dronecan.drivers import ThrustCurve

__all__ = [
    "AirDataNodeTwin",
    "EscBankTwin",
    "EscNodeTwin",
    "NodeFaults",
    "WorldCache",
    "encode_esc_status",
    "encode_node_status",
    "encode_raw_air_data",
    "frames_for_payload",
]

_SOT: Final = 0x80
_EOT: Final = 0x40
_TOGGLE: Final = 0x20
_F16_MAX: Final = 65504.0
_NODE_STATUS_PERIOD_NS: Final = 1_000_000_000
_ESC_HEAD: Final = struct.Struct("<Ieee")
_ESC_TAIL: Final = struct.Struct(">I")
_AIR: Final = struct.Struct("<Bffeeee")


# --------------------------------------------------------------------------------------------
# Encoders (struct; the wire layout is documented in drivers.dronecan.codec)
# --------------------------------------------------------------------------------------------


def frames_for_payload(
    data_type_id: int, payload: bytes, source_node: int, transfer_id: int, priority: int
) -> list[can.Message]:
    """The frames of one message transfer: one frame up to 7 bytes, else the LE transfer CRC
    followed by the payload in 7-byte chunks, each frame ending in its tail byte (the codec's
    framing, shared with the drivers)."""
    return _frames_from_payload(
        _message_can_id(priority, data_type_id, source_node),
        _BASE_CRC[message_type(data_type_id).DATA_TYPE_ID],
        payload,
        transfer_id & 0x1F,
    )


def _f16(x: float) -> float:
    # The DSDL float16 saturates (as the library does); struct would raise OverflowError.
    if x > _F16_MAX:
        return _F16_MAX
    if x < -_F16_MAX:
        return -_F16_MAX
    return x


def pack_esc_status(m: EscStatus) -> bytes:
    """The 14-byte payload: u32 error_count, f16 V, f16 A, f16 K, int18 rpm, uint7 %, uint5
    index, 2 pad bits (the last 32 bits are one MSB-first bit stream, rpm low byte first)."""
    u = m.rpm & 0x3FFFF
    c = ((u & 0xFF) << 10) | (((u >> 8) & 0xFF) << 2) | ((u >> 16) & 0x3)
    x = (c << 14) | ((m.power_rating_pct & 0x7F) << 7) | ((m.esc_index & 0x1F) << 2)
    head = _ESC_HEAD.pack(
        m.error_count, _f16(m.voltage_V), _f16(m.current_A), _f16(m.temperature_K)
    )
    return head + _ESC_TAIL.pack(x)


def pack_raw_air_data(m: RawAirData) -> bytes:
    """The 17-byte payload (no covariance): u8 flags, f32 static and differential pressure
    (Pa), f16 static-sensor, diff-sensor, static-air and pitot temperatures (K)."""
    return _AIR.pack(
        m.flags,
        m.static_pressure_Pa,
        m.differential_pressure_Pa,
        _f16(m.static_pressure_sensor_temperature_K),
        _f16(m.differential_pressure_sensor_temperature_K),
        _f16(m.static_air_temperature_K),
        _f16(m.pitot_temperature_K),
    )


def encode_esc_status(
    m: EscStatus, source_node: int, transfer_id: int, priority: int = PRIORITY_MEDIUM
) -> list[can.Message]:
    return frames_for_payload(
        EscStatus.DATA_TYPE_ID, pack_esc_status(m), source_node, transfer_id, priority
    )


def encode_raw_air_data(
    m: RawAirData, source_node: int, transfer_id: int, priority: int = PRIORITY_MEDIUM
) -> list[can.Message]:
    if m.covariance:
        raise ValueError("the twin encoder sends RawAirData without covariance")
    return frames_for_payload(
        RawAirData.DATA_TYPE_ID, pack_raw_air_data(m), source_node, transfer_id, priority
    )


def encode_node_status(
    m: NodeStatus, source_node: int, transfer_id: int, priority: int = PRIORITY_LOW
) -> list[can.Message]:
    return frames_for_payload(
        NodeStatus.DATA_TYPE_ID, pack_node_status(m), source_node, transfer_id, priority
    )


# --------------------------------------------------------------------------------------------
# Faults
# --------------------------------------------------------------------------------------------

_PROBABILITIES: Final = frozenset({"drop_probability", "corrupt_probability"})


@dataclass(slots=True)
class NodeFaults:
    """Fault knobs of one node twin, read every step (assignments are validated; a misspelt
    name raises AttributeError because the class has slots).

    * ``drop_probability`` (float 0..1; 0; per transfer): the transfer is not sent.
    * ``corrupt_probability`` (float 0..1; 0; per transfer): one frame is damaged: a payload
      bit of a multi-frame transfer (the transfer CRC fails) or the tail byte of a
      single-frame one (SOT cleared or toggle set), so the receiver must reject it.
    * ``latency_steps`` (int >= 0; 0; owner steps): frames leave this many steps late.
    * ``stuck`` (bool; false): keep sending the values of the moment the fault began.
    * ``silent`` (bool; false): no frames at all (a node with a dead transmitter; an ESC
      keeps receiving commands).
    * ``errors_per_status`` (int >= 0; 0): an ESC's error counter rises by this much with
      each esc.Status it sends (a desyncing or overheating ESC).
    """

    drop_probability: float = 0.0
    corrupt_probability: float = 0.0
    latency_steps: int = 0
    stuck: bool = False
    silent: bool = False
    errors_per_status: int = 0

    def __setattr__(self, name: str, value: object) -> None:
        if name in _PROBABILITIES:
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not 0.0 <= value <= 1.0
            ):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
            value = float(value)
        elif name in ("latency_steps", "errors_per_status"):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        elif name in ("stuck", "silent") and not isinstance(value, bool):
            raise ValueError(f"{name} must be a bool, got {value!r}")
        object.__setattr__(self, name, value)


@dataclass(slots=True)
class NodeTwinStats:
    """What a node twin did (monotonic counters)."""

    transfers: int = 0
    frames_sent: int = 0
    dropped: int = 0
    corrupted: int = 0
    silenced: int = 0


class _Transmitter:
    """Framing, transfer ids, faults and the latency queue of one node."""

    def __init__(self, node_id: int, rng: np.random.Generator, faults: NodeFaults) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.rng = rng
        self.faults = faults
        self.stats = NodeTwinStats()
        self._tids: dict[int, int] = {}
        self._step = 0
        self._queue: deque[tuple[int, list[can.Message]]] = deque()

    def publish(self, data_type_id: int, payload: bytes, priority: int) -> None:
        f, st = self.faults, self.stats
        tid = self._tids.get(data_type_id, 0)
        self._tids[data_type_id] = (tid + 1) & 0x1F
        st.transfers += 1
        if f.silent:
            st.silenced += 1
            return
        if f.drop_probability > 0.0 and self.rng.random() < f.drop_probability:
            st.dropped += 1
            return
        frames = frames_for_payload(data_type_id, payload, self.node_id, tid, priority)
        if f.corrupt_probability > 0.0 and self.rng.random() < f.corrupt_probability:
            self._corrupt(frames)
            st.corrupted += 1
        self._queue.append((self._step + f.latency_steps, frames))

    def _corrupt(self, frames: list[can.Message]) -> None:
        rng = self.rng
        msg = frames[int(rng.integers(len(frames)))]
        data = bytearray(msg.data)
        if len(frames) > 1:
            data[int(rng.integers(len(data) - 1))] ^= 1 << int(rng.integers(8))
        else:
            data[-1] ^= _SOT if rng.random() < 0.5 else _TOGGLE
        msg.data = data

    def release(self) -> list[can.Message]:
        """End of a step: the frames due now (latency applied); advances the step count."""
        step = self._step
        self._step += 1
        q = self._queue
        if not q:
            return []
        if self.faults.silent:
            self.stats.silenced += len(q)
            q.clear()
            return []
        out: list[can.Message] = []
        while q and q[0][0] <= step:
            out.extend(q.popleft()[1])
        self.stats.frames_sent += len(out)
        return out


class WorldCache:
    """What the stand reports in one step, read at most once per step (each read of the
    sensor models advances their noise)."""

    __slots__ = ("_dp", "_esc", "world")

    def __init__(self, world: Any) -> None:
        self.world = world
        self._dp: tuple[float, ...] | None = None
        self._esc: tuple[Any, ...] | None = None

    def probe_dp(self) -> tuple[float, ...]:
        if self._dp is None:
            self._dp = tuple(self.world.probe_dp())
        return self._dp

    def esc_readings(self) -> tuple[Any, ...]:
        if self._esc is None:
            self._esc = tuple(self.world.esc_readings())
        return self._esc


def _next_due(next_ns: int, now_ns: int, period_ns: int) -> int:
    """The next deadline after ``now_ns`` on the grid next_ns + k period (skips missed ones,
    as a node does not send stale samples)."""
    return next_ns + period_ns * max(1, 1 + (now_ns - next_ns) // period_ns)


# --------------------------------------------------------------------------------------------
# Nodes
# --------------------------------------------------------------------------------------------


class _NodeBase:
    def __init__(
        self,
        node_id: int,
        rate_hz: float,
        rng: np.random.Generator | None,
        faults: NodeFaults | None,
        phase_s: float,
    ) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.node_id = node_id
        self.rate_hz = float(rate_hz)
        self._period_ns = round(1e9 / rate_hz)
        self._phase_ns = round(phase_s * 1e9)
        self.tx = _Transmitter(
            node_id,
            rng if rng is not None else np.random.default_rng(node_id),
            faults or NodeFaults(),
        )
        self._boot_ns: int | None = None
        self._next_data_ns = 0
        self._next_status_ns = 0
        self.health = NodeStatus.HEALTH_OK
        self.mode = NodeStatus.MODE_OPERATIONAL

    @property
    def faults(self) -> NodeFaults:
        return self.tx.faults

    @property
    def stats(self) -> NodeTwinStats:
        return self.tx.stats

    def _start(self, now_ns: int) -> None:
        self._boot_ns = now_ns
        self._next_data_ns = now_ns + self._phase_ns
        self._next_status_ns = now_ns + self._phase_ns

    def _status(self, now_ns: int) -> None:
        boot = self._boot_ns if self._boot_ns is not None else now_ns
        self._next_status_ns = _next_due(self._next_status_ns, now_ns, _NODE_STATUS_PERIOD_NS)
        msg = NodeStatus(
            uptime_sec=((now_ns - boot) // 1_000_000_000) & 0xFFFFFFFF,
            health=self.health,
            mode=self.mode,
        )
        self.tx.publish(NodeStatus.DATA_TYPE_ID, pack_node_status(msg), PRIORITY_LOW)


class AirDataNodeTwin(_NodeBase):
    """One differential-pressure probe node (see the module docstring).

    ``probe_index`` selects the probe in ``world.probe_dp()``; ``rate_hz`` (Hz) is the
    RawAirData rate; ``phase_s`` (s) delays the node's first output; ``temperature_K`` is the
    sensor temperature it reports.
    """

    def __init__(
        self,
        node_id: int,
        probe_index: int,
        *,
        rate_hz: float = 100.0,
        rng: np.random.Generator | None = None,
        faults: NodeFaults | None = None,
        phase_s: float = 0.0,
        temperature_K: float = 293.15,
    ) -> None:
        super().__init__(node_id, rate_hz, rng, faults, phase_s)
        if probe_index < 0:
            raise ValueError(f"probe_index must be >= 0, got {probe_index}")
        self.probe_index = probe_index
        self.temperature_K = float(temperature_K)
        self._held_dp: float | None = None
        self.last_dp_Pa = math.nan

    def step(self, now_ns: int, world: WorldCache) -> list[can.Message]:
        """The frames this node sends in the step at ``now_ns`` (ns, injected clock)."""
        if self._boot_ns is None:
            self._start(now_ns)
        if now_ns >= self._next_data_ns:
            self._next_data_ns = _next_due(self._next_data_ns, now_ns, self._period_ns)
            if self.tx.faults.stuck:
                if self._held_dp is None:
                    self._held_dp = (
                        self.last_dp_Pa
                        if math.isfinite(self.last_dp_Pa)
                        else world.probe_dp()[self.probe_index]
                    )
                dp = self._held_dp
            else:
                self._held_dp = None
                dp = world.probe_dp()[self.probe_index]
            self.last_dp_Pa = dp
            msg = RawAirData(
                differential_pressure_Pa=dp, static_air_temperature_K=self.temperature_K
            )
            self.tx.publish(RawAirData.DATA_TYPE_ID, pack_raw_air_data(msg), PRIORITY_MEDIUM)
        if now_ns >= self._next_status_ns:
            self._status(now_ns)
        return self.tx.release()


class EscNodeTwin(_NodeBase):
    """One DroneCAN ESC (see the module docstring).

    ``esc_index`` (0..3) is the RawCommand entry it obeys and the rotor it drives;
    ``command_timeout_s`` (s): without a RawCommand this long the motor stops; ``rate_hz``
    (Hz): esc.Status rate; ``curve``: the thrust curve shared with the driver.
    """

    def __init__(
        self,
        esc_index: int,
        node_id: int,
        command_timeout_s: float = 0.1,
        *,
        rate_hz: float = 50.0,
        rng: np.random.Generator | None = None,
        faults: NodeFaults | None = None,
        phase_s: float = 0.0,
        curve: ThrustCurve | None = None,
    ) -> None:
        super().__init__(node_id, rate_hz, rng, faults, phase_s)
        if not 0 <= esc_index <= 31:
            raise ValueError(f"esc_index must be 0..31, got {esc_index}")
        if not command_timeout_s > 0.0:
            raise ValueError(f"command_timeout_s must be > 0, got {command_timeout_s!r}")
        self.esc_index = esc_index
        self.command_timeout_ns = round(command_timeout_s * 1e9)
        self.curve = curve or ThrustCurve()
        self.command_value = 0
        self.last_command_ns: int | None = None
        self.commands = 0
        self.timeouts = 0
        """Times the motor was stopped because commands stopped arriving."""
        self._stopped = True
        self._held: EscStatus | None = None
        self.error_count = 0

    def command(self, value: int, now_ns: int) -> None:
        """A RawCommand entry for this ESC arrived at ``now_ns``."""
        self.command_value = value
        self.last_command_ns = now_ns
        self.commands += 1

    def timed_out(self, now_ns: int) -> bool:
        """True when no command arrived within the timeout (or never)."""
        last = self.last_command_ns
        return last is None or now_ns - last > self.command_timeout_ns

    @property
    def running(self) -> bool:
        """False while the motor is stopped by the command timeout."""
        return not self._stopped

    def effective_command(self, now_ns: int) -> int:
        """The command the ESC acts on now: the last one, or 0 after the timeout."""
        if self.timed_out(now_ns):
            if not self._stopped and self.last_command_ns is not None:
                self.timeouts += 1
            self._stopped = True
            return 0
        self._stopped = False
        return self.command_value if self.command_value > 0 else 0  # no reverse on the stand

    def step(self, now_ns: int, world: WorldCache) -> list[can.Message]:
        """The frames this ESC sends in the step at ``now_ns`` (ns, injected clock)."""
        if self._boot_ns is None:
            self._start(now_ns)
        if now_ns >= self._next_data_ns:
            self._next_data_ns = _next_due(self._next_data_ns, now_ns, self._period_ns)
            if self.tx.faults.stuck and self._held is not None:
                msg = self._held
            else:
                r = world.esc_readings()[self.esc_index]
                rpm = round(float(r.rpm))
                cmd = 0 if self._stopped else self.command_value
                self.error_count = (self.error_count + self.tx.faults.errors_per_status) % 2**32
                msg = EscStatus(
                    esc_index=self.esc_index,
                    error_count=self.error_count,
                    voltage_V=float(r.voltage_V),
                    current_A=float(r.current_A),
                    temperature_K=float(r.temperature_K),
                    rpm=max(-(2**17), min(2**17 - 1, rpm)),
                    power_rating_pct=max(0, min(100, (100 * cmd + 4095) // 8191)),
                )
                self._held = msg if self.tx.faults.stuck else None
            self.tx.publish(EscStatus.DATA_TYPE_ID, pack_esc_status(msg), PRIORITY_MEDIUM)
        if now_ns >= self._next_status_ns:
            self._status(now_ns)
        return self.tx.release()


class EscBankTwin:
    """The four ESC twins and their one interface to the stand (see the module docstring).

    Lockstep use per step: ``receive(frames, now_ns)`` with what the host sent, ``apply(now_ns)``
    to set the rotor speed setpoints, then ``step(now_ns, world_cache)`` for the telemetry.
    """

    def __init__(self, nodes: Sequence[EscNodeTwin], world: Any) -> None:
        idx = sorted(n.esc_index for n in nodes)
        if idx != [0, 1, 2, 3]:
            raise ValueError(f"EscBankTwin needs the ESCs with esc_index 0..3, got {idx}")
        self.nodes = tuple(sorted(nodes, key=lambda n: n.esc_index))
        self.world = world
        self.decoder = Decoder([RawCommand.DATA_TYPE_ID])
        self.raw_commands = 0
        self._fresh = False
        self._last_speeds: tuple[float, float, float, float] | None = None
        self._speed_of_cmd: dict[tuple[ThrustCurve, int], float] = {}

    def receive(self, frames: Iterable[can.Message], now_ns: int) -> None:
        """Feed frames received from the bus; RawCommand broadcasts update the ESCs."""
        feed = self.decoder.feed
        for f in frames:
            d = feed(f)
            if d is None:
                continue
            cmd = d.msg.cmd  # type: ignore[union-attr]  # the decoder accepts RawCommand only
            self.raw_commands += 1
            self._fresh = True
            for node in self.nodes:
                if node.esc_index < len(cmd):
                    node.command(cmd[node.esc_index], now_ns)

    def _speed(self, node: EscNodeTwin, cmd: int) -> float:
        # speed_for_thrust may solve the rotor model numerically; commands are integers.
        key = (node.curve, cmd)
        w = self._speed_of_cmd.get(key)
        if w is None:
            w = float(self.world.speed_for_thrust(node.curve.thrust(cmd)))
            if len(self._speed_of_cmd) < 65536:
                self._speed_of_cmd[key] = w
        return w

    def speeds(self, now_ns: int) -> tuple[float, float, float, float]:
        """The rotor speed setpoints (rad/s) the ESCs hold now."""
        n0, n1, n2, n3 = self.nodes
        return (
            self._speed(n0, n0.effective_command(now_ns)),
            self._speed(n1, n1.effective_command(now_ns)),
            self._speed(n2, n2.effective_command(now_ns)),
            self._speed(n3, n3.effective_command(now_ns)),
        )

    def apply(self, now_ns: int) -> None:
        """Set the stand's speed setpoints if a command arrived or a timeout changed them."""
        speeds = self.speeds(now_ns)
        if self._fresh or speeds != self._last_speeds:
            self.world.command_speed(speeds)
            self._last_speeds = speeds
            self._fresh = False

    def step(self, now_ns: int, world: WorldCache) -> list[can.Message]:
        """The telemetry frames of all four ESCs in the step at ``now_ns``."""
        out: list[can.Message] = []
        for node in self.nodes:
            out.extend(node.step(now_ns, world))
        return out
