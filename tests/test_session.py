"""Live paths: calibration files, and the real-time dry run across processes."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from rtconfig import patient_rig_toml, realtime_command, realtime_dry_run

from rig.calibration import load_calibration
from rig.config import load_config
from rig.logio import iter_messages, read_metadata
from rig.rt import CPU_LATENCY_DEVICE, twin_priority

REPO = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cfg(tmp: Path) -> Path:
    """The shipped rig.toml with the bus on a free loopback port (tests may run side by side),
    and SCHED_FIFO for the rig and its twin where this user may have it, as on the stand's
    computer: a loaded CI machine then cannot starve the twin past a preflight. These tests are
    not of the IMU and overrun watchdogs, which a starved machine trips on its own (a CI run
    on a slow machine stopped this file's dry run in FAILSAFE): their limits are patient."""
    from rig.campaign_proc import campaign_priority
    from rig.config import RigConfig

    p = tmp / "rig.toml"
    text = patient_rig_toml()
    assert "tcp/127.0.0.1:7447" in text and "realtime_priority = 0 " in text
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{_free_port()}")
    prio = campaign_priority(RigConfig())
    p.write_text(text.replace("realtime_priority = 0 ", f"realtime_priority = {prio} "))
    return p


def test_calibrate_probes_and_imu_write_the_calibration_file(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    for what in ("probes", "imu"):
        p = subprocess.run(
            [sys.executable, "-m", "rig", "calibrate", what, "--config", str(cfg)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert p.returncode == 0, p.stderr
    cal = load_calibration(tmp_path / "calibration.json")
    assert set(cal.probe_offsets_Pa) == {"fore", "aft", "left", "right"}
    # The twin's zero offsets are drawn with std 0.5 Pa: the measured ones are of that size.
    assert all(abs(v) < 2.5 for v in cal.probe_offsets_Pa.values())
    assert any(abs(v) > 0.01 for v in cal.probe_offsets_Pa.values())
    assert all(abs(b) < 1e-2 for b in cal.gyro_bias_rad_s)
    assert "probes" in cal.created and "imu" in cal.created


def test_calibration_refuses_a_windy_window(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    # The stand is held with the tunnel off in dry runs: make the air "move" through noisy probes.
    text = cfg.read_text().replace("noise_Pa = 0.05", "noise_Pa = 3.0")
    cfg.write_text(text)
    p = subprocess.run(
        [sys.executable, "-m", "rig", "calibrate", "probes", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert p.returncode == 1
    assert "calibration refused" in p.stderr
    assert not (tmp_path / "calibration.json").exists()


def test_realtime_dry_run_over_pty_and_slcan(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    awake = os.access(CPU_LATENCY_DEVICE, os.W_OK)  # loop.keep_cpus_awake, where permitted
    text = cfg.read_text()
    assert "keep_cpus_awake = false " in text
    cfg.write_text(
        text.replace("keep_cpus_awake = false ", f"keep_cpus_awake = {str(awake).lower()} ")
    )
    # Two more tries if a starved machine ended the run early (a fresh clone's test run here
    # once failed the preflight: the twin's IMU at 455 Hz, not 800); then the run's own error.
    p, log = realtime_dry_run(cfg.read_text(), tmp_path, 2.0, "--json", tries=3)
    events = [m.data for m in iter_messages(log, ["events"])]
    modes = [(e["previous"], e["mode"]) for e in events if e["kind"] == "transition"]
    assert ("DISARMED", "ARMED") in modes and ("ARMED", "ACTIVE") in modes, (modes, p.stderr)
    prio = load_config(str(cfg)).loop.realtime_priority
    if prio:  # the twin keeps the devices' time one priority below the loop
        assert f"rig twin: SCHED_FIFO priority {twin_priority(prio)}" in p.stderr, p.stderr
        # Both real-time processes locked their pages (loop.lock_memory, on by default).
        assert re.search(r"rig twin: \d+ MB locked in memory", p.stderr), p.stderr
        first = events[0]
        assert first["kind"] == "scheduling", first
        assert re.fullmatch(
            rf"the control loop: SCHED_FIFO priority {prio}; \d+ MB locked in memory",
            first["reason"],
        ), first
        said = [e["reason"] for e in events if e["kind"] == "scheduling"]
        assert ("idle CPUs kept awake (PM QoS 0 us)" in said) == awake, said
    states = [m.data for m in iter_messages(log, ["state"]) if m.data["mode"] == "ACTIVE"]
    imu = list(iter_messages(log, ["imu"]))
    assert len(imu) > 800  # frames from the VN-100 twin over the pty, at about 800 Hz
    import time

    assert abs(imu[0].log_time_ns - time.time_ns()) < 600e9  # live logs carry epoch time
    # ... and say how far that is from the loop's monotonic stamps (to line up other records)
    offset = int(read_metadata(log)["flowrig"]["log_time_minus_monotonic_ns"])
    assert abs(offset - (time.time_ns() - time.monotonic_ns())) < 1e9
    assert 0 < time.monotonic_ns() - (imu[0].log_time_ns - offset) < 600e9
    # The controller's commands reached the twin's ESCs over SLCAN: the stand recovered from
    # R(0) = 30 deg (the paper's initial error) while ACTIVE.
    assert states and states[0]["error_angle_deg"] > 25.0
    assert min(s["error_angle_deg"] for s in states) < 1.0
    if p.returncode == 0:
        out = json.loads(p.stdout)
        assert out["final_mode"] == "DISARMED" and out["missed_imu"] < 80
        # The summary's latency is the loop statistics' window, and says so.
        assert 0 < out["latency_window_ticks"] <= out["ticks"]
        assert 0 < out["latency_p50_us"] <= out["latency_max_us"]
        # The CAN readers read IMU frames that came in before their decoding, some of the
        # time (the probes' and ESCs' frames follow the IMU's from the same twin step).
        assert 0 < out["imu_reads_before_can"] < out["ticks"]
    else:
        # A loaded 2-core machine can starve the twin process for longer than the IMU timeout:
        # then the supervisor must have stopped the motors for exactly that reason.
        fail = [e for e in events if e["mode"] == "FAILSAFE" and e["kind"] == "transition"]
        assert fail and "IMU" in fail[0]["reason"], (p.stderr, events)
        controls = [m.data for m in iter_messages(log, ["control"])]
        assert controls[-1]["thrust_cmd_N"] == [0.0, 0.0, 0.0, 0.0]


class _EndedEarly(Exception):
    """The dry run stopped itself before the test had what it tests: a starved machine (its
    stderr says "ended early"). The test starts another run (_TRIES in all)."""


_TRIES = 3


class _LiveRig:
    """A ``rig sim --realtime`` process on its own loopback port, with a bus client, once the
    rig reports ACTIVE: what the bus and dashboard tests below drive.

    A starved machine can stop the rig before the test is done with it, rightly: a CI run
    here once had its preflight see the twin's IMU at 391 Hz, not 800, and the dry run ended
    DISARMED ("could not arm"); here, beside CPU hogs, runs went FAILSAFE after ACTIVE. That
    is the supervisor's call, tested elsewhere; these tests are of the bus. Such a run raises
    :class:`_EndedEarly` (from ``with`` if it never went ACTIVE, from :meth:`raise_if_ended`
    after), and the test starts another; any other end fails with the rig's stderr.
    """

    def __init__(self, where: Path) -> None:
        where.mkdir(parents=True)
        self.where = where
        self.cfg_path = _cfg(where)
        self.cfg = load_config(self.cfg_path)
        self.log, self.err_path = where / "rig.mcap", where / "rig.err"
        self.proc: subprocess.Popen[bytes] | None = None
        self.client: Any = None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace") if self.err_path.exists() else ""

    def raise_if_ended(self) -> None:
        """_EndedEarly if the run stopped itself (any other end fails the test)."""
        assert self.proc is not None
        if self.proc.poll() is not None:
            assert "ended early" in self.stderr(), self.stderr()
            raise _EndedEarly(self.stderr())

    def __enter__(self) -> _LiveRig:
        try:
            self._start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _start(self) -> None:
        import time

        from rig.bus import RigClient

        with self.err_path.open("wb") as err:
            # 120 s: ended by SIGINT, so a loaded machine cannot end it first.
            self.proc = subprocess.Popen(
                realtime_command(120, self.cfg_path, self.log),
                stdout=subprocess.DEVNULL,
                stderr=err,
                cwd=self.where,
            )
        deadline = time.monotonic() + 60
        while self.client is None:
            self.raise_if_ended()
            assert time.monotonic() < deadline, ("no bus", self.stderr())
            try:
                self.client = RigClient(self.cfg.bus, self.cfg.rig.id)
            except Exception:  # not listening yet
                time.sleep(0.3)
        status: dict[str, Any] | None = None
        while status is None or status.get("mode") != "ACTIVE":
            self.raise_if_ended()
            assert time.monotonic() < deadline, (status, self.stderr())
            status = self.client.status(timeout_s=0.5)
            time.sleep(0.2)

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            self.client.close()
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)  # the rig e-stops and closes its log
            self.proc.wait(60)


def test_commands_and_telemetry_over_the_bus_during_a_realtime_run(tmp_path: Path) -> None:
    import threading
    import time

    tried: list[str] = []
    for k in range(_TRIES):
        try:
            with _LiveRig(tmp_path / f"run{k}") as rig:
                seen: dict[str, dict] = {}
                gust_seen = threading.Event()

                def on_message(
                    topic: str, data: dict, seen: dict = seen, ev: threading.Event = gust_seen
                ) -> None:
                    seen.setdefault(topic, data)
                    if topic == "wind" and abs(data["wind_B_m_s"][0]) > 5.0:
                        ev.set()

                rig.client.subscribe(["state", "control", "wind"], on_message)
                ok = rig.client.command("flow_sensing", {"enabled": False})
                bad = rig.client.command("gains", {"k_R": -5})
                gust = rig.client.command("gust", {"amplitude_m_s": 10.0, "duration_s": 1.0})
                # The twin process blows the gust on its own clock: wait for the estimate to
                # follow (a starved machine can be seconds late), then stop the rig.
                deadline = time.monotonic() + 20
                while not gust_seen.wait(0.2) and time.monotonic() < deadline:
                    rig.raise_if_ended()
            break
        except _EndedEarly as err:
            tried.append(str(err))
    else:
        raise AssertionError(f"every dry run ended early: {tried}")
    assert ok.accepted and ok.mode == "ACTIVE"
    assert not bad.accepted and "gains.k_R" in bad.reason
    assert gust.accepted, gust.reason
    assert seen["state"]["mode"] == "ACTIVE" and "thrust_cmd_N" in seen["control"]
    events = [m.data for m in iter_messages(rig.log, ["events"])]
    assert any(e["kind"] == "command" and e["reason"].startswith("flow_sensing") for e in events)
    assert any(e["kind"] == "rejected" and "gains.k_R" in e["reason"] for e in events)
    # The twin process blew the gust: the probes saw it and the estimate followed, in the log.
    winds = [m.data["wind_B_m_s"] for m in iter_messages(rig.log, ["wind"])]
    assert max(abs(w[0]) for w in winds) > 5.0, rig.stderr()


async def test_dashboard_against_a_real_rig_over_zenoh(tmp_path: Path) -> None:
    """The dashboard on a live real-time dry run: it follows the rig's mode, and its e-stop key
    latches the rig in ESTOP."""
    import time

    from rig.dash import DashApp, ZenohLink
    from rig.dash.widgets import ModePanel

    tried: list[str] = []
    for k in range(_TRIES):
        try:
            # Patient watchdogs (see _cfg): what is tested is the dashboard.
            with _LiveRig(tmp_path / f"run{k}") as rig:
                proc = rig.proc
                assert proc is not None
                app = DashApp(ZenohLink(rig.client), rig.cfg.rig.id, dry_run=True)
                async with app.run_test(size=(120, 40)) as pilot:
                    panel = app.query_one(ModePanel)
                    deadline = time.monotonic() + 40  # each phase has its own allowance
                    # ACTIVE, or FAILSAFE if a loaded machine starved the twin since: either
                    # way the dashboard follows the rig's own transitions, and the e-stop
                    # works from both.
                    while panel.view.mode not in ("ACTIVE", "FAILSAFE"):
                        rig.raise_if_ended()
                        assert time.monotonic() < deadline, (panel.view.mode, rig.stderr())
                        await pilot.pause(0.2)
                    assert panel.view.link == "live"
                    self_stopped = panel.view.mode == "FAILSAFE"  # the run ends by itself
                    if not self_stopped:
                        await pilot.press("space")  # E-STOP
                        deadline = time.monotonic() + 20
                        while panel.view.mode != "ESTOP":
                            if proc.poll() is not None:
                                # The dry run ends itself on the e-stop, at times before the
                                # dashboard has drawn it: the log below says whether it landed.
                                break
                            assert time.monotonic() < deadline, panel.view.mode
                            await pilot.pause(0.2)
            events = [m.data for m in iter_messages(rig.log, ["events"])]
            estops = [e for e in events if e["mode"] == "ESTOP" and e["kind"] == "transition"]
            fails = [e for e in events if e["mode"] == "FAILSAFE" and e["kind"] == "transition"]
            if not (self_stopped or estops or not fails):
                raise _EndedEarly(rig.stderr())  # starved into FAILSAFE before the key landed
            break
        except _EndedEarly as err:
            tried.append(str(err))
    else:
        raise AssertionError(f"every dry run ended early: {tried}")
    controls = [m.data for m in iter_messages(rig.log, ["control"])]
    if self_stopped:
        # The supervisor's own stop (a starved twin: the IMU watchdog; a starved loop let the
        # stand tilt past its envelope once here): the motors were stopped.
        assert fails and controls[-1]["thrust_cmd_N"] == [0.0, 0.0, 0.0, 0.0], fails
        return
    assert estops, [e["reason"] for e in events if e["kind"] == "transition"]
    estop = estops[0]
    assert "dashboard" in estop["reason"]
    # No tick drove the motors after the e-stop (the stop itself is sent on the way out).
    assert all(
        c["thrust_cmd_N"] == [0.0, 0.0, 0.0, 0.0] for c in controls if c["t_s"] > estop["t_s"]
    )
