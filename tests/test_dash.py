"""The dashboard, headless: panels from messages, keys to commands, e-stop, staleness, layout.

Every test drives :class:`rig.dash.DashApp` with ``run_test`` and a Pilot against a
:class:`FakeLink`, on a manual clock so ages, rates and the blink phase are deterministic.

Snapshots: the screen as text (``tests/snapshots/<name>.txt``) is compared exactly; the SVG
beside it is for people to look at. ``FLOWRIG_UPDATE_SNAPSHOTS=1 pytest tests/test_dash.py``
rewrites both after a deliberate change of the look.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console
from textual.pilot import Pilot

from rig.commands import CommandReply, decode_command
from rig.dash import DashApp, FakeLink, TelemetryStore, ZenohLink
from rig.dash.app import GONE_AFTER_S, STALE_AFTER_S, RateMeter
from rig.dash.link import NO_ANSWER, TOPICS
from rig.dash.widgets import (
    AttitudePanel,
    ConfirmScreen,
    DevicesPanel,
    EventPanel,
    FaultMenu,
    FormScreen,
    LoopPanel,
    MarginsPanel,
    ModePanel,
    NumberInput,
    PsiPlot,
    ThrustPanel,
    WindPanel,
    big_text,
)

SIZE = (120, 40)
SNAPSHOTS = Path(__file__).parent / "snapshots"


# --- fixtures and sample telemetry -------------------------------------------------------


class ManualClock:
    """Monotonic seconds that move only when a test says so."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def quat_rpy(roll: float, pitch: float, yaw: float) -> list[float]:
    """(x, y, z, w) of the Z-Y-X rotation with these angles in degrees."""
    r, p, y = (math.radians(a) / 2 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]


def state(
    t: float,
    seq: int,
    mode: str = "ACTIVE",
    psi: float = 1e-3,
    rpy: tuple[float, float, float] = (2.0, -1.5, 10.0),
) -> dict[str, Any]:
    return {
        "t_s": t, "seq": seq, "quaternion_xyzw": quat_rpy(*rpy),
        "omega_B_rad_s": [0.01, -0.02, 0.005], "quaternion_d_xyzw": quat_rpy(0.0, 0.0, 10.0),
        "e_R": [0.01, 0.0, 0.0], "e_Omega_rad_s": [0.01, -0.02, 0.0], "psi": psi,
        "error_angle_deg": 2.5, "mode": mode,
    }  # fmt: skip


def control(
    t: float,
    seq: int,
    *,
    sat: tuple[bool, bool, bool, bool] = (False, False, True, False),
    lemma1: float = 0.12,
    prop2: float = -0.05,
    mode: str = "prioritized",
    flow: bool = True,
) -> dict[str, Any]:
    return {
        "t_s": t, "seq": seq, "thrust_N": [1.2, 1.5, 2.4, 0.9],
        "thrust_demand_N": [1.2, 1.5, 2.71, 0.9], "saturated": list(sat), "v": [0, 0, 0],
        "v_applied": [0, 0, 0], "delta": [0, 0, 0], "u": [0, 0, 0], "lemma1_slack_N": lemma1,
        "prop2_slack_N": prop2, "M_aero_ff_Nm": [0, 0, 0], "saturation_mode": mode,
        "flow_sensing": flow, "thrust_cmd_N": [1.2, 1.5, 2.4, 0.9],
    }  # fmt: skip


def wind(
    t: float, seq: int, true: tuple[float, float, float] | None = (4.0, -1.0, 0.0)
) -> dict[str, Any]:
    return {
        "t_s": t, "seq": seq, "wind_B_m_s": [3.8, -0.9, 0.1], "std_B_m_s": [0.2, 0.3, 0.5],
        "status": "ok", "n_used": 4, "n_rejected": 0,
        "true_wind_B_m_s": list(true) if true else [None, None, None],
    }  # fmt: skip


def loop(t: float, overruns: int = 0) -> dict[str, Any]:
    return {
        "t_s": t, "ticks": 8000, "window": 800, "period_mean_ms": 1.25,
        "period_jitter_ms": 0.021, "period_max_ms": 1.41, "latency_p50_us": 182.0,
        "latency_max_us": 410.0, "compute_max_us": 150.0, "overruns": overruns,
        "missed_imu": 2, "sink_dropped": 0,
    }  # fmt: skip


def event(t: float, prev: str, mode: str, kind: str, reason: str) -> dict[str, Any]:
    return {"t_s": t, "previous": prev, "mode": mode, "kind": kind, "reason": reason}


def imu(t: float, seq: int) -> dict[str, Any]:
    return {
        "t_s": t, "seq": seq, "device_time_ns": seq * 1_250_000, "quaternion_xyzw": [0, 0, 0, 1],
        "omega_B_rad_s": [0, 0, 0], "accel_B_m_s2": [0, 0, 9.81],
    }  # fmt: skip


PROBE_NAMES = ("fore", "aft", "port", "stbd")


def probe(t: float, seq: int, i: int) -> dict[str, Any]:
    return {
        "t_s": t, "seq": seq, "probe": i, "name": PROBE_NAMES[i],
        "differential_pressure_Pa": 10.0 * (i + 1) - 15.0, "temperature_K": 293.0,
    }  # fmt: skip


def esc(t: float, i: int, errors: int = 0) -> dict[str, Any]:
    return {
        "t_s": t, "index": i, "rpm": 9000.0 + 100 * i, "voltage_V": 12.1, "current_A": 3.0,
        "temperature_K": 310.0, "error_count": errors,
    }  # fmt: skip


def feed_run(link: FakeLink, clock: ManualClock, app: DashApp, *, mode: str = "ACTIVE") -> None:
    """A fixed second of telemetry: 10 s of Ψ decay at 40 Hz, devices, one of each message.

    The clock advances by 1 s in the middle so the rate meter has a full window.
    """
    link.push(
        "events",
        event(0.0, "DISARMED", "ARMED", "transition", "armed: preflight passed, confirmed"),
    )
    link.push(
        "events",
        event(0.5, "ARMED", "ACTIVE", "transition", "active: controller drives the motors"),
    )
    app.refresh_views()  # rate-meter baseline
    t = 0.0
    for k in range(400):
        t = 1.0 + k * 0.025
        link.push("state", state(t, k, mode=mode, psi=0.5 * math.exp(-t / 1.5) + 1e-5))
    for k in range(800):
        link.push("imu", imu(t, k))
    for k in range(100):
        for i in range(4):
            link.push("probes", probe(t, k, i))
    for _ in range(50):
        for i in range(4):
            link.push("esc", esc(t, i))
    link.push("control", control(t, 400))
    link.push("wind", wind(t, 400))
    link.push("loop", loop(t))
    clock.advance(1.0)
    link.push("state", state(t + 0.025, 401, mode=mode, psi=0.5 * math.exp(-t / 1.5) + 1e-5))
    app.refresh_views()


def make_app(
    link: FakeLink | None = None, *, dry_run: bool = True, **kw: Any
) -> tuple[DashApp, FakeLink, ManualClock]:
    clock = ManualClock()
    link = link or FakeLink()
    return DashApp(link, "stand-1", dry_run=dry_run, clock=clock, **kw), link, clock


async def wait_until(pilot: Pilot[Any], cond: Callable[[], bool], timeout_s: float = 3.0) -> None:
    """Let the app run until ``cond()`` (worker threads answer asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await pilot.pause(0.01)


def sent_at_least(link: FakeLink, n: int) -> Callable[[], bool]:
    return lambda: len(link.sent) >= n


def rendered(widget: Any, width: int | None = None) -> str:
    """A widget's current render as plain text."""
    console = Console(
        width=width or max(20, widget.content_size.width), file=io.StringIO(), record=True
    )
    console.print(widget.render())
    return console.export_text()


def screen_text(app: DashApp) -> str:
    """The whole screen as plain text, composed like ``App.export_screenshot`` does (Textual
    has no public text export; this is the one place tests reach into the compositor)."""
    width, height = app.size
    console = Console(width=width, height=height, file=io.StringIO(), record=True,
                      force_terminal=True, color_system="truecolor")  # fmt: skip
    console.print(
        app.screen._compositor.render_update(full=True, screen_stack=app._background_screens)
    )
    return console.export_text()


# --- the store -----------------------------------------------------------------------------


def test_store_keeps_latest_counts_and_bins_psi() -> None:
    clock = ManualClock()
    st = TelemetryStore(clock, psi_window_s=1.0, psi_bin_s=0.1)
    for k in range(25):
        st.put("rig/stand-1/state", state(k * 0.04, k, psi=float(k)))
    st.put("probes", probe(0.0, 1, 2))
    st.put("probes", probe(0.0, 2, 2))
    st.put("esc", esc(0.0, 3, errors=4))
    st.put("events", event(0.0, "DISARMED", "ARMED", "transition", "armed"))
    snap = st.snapshot()
    assert snap.latest["state"]["seq"] == 24  # full key expression reduced to the topic
    assert snap.counts["state"] == 25 and snap.total == 29
    assert snap.probes[2].count == 2 and snap.probes[2].latest["seq"] == 2
    assert snap.escs[3].latest["error_count"] == 4
    assert snap.events_total == 1
    # 25 samples over 0.96 s in 0.1 s bins: the last bin holds the max of its samples.
    assert len(snap.psi) == 10 and snap.psi[-1] == 24.0 and snap.psi[-2] == 22.0
    # A new run (time goes backwards) restarts the plot.
    st.put("state", state(0.0, 0, psi=0.5))
    assert [v for v in st.snapshot().psi if not math.isnan(v)] == [0.5]


def test_store_survives_malformed_payloads() -> None:
    st = TelemetryStore(ManualClock())
    st.put("probes", {"probe": "not a number"})
    st.put("state", {"t_s": None, "psi": None})
    snap = st.snapshot()
    assert snap.bad == 1 and snap.total == 2


def test_rate_meter_windows() -> None:
    rm = RateMeter(window_s=1.0)
    assert rm.update(0.0, {"imu": 0}) == {}
    assert rm.update(0.5, {"imu": 400}) == {}
    assert rm.update(1.0, {"imu": 800}) == {"imu": 800.0}


def test_big_text_has_five_rows_and_fits_disarmed_in_a_panel() -> None:
    rows = big_text("DISARMED")
    assert len(rows) == 5 and max(len(r) for r in rows) <= 36


# --- panels --------------------------------------------------------------------------------


async def test_messages_update_every_panel() -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE) as pilot:
        feed_run(link, clock, app)
        await pilot.pause()
        mode = app.query_one(ModePanel)
        assert mode.view.mode == "ACTIVE" and mode.view.link == "live"
        assert mode.has_class("-active")
        assert "ARMED → ACTIVE: active: controller drives the motors" in mode.view.last_event

        att = app.query_one(AttitudePanel).view
        assert att.rpy_deg == pytest.approx((2.0, -1.5, 10.0), abs=1e-9)
        assert att.rpy_d_deg == pytest.approx((0.0, 0.0, 10.0), abs=1e-9)
        assert att.error_angle_deg == 2.5
        assert att.omega_deg_s == pytest.approx(
            tuple(math.degrees(w) for w in (0.01, -0.02, 0.005))
        )

        thrust = app.query_one(ThrustPanel)
        assert thrust.view.cmd_N == (1.2, 1.5, 2.4, 0.9)
        assert thrust.view.saturated == (False, False, True, False)
        assert (thrust.view.T0_N, thrust.view.T_max_N) == (1.3, 2.4)
        assert "SAT 2.71" in rendered(thrust)

        w = app.query_one(WindPanel)
        assert w.view.true_B_m_s == (4.0, -1.0, 0.0)
        text = rendered(w)
        assert "+3.80" in text and "true" in text and "+4.00" in text

        margins = app.query_one(MarginsPanel)
        assert margins.view.prop2_slack_N == -0.05
        text = rendered(margins)
        assert (
            "-0.050 N  VIOLATED" in text
            and "+0.120 N" in text
            and "VIOLATED" not in text.split("\n")[0]
        )

        lp = app.query_one(LoopPanel).view
        assert lp.rate_hz == pytest.approx(800.0) and lp.missed_imu == 2 and lp.overruns == 0

        devices = {r.name: r for r in app.query_one(DevicesPanel).view.rows}
        assert devices["IMU"].rate_hz == pytest.approx(800.0)
        assert devices["probe fore"].rate_hz == pytest.approx(100.0)
        assert devices["ESC 3"].errors.startswith("err 0") and not devices["ESC 3"].warn
        link.push("esc", esc(11.0, 3, errors=2))
        app.refresh_views()
        devices = {r.name: r for r in app.devices_panel.view.rows}
        assert devices["ESC 3"].warn and devices["ESC 3"].errors.startswith("err 2")

        psi = app.query_one(PsiPlot)
        assert psi.view.latest == pytest.approx(0.5 * math.exp(-(1.0 + 399 * 0.025) / 1.5) + 1e-5)
        assert sum(1 for v in psi.view.values if not math.isnan(v)) > 150

        ev = rendered(app.query_one(EventPanel), 110)
        assert "DISARMED → ARMED: armed: preflight passed, confirmed" in ev


async def test_negative_lemma1_and_overruns_are_flagged() -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE) as pilot:
        link.push("control", control(0.0, 1, lemma1=-0.2, prop2=0.3))
        link.push("loop", loop(0.0, overruns=3))
        app.refresh_views()
        link.push("loop", loop(0.1, overruns=4))
        app.refresh_views()
        await pilot.pause()
        text = rendered(app.query_one(MarginsPanel))
        assert "-0.200 N  VIOLATED" in text.split("\n")[0] and "+0.300 N" in text
        assert app.query_one(LoopPanel).view.overruns_rising
        clock.advance(6.0)
        app.refresh_views()
        assert not app.query_one(LoopPanel).view.overruns_rising


async def test_hardware_hides_the_true_wind() -> None:
    app, link, _ = make_app(dry_run=False)
    async with app.run_test(size=SIZE) as pilot:
        link.push("wind", wind(0.0, 1, true=None))
        app.refresh_views()
        await pilot.pause()
        w = app.query_one(WindPanel)
        assert w.view.true_B_m_s is None
        assert "n/a on hardware" in rendered(w)


async def test_failsafe_from_an_event_blinks_red() -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE) as pilot:
        link.push("state", state(1.0, 1, mode="ACTIVE"))
        link.push(
            "events",
            event(
                1.001,
                "ACTIVE",
                "FAILSAFE",
                "transition",
                "failsafe: IMU silent for 2.6 ms (limit 2.5)",
            ),
        )
        app.refresh_views()
        await pilot.pause()
        panel = app.query_one(ModePanel)
        # The event is newer than the last state: the mode shown is FAILSAFE, with its reason.
        assert panel.view.mode == "FAILSAFE" and panel.has_class("-alarm")
        assert "IMU silent" in panel.view.last_event and panel.view.last_event_bad
        phases = set()
        for _ in range(4):
            clock.advance(0.25)
            app.refresh_views()
            phases.add(panel.has_class("-blink-off"))
        assert phases == {True, False}


async def test_thrust_limits_come_from_config_or_status() -> None:
    app, _, _ = make_app(config={"plant": {"nominal_thrust_N": 1.1, "max_thrust_N": 2.0}})
    async with app.run_test(size=SIZE) as pilot:
        app.refresh_views()
        await pilot.pause()
        v = app.query_one(ThrustPanel).view
        assert (v.T0_N, v.T_max_N) == (1.1, 2.0)
    app, _, _ = make_app(FakeLink(status={"mode": "DISARMED", "max_thrust_N": 2.2}))
    async with app.run_test(size=SIZE) as pilot:
        await wait_until(pilot, lambda: app._status_at is not None)
        app.refresh_views()
        assert app.query_one(ThrustPanel).view.T_max_N == 2.2
        assert app.query_one(ModePanel).view.mode == "DISARMED"


# --- staleness -----------------------------------------------------------------------------


async def test_stale_then_gone() -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE) as pilot:
        app.refresh_views()
        assert app.query_one(ModePanel).view.link == "waiting"
        link.push("state", state(1.0, 1))
        app.refresh_views()
        panel = app.query_one(ModePanel)
        assert panel.view.link == "live"
        clock.advance(STALE_AFTER_S + 0.2)
        app.refresh_views()
        await pilot.pause()
        assert panel.view.link == "stale" and panel.has_class("-stale")
        assert "STALE (0.7 s)" in rendered(panel)
        clock.advance(GONE_AFTER_S)
        app.refresh_views()
        await pilot.pause()
        assert panel.view.link == "gone" and panel.has_class("-gone")
        assert "RIG GONE?" in rendered(panel)
        link.push("state", state(2.0, 2))
        app.refresh_views()
        assert panel.view.link == "live"


async def test_nothing_ever_heard_is_gone_after_3_s() -> None:
    app, _, clock = make_app()
    async with app.run_test(size=SIZE):
        clock.advance(GONE_AFTER_S + 0.5)
        app.refresh_views()
        assert app.query_one(ModePanel).view.link == "gone"


async def test_silent_device_is_flagged() -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE):
        link.push("imu", imu(0.0, 1))
        link.push("probes", probe(0.0, 1, 0))
        clock.advance(0.3)
        link.push("imu", imu(0.3, 2))
        app.refresh_views()
        rows = {r.name: r for r in app.query_one(DevicesPanel).view.rows}
        assert rows["IMU"].ok and rows["probe fore"].ok
        assert rows["ESCs"].ok is None  # never heard from
        clock.advance(0.3)
        app.refresh_views()
        rows = {r.name: r for r in app.query_one(DevicesPanel).view.rows}
        assert rows["IMU"].ok and rows["probe fore"].ok is False


# --- commands ------------------------------------------------------------------------------


KEY_COMMANDS: list[tuple[str, str, dict[str, Any]]] = [
    ("g", "activate", {}),
    ("i", "idle", {}),
    ("d", "disarm", {}),
    ("r", "reset", {}),
    ("right", "nudge", {"roll_deg": 1.0, "pitch_deg": 0.0, "yaw_deg": 0.0}),
    ("left", "nudge", {"roll_deg": -1.0, "pitch_deg": 0.0, "yaw_deg": 0.0}),
    ("up", "nudge", {"roll_deg": 0.0, "pitch_deg": 1.0, "yaw_deg": 0.0}),
    ("down", "nudge", {"roll_deg": 0.0, "pitch_deg": -1.0, "yaw_deg": 0.0}),
    ("shift+right", "nudge", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 5.0}),
    ("shift+left", "nudge", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": -5.0}),
    ("right_square_bracket", "nudge", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 5.0}),
    ("left_square_bracket", "nudge", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": -5.0}),
    ("s", "saturation", {"mode": "none"}),  # dry run: prioritized -> none
    ("f", "flow_sensing", {"enabled": False}),  # the control message says it is on
]


async def test_keys_send_commands() -> None:
    """Each key sends its command with the payload the rig's decoder accepts (one app for
    all keys: starting one per key would triple the test time)."""
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        link.push("control", control(0.0, 1))
        for n, (key, name, payload) in enumerate(KEY_COMMANDS, 1):
            await pilot.press(key)
            await wait_until(pilot, sent_at_least(link, n))
            assert link.sent[-1] == (name, payload), key
            decode_command(name, json.dumps(payload).encode())
        assert len(link.sent) == len(KEY_COMMANDS)


async def test_saturation_cycle_skips_none_on_hardware() -> None:
    app, link, _ = make_app(dry_run=False)
    async with app.run_test(size=SIZE) as pilot:
        link.push("control", control(0.0, 1, mode="prioritized"))
        await pilot.press("s")
        await wait_until(pilot, lambda: bool(link.sent))
        assert link.sent == [("saturation", {"mode": "clip"})]


async def test_status_seeds_the_toggles() -> None:
    """Before any control message, flow sensing and saturation come from the rig's status."""
    status = {"mode": "ARMED", "flow_sensing": False, "saturation": "clip"}
    app, link, _ = make_app(FakeLink(status=status), dry_run=False)
    async with app.run_test(size=SIZE) as pilot:
        await wait_until(pilot, lambda: app._status_at is not None)
        await pilot.press("f", "s")
        # The fake records a command before the app has handled its reply; replies are handled
        # in order, so once the second one shows, the first one's effect is in place.
        panel = app.query_one(EventPanel)
        await wait_until(pilot, lambda: panel.view.status.startswith("saturation: accepted"))
        assert link.sent == [
            ("flow_sensing", {"enabled": True}),
            ("saturation", {"mode": "prioritized"}),
        ]
        app.refresh_views()
        assert app.margins_panel.view.flow_configured is True  # from the accepted reply
        assert app.mode_panel.view.mode == "ARMED"


async def test_nudges_keep_their_order() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("up", "up", "left", "shift+right")
        await wait_until(pilot, lambda: len(link.sent) == 4)
        assert [p for _, p in link.sent] == [
            {"roll_deg": 0.0, "pitch_deg": 1.0, "yaw_deg": 0.0},
            {"roll_deg": 0.0, "pitch_deg": 1.0, "yaw_deg": 0.0},
            {"roll_deg": -1.0, "pitch_deg": 0.0, "yaw_deg": 0.0},
            {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 5.0},
        ]


async def test_arm_only_after_confirmation() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("a")
        assert isinstance(app.screen, ConfirmScreen)
        await pilot.press("g", "enter")  # app keys are inert in the dialog; enter = "Cancel"
        await pilot.pause(0.1)
        assert link.sent == [] and not isinstance(app.screen, ConfirmScreen)
        await pilot.press("a", "n")
        await pilot.pause(0.1)
        assert link.sent == []
        await pilot.press("a", "y")
        await wait_until(pilot, lambda: bool(link.sent))
        assert link.sent == [("arm", {"confirm": True})]


async def test_estop_works_in_a_dialog_and_closes_it() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("a")
        assert isinstance(app.screen, ConfirmScreen)
        await pilot.press("space")
        await wait_until(pilot, lambda: "estop" in link.names())
        assert link.sent[0] == ("estop", {"source": "dashboard (stand-1)"})
        await pilot.pause()
        assert not isinstance(app.screen, ConfirmScreen)
        assert "arm" not in link.names()


async def test_estop_wins_over_a_focused_input() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("k")
        assert isinstance(app.screen, FormScreen)
        assert isinstance(app.focused, NumberInput)
        await pilot.press("4", "x")
        await wait_until(pilot, lambda: "estop" in link.names())
        await pilot.pause()
        assert not isinstance(app.screen, FormScreen)
        assert link.names() == ["estop"]


async def test_estop_is_not_delayed_by_a_stuck_command() -> None:
    link = FakeLink(hold={"activate", "idle"})
    app, link, _ = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("g", "i")  # activate blocks the command thread; idle waits behind it
        await wait_until(pilot, lambda: link.names() == ["activate"])
        t0 = time.monotonic()
        await pilot.press("x")
        await wait_until(pilot, lambda: "estop" in link.names(), timeout_s=1.0)
        assert time.monotonic() - t0 < 1.0
        link.release()
        await pilot.pause(0.3)
        # The queued 'idle' was dropped by the e-stop: nothing queued reaches the rig after it.
        assert link.names() == ["activate", "estop"]


async def test_estop_without_answer_says_use_the_hardware_stop() -> None:
    app, link, _ = make_app(FakeLink(replies={"estop": {"accepted": False, "reason": NO_ANSWER}}))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("space")
        await wait_until(pilot, lambda: "REJECTED" in app.query_one(EventPanel).view.status)
        assert link.names() == ["estop"] * 3  # retried: e-stop is latched and idempotent
        assert "USE THE HARDWARE E-STOP" in app.query_one(EventPanel).view.status


async def test_rejected_command_shows_the_rigs_reason() -> None:
    link = FakeLink()
    link.set_reply("activate", False, "activate: only from ARMED (now DISARMED)", "DISARMED")
    app, link, _ = make_app(link)
    async with app.run_test(size=SIZE, notifications=True) as pilot:
        await pilot.press("g")
        panel = app.query_one(EventPanel)
        await wait_until(pilot, lambda: bool(panel.view.lines))
        line = panel.view.lines[-1]
        assert line.bad and line.text == "activate: only from ARMED (now DISARMED)"
        assert panel.view.status == "activate: REJECTED — activate: only from ARMED (now DISARMED)"
        await pilot.pause()
        assert "only from ARMED" in rendered(panel, 110)
        assert any("only from ARMED" in str(n.message) for n in app._notifications)


async def test_gains_dialog() -> None:
    app, link, _ = make_app(FakeLink(status={"k_R": 400.0, "k_Omega": 40.0}))
    async with app.run_test(size=SIZE) as pilot:
        await wait_until(pilot, lambda: app._status_at is not None)
        await pilot.press("k")
        form = app.screen
        assert isinstance(form, FormScreen)
        assert [i.value for i in form.query(NumberInput)] == ["400", "40"]  # prefilled
        await pilot.press("home", "ctrl+k", *"-5", "enter", "enter")
        await pilot.pause()
        assert app.screen is form and "must be > 0" in str(form.query_one("#form-error").render())
        await pilot.press("home", "ctrl+k", *"350", "enter")
        await pilot.press("home", "ctrl+k", *"35.5", "enter")
        await wait_until(pilot, lambda: bool(link.sent))
        assert link.sent == [("gains", {"k_R": 350.0, "k_Omega": 35.5})]


async def test_gust_and_fault_in_dry_run() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("w")
        assert isinstance(app.screen, FormScreen)
        await pilot.press("enter", "enter", "enter")
        await wait_until(pilot, lambda: len(link.sent) == 1)
        assert link.sent[-1] == (
            "gust",
            {"amplitude_m_s": 5.0, "duration_s": 1.0, "direction_W": [1.0, 0.0, 0.0]},
        )
        await pilot.press("t")
        assert isinstance(app.screen, FaultMenu)
        await pilot.press("down", "enter")
        await wait_until(pilot, lambda: len(link.sent) == 2)
        assert link.sent[-1] == (
            "fault",
            {"device": "imu", "kind": "silent", "value": 1.0, "duration_s": 0.5},
        )
        for name, payload in link.sent:
            decode_command(name, json.dumps(payload).encode())


async def test_dry_run_controls_do_not_exist_on_hardware() -> None:
    app, link, _ = make_app(dry_run=False)
    async with app.run_test(size=SIZE) as pilot:
        shown = {b.binding.action for b in app.screen.active_bindings.values()}
        assert "estop" in shown and "gust" not in shown and "fault" not in shown
        await pilot.press("w", "t")
        await pilot.pause(0.1)
        assert not isinstance(app.screen, FormScreen | FaultMenu)
        app.action_gust()  # even called directly, it refuses
        app.action_fault()
        await pilot.pause(0.1)
        assert link.sent == []


async def test_quit_asks_while_the_motors_run() -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        link.push("state", state(0.0, 1, mode="ACTIVE"))
        app.refresh_views()
        await pilot.press("q")
        assert isinstance(app.screen, ConfirmScreen)
        await pilot.press("n")
        assert app.is_running
        await pilot.press("ctrl+q")  # Textual's own quit key asks as well
        assert isinstance(app.screen, ConfirmScreen)
        await pilot.press("n", "q", "y")
        await pilot.pause()
    assert app.return_code == 0
    assert link.sent == []  # quitting the dashboard sends nothing


async def test_link_that_cannot_start_exits_2() -> None:
    class Broken(FakeLink):
        def start(self, on_message: Callable[[str, dict[str, Any]], None]) -> None:
            raise ConnectionError("zenoh router unreachable")

    app, _, _ = make_app(Broken())
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
    assert app.return_code == 2


def test_refresh_rate_is_checked() -> None:
    with pytest.raises(ValueError, match="refresh_hz"):
        DashApp(FakeLink(), "x", dry_run=True, refresh_hz=500)


# --- throughput ------------------------------------------------------------------------------


async def test_flood_of_messages_keeps_the_ui_responsive() -> None:
    """10,000 messages from a bus thread: the UI keeps rendering and answering keys, and the
    store holds the newest values."""
    app, link, _ = make_app(refresh_hz=30)
    n = 10_000
    async with app.run_test(size=SIZE) as pilot:
        renders0 = app.renders
        done = threading.Event()

        def make(k: int) -> tuple[str, dict[str, Any]]:
            t = k * 1.25e-3
            match k % 5:
                case 0:
                    return "state", state(t, k, rpy=(k % 7, 0.0, 0.0))
                case 1:
                    return "control", control(t, k)
                case 2:
                    return "imu", imu(t, k)
                case 3:
                    return "probes", probe(t, k, k % 4)
                case _:
                    return "esc", esc(t, k % 4)

        messages = [make(k) for k in range(n)]  # built first: the flood is the store's work only

        def flood() -> None:
            for k, (topic, msg) in enumerate(messages):
                link.push(topic, msg)
                if k % 500 == 0:
                    time.sleep(0.002)  # a bus delivers in bursts, not one single burst
            done.set()

        th = threading.Thread(target=flood)
        t0 = time.monotonic()
        th.start()
        await pilot.press("up")  # a key pressed during the flood goes out promptly
        await wait_until(pilot, lambda: bool(link.sent), timeout_s=2.0)
        while not done.is_set():
            await pilot.pause(0.01)
        th.join()
        elapsed = time.monotonic() - t0
        await pilot.pause(0.1)
        assert elapsed < 5.0
        assert app.renders > renders0  # the timer kept firing
        assert app.store.total == n
        last_state = max(k for k in range(n) if k % 5 == 0)
        assert app.store.snapshot().latest["state"]["seq"] == last_state
        app.refresh_views()
        assert app.query_one(AttitudePanel).view.rpy_deg[0] == pytest.approx(last_state % 7)


def test_store_put_is_cheap() -> None:
    st = TelemetryStore()
    msg = state(0.0, 0)
    t0 = time.perf_counter()
    for k in range(20_000):
        st.put("imu", msg)
        if k % 4 == 0:
            st.put("state", {**msg, "t_s": k * 1e-3})
    per_msg = (time.perf_counter() - t0) / 25_000
    assert per_msg < 50e-6  # 800 Hz x 6 topics needs < 200 us; keep a wide margin


# --- links ---------------------------------------------------------------------------------


class StubClient:
    """Stands in for rig.bus.RigClient."""

    def __init__(self, reply: Any = None, error: BaseException | None = None) -> None:
        self.reply = reply
        self.error = error
        self.subscribed: list[tuple[list[str], Any]] = []
        self.calls: list[tuple[str, dict[str, Any], float]] = []
        self.undeclared = 0
        self.closed = 0

    def subscribe(self, topics: list[str], callback: Any) -> Any:
        self.subscribed.append((topics, callback))
        client = self

        class Sub:
            def undeclare(self) -> None:
                client.undeclared += 1

        return Sub()

    def command(self, name: str, payload: dict[str, Any], timeout_s: float) -> Any:
        self.calls.append((name, payload, timeout_s))
        if self.error is not None:
            raise self.error
        return self.reply

    def status(self) -> dict[str, Any] | None:
        return {"mode": "ARMED"}

    def close(self) -> None:
        self.closed += 1


def test_zenoh_link_adapts_a_client() -> None:
    client = StubClient(
        reply=CommandReply("arm", False, "arm: preflight failed: imu rate", "DISARMED")
    )
    link = ZenohLink(client)
    got: list[tuple[str, dict[str, Any]]] = []
    link.start(lambda topic, msg: got.append((topic, msg)))
    topics, cb = client.subscribed[0]
    assert tuple(topics) == TOPICS
    cb("rig/stand-1/state", {"seq": 1})
    assert got == [("rig/stand-1/state", {"seq": 1})]
    assert link.command("arm", {"confirm": True}, 1.5) == {
        "command": "arm", "accepted": False, "reason": "arm: preflight failed: imu rate", "mode": "DISARMED",
    }  # fmt: skip
    assert client.calls == [("arm", {"confirm": True}, 1.5)]
    assert link.status() == {"mode": "ARMED"}
    link.close()
    link.close()
    assert client.undeclared == 1 and client.closed == 0  # the client stays the caller's


@pytest.mark.parametrize(
    ("error", "reason"),
    [
        (TimeoutError("no reply"), NO_ANSWER),
        (type("QueryTimeout", (Exception,), {})("late"), NO_ANSWER),
        (RuntimeError("session closed"), "command failed: RuntimeError: session closed"),
    ],
)
def test_zenoh_link_never_raises(error: BaseException, reason: str) -> None:
    link = ZenohLink(StubClient(error=error), close_client=True)
    rep = link.command("idle", {})
    assert rep == {"command": "idle", "accepted": False, "reason": reason, "mode": ""}
    assert ZenohLink(StubClient(reply=None)).command("idle", {})["reason"] == NO_ANSWER


def test_fake_link_hold_times_out_like_a_silent_rig() -> None:
    link = FakeLink(hold={"arm"})
    t0 = time.monotonic()
    assert link.command("arm", {"confirm": True}, timeout_s=0.05)["reason"] == NO_ANSWER
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(RuntimeError):
        link.push("state", {})


# --- snapshots -----------------------------------------------------------------------------


def check_snapshot(app: DashApp, name: str, tmp_path: Path) -> None:
    """Compare the screen text with tests/snapshots/<name>.txt (rewrite it, and the SVG for
    people, when FLOWRIG_UPDATE_SNAPSHOTS=1)."""
    text = screen_text(app)
    expected = SNAPSHOTS / f"{name}.txt"
    if os.environ.get("FLOWRIG_UPDATE_SNAPSHOTS") == "1":
        SNAPSHOTS.mkdir(exist_ok=True)
        expected.write_text(text, encoding="utf-8")
        (SNAPSHOTS / f"{name}.svg").write_text(
            app.export_screenshot(title=name, simplify=True), encoding="utf-8"
        )
        return
    if not expected.exists():
        pytest.fail(f"no snapshot {expected}; run with FLOWRIG_UPDATE_SNAPSHOTS=1 to create it")
    actual = tmp_path / f"{name}.txt"
    actual.write_text(text, encoding="utf-8")
    (tmp_path / f"{name}.svg").write_text(
        app.export_screenshot(title=name, simplify=True), encoding="utf-8"
    )
    assert text == expected.read_text(encoding="utf-8"), (
        f"the {name} layout changed: compare {actual} (and .svg) with {expected}; "
        "if the change is intended, rerun with FLOWRIG_UPDATE_SNAPSHOTS=1"
    )


async def test_snapshot_dry_run_active(tmp_path: Path) -> None:
    app, link, clock = make_app()
    async with app.run_test(size=SIZE) as pilot:
        feed_run(link, clock, app)
        await pilot.pause()
        await asyncio.sleep(0)
        check_snapshot(app, "dash_dry_run_active", tmp_path)


async def test_snapshot_hardware_estop_stale(tmp_path: Path) -> None:
    link = FakeLink()
    link.set_reply("activate", False, "activate: only from ARMED (now ESTOP)", "ESTOP")
    app, link, clock = make_app(link, dry_run=False)
    async with app.run_test(size=SIZE) as pilot:
        link.push("state", state(3.0, 1, mode="ACTIVE", psi=2e-2))
        link.push("control", control(3.0, 1, sat=(True, False, False, False), lemma1=-0.1))
        link.push("wind", wind(3.0, 1, true=None))
        link.push("loop", loop(3.0, overruns=1))
        link.push(
            "events", event(3.1, "ACTIVE", "ESTOP", "transition", "e-stop: dashboard (stand-1)")
        )
        app.refresh_views()  # the rig's event first, then the dashboard's rejected command
        await pilot.press("g")
        await wait_until(pilot, lambda: "REJECTED" in app.event_panel.view.status)
        clock.advance(1.5)
        app.refresh_views()
        await pilot.pause()
        check_snapshot(app, "dash_hardware_estop_stale", tmp_path)


async def test_snapshot_arm_dialog(tmp_path: Path) -> None:
    app, link, _ = make_app()
    async with app.run_test(size=SIZE) as pilot:
        link.push("state", state(0.0, 1, mode="DISARMED", psi=0.0))
        app.refresh_views()
        await pilot.press("a")
        await pilot.pause()
        check_snapshot(app, "dash_arm_dialog", tmp_path)
