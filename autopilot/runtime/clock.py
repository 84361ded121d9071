"""Clocks for the control loop: real monotonic time onboard, simulated time in experiments/tests.

The loop only ever talks to a `Clock`, so the same loop code runs in real time on the ship and
faster than real time (no sleeping at all) on a `SimulatedClock`.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float:
        """Monotonic time in seconds (arbitrary epoch)."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at (or as soon as possible after) time `t_s`; return at once if it has passed."""
        ...

    def wait_event_until(self, event: threading.Event, t_s: float) -> bool:
        """Return when `event` is set (True) or at time `t_s` (False), whichever comes first."""
        ...


class MonotonicClock:
    """Real time from `time.monotonic` (CLOCK_MONOTONIC: never jumps with NTP/wall-clock changes).

    `sleep_until` sleeps with `time.sleep` until `spin_s` before the deadline, then yields in a
    loop until the deadline. Since the coarse sleep never returns early, the spin lasts at most
    `spin_s` per call, so it cannot burn a core. Spinning with `os.sched_yield` releases the GIL
    and the CPU to other ready threads. `spin_s=0` disables the spin (pure sleep).
    """

    def __init__(self, spin_s: float = 0.0005):
        # 0.5 ms: time.sleep alone wakes ~0.15 ms late (median, 2-core VM: timer slack plus
        # wake-up); the spin takes the median to ~0 and usually the p99 down too, for a few %
        # of one core at 100-200 Hz. Measured, not guessed: see the runtime PR notes.
        if not 0.0 <= spin_s <= 0.002:
            raise ValueError(f"spin_s must be in [0, 0.002] s, got {spin_s}")
        self.spin_s = spin_s

    def now_s(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        remaining_s = t_s - time.monotonic()
        if remaining_s > self.spin_s:
            # Python 3.11 sleeps with clock_nanosleep on CLOCK_MONOTONIC; signals are retried.
            time.sleep(remaining_s - self.spin_s)
        while time.monotonic() < t_s:
            os.sched_yield()

    def wait_event_until(self, event: threading.Event, t_s: float) -> bool:
        """Event.wait for the coarse part (woken by the setter's thread, not a poll), then the
        same spin as sleep_until, watching the event, so a timeout is as punctual as a sleep."""
        remaining_s = t_s - time.monotonic()
        if remaining_s > self.spin_s and event.wait(remaining_s - self.spin_s):
            return True
        while time.monotonic() < t_s:
            if event.is_set():
                return True
            os.sched_yield()
        return event.is_set()


class SimulatedClock:
    """Simulated time: `sleep_until` jumps straight to the deadline, so loops run as fast as the
    CPU allows and are fully deterministic. Time never goes backwards."""

    def __init__(self, start_s: float = 0.0):
        self._t_s = float(start_s)

    def now_s(self) -> float:
        return self._t_s

    def sleep_until(self, t_s: float) -> None:
        if t_s > self._t_s:
            self._t_s = t_s

    def wait_event_until(self, event: threading.Event, t_s: float) -> bool:
        """No other thread runs on simulated time: a set event returns at once, else time jumps
        to t_s (so a loop without real sensors keeps its grid, deterministically)."""
        if event.is_set():
            return True
        self.sleep_until(t_s)
        return False

    def advance(self, dt_s: float) -> None:
        """Let simulated time pass, e.g. a test callback simulating work that takes `dt_s`."""
        if dt_s < 0:
            raise ValueError(f"cannot advance a clock backwards (dt_s={dt_s})")
        self._t_s += dt_s
