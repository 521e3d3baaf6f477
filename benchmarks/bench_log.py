"""Log payloads, JSON against CDR (``log.encoding``), side by side in one run: the same lockstep
run logged both ways (size, payload bytes), the I/O process's encoding of a message from its
values, decoding a whole topic, reading every message, and the report's reading of the log."""

from __future__ import annotations

import asyncio
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from benchmarks.common import time_call
from rig.cdr import LAYOUTS
from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.iosink import _wire_class
from rig.logio import iter_messages
from rig.messages import ControlMsg, ImuMsg, StateMsg


def _logs(duration_s: float, tmp: Path) -> dict[str, tuple[Path, float]]:
    """The default configuration's lockstep run, logged as JSON and as CDR: (log, wall s)."""
    out = {}
    for enc in ("json", "cdr"):
        cfg = RigConfig()
        cfg = replace(cfg, log=replace(cfg.log, encoding=enc))
        log = tmp / f"{enc}.mcap"
        t = time.perf_counter()
        asyncio.run(run_lockstep(cfg, duration_s, log))
        out[enc] = (log, time.perf_counter() - t)
    return out


def _payloads(log: Path, topics: set[str]) -> dict[str, list[bytes]]:
    from mcap.reader import make_reader

    got: dict[str, list[bytes]] = {t: [] for t in topics}
    with log.open("rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(topics=sorted(topics)):
            got[ch.topic].append(m.data)
    return got


def _json_encoder(cls: type[Any], values: tuple[Any, ...]) -> Callable[[], bytes]:
    wire = _wire_class(cls)
    enc = msgspec.json.Encoder().encode
    return lambda: enc(wire(*values))


def _cdr_encoder(cls: type[Any], values: tuple[Any, ...]) -> Callable[[], bytes]:
    enc = LAYOUTS[cls].encode
    return lambda: enc(values)


def _each(logs: dict[str, tuple[Path, float]], fn: Callable[[Path], object]) -> dict[str, float]:
    """The wall time of ``fn`` on each log, by encoding."""
    walls = {}
    for enc, (log, _w) in logs.items():
        t = time.perf_counter()
        fn(log)
        walls[enc] = time.perf_counter() - t
    return walls


def _ratio(a: float, b: float) -> str:
    return f"{a / b:5.2f}x" if b > 0 else "  inf"


def run(duration_s: float = 10.0) -> list[str]:
    tmp = Path(tempfile.mkdtemp(prefix="flowrig-bench-log-"))
    logs = _logs(duration_s, tmp)
    lines = []
    (jl, jw), (cl, cw) = logs["json"], logs["cdr"]
    js, cs = jl.stat().st_size, cl.stat().st_size
    lines.append(
        f"{duration_s:g} s lockstep run, file: JSON {js / 1e6:6.2f} MB, CDR {cs / 1e6:6.2f} MB"
        f"  (CDR/JSON {cs / js:4.2f}); run with its log: {jw:5.2f} s / {cw:5.2f} s"
    )
    topics = {"imu", "state", "control", "wind", "probes", "esc", "loop"}
    pj, pc = _payloads(jl, topics), _payloads(cl, topics)
    bj = sum(len(p) for v in pj.values() for p in v)
    bc = sum(len(p) for v in pc.values() for p in v)
    lines.append(
        f"payloads of the 7 high-rate topics: JSON {bj / 1e6:6.2f} MB, CDR {bc / 1e6:6.2f} MB"
        f"  (CDR/JSON {bc / bj:4.2f})"
    )
    # The I/O process's encoding of one message from the values the loop sent (rig.iosink).
    for cls, topic in ((StateMsg, "state"), (ControlMsg, "control"), (ImuMsg, "imu")):
        lay = LAYOUTS[cls]
        values = tuple(getattr(lay.decode(pc[topic][len(pc[topic]) // 2]), n) for n in lay.order)
        tj = time_call(f"{topic} JSON", _json_encoder(cls, values), n=20000)
        tc = time_call(f"{topic} CDR", _cdr_encoder(cls, values), n=20000)
        lines.append(
            f"encode one {topic:<8} message: JSON {tj.median_us:6.2f} us,"
            f" CDR {tc.median_us:6.2f} us  (JSON/CDR {_ratio(tj.median_us, tc.median_us)})"
        )
    # A whole topic decoded at once: msgspec's JSON array decode against the CDR columns.
    for topic, cls in (("control", ControlMsg), ("state", StateMsg)):
        lay = LAYOUTS[cls]
        arr = b"[" + b",".join(pj[topic]) + b"]"
        t = time.perf_counter()
        for _ in range(5):
            msgspec.json.decode(arr)
        dj = (time.perf_counter() - t) / 5
        raw = b"".join(pc[topic])
        lengths = np.array([len(p) for p in pc[topic]], dtype=np.int64)
        starts = np.cumsum(lengths) - lengths
        data = np.frombuffer(raw, dtype=np.uint8)
        t = time.perf_counter()
        for _ in range(5):
            lay.decode_columns(data, starts, starts + lengths)
        dc = (time.perf_counter() - t) / 5
        lines.append(
            f"decode all {len(lengths)} {topic} messages: JSON {dj * 1e3:7.2f} ms,"
            f" CDR columns {dc * 1e3:7.2f} ms  (JSON/CDR {_ratio(dj, dc)})"
        )
    # Every message, as rig.logio.iter_messages yields them (CDR decoded to JSON values), and
    # the report's reading of the log.
    from rig.report import load_run

    walls = _each(logs, lambda log: sum(1 for _ in iter_messages(log)))
    n = sum(1 for _ in iter_messages(jl))
    lines.append(
        f"iter_messages over all {n} messages: JSON {walls['json']:5.2f} s, CDR"
        f" {walls['cdr']:5.2f} s  (CDR/JSON {walls['cdr'] / walls['json']:4.2f})"
    )
    got = _each(logs, load_run)
    lines.append(
        f"report's reading of the log (load_run): JSON {got['json']:5.2f} s, CDR"
        f" {got['cdr']:5.2f} s  (CDR/JSON {got['cdr'] / got['json']:4.2f})"
    )
    return lines
