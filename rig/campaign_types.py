"""The result of one case of the fault campaign (``rig campaign``), shared by the in-loop
lockstep cases (:mod:`rig.campaign`) and the process-level ones (:mod:`rig.campaign_proc`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class CaseResult:
    case: str
    """Short name, e.g. "SIGTERM to the rig"."""
    injection: str
    """How the fault was produced."""
    expected: str
    """stopped | degraded | rejected | continues"""
    observed: str
    """What happened (the same vocabulary, with detail)."""
    passed: bool
    detect_ms: float | None
    """Fault to the supervisor's event (None: not applicable)."""
    safe_ms: float | None
    """Fault (or detection) to zero thrust on the wire, or to the process stopping."""
    event: str
    """The log event that records it ("" if none; ``detail`` says why)."""
    log_reads: bool
    """The log (or its recovered copy) reads back."""
    detail: str
    """One line: the numbers behind the verdict."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
