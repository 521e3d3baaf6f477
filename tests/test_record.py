"""control.record: value records that the type checker holds frozen, built at plain speed."""

from __future__ import annotations

import dataclasses
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

from drivers.samples import ImuSample
from rig.messages import ImuMsg

ROOT = Path(__file__).resolve().parents[1]


def _imu(seq: int = 1) -> ImuSample:
    return ImuSample(5, seq, 7, (0.0, 0.0, 0.0, 1.0), (0.1, 0.2, 0.3), (0.0, 0.0, -9.81))


def test_records_compare_and_hash_by_value_as_frozen_dataclasses_do() -> None:
    a, b = _imu(), _imu()
    assert a == b and hash(a) == hash(b)
    assert a != _imu(2)
    assert len({a, b, _imu(2)}) == 2
    assert dataclasses.is_dataclass(a) and not hasattr(a, "__dict__")  # slots
    assert dataclasses.replace(a, seq=3).seq == 3 and a.seq == 1
    assert pickle.loads(pickle.dumps(a)) == a
    assert [f.name for f in dataclasses.fields(ImuMsg)][:2] == ["t_s", "seq"]


def test_the_type_checker_refuses_assignment_to_a_record_field(tmp_path: Path) -> None:
    snippet = tmp_path / "assign.py"
    snippet.write_text(
        textwrap.dedent(
            """
            from control.geometric import ControlOutput
            from drivers.samples import ImuSample
            from rig.messages import ControlMsg

            def f(s: ImuSample, m: ControlMsg, o: ControlOutput) -> None:
                s.seq = 2
                m.latency_us = 0.0
                o.saturated = True
            """
        ),
        encoding="utf-8",
    )
    p = subprocess.run(
        [sys.executable, "-m", "mypy", "--no-incremental", "--follow-imports=silent", str(snippet)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
    )
    assert p.returncode == 1, p.stdout + p.stderr
    for line in (7, 8, 9):
        assert f"assign.py:{line}: error: Property" in p.stdout, p.stdout
    assert "read-only" in p.stdout
