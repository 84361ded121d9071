"""Fixed-rate control loop with an ArduPilot-style schedule table.

ros2_control style: each tick sleeps to an absolute deadline `t_k = t0 + k / rate_hz`, then runs
the tasks due this tick in table order. Deadlines are computed from the tick index, never by
accumulating `t += period`, so there is no drift however long the loop runs. When a tick's work
ends after the next deadline (an overrun) the loop does not burst to catch up: it skips the missed
deadlines and resumes on the next future deadline of the same grid.

All timing goes through the injected `Clock`, so the loop runs unchanged on a `SimulatedClock`.

Sample-triggered ticks (PX4 runs its estimator on the sample's arrival; ArduPilot waits for the
IMU sample): with a `SampleTrigger` and a window W, tick k may start early, as soon as a sample
is notified within [t_k - W, t_k], instead of at t_k, after a short gather time G for the
samples sent with it (a fix and a heading from the same sensor step arrive a fraction of a
millisecond apart). Only when each tick starts moves: one tick per grid slot, the same tick
indices, the same schedule table, the same overrun rule. Lateness is measured from the tick's
due time: the arrival plus G for a triggered tick.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Callable

from autopilot.common.histogram import DurationHistogram
from autopilot.runtime.clock import Clock

LATENESS_BIN_S = 10e-6       # histogram resolution: 10 us
LATENESS_RANGE_S = 50e-3     # 0-50 ms in bins; later wake-ups go into one overflow bin
_RATE_TOL = 1e-9             # relative tolerance for "task rate divides loop rate"


@dataclass
class Task:
    """One row of the schedule table. `callback(now_s)` gets the tick's wake-up time."""
    name: str
    rate_hz: float
    budget_s: float
    callback: Callable[[float], object]
    runs: int = 0
    overruns: int = 0            # runs whose duration exceeded budget_s
    errors: int = 0              # runs that raised
    last_error: str | None = None
    max_duration_s: float = 0.0
    total_duration_s: float = 0.0

    @property
    def mean_duration_s(self) -> float:
        return self.total_duration_s / self.runs if self.runs else 0.0


@dataclass
class LoopStats:
    """Loop counters and a fixed-bin lateness histogram (bounded memory for runs of any length)."""
    rate_hz: float
    tasks: list[Task]
    ticks: int = 0
    triggered_ticks: int = 0     # ticks started early by a sample (SampleTrigger)
    overruns: int = 0            # ticks whose work ended after the next deadline
    skipped_ticks: int = 0       # deadlines skipped to realign after overruns
    work_max_s: float = 0.0
    work_total_s: float = 0.0
    lateness: DurationHistogram = field(
        default_factory=lambda: DurationHistogram(LATENESS_BIN_S, LATENESS_RANGE_S), repr=False)

    def record_tick(self, lateness_s: float, work_s: float) -> None:
        self.ticks += 1
        self.lateness.record(lateness_s)
        self.work_total_s += work_s
        self.work_max_s = max(self.work_max_s, work_s)

    @property
    def lateness_max_s(self) -> float:
        return self.lateness.max_s

    def lateness_quantile_s(self, q: float) -> float:
        return self.lateness.quantile_s(q)

    def summary(self) -> dict:
        ms = 1e3
        return {
            "ticks": self.ticks,
            "triggered_ticks": self.triggered_ticks,
            "overruns": self.overruns,
            "overrun_fraction": self.overruns / self.ticks if self.ticks else 0.0,
            "skipped_ticks": self.skipped_ticks,
            "lateness_ms_p50": self.lateness_quantile_s(0.50) * ms,
            "lateness_ms_p99": self.lateness_quantile_s(0.99) * ms,
            "lateness_ms_max": self.lateness_max_s * ms if self.ticks else math.nan,
            "lateness_ms_mean": self.lateness.mean_s() * ms,
            "work_ms_max": self.work_max_s * ms,
            "work_ms_mean": self.work_total_s / self.ticks * ms if self.ticks else 0.0,
            "tasks": {t.name: {"runs": t.runs, "overruns": t.overruns, "errors": t.errors,
                               "max_ms": t.max_duration_s * ms, "mean_ms": t.mean_duration_s * ms,
                               "last_error": t.last_error}
                      for t in self.tasks},
        }

    def format_table(self) -> str:
        s = self.summary()
        lines = [f"loop {self.rate_hz:g} Hz: {s['ticks']} ticks, {s['overruns']} overruns "
                 f"({s['overrun_fraction']:.2%}), {s['skipped_ticks']} skipped; lateness ms "
                 f"p50 {s['lateness_ms_p50']:.3f} p99 {s['lateness_ms_p99']:.3f} "
                 f"max {s['lateness_ms_max']:.3f}; work ms mean {s['work_ms_mean']:.3f} "
                 f"max {s['work_ms_max']:.3f}",
                 f"{'task':<16}{'rate_Hz':>9}{'budget_ms':>11}{'runs':>10}{'overruns':>10}"
                 f"{'errors':>8}{'mean_ms':>9}{'max_ms':>9}"]
        for t in self.tasks:
            lines.append(f"{t.name:<16}{t.rate_hz:>9g}{t.budget_s * 1e3:>11.3f}{t.runs:>10}"
                         f"{t.overruns:>10}{t.errors:>8}{t.mean_duration_s * 1e3:>9.3f}"
                         f"{t.max_duration_s * 1e3:>9.3f}")
        return "\n".join(lines)


class SampleTrigger:
    """A fresh sample's arrival, for the loop to start its tick on. `notify(t_s)` may be called
    from any thread (a receive thread), t_s on the loop's clock."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._arrival_s: float | None = None
        self.notified = 0

    def notify(self, t_s: float) -> None:
        self._arrival_s = t_s
        self.notified += 1
        self.event.set()

    def take(self) -> float | None:
        """The latest arrival since the last take (None if none), and re-arm."""
        if not self.event.is_set():
            return None
        self.event.clear()
        return self._arrival_s


class FixedRateLoop:
    """Runs `tasks` at rates dividing `rate_hz` against absolute deadlines on `clock`."""

    def __init__(self, clock: Clock, rate_hz: float, tasks: list[Task],
                 stop_event: threading.Event | None = None, fail_fast: bool = False,
                 trigger: SampleTrigger | None = None, trigger_window_s: float = 0.0,
                 trigger_gather_s: float = 0.0):
        if not rate_hz > 0:
            raise ValueError(f"loop rate must be > 0 Hz, got {rate_hz}")
        if not 0.0 <= trigger_window_s <= 1.0 / rate_hz:
            raise ValueError(f"trigger window must be in [0, one period = {1.0 / rate_hz} s], "
                             f"got {trigger_window_s}")
        if not 0.0 <= trigger_gather_s <= trigger_window_s or (trigger_window_s == 0.0 and trigger_gather_s):
            raise ValueError(f"trigger gather time must be in [0, the window {trigger_window_s} s], "
                             f"got {trigger_gather_s}")
        self.trigger = trigger if trigger_window_s > 0.0 else None
        self.trigger_window_s = trigger_window_s
        self.trigger_gather_s = trigger_gather_s
        self._dividers = []      # task runs every `divider` ticks
        names = set()
        for t in tasks:
            if t.name in names:
                raise ValueError(f"task {t.name!r}: duplicate task name")
            names.add(t.name)
            if not 0 < t.rate_hz <= rate_hz:
                raise ValueError(f"task {t.name!r}: rate {t.rate_hz} Hz must be in (0, {rate_hz}] Hz")
            divider = rate_hz / t.rate_hz
            if abs(divider - round(divider)) > _RATE_TOL * divider:
                raise ValueError(f"task {t.name!r}: rate {t.rate_hz} Hz does not divide the "
                                 f"loop rate {rate_hz} Hz")
            if not t.budget_s > 0:
                raise ValueError(f"task {t.name!r}: budget must be > 0 s, got {t.budget_s}")
            self._dividers.append(round(divider))
        self.clock = clock
        self.rate_hz = rate_hz
        self.tasks = list(tasks)
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.fail_fast = fail_fast   # re-raise task exceptions (tests); onboard the supervisor decides
        self.stats = LoopStats(rate_hz, self.tasks)

    def stop(self) -> None:
        self.stop_event.set()

    def format_table(self) -> str:
        return self.stats.format_table()

    def run(self, max_ticks: int | None = None, until_s: float | None = None) -> LoopStats:
        """Run until the stop event is set, `max_ticks` ticks ran, or the next deadline is at or
        after `until_s` (clock time). The grid restarts at `clock.now_s()`; stats accumulate."""
        clock, rate_hz, stats, stop = self.clock, self.rate_hz, self.stats, self.stop_event
        t0_s = clock.now_s()
        # Next tick index at which each task is due. Kept per task (not `k % divider == 0`) so a
        # slow task whose slot fell in skipped ticks runs at the next tick instead of losing a run.
        next_due = [0] * len(self.tasks)
        k = ticks = 0
        while not stop.is_set():
            deadline_s = t0_s + k / rate_hz      # from k, not accumulated: no drift
            if (until_s is not None and deadline_s >= until_s) or \
               (max_ticks is not None and ticks >= max_ticks):
                break
            due_s = self._wait(deadline_s)
            if stop.is_set():                    # set while we slept: stop within one period
                break
            self.due_s = due_s                   # this tick's due time, for the flight log's lateness
            wake_s = t_s = clock.now_s()
            for i, task in enumerate(self.tasks):
                if k < next_due[i]:
                    continue
                next_due[i] = (k // self._dividers[i] + 1) * self._dividers[i]
                error = None
                try:
                    task.callback(wake_s)
                except Exception as exc:         # not BaseException: Ctrl-C still stops the loop
                    error = exc
                end_s = clock.now_s()
                duration_s, t_s = end_s - t_s, end_s
                task.runs += 1
                task.total_duration_s += duration_s
                task.max_duration_s = max(task.max_duration_s, duration_s)
                task.overruns += duration_s > task.budget_s
                if error is not None:
                    task.errors += 1
                    task.last_error = f"{type(error).__name__}: {error}"
                    if self.fail_fast:
                        raise error
            stats.record_tick(wake_s - due_s, t_s - wake_s)
            ticks += 1
            k += 1
            if t_s > t0_s + k / rate_hz:
                # Overrun: skip every deadline already passed rather than bursting through them.
                stats.overruns += 1
                # Start one below the estimate, then step up with the same formula as deadline_s,
                # so float rounding in floor() can neither skip a future deadline nor keep a past one.
                k_next = max(k, math.floor((t_s - t0_s) * rate_hz) - 1)
                while t0_s + k_next / rate_hz <= t_s:
                    k_next += 1
                stats.skipped_ticks += k_next - k
                k = k_next
        return stats

    def _wait(self, deadline_s: float) -> float:
        """Sleep to the deadline, or start early on a sample within the window; the due time."""
        clock, trigger = self.clock, self.trigger
        if trigger is None:
            clock.sleep_until(deadline_s)
            return deadline_s
        opens_s = deadline_s - self.trigger_window_s
        clock.sleep_until(opens_s)
        # A sample that came before the window opened (during the last tick) is still fresh.
        if clock.wait_event_until(trigger.event, deadline_s):
            arrival_s = trigger.take()
            if arrival_s is not None and clock.now_s() < deadline_s:
                self.stats.triggered_ticks += 1
                due_s = min(max(opens_s, min(arrival_s, clock.now_s())) + self.trigger_gather_s, deadline_s)
                clock.sleep_until(due_s)  # the rest of the step's samples, into their mailboxes
                trigger.take()            # (they need no tick of their own)
                return due_s
            return deadline_s
        trigger.take()
        return deadline_s


def divisor_rate(rate_hz: float, loop_hz: float) -> float:
    """The rate nearest rate_hz, at most loop_hz, that divides the loop rate: a task can only
    run every k-th tick."""
    return loop_hz / max(1, round(loop_hz / rate_hz))
