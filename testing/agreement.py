"""Two implementations compared after every call of a long run, checked at its end in one array
operation per quantity: comparing each step as it came cost more than both filters together."""
from __future__ import annotations

import numpy as np


class Agreement:
    """Records (quantity, step, fast, reference) and checks them all relative to each quantity's own
    size with 1 as the floor (a covariance: relative to its largest entry)."""

    def __init__(self) -> None:
        self._rows: dict[str, tuple[list[int], list[np.ndarray], list[np.ndarray]]] = {}

    def add(self, what: str, step: int, fast, ref) -> None:
        steps, fasts, refs = self._rows.setdefault(what, ([], [], []))
        steps.append(step)
        fasts.append(np.array(fast, dtype=float).ravel())
        refs.append(np.array(ref, dtype=float).ravel())

    def steps(self, what: str) -> int:
        return len(self._rows.get(what, ((),))[0])

    def check(self, rtol: float) -> None:
        """AssertionError naming the first step and quantity beyond rtol (NaN counts as beyond)."""
        first: tuple[int, str, float] | None = None
        for what, (steps, fasts, refs) in self._rows.items():
            fast, ref = np.stack(fasts), np.stack(refs)
            if what == "covariance":
                scale = np.max(np.abs(ref), axis=1, keepdims=True)
            else:
                scale = np.maximum(np.abs(ref), 1.0)
            err = np.max(np.abs(fast - ref) / scale, axis=1)
            bad = np.flatnonzero(~(err <= rtol))
            if bad.size and (first is None or steps[bad[0]] < first[0]):
                first = (steps[bad[0]], what, float(err[bad[0]]))
        assert first is None, f"step {first[0]}: {first[1]} differs by {first[2]:.2e} (relative)"
