"""Immutable value records for the per-tick path, without the cost of frozen dataclasses.

A frozen dataclass sets each field in ``__init__`` through ``object.__setattr__``: here
(CPython 3.11) that is about 200 ns a field, 3.2 us to build a 16-field message, against
0.29 us for the same class unfrozen (``timeit``). A tick builds a dozen such records (the
sample, the control output, the watch, the messages), which made frozen-dataclass
construction the largest single cost of a lockstep tick under a sampling profiler (about
10 %).

:func:`record` makes a slots dataclass that type checkers treat as frozen (PEP 681
``frozen_default``: mypy reports any assignment to a field, and CI runs mypy), is built at
the speed of a plain one, and hashes and compares by value as a frozen one does. At run time
an assignment is not stopped: the guarantee is the type checker's.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar, dataclass_transform

T = TypeVar("T")

__all__ = ["record"]


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field,))
def record(cls: type[T]) -> type[T]:
    """``@dataclass(frozen=True, slots=True)`` as the type checker sees it; unfrozen at run
    time (slots, ``__eq__`` and a value ``__hash__`` kept)."""
    return dataclasses.dataclass(slots=True, unsafe_hash=True)(cls)
