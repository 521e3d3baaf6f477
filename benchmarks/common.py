"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Timing:
    name: str
    n: int
    median_us: float
    p99_us: float
    per_s: float

    def line(self) -> str:
        return (
            f"{self.name:<44} median {self.median_us:9.2f} us   p99 {self.p99_us:9.2f} us"
            f"   {self.per_s:12,.0f} /s"
        )


def time_call(name: str, fn: Callable[[], object], n: int = 2000, warmup: int = 200) -> Timing:
    """Time ``fn`` call by call (perf_counter_ns), after a warm-up."""
    for _ in range(warmup):
        fn()
    samples = []
    pc = time.perf_counter_ns
    for _ in range(n):
        t0 = pc()
        fn()
        samples.append((pc() - t0) / 1000.0)
    samples.sort()
    med = statistics.median(samples)
    return Timing(name, n, med, samples[int(0.99 * (n - 1))], 1e6 / (sum(samples) / n))


_REFERENCE_CODE = "s = 0\nfor i in range(3_000_000):\n    s += i\n"


def machine_reference_s() -> float:
    """Seconds for 10 million additions in a Python loop on module globals (what
    ``python3 -c "s=0\nfor i in range(10_000_000): s+=i"`` times; here the best of three
    runs of 3 million, scaled): how fast this machine runs Python just now. Figures taken
    minutes apart on a shared machine are comparable only with it beside them (on the slow
    days of sessions 11 and 12 that command took 1.8-2.8 s)."""
    code = compile(_REFERENCE_CODE, "<reference>", "exec")
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        exec(code, {})  # a fixed loop, timed
        best = min(best, time.perf_counter() - t)
    return best * 10 / 3


def quantile(xs: Sequence[float], q: float) -> float:
    """The ``q`` quantile of ``xs`` as the latency figures take it: the lower of the two
    values around it (sorted index ``int(q * (n - 1))``), NaN for none."""
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1)))] if s else float("nan")


@contextlib.contextmanager
def cpu_hog(on: bool = True) -> Iterator[None]:
    """One CPU-bound Python process beside the code inside (none unless ``on``)."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if on else None
    try:
        yield
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
