"""The VN-100 twin: the sensor side of the serial protocol, transport-independent.

:class:`Vn100Emulator` answers ASCII commands with the bytes a VN-100 sends and produces its
asynchronous output, one 800 Hz IMU tick at a time; :mod:`drivers.vectornav.pty` puts it on a
pseudo-terminal so the real driver opens it with pyserial. Protocol facts and their sources
are in :mod:`drivers.vectornav.protocol` (VN-100 User Manual UM001 rev 2.22: sec. 4 binary
output, p.56 ``$VNASY``, p.63 register 6, p.73 register 76 (laid out as 75), p.94 ``$VNYMR``;
UM004 sec. 4.5 error codes).

Commands understood (``*XX`` accepted as "no checksum", as on the sensor):

* ``$VNWRG,75,<mode>,<divisor>,<groups>,<fields>``: binary output 1. Echoed with the sensor's
  own hex widths (``01``, ``%04X``), so ``...,1,128`` is answered ``...,01,0128``. The twin
  emulates the Common group only: other groups are answered ``$VNERR,07``.
* ``$VNWRG,06,<ador>[,<port>]``: ASCII async output type; 0 (off), 1 (``$VNYPR``) and 14
  (``$VNYMR``) are emulated, other types answer 07. ``$VNWRG,07,<Hz>[,<port>]``: its rate.
* ``$VNRRG,nn`` for registers 1 (model), 6, 7 and 75 (``0,0,00`` until first written).
* ``$VNASY,0|1`` pauses/resumes all async output (echoed; the echo form is assumed, as
  ArduPilot's driver expects one).
* Errors: bad or missing checksum 03, unknown command 04, too few/many parameters 05/06, bad
  value 07, unknown or unemulated register 08, write to read-only register 1 09, a line longer
  than the sensor's 256-character input buffer 02. Bytes before the last ``$`` of a line are
  ignored.

Output timing: the caller steps the 800 Hz base clock with :meth:`Vn100Emulator.tick`; tick
``k`` carries a binary frame when ``k % divisor == 0`` (:meth:`Vn100Emulator.due`) and an ASCII
line when ``k % (800 // Hz) == 0``. The twin starts like a sensor streaming ASCII ``$VNYMR`` at
40 Hz with binary output off, so a driver has to configure it.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np

from control.record import record
from drivers.vectornav.protocol import (
    ASYNC_MODE_BOTH,
    GROUP_COMMON,
    IMU_RATE_HZ,
    REG_ASYNC_OUTPUT_FREQ,
    REG_ASYNC_OUTPUT_TYPE,
    REG_BINARY_OUTPUT_1,
    REG_MODEL_NUMBER,
    BinaryOutputConfig,
    InvalidLine,
    Quat,
    Vec3,
    VectorNavProtocolError,
    VnErrorCode,
    build_command,
    build_error,
    encode_common,
    format_ymr_values,
    format_ypr_values,
    parse_command,
    validate_common_mask,
)

__all__ = [
    "ADOR_OFF",
    "ADOR_YMR",
    "ADOR_YPR",
    "EmulatorStats",
    "Vn100Emulator",
    "Vn100Faults",
    "VnSample",
    "ypr_deg_from_quaternion",
]

ADOR_OFF: Final = 0
ADOR_YPR: Final = 1
ADOR_YMR: Final = 14
_ADOR_HEADERS: Final = {ADOR_YPR: "VNYPR", ADOR_YMR: "VNYMR"}
#: Register 7 rates the sensor accepts (Hz); each divides 800 Hz.
ASCII_RATES_HZ: Final = frozenset({1, 2, 4, 5, 10, 20, 25, 40, 50, 100, 200})
#: The sensor's serial input buffer (UM004 error 2: "a 256 character input buffer").
INPUT_BUFFER: Final = 256

_DEC: Final = re.compile(r"[0-9]{1,5}")
_HEX2: Final = re.compile(r"[0-9A-Fa-f]{1,2}")
_HEX4: Final = re.compile(r"[0-9A-Fa-f]{1,4}")
_EOL: Final = re.compile(rb"[\r\n]")


@record
class VnSample:
    """What the sensor measures at one instant, in the VN-100's units and body frame.

    ``quaternion_xyzw`` is scalar-last; ``angular_rate_rad_s`` and ``accel_m_s2`` are the
    compensated (filtered) values of the AngularRate/Accel fields; ``imu_*`` are the
    uncompensated values of the Imu field. YPR, when requested, is derived from the quaternion.
    """

    time_startup_ns: int
    quaternion_xyzw: Quat
    angular_rate_rad_s: Vec3
    accel_m_s2: Vec3
    imu_accel_m_s2: Vec3
    imu_gyro_rad_s: Vec3


def ypr_deg_from_quaternion(q_xyzw: Quat) -> Vec3:
    """(yaw, pitch, roll) in degrees, the 3-2-1 Euler angles of the unit quaternion (x,y,z,w).

    The same convention as :func:`control.so3.euler_zyx_deg` (which returns roll first).
    """
    x, y, z, w = q_xyzw
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    yaw = math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - x * z))))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return (math.degrees(yaw), math.degrees(pitch), math.degrees(roll))


_PROBABILITIES: Final = frozenset(
    {"drop_probability", "corrupt_probability", "truncate_probability", "garbage_probability"}
)
_COUNTS: Final = {"drop_burst_frames": 1, "garbage_max_bytes": 1, "latency_ticks": 0}
_FLAGS: Final = frozenset({"stuck", "stuck_freezes_time"})


@dataclass(slots=True)
class Vn100Faults:
    """Fault knobs, read at every tick, so they can be changed while the twin runs.

    Every assignment is validated (a misspelt name raises AttributeError: the class has slots).

    * ``drop_probability`` (float; 0; per due frame): start a drop burst; the burst drops
      ``drop_burst_frames`` (int >= 1; 1) consecutive frames including this one.
    * ``corrupt_probability`` (float; 0; per sent frame): flip one random bit in one random
      byte after the sync byte, which the CRC then rejects.
    * ``truncate_probability`` (float; 0; per sent frame): send only the first 1..len-1 bytes.
    * ``garbage_probability`` (float; 0; per base tick): send 1..``garbage_max_bytes`` (int >= 1;
      16) random bytes before the tick's output.
    * ``stuck`` (bool; False): repeat the last sample seen before the fault began; the time
      field keeps advancing unless ``stuck_freezes_time`` (bool; False).
    * ``latency_ticks`` (int >= 0; 0; base ticks of 1/800 s): hold each tick's output back this
      long (byte order is kept). Command replies are not delayed.

    Disconnecting is a method of the emulator (:meth:`Vn100Emulator.disconnect`).
    """

    drop_probability: float = 0.0
    drop_burst_frames: int = 1
    corrupt_probability: float = 0.0
    truncate_probability: float = 0.0
    garbage_probability: float = 0.0
    garbage_max_bytes: int = 16
    stuck: bool = False
    stuck_freezes_time: bool = False
    latency_ticks: int = 0

    def __setattr__(self, name: str, value: object) -> None:
        if name in _PROBABILITIES:
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not 0.0 <= value <= 1.0
            ):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
            value = float(value)
        elif name in _COUNTS:
            low = _COUNTS[name]
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        elif name in _FLAGS and not isinstance(value, bool):
            raise ValueError(f"{name} must be a bool, got {value!r}")
        object.__setattr__(self, name, value)


@dataclass(slots=True)
class EmulatorStats:
    """What the twin did (monotonic counters): lets tests check faults really happened."""

    ticks: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    frames_corrupted: int = 0
    frames_truncated: int = 0
    ascii_lines_sent: int = 0
    garbage_bytes: int = 0
    commands: int = 0
    errors_sent: int = 0
    input_ignored_bytes: int = 0


class Vn100Emulator:
    """A VN-100 on one serial port, as a state machine: bytes in, bytes out, no I/O.

    ``rng`` drives every random fault (pass a seeded ``numpy.random.Generator``; it is drawn
    from only while a random fault is enabled, so a run without faults does not consume it).
    ``serial_port`` (1 or 2) is the port this twin is: binary output with async mode 1/2
    appears only on that port, 3 on both. Fields the sample does not carry are filled from
    the constructor: ``mag_gauss``, ``temperature_c``, ``pressure_kpa``, ``vpe_status``;
    TimeSyncIn and SyncInCnt are 0; DeltaThetaVel integrates the uncompensated gyro/accel
    over one output period.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        serial_port: int = 1,
        model: str = "VN-100T-CR",
        ascii_output_type: int = ADOR_YMR,
        ascii_output_hz: int = 40,
        mag_gauss: Vec3 = (0.2, 0.0, 0.45),
        temperature_c: float = 25.0,
        pressure_kpa: float = 101.325,
        vpe_status: int = 0,
    ) -> None:
        if serial_port not in (1, 2):
            raise ValueError(f"serial_port must be 1 or 2, got {serial_port!r}")
        if ascii_output_type not in (ADOR_OFF, *_ADOR_HEADERS):
            raise ValueError(
                f"ascii_output_type must be one of {[ADOR_OFF, *_ADOR_HEADERS]}, "
                f"got {ascii_output_type!r}"
            )
        if ascii_output_hz not in ASCII_RATES_HZ:
            raise ValueError(
                f"ascii_output_hz must be one of {sorted(ASCII_RATES_HZ)}, got {ascii_output_hz!r}"
            )
        if not (0 < len(model) <= 24 and model.isprintable() and model.isascii()) or any(
            c in model for c in ",*$"
        ):
            raise ValueError(f"model must be printable ASCII without ',' or '*', got {model!r}")
        self._rng = rng
        self._port = serial_port
        self._model = model
        self._factory = (ascii_output_type, ascii_output_hz)
        self._mag = tuple(float(m) for m in mag_gauss)
        self._temperature_c = float(temperature_c)
        self._pressure_kpa = float(pressure_kpa)
        self._vpe_status = int(vpe_status)
        self.faults = Vn100Faults()
        self.stats = EmulatorStats()
        self._k = 0
        self._inbuf = bytearray()
        self._connected = True
        self._queue: deque[tuple[int, bytes]] = deque()
        self._last_sample: VnSample | None = None
        self._stuck_sample: VnSample | None = None
        self._drop_left = 0
        self._binary: BinaryOutputConfig | None = None
        self._ador: dict[int, int] = {}
        self._adof: dict[int, int] = {}
        self._paused = False
        self.power_cycle()

    # -- configuration state ----------------------------------------------------------------

    def power_cycle(self) -> None:
        """Back to the start-up state: binary output off, ASCII output as constructed, input
        and delayed output dropped. The base tick counter keeps counting."""
        ador, adof = self._factory
        self._binary = None
        self._ador = {1: ador, 2: ador}
        self._adof = {1: adof, 2: adof}
        self._paused = False
        self._inbuf.clear()
        self._queue.clear()
        self._drop_left = 0

    @property
    def binary_output(self) -> BinaryOutputConfig | None:
        """The register-75 configuration last written, or None if never written."""
        return self._binary

    @property
    def ascii_output_type(self) -> int:
        """Register 6 (ADOR) for this twin's port: 0 off, 1 YPR, 14 YMR."""
        return self._ador[self._port]

    @property
    def base_tick(self) -> int:
        """Index of the next 800 Hz tick :meth:`tick` will produce."""
        return self._k

    def _binary_active(self) -> bool:
        b = self._binary
        return (
            b is not None
            and b.rate_divisor > 0
            and b.async_mode in (self._port, ASYNC_MODE_BOTH)
            and not self._paused
        )

    @property
    def output_rate_hz(self) -> float:
        """Binary frames per second on this port (800 / divisor), 0 when off or paused."""
        b = self._binary
        return IMU_RATE_HZ / b.rate_divisor if b is not None and self._binary_active() else 0.0

    def due(self, k: int) -> bool:
        """True if base tick ``k`` carries a binary frame under the current configuration."""
        b = self._binary
        return b is not None and self._binary_active() and k % b.rate_divisor == 0

    def ascii_due(self, k: int) -> bool:
        """True if base tick ``k`` carries an ASCII async line (register 6/7)."""
        if self._paused or self._ador[self._port] == ADOR_OFF:
            return False
        return k % (IMU_RATE_HZ // self._adof[self._port]) == 0

    # -- connection ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """False between :meth:`disconnect` and :meth:`reconnect`."""
        return self._connected

    def disconnect(self) -> None:
        """Cable pulled: no output, input ignored; bytes in flight (latency queue) are lost."""
        self._connected = False
        self._queue.clear()
        self._inbuf.clear()

    def reconnect(self) -> None:
        """Cable back: output resumes with the configuration the sensor kept."""
        self._connected = True

    # -- commands -------------------------------------------------------------------------

    def handle_input(self, data: bytes) -> bytes:
        """Consume bytes from the host; return the sensor's replies (CR LF terminated)."""
        if not self._connected:
            self.stats.input_ignored_bytes += len(data)
            return b""
        self._inbuf += data
        out: list[bytes] = []
        while True:
            m = _EOL.search(self._inbuf)
            if m is None:
                break
            line = bytes(self._inbuf[: m.start()])
            del self._inbuf[: m.end()]
            reply = self._handle_line(line)
            if reply:
                out.append(reply)
        if len(self._inbuf) > INPUT_BUFFER:
            self._inbuf.clear()
            out.append(self._error(VnErrorCode.SERIAL_BUFFER_OVERFLOW))
        return b"".join(out)

    def _error(self, code: VnErrorCode) -> bytes:
        self.stats.errors_sent += 1
        return build_error(int(code))

    def _handle_line(self, line: bytes) -> bytes:
        start = line.rfind(b"$")
        if start < 0:
            return b""  # noise between commands: nothing to answer
        if len(line) - start > INPUT_BUFFER:
            return self._error(VnErrorCode.SERIAL_BUFFER_OVERFLOW)
        self.stats.commands += 1
        parsed = parse_command(line[start:], accept_unchecked=True)
        if isinstance(parsed, InvalidLine):
            if parsed.bad_checksum or b"*" not in line[start:]:
                return self._error(VnErrorCode.INVALID_CHECKSUM)
            return self._error(VnErrorCode.INVALID_COMMAND)
        cmd, fields = parsed
        if cmd == "VNWRG":
            return self._write_register(fields)
        if cmd == "VNRRG":
            return self._read_register(fields)
        if cmd == "VNASY":
            if len(fields) != 1:
                code = (
                    VnErrorCode.NOT_ENOUGH_PARAMETERS
                    if not fields
                    else VnErrorCode.TOO_MANY_PARAMETERS
                )
                return self._error(code)
            if fields[0] not in ("0", "1"):
                return self._error(VnErrorCode.INVALID_PARAMETER)
            self._paused = fields[0] == "0"
            return build_command(f"VNASY,{fields[0]}")
        return self._error(VnErrorCode.INVALID_COMMAND)

    def _write_register(self, fields: tuple[str, ...]) -> bytes:
        if not fields:
            return self._error(VnErrorCode.NOT_ENOUGH_PARAMETERS)
        if not _DEC.fullmatch(fields[0]):
            return self._error(VnErrorCode.INVALID_REGISTER)
        reg, values = int(fields[0]), fields[1:]
        if reg == REG_BINARY_OUTPUT_1:
            return self._write_binary_output(values)
        if reg in (REG_ASYNC_OUTPUT_TYPE, REG_ASYNC_OUTPUT_FREQ):
            return self._write_async(reg, values)
        if reg == REG_MODEL_NUMBER:
            return self._error(VnErrorCode.UNAUTHORIZED_ACCESS)
        return self._error(VnErrorCode.INVALID_REGISTER)

    def _write_binary_output(self, values: tuple[str, ...]) -> bytes:
        if len(values) < 4:
            return self._error(VnErrorCode.NOT_ENOUGH_PARAMETERS)
        mode, div, groups = values[:3]
        if not (_DEC.fullmatch(mode) and _DEC.fullmatch(div) and _HEX2.fullmatch(groups)):
            return self._error(VnErrorCode.INVALID_PARAMETER)
        group_bits = int(groups, 16)
        n_words = bin(group_bits).count("1")
        if len(values) > 3 + max(n_words, 1):
            return self._error(VnErrorCode.TOO_MANY_PARAMETERS)
        if group_bits != GROUP_COMMON or not _HEX4.fullmatch(values[3]):
            return self._error(VnErrorCode.INVALID_PARAMETER)  # the twin has the Common group only
        try:
            mask = validate_common_mask(int(values[3], 16))
            config = BinaryOutputConfig(int(mode), int(div), mask)
        except VectorNavProtocolError:
            return self._error(VnErrorCode.INVALID_PARAMETER)
        self._binary = config
        self._drop_left = 0
        return build_command(",".join(("VNWRG", f"{REG_BINARY_OUTPUT_1:02d}", *config.values())))

    def _write_async(self, reg: int, values: tuple[str, ...]) -> bytes:
        if not values:
            return self._error(VnErrorCode.NOT_ENOUGH_PARAMETERS)
        if len(values) > 2:
            return self._error(VnErrorCode.TOO_MANY_PARAMETERS)
        if not all(_DEC.fullmatch(v) for v in values):
            return self._error(VnErrorCode.INVALID_PARAMETER)
        value = int(values[0])
        port = int(values[1]) if len(values) == 2 else self._port
        allowed = (ADOR_OFF, *_ADOR_HEADERS) if reg == REG_ASYNC_OUTPUT_TYPE else ASCII_RATES_HZ
        if port not in (1, 2) or value not in allowed:
            return self._error(VnErrorCode.INVALID_PARAMETER)
        (self._ador if reg == REG_ASYNC_OUTPUT_TYPE else self._adof)[port] = value
        return build_command(",".join(("VNWRG", f"{reg:02d}", str(value), *values[1:])))

    def _read_register(self, fields: tuple[str, ...]) -> bytes:
        if not fields:
            return self._error(VnErrorCode.NOT_ENOUGH_PARAMETERS)
        if len(fields) > 1:
            return self._error(VnErrorCode.TOO_MANY_PARAMETERS)
        if not _DEC.fullmatch(fields[0]):
            return self._error(VnErrorCode.INVALID_REGISTER)
        reg = int(fields[0])
        if reg == REG_BINARY_OUTPUT_1:
            b = self._binary
            vals: tuple[str, ...] = ("0", "0", "00") if b is None else b.values()
        elif reg == REG_ASYNC_OUTPUT_TYPE:
            vals = (str(self._ador[self._port]),)
        elif reg == REG_ASYNC_OUTPUT_FREQ:
            vals = (str(self._adof[self._port]),)
        elif reg == REG_MODEL_NUMBER:
            vals = (self._model,)
        else:
            return self._error(VnErrorCode.INVALID_REGISTER)
        return build_command(",".join(("VNRRG", f"{reg:02d}", *vals)))

    # -- output ---------------------------------------------------------------------------

    def frame_for(self, sample: VnSample) -> bytes | None:
        """The binary frame for ``sample`` with the configured fields; None if output is off.

        No faults are applied here (see :meth:`tick`).
        """
        b = self._binary
        if b is None or not self._binary_active():
            return None
        mask = b.fields
        fields: dict[str, tuple[float, ...] | float | int] = {
            "time_startup_ns": sample.time_startup_ns,
            "time_syncin_ns": 0,
            "quaternion_xyzw": sample.quaternion_xyzw,
            "angular_rate_rad_s": sample.angular_rate_rad_s,
            "accel_m_s2": sample.accel_m_s2,
            "imu_accel_m_s2": sample.imu_accel_m_s2,
            "imu_gyro_rad_s": sample.imu_gyro_rad_s,
            "mag_gauss": self._mag,
            "temperature_c": self._temperature_c,
            "pressure_kpa": self._pressure_kpa,
            "vpe_status": self._vpe_status,
            "sync_in_count": 0,
        }
        if mask & 0x0008:
            fields["ypr_deg"] = ypr_deg_from_quaternion(sample.quaternion_xyzw)
        if mask & 0x0800:
            dt = b.rate_divisor / IMU_RATE_HZ
            fields["delta_time_s"] = dt
            fields["delta_theta_deg"] = tuple(math.degrees(w) * dt for w in sample.imu_gyro_rad_s)
            fields["delta_velocity_m_s"] = tuple(a * dt for a in sample.imu_accel_m_s2)
        return encode_common(fields, mask)

    def _ascii_line(self, sample: VnSample) -> bytes:
        ador = self._ador[self._port]
        ypr = ypr_deg_from_quaternion(sample.quaternion_xyzw)
        if ador == ADOR_YPR:
            values = format_ypr_values(ypr)
        else:
            values = format_ymr_values(ypr, self._mag, sample.accel_m_s2, sample.angular_rate_rad_s)
        self.stats.ascii_lines_sent += 1
        return build_command(f"{_ADOR_HEADERS[ador]},{values}")

    def _effective_sample(self, sample: VnSample) -> VnSample:
        if not self.faults.stuck:
            self._stuck_sample = None
            self._last_sample = sample
            return sample
        if self._stuck_sample is None:
            self._stuck_sample = self._last_sample or sample
        held = self._stuck_sample
        if self.faults.stuck_freezes_time or held.time_startup_ns == sample.time_startup_ns:
            return held
        return VnSample(
            sample.time_startup_ns,
            held.quaternion_xyzw,
            held.angular_rate_rad_s,
            held.accel_m_s2,
            held.imu_accel_m_s2,
            held.imu_gyro_rad_s,
        )

    def _frame_faults(self, frame: bytes) -> bytes:
        f, rng, st = self.faults, self._rng, self.stats
        if self._drop_left > 0:
            self._drop_left -= 1
            st.frames_dropped += 1
            return b""
        if f.drop_probability > 0.0 and rng.random() < f.drop_probability:
            self._drop_left = f.drop_burst_frames - 1
            st.frames_dropped += 1
            return b""
        if f.corrupt_probability > 0.0 and rng.random() < f.corrupt_probability:
            buf = bytearray(frame)
            buf[int(rng.integers(1, len(buf)))] ^= 1 << int(rng.integers(0, 8))
            frame = bytes(buf)
            st.frames_corrupted += 1
        if f.truncate_probability > 0.0 and rng.random() < f.truncate_probability:
            frame = frame[: int(rng.integers(1, len(frame)))]
            st.frames_truncated += 1
        st.frames_sent += 1
        return frame

    def tick(self, sample: VnSample) -> bytes:
        """Advance the 800 Hz base clock by one tick; return what the sensor sends in it.

        That is: garbage (fault), the binary frame if :meth:`due`, the ASCII async line if
        due, all held back ``faults.latency_ticks`` ticks; nothing while disconnected.
        """
        k = self._k
        self._k += 1
        self.stats.ticks += 1
        if not self._connected:
            return b""
        f = self.faults
        out = b""
        if f.garbage_probability > 0.0 and self._rng.random() < f.garbage_probability:
            junk = self._rng.bytes(int(self._rng.integers(1, f.garbage_max_bytes + 1)))
            self.stats.garbage_bytes += len(junk)
            out += junk
        effective = self._effective_sample(sample)
        if self.due(k):
            frame = self.frame_for(effective)
            if frame is not None:
                out += self._frame_faults(frame)
        if self.ascii_due(k):
            out += self._ascii_line(effective)
        if f.latency_ticks == 0 and not self._queue:
            return out
        if out:
            self._queue.append((k + f.latency_ticks, out))
        released: list[bytes] = []
        while self._queue and self._queue[0][0] <= k:
            released.append(self._queue.popleft()[1])
        return b"".join(released)
