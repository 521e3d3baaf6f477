"""The real-time dry run's operator (rig.session.AutoPilot) says why the run ended: the
duration, or the transition that took the supervisor out of ACTIVE (an e-stop is not a
failsafe)."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

import pytest

from rig.config import RigConfig
from rig.session import AutoPilot
from rig.supervisor import Mode, Preflight, Supervisor, SupervisorLimits


class _Runner:
    """What AutoPilot calls on a LiveRunner: local commands and the stop."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.stopped: list[str] = []

    def handle_local(self, command: str, payload: bytes) -> Any:
        t = time.monotonic()
        if command == "idle":
            return self.sup.request_idle(t)
        if command == "disarm":
            return self.sup.request_disarm(t)
        raise AssertionError(command)

    def request_stop(self, reason: str) -> None:
        self.stopped.append(reason)


def _active_pilot(duration_s: float) -> tuple[AutoPilot, Supervisor, _Runner]:
    sup = Supervisor(SupervisorLimits())
    assert sup.request_arm(0.0, Preflight(()), confirmed=True).accepted
    assert sup.request_activate(0.0).accepted
    session = SimpleNamespace(cfg=RigConfig(), loop=SimpleNamespace(supervisor=sup))
    pilot = AutoPilot(session, duration_s, 1.0, lambda: None)  # type: ignore[arg-type]
    pilot._t0 = time.monotonic()
    pilot.phase = "active"
    pilot.t_release = time.monotonic()
    return pilot, sup, _Runner(sup)


def test_a_run_that_lasted_its_duration_ends_disarmed_with_duration_reached() -> None:
    pilot, sup, runner = _active_pilot(0.0)
    pilot(runner)  # type: ignore[arg-type]
    assert runner.stopped == ["duration reached"]
    assert sup.mode is Mode.DISARMED


@pytest.mark.parametrize(
    ("stop", "reason", "mode"),
    [
        (lambda s: s.estop(1.0, "dashboard"), "e-stop: dashboard", Mode.ESTOP),
        (lambda s: s.failsafe(1.0, "IMU silent"), "failsafe: IMU silent", Mode.FAILSAFE),
        (lambda s: s.request_idle(1.0), "idle: controller off, motors at idle", Mode.DISARMED),
    ],
)
def test_a_run_stopped_early_ends_with_the_transition_that_stopped_it(
    stop: Any, reason: str, mode: Mode
) -> None:
    pilot, sup, runner = _active_pilot(3600.0)
    stop(sup)
    pilot(runner)  # type: ignore[arg-type]
    assert runner.stopped == [reason]
    assert sup.mode is mode  # an e-stop or a failsafe stays latched: idle and disarm refused
