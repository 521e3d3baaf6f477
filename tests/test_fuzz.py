"""Fuzzing of everything that takes outside input: commands, rig.toml, and the wire parsers.

CI runs a short smoke (the default example counts) and replays the checked-in seed corpus of
the atheris harnesses (``tests/fuzz_corpus/``) through them, so the harnesses stay correct
without atheris installed. The campaign of one million inputs per target is coverage-guided,
``tests/fuzz_atheris.py`` (docs/fuzzing.md); the hypothesis properties here scale with
``FLOWRIG_FUZZ_EXAMPLES``.

Properties: no input crashes (only the documented error types come out), no input hangs (the
parsers are bounded), and an accepted input is a valid one.
"""

from __future__ import annotations

import contextlib
import math
import os
import tomllib
from pathlib import Path

import fuzz_targets
import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.dronecan.codec import Decoder
from drivers.errors import ConfigError
from drivers.slcan import parse_slcan_line
from drivers.vectornav.protocol import BinaryStreamParser, parse_reply
from rig.commands import COMMANDS, decode_command
from rig.config import from_dict
from rig.errors import CommandRejected

N = int(os.environ.get("FLOWRIG_FUZZ_EXAMPLES", "300"))
FUZZ = settings(
    max_examples=N,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=not os.environ.get("FLOWRIG_FUZZ_RANDOM"),
)

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_values = st.recursive(
    json_scalars,
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=12), c, max_size=5),
    max_leaves=20,
)
names = st.sampled_from(sorted(COMMANDS)) | st.text(max_size=12)


@FUZZ
@given(names, st.binary(max_size=300))
def test_command_bytes_never_crash(name: str, payload: bytes) -> None:
    try:
        decode_command(name, payload)
    except CommandRejected as err:
        assert str(err)


@FUZZ
@given(names, st.dictionaries(st.text(max_size=16), json_values, max_size=6))
def test_command_json_never_crash_and_accepted_ones_are_valid(name: str, doc: dict) -> None:
    try:
        payload = msgspec.json.encode(doc)
    except (OverflowError, msgspec.EncodeError, TypeError, ValueError):
        return
    try:
        cmd = decode_command(name, payload)
    except CommandRejected as err:
        assert str(err).startswith((name, "unknown command")) or name in str(err)
        return
    # Anything accepted has only finite numbers.
    for v in msgspec.structs.asdict(cmd).values():
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, float) and not (name == "fault" and math.isinf(x)):
                assert math.isfinite(x)


SECTIONS = [
    "rig",
    "loop",
    "plant",
    "controller",
    "estimator",
    "setpoint",
    "sim",
    "wind",
    "sensors",
    "twins",
    "probe",
    "devices",
    "supervisor",
    "calibration",
    "log",
    "bogus",
]


@FUZZ
@given(
    st.dictionaries(
        st.sampled_from(SECTIONS),
        json_values | st.dictionaries(st.text(max_size=24), json_values, max_size=6),
        max_size=5,
    )
)
def test_config_documents_never_crash(doc: dict) -> None:
    try:
        from_dict(doc)
    except ConfigError as err:
        msg = str(err)
        assert msg and "\n" not in msg  # one line, naming the key


@FUZZ
@given(st.text(max_size=400))
def test_toml_text_never_crashes_the_loader(text: str) -> None:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return
    with contextlib.suppress(ConfigError):
        from_dict(doc)


@FUZZ
@given(st.lists(st.binary(max_size=200), max_size=8))
def test_vn_stream_and_replies_never_crash(chunks: list[bytes]) -> None:
    p = BinaryStreamParser()
    for c in chunks:
        p.feed(c)
        assert p.buffered <= p.max_buffer
    for line in p.pop_ascii_lines():
        parse_reply(line)


@FUZZ
@given(
    st.lists(
        st.tuples(st.integers(0, 2**29 - 1), st.binary(max_size=8), st.booleans(), st.booleans()),
        max_size=20,
    )
)
def test_dronecan_frames_never_crash(frames: list[tuple[int, bytes, bool, bool]]) -> None:
    import can

    d = Decoder()
    for i, (arb, data, ext, err) in enumerate(frames):
        d.feed(
            can.Message(
                arbitration_id=arb if ext else arb & 0x7FF,
                data=data,
                is_extended_id=ext,
                is_error_frame=err,
                timestamp=i * 1e-3,
            )
        )
    assert d.stats.internal_errors == 0


@FUZZ
@given(st.binary(max_size=64))
def test_slcan_lines_never_crash(line: bytes) -> None:
    parse_slcan_line(line)


# --------------------------------------------------------------------------------------------
# The atheris harnesses over their checked-in seed corpus (no atheris needed)
# --------------------------------------------------------------------------------------------

CORPUS = Path(__file__).parent / "fuzz_corpus"


@pytest.mark.parametrize("target", sorted(fuzz_targets.TARGETS))
def test_harness_accepts_its_seed_corpus(target: str) -> None:
    files = sorted((CORPUS / target).iterdir())
    assert len(files) >= 5, (
        f"{target}: seed corpus missing (python tests/fuzz_atheris.py --write-seeds)"
    )
    for f in files:
        fuzz_targets.TARGETS[target](f.read_bytes())


def test_seed_corpus_is_what_seed_inputs_builds() -> None:
    seeds = fuzz_targets.seed_inputs((CORPUS / "config_toml" / "rig.toml").read_text())
    assert sorted(seeds) == sorted(p.name for p in CORPUS.iterdir() if p.is_dir())
    for target, files in seeds.items():
        on_disk = {p.name: p.read_bytes() for p in (CORPUS / target).iterdir()}
        assert on_disk == files, (
            f"{target}: regenerate with python tests/fuzz_atheris.py --write-seeds"
        )


def test_seed_corpus_holds_valid_inputs() -> None:
    """The seeds reach past the first check: valid commands, configs, frames and lines."""
    from drivers.dronecan.codec import Decoder
    from drivers.slcan import SlcanFrame
    from drivers.vectornav.protocol import BinaryStreamParser
    from rig.config import load_config

    for name in COMMANDS:
        head, _, payload = (CORPUS / "command" / name).read_bytes().partition(b"\n")
        assert type(decode_command(head.decode(), payload)) is COMMANDS[name]
    for f in (CORPUS / "config_toml").iterdir():
        if not f.name.startswith("bad-"):
            load_config(f)
    p = BinaryStreamParser()
    assert len(p.feed((CORPUS / "vn100" / "frame-usual").read_bytes()[1:])) == 1
    kinds = set()
    for f in (CORPUS / "dronecan").iterdir():
        d = Decoder()
        kinds |= {
            type(r.msg).__name__
            for m in fuzz_targets.dronecan_frames(f.read_bytes())
            if (r := d.feed(m))
        }
    assert kinds == {"RawCommand", "EscStatus", "RawAirData", "NodeStatus"}
    assert isinstance(parse_slcan_line((CORPUS / "slcan" / "line-00").read_bytes()), SlcanFrame)


# --------------------------------------------------------------------------------------------
# Regressions found by fuzzing
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("doc", "start"),
    [
        ({"rig": {"\n": None}}, "rig.'\\n': unknown key"),  # hypothesis: a newline in the key
        ({"rig": {"": 1}}, "rig.'': unknown key"),
        ({"rig": {"a.b": 1}}, "rig.'a.b': unknown key"),
        ({"rig": {"a b": 1}}, "rig.'a b': unknown key"),
        ({"rig": {"k_R-2": 1}}, "rig.k_R-2: unknown key"),  # a bare TOML key stays bare
        ({"x\ry": {}}, "'x\\ry': unknown section"),
        ({"devices": {"\t": {}}}, "devices.'\\t': unknown device role"),
    ],
)
def test_config_error_quotes_keys_that_are_not_bare(doc: dict, start: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(doc)
    msg = str(info.value)
    assert msg.startswith(start) and "\n" not in msg and "\r" not in msg


@pytest.mark.parametrize(
    ("doc", "start"),
    [
        # atheris: an integer beyond the float range for a float key, and past a bound
        ({"loop": {"rate_hz": 10**400}}, "loop.rate_hz: must be finite, got 1000"),
        ({"sim": {"substeps": 10**400}}, "sim.substeps: must be <= 100, got 1000"),
        ({"sim": {"seed": -(10**5000)}}, "sim.seed: must be >= 0, got an integer of 16610 bits"),
        # atheris: "~user" of an unknown user made Path.expanduser raise RuntimeError
        ({"bus": {"tls_key": "~no-such-user-x/k.pem"}}, "bus.tls_key: no such file"),
    ],
)
def test_config_fuzz_regressions(doc: dict, start: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(doc)
    assert str(info.value).startswith(start), str(info.value)


@pytest.mark.parametrize(
    ("data", "part"),
    [
        (b"[rig]\nid = '\xff'\n", "not UTF-8 text"),  # UnicodeDecodeError escaped
        (b"a = " + b"[" * 3000, "nested too deeply"),  # RecursionError escaped from tomllib
        (b"a = 1" + b"0" * 4400, "not valid TOML"),  # int() digit limit escaped from tomllib
    ],
)
def test_load_config_fuzz_regressions(tmp_path: Path, data: bytes, part: str) -> None:
    from rig.config import load_config

    p = tmp_path / "rig.toml"
    p.write_bytes(data)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert part in str(info.value) and "\n" not in str(info.value)
