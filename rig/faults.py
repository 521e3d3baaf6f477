"""Faults and gusts injected into a lockstep dry run, from a scenario's ``[[fault]]`` schedule
or a ``fault`` / ``gust`` command, acting on the wire twins (and the simulated wind).

=============  ==========================  =============================================
device         kind                        effect (``value``)
=============  ==========================  =============================================
imu            drop                        drop frames with probability ``value``
imu            corrupt                     flip a bit in frames (CRC fails), probability
imu            garbage                     random bytes on the line, probability per tick
imu            truncate                    cut frames short, probability
imu            stuck                       repeat the last sample
imu            latency                     hold frames back ``value`` IMU periods
imu            disconnect                  pull the cable (the port vanishes)
imu            silent                      the sensor stops answering and streaming
probes         drop | corrupt | stuck |    every probe node (``probe:<name>``: one node);
probe:<name>   silent | latency            probability or steps as for the IMU
escs           drop | corrupt | stuck |    every ESC node's telemetry (commands still
               silent | latency            reach the ESCs); ``esc:<index>``: one ESC
esc:<index>    errors                      the error counter rises ``value`` per status
bus            bus_off                     the twin side leaves the CAN bus
loop           overrun                     each tick's command leaves ``value`` ms late
loop           exception                   the controller raises (a software fault)
stand          kick                        ``value`` rad/s added to Ω about body x
                                           (a knock that throws the stand off level)
=============  ==========================  =============================================

Each fault lasts ``duration_s`` (inf: to the end of the run) and is then undone (a kick is
instantaneous).

A lockstep loop runs on the simulated clock, so its compute time is zero: ``loop overrun``
adds ``value`` ms to the measured compute time of each tick (the simulated timeline itself is
not moved, so the run stays deterministic) and the supervisor counts the overruns as it would
on the stand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from rig.errors import CommandRejected

_IMU_KINDS = {"drop", "corrupt", "garbage", "truncate", "stuck", "latency", "disconnect", "silent"}
_NODE_KINDS = {"drop", "corrupt", "stuck", "silent", "latency"}
_ESC_KINDS = _NODE_KINDS | {"errors"}
_LOOP_KINDS = {"overrun", "exception"}


class InjectedFault(RuntimeError):
    """The exception a ``loop exception`` fault raises inside the controller."""


@dataclass(slots=True)
class _Active:
    t_end_s: float
    undo: Any


class FaultInjector:
    """Applies faults to :class:`drivers.twins.WireTwins` at the right simulated times."""

    def __init__(self, twins: Any, probe_names: list[str], stand: Any) -> None:
        self.twins = twins
        self.probe_names = probe_names
        self.stand = stand
        self._active: list[_Active] = []
        self.log: list[str] = []
        self.loop: Any = None
        """The :class:`rig.runtime.Loop` (for ``loop`` faults); set by the dry run."""

    def apply(self, t_s: float, device: str, kind: str, value: float, duration_s: float) -> str:
        undo = self._start(device, kind, value)
        self._active.append(
            _Active(t_s + duration_s if math.isfinite(duration_s) else math.inf, undo)
        )
        what = f"fault {kind} on {device} ({value:g}) for {duration_s:g} s"
        self.log.append(f"{t_s:.3f} {what}")
        return what

    def step(self, t_s: float) -> None:
        """Undo the faults whose time is up."""
        keep = []
        for a in self._active:
            if t_s >= a.t_end_s:
                a.undo()
            else:
                keep.append(a)
        self._active = keep

    def _nodes(self, device: str) -> list[Any]:
        tw = self.twins
        if device == "probes":
            return list(tw.air_nodes)
        if device == "escs":
            return list(tw.esc_nodes)
        if device.startswith("esc:"):
            idx = device.partition(":")[2]
            nodes = [n for n in tw.esc_nodes if str(n.esc_index) == idx]
            if not nodes:
                raise CommandRejected(f"fault: no ESC with index {idx!r}; indices are 0..3")
            return nodes
        name = device.partition(":")[2]
        if name not in self.probe_names:
            raise CommandRejected(
                f"fault: no probe named {name!r}; probes: {', '.join(self.probe_names)}"
            )
        return [tw.air_nodes[self.probe_names.index(name)]]

    def _start(self, device: str, kind: str, value: float) -> Any:
        tw = self.twins
        if device == "imu":
            if kind not in _IMU_KINDS:
                raise CommandRejected(
                    f"fault: imu kinds are {', '.join(sorted(_IMU_KINDS))}; got {kind!r}"
                )
            if kind in ("disconnect", "silent"):
                tw.disconnect_imu("unplug" if kind == "disconnect" else "silent")
                return lambda: tw.reconnect_imu()
            f = tw.imu_faults
            if f is None:
                raise CommandRejected("fault: the IMU is not a wire twin in this run")
            attr = {
                "drop": "drop_probability",
                "corrupt": "corrupt_probability",
                "garbage": "garbage_probability",
                "truncate": "truncate_probability",
                "stuck": "stuck",
                "latency": "latency_ticks",
            }[kind]
            old = getattr(f, attr)
            new: Any = (
                True if kind == "stuck" else int(value) if kind == "latency" else float(value)
            )
            try:
                setattr(f, attr, new)
            except ValueError as err:
                raise CommandRejected(f"fault: {err}") from None
            return lambda: setattr(f, attr, old)
        if device == "bus":
            if kind != "bus_off":
                raise CommandRejected(f"fault: bus kinds are bus_off; got {kind!r}")
            tw.bus_off_for(value if value > 0 else 0.5)
            return lambda: None
        if device == "loop":
            return self._loop_fault(kind, value)
        if device == "stand":
            if kind != "kick":
                raise CommandRejected(f"fault: stand kinds are kick; got {kind!r}")
            if not (math.isfinite(value) and abs(value) <= 100.0):
                raise CommandRejected(f"fault: a kick is at most 100 rad/s, got {value!r}")
            self.stand.state.omega[0] += value
            return lambda: None
        if device in ("probes", "escs") or device.startswith(("probe:", "esc:")):
            kinds = _ESC_KINDS if device.startswith("esc") else _NODE_KINDS
            if kind not in kinds:
                raise CommandRejected(
                    f"fault: {device} kinds are {', '.join(sorted(kinds))}; got {kind!r}"
                )
            nodes = self._nodes(device)
            if not nodes:
                raise CommandRejected(f"fault: {device} are not wire twins in this run")
            attr = {
                "drop": "drop_probability",
                "corrupt": "corrupt_probability",
                "stuck": "stuck",
                "silent": "silent",
                "latency": "latency_steps",
                "errors": "errors_per_status",
            }[kind]
            olds = [getattr(n.faults, attr) for n in nodes]
            new = (
                True
                if kind in ("stuck", "silent")
                else int(value)
                if kind in ("latency", "errors")
                else float(value)
            )
            try:
                for n in nodes:
                    setattr(n.faults, attr, new)
            except ValueError as err:
                raise CommandRejected(f"fault: {err}") from None

            def undo() -> None:
                for n, o in zip(nodes, olds, strict=True):
                    setattr(n.faults, attr, o)

            return undo
        raise CommandRejected(
            f"fault: unknown device {device!r}; valid: imu, probes, probe:<name>, escs,"
            " esc:<index>, bus, loop, stand"
        )

    def _loop_fault(self, kind: str, value: float) -> Any:
        loop = self.loop
        if loop is None:
            raise CommandRejected("fault: loop faults need the dry run's loop")
        if kind not in _LOOP_KINDS:
            raise CommandRejected(
                f"fault: loop kinds are {', '.join(sorted(_LOOP_KINDS))}; got {kind!r}"
            )
        if kind == "overrun":
            if not (math.isfinite(value) and 0.0 < value <= 1000.0):
                raise CommandRejected(f"fault: overrun is 0..1000 ms, got {value!r}")
            extra_ns = round(value * 1e6)

            def hook() -> int:
                return extra_ns

        else:

            def hook() -> int:
                raise InjectedFault("injected controller fault")

        old = loop.fault_hook
        loop.fault_hook = hook

        def undo() -> None:
            loop.fault_hook = old

        return undo
