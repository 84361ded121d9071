"""Fixed-rate control loop with an ArduPilot-style schedule table.

ros2_control style: each tick sleeps to an absolute deadline `t_k = t0 + k / rate_hz`, then runs
the tasks due this tick in table order. Deadlines are computed from the tick index, never by
accumulating `t += period`, so there is no drift however long the loop runs. When a tick's work
ends after the next deadline (an overrun) the loop does not burst to catch up: it skips the missed
deadlines and resumes on the next future deadline of the same grid.

All timing goes through the injected `Clock`, so the loop runs unchanged on a `SimulatedClock`.

Sample-triggered ticks (PX4 runs its estimator on the sample's arrival; ArduPilot waits for the
IMU sample): with a `SampleTrigger` and a window W, tick k may start early, as soon as a sample
is notified within [t_k - W, t_k], instead of at t_k, once every other sensor that is due by its
own interval has delivered too (a fix and a heading from the same sensor step arrive a fraction
of a millisecond apart), waiting at most a gather time G for one that does not come. Only when
each tick starts moves: one tick per grid slot, the same tick indices, the same schedule table,
the same overrun rule. Lateness is measured from the tick's due time: for a triggered tick the
arrival of the last sample it waited for (or the end of the gather).

Phase lock (ArduPilot's loop is paced by its IMU): a sample can start only the tick whose window
it falls in, so samples that keep arriving just before a window opens wait for it, and samples
that keep arriving just after a deadline answer a tick late. When the samples' arrivals sit
steadily near a window's edge, the grid moves, by at most half a window, to put them in its
middle (`PhaseLock`). Tick indices, the schedule table and the overrun rule are unchanged;
the shift is counted.
"""
from __future__ import annotations

import math
import threading
from collections import deque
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
    phase_shifts: int = 0        # grid shifts by the PhaseLock
    phase_shift_total_s: float = 0.0
    overruns: int = 0            # ticks whose work ended after the next deadline
    skipped_ticks: int = 0       # deadlines skipped to realign after overruns
    work_max_s: float = 0.0
    work_total_s: float = 0.0
    # The longest from one tick's start to the next's, within a run: a stall however it came (a
    # late wake, or a long tick and the deadlines it skipped, which lateness alone does not show).
    start_gap_max_s: float = 0.0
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
            "phase_shifts": self.phase_shifts,
            "phase_shift_ms_total": self.phase_shift_total_s * 1e3,
            "overruns": self.overruns,
            "overrun_fraction": self.overruns / self.ticks if self.ticks else 0.0,
            "skipped_ticks": self.skipped_ticks,
            "lateness_ms_p50": self.lateness_quantile_s(0.50) * ms,
            "lateness_ms_p99": self.lateness_quantile_s(0.99) * ms,
            "lateness_ms_max": self.lateness_max_s * ms if self.ticks else math.nan,
            "lateness_ms_mean": self.lateness.mean_s() * ms,
            "work_ms_max": self.work_max_s * ms,
            "start_gap_ms_max": self.start_gap_max_s * ms,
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
                 f"max {s['work_ms_max']:.3f}; longest gap between tick starts {s['start_gap_ms_max']:.3f} ms",
                 f"{'task':<16}{'rate_Hz':>9}{'budget_ms':>11}{'runs':>10}{'overruns':>10}"
                 f"{'errors':>8}{'mean_ms':>9}{'max_ms':>9}"]
        for t in self.tasks:
            lines.append(f"{t.name:<16}{t.rate_hz:>9g}{t.budget_s * 1e3:>11.3f}{t.runs:>10}"
                         f"{t.overruns:>10}{t.errors:>8}{t.mean_duration_s * 1e3:>9.3f}"
                         f"{t.max_duration_s * 1e3:>9.3f}")
        return "\n".join(lines)


class _Arrivals:
    """One sensor's arrivals: the latest, whether a tick has read it, its recent intervals."""

    __slots__ = ("latest_s", "fresh", "intervals_s")

    def __init__(self) -> None:
        self.latest_s: float | None = None
        self.fresh = False
        self.intervals_s: deque[float] = deque(maxlen=3)

    def interval_s(self) -> float | None:
        """Its typical interval (median of the last three), None before two arrivals."""
        n = len(self.intervals_s)
        return None if n == 0 else sorted(self.intervals_s)[n // 2]


class SampleTrigger:
    """Fresh samples' arrivals, for the loop to start its tick on. Each sensor notifies through
    its own `notifier(name)` (`notify(t_s)` is one unnamed sensor), from any thread, t_s on the
    loop's clock. The loop asks two things (FixedRateLoop._wait):

    - `gather_end_s`: may a tick start on what has arrived, and by when must it have started? A
      sample that came before the window opened (after the last tick had read its mailbox) does
      not start the tick when its sensor's next sample is due within the window: that one will
      supersede it, and starting on the old one would start every later tick on a sample one
      step old (measured: 4.7 ms from stamp to command instead of 2, once the phase slipped).
    - `complete`: has every sensor that is due by its own interval delivered? Then the tick
      starts at once; the gather time is only the longest wait for one that does not come.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.notified = 0
        self._lock = threading.Lock()
        self._sensors: dict[str, _Arrivals] = {}
        self.notify = self.notifier("sample")  # one sensor with no name

    def notifier(self, sensor: str) -> Callable[[float], None]:
        arrivals = self._sensors.setdefault(sensor, _Arrivals())

        def notify(t_s: float) -> None:
            with self._lock:
                if arrivals.latest_s is not None and t_s > arrivals.latest_s:
                    arrivals.intervals_s.append(t_s - arrivals.latest_s)
                arrivals.latest_s, arrivals.fresh = t_s, True
                self.notified += 1
            self.event.set()

        return notify

    def gather_end_s(self, opens_s: float, deadline_s: float, gather_s: float) -> float | None:
        """The latest time the tick may start on the fresh samples (at most the deadline), or
        None if none of them starts it."""
        first_s = None
        with self._lock:
            for a in self._sensors.values():
                if not a.fresh:
                    continue
                interval_s = a.interval_s()
                if (a.latest_s < opens_s - gather_s and interval_s is not None
                        and a.latest_s + interval_s <= deadline_s):
                    continue  # a left-over whose successor is due within the window
                if first_s is None or a.latest_s < first_s:
                    first_s = a.latest_s
        if first_s is None:
            return None
        return min(max(opens_s, first_s + gather_s), deadline_s)

    def complete(self, now_s: float, period_s: float) -> float | None:
        """None while a sensor is due, else the arrival of the latest fresh sample (-inf with
        none). A sensor is due once all but a quarter of its interval (at most half a loop
        period) has passed since its latest sample, fresh or not, and no longer once it has
        been silent for two intervals: a dead sensor must not hold up every tick."""
        last_s = -math.inf
        with self._lock:
            for a in self._sensors.values():
                interval_s = a.interval_s()
                if interval_s is not None:
                    elapsed_s = now_s - a.latest_s
                    if interval_s - min(0.25 * interval_s, 0.5 * period_s) <= elapsed_s <= 2.0 * interval_s:
                        return None
                if a.fresh and a.latest_s > last_s:
                    last_s = a.latest_s
        return last_s

    def earliest_fresh_s(self) -> float | None:
        """The arrival of the oldest sample the tick is about to read, None with none."""
        with self._lock:
            fresh = [a.latest_s for a in self._sensors.values() if a.fresh]
        return min(fresh) if fresh else None

    def consume(self) -> None:
        """The tick reads its mailboxes now: what has arrived is no longer fresh."""
        with self._lock:
            self.event.clear()
            for a in self._sensors.values():
                a.fresh = False


class PhaseLock:
    """Where the samples arrive in the trigger window, and when to move the grid to them.

    Each tick that reads a fresh sample gives its lead: its deadline minus that sample's arrival
    (W for an arrival as the window of width W opens, 0 at the deadline, above W for one left
    over from before the window). Once `STEADY` leads in a row lie within `W / 4` of each other
    and not all inside the middle half of the window, the grid moves by their median minus W / 2,
    so that later arrivals land mid-window. Arrivals from sensors of different phases spread
    wider than that and never move it. Pure: the loop applies the shift to its grid."""

    STEADY = 8

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._leads_s: deque[float] = deque(maxlen=self.STEADY)

    def observe(self, lead_s: float) -> float:
        """Record one tick's lead; the shift to add to the grid's deadlines (0.0: none)."""
        leads, w = self._leads_s, self.window_s
        leads.append(lead_s)
        if len(leads) < self.STEADY or max(leads) - min(leads) > 0.25 * w:
            return 0.0
        if all(0.25 * w <= x <= 0.75 * w for x in leads):
            leads.clear()  # in the middle: look again afresh
            return 0.0
        median_s = sorted(leads)[self.STEADY // 2]
        leads.clear()
        # Positive lead beyond the middle: the deadlines come too late after the arrivals.
        return -min(median_s - 0.5 * w, 0.5 * w) if median_s > 0.5 * w else 0.5 * w - median_s


class FixedRateLoop:
    """Runs `tasks` at rates dividing `rate_hz` against absolute deadlines on `clock`."""

    def __init__(self, clock: Clock, rate_hz: float, tasks: list[Task],
                 stop_event: threading.Event | None = None, fail_fast: bool = False,
                 trigger: SampleTrigger | None = None, trigger_window_s: float = 0.0,
                 trigger_gather_s: float = 0.0, phase_lock: bool = False):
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
        self.phase_lock = PhaseLock(trigger_window_s) if phase_lock and self.trigger is not None else None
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
        self.period_s = 1.0 / rate_hz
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
        last_wake_s = None
        while not stop.is_set():
            deadline_s = t0_s + k / rate_hz      # from k, not accumulated: no drift
            if (until_s is not None and deadline_s >= until_s) or \
               (max_ticks is not None and ticks >= max_ticks):
                break
            due_s, shift_s = self._wait(deadline_s)
            if stop.is_set():                    # set while we slept: stop within one period
                break
            if shift_s:                          # from the next deadline on, as if t0 had been there
                t0_s += shift_s
                stats.phase_shifts += 1
                stats.phase_shift_total_s += shift_s
            self.due_s = due_s                   # this tick's due time, for the flight log's lateness
            wake_s = t_s = clock.now_s()
            if last_wake_s is not None and wake_s - last_wake_s > stats.start_gap_max_s:
                stats.start_gap_max_s = wake_s - last_wake_s
            last_wake_s = wake_s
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

    def _wait(self, deadline_s: float) -> tuple[float, float]:
        """Sleep to the deadline, or start early on samples within the window; the due time,
        and the shift the phase lock asks of the grid."""
        clock, trigger = self.clock, self.trigger
        if trigger is None:
            clock.sleep_until(deadline_s)
            return deadline_s, 0.0
        opens_s = deadline_s - self.trigger_window_s
        clock.sleep_until(opens_s)
        # Re-armed before each look, so an arrival during the look wakes the next wait.
        while clock.wait_event_until(trigger.event, deadline_s):
            trigger.event.clear()
            end_s = trigger.gather_end_s(opens_s, deadline_s, self.trigger_gather_s)
            if end_s is None:
                continue
            # Gather: until every due sensor has delivered, or end_s.
            due_s = trigger.complete(clock.now_s(), self.period_s)
            while due_s is None and clock.wait_event_until(trigger.event, end_s):
                trigger.event.clear()
                due_s = trigger.complete(clock.now_s(), self.period_s)
            due_s = end_s if due_s is None else min(max(opens_s, due_s), end_s)
            clock.sleep_until(due_s)
            if due_s >= deadline_s:
                break  # no earlier than the grid: not a triggered tick
            shift_s = self._read(deadline_s)
            self.stats.triggered_ticks += 1
            return due_s, shift_s
        return deadline_s, self._read(deadline_s)

    def _read(self, deadline_s: float) -> float:
        """The tick reads its samples: the phase lock sees their lead; its shift of the grid."""
        trigger, lock = self.trigger, self.phase_lock
        arrival_s = trigger.earliest_fresh_s() if lock is not None else None
        trigger.consume()
        return 0.0 if arrival_s is None else lock.observe(deadline_s - arrival_s)


def divisor_rate(rate_hz: float, loop_hz: float) -> float:
    """The rate nearest rate_hz, at most loop_hz, that divides the loop rate: a task can only
    run every k-th tick."""
    return loop_hz / max(1, round(loop_hz / rate_hz))
