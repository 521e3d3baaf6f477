"""Run every benchmark and print its figures: `python -m benchmarks [NAME ...]`."""

from __future__ import annotations

import importlib
import platform
import sys
import time

SUITES = {
    "loop": "benchmarks.bench_loop",
    "log": "benchmarks.bench_log",
    "bus": "benchmarks.bench_bus",
    "sim": "benchmarks.bench_sim",
    "core": "benchmarks.bench_core",
    "drivers": "benchmarks.bench_drivers",
    "latency": "benchmarks.bench_latency",
}


def main(argv: list[str]) -> int:
    names = argv or list(SUITES)
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; valid: {', '.join(SUITES)}", file=sys.stderr)
        return 2
    print(
        f"flowrig benchmarks on {platform.python_implementation()} {platform.python_version()}, "
        f"{platform.machine()}, {time.strftime('%Y-%m-%d %H:%M')}"
    )
    print(_reference("before"))
    for name in names:
        print(f"\n== {name}")
        mod = importlib.import_module(SUITES[name])
        for line in mod.run():
            print(line)
        print(_reference(f"after {name}"))
    return 0


def _reference(when: str) -> str:
    from benchmarks.common import machine_reference_s

    return f"machine reference ({when}): 10M Python additions in {machine_reference_s():.2f} s"


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
