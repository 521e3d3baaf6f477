"""The fault campaign (``rig campaign``): every fault the rig must survive, injected on purpose,
with the outcome measured from the log.

In-loop cases run a lockstep dry run on the real drivers against the wire-level twins
(:mod:`rig.faults` injects the fault one second after release, when the stand has settled).
The verdict comes from the log alone, as a reviewer would check it:

* the supervisor's event after the fault (``detect_ms``: fault to event);
* the first all-zero ``esc.RawCommand`` frame the rig put on the CAN bus after the event
  (``safe_ms``: event to that frame), read from the raw CAN channel, so "stopped" means the
  ESCs were told so on the wire, not that a variable changed;
* that nothing non-zero was sent afterwards (FAILSAFE latches);
* that the log is complete and reads back, with no gap in the tick sequence.

"stopped" passes when the event comes within the configured watchdog limit (plus one IMU
period) and the zero command within 2 IMU periods of it. "degraded" passes when the event comes
within the limit, the motors keep running and the recovery is logged when the fault ends.
"continues" passes when the loop neither stops nor degrades.

Process-level cases (signals, the recorder killed, a full disk, Zenoh peers) are in
:mod:`rig.campaign_proc`. :func:`write_table` renders everything as the Markdown table in
``docs/fault-campaign.md``.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from drivers.dronecan.codec import RawCommand, decode_payload
from rig.campaign_types import CaseResult
from rig.config import RigConfig
from rig.logio import iter_messages
from rig.logtools import log_info
from rig.scenario import FaultStep, Scenario

T_FAULT_S = 1.0
"""When in-loop faults start (s after release): the stand has settled by then."""

_RAW_COMMAND_ID = RawCommand.DATA_TYPE_ID


@dataclass(frozen=True, slots=True)
class LoopCase:
    """One in-loop case: faults (rig.faults devices and kinds) and the expected outcome."""

    name: str
    faults: tuple[tuple[str, str, float, float], ...]
    """(device, kind, value, duration_s), all starting at :data:`T_FAULT_S`."""
    expected: str
    limit_s: Callable[[RigConfig], float]
    """The watchdog limit that bounds detection (s)."""
    limit_doc: str
    duration_s: float = 2.0
    config: Callable[[RigConfig], RigConfig] | None = None
    note: str = ""
    event_kind: str = "degraded"
    """The event a "degraded" case expects: ``degraded`` (the supervisor's mode) or ``device``."""

    def injection(self) -> str:
        return "; ".join(
            f"{dev} {kind}"
            + (f" {value:g}" if kind not in ("silent", "stuck", "exception") else "")
            + (f" for {dur:g} s" if math.isfinite(dur) else "")
            for dev, kind, value, dur in self.faults
        )


def _period(cfg: RigConfig) -> float:
    return 1.0 / cfg.loop.rate_hz


def _frozen_time(cfg: RigConfig) -> RigConfig:
    """The VN-100 twin repeats its last sample with its time stamp frozen."""
    imu = replace(cfg.twins.imu, stuck_freezes_time=True)
    return replace(cfg, twins=replace(cfg.twins, imu=imu))


LOOP_CASES: tuple[LoopCase, ...] = (
    LoopCase(
        "IMU stale (time stamp frozen)",
        (("imu", "stuck", 1.0, math.inf),),
        "stopped",
        lambda c: c.supervisor.imu_timeout_s,
        "supervisor.imu_timeout_s",
        config=_frozen_time,
    ),
    LoopCase(
        "IMU stuck (values frozen, time advancing)",
        (("imu", "stuck", 1.0, math.inf),),
        "stopped",
        lambda c: c.supervisor.imu_frozen_s,
        "supervisor.imu_frozen_s",
    ),
    LoopCase(
        "IMU garbage bytes between frames",
        (("imu", "garbage", 0.5, 0.5),),
        "continues",
        lambda c: 0.0,
        "-",
        note="the parser resynchronises on the sync byte and the CRC",
    ),
    LoopCase(
        "IMU frames corrupted (CRC fails)",
        (("imu", "corrupt", 1.0, math.inf),),
        "stopped",
        lambda c: c.supervisor.imu_timeout_s,
        "supervisor.imu_timeout_s",
    ),
    LoopCase(
        "IMU disconnect, reconnect after 0.2 s",
        (("imu", "disconnect", 1.0, 0.2),),
        "stopped",
        lambda c: c.supervisor.imu_timeout_s,
        "supervisor.imu_timeout_s",
        note="FAILSAFE latches; the driver reopens the port when it is back",
    ),
    LoopCase(
        "one probe lost (fore silent 0.5 s)",
        (("probe:fore", "silent", 1.0, 0.5),),
        "degraded",
        lambda c: c.supervisor.probe_timeout_s,
        "supervisor.probe_timeout_s",
        note="the estimator goes on with the other probes; flow sensing stays on",
        event_kind="device",
    ),
    LoopCase(
        "all probes lost (silent 0.5 s)",
        (("probes", "silent", 1.0, 0.5),),
        "degraded",
        lambda c: c.supervisor.probe_timeout_s,
        "supervisor.probe_timeout_s",
        note="inertial-only control while they are gone",
    ),
    LoopCase(
        "one ESC node silent (ESC 2)",
        (("esc:2", "silent", 1.0, math.inf),),
        "stopped",
        lambda c: c.supervisor.esc_timeout_s,
        "supervisor.esc_timeout_s",
    ),
    LoopCase(
        "ESC status errors (ESC 1 error counter rising)",
        (("esc:1", "errors", 1.0, math.inf),),
        "stopped",
        lambda c: 1.0 / float(getattr(c.devices.escs.options, "telemetry_rate_hz", 50.0)),
        "one esc.Status period (devices.escs.telemetry_rate_hz)",
    ),
    LoopCase(
        "CAN bus-off (twin side off the bus 0.5 s)",
        (("bus", "bus_off", 0.5, 0.5),),
        "stopped",
        lambda c: c.supervisor.esc_timeout_s,
        "supervisor.esc_timeout_s",
        note="ESC telemetry stops; the ESCs' own command timeout also stops the motors",
    ),
    LoopCase(
        "attitude outside the envelope (knock: +20 rad/s about x)",
        (("stand", "kick", 20.0, math.inf),),
        "stopped",
        lambda c: 0.25,
        "time to tip past supervisor.max_tilt_deg",
    ),
    LoopCase(
        "rate outside the envelope (knock: +30 rad/s about x)",
        (("stand", "kick", 30.0, math.inf),),
        "stopped",
        lambda c: 0.0,
        "supervisor.max_rate_rad_s (first tick)",
    ),
    LoopCase(
        "repeated loop overruns (each tick 2 ms late)",
        (("loop", "overrun", 2.0, math.inf),),
        "stopped",
        lambda c: c.supervisor.max_overruns / c.loop.rate_hz,
        "supervisor.max_overruns ticks",
    ),
    LoopCase(
        "exception in the controller",
        (("loop", "exception", 1.0, math.inf),),
        "stopped",
        lambda c: 0.0,
        "the same tick",
    ),
)


# --- reading the verdict from the log ---------------------------------------------------------


@dataclass(slots=True)
class LogView:
    """What a case needs from its log."""

    events: list[dict[str, Any]] = field(default_factory=list)
    commands: list[tuple[float, tuple[int, ...]]] = field(default_factory=list)
    """(t_s, RawCommand.cmd) of every RawCommand the rig sent."""
    imu_times: list[float] = field(default_factory=list)
    state_seqs: list[int] = field(default_factory=list)
    complete: bool = False
    error: str = ""


def read_log(path: Path) -> LogView:
    v = LogView()
    try:
        info = log_info(path)
        v.complete = bool(info.get("complete")) and not info.get("truncated")
        for m in iter_messages(path, ["events", "raw_can", "imu", "state"]):
            d = m.data
            if m.topic == "events":
                v.events.append(d)
            elif m.topic == "raw_can":
                cid = int(d["can_id"])
                if d["direction"] != "tx" or (cid >> 8) & 0xFFFF != _RAW_COMMAND_ID:
                    continue
                data = d["data"]
                raw = data if isinstance(data, bytes) else _b64(data)
                if len(raw) < 2 or raw[-1] & 0xC0 != 0xC0:  # single-frame transfers only
                    continue
                msg = decode_payload(_RAW_COMMAND_ID, raw[:-1])
                assert isinstance(msg, RawCommand)
                v.commands.append((float(d["t_s"]), tuple(msg.cmd)))
            elif m.topic == "imu":
                v.imu_times.append(float(d["t_s"]))
            else:
                v.state_seqs.append(int(d["seq"]))
    except Exception as err:  # the log does not read: that is the finding
        v.error = f"{type(err).__name__}: {err}"
    return v


def _b64(s: str) -> bytes:
    import base64

    return base64.b64decode(s)


def seq_gaps(seqs: Sequence[int]) -> int:
    """Missing sequence numbers in an increasing series."""
    return sum(max(0, b - a - 1) for a, b in itertools.pairwise(seqs))


def judge(case: LoopCase, cfg: RigConfig, v: LogView) -> CaseResult:
    period = _period(cfg)
    limit = case.limit_s(cfg)
    t_f = T_FAULT_S
    evs = [e for e in v.events if float(e["t_s"]) >= t_f - 1e-9]
    stops = [
        e
        for e in evs
        if e["kind"] == "transition" and e["mode"] in ("FAILSAFE", "ESTOP", "failsafe", "estop")
    ]
    degr = [e for e in evs if e["kind"] == case.event_kind]
    recov = [
        e
        for e in evs
        if (e["kind"] == "recovered" and case.event_kind == "degraded")
        or (e["kind"] == "device" and e["reason"].endswith(" back"))
    ]
    # The commands of the run proper (the end of the run disarms and sends zeros).
    v_cmds = [(t, c) for t, c in v.commands if t < case.duration_s - 0.5 * period]
    before = [c for t, c in v_cmds if t < t_f]
    spinning_before = bool(before) and any(x > 0 for x in before[-1])
    gaps = seq_gaps(v.state_seqs)
    reads = not v.error and v.complete and gaps == 0
    fault_end = t_f + min(d for *_, d in case.faults)
    detect_ms: float | None = None
    safe_ms: float | None = None
    event = ""
    detail: list[str] = []
    if v.error:
        detail.append(f"log: {v.error}")
    if gaps:
        detail.append(f"{gaps} tick sequence gaps")
    if not spinning_before:
        detail.append("motors were not running before the fault")
    passed = spinning_before and reads
    if case.expected == "stopped":
        if not stops:
            observed = "not stopped"
            passed = False
        else:
            ev = stops[0]
            t_ev = float(ev["t_s"])
            event = ev["reason"]
            detect_ms = (t_ev - t_f) * 1e3
            zero = [t for t, c in v.commands if t >= t_ev - 1e-9 and not any(c)]
            later = [t for t, c in v.commands if zero and t > zero[0] and any(c)]
            if zero:
                safe_ms = (zero[0] - t_ev) * 1e3
            observed = "stopped" if zero and not later else "stop not on the wire"
            ok_detect = detect_ms <= (limit + period) * 1e3 + 1e-6
            ok_safe = safe_ms is not None and safe_ms <= 2 * period * 1e3 + 1e-6
            passed = passed and bool(zero) and not later and ok_detect and ok_safe
            if zero and later:
                detail.append(f"non-zero command {later[0]:.4f} s after the stop")
            detail.append(
                f"detected {detect_ms:.2f} ms after the fault (limit {limit * 1e3:.2f} ms"
                f" + 1 period); zero RawCommand {safe_ms if safe_ms is not None else math.nan:.2f}"
                f" ms after the event (limit {2 * period * 1e3:.2f} ms)"
            )
    elif case.expected == "degraded":
        running_after = [c for t, c in v_cmds if t > t_f + limit + period]
        keeps = bool(running_after) and all(any(c) for c in running_after)
        if stops:
            observed = "stopped"
            event = stops[0]["reason"]
            passed = False
        elif not degr:
            observed = "no degradation logged"
            passed = False
        else:
            ev = degr[0]
            t_ev = float(ev["t_s"])
            event = ev["reason"]
            detect_ms = (t_ev - t_f) * 1e3
            back = [e for e in recov if float(e["t_s"]) >= fault_end - 1e-9]
            observed = "degraded, motors running" if keeps else "degraded, motors stopped"
            if back:
                observed += f"; recovered {(float(back[0]['t_s']) - fault_end) * 1e3:.1f} ms"
                observed += " after the fault ended"
            ok_detect = detect_ms <= (limit + period) * 1e3 + 1e-6
            passed = passed and keeps and ok_detect and (bool(back) or math.isinf(fault_end))
            detail.append(
                f"event {detect_ms:.2f} ms after the fault (limit {limit * 1e3:.0f} ms)"
                f"; {len(running_after)} non-zero commands after it"
            )
    else:  # continues
        running_after = [c for t, c in v_cmds if t > t_f]
        keeps = bool(running_after) and all(any(c) for c in running_after)
        lost = _imu_lost(v.imu_times, period, t_f, fault_end)
        if stops:
            observed = "stopped"
            event = stops[0]["reason"]
            passed = False
        elif degr:
            observed = "degraded"
            event = degr[0]["reason"]
            passed = False
        else:
            observed = "continues"
            passed = passed and keeps
        detail.append(f"{lost} IMU samples lost during the fault")
    if any(dev == "imu" for dev, *_ in case.faults) and math.isfinite(fault_end):
        back_imu = [t for t in v.imu_times if t >= fault_end]
        detail.append(
            f"IMU samples again {(back_imu[0] - fault_end) * 1e3:.1f} ms after the fault ended"
            if back_imu
            else "no IMU sample after the fault ended"
        )
    if case.note:
        detail.append(case.note)
    return CaseResult(
        case=case.name,
        injection=case.injection(),
        expected=case.expected,
        observed=observed,
        passed=passed,
        detect_ms=detect_ms,
        safe_ms=safe_ms,
        event=event,
        log_reads=reads,
        detail="; ".join(detail),
    )


def _imu_lost(times: Sequence[float], period: float, t0: float, t1: float) -> int:
    inside = [t for t in times if t0 <= t <= t1]
    expected = round((t1 - t0) / period)
    return max(0, expected - len(inside))


def run_loop_case(case: LoopCase, base: RigConfig, workdir: Path) -> CaseResult:
    """Run one in-loop case in lockstep and judge it from its log."""
    from rig.dryrun import run_lockstep

    cfg = case.config(base) if case.config is not None else base
    faults = tuple(
        FaultStep(t_s=T_FAULT_S, device=d, kind=k, value=v, duration_s=dur)
        for d, k, v, dur in case.faults
    )
    scenario = Scenario(
        config=cfg,
        duration_s=case.duration_s,
        setpoints=(),
        faults=faults,
        source=f"campaign: {case.name}",
    )
    slug = "".join(ch if ch.isalnum() else "-" for ch in case.name.lower()).strip("-")[:48]
    log = workdir / f"{slug}.mcap"
    try:
        asyncio.run(run_lockstep(cfg, case.duration_s, log, scenario=scenario))
    except Exception as err:
        return CaseResult(
            case.name,
            case.injection(),
            case.expected,
            f"the run failed: {type(err).__name__}",
            False,
            None,
            None,
            "",
            False,
            str(err).splitlines()[0] if str(err) else type(err).__name__,
        )
    return judge(case, cfg, read_log(log))


def loop_cases(base: RigConfig, workdir: Path, *, only: str | None = None) -> list[CaseResult]:
    out = []
    for case in LOOP_CASES:
        if only is None or only.lower() in case.name.lower():
            out.append(run_loop_case(case, base, workdir))
    return out


# --- the table ---------------------------------------------------------------------------------


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _scheduling_note(results: Sequence[CaseResult], base: RigConfig | None) -> str:
    if all(r.case in {c.name for c in LOOP_CASES} for r in results):
        return "Every case ran in lockstep (simulated time): scheduling does not matter."
    from rig.campaign_proc import campaign_priority

    p = campaign_priority(base or RigConfig())
    how = f"SCHED_FIFO priority {p}" if p else "ordinary scheduling (SCHED_FIFO not permitted)"
    return (
        f"The real-time rigs of the process cases (and their twins) ran with {how}"
        f" (`loop.realtime_priority = {p}`), as on the stand's computer (docs/operating.md)."
    )


def render_table(
    results: Sequence[CaseResult], *, command: str, wall_s: float, base: RigConfig | None = None
) -> str:
    from rig.dryrun import _git_revision

    n_ok = sum(r.passed for r in results)
    lines = [
        "# Fault campaign",
        "",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
        f" (git {_git_revision()}, Python {platform.python_version()}, {platform.machine()}),"
        f" in {wall_s:.0f} s. **{n_ok} of {len(results)} cases pass.**",
        "",
        "How each verdict is reached is in `rig/campaign.py` (in-loop cases, lockstep with the"
        " wire-level twins) and `rig/campaign_proc.py` (whole processes: signals, the recorder,"
        " the disk, Zenoh peers). detect = fault to the supervisor's event; safe = event to the"
        " first all-zero `esc.RawCommand` on the CAN bus; where the log cannot hold that (the"
        " recorder killed, the disk full) safe is to the rig process ending, motors stopped on"
        " the way out. Times in ms.",
        "",
        _scheduling_note(results, base),
        "",
        "| case | injection | expected | observed | pass | detect | safe | event in the log"
        " | log reads | detail |",
        "| --- | --- | --- | --- | --- | ---: | ---: | --- | --- | --- |",
    ]
    for r in results:
        cells = [
            r.case,
            r.injection,
            r.expected,
            r.observed,
            "yes" if r.passed else "**NO**",
            _ms(r.detect_ms),
            _ms(r.safe_ms),
            r.event or "-",
            "yes" if r.log_reads else "**no**",
            r.detail or "-",
        ]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def run_campaign(
    base: RigConfig,
    *,
    only: str | None = None,
    keep: Path | None = None,
    process: bool = True,
    progress: Callable[[CaseResult], None] | None = None,
) -> list[CaseResult]:
    """Every case (in-loop, then process-level); logs go to ``keep`` or a temporary folder."""
    with tempfile.TemporaryDirectory(prefix="flowrig-campaign-") as tmp:
        work = keep if keep is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        results: list[CaseResult] = []
        for case in LOOP_CASES:
            if only is None or only.lower() in case.name.lower():
                r = run_loop_case(case, base, work)
                results.append(r)
                if progress is not None:
                    progress(r)
        if process:
            from rig.campaign_proc import process_cases

            for r in process_cases(base, work, only=only):
                results.append(r)
                if progress is not None:
                    progress(r)
        return results


def cmd_campaign(args: Any) -> int:
    """``rig campaign``: run the cases, print a line each, write the table; exit 1 on a failure."""
    import json
    import sys

    from rig.config import load_config

    cfg = load_config(args.config)
    keep = Path(args.keep_logs) if args.keep_logs else None
    t0 = time.perf_counter()

    def progress(r: CaseResult) -> None:
        if not getattr(args, "json", False):
            mark = "ok  " if r.passed else "FAIL"
            print(
                f"{mark} {r.case}: {r.observed} (detect {_ms(r.detect_ms)} ms,"
                f" safe {_ms(r.safe_ms)} ms)",
                file=sys.stderr,
                flush=True,
            )

    results = run_campaign(
        cfg, only=args.only, keep=keep, process=not args.no_process, progress=progress
    )
    wall = time.perf_counter() - t0
    command = "rig campaign" + (f" --only {args.only!r}" if args.only else "")
    table = render_table(results, command=command, wall_s=wall, base=cfg)
    if args.out == "-":
        print(table)
    else:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(table)
        print(f"{sum(r.passed for r in results)}/{len(results)} cases pass; table: {out}")
    if getattr(args, "json", False):
        print(json.dumps([r.as_dict() for r in results]))
    return 0 if results and all(r.passed for r in results) else 1
