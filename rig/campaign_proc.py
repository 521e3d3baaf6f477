"""The process-level cases of the fault campaign (``rig campaign``, issue #10).

Each case runs real ``rig`` processes (``python -m rig ...``) and injects its fault from
outside, as an operator, the kernel or a misbehaving peer would: signals to the rig, SIGKILL of
its recorder (the I/O process), a file size limit on the recorder as a full disk, a Zenoh peer
killed in the middle of its commands, malformed commands and a flood. What happened is then
read back from the rig's log, its exit status and stderr, and its bus:

* the zero command on the wire: the log's ``raw_can`` channel holds every CAN frame the rig
  sent; an ``esc.RawCommand`` (DroneCAN 1030, one frame for the 4 ESCs) of zeros is a stop;
* times: real-time logs carry epoch nanoseconds (``log_time_ns``), which are compared with
  :func:`time.time_ns` when the fault is injected; the loop's ``t_s`` maps to the same clock
  through any state message (``log_time_ns - t_s``);
* the log reads: :func:`rig.logtools.log_info` and :func:`rig.logio.iter_messages`, after
  ``rig log recover`` where the recorder died.

Every rig runs on a plain loopback bus on a free port (multicast scouting off), with the raw
channels recorded, whatever ``base_cfg`` says about the bus; real-time dry runs need the wire
drivers, so other device drivers are replaced by the shipped twins' defaults; the IMU timeout
and the overrun limit are at least :data:`CAMPAIGN_IMU_TIMEOUT_S` and
:data:`CAMPAIGN_MAX_OVERRUNS`. A run that does not get to its fault (a loaded
machine fails a preflight or starves the IMU) is tried again, up to :data:`ATTEMPTS` times.

:func:`process_cases` returns one :class:`~rig.campaign_types.CaseResult` per case. Keys for
``only``: ``sigint``, ``sigterm``, ``recorder-kill``, ``recorder-kill-lockstep``, ``disk-full``,
``peer-vanishes``, ``malformed``, ``wrong-mode``, ``flood`` (the last four share one real-time
dry run; ``bus`` selects them), or a part of a key (``recorder`` selects both recorder cases).
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from drivers.dronecan.codec import RawCommand, decode_payload
from rig.bus import BusConfig, RigClient
from rig.campaign_types import CaseResult
from rig.config import DevicesConfig, RigConfig, to_dict
from rig.logio import LoggedMessage, iter_messages
from rig.logtools import log_info

IMU_PERIODS_TO_STOP = 2
"""A stop is due within this many IMU periods of the fault (or of its detection)."""
START_TIMEOUT_S = 45.0
"""A rig process has this long to come up on the bus and reach ACTIVE (loaded CI machines)."""
EXIT_TIMEOUT_S = 30.0
RUN_S = 60.0
"""``--duration`` of the real-time runs: longer than any case; each case ends its run."""
ACTIVE_BEFORE_FAULT_S = 1.0
"""Time ACTIVE before the fault, so that the controller is commanding thrust."""
SHARED_WARMUP_S = 3.0
"""Warm-up of the shared bus session: DISARMED long enough for the wrong-mode commands."""
CAMPAIGN_IMU_TIMEOUT_S = 0.1
CAMPAIGN_MAX_OVERRUNS = 80
"""IMU timeout and overruns in a row of the campaign's real-time runs (at least). The twin is a
Python process on the same cores as the rig: on a loaded machine its frames come late and ticks
overrun, and the usual 20 ms and 5 overruns end a run before its fault more often than not.
These cases are not about those watchdogs (the lockstep cases are), every stop they measure
comes from their own fault, and the peer case measures missed samples and overruns itself."""

KEYS = (
    "sigint",
    "sigterm",
    "recorder-kill",
    "recorder-kill-lockstep",
    "disk-full",
    "peer-vanishes",
    "malformed",
    "wrong-mode",
    "flood",
)
_SHARED = ("peer-vanishes", "malformed", "wrong-mode", "flood")


# --- configuration ----------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are TOML basic-string escapes
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        items = [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None]
        return "{" + ", ".join(items) + "}"
    raise TypeError(f"no TOML for {type(v).__name__}")


def to_toml(data: dict[str, Any]) -> str:
    """A TOML document of plain data (``rig.config.to_dict``): tables for dicts, inline tables
    in arrays, ``None`` left out (the key's default)."""
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        plain = {k: v for k, v in d.items() if k not in subs and v is not None}
        if prefix and (plain or not subs):
            lines.append(f"\n[{prefix}]")
        for k, v in plain.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs.items():
            table(f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k), v)

    table("", data)
    return "\n".join(lines).lstrip("\n") + "\n"


CAMPAIGN_RT_PRIORITY = 50
"""``loop.realtime_priority`` of the campaign's real-time rigs where the system permits it (as
on the stand's computer, docs/operating.md); else what the base configuration says."""


def campaign_priority(base: RigConfig) -> int:
    """The SCHED_FIFO priority the campaign's rigs run at: the base configuration's, else
    :data:`CAMPAIGN_RT_PRIORITY` when this user may use it (root or an rtprio limit)."""
    if base.loop.realtime_priority:
        return base.loop.realtime_priority
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    allowed = os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= CAMPAIGN_RT_PRIORITY
    return CAMPAIGN_RT_PRIORITY if allowed and hasattr(os, "SCHED_FIFO") else 0


def campaign_config(base: RigConfig, port: int, **sim: Any) -> RigConfig:
    """``base`` on a plain loopback bus at ``port``, raw channels on, wire drivers, at the
    campaign's real-time priority (:func:`campaign_priority`)."""
    bus = BusConfig(
        listen=(f"tcp/127.0.0.1:{port}",),
        telemetry_rate_hz=base.bus.telemetry_rate_hz,
        command_rate_limit_hz=base.bus.command_rate_limit_hz,
    )
    d = base.devices
    wire = (d.imu.driver, d.probes.driver, d.escs.driver) == ("vectornav", "dronecan", "dronecan")
    sup = replace(
        base.supervisor,
        imu_timeout_s=max(base.supervisor.imu_timeout_s, CAMPAIGN_IMU_TIMEOUT_S),
        max_overruns=max(base.supervisor.max_overruns, CAMPAIGN_MAX_OVERRUNS),
    )
    return replace(
        base,
        bus=bus,
        supervisor=sup,
        log=replace(base.log, enabled=True, raw_frames=True),
        loop=replace(base.loop, realtime_priority=campaign_priority(base)),
        devices=d if wire else DevicesConfig(),
        sim=replace(base.sim, **sim) if sim else base.sim,
    )


def write_config(cfg: RigConfig, path: Path) -> Path:
    path.write_text(to_toml(to_dict(cfg)))
    return path


# --- rig processes ----------------------------------------------------------------------------


class RigProcess:
    """One ``python -m rig ARGS`` child (its own session), stdout and stderr to files."""

    def __init__(
        self, args: list[str], workdir: Path, name: str, env: dict[str, str] | None = None
    ) -> None:
        self.out_path = workdir / f"{name}.stdout"
        self.err_path = workdir / f"{name}.stderr"
        with self.out_path.open("w") as out, self.err_path.open("w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rig", *args],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=err,
                cwd=workdir,
                env={**os.environ, **(env or {})},
                start_new_session=True,
            )
        self.pid = self.proc.pid
        self.exit_ns: int | None = None
        self._children: set[int] = set()

    def children(self) -> list[tuple[int, str]]:
        """(pid, command line) of the rig's child processes."""
        out = []
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                if ppid != self.pid:
                    continue
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except (OSError, ValueError, IndexError):
                continue
            out.append((int(entry), cmd))
            self._children.add(int(entry))
        return out

    def io_pid(self) -> int | None:
        """The rig's I/O process (the recorder): its spawned multiprocessing child (not the
        twin, nor multiprocessing's resource tracker)."""
        for pid, cmd in self.children():
            if "spawn_main" in cmd and "--multiprocessing-fork" in cmd:
                return pid
        return None

    def wait(self, timeout_s: float = EXIT_TIMEOUT_S) -> int | None:
        """The exit code (negative: killed by that signal), None if it did not end in time."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None
        if self.exit_ns is None:
            self.exit_ns = time.time_ns()
        return code

    def wait_polling(self, timeout_s: float = EXIT_TIMEOUT_S) -> int | None:
        """:meth:`wait` with the exit time taken within a millisecond or two."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            code = self.proc.poll()
            if code is not None:
                self.exit_ns = time.time_ns()
                return code
            time.sleep(0.001)
        return None

    def stderr(self) -> str:
        with contextlib.suppress(OSError):
            return self.err_path.read_text()
        return ""

    def stdout(self) -> str:
        with contextlib.suppress(OSError):
            return self.out_path.read_text()
        return ""

    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr().splitlines() if ln.startswith("rig: error:")]

    def kill(self) -> None:
        """End the rig and what it started (by pid), if still there."""
        pids = [self.pid, *sorted(self._children)]
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(5.0)


def _realtime_args(cfg_path: Path, log: Path, duration_s: float = RUN_S) -> list[str]:
    return [
        "sim",
        "--realtime",
        "--duration",
        f"{duration_s:g}",
        "--config",
        str(cfg_path),
        "--log",
        str(log),
        "--json",
    ]


class StartFailed(RuntimeError):
    """The rig did not get to the state the case injects its fault in (a loaded machine can
    fail a real-time run's preflight or starve its IMU): the case is tried again."""


def _last_line(rig: RigProcess) -> str:
    lines = rig.stderr().strip().splitlines()
    return lines[-1] if lines else f"exit {rig.proc.returncode}"


def _connect(cfg: RigConfig, rig: RigProcess, deadline: float) -> RigClient:
    while True:
        if rig.proc.poll() is not None:
            raise StartFailed(f"the rig exited before the fault: {_last_line(rig)}")
        try:
            return RigClient(cfg.bus, cfg.rig.id)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _wait_mode(
    client: RigClient, rig: RigProcess, modes: tuple[str, ...], deadline: float
) -> dict[str, Any]:
    while True:
        if rig.proc.poll() is not None:
            raise StartFailed(f"the rig exited before the fault: {_last_line(rig)}")
        status = client.status(timeout_s=0.5)
        if status is not None and status.get("mode") in modes:
            return status
        if status is not None and status.get("mode") in ("FAILSAFE", "ESTOP"):
            ev = status.get("last_event") or {}
            raise StartFailed(f"the rig stopped before the fault: {ev.get('reason')}")
        if time.monotonic() > deadline:
            raise StartFailed(f"the rig did not reach {'/'.join(modes)}: status {status}")
        time.sleep(0.05)


def _active_for(client: RigClient, rig: RigProcess, seconds: float) -> dict[str, Any]:
    """ACTIVE now and still after ``seconds`` (else :class:`StartFailed`)."""
    _wait_mode(client, rig, ("ACTIVE",), time.monotonic() + START_TIMEOUT_S)
    time.sleep(seconds)
    return _wait_mode(client, rig, ("ACTIVE",), time.monotonic() + 1.0)


@contextlib.contextmanager
def _realtime_rig(
    cfg: RigConfig, workdir: Path, name: str, env: dict[str, str] | None = None
) -> Iterator[tuple[RigProcess, RigClient, Path]]:
    """A real-time dry run of ``cfg`` and a client of it; the rig is killed on the way out
    if it is still running."""
    cfg_path = write_config(cfg, workdir / f"{name}.toml")
    log = workdir / f"{name}.mcap"
    rig = RigProcess(_realtime_args(cfg_path, log), workdir, name, env)
    client: RigClient | None = None
    try:
        client = _connect(cfg, rig, time.monotonic() + START_TIMEOUT_S)
        yield rig, client, log
    finally:
        if client is not None:
            client.close()
        if rig.proc.poll() is None:
            rig.kill()


# --- reading the log --------------------------------------------------------------------------

_RAW_COMMAND_ID = RawCommand.DATA_TYPE_ID


@dataclass
class LogView:
    """What the cases read from one log."""

    path: Path
    reads: bool = False
    complete: bool = False
    error: str = ""
    messages: int = 0
    """Messages in the log (every channel)."""
    t0_epoch_ns: int | None = None
    """Epoch ns of the loop's t_s = 0 (from a state message)."""
    events: list[LoggedMessage] = field(default_factory=list)
    commands: list[tuple[int, tuple[int, ...]]] = field(default_factory=list)
    """(log time ns, RawCommand values) of every RawCommand the rig sent."""
    states: list[LoggedMessage] = field(default_factory=list)
    controls: list[LoggedMessage] = field(default_factory=list)
    loop: list[LoggedMessage] = field(default_factory=list)
    last_ns: int | None = None

    def epoch_ns(self, t_s: float) -> int | None:
        return None if self.t0_epoch_ns is None else self.t0_epoch_ns + round(t_s * 1e9)


def read_log(path: Path, *, keep: tuple[str, ...] = ()) -> LogView:
    """Events, sent RawCommands and (``keep``) other channels of a log, and whether it reads."""
    view = LogView(path)
    try:
        info = log_info(path)
        view.complete = bool(info["complete"])
        topics = ["events", "raw_can", "state", *keep]
        view.messages = int(info["messages"])
        for m in iter_messages(path, topics):
            view.last_ns = (
                m.log_time_ns if view.last_ns is None else max(view.last_ns, m.log_time_ns)
            )
            if m.topic == "events":
                view.events.append(m)
            elif m.topic == "raw_can":
                cmd = _raw_command(m.data)
                if cmd is not None:
                    view.commands.append((m.log_time_ns, cmd))
            elif m.topic == "state":
                if view.t0_epoch_ns is None:
                    view.t0_epoch_ns = m.log_time_ns - round(m.data["t_s"] * 1e9)
                if "state" in keep:
                    view.states.append(m)
            elif m.topic == "control":
                view.controls.append(m)
            elif m.topic == "loop":
                view.loop.append(m)
        view.reads = view.messages > 0
    except Exception as err:  # a log that does not read is a finding, not a crash
        view.error = f"{type(err).__name__}: {err}"
    return view


def _raw_command(d: dict[str, Any]) -> tuple[int, ...] | None:
    if d.get("direction") != "tx" or d.get("error_frame"):
        return None
    can_id = int(d["can_id"])
    if (can_id >> 8) & 0xFFFF != _RAW_COMMAND_ID or (can_id >> 7) & 1:
        return None
    data = base64.b64decode(d["data"])
    if not data or data[-1] & 0xC0 != 0xC0:  # a single-frame transfer: start and end
        return None
    try:
        msg = decode_payload(_RAW_COMMAND_ID, data[:-1])
    except (ValueError, KeyError):
        return None
    return msg.cmd if isinstance(msg, RawCommand) else None


def _stop_on_wire(
    view: LogView, t_fault_ns: int
) -> tuple[float | None, bool, int, tuple[int, ...] | None]:
    """(ms from the fault to the first zero RawCommand after the last non-zero one, whether
    the last one is zero, how many non-zero ones went out in the 200 ms before the fault, the
    last one)."""
    cmds = view.commands
    if not cmds:
        return None, False, 0, None
    last_nonzero = max((i for i, (_, c) in enumerate(cmds) if any(c)), default=-1)
    running = sum(1 for t, c in cmds if any(c) and t_fault_ns - 200_000_000 <= t < t_fault_ns)
    last = cmds[-1][1]
    if last_nonzero == len(cmds) - 1:
        return None, False, running, last
    t_zero = cmds[last_nonzero + 1][0]
    return (t_zero - t_fault_ns) * 1e-6, not any(last), running, last


def _event(view: LogView, pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any] | None:
    for m in view.events:
        if pred(m.data):
            return m.data
    return None


def _ms(a_ns: int | None, b_ns: int | None) -> float | None:
    return None if a_ns is None or b_ns is None else (b_ns - a_ns) * 1e-6


def _fmt(x: float | None, unit: str = "ms") -> str:
    return "n/a" if x is None else f"{x:.1f} {unit}"


def _recover(path: Path, workdir: Path) -> tuple[Path | None, str]:
    """``rig log recover`` on ``path`` (the command an operator runs): the copy, or None."""
    out = path.with_name(path.stem + ".recovered.mcap")
    p = subprocess.run(
        [sys.executable, "-m", "rig", "log", "recover", str(path), "-o", str(out), "--force"],
        capture_output=True,
        text=True,
        cwd=workdir,
        timeout=120,
    )
    if p.returncode != 0 or not out.is_file():
        return None, (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
    return out, p.stdout.strip()


# --- cases 1 and 2: signals to the rig -------------------------------------------------------


def case_signal(cfg: RigConfig, workdir: Path, sig: signal.Signals) -> CaseResult:
    """SIGINT / SIGTERM to the rig while ACTIVE: e-stop, zero on the wire, clean exit, a
    complete log."""
    name = sig.name
    period_ms = 1e3 / cfg.loop.rate_hz
    with _realtime_rig(cfg, workdir, name.lower()) as (rig, client, log):
        status = _active_for(client, rig, ACTIVE_BEFORE_FAULT_S)
        client.close()
        t_sig = time.time_ns()
        os.kill(rig.pid, sig)
        code = rig.wait_polling()
    mode_before = status.get("mode")
    view = read_log(log)
    ev = _event(view, lambda e: e["kind"] == "transition" and f"{name} received" in e["reason"])
    detect = _ms(t_sig, view.epoch_ns(ev["t_s"])) if ev else None
    safe, last_zero, running, last = _stop_on_wire(view, t_sig)
    exit_ms = _ms(t_sig, rig.exit_ns)
    errors = rig.error_lines()
    clean = code in (0, 1) and "Traceback" not in rig.stderr() and len(errors) <= 1
    stopped = last_zero and safe is not None
    limit_ms = IMU_PERIODS_TO_STOP * period_ms
    on_time = safe is not None and safe <= limit_ms
    passed = (
        bool(mode_before == "ACTIVE" and running and stopped and ev and clean and view.reads)
        and view.complete
        and on_time
    )
    observed = (
        f"stopped ({ev['mode']})" if stopped and ev else "NOT stopped" if not stopped else "stopped"
    )
    if mode_before != "ACTIVE":
        observed += f"; the rig was {mode_before} before the signal, not ACTIVE"
    return CaseResult(
        case=f"{name} to the rig",
        injection=f"kill -{name} <rig pid> {ACTIVE_BEFORE_FAULT_S:g} s into ACTIVE (real time)",
        expected="stopped",
        observed=observed,
        passed=passed,
        detect_ms=detect,
        safe_ms=safe,
        event=f"{ev['kind']} {ev['previous']}->{ev['mode']}: {ev['reason']}" if ev else "",
        log_reads=view.reads and view.complete,
        detail=(
            f"signal -> e-stop event {_fmt(detect)}, -> first zero RawCommand {_fmt(safe)}"
            f" (limit: {IMU_PERIODS_TO_STOP} IMU periods, {limit_ms:.1f} ms),"
            f" last RawCommand {list(last) if last else None}, {running} non-zero commands in"
            f" the 200 ms before; exit {code} after {_fmt(exit_ms)}"
            f" ({errors[0] if errors else 'no error line'});"
            f" log {'complete' if view.complete else 'INCOMPLETE'}, {view.messages} messages"
            + (f"; {view.error}" if view.error else "")
        ),
    )


# --- case 3: the recorder killed -------------------------------------------------------------

_STOPPED_AT = re.compile(r"the log stopped at t = (-?[0-9.]+) s")
_FAILED_AT = re.compile(r"recorder failed at t = (-?[0-9.]+) s")


def case_recorder_kill(cfg: RigConfig, workdir: Path) -> CaseResult:
    """SIGKILL of the I/O process of a real-time run: FAILSAFE, end of the run, exit 1 with
    the reason; the log is recovered up to the kill (the open chunk is lost)."""
    with _realtime_rig(cfg, workdir, "recorder-kill") as (rig, client, log):
        mode_before = _active_for(client, rig, ACTIVE_BEFORE_FAULT_S).get("mode")
        client.close()  # its peer is about to vanish
        io = rig.io_pid()
        if io is None:
            raise RuntimeError("could not find the rig's I/O process")
        t_kill = time.time_ns()
        os.kill(io, signal.SIGKILL)
        code = rig.wait_polling()
    stderr = rig.stderr()
    errors = rig.error_lines()
    first = errors[0] if errors else ""
    m = _STOPPED_AT.search(first)
    recovered, note = _recover(log, workdir)
    view = read_log(recovered) if recovered is not None else LogView(log, error=note)
    t_detect = view.epoch_ns(float(m.group(1))) if m else None
    detect = _ms(t_kill, t_detect)
    exit_ms = _ms(t_kill, rig.exit_ns)
    lost_s = None if view.last_ns is None else (t_kill - view.last_ns) * 1e-9
    clean = code == 1 and "Traceback" not in stderr and len(errors) == 1
    passed = bool(
        mode_before == "ACTIVE"
        and clean
        and m
        and "recorder" in first
        and "FAILSAFE" in first
        and view.reads
    )
    return CaseResult(
        case="SIGKILL of the recorder (I/O process)",
        injection=f"kill -KILL <I/O process pid> {ACTIVE_BEFORE_FAULT_S:g} s into ACTIVE",
        expected="stopped",
        observed=("stopped (FAILSAFE), run ended" if passed else "not as expected")
        + f"; exit {code}",
        passed=passed,
        detect_ms=detect,
        safe_ms=exit_ms,
        event=first.removeprefix("rig: error: "),
        log_reads=view.reads,
        detail=(
            f"kill -> broken pipe noticed, FAILSAFE {_fmt(detect)}; -> rig process ended"
            f" (motors stopped on the way out) {_fmt(exit_ms)}; the event cannot be in the log"
            f" (its recorder is dead): it is the rig's error line;"
            f" recovered {view.messages} messages, last {_fmt(lost_s, 's')} before the kill"
            f" (the open chunk is lost)" + (f"; {view.error}" if view.error else "")
        ),
    )


def case_recorder_kill_lockstep(cfg: RigConfig, workdir: Path) -> CaseResult:
    """SIGKILL of the I/O process of a lockstep ``rig sim``: the run fails at once with the
    reason (a lockstep run never drops data: it stops), the log is recovered."""
    cfg_path = write_config(cfg, workdir / "lockstep-kill.toml")
    log = workdir / "lockstep-kill.mcap"
    rig = RigProcess(
        ["sim", "--duration", "60", "--config", str(cfg_path), "--log", str(log), "--json"],
        workdir,
        "lockstep-kill",
    )
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        io = None
        # Wait for the run proper: a few chunks in the file.
        while time.monotonic() < deadline and rig.proc.poll() is None:
            if io is None:
                io = rig.io_pid()
            if io is not None and log.is_file() and log.stat().st_size > 2_000_000:
                break
            time.sleep(0.05)
        if io is None or rig.proc.poll() is not None:
            raise RuntimeError(f"the lockstep run did not start: {rig.stderr()}")
        t_kill = time.time_ns()
        os.kill(io, signal.SIGKILL)
        code = rig.wait_polling()
    finally:
        if rig.proc.poll() is None:
            rig.kill()
    stderr = rig.stderr()
    errors = rig.error_lines()
    first = errors[0] if errors else ""
    recovered, note = _recover(log, workdir)
    view = read_log(recovered) if recovered is not None else LogView(log, error=note)
    sim_s = None
    if view.t0_epoch_ns is not None and view.last_ns is not None:
        sim_s = (view.last_ns - view.t0_epoch_ns) * 1e-9  # lockstep: log time is sim time
    exit_ms = _ms(t_kill, rig.exit_ns)
    passed = bool(code == 1 and "Traceback" not in stderr and "recorder" in first and view.reads)
    return CaseResult(
        case="SIGKILL of the recorder, lockstep rig sim",
        injection="kill -KILL <I/O process pid> during a lockstep run",
        expected="stopped",
        observed=("stopped: the run failed at once" if passed else "not as expected")
        + f"; exit {code}",
        passed=passed,
        detect_ms=None,
        safe_ms=exit_ms,
        event=first.removeprefix("rig: error: "),
        log_reads=view.reads,
        detail=(
            f"kill -> rig process ended {_fmt(exit_ms)} (lockstep never drops data, so it"
            f" stops); recovered {view.messages} messages up to sim t = {_fmt(sim_s, 's')};"
            " no event in the log (its recorder is dead): the rig's error line"
            + (f"; {view.error}" if view.error else "")
        ),
    )


# --- case 4: a full disk ---------------------------------------------------------------------


def case_disk_full(cfg: RigConfig, workdir: Path) -> CaseResult:
    """The log's file system fills up during a real-time run (RLIMIT_FSIZE on the I/O process
    at the size the log has then, so its next write fails with EFBIG like ENOSPC)."""
    events: list[dict[str, Any]] = []
    with _realtime_rig(cfg, workdir, "disk-full") as (rig, client, log):
        client.subscribe(["events"], lambda _t, d: events.append(d))
        mode_before = _active_for(client, rig, ACTIVE_BEFORE_FAULT_S).get("mode")
        io = rig.io_pid()
        if io is None:
            raise RuntimeError("could not find the rig's I/O process")
        size = log.stat().st_size
        _soft, hard = resource.prlimit(io, resource.RLIMIT_FSIZE)
        t_full = time.time_ns()
        resource.prlimit(io, resource.RLIMIT_FSIZE, (size, hard))
        code = rig.wait_polling()
        time.sleep(0.2)  # the last events on the bus
    stderr = rig.stderr()
    errors = rig.error_lines()
    first = errors[0] if errors else ""
    direct = read_log(log)
    recovered, note = _recover(log, workdir)
    view = read_log(recovered) if recovered is not None else LogView(log, error=note)
    fs = next(
        (e for e in events if e.get("mode") == "FAILSAFE" and e.get("kind") == "transition"),
        None,
    )
    t_fail = t_event = None
    if fs is not None:
        m = _FAILED_AT.search(fs["reason"])
        t_fail = direct.epoch_ns(float(m.group(1))) if m else None
        t_event = direct.epoch_ns(fs["t_s"])
    detect = _ms(t_fail, t_event)
    safe = _ms(t_fail, rig.exit_ns)
    lost_s = None if direct.last_ns is None or t_fail is None else (t_fail - direct.last_ns) * 1e-9
    one_line = len(errors) == 1 and "Traceback" not in stderr
    names_disk = fs is not None and "disk" in fs["reason"] and "disk" in first
    passed = (
        bool(
            mode_before == "ACTIVE"
            and fs
            and names_disk
            and code == 1
            and one_line
            and direct.reads
        )
        and view.reads
    )
    return CaseResult(
        case="Log disk full",
        injection=(
            "prlimit RLIMIT_FSIZE = the log's size on the I/O process while ACTIVE"
            " (its next write fails, EFBIG as ENOSPC)"
        ),
        expected="stopped",
        observed=(f"stopped ({fs['mode']}), run ended" if fs else "no FAILSAFE seen")
        + f"; exit {code}",
        passed=passed,
        detect_ms=detect,
        safe_ms=safe,
        event=f"{fs['kind']} {fs['previous']}->{fs['mode']}: {fs['reason']}" if fs else "",
        log_reads=direct.reads and view.reads,
        detail=(
            f"limit set {_fmt(_ms(t_full, t_fail))} before the failing write; write error ->"
            f" FAILSAFE {_fmt(detect)}, -> rig process ended {_fmt(safe)}; the event went out"
            f" on the bus (the log cannot hold it); error line: {first or '-'};"
            f" the partial log reads directly ({direct.messages} messages, ends"
            f" {_fmt(lost_s, 's')} before the failure), recovered copy {view.messages} messages"
            + (f"; {view.error or direct.error}" if view.error or direct.error else "")
        ),
    )


# --- cases 5 and 6: the bus, in one shared run -----------------------------------------------

_VANISHING_CLIENT = r"""
import sys, threading, time
from rig.bus import BusConfig, RigClient
endpoint, rig_id = sys.argv[1], sys.argv[2]
client = RigClient(BusConfig(listen=(endpoint,)), rig_id)
session = client.session
print("connected", client.status(timeout_s=2.0) is not None, flush=True)
key = f"rig/{rig_id}/cmd/flow_sensing"
def waiting():  # a command whose reply it waits for
    while True:
        client.command("flow_sensing", {"enabled": True}, timeout_s=5.0)
threading.Thread(target=waiting, daemon=True).start()
handlers = []
for i in range(1000):  # queries whose replies it never reads
    handlers.append(session.get(key, payload=b'{"enabled": true}', timeout=5.0))
    handlers.append(session.get(f"rig/{rig_id}/status", timeout=5.0))
    if i == 2:
        print("sending", flush=True)
    time.sleep(0.1)
"""


@dataclass
class _Sent:
    name: str
    payload: bytes
    want: str
    """The reason must contain this."""
    key: str | None = None
    t_ns: int = 0
    latency_ms: float | None = None
    reply: dict[str, Any] | None = None


def _query(client: RigClient, item: _Sent, timeout_s: float = 3.0) -> _Sent:
    import zenoh

    key = item.key or f"rig/{client.rig_id}/cmd/{item.name}"
    item.t_ns = time.time_ns()
    t0 = time.monotonic()
    for rep in client.session.get(
        key, payload=item.payload, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=timeout_s
    ):
        if rep.ok is not None:
            item.latency_ms = (time.monotonic() - t0) * 1e3
            with contextlib.suppress(ValueError):
                item.reply = json.loads(rep.ok.payload.to_bytes())
            break
    return item


def _malformed() -> list[_Sent]:
    big = json.dumps({"roll_deg": 0.0, "pad": "x" * 5000}).encode()
    return [
        _Sent("nudge", b'{"roll_deg": 1.0', "not valid JSON"),
        _Sent("nudge", b"[1, 2]", "must be a JSON object"),
        _Sent("launch", b"{}", "unknown command"),
        _Sent("gains", b'{"k_R": "high"}', "Expected `float | null`"),
        _Sent("nudge", b'{"roll_deg": "5"}', "Expected `float`"),
        _Sent("setpoint", b'{"axis_angle_deg": [0, 0, 1]}', "setpoint"),
        _Sent("setpoint", b"", "axis_angle_deg"),
        _Sent("nudge", b'{"rol_deg": 1}', "unknown field"),
        _Sent("nudge", b'{"roll_deg": NaN}', "not valid JSON"),
        _Sent("gains", b'{"k_Omega": -Infinity}', "not valid JSON"),
        _Sent("nudge", b'{"roll_deg": 1e999}', "not valid JSON"),
        _Sent("nudge", b'{"roll_deg": 30}', "within"),
        _Sent("gains", b'{"k_R": 0}', "must be in"),
        _Sent("saturation", b'{"mode": "none"}', "ideal simulated actuators"),
        _Sent("saturation", b'{"mode": "bang-bang"}', "must be none, clip or prioritized"),
        _Sent("nudge", big, f"payload of {len(big)} bytes exceeds"),
        _Sent("nudge", b"{}", "literal key", key="rig/{id}/cmd/*"),
    ]


def _match_events(
    sent: list[_Sent], view: LogView, t0_ns: int, t1_ns: int
) -> tuple[int, list[str]]:
    """How many of the refusals in ``sent`` have their ``rejected`` event in the log, and the
    events' reasons (in the order sent)."""
    pool = Counter(
        m.data["reason"].split(" (and ", 1)[0]
        for m in view.events
        if m.data["kind"] == "rejected" and t0_ns <= m.log_time_ns <= t1_ns
    )
    found: list[str] = []
    for s in sent:
        reason = (s.reply or {}).get("reason", "")
        for cand in (reason, f"refused by the bus: {reason}"):
            if reason and pool[cand] > 0:
                pool[cand] -= 1
                found.append(cand)
                break
    return len(found), found


def _window(ms: list[LoggedMessage], t0: int, t1: int) -> list[LoggedMessage]:
    return [m for m in ms if t0 <= m.log_time_ns <= t1]


def _loop_delta(view: LogView, t0: int, t1: int) -> dict[str, float]:
    w = _window(view.loop, t0, t1)
    if len(w) < 2:
        return {"missed_imu": math.nan, "overruns": math.nan, "latency_max_us": math.nan}
    a, b = w[0].data, w[-1].data
    return {
        "missed_imu": b["missed_imu"] - a["missed_imu"],
        "overruns": b["overruns"] - a["overruns"],
        "latency_max_us": max(m.data["latency_max_us"] for m in w),
    }


def bus_cases(cfg: RigConfig, workdir: Path, keys: tuple[str, ...]) -> list[CaseResult]:
    """Cases 5 and 6 in one real-time dry run (see :data:`_SHARED`)."""
    shared_cfg = replace(cfg, sim=replace(cfg.sim, warmup_s=max(cfg.sim.warmup_s, SHARED_WARMUP_S)))
    endpoint = shared_cfg.bus.listen[0]
    rid = shared_cfg.rig.id
    wrong: list[_Sent] = []
    bad: list[_Sent] = []
    flood: list[_Sent] = []
    vanish: dict[str, Any] = {}
    status_before: dict[str, Any] = {}
    status_after: dict[str, Any] = {}
    marks: dict[str, int] = {}
    with _realtime_rig(shared_cfg, workdir, "bus") as (rig, client, log):
        deadline = time.monotonic() + START_TIMEOUT_S
        st = _wait_mode(client, rig, ("DISARMED", "ACTIVE"), deadline)
        if "wrong-mode" in keys and st.get("mode") == "DISARMED":
            # Still in the warm-up: arming needs its confirmation; activate needs ARMED.
            wrong.append(_query(client, _Sent("arm", b"{}", "needs explicit confirmation")))
            wrong.append(_query(client, _Sent("activate", b"{}", "only from ARMED")))
        # Settled, and a baseline of loop statistics.
        status_before = _active_for(client, rig, 1.5)
        if "peer-vanishes" in keys:
            _active_for(client, rig, 0.0)  # still: else the run is tried again
            vanish = _peer_vanishes(client, endpoint, rid, workdir)
        if "wrong-mode" in keys or "malformed" in keys:
            time.sleep(1.1)  # the command rate limit's bucket refills
            if "peer-vanishes" not in keys:
                _active_for(client, rig, 0.0)
            marks["bad0"] = time.time_ns()
        if "wrong-mode" in keys:
            for s in (
                _Sent("arm", b'{"confirm": true}', "only from DISARMED"),
                _Sent("activate", b"{}", "only from ARMED"),
                _Sent("reset", b"{}", "nothing to reset"),
            ):
                wrong.append(_query(client, s))
        if "malformed" in keys:
            for s in _malformed():
                if s.key is not None:
                    s.key = s.key.format(id=rid)
                bad.append(_query(client, s))
        if "wrong-mode" in keys or "malformed" in keys:
            marks["bad1"] = time.time_ns()
        if "flood" in keys:
            time.sleep(1.1)
            flood = _flood(client, 3 * max(1, round(shared_cfg.bus.command_rate_limit_hz)))
        status_after = client.status(timeout_s=1.0) or {}
        time.sleep(0.3)
        client.close()
        os.kill(rig.pid, signal.SIGINT)
        code = rig.wait_polling()
    view = read_log(log, keep=("state", "control", "loop"))
    first = min(
        [vanish.get("t_kill") or math.inf, marks.get("bad0", math.inf)]
        + [s.t_ns for s in flood if s.t_ns]
    )
    stop = _first_stop(view, before_ns=first)
    if stop is not None:
        # A stop before the first fault of the ACTIVE phase went out is none of the cases'
        # doing: the warm-up's wrong-mode commands were rejected, and the rig then armed and
        # held ACTIVE for 1.5 s (its mode was last checked just before the first fault).
        raise StartFailed(f"the rig stopped before the first fault: {stop.data['reason']}")
    out: list[CaseResult] = []
    if "peer-vanishes" in keys:
        out.append(_vanish_result(vanish, view, status_before, status_after))
    if "malformed" in keys:
        out.append(_rejections_result("Malformed commands over Zenoh", bad, view, marks,
                                      status_before, status_after))  # fmt: skip
    if "wrong-mode" in keys:
        out.append(_rejections_result("Commands in the wrong mode", wrong, view, marks,
                                      status_before, status_after))  # fmt: skip
    if "flood" in keys:
        out.append(_flood_result(flood, view, shared_cfg.bus.command_rate_limit_hz))
    if code not in (0, 1) or not view.reads:
        out = [
            replace(r, passed=False, detail=r.detail + f"; rig exit {code}, log {view.error}")
            for r in out
        ]
    end = _first_stop(view)
    if end is not None:  # at or after the first fault (else StartFailed above)
        # The cases share the run: each says when it stopped.
        when = f"{(end.log_time_ns - first) * 1e-9:.1f} s after the first fault"
        note = f"; the run stopped {when}: {end.data['reason']}"
        out = [replace(r, detail=r.detail + note) for r in out]
    return out


def _first_stop(view: LogView, before_ns: float = math.inf) -> LoggedMessage | None:
    """The event of the rig's first stop (FAILSAFE or ESTOP) logged before ``before_ns``."""
    stops = [
        m
        for m in view.events
        if m.log_time_ns < before_ns
        and m.data["kind"] == "transition"
        and m.data["mode"] in ("FAILSAFE", "ESTOP")
    ]
    return min(stops, key=lambda m: m.log_time_ns) if stops else None


def _peer_vanishes(client: RigClient, endpoint: str, rid: str, workdir: Path) -> dict[str, Any]:
    err_path = workdir / "vanishing-client.stderr"
    with err_path.open("w") as err:
        peer = subprocess.Popen(
            [sys.executable, "-c", _VANISHING_CLIENT, endpoint, rid],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            cwd=workdir,
            start_new_session=True,
        )
    res: dict[str, Any] = {}
    try:
        assert peer.stdout is not None
        lines = []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            line = peer.stdout.readline()
            if not line:
                break
            lines.append(line.strip())
            if line.startswith("sending"):
                break
        res["peer_started"] = bool(lines) and lines[-1] == "sending"
        time.sleep(0.15)  # queries in flight, one command waiting for its reply
        res["t_kill"] = time.time_ns()
        os.kill(peer.pid, signal.SIGKILL)
        peer.wait(10.0)
        t0 = time.monotonic()
        res["status_after_kill"] = client.status(timeout_s=2.0) is not None
        res["status_ms"] = (time.monotonic() - t0) * 1e3
        time.sleep(1.0)
        latencies = []
        replies = []
        for _ in range(3):
            t0 = time.monotonic()
            rep = client.command("flow_sensing", {"enabled": True}, timeout_s=2.0)
            latencies.append((time.monotonic() - t0) * 1e3)
            replies.append(rep)
            time.sleep(0.2)
        res["latencies_ms"] = latencies
        res["replies"] = replies
        time.sleep(max(0.0, 2.0 - 1.0 - 0.6))
        res["t_after"] = time.time_ns()
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait(5.0)
    return res


def _vanish_result(
    res: dict[str, Any], view: LogView, before: dict[str, Any], after: dict[str, Any]
) -> CaseResult:
    t_kill = res.get("t_kill")
    if t_kill is None or view.t0_epoch_ns is None:
        return CaseResult(
            "Zenoh peer vanishes mid-command", "kill -KILL of a commanding client",
            "continues", "not run", False, None, None, "", view.reads,
            f"the case did not run: {res} {view.error}",
        )  # fmt: skip
    span = 2_000_000_000
    base = _loop_delta(view, t_kill - span, t_kill)
    post = _loop_delta(view, t_kill, t_kill + span)
    events = _window(view.events, t_kill - 100_000_000, res["t_after"])
    transitions = [m.data for m in events if m.data["kind"] == "transition"]
    replies = res.get("replies", [])
    answered = bool(replies) and all(r.accepted for r in replies)
    worst = max(res.get("latencies_ms", [math.inf]))
    # Missed IMU samples must not rise (20 ms of samples of slack: scheduling noise on a loaded
    # machine). Overruns are reported, not judged: on a shared machine their count in a 2 s
    # window moves by tens either way, and enough in a row to matter is a FAILSAFE, which the
    # mode check catches.
    slack_missed = 16
    stats_ok = post["missed_imu"] <= base["missed_imu"] + slack_missed
    mode_ok = before.get("mode") == "ACTIVE" and after.get("mode") == "ACTIVE" and not transitions
    passed = bool(res.get("peer_started")) and answered and mode_ok and stats_ok
    observed = "continues" if mode_ok and answered else "disturbed"
    if transitions:
        observed += f": {transitions[0]['mode']} ({transitions[0]['reason']})"
    return CaseResult(
        case="Zenoh peer vanishes mid-command",
        injection=(
            "a client process sending commands (one awaiting its reply, others never read)"
            " and status queries is killed with SIGKILL"
        ),
        expected="continues",
        observed=observed,
        passed=passed,
        detect_ms=None,
        safe_ms=None,
        event="",
        log_reads=view.reads,
        detail=(
            f"no event (nothing to record: mode {before.get('mode')} -> {after.get('mode')},"
            f" {len(transitions)} transitions); status answered after the kill in"
            f" {res.get('status_ms', math.nan):.0f} ms; a second client's commands"
            f" {'accepted' if answered else 'NOT answered'} in max {worst:.0f} ms;"
            f" loop 2 s before/after the kill: missed IMU {base['missed_imu']:.0f}/"
            f"{post['missed_imu']:.0f}, overruns {base['overruns']:.0f}/{post['overruns']:.0f},"
            f" max latency {base['latency_max_us']:.0f}/{post['latency_max_us']:.0f} us"
        ),
    )


def _thrust_unchanged(view: LogView, t0: int, t1: int) -> tuple[bool, float, float]:
    """Whether the setpoint held and the mode stayed ACTIVE over [t0, t1], the largest thrust
    deviation from the mean there and in the same span before (what noise looks like)."""
    span = t1 - t0
    inside = _window(view.controls, t0, t1)
    before = _window(view.controls, t0 - span, t0)
    qd = {tuple(m.data["quaternion_d_xyzw"]) for m in _window(view.states, t0, t1)}
    modes = {m.data["mode"] for m in _window(view.states, t0, t1)}

    def spread(ms: list[LoggedMessage]) -> float:
        if not ms:
            return math.nan
        vals = [m.data["thrust_cmd_N"] for m in ms]
        mean = [sum(v[i] for v in vals) / len(vals) for i in range(4)]
        return max(abs(v[i] - mean[i]) for v in vals for i in range(4))

    return modes == {"ACTIVE"} and len(qd) == 1, spread(inside), spread(before)


def _params(status: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(status.get(k) for k in ("k_R", "k_Omega", "flow_sensing", "saturation"))


def _rejections_result(
    title: str,
    sent: list[_Sent],
    view: LogView,
    marks: dict[str, int],
    before: dict[str, Any],
    after: dict[str, Any],
) -> CaseResult:
    if not sent:
        return CaseResult(
            title, "", "rejected", "not run", False, None, None, "", view.reads,
            "no command was sent (the rig was past its warm-up)",
        )  # fmt: skip
    rejected = [s for s in sent if s.reply is not None and not s.reply.get("accepted", True)]
    wrong_reason = [
        s
        for s in rejected
        if s.want not in str(s.reply.get("reason", ""))  # type: ignore[union-attr]
    ]
    t0 = min(s.t_ns for s in sent) - 50_000_000
    t1 = max(s.t_ns for s in sent) + 1_000_000_000
    logged, reasons = _match_events(sent, view, t0, t1)
    held, spread_in, spread_before = _thrust_unchanged(
        view, marks.get("bad0", t0), marks.get("bad1", t1)
    )
    params_held = _params(before) == _params(after)
    worst = max((s.latency_ms for s in sent if s.latency_ms is not None), default=None)
    passed = (
        len(rejected) == len(sent)
        and not wrong_reason
        and logged == len(sent)
        and held
        and params_held
    )
    on_bus = [r for r in reasons if r.startswith("refused by the bus")]
    in_loop = [r for r in reasons if not r.startswith("refused by the bus")]
    examples = [*in_loop[:1], *on_bus[:1]]
    bad_list = "; ".join(
        f"{s.name} {s.payload[:40]!r}: {(s.reply or {}).get('reason', 'no reply')}"
        for s in wrong_reason
    )
    return CaseResult(
        case=title,
        injection=", ".join(sorted({s.name if s.key is None else "glob key" for s in sent}))
        + " over Zenoh (raw queries)",
        expected="rejected",
        observed=f"rejected {len(rejected)}/{len(sent)}"
        + (f", {len(wrong_reason)} for another reason" if wrong_reason else ""),
        passed=passed,
        detect_ms=worst,
        safe_ms=None,
        event=" | ".join(f"rejected: {r}" for r in examples),
        log_reads=view.reads,
        detail=(
            f"sent {len(sent)}, rejected {len(rejected)} with a reason, {logged} rejected events"
            f" logged ({len(in_loop)} by the loop, {len(on_bus)} by the bus);"
            f" slowest reply {_fmt(worst)}; setpoint and mode held: {held}"
            f" (thrust spread {spread_in:.3f} N vs {spread_before:.3f} N before);"
            f" gains/flow sensing/saturation unchanged: {params_held}"
            + (f"; unexpected: {bad_list}" if bad_list else "")
        ),
    )


def _flood(client: RigClient, n: int) -> list[_Sent]:
    """``n`` commands at once (each rejected by the loop when it gets through)."""
    items = [_Sent("reset", b"{}", "") for _ in range(n)]
    threads = [threading.Thread(target=_query, args=(client, s, 5.0)) for s in items]
    for th in threads:
        th.start()
    for th in threads:
        th.join(15.0)
    return items


def _flood_result(sent: list[_Sent], view: LogView, rate_hz: float) -> CaseResult:
    if not sent:
        return CaseResult(
            "Command flood", "", "rejected", "not run", False, None, None, "", view.reads, ""
        )
    answered = [s for s in sent if s.reply is not None]
    limited = [s for s in answered if "rate limit" in s.reply.get("reason", "")]  # type: ignore[union-attr]
    through = [s for s in answered if s not in limited]
    accepted = [s for s in answered if s.reply.get("accepted")]  # type: ignore[union-attr]
    t0 = min(s.t_ns for s in sent) - 50_000_000
    t1 = max(s.t_ns for s in sent) + 1_000_000_000
    logged, _reasons = _match_events(sent, view, t0, t1)
    cap = max(1.0, rate_hz)
    # The bucket holds one second's worth and refills while the queries go out: over a spread
    # of arrival times, rate x spread more may pass (a loaded machine sends them slower).
    spread_s = (max(s.t_ns for s in sent) - min(s.t_ns for s in sent)) * 1e-9
    allowed = cap + math.ceil(rate_hz * spread_s) + 1
    passed = (
        len(answered) == len(sent)
        and not accepted
        and len(through) <= allowed
        and len(limited) >= len(sent) - allowed
        and logged == len(sent)
    )
    worst = max((s.latency_ms for s in answered if s.latency_ms is not None), default=None)
    example = next(
        (m.data for m in view.events if m.data["kind"] == "rejected" and "rate limit"
         in m.data["reason"]), None,
    )  # fmt: skip
    return CaseResult(
        case="Command flood (rate limit)",
        injection=f"{len(sent)} reset commands at once while ACTIVE (limit {rate_hz:g}/s)",
        expected="rejected",
        observed=f"rejected {len(answered) - len(accepted)}/{len(sent)}: {len(limited)} by the"
        f" rate limit, {len(through)} by the loop (nothing to reset)",
        passed=passed,
        detect_ms=worst,
        safe_ms=None,
        event=f"rejected: {example['reason']}" if example else "",
        log_reads=view.reads,
        detail=(
            f"sent {len(sent)}, answered {len(answered)}, rate-limited {len(limited)}, passed to"
            f" the loop {len(through)} (bucket of {cap:g}, at most {allowed:g} over the"
            f" {spread_s * 1e3:.0f} ms the queries took to go out), accepted {len(accepted)};"
            f" {logged} rejected events logged; slowest reply {_fmt(worst)}"
        ),
    )


# --- all of them ------------------------------------------------------------------------------


def _selected(only: str | None) -> tuple[str, ...]:
    if only is None:
        return KEYS
    want = only.strip().lower()
    if want in KEYS:
        return (want,)
    if want == "bus":
        return _SHARED
    keys = tuple(k for k in KEYS if want in k)
    if not keys:
        raise ValueError(f"unknown case {only!r}; valid: {', '.join(KEYS)} or bus")
    return keys


def process_cases(
    base_cfg: RigConfig, workdir: Path, *, only: str | None = None
) -> list[CaseResult]:
    """Run the process-level cases (``only``: one key of :data:`KEYS`, or a part of one) with
    their files (configurations, logs, outputs) in ``workdir``; one result per case."""
    keys = _selected(only)
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)

    def cfg(**sim: Any) -> RigConfig:
        return campaign_config(base_cfg, _free_port(), **sim)

    out: list[CaseResult] = []
    runs: list[tuple[str, Callable[[], list[CaseResult]]]] = [
        ("sigint", lambda: [case_signal(cfg(), workdir, signal.SIGINT)]),
        ("sigterm", lambda: [case_signal(cfg(), workdir, signal.SIGTERM)]),
        ("recorder-kill", lambda: [case_recorder_kill(cfg(), workdir)]),
        ("recorder-kill-lockstep", lambda: [case_recorder_kill_lockstep(cfg(), workdir)]),
        ("disk-full", lambda: [case_disk_full(cfg(), workdir)]),
    ]
    for key, run in runs:
        if key in keys:
            out += _guarded(key, run)
    shared = tuple(k for k in keys if k in _SHARED)
    if shared:
        out += _guarded(",".join(shared), lambda: bus_cases(cfg(), workdir, shared))
    return out


ATTEMPTS = 3
"""Tries of a case whose rig did not get to the fault (:class:`StartFailed`)."""


def _guarded(key: str, run: Callable[[], list[CaseResult]]) -> list[CaseResult]:
    """Run a case, again if its rig did not get to the fault; a case that could not be carried
    out is a failed result saying why."""
    retried: list[str] = []
    try:
        for _ in range(ATTEMPTS - 1):
            try:
                results = run()
                break
            except StartFailed as err:
                retried.append(str(err))
        else:
            results = run()
        if retried:
            note = f"; tried {len(retried) + 1} times (before: {' | '.join(retried)})"
            results = [replace(r, detail=r.detail + note) for r in results]
        return results
    except Exception as err:
        return [
            CaseResult(
                case=key, injection="", expected="", observed="error", passed=False,
                detect_ms=None, safe_ms=None, event="", log_reads=False,
                detail=f"the case could not run: {type(err).__name__}: {err}",
            )
        ]  # fmt: skip


__all__ = ["KEYS", "campaign_config", "process_cases", "to_toml"]
