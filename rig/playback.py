"""`rig replay LOG`: publish a recorded log on the bus as it happened, for `rig dash` and scripts.

The log's messages go out on ``rig/<rig_id>/<topic>`` with the spacing of their log times,
scaled by the speed (1x, Nx; 0 = as fast as possible), from a seek position. While it plays,
lines on stdin control it: ``p`` pause, ``r`` resume, ``s`` step one tick (while paused),
``seek T`` (seconds of log time from the start), ``speed N``, ``q`` quit. The status
queryable says what is playing, so the dashboard shows the recorded supervisor states.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from drivers.errors import RigError
from rig.logio import LoggedMessage, iter_messages


@dataclass(slots=True)
class PlaybackState:
    speed: float = 1.0
    paused: bool = False
    step: int = 0
    seek_s: float | None = None
    quit: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class Playback:
    """Pace and publish the messages of a log; see the module docstring.

    ``messages`` is a list of them, or a function giving an iterator over the log's messages
    from a log time on (None: from the start), as :func:`rig.logio.iter_messages` with
    ``start_ns`` does: the log is then decoded as it plays, not held whole in memory (an hour
    of log is some 20 million messages), and a seek starts a new pass there."""

    def __init__(
        self,
        messages: list[LoggedMessage] | Callable[[int | None], Iterator[LoggedMessage]],
        publish: Any,
        state: PlaybackState,
    ) -> None:
        self._open = _from_list(messages) if isinstance(messages, list) else messages
        self._it = self._open(None)
        self._first = next(self._it, None)
        if self._first is None:
            raise RigError("replay: the log holds no messages")
        self.publish = publish
        self.state = state
        self.t0_ns = self._first.log_time_ns
        self.published = 0

    def run(self, *, sleep: Any = time.sleep, clock: Any = time.monotonic) -> int:
        """Publish until the end or quit; returns the number of messages published."""
        st = self.state
        it, m = self._it, self._first
        wall0, log0 = clock(), self.t0_ns
        while m is not None and not st.quit:
            with st.lock:
                if st.seek_s is not None:
                    _close(it)  # the pass being left: its log file now, not at collection
                    it = self._open(self.t0_ns + round(st.seek_s * 1e9))
                    st.seek_s = None
                    m = next(it, None)
                    if m is not None:
                        wall0, log0 = clock(), m.log_time_ns
                    continue
                paused, stepping, speed = st.paused, st.step > 0, st.speed
            if paused and not stepping:
                sleep(0.02)
                wall0, log0 = clock(), m.log_time_ns
                continue
            if speed > 0 and not stepping:
                wait = (m.log_time_ns - log0) * 1e-9 / speed - (clock() - wall0)
                if wait > 0:
                    sleep(min(wait, 0.05))
                    continue
            self.publish(m.topic, msgspec.json.encode(m.data), m.log_time_ns)
            self.published += 1
            if stepping and m.topic == "state":
                with st.lock:
                    st.step -= 1  # one tick per step: the state message closes a tick's group
            m = next(it, None)
        _close(it)
        return self.published


def _close(it: Iterator[LoggedMessage]) -> None:
    close = getattr(it, "close", None)  # a generator's; a list's iterator has none
    if close is not None:
        close()


def _from_list(
    messages: list[LoggedMessage],
) -> Callable[[int | None], Iterator[LoggedMessage]]:
    """A list's messages from a log time on: from the first logged at or after it."""

    def open_at(start_ns: int | None) -> Iterator[LoggedMessage]:
        i = 0
        if start_ns is not None:
            i = next(
                (k for k, m in enumerate(messages) if m.log_time_ns >= start_ns), len(messages)
            )
        return iter(messages[i:])

    return open_at


def control_from(stream: Any, state: PlaybackState) -> None:
    """Read control lines (see the module docstring) until EOF or quit."""
    for line in stream:
        word, _, arg = line.strip().partition(" ")
        with state.lock:
            if word == "p":
                state.paused = True
            elif word == "r":
                state.paused, state.step = False, 0
            elif word == "s":
                state.paused, state.step = True, state.step + 1
            elif word == "seek":
                try:
                    state.seek_s = max(0.0, float(arg))
                except ValueError:
                    print(f"replay: seek needs seconds, got {arg!r}", file=sys.stderr)
            elif word == "speed":
                try:
                    state.speed = max(0.0, float(arg))
                except ValueError:
                    print(f"replay: speed needs a number, got {arg!r}", file=sys.stderr)
            elif word == "q":
                state.quit = True
                return


def replay_on_bus(log: str | Path, config: str | None, speed: float, start_s: float) -> int:
    """Open the bus as the logged rig and play the log; returns the number published."""
    from rig.bus import CommandServer, TelemetryPublisher, open_session
    from rig.config import load_config
    from rig.replay import logged_config

    cfg = load_config(config) if config else logged_config(Path(log))

    def messages(start_ns: int | None) -> Iterator[LoggedMessage]:
        return iter_messages(log, start_ns=start_ns, skip=("raw_", "/"))

    state = PlaybackState(speed=speed, seek_s=start_s if start_s > 0 else None)
    playback = Playback(messages, None, state)  # a log without messages fails before the bus
    session = open_session(cfg.bus, role="rig")
    pub = TelemetryPublisher(session, cfg.rig.id, 0.0)
    status = {
        "mode": "REPLAY",
        "replay": str(log),
        "rig_id": cfg.rig.id,
        "dry_run": True,
        "nominal_thrust_N": cfg.plant.nominal_thrust_N,
        "max_thrust_N": cfg.plant.max_thrust_N,
    }

    def handler(name: str, payload: bytes, authenticated: bool) -> bytes:
        return json.dumps(
            {
                "command": name,
                "accepted": False,
                "mode": "REPLAY",
                "reason": "this is a replay of a log: commands do not act",
            }
        ).encode()

    server = CommandServer(
        session,
        cfg.rig.id,
        handler,
        lambda: status,
        require_auth=False,
        rate_limit_hz=cfg.bus.command_rate_limit_hz,
    )
    threading.Thread(target=control_from, args=(sys.stdin, state), daemon=True).start()
    try:
        playback.publish = pub.put
        return playback.run()
    finally:
        for closer in (getattr(server, "close", None), pub.close, session.close):
            if callable(closer):
                with contextlib.suppress(Exception):
                    closer()
