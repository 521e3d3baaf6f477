"""Fuzz harnesses: one ``one_input_<target>(data: bytes) -> None`` per target (docs/fuzzing.md).

Each harness turns arbitrary bytes into an input of its target, runs the target and raises
(``AssertionError`` or whatever escapes the target) when a property is violated. They need no
fuzzer: ``tests/fuzz_atheris.py`` drives them with atheris (libFuzzer), and
``tests/test_fuzz.py`` replays the checked-in seed corpus ``tests/fuzz_corpus/<target>/``
through them in CI. ``seed_inputs()`` builds that corpus (``fuzz_atheris.py --write-seeds``).

Targets and input formats:

``command``
    ``name LF payload``: the command name (UTF-8, invalid bytes replaced), a newline, the JSON
    payload given to :func:`rig.commands.decode_command` as is.
``config_toml``
    the bytes of a ``rig.toml``, written to a temporary file and loaded with
    :func:`rig.config.load_config` (UTF-8 decoding, ``tomllib``, ``from_dict``).
``config_doc``
    bytes read by :class:`Provider` (a small work-alike of ``atheris.FuzzedDataProvider``, so
    that the corpus replays without atheris) into a document for ``from_dict``: either the
    defaults of one or two sections with a few mutations (values replaced by any JSON-like
    value incl. None, NaN, huge integers; keys deleted or added), or sections built from
    scratch with keys drawn from the schema's field names.
``vn100``
    first byte: chunk size - 1; the rest is a serial stream fed to a
    :class:`~drivers.vectornav.protocol.BinaryStreamParser` in chunks of that size (at most 16
    chunks, the last ones larger if need be) with the smallest buffer it allows; every ASCII
    line it collects goes through ``parse_reply``; the whole input also goes through
    ``parse_reply``, ``parse_command`` and ``decode_common_frame``.
``dronecan``
    a sequence of records ``flags(1) id(4, LE) dt_ms(1) len(1) data(len)`` fed as
    ``can.Message`` frames to a :class:`~drivers.dronecan.codec.Decoder`. flags: bit 0
    extended id, bit 1 error frame, bit 2 remote frame, bit 3 CAN FD, bit 4 keep all 32 id
    bits (else the id is masked to 29 / 11 bits); ``dt_ms`` advances the frame timestamp.
``slcan``
    one line (bytes) for :func:`drivers.slcan.parse_slcan_line`.

Properties: only the documented error types come out (``CommandRejected`` with a reason;
a one-line, non-empty ``ConfigError``); the parsers never raise, keep their buffers bounded
and count no internal error; what is accepted is valid (commands carry finite numbers within
their limits, decoded frames pass their CRC, DroneCAN headers are in range, a parsed SLCAN
frame formats back to a line that parses to the same frame).
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import msgspec

from drivers.dronecan.codec import (
    _MAX_PAYLOAD,
    Decoded,
    Decoder,
    EscStatus,
    NodeStatus,
    RawAirData,
    RawCommand,
    encode,
)
from drivers.errors import ConfigError
from drivers.slcan import SlcanCommand, SlcanFrame, SlcanMalformed, format_slcan_frame
from drivers.slcan import parse_slcan_line as _parse_slcan_line
from drivers.vectornav.protocol import (
    MASK_USUAL,
    MAX_FRAME_LEN,
    AsyncOutput,
    BinaryOutputConfig,
    BinaryStreamParser,
    ErrorReply,
    InvalidLine,
    RegisterReply,
    VnFrame,
    build_command,
    build_error,
    build_read_register,
    build_write_register,
    crc16,
    decode_common_frame,
    encode_common,
    parse_command,
    parse_reply,
)
from rig import config as rig_config
from rig.commands import (
    COMMANDS,
    NUDGE_LIMIT_DEG,
    SETPOINT_LIMIT_DEG,
    Fault,
    Gust,
    Nudge,
    SetpointCmd,
    decode_command,
)
from rig.errors import CommandRejected

# --------------------------------------------------------------------------------------------
# command
# --------------------------------------------------------------------------------------------


def _floats(cmd: Any) -> Iterator[tuple[str, float]]:
    for k, v in msgspec.structs.asdict(cmd).items():
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, float):
                yield k, x


def one_input_command(data: bytes) -> None:
    head, _, payload = data.partition(b"\n")
    name = head.decode("utf-8", "replace")
    try:
        cmd = decode_command(name, payload)
    except CommandRejected as err:
        msg = str(err)
        assert msg, "empty rejection reason"
        assert msg.startswith((name, "unknown command")) or name in msg, msg
        return
    assert name in COMMANDS, f"accepted unknown command {name!r}"
    assert type(cmd) is COMMANDS[name], f"{name}: decoded as {type(cmd).__name__}"
    for field, x in _floats(cmd):
        if isinstance(cmd, Fault) and field == "duration_s" and x == math.inf:
            continue  # the documented "until cleared"
        assert math.isfinite(x), f"{name}.{field}: accepted non-finite {x!r}"
    if isinstance(cmd, SetpointCmd):
        assert abs(cmd.axis_angle_deg[3]) <= SETPOINT_LIMIT_DEG
    elif isinstance(cmd, Nudge):
        assert max(abs(cmd.roll_deg), abs(cmd.pitch_deg), abs(cmd.yaw_deg)) <= NUDGE_LIMIT_DEG
    elif isinstance(cmd, Gust):
        assert 0.0 < cmd.amplitude_m_s <= 40.0 and 0.0 < cmd.duration_s <= 60.0


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


def _check_config_error(err: ConfigError) -> None:
    msg = str(err)
    assert msg, "empty ConfigError"
    assert "\n" not in msg and "\r" not in msg, f"ConfigError not one line: {msg!r}"


def _load_doc(doc: dict[str, Any]) -> None:
    try:
        cfg = rig_config.from_dict(doc)
    except ConfigError as err:
        _check_config_error(err)
        return
    assert isinstance(cfg, rig_config.RigConfig)


# In memory where there is a tmpfs: rewriting a file on a disk-backed /tmp can cost ~2 ms.
_SHM = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
_TOML_PATH = Path(_SHM or tempfile.gettempdir(), f"flowrig-fuzz-{os.getpid()}.toml")


def one_input_config_toml(data: bytes) -> None:
    # Through the file, as `rig --config` reads it (writing a file on tmpfs costs ~20 us).
    _TOML_PATH.write_bytes(data)
    try:
        cfg = rig_config.load_config(_TOML_PATH)
    except ConfigError as err:
        _check_config_error(err)
        return
    finally:
        _TOML_PATH.unlink()
    assert isinstance(cfg, rig_config.RigConfig)


class Provider:
    """Consumes fuzzer bytes as typed values (a subset of ``atheris.FuzzedDataProvider``'s
    interface, in plain Python so that CI replays the corpus without atheris). Past the end of
    the data every read returns zeros."""

    __slots__ = ("_data", "_pos")

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._pos = 0

    def remaining(self) -> int:
        return len(self._data) - self._pos

    def byte(self) -> int:
        if self._pos >= len(self._data):
            return 0
        b = self._data[self._pos]
        self._pos += 1
        return b

    def take(self, n: int) -> bytes:
        out = self._data[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    def int_in_range(self, lo: int, hi: int) -> int:
        span = hi - lo + 1
        if span <= 256:
            return lo + self.byte() % span
        return lo + int.from_bytes(self.take(4).ljust(4, b"\0"), "little") % span

    def pick(self, seq: Any) -> Any:
        return seq[self.int_in_range(0, len(seq) - 1)]

    def text(self, max_len: int) -> str:
        return self.take(self.int_in_range(0, max_len)).decode("utf-8", "replace")


def _schema_vocabulary() -> tuple[list[str], list[str]]:
    """Every field name of the configuration dataclasses (keys) and every choice (strings)."""
    import dataclasses

    from drivers.registry import DRIVERS, driver_class

    keys: set[str] = set()
    words: set[str] = {"memory", "vectornav", "dronecan", "twin", ""}
    seen: set[type] = set()

    def walk(cls: Any) -> None:
        if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)) or cls in seen:
            return
        seen.add(cls)
        for f in dataclasses.fields(cls):
            keys.add(f.name)
            words.update(str(c) for c in f.metadata.get("choices", ()))
            default = f.default
            if f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            if isinstance(default, str):
                words.add(default)
            for obj in default if isinstance(default, tuple) else (default,):
                walk(type(obj))

    walk(rig_config.RigConfig)
    for role, table in DRIVERS.items():
        for name in table:
            walk(driver_class(role, name).Config)  # type: ignore[attr-defined]
    keys.add("driver")
    return sorted(keys), sorted(words)


_KEYS, _WORDS = _schema_vocabulary()
_SECTIONS = [*rig_config._SECTIONS, "probe", "devices", "bogus"]
_DEFAULT_DOC: dict[str, Any] = rig_config.to_dict(rig_config.RigConfig())
_SPECIAL_FLOATS = (
    0.0, -0.0, 1.0, -1.0, 0.5, 1e-9, 1e9, 1e308, -1e308, 5e-324, math.inf, -math.inf, math.nan,
)  # fmt: skip
_SPECIAL_INTS = (0, 1, -1, 2, 3, 4, 7, 8, 127, 128, 255, 256, 65535, 2**31, 2**63, -(2**63))


def _value(p: Provider, depth: int = 0) -> Any:
    """Any JSON-like value: what a TOML parser or a scenario layer could hand to from_dict."""
    kind = p.byte() % (12 if depth < 3 else 9)
    if kind == 0:
        return None
    if kind == 1:
        return bool(p.byte() & 1)
    if kind == 2:
        return p.pick(_SPECIAL_INTS)
    if kind == 3:
        return int.from_bytes(p.take(p.int_in_range(1, 9)), "little", signed=True)
    if kind == 4:
        return 10 ** p.int_in_range(0, 400) * (1 if p.byte() & 1 else -1)  # past float range
    if kind == 5:
        return p.pick(_SPECIAL_FLOATS)
    if kind == 6:
        (x,) = struct.unpack("<d", p.take(8).ljust(8, b"\0"))
        return x
    if kind == 7:
        return p.pick(_WORDS)
    if kind == 8:
        return p.text(24)
    if kind in (9, 10):
        return [_value(p, depth + 1) for _ in range(p.int_in_range(0, 5))]
    return _table(p, depth + 1)


def _key(p: Provider) -> str:
    return p.pick(_KEYS) if p.byte() % 4 else p.text(12)


def _table(p: Provider, depth: int) -> dict[str, Any]:
    return {_key(p): _value(p, depth) for _ in range(p.int_in_range(0, 6))}


def _mutate(node: Any, p: Provider, depth: int = 0) -> Any:
    """A copy of ``node`` with one change somewhere below it (copies only the changed path)."""
    if isinstance(node, dict):
        op = p.byte() % 4
        keys = list(node)
        if op == 0 or not keys:
            return {**node, _key(p): _value(p)}  # add (or overwrite) a key
        k = p.pick(keys)
        if op == 1:
            return {kk: v for kk, v in node.items() if kk != k}  # delete
        if op == 2 or depth > 6:
            return {**node, k: _value(p)}  # replace
        return {**node, k: _mutate(node[k], p, depth + 1)}  # descend
    if isinstance(node, list):
        op = p.byte() % 4
        if op == 0 or not node:
            return [*node, _value(p)]
        i = p.int_in_range(0, len(node) - 1)
        if op == 1:
            return node[:i] + node[i + 1 :]
        if op == 2 or depth > 6:
            return [*node[:i], _value(p), *node[i + 1 :]]
        return [*node[:i], _mutate(node[i], p, depth + 1), *node[i + 1 :]]
    return _value(p)


def config_document(data: bytes) -> dict[str, Any]:
    """The ``config_doc`` target's document for ``data`` (see the module docstring)."""
    p = Provider(data)
    mode = p.byte()
    if mode & 1 == 0:
        # The defaults of one or two sections, mutated a few times. One section at a time:
        # from_dict checks the sections independently (and a whole document costs ~3 ms).
        names = [p.pick(list(_DEFAULT_DOC))]
        if mode & 2:
            names.append(p.pick(list(_DEFAULT_DOC)))
        doc: dict[str, Any] = {n: _DEFAULT_DOC[n] for n in names}
        for _ in range(mode >> 2 & 3):
            doc = _mutate(doc, p)
        return doc
    return {p.pick(_SECTIONS): _value(p, 1) for _ in range(1 + (mode >> 1) % 3)}


def one_input_config_doc(data: bytes) -> None:
    _load_doc(config_document(data))


# --------------------------------------------------------------------------------------------
# VN-100
# --------------------------------------------------------------------------------------------

#: The smallest buffer the parser allows, so that the fuzzer's inputs (up to 4 KiB) cross it.
VN_MAX_BUFFER = 2 * MAX_FRAME_LEN
_VN_REPLIES = (RegisterReply, ErrorReply, AsyncOutput, InvalidLine)


def _check_vn_frame(f: VnFrame) -> None:
    assert isinstance(f, VnFrame)
    assert f.raw[0] == 0xFA and f.raw[1] == 0x01 and crc16(f.raw[1:]) == 0, f.raw.hex()
    assert f.mask == f.raw[2] | f.raw[3] << 8


def one_input_vn100(data: bytes) -> None:
    if not data:
        return
    stream = data[1:]
    # Chunks of data[0] + 1 bytes, at most 16 of them (feeding a long input byte by byte costs
    # ~10x more; every split point of valid frames is tested in test_vectornav_protocol.py).
    step = max(data[0] + 1, -(-len(stream) // 16))
    p = BinaryStreamParser(max_buffer=VN_MAX_BUFFER)
    n_frames = 0
    for i in range(0, len(stream), step):
        for f in p.feed(stream[i : i + step]):
            _check_vn_frame(f)
            n_frames += 1
        assert p.buffered <= p.max_buffer, (p.buffered, p.max_buffer)
    assert n_frames == p.stats.frames
    for line in p.pop_ascii_lines():
        assert isinstance(line, str) and line.startswith("$VN")
        assert isinstance(parse_reply(line), _VN_REPLIES)
        assert isinstance(parse_reply(line, accept_unchecked=True), _VN_REPLIES)
    assert isinstance(parse_reply(stream), _VN_REPLIES)
    assert isinstance(parse_command(stream), (tuple, InvalidLine))
    whole = decode_common_frame(stream)
    if whole is not None:
        _check_vn_frame(whole)


# --------------------------------------------------------------------------------------------
# DroneCAN
# --------------------------------------------------------------------------------------------

_DTIDS = {RawCommand: 1030, EscStatus: 1034, RawAirData: 1027, NodeStatus: 341}


def dronecan_frames(data: bytes) -> list[can.Message]:
    """The frames of a ``dronecan`` input (see the module docstring)."""
    frames = []
    pos, t = 0, 0.0
    while pos + 7 <= len(data):
        flags = data[pos]
        can_id = int.from_bytes(data[pos + 1 : pos + 5], "little")
        t += data[pos + 5] * 1e-3
        n = data[pos + 6]
        payload = data[pos + 7 : pos + 7 + n]
        pos += 7 + n
        extended = bool(flags & 1)
        if not flags & 16:
            can_id &= 0x1FFFFFFF if extended else 0x7FF
        frames.append(
            can.Message(
                timestamp=t,
                arbitration_id=can_id,
                is_extended_id=extended,
                is_error_frame=bool(flags & 2),
                is_remote_frame=bool(flags & 4),
                is_fd=bool(flags & 8),
                data=payload,
                check=False,
            )
        )
    return frames


def _check_decoded(d: Decoded, frame: can.Message) -> None:
    assert isinstance(d, Decoded)
    assert _DTIDS[type(d.msg)] == d.data_type_id == (frame.arbitration_id >> 8) & 0xFFFF
    assert 1 <= d.source_node <= 127 and d.source_node == frame.arbitration_id & 0x7F
    assert 0 <= d.transfer_id <= 31 and 0 <= d.priority <= 31
    assert d.timestamp == frame.timestamp


def one_input_dronecan(data: bytes) -> None:
    d = Decoder()
    for frame in dronecan_frames(data):
        r = d.feed(frame)
        if r is not None:
            _check_decoded(r, frame)
        assert d.stats.internal_errors == 0, "Decoder internal error"
    # Bounded: one partial transfer per (node, type), none longer than its type allows.
    for partial in d._partials.values():
        assert len(partial.buf) <= max(_MAX_PAYLOAD.values()) + 2


# --------------------------------------------------------------------------------------------
# SLCAN
# --------------------------------------------------------------------------------------------


def one_input_slcan(data: bytes) -> None:
    parsed = _parse_slcan_line(data)
    if isinstance(parsed, SlcanMalformed):
        assert parsed.reason and parsed.line == data
        return
    if isinstance(parsed, SlcanCommand):
        assert parsed.command == "" or (len(parsed.command) == 1 and parsed.command.isalpha())
        return
    assert isinstance(parsed, SlcanFrame)
    assert 0 <= parsed.dlc <= 8
    assert 0 <= parsed.arbitration_id <= (0x1FFFFFFF if parsed.is_extended_id else 0x7FF)
    assert len(parsed.data) == (0 if parsed.is_remote_frame else parsed.dlc)
    line = format_slcan_frame(parsed.to_message(), parsed.timestamp_ms)
    assert _parse_slcan_line(line) == parsed, (data, line)


TARGETS: dict[str, Callable[[bytes], None]] = {
    "command": one_input_command,
    "config_toml": one_input_config_toml,
    "config_doc": one_input_config_doc,
    "vn100": one_input_vn100,
    "dronecan": one_input_dronecan,
    "slcan": one_input_slcan,
}


# --------------------------------------------------------------------------------------------
# Seed corpus
# --------------------------------------------------------------------------------------------


def _dronecan_record(frame: can.Message, dt_ms: int = 1) -> bytes:
    flags = (1 if frame.is_extended_id else 0) | (4 if frame.is_remote_frame else 0)
    data = bytes(frame.data)
    return (
        bytes((flags,))
        + frame.arbitration_id.to_bytes(4, "little")
        + bytes((dt_ms, len(data)))
        + data
    )


def seed_inputs(shipped_toml: str) -> dict[str, dict[str, bytes]]:
    """target -> file name -> seed input. ``shipped_toml`` is the text of the shipped rig.toml."""
    seeds: dict[str, dict[str, bytes]] = {t: {} for t in TARGETS}

    cmds = {
        "arm": {"confirm": True},
        "activate": {},
        "idle": {},
        "disarm": {},
        "estop": {"source": "dash"},
        "reset": {},
        "setpoint": {"axis_angle_deg": [0.0, 0.0, 1.0, 10.0]},
        "nudge": {"roll_deg": 2.0, "pitch_deg": -1.5, "yaw_deg": 0.0},
        "flow_sensing": {"enabled": False},
        "saturation": {"mode": "prioritized"},
        "gains": {"k_R": 400.0, "k_Omega": 40.0, "k_I": 0.0},
        "fault": {"device": "imu", "kind": "drop", "value": 0.5, "duration_s": 1},
        "gust": {"amplitude_m_s": 10, "duration_s": 1, "direction_W": [1, 0, 0]},
    }
    assert set(cmds) == set(COMMANDS)
    for name, doc in cmds.items():
        seeds["command"][name] = name.encode() + b"\n" + msgspec.json.encode(doc)
    seeds["command"]["empty-payload"] = b"disarm\n"
    seeds["command"]["unknown"] = b"launch\n{}"

    # rig.toml: the shipped file, each of its sections alone, and variants.
    cfg = seeds["config_toml"]
    cfg["rig.toml"] = shipped_toml.encode()
    sections: dict[str, list[str]] = {}
    current = "preamble"
    for line in shipped_toml.splitlines(keepends=True):
        s = line.strip()
        if s.startswith("[") and not s.startswith("[["):
            current = s.strip("[]").split(".")[0]
        elif s.startswith("[["):
            current = s.strip("[]")
        sections.setdefault(current, []).append(line)
    for name, lines in sections.items():
        if name != "preamble":
            cfg[f"section-{name}.toml"] = "".join(lines).encode()
    cfg["memory-drivers.toml"] = (
        b'[devices.imu]\ndriver = "memory"\n[devices.probes]\ndriver = "memory"\n'
        b'[devices.escs]\ndriver = "memory"\n'
    )
    cfg["probes.toml"] = (
        b'[[probe]]\nname = "a"\ndirection_B = [1.0, 0.0, 0.0]\nposition_B_m = [0.0, 0.0, 0.05]\n'
        b'coefficient = 1.2\nnode_id = 30\n[[probe]]\nname = "b"\ndirection_B = [0, 1, 0]\n'
        b"position_B_m = [0, 0, 0.1]\nnode_id = 31\n"
    )
    cfg["bad-key.toml"] = b'[controller]\nk_R = -1\n"a b" = 2\n'
    cfg["empty.toml"] = b""

    doc = seeds["config_doc"]
    n_sections = len(_DEFAULT_DOC)
    for i in range(n_sections):
        doc[f"default-{i:02d}"] = bytes((0, i))  # one default section, no mutation
    doc["mutate-3"] = bytes((0b1100, 3, 3, 0, 5, 2, 0x40, 0, 0, 0, 0, 0, 0xF0, 0x7F))
    doc["mutate-pair"] = bytes((0b0110, 1, 4, 2, 0, 9, 0))
    doc["scratch"] = bytes((0b0011, 2, 11, 3, 1, 2, 5, 3, 8, 4, 102, 111, 111, 98))

    # VN-100: frames, replies, a mixed stream (first byte: chunk size - 1).
    vn = seeds["vn100"]
    usual = encode_common(
        {
            "time_startup_ns": 123_456_789,
            "quaternion_xyzw": (0.0, 0.0, 0.0, 1.0),
            "angular_rate_rad_s": (0.01, -0.02, 0.03),
            "accel_m_s2": (0.0, 0.0, -9.81),
            "imu_accel_m_s2": (0.0, 0.0, -9.81),
            "imu_gyro_rad_s": (0.01, -0.02, 0.03),
        },
        MASK_USUAL,
    )
    ypr = encode_common({"ypr_deg": (10.0, -5.0, 2.5), "vpe_status": 3}, (1 << 3) | (1 << 12))
    all_fields = encode_common(
        {
            "time_startup_ns": 1,
            "time_syncin_ns": 2,
            "ypr_deg": (1.0, 2.0, 3.0),
            "quaternion_xyzw": (0.0, 0.0, 0.0, 1.0),
            "angular_rate_rad_s": (0.1, 0.2, 0.3),
            "accel_m_s2": (0.0, 0.0, -9.8),
            "imu_accel_m_s2": (0.0, 0.0, -9.8),
            "imu_gyro_rad_s": (0.0, 0.0, 0.0),
            "mag_gauss": (0.2, 0.0, 0.4),
            "temperature_c": 25.0,
            "pressure_kpa": 101.3,
            "delta_time_s": 0.00125,
            "delta_theta_deg": (0.0, 0.0, 0.0),
            "delta_velocity_m_s": (0.0, 0.0, 0.0),
            "vpe_status": 0,
            "sync_in_count": 7,
        },
        0x3FFF & ~0x40C2,
    )
    reg75 = BinaryOutputConfig(1, 1, MASK_USUAL).command()
    replies = [
        reg75,
        build_read_register(1),
        build_write_register(6, [0]),
        build_error(3),
        build_command("VNRRG,01,VN-100T-CR"),
        build_command(
            "VNYMR,+006.380,+000.023,-001.953,+1.0640,-0.2531,+3.0614,+00.005,+00.344,-09.758,"
            "-0.001222,-0.000450,-0.001218"
        ),
        b"$VNWRG,75,1,1,01,0331*XX\r\n",
    ]
    vn["frame-usual"] = b"\xff" + usual
    vn["frame-ypr"] = b"\xff" + ypr
    vn["frame-all-fields"] = b"\xff" + all_fields
    for i, r in enumerate(replies):
        vn[f"reply-{i}"] = b"\xff" + r
    vn["stream-split-7"] = b"\x06" + b"\x00\xfa\x13" + usual + replies[0] + usual + ypr + b"$VN"
    vn["stream-split-1"] = b"\x00" + usual[:40] + replies[3] + usual + usual

    # DroneCAN: transfers of every message, single and multi frame, interleaved.
    dc = seeds["dronecan"]
    transfers = {
        "raw-command": encode(RawCommand((0, 1000, 8191, -8192)), 10, 5),
        "raw-command-20": encode(RawCommand(tuple(range(-10, 10))), 10, 6),
        "esc-status": encode(EscStatus(2, 7, 15.9, 3.5, 310.0, 12000, 55), 61, 1),
        "raw-air-data": encode(
            RawAirData(differential_pressure_Pa=12.5, static_air_temperature_K=293.0), 20, 9
        ),
        "raw-air-data-cov": encode(
            RawAirData(flags=3, differential_pressure_Pa=-1.0, covariance=(0.1,) * 16), 21, 31
        ),
        "node-status": encode(NodeStatus(3600, 0, 0, 0, 42), 20, 0),
    }
    for name, frames in transfers.items():
        dc[name] = b"".join(_dronecan_record(f) for f in frames)
    esc, air = transfers["esc-status"], transfers["raw-air-data"]
    mixed = [esc[0], air[0], esc[1], air[1], esc[2], *air[2:], *transfers["raw-command"]]
    dc["interleaved"] = b"".join(_dronecan_record(f) for f in mixed)
    dc["timeout"] = _dronecan_record(esc[0]) + b"".join(_dronecan_record(f, 200) for f in esc[1:])

    # SLCAN lines.
    for i, slcan_line in enumerate(
        (
            b"t12381122334455667788\r",
            format_slcan_frame(transfers["raw-command"][0]),
            format_slcan_frame(transfers["esc-status"][1], 0x1234),
            b"t7FF0\r",
            b"r1238\r",
            b"R1FFFFFFF0\r",
            b"t1232AABB1234\r",
            b"T1004060A80102030405060708\r",
            b"S6\r",
            b"O\r",
            b"C\r",
            b"V\r",
            b"Z1\r",
            b"F\r",
            b"M00000000\r",
            b"\r",
        )
    ):
        seeds["slcan"][f"line-{i:02d}"] = slcan_line
    return seeds
