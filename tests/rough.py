"""A short lockstep scenario that goes through every branch a re-run has to reproduce (warm-up
modes, a gust, a setpoint step off level, probe drop-outs and the degraded mode, ESC faults, a
kick), and the configurations the re-run tests try on it. Shared by tests/test_replay_fast.py
and tests/test_rerun_compiled.py."""

from __future__ import annotations

from pathlib import Path
from typing import Any

ROUGH: dict[str, Any] = {
    "duration_s": 1.6,
    "initial": {"axis_angle_deg": [1.0, 0.0, 0.0, 10.0]},
    "wind": {"gust": [{"amplitude_m_s": 12.0, "duration_s": 0.6, "start_s": 0.2}]},
    "setpoint": [{"t_s": 0.45, "axis_angle_deg": [0.0, 1.0, 0.0, 6.0]}],
    "fault": [
        {"t_s": 0.2, "device": "probe:fore", "kind": "drop", "value": 0.5, "duration_s": 0.4},
        {"t_s": 0.5, "device": "esc:1", "kind": "drop", "value": 0.3, "duration_s": 0.3},
        {"t_s": 0.9, "device": "probes", "kind": "silent", "duration_s": 0.3},
        {"t_s": 1.3, "device": "stand", "kind": "kick", "value": 3.0},
    ],
}

# Edits of the shipped rig.toml: a configuration per name ("logged": the log's own).
VARIANTS: dict[str, tuple[tuple[str, str], ...]] = {
    "logged": (),
    "gains": (("k_R = 400.0", "k_R = 150.0"),),
    "unsaturated": (('saturation = "clip"', 'saturation = "none"'),),
    "prioritized": (('saturation = "clip"', 'saturation = "prioritized"'),),
    "noflow": (("flow_sensing = true", "flow_sensing = false"),),
    "integral": (("k_I = 0.0", "k_I = 800.0"),),
}


def variant_config(tmp: Path, name: str, *edits: tuple[str, str]) -> Path:
    """The shipped rig.toml with ``edits`` (old, new) applied, written to tmp/NAME.toml."""
    text = (Path(__file__).parent.parent / "rig.toml").read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p
