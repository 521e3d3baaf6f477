"""Work for the other core: a function run in a forked child, its bytes handed back.

The compiled re-run of a JSON log (rig/replay.py) has two cores and one process: a forked
child decodes the logged commands while the parent reads the rest. The child writes its
bytes into a temporary file as soon as they are ready (through a pipe it would wait for the
parent to read, which happens only once the parent's own part is done); the parent maps the
file. Without fork, or when the child fails, :meth:`Forked.result` says so and the caller does
that part itself.
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import tempfile
from collections.abc import Callable
from typing import IO, TypeVar

T = TypeVar("T")


class Forked:
    """``make()`` in a forked child (started here); :meth:`result` parses what it wrote."""

    def __init__(self, make: Callable[[], bytes]) -> None:
        self.pid: int | None = None
        self.file: IO[bytes] | None = None
        if not hasattr(os, "fork"):
            return
        self.file = tempfile.TemporaryFile(prefix="flowrig-forked-")  # noqa: SIM115 (close())
        fd = self.file.fileno()
        try:
            pid = os.fork()
        except OSError:
            self.close()
            return
        if pid == 0:  # the child: compute, write, leave without cleanup
            code = 1
            try:
                gc.disable()  # short-lived, and its objects hold no cycles
                data = memoryview(make())
                pos = 0
                while pos < len(data):
                    pos += os.pwrite(fd, data[pos:], pos)
                code = 0
            finally:
                os._exit(code)
        self.pid = pid

    def result(self, parse: Callable[[memoryview], T | None]) -> T | None:
        """``parse`` of the child's bytes (a read-only view of them, which the result may
        keep); None if there was no child, it failed, or ``parse`` found them incomplete.
        Waits for the child."""
        got: T | None = None
        if self.pid is not None and self.file is not None:
            pid, self.pid = self.pid, None
            try:
                _pid, status = os.waitpid(pid, 0)
            except ChildProcessError:
                status = 1
            fd = self.file.fileno()
            size = os.fstat(fd).st_size
            if status == 0 and size:
                # Not closed here: what parse returns may keep views of the mapping, which
                # is unmapped when the last of them goes.
                got = parse(memoryview(mmap.mmap(fd, size, access=mmap.ACCESS_READ)))
        self.close()
        return got

    def close(self) -> None:
        if self.pid is not None:
            pid, self.pid = self.pid, None
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        if self.file is not None:
            self.file.close()
            self.file = None


__all__ = ["Forked"]
