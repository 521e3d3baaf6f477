"""The supervisor owns the motors.

    DISARMED -> ARMED (idle spin) -> ACTIVE (controller drives) -> ARMED / DISARMED
    FAILSAFE and ESTOP from anywhere; both stop the motors and latch.

Arming needs a passing preflight and an explicit confirmation. Watchdogs per device: IMU or ESC
loss, an attitude or rate outside the stand's envelope, or too many loop overruns in a row
trip FAILSAFE; probe loss only degrades the loop to inertial-only control. E-stop always wins
and is latched until a reset with the motors stopped. Every transition is an event with a
reason. The supervisor is pure logic: time comes in as an argument.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from control.record import record


class Mode(enum.StrEnum):
    DISARMED = "DISARMED"
    ARMED = "ARMED"
    ACTIVE = "ACTIVE"
    FAILSAFE = "FAILSAFE"
    ESTOP = "ESTOP"


MOTORS_STOPPED = frozenset({Mode.DISARMED, Mode.FAILSAFE, Mode.ESTOP})


@dataclass(frozen=True, slots=True)
class SupervisorLimits:
    """The ``[supervisor]`` section: watchdog timeouts and the stand's envelope."""

    imu_timeout_s: float = field(
        default=0.005,
        metadata={
            "unit": "s",
            "doc": "no IMU sample for this long: FAILSAFE",
            "gt": 0.0,
            "le": 1.0,
        },
    )
    imu_frozen_s: float = field(
        default=0.05,
        metadata={
            "unit": "s",
            "doc": (
                "IMU values bit-identical this long (a stuck sensor): FAILSAFE; 0: off"
                " (not with sensors.ideal)"
            ),
            "ge": 0.0,
            "le": 10.0,
        },
    )
    esc_timeout_s: float = field(
        default=0.2,
        metadata={"unit": "s", "doc": "no ESC telemetry for this long: FAILSAFE", "gt": 0.0},
    )
    probe_timeout_s: float = field(
        default=0.1,
        metadata={"unit": "s", "doc": "no probe sample for this long: inertial-only", "gt": 0.0},
    )
    max_tilt_deg: float = field(
        default=60.0,
        metadata={
            "unit": "deg",
            "doc": "b3 from vertical beyond this: FAILSAFE",
            "gt": 0.0,
            "le": 180.0,
        },
    )
    max_rate_rad_s: float = field(
        default=25.0,
        metadata={"unit": "rad/s", "doc": "|Ω| beyond this: FAILSAFE", "gt": 0.0},
    )
    max_overruns: int = field(
        default=5,
        metadata={"unit": "ticks", "doc": "this many overruns in a row: FAILSAFE", "ge": 1},
    )
    max_esc_errors: int = field(
        default=0,
        metadata={
            "unit": "errors",
            "doc": "an ESC's error counter rises by more than this after arming: FAILSAFE",
            "ge": 0,
        },
    )
    idle_thrust_N: float = field(
        default=0.3,
        metadata={"unit": "N", "doc": "per-motor thrust while ARMED (idle spin)", "ge": 0.0},
    )
    preflight_max_tilt_deg: float = field(
        default=45.0,
        metadata={"unit": "deg", "doc": "arming needs the stand within this tilt", "gt": 0.0},
    )
    preflight_rate_tolerance: float = field(
        default=0.2,
        metadata={
            "unit": "",
            "doc": "device rates within this fraction of nominal",
            "gt": 0.0,
            "lt": 1.0,
        },
    )


@dataclass(frozen=True, slots=True)
class SupervisorEvent:
    t_s: float
    previous: str
    mode: str
    kind: str
    """transition | degraded | recovered | rejected | command | fault | device"""
    reason: str


@dataclass(frozen=True, slots=True)
class Decision:
    accepted: bool
    reason: str


@dataclass(frozen=True, slots=True)
class PreflightCheck:
    name: str
    ok: bool
    detail: str


@dataclass(frozen=True, slots=True)
class Preflight:
    checks: tuple[PreflightCheck, ...]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> str:
        return "; ".join(f"{c.name}: {c.detail}" for c in self.checks if not c.ok)


@record
class Watch:
    """What the loop knows this tick, for the watchdogs."""

    imu_age_s: float
    esc_age_s: float
    probe_age_s: float
    tilt_deg: float
    rate_rad_s: float
    overruns_in_row: int
    esc_errors: tuple[int, int, int, int] = (0, 0, 0, 0)
    """New errors each ESC reported since arming."""
    imu_frozen_s: float = 0.0
    """How long the IMU's values have been bit-identical."""


class Supervisor:
    """See the module docstring."""

    def __init__(
        self,
        limits: SupervisorLimits,
        *,
        on_event: Callable[[SupervisorEvent], None] | None = None,
        history: int = 1000,
    ) -> None:
        self.limits = limits
        self.mode = Mode.DISARMED
        self.degraded = False
        self.degraded_reason = ""
        self.events: deque[SupervisorEvent] = deque(maxlen=history)
        self._on_event = on_event

    # --- bookkeeping --------------------------------------------------------------------
    def _emit(self, t_s: float, previous: Mode, kind: str, reason: str) -> None:
        ev = SupervisorEvent(t_s, previous.value, self.mode.value, kind, reason)
        self.events.append(ev)
        if self._on_event is not None:
            self._on_event(ev)

    def _go(self, t_s: float, mode: Mode, reason: str) -> None:
        prev = self.mode
        self.mode = mode
        self._emit(t_s, prev, "transition", reason)

    def note(self, t_s: float, kind: str, reason: str) -> None:
        """Record an event that is not a transition (e.g. an accepted command)."""
        self._emit(t_s, self.mode, kind, reason)

    def reject(self, t_s: float, reason: str) -> Decision:
        """Record a refused request (e.g. a malformed command) as an event."""
        return self._reject(t_s, reason)

    def _reject(self, t_s: float, reason: str) -> Decision:
        self._emit(t_s, self.mode, "rejected", reason)
        return Decision(False, reason)

    @property
    def motors_enabled(self) -> bool:
        return self.mode not in MOTORS_STOPPED

    @property
    def last_event(self) -> SupervisorEvent | None:
        return self.events[-1] if self.events else None

    # --- requests -----------------------------------------------------------------------
    def request_arm(self, t_s: float, preflight: Preflight, *, confirmed: bool) -> Decision:
        if self.mode is not Mode.DISARMED:
            return self._reject(t_s, f"arm: only from DISARMED (now {self.mode})")
        if not confirmed:
            return self._reject(t_s, "arm: needs explicit confirmation")
        if not preflight.ok:
            return self._reject(t_s, f"arm: preflight failed: {preflight.failures()}")
        self._go(t_s, Mode.ARMED, "armed: preflight passed, confirmed")
        return Decision(True, "armed")

    def request_activate(self, t_s: float) -> Decision:
        if self.mode is not Mode.ARMED:
            return self._reject(t_s, f"activate: only from ARMED (now {self.mode})")
        self._go(t_s, Mode.ACTIVE, "active: controller drives the motors")
        return Decision(True, "active")

    def request_idle(self, t_s: float) -> Decision:
        if self.mode is not Mode.ACTIVE:
            return self._reject(t_s, f"idle: only from ACTIVE (now {self.mode})")
        self._go(t_s, Mode.ARMED, "idle: controller off, motors at idle")
        return Decision(True, "armed")

    def request_disarm(self, t_s: float, reason: str = "operator") -> Decision:
        if self.mode in (Mode.ESTOP, Mode.FAILSAFE):
            return self._reject(t_s, f"disarm: {self.mode} is latched; reset it")
        if self.mode is Mode.DISARMED:
            return Decision(True, "already disarmed")
        self._go(t_s, Mode.DISARMED, f"disarmed: {reason}")
        return Decision(True, "disarmed")

    def estop(self, t_s: float, source: str) -> Decision:
        """E-stop: always accepted, from any state, latched."""
        if self.mode is not Mode.ESTOP:
            self._go(t_s, Mode.ESTOP, f"e-stop: {source}")
        return Decision(True, "estop")

    def failsafe(self, t_s: float, reason: str) -> None:
        """Stop the motors and latch (not over an e-stop, which stays)."""
        if self.mode in (Mode.ESTOP, Mode.FAILSAFE):
            return
        self._go(t_s, Mode.FAILSAFE, f"failsafe: {reason}")

    def request_reset(self, t_s: float) -> Decision:
        if self.mode not in (Mode.ESTOP, Mode.FAILSAFE):
            return self._reject(t_s, f"reset: nothing to reset (now {self.mode})")
        self._go(t_s, Mode.DISARMED, f"reset from {self.mode}")
        return Decision(True, "disarmed")

    # --- watchdogs ----------------------------------------------------------------------
    def check(self, t_s: float, w: Watch) -> None:
        """Run the watchdogs on this tick's view of the devices and the stand."""
        lim = self.limits
        if self.motors_enabled:
            reason = ""
            if not w.imu_age_s <= lim.imu_timeout_s:
                reason = (
                    f"IMU silent or stale for {w.imu_age_s * 1e3:.1f} ms"
                    f" (limit {lim.imu_timeout_s * 1e3:.1f})"
                )
            elif lim.imu_frozen_s > 0.0 and w.imu_frozen_s > lim.imu_frozen_s:
                reason = (
                    f"IMU values frozen for {w.imu_frozen_s * 1e3:.1f} ms"
                    f" (limit {lim.imu_frozen_s * 1e3:.1f}): a stuck sensor"
                )
            elif not w.esc_age_s <= lim.esc_timeout_s:
                reason = (
                    f"ESC telemetry silent for {w.esc_age_s * 1e3:.0f} ms"
                    f" (limit {lim.esc_timeout_s * 1e3:.0f})"
                )
            elif not w.tilt_deg <= lim.max_tilt_deg:
                reason = f"tilt {w.tilt_deg:.1f} deg outside the envelope ({lim.max_tilt_deg:g})"
            elif not w.rate_rad_s <= lim.max_rate_rad_s:
                reason = (
                    f"rate {w.rate_rad_s:.1f} rad/s outside the envelope ({lim.max_rate_rad_s:g})"
                )
            elif w.overruns_in_row >= lim.max_overruns:
                reason = f"{w.overruns_in_row} loop overruns in a row"
            elif max(w.esc_errors) > lim.max_esc_errors:
                k = max(range(4), key=lambda i: w.esc_errors[i])
                reason = (
                    f"ESC {k} reported {w.esc_errors[k]} errors since arming"
                    f" (limit {lim.max_esc_errors})"
                )
            if reason:
                self.failsafe(t_s, reason)
        probes_ok = w.probe_age_s <= lim.probe_timeout_s
        if not probes_ok and not self.degraded:
            self.degraded = True
            self.degraded_reason = (
                f"probes silent for {w.probe_age_s * 1e3:.0f} ms: inertial-only control"
                if math.isfinite(w.probe_age_s)
                else "no probe data: inertial-only control"
            )
            self._emit(t_s, self.mode, "degraded", self.degraded_reason)
        elif probes_ok and self.degraded:
            self.degraded = False
            self.degraded_reason = ""
            self._emit(t_s, self.mode, "recovered", "probes back: flow sensing resumes")

    def gate(
        self, thrust_N: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        """The thrust the motors may have now: the controller's only when ACTIVE."""
        if self.mode is Mode.ACTIVE:
            return thrust_N
        if self.mode is Mode.ARMED:
            t = self.limits.idle_thrust_N
            return (t, t, t, t)
        return (0.0, 0.0, 0.0, 0.0)
