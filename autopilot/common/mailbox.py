"""Latest-value mailbox between threads (sensor drivers -> control loop, loop -> telemetry).

No queue: a control loop wants the newest sample and its age, never a backlog. The state is one
immutable tuple `(value, t_s, count)` swapped by reference: readers take no lock at all (a
reference load is atomic in CPython, also free-threaded), so they can never block a writer;
writers take a tiny lock only so concurrent `put`s keep `count` exact.
"""
from __future__ import annotations

import math
import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    def __init__(self, on_put=None) -> None:
        self._slot: tuple[T | None, float | None, int] = (None, None, 0)
        self._write_lock = threading.Lock()
        self._on_put = on_put  # called with t_s after each put (a SampleTrigger's notify)

    def put(self, value: T, t_s: float) -> None:
        with self._write_lock:
            self._slot = (value, t_s, self._slot[2] + 1)
        if self._on_put is not None:
            self._on_put(t_s)

    def get(self) -> tuple[T | None, float | None]:
        """The latest value and the time it was put; (None, None) when empty."""
        value, t_s, _ = self._slot       # one load: value and time always belong together
        return value, t_s

    def age_s(self, now_s: float) -> float:
        t_s = self._slot[1]
        return math.inf if t_s is None else now_s - t_s

    @property
    def count(self) -> int:
        """Puts since creation. Not reset by `clear`, so a reader can tell new data by a change."""
        return self._slot[2]

    def clear(self) -> None:
        with self._write_lock:
            self._slot = (None, None, self._slot[2])
