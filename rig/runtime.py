"""The control loop: sensors -> wind estimate -> controller -> supervisor -> ESCs.

One tick per IMU sample. :meth:`Loop.tick` is the same in every mode; what differs is who
advances time: in lockstep the simulated stand advances only after the loop has consumed a
tick (deterministic, as fast as the CPU allows); with hardware or a real-time dry run the tick
is driven by the arrival of IMU data. Everything the tick produced is handed to a sink after
the ESC command is out, so recording and publishing never sit between a sample and its command.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from control import so3
from control.aero import FlowFeedForward
from control.estimator import ProbeReading, WindEstimate, WindEstimator, ZeroOffsets
from control.geometric import (
    ControllerState,
    ControlModel,
    ControlOutput,
    Setpoint,
    control_step_flat,
)
from control.so3 import R_flat_from_quat, R_from_quat, quat_from_R
from drivers.base import Clock, EscBank, ImuDriver, ProbeArray
from drivers.registry import DeviceContext, driver_class
from drivers.samples import EscTelemetry, ImuSample, ProbeSample
from rig import commands
from rig.commands import CommandReply
from rig.config import RigConfig
from rig.errors import CommandRejected
from rig.iosink import Sink
from rig.messages import (
    CalibrationMsg,
    CanFrameMsg,
    ControlMsg,
    EscMsg,
    EventMsg,
    ImuMsg,
    LoopStatsMsg,
    ProbeMsg,
    SerialBytesMsg,
    StateMsg,
    WindMsg,
)
from rig.summary import SummaryTracker
from rig.supervisor import Mode, Preflight, Supervisor, SupervisorEvent, Watch
from sim.params import StandParams
from sim.stand import InitialCondition

_NAN3 = (math.nan, math.nan, math.nan)


def control_model(p: StandParams) -> ControlModel:
    """The controller's model of the stand, from the plant parameters."""
    return ControlModel(
        inertia_kg_m2=p.inertia_kg_m2,
        arm_m=p.arm_m,
        torque_coefficient_m=p.torque_coefficient_m,
        nominal_thrust_N=p.nominal_thrust_N,
        max_thrust_N=p.max_thrust_N,
    )


class LoopStats:
    """Tick period, jitter, latency and overruns over a sliding window.

    Kept in integer nanoseconds and updated per tick in O(1) (the period's sum and sum of
    squares, exact; sliding maxima; the latencies in a sorted list): a tick that publishes
    the statistics spent 400 us on them in a real-time run when they were computed over the
    window then. :func:`stats_message` turns the aggregates into the message (rig/rerun_log.py
    builds a re-run's from the same integers)."""

    def __init__(self, period_s: float, window: int) -> None:
        self.period_s = period_s
        self.window = window
        self._periods: deque[int] = deque()
        self._p_sum = 0
        self._p_sq = 0
        self._p_max: deque[tuple[int, int]] = deque()  # (index, period), decreasing
        self._n_periods = 0
        self._latency: deque[int] = deque()
        self._lat_sorted: list[int] = []
        self._c_max: deque[tuple[int, int]] = deque()  # (tick, compute time), decreasing
        self._last_sample_ns: int | None = None
        self._last_seq: int | None = None
        self.ticks = 0
        self.overruns = 0
        self.overruns_in_row = 0
        self.missed_imu = 0

    def record(self, sample: ImuSample, t_start_ns: int, t_cmd_ns: int) -> None:
        self.ticks += 1
        window = self.window
        if self._last_sample_ns is not None:
            p = sample.t_ns - self._last_sample_ns
            periods = self._periods
            if len(periods) == window:
                old = periods.popleft()
                self._p_sum -= old
                self._p_sq -= old * old
            periods.append(p)
            self._p_sum += p
            self._p_sq += p * p
            i = self._n_periods
            self._n_periods = i + 1
            _slide_max(self._p_max, i, p, window)
        if self._last_seq is not None and sample.seq > self._last_seq + 1:
            self.missed_imu += sample.seq - self._last_seq - 1
        self._last_sample_ns, self._last_seq = sample.t_ns, sample.seq
        lat = t_cmd_ns - sample.t_ns
        latency, ordered = self._latency, self._lat_sorted
        if len(latency) == window:
            del ordered[bisect.bisect_left(ordered, latency.popleft())]
        latency.append(lat)
        bisect.insort(ordered, lat)
        compute = t_cmd_ns - t_start_ns
        _slide_max(self._c_max, self.ticks, compute, window)
        if compute * 1e-9 > self.period_s:
            self.overruns += 1
            self.overruns_in_row += 1
        else:
            self.overruns_in_row = 0

    def message(self, t_s: float, dropped: int) -> LoopStatsMsg:
        ordered = self._lat_sorted
        return stats_message(
            t_s,
            ticks=self.ticks,
            window=len(self._latency),
            n_periods=len(self._periods),
            period_sum_ns=self._p_sum,
            period_sq_ns2=self._p_sq,
            period_max_ns=self._p_max[0][1] if self._p_max else None,
            latency_p50_ns=ordered[len(ordered) // 2] if ordered else None,
            latency_max_ns=ordered[-1] if ordered else None,
            compute_max_ns=self._c_max[0][1] if self._c_max else None,
            overruns=self.overruns,
            missed_imu=self.missed_imu,
            dropped=dropped,
        )


def _slide_max(q: deque[tuple[int, int]], i: int, value: int, window: int) -> None:
    """Push value number ``i`` into the decreasing deque of a sliding maximum over ``window``."""
    while q and q[-1][1] <= value:
        q.pop()
    q.append((i, value))
    if q[0][0] <= i - window:
        q.popleft()


def stats_message(
    t_s: float,
    *,
    ticks: int,
    window: int,
    n_periods: int,
    period_sum_ns: int,
    period_sq_ns2: int,
    period_max_ns: int | None,
    latency_p50_ns: int | None,
    latency_max_ns: int | None,
    compute_max_ns: int | None,
    overruns: int,
    missed_imu: int,
    dropped: int,
) -> LoopStatsMsg:
    """The loop statistics message of a window's integer aggregates (NaN where empty)."""
    nan = math.nan
    if n_periods:
        mean_ns = period_sum_ns / n_periods  # int / int: correctly rounded
        var_ns2 = (period_sq_ns2 * n_periods - period_sum_ns * period_sum_ns) / (
            n_periods * n_periods
        )
        jitter_ms = math.sqrt(var_ns2) * 1e-6
    else:
        mean_ns = jitter_ms = nan
    return LoopStatsMsg(
        t_s=t_s,
        ticks=ticks,
        window=window,
        period_mean_ms=mean_ns * 1e-6,
        period_jitter_ms=jitter_ms,
        period_max_ms=nan if period_max_ns is None else period_max_ns * 1e-6,
        latency_p50_us=nan if latency_p50_ns is None else latency_p50_ns * 1e-3,
        latency_max_us=nan if latency_max_ns is None else latency_max_ns * 1e-3,
        compute_max_us=nan if compute_max_ns is None else compute_max_ns * 1e-3,
        overruns=overruns,
        missed_imu=missed_imu,
        sink_dropped=dropped,
    )


_Z3 = (0.0, 0.0, 0.0)
_Z4 = (0.0, 0.0, 0.0, 0.0)


def _failed_output(last: ControlOutput | None) -> ControlOutput:
    """What a tick whose controller raised reports: no thrust, the last errors known."""
    nan3 = (math.nan, math.nan, math.nan)
    return ControlOutput(
        thrust_N=_Z4,
        thrust_demand_N=_Z4,
        saturated=(False, False, False, False),
        v=_Z3,
        v_applied=_Z3,
        delta=_Z3,
        u=_Z3,
        e_R=last.e_R if last is not None else nan3,
        e_Omega_rad_s=last.e_Omega_rad_s if last is not None else nan3,
        psi=last.psi if last is not None else math.nan,
        error_angle_rad=last.error_angle_rad if last is not None else math.nan,
        lemma1_slack_N=math.nan,
        prop2_slack_N=math.nan,
        M_aero_ff_Nm=_Z3,
    )


def setpoint_from(axis_angle_deg: tuple[float, ...]) -> Setpoint:
    return Setpoint.hold(InitialCondition(axis_angle_deg=axis_angle_deg).rotation())


def _age_s(now_ns: int, t_ns: int | None) -> float:
    return math.inf if t_ns is None else max(0.0, (now_ns - t_ns) * 1e-9)


class Loop:
    """One control loop over three devices; see the module docstring."""

    STATS_EVERY = 80  # ticks between loop-statistics messages (10 Hz at 800 Hz)

    def __init__(
        self,
        cfg: RigConfig,
        imu: ImuDriver,
        probes: ProbeArray,
        escs: EscBank,
        *,
        clock: Clock,
        sink: Sink | None,
        supervisor: Supervisor | None = None,
        supervisor_cls: type[Supervisor] = Supervisor,
        wind: WindEstimator | None = None,
        feedforward: FlowFeedForward | None = None,
        truth_wind_B: Callable[[], tuple[float, float, float]] | None = None,
        preflight: Callable[[], Preflight] | None = None,
        dry_run: Callable[[str, Any, float], str] | None = None,
        allow_unsaturated: bool = False,
    ) -> None:
        self.preflight = preflight
        self.dry_run = dry_run
        self.allow_unsaturated = allow_unsaturated
        self.probes_zeroed = False
        self._raw: list[tuple[int, int, str, Any]] = []
        self._taps_attached = False
        # Ticks per hand-over to the sink: 1 in real time (subscribers see every tick at
        # once); lockstep batches ticks to save a pipe write and a wake-up per tick.
        self.flush_every = 1
        self.poll_probes_in_tick = True
        """Poll the probes and fuse their samples in the tick, before the command (lockstep:
        the twins deliver in step). The real-time runner clears it: the probes are then
        received between ticks and after each command, never between an IMU sample and its
        command (a 100 Hz burst of probe frames decoded there made the latency tail), and
        :meth:`fuse_received_probes` fuses each sample as it is received, at its own time
        stamp; the tick only predicts the estimate forward to its IMU sample. A sample that
        comes during a tick reaches the next one, 1.25 ms later."""
        self.gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.cfg = cfg
        self.imu, self.probes, self.escs = imu, probes, escs
        self.clock = clock
        self.sink = sink
        # The loop owns its supervisor (whose events it logs) unless one is given.
        self.supervisor = (
            supervisor
            if supervisor is not None
            else supervisor_cls(cfg.supervisor, on_event=self.on_event)
        )
        self.wind = wind
        self.feedforward = feedforward
        self.truth_wind_B = truth_wind_B
        self.model = control_model(cfg.plant)
        self.params = cfg.controller
        self._q_d: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
        self.set_setpoint(setpoint_from(cfg.setpoint.axis_angle_deg))
        self.dt = 1.0 / cfg.loop.rate_hz
        self.cstate = ControllerState()
        self.summary = SummaryTracker()
        """The figures of the current (or last) go: the span of ACTIVE ticks under way."""
        self.gos: list[SummaryTracker] = [self.summary]
        """The figures of each go of the session, one per span of ACTIVE ticks (as
        :func:`rig.report.load_runs` splits a log), each counted from its own first
        controlled tick; the last is :attr:`summary`."""
        self._in_go = False
        self.stats = LoopStats(self.dt, window=800)
        self._seq = 0
        self._t0_ns: int | None = None
        self._last_probe_ns: int | None = None
        self._probe_last_ns: dict[int, int] = {}
        self._probes_lost: set[int] = set()
        # IMU freshness: the last sample whose device time advanced (a sensor repeating its
        # time stamp is stale however often it sends), and since when the values are frozen.
        self._imu_dev_ns: int | None = None
        self._imu_fresh_ns: int | None = None
        self._imu_values: tuple[Any, Any] | None = None
        self._imu_frozen_since_ns: int | None = None
        # A noiseless simulated IMU (sensors.ideal) repeats itself at rest: no frozen check.
        self._frozen_check = not cfg.sensors.ideal
        self._last_esc_ns: int | None = None
        self._probe_seen: dict[int, int] = {}
        self._esc_seen: list[int] = [-1, -1, -1, -1]
        self._esc_last_ns: list[int | None] = [None, None, None, None]
        self._esc_errors: list[int] = [0, 0, 0, 0]
        self._esc_error_base: list[int | None] = [None, None, None, None]
        self.fault_hook: Callable[[], int] | None = None
        """Fault injection (dry runs): called in each tick before the controller; may raise
        (a controller fault) or return extra compute time in ns (an overrun)."""
        self._pending_events: list[SupervisorEvent] = []
        self.last_output: ControlOutput | None = None
        self.last_wind: WindEstimate | None = None
        # Real time: the samples fused since the last tick (its ProbeMsgs), how many of them
        # the estimator used and rejected (its WindMsg), and the body rate it took for them.
        self._fused: list[ProbeSample] = []
        self._fused_used = 0
        self._fused_rejected = 0
        self._last_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
        names = [p.name for p in cfg.probe]
        self._probe_names = names

    def readable_fds(self) -> dict[int, list[Callable[[], object]]]:
        """The probes' and ESCs' :meth:`drivers.base.Device.readable_fds`, by descriptor."""
        out: dict[int, list[Callable[[], object]]] = {}
        for dev in (self.probes, self.escs):
            for fd, call in dev.readable_fds():
                out.setdefault(fd, []).append(call)
        return out

    # --- time -----------------------------------------------------------------------------
    def set_time_origin(self, t0_ns: int) -> None:
        """Messages carry t_s = (t − t0): dry runs put t = 0 at the release of the stand."""
        self._t0_ns = t0_ns

    def t_s(self, t_ns: int) -> float:
        if self._t0_ns is None:
            self._t0_ns = t_ns
        return (t_ns - self._t0_ns) * 1e-9

    def on_event(self, ev: SupervisorEvent) -> None:
        """Supervisor callback: queue the event for the sink (it is written this tick)."""
        self._pending_events.append(ev)
        if ev.kind == "transition" and ev.mode == Mode.ARMED.value:
            # ESC error counters count from here: what an ESC reported before arming was
            # seen at preflight and is not a reason to stop later.
            self._esc_error_base = [
                None if seen < 0 else self._esc_errors[i] for i, seen in enumerate(self._esc_seen)
            ]

    def set_probe_offsets(self, offsets: ZeroOffsets | None, *, source: str) -> None:
        """Use these zero offsets from the next tick on, and log them."""
        if self.wind is not None:
            self.wind.set_offsets(offsets)
        self.probes_zeroed = offsets is not None
        if self.sink is not None and offsets is not None:
            now = self.clock.now_ns()
            self.sink.put(
                CalibrationMsg.TOPIC,
                CalibrationMsg(
                    self.t_s(now),
                    tuple(self._probe_names),
                    tuple(offsets.offsets_Pa),
                    self.gyro_bias,
                    source,
                ),
                now,
            )
            self.sink.flush()

    def set_setpoint_quaternion(self, q_xyzw: tuple[float, ...]) -> None:
        """Hold the attitude of this quaternion (x, y, z, w); a no-op if it is the current one."""
        if tuple(q_xyzw) != self._q_d:
            self.setpoint = Setpoint.hold(R_from_quat(q_xyzw))
            self._q_d = (q_xyzw[0], q_xyzw[1], q_xyzw[2], q_xyzw[3])

    def set_setpoint(self, sp: Setpoint) -> None:
        """Hold ``sp``, its attitude as the logged quaternion gives it: R_d rebuilt from
        ``quat_from_R(sp.R_d)`` (within rounding of it), so that a re-run, which has only the
        quaternion, holds the same matrix bit for bit (with ``sp.R_d`` itself a re-run of a
        setpoint step differed from the log by an ulp of thrust)."""
        q = quat_from_R(sp.R_d)
        self.setpoint = Setpoint(R_from_quat(q), sp.omega_d, sp.domega_d)
        self._q_d = q

    # --- the tick -------------------------------------------------------------------------
    async def tick(self) -> None:
        """Wait for the next IMU sample and act on it."""
        if not self._taps_attached:
            self.attach_raw_taps()
        imu = await self.imu.read()
        self.process(imu)

    def attach_raw_taps(self) -> None:
        """Record what the devices read and write, byte for byte, on the raw channels."""
        self._taps_attached = True
        if self.sink is None or not self.cfg.log.raw_frames:
            return
        raw = self._raw
        clock = self.clock  # our clock, not the interface's: lockstep logs stay deterministic
        if hasattr(self.imu, "raw_tap"):
            name = self.imu.name
            self.imu.raw_tap = lambda t_ns, data: raw.append((0, t_ns, name, data))
        for b in self.can_buses():
            b.tap = lambda direction, f: raw.append((1, clock.now_ns(), direction, f))

    def can_buses(self) -> list[Any]:
        """The shared CAN buses (:class:`drivers.canbus.SharedCanBus`) of the probes and the
        ESCs, each once; none for devices without one."""
        found = (getattr(d, "bus", None) for d in (self.probes, self.escs))
        buses = {id(b): b for b in found if b is not None and hasattr(b, "tap")}
        return list(buses.values())

    def _flush_raw(self) -> None:
        sink = self.sink
        if sink is None or not self._raw:
            self._raw.clear()
            return
        for kind, t_ns, who, item in self._raw:
            if kind == 0:
                sink.put(SerialBytesMsg.TOPIC, SerialBytesMsg(self.t_s(t_ns), who, item), t_ns)
            else:
                sink.put(
                    CanFrameMsg.TOPIC,
                    CanFrameMsg(
                        self.t_s(t_ns),
                        who,
                        item.arbitration_id,
                        item.is_extended_id,
                        item.is_error_frame,
                        bytes(item.data),
                    ),
                    t_ns,
                )
        self._raw.clear()

    def process(self, imu: ImuSample) -> None:
        if not self._taps_attached:
            self.attach_raw_taps()
        t_start = self.clock.now_ns()
        t_s = self.t_s(imu.t_ns)
        # R and Ω as plain floats: numpy's per-call cost dominates at 3x3 (control_step_flat).
        Rf = R_flat_from_quat(imu.quaternion_xyzw)
        gb = self.gyro_bias
        w_meas = imu.omega_B_rad_s
        if gb != (0.0, 0.0, 0.0):
            w_meas = (w_meas[0] - gb[0], w_meas[1] - gb[1], w_meas[2] - gb[2])
        wx, wy, wz = float(w_meas[0]), float(w_meas[1]), float(w_meas[2])

        # Probes: whatever arrived since the last tick (in real time, already fused).
        polled = self.poll_probes_in_tick
        if polled:
            new_probes = self._note_probes(self.probes.latest())
        else:
            new_probes, self._fused = self._fused, []
        self._last_w = (wx, wy, wz)
        if self._probe_last_ns:
            self._watch_probes(t_s)
        dev = imu.device_time_ns
        if dev < 0 or self._imu_dev_ns is None or dev > self._imu_dev_ns:  # -1: no device clock
            self._imu_dev_ns = dev
            self._imu_fresh_ns = imu.t_ns
        values = (imu.quaternion_xyzw, imu.omega_B_rad_s)
        if values != self._imu_values:
            self._imu_values = values
            self._imu_frozen_since_ns = imu.t_ns

        # Wind estimate and the flow-sensing feed-forward (off while probes are degraded).
        # An exception here (a bug, a NaN the math refused) must not leave the motors on the
        # last command: FAILSAFE on this tick, with the error as the reason.
        #
        # In real time the probes were fused between ticks, and the tick needs only the wind
        # predicted to its sample: the mean now, the covariance and the estimate's record
        # after the command (WindEstimator.wind_at gives the update's wind to the bit).
        sup = self.supervisor
        wind = self.wind
        est = None
        extra_ns = 0
        try:
            if self.fault_hook is not None:
                extra_ns = self.fault_hook()
            if wind is None:
                wind_B, status = (0.0, 0.0, 0.0), "unavailable"
            elif polled:
                est = self.last_wind = wind.update(t_s, self._readings(new_probes), w_meas)
                wind_B, status = est.wind_B_m_s, est.status
            else:
                wind_B, status = wind.wind_at(t_s, w_meas)
            ff = self.feedforward
            use_ff = (
                self.params.flow_sensing and ff is not None and status == "ok" and not sup.degraded
            )
            M_ff = ff.moment(wind_B) if use_ff and ff is not None else (0.0, 0.0, 0.0)

            out, new_state = control_step_flat(
                Rf, (wx, wy, wz), self.setpoint, M_ff, self.model, self.params, self.cstate, self.dt
            )
        except Exception as err:  # any controller error stops the motors
            sup.failsafe(t_s, f"controller error: {type(err).__name__}: {err}")
            out, new_state = _failed_output(self.last_output), self.cstate
            use_ff = False
        # The integrator runs only while the controller drives the motors.
        if sup.mode is Mode.ACTIVE:
            self.cstate = new_state

        now = self.clock.now_ns()
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, Rf[8]))))
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        sup.check(
            t_s,
            Watch(
                imu_age_s=_age_s(now, self._imu_fresh_ns),
                esc_age_s=_age_s(now, self._last_esc_ns),
                probe_age_s=_age_s(now, self._last_probe_ns),
                tilt_deg=tilt,
                rate_rad_s=rate,
                overruns_in_row=self.stats.overruns_in_row,
                esc_errors=self._esc_errors_since_arming(),
                imu_frozen_s=(
                    _age_s(imu.t_ns, self._imu_frozen_since_ns) if self._frozen_check else 0.0
                ),
            ),
        )
        cmd = sup.gate(out.thrust_N)
        self.escs.command(cmd)
        t_cmd = self.clock.now_ns() + extra_ns
        self.last_output = out
        self.stats.record(imu, t_start, t_cmd)

        # --- after the command: ESC telemetry ----------------------------------------------
        # Nothing in the command needs it, and decoding the ESCs' status transfers (four every
        # 20 ms) before the command added most of a millisecond to those ticks' latency. The
        # watchdog sees it on the next tick, 1.25 ms later, against a timeout of 100s of ms.
        new_esc = self._esc_telemetry()
        if not polled:
            if wind is not None:
                try:
                    est = self.last_wind = wind.update(t_s, (), w_meas)
                except Exception as err:  # as in the tick: the motors stop (next command)
                    sup.failsafe(t_s, f"wind estimator error: {type(err).__name__}: {err}")
            if est is not None and (self._fused_used or self._fused_rejected):
                # The tick's estimate counts the samples fused since the last one.
                est = self.last_wind = replace(
                    est,
                    n_used=est.n_used + self._fused_used,
                    n_rejected=est.n_rejected + self._fused_rejected,
                )
            self._fused_used = self._fused_rejected = 0
            self.probes.latest()  # what came during this tick, for the next one
            self.fuse_received_probes()

        # --- after the command: messages ------------------------------------------------
        self._seq += 1
        seq = self._seq
        state, control = self.tick_messages(imu, t_s, seq, w_meas, out, use_ff, cmd, t_cmd)
        if (state.mode == "ACTIVE") is not self._in_go:
            self._go_edge()
        self.summary.update(state, control)
        sink = self.sink
        if sink is None:
            self._pending_events.clear()
            return
        self.put_tick(sink, imu, t_s, seq, state, control, new_probes, new_esc, est)

    def _note_probes(self, latest: tuple[ProbeSample | None, ...]) -> list[ProbeSample]:
        """The samples of ``latest`` not seen before, into the probe watchdog's state."""
        new = [s for s in latest if s is not None and self._probe_seen.get(s.probe) != s.seq]
        for s in new:
            self._probe_seen[s.probe] = s.seq
            self._probe_last_ns[s.probe] = s.t_ns
            self._last_probe_ns = (
                s.t_ns if self._last_probe_ns is None else max(self._last_probe_ns, s.t_ns)
            )
        return new

    def _readings(self, samples: list[ProbeSample]) -> list[ProbeReading]:
        return [
            ProbeReading(p.probe, self.t_s(p.t_ns), p.differential_pressure_Pa) for p in samples
        ]

    def fuse_received_probes(self) -> None:
        """Real time: fuse the probe samples received since the last call into the wind
        estimate now, each at its own time stamp, with the last tick's body rate; the next
        tick logs them and predicts the estimate forward to its IMU sample. The real-time
        runner calls it after each CAN receive between ticks, and the tick after its command,
        so that a burst's fusion (25-30 µs for four samples) is never between an IMU sample
        and its command. An estimator error stops the motors, as in the tick. Before the
        first tick (which sets the log's time origin) it leaves the samples to the next call."""
        if self._t0_ns is None:
            return
        new = self._note_probes(self.probes.received())
        if not new:
            return
        self._fused += new
        if self.wind is None:
            return
        t_s = self.t_s(self.clock.now_ns())
        try:
            est = self.wind.update(t_s, self._readings(new), self._last_w)
        except Exception as err:  # as a controller error: the motors stop
            self.supervisor.failsafe(t_s, f"wind estimator error: {type(err).__name__}: {err}")
            return
        self._fused_used += est.n_used
        self._fused_rejected += est.n_rejected

    def _go_edge(self) -> None:
        """The stand was given to the controller, or taken from it: a new go begins with the
        first ACTIVE tick after others (the figures of the one before stay in :attr:`gos`)."""
        self._in_go = not self._in_go
        if self._in_go and self.summary.ticks:
            self.summary.close()
            self.summary = SummaryTracker()
            self.gos.append(self.summary)

    def _esc_telemetry(self) -> list[EscTelemetry]:
        """The ESC samples that arrived since the last tick, into the watchdog's state."""
        new_esc = []
        for i, e in enumerate(self.escs.telemetry()):
            if e is not None and e.t_ns != self._esc_seen[i]:
                self._esc_seen[i] = e.t_ns
                new_esc.append(e)
                self._esc_last_ns[i] = e.t_ns
                self._esc_errors[i] = e.error_count
                if self._esc_error_base[i] is None:
                    self._esc_error_base[i] = e.error_count
        # The ESC watchdog looks at the quietest ESC: one silent motor is a lost motor.
        last = self._esc_last_ns
        self._last_esc_ns = min(t for t in last if t is not None) if None not in last else None
        return new_esc

    def tick_messages(
        self,
        imu: ImuSample,
        t_s: float,
        seq: int,
        w_meas: tuple[float, float, float],
        out: ControlOutput,
        use_ff: bool,
        cmd: tuple[float, float, float, float],
        t_cmd: int,
    ) -> tuple[StateMsg, ControlMsg]:
        """The state and control messages of one tick (the re-run's fast tick shares these)."""
        state = StateMsg(
            t_s=t_s,
            seq=seq,
            quaternion_xyzw=imu.quaternion_xyzw,
            omega_B_rad_s=w_meas,
            quaternion_d_xyzw=self._q_d,
            e_R=out.e_R,
            e_Omega_rad_s=out.e_Omega_rad_s,
            psi=out.psi,
            error_angle_deg=math.degrees(out.error_angle_rad),
            mode=self.supervisor.mode.value,
        )
        control = ControlMsg(
            t_s=t_s,
            seq=seq,
            thrust_N=out.thrust_N,
            thrust_demand_N=out.thrust_demand_N,
            saturated=out.saturated,
            v=out.v,
            v_applied=out.v_applied,
            delta=out.delta,
            u=out.u,
            lemma1_slack_N=out.lemma1_slack_N,
            prop2_slack_N=out.prop2_slack_N,
            M_aero_ff_Nm=out.M_aero_ff_Nm,
            saturation_mode=self.params.saturation,
            flow_sensing=use_ff,
            thrust_cmd_N=cmd,
            latency_us=(t_cmd - imu.t_ns) * 1e-3,
        )
        return state, control

    def put_tick(
        self,
        sink: Sink,
        imu: ImuSample,
        t_s: float,
        seq: int,
        state: StateMsg,
        control: ControlMsg,
        new_probes: list[ProbeSample],
        new_esc: list[EscTelemetry],
        est: WindEstimate | None,
    ) -> None:
        """Hand one tick's messages to the sink: the sample, state, control, the new probe and
        ESC samples, the wind estimate, events, loop statistics every STATS_EVERY ticks.

        The messages built for the sink alone go to it as their fields, where it takes them
        so (``put_values``: the I/O process's sink builds them itself), which saves building
        each here (about 1 us a message, four a tick)."""
        t_ns = imu.t_ns
        put = sink.put
        values: Callable[[str, type[Any], tuple[Any, ...], int], None] | None
        values = getattr(sink, "put_values", None)
        if values is None:

            def values(topic: str, cls: type[Any], fields: tuple[Any, ...], t: int) -> None:
                put(topic, cls(*fields), t)

        values(
            ImuMsg.TOPIC,
            ImuMsg,
            (
                t_s,
                imu.seq,
                imu.device_time_ns,
                imu.quaternion_xyzw,
                imu.omega_B_rad_s,
                imu.accel_B_m_s2,
            ),
            t_ns,
        )
        put(StateMsg.TOPIC, state, t_ns)
        put(ControlMsg.TOPIC, control, t_ns)
        for p in new_probes:
            values(ProbeMsg.TOPIC, ProbeMsg, self._probe_fields(p), p.t_ns)
        for e in new_esc:
            values(
                EscMsg.TOPIC,
                EscMsg,
                (
                    self.t_s(e.t_ns),
                    e.index,
                    e.rpm,
                    e.voltage_V,
                    e.current_A,
                    e.temperature_K,
                    e.error_count,
                ),
                e.t_ns,
            )
        if est is not None:
            truth = self.truth_wind_B() if self.truth_wind_B is not None else _NAN3
            values(
                WindMsg.TOPIC,
                WindMsg,
                (
                    t_s,
                    seq,
                    est.wind_B_m_s,
                    est.std_B_m_s,
                    est.status,
                    est.n_used,
                    est.n_rejected,
                    truth,
                ),
                t_ns,
            )
        self.flush_events(t_ns)
        if seq % self.STATS_EVERY == 0:
            put(LoopStatsMsg.TOPIC, self.stats.message(t_s, sink.dropped), t_ns)
        if seq % self.flush_every == 0:
            sink.flush()

    def _probe_fields(self, p: ProbeSample) -> tuple[Any, ...]:
        """A probe sample's :class:`ProbeMsg` fields, in order."""
        name = self._probe_names[p.probe] if p.probe < len(self._probe_names) else str(p.probe)
        return (self.t_s(p.t_ns), p.seq, p.probe, name, p.differential_pressure_Pa, p.temperature_K)

    def flush_probes(self) -> None:
        """End of a real-time run: log the probe samples that no tick will log, those fused
        after the last tick's command and those received since (the runner calls it after
        its last tick, the receivers stopped). In lockstep each tick logs its own samples
        and there are none. Before any tick there is no time origin, and no sample was
        taken (:meth:`fuse_received_probes` leaves them)."""
        if self._t0_ns is None:
            return
        late = self._fused + self._note_probes(self.probes.received())
        self._fused = []
        sink = self.sink
        if sink is None:
            return
        for p in late:
            sink.put(ProbeMsg.TOPIC, ProbeMsg(*self._probe_fields(p)), p.t_ns)

    def _watch_probes(self, t_s: float) -> None:
        """One probe silent beyond the probe timeout is an event (the estimator goes on with
        the others); all of them silent is the supervisor's degraded mode."""
        now = self.clock.now_ns()
        limit_ns = self.supervisor.limits.probe_timeout_s * 1e9
        names = self._probe_names
        for i, t in self._probe_last_ns.items():
            name = names[i] if i < len(names) else str(i)
            if now - t > limit_ns:
                if i not in self._probes_lost:
                    self._probes_lost.add(i)
                    others = len(self._probe_last_ns) - len(self._probes_lost)
                    self.supervisor.note(
                        t_s,
                        "device",
                        f"probe {name} silent for {(now - t) * 1e-6:.0f} ms:"
                        f" wind from the other {others}",
                    )
            elif i in self._probes_lost:
                self._probes_lost.discard(i)
                self.supervisor.note(t_s, "device", f"probe {name} back")

    def _esc_errors_since_arming(self) -> tuple[int, int, int, int]:
        n, b = self._esc_errors, self._esc_error_base
        return (
            n[0] - (b[0] if b[0] is not None else n[0]),
            n[1] - (b[1] if b[1] is not None else n[1]),
            n[2] - (b[2] if b[2] is not None else n[2]),
            n[3] - (b[3] if b[3] is not None else n[3]),
        )

    def no_sample(self) -> None:
        """No IMU sample this tick: the IMU watchdog on the sample's age, and stop at once when
        the motors may not run (repeated while the IMU stays silent)."""
        now = self.clock.now_ns()
        last = self.imu.latest()
        age = _age_s(now, None if last is None else last.t_ns)
        sup = self.supervisor
        limit = sup.limits.imu_timeout_s
        if sup.motors_enabled and age > limit:
            sup.failsafe(
                self.t_s(now), f"IMU silent for {age * 1e3:.1f} ms (limit {limit * 1e3:.1f})"
            )
        if not sup.motors_enabled:
            self.escs.stop()
        self.flush_events(now)

    # --- commands -------------------------------------------------------------------------
    def handle_command(self, name: str, payload: bytes, t_s: float) -> CommandReply:
        """Validate and apply one command (from the bus or the dashboard) between ticks."""
        sup = self.supervisor
        try:
            cmd = commands.decode_command(name, payload)
            if name in commands.DRY_RUN_ONLY and self.dry_run is None:
                raise CommandRejected(f"{name}: only available in dry runs")
            reason = self._apply(name, cmd, t_s)
            # Accepted commands are events too: the log then holds everything that changed the
            # loop (a re-run replays them), and who did what is on record.
            if name not in ("arm", "activate", "idle", "disarm", "estop", "reset"):
                sup.note(t_s, "command", f"{name} {payload.decode(errors='replace')}")
        except CommandRejected as err:
            if not getattr(err, "logged", False):
                sup.reject(t_s, str(err))  # every refusal is an event
            return CommandReply(name, False, str(err), sup.mode.value)
        return CommandReply(name, True, reason, sup.mode.value)

    def _apply(self, name: str, cmd: Any, t_s: float) -> str:
        sup = self.supervisor
        decision = None
        if name == "estop":
            decision = sup.estop(t_s, cmd.source)
        elif name == "arm":
            if self.preflight is None:
                raise CommandRejected("arm: this rig cannot run a preflight")
            decision = sup.request_arm(t_s, self.preflight(), confirmed=cmd.confirm)
        elif name == "activate":
            decision = sup.request_activate(t_s)
        elif name == "idle":
            decision = sup.request_idle(t_s)
        elif name == "disarm":
            decision = sup.request_disarm(t_s)
        elif name == "reset":
            decision = sup.request_reset(t_s)
        if decision is not None:
            if not decision.accepted:
                err = CommandRejected(decision.reason)
                err.logged = True  # type: ignore[attr-defined]  # the supervisor logged it
                raise err
            return decision.reason
        if name == "setpoint":
            self.set_setpoint(setpoint_from(cmd.axis_angle_deg))
            return f"setpoint {list(cmd.axis_angle_deg)}"
        if name == "nudge":
            R = self.setpoint.R_d @ so3.expm(np.radians([cmd.roll_deg, cmd.pitch_deg, cmd.yaw_deg]))
            if so3.error_angle_rad(R, np.eye(3)) > math.radians(commands.SETPOINT_LIMIT_DEG):
                raise CommandRejected(
                    f"nudge: the setpoint would leave ±{commands.SETPOINT_LIMIT_DEG:g} deg of level"
                )
            self.set_setpoint(Setpoint.hold(R))
            return "setpoint nudged"
        if name == "flow_sensing":
            self.params = replace(self.params, flow_sensing=cmd.enabled)
            return f"flow sensing {'on' if cmd.enabled else 'off'}"
        if name == "saturation":
            if cmd.mode == "none" and not self.allow_unsaturated:
                raise CommandRejected("saturation: 'none' needs ideal simulated actuators")
            self.params = replace(self.params, saturation=cmd.mode)
            return f"saturation {cmd.mode}"
        if name == "gains":
            changes = {
                k: getattr(cmd, k) for k in ("k_R", "k_Omega", "k_I") if getattr(cmd, k) is not None
            }
            if changes.get("k_R", 1.0) <= 0.0 or changes.get("k_Omega", 1.0) <= 0.0:
                raise CommandRejected("gains: k_R and k_Omega must be > 0")
            self.params = replace(self.params, **changes)
            return "gains " + ", ".join(f"{k} = {v:g}" for k, v in changes.items())
        if name in commands.DRY_RUN_ONLY and self.dry_run is not None:
            return str(self.dry_run(name, cmd, t_s))
        raise CommandRejected(f"{name}: not handled")  # pragma: no cover - table and code agree

    def flush_events(self, t_ns: int) -> None:
        """Write queued supervisor events (also called outside ticks, e.g. on IMU loss)."""
        if self.sink is None:
            self._pending_events.clear()
            return
        for ev in self._pending_events:
            self.sink.put(
                EventMsg.TOPIC, EventMsg(ev.t_s, ev.previous, ev.mode, ev.kind, ev.reason), t_ns
            )
        self._pending_events.clear()
        self._flush_raw()  # the frames of this tick, or of a stop sent without a sample


def build_devices(
    cfg: RigConfig, ctx: DeviceContext, twins: Any = None
) -> tuple[ImuDriver, ProbeArray, EscBank]:
    """Instantiate the configured drivers (not yet opened); with ``twins`` (a
    ``drivers.twins.WireTwins``), "twin" endpoints point at the twins' pty and virtual bus."""
    out: list[Any] = []
    for role, spec in (
        ("imu", cfg.devices.imu),
        ("probes", cfg.devices.probes),
        ("escs", cfg.devices.escs),
    ):
        cls: Any = driver_class(role, spec.driver)
        options = twins.options_for(role) if twins is not None else spec.options
        out.append(cls.from_config(role, options, ctx))
    imu, probes, escs = out
    return imu, probes, escs


def monotonic_ns() -> int:
    return time.monotonic_ns()
