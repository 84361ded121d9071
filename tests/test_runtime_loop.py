"""Runtime tests: fixed-rate loop on a simulated clock (exact), a loose real-time smoke test, and
the latest-value mailbox. No timing assertions on real time: this machine is noisy."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from autopilot.runtime.clock import MonotonicClock, SimulatedClock
from autopilot.runtime.loop import LATENESS_BIN_S, FixedRateLoop, LoopStats, Task
from autopilot.common.mailbox import Mailbox


def recorder(times: list, clock: SimulatedClock | None = None, work_s=0.0):
    """A callback recording its `now_s`; `work_s` (float or callable(call index)) advances the
    simulated clock to simulate how long the task takes."""
    def callback(now_s):
        times.append(now_s)
        dt_s = work_s(len(times) - 1) if callable(work_s) else work_s
        if dt_s:
            clock.advance(dt_s)
    return callback


class LateClock(SimulatedClock):
    """Simulated clock waking `lateness_s[i]` after the i-th deadline."""
    def __init__(self, lateness_s):
        super().__init__()
        self.lateness_s, self.i = list(lateness_s), 0

    def sleep_until(self, t_s):
        super().sleep_until(t_s)
        self.advance(self.lateness_s[self.i % len(self.lateness_s)])
        self.i += 1


# --- simulated clock -------------------------------------------------------------------------

def test_simulated_clock_never_goes_backwards():
    clock = SimulatedClock(5.0)
    clock.sleep_until(7.0)
    clock.sleep_until(6.0)
    assert clock.now_s() == 7.0
    clock.advance(0.5)
    assert clock.now_s() == 7.5
    with pytest.raises(ValueError):
        clock.advance(-1.0)


def test_tasks_run_exact_counts_in_table_order():
    clock, order = SimulatedClock(), []
    times = {n: [] for n in ("fast", "mid", "slow")}
    def cb(name):
        rec = recorder(times[name])
        return lambda now_s: (order.append(name), rec(now_s))
    tasks = [Task("fast", 100, 1e-3, cb("fast")), Task("mid", 10, 1e-3, cb("mid")),
             Task("slow", 1, 1e-3, cb("slow"))]
    stats = FixedRateLoop(clock, 100, tasks).run(until_s=10.0)
    assert stats.ticks == 1000
    assert [t.runs for t in tasks] == [1000, 100, 10]
    assert [len(times[n]) for n in times] == [1000, 100, 10]
    assert times["slow"] == [float(s) for s in range(10)]
    assert times["mid"] == pytest.approx([k / 10 for k in range(100)], abs=1e-12)
    assert order[:4] == ["fast", "mid", "slow", "fast"]      # tick 0: table order, all due
    assert stats.overruns == stats.skipped_ticks == 0
    assert all(t.errors == 0 and t.overruns == 0 for t in tasks)


@pytest.mark.parametrize("rate_hz,start_s", [(100, 0.0), (200, 1234.5678)])
def test_deadlines_are_absolute_no_drift(rate_hz, start_s):
    clock, times = SimulatedClock(start_s), []
    n_ticks = 100_000
    FixedRateLoop(clock, rate_hz, [Task("t", rate_hz, 1e-3, recorder(times, clock, 1e-4))]
                  ).run(max_ticks=n_ticks)
    assert len(times) == n_ticks
    k = np.arange(n_ticks)
    # Every tick on the ideal grid; even with 0.1 ms of work per tick nothing accumulates.
    assert np.max(np.abs(np.array(times) - (start_s + k / rate_hz))) < 1e-9
    assert times[-1] == pytest.approx(start_s + (n_ticks - 1) / rate_hz, abs=1e-9)


def test_budget_overrun_without_tick_overrun():
    clock, times = SimulatedClock(), []
    tasks = [Task("heavy", 10, 2e-3, recorder(times, clock, 3e-3))]   # 3 ms > 2 ms budget < 10 ms
    stats = FixedRateLoop(clock, 100, tasks).run(until_s=1.0)
    assert tasks[0].runs == tasks[0].overruns == 10
    assert tasks[0].max_duration_s == pytest.approx(3e-3)
    assert tasks[0].mean_duration_s == pytest.approx(3e-3)
    assert stats.overruns == stats.skipped_ticks == 0 and stats.ticks == 100


def test_tick_overrun_skips_deadlines_and_realigns_to_grid():
    clock, fast, slow = SimulatedClock(), [], []
    # The slow task's 2nd run (tick 10, t = 0.10 s) takes 25 ms: work ends at 0.1255 s, past the
    # deadlines 0.11 and 0.12, so those two are skipped and the loop resumes at 0.13.
    tasks = [Task("fast", 100, 1e-3, recorder(fast, clock, 5e-4)),
             Task("slow", 10, 5e-3, recorder(slow, clock, lambda i: 25e-3 if i == 1 else 0.0))]
    stats = FixedRateLoop(clock, 100, tasks).run(until_s=1.0)
    assert stats.overruns == 1 and stats.skipped_ticks == 2
    assert stats.ticks == 98 and tasks[0].runs == 98
    assert tasks[1].overruns == 1 and tasks[1].max_duration_s == pytest.approx(25e-3)
    i = fast.index(0.1)
    assert fast[i + 1] == pytest.approx(0.13, abs=1e-12)           # no burst at 0.1255
    grid = np.array(fast) * 100
    assert np.max(np.abs(grid - np.round(grid))) < 1e-9           # still on the 10 ms grid
    assert np.all(np.diff(fast) > 9e-3)                           # never two ticks in a burst
    assert stats.work_max_s == pytest.approx(25.5e-3)
    # From the start at 0.10 to the next at 0.13; the lateness says nothing of it.
    assert stats.start_gap_max_s == pytest.approx(30e-3, abs=1e-12) and stats.lateness_max_s == 0.0
    assert stats.summary()["start_gap_ms_max"] == pytest.approx(30.0)


def test_the_longest_gap_between_tick_starts_counts_a_late_wake_and_resets_with_each_run():
    clock = LateClock([0.0] * 7 + [0.4] + [0.0] * 1000)  # the 8th wake 0.4 s late
    loop = FixedRateLoop(clock, 100, [Task("t", 100, 1e-3, recorder([]))])
    stats = loop.run(max_ticks=20)
    assert stats.start_gap_max_s == pytest.approx(0.41, abs=1e-9)  # 10 ms of grid, 400 ms late
    clock.advance(5.0)  # between runs: not a gap of the loop's
    loop.run(max_ticks=5)
    assert stats.start_gap_max_s == pytest.approx(0.41, abs=1e-9)
    assert "longest gap between tick starts 410.000 ms" in loop.format_table()


def test_task_slot_in_skipped_ticks_runs_at_next_tick():
    clock, fast, slow = SimulatedClock(), [], []
    # Tick 99 (t = 0.99) takes 15 ms, so the 1 Hz slot at t = 1.00 is skipped: the 1 Hz task runs
    # at the next tick (1.01) and then back on its own grid (2.00), neither lost nor doubled.
    tasks = [Task("fast", 100, 1e-3, recorder(fast, clock, lambda i: 15e-3 if i == 99 else 0.0)),
             Task("slow", 1, 1e-3, recorder(slow))]
    stats = FixedRateLoop(clock, 100, tasks).run(until_s=3.0)
    assert stats.skipped_ticks == 1 and stats.overruns == 1
    assert slow == pytest.approx([0.0, 1.01, 2.0], abs=1e-12)


def test_exceptions_are_counted_and_loop_keeps_running():
    clock, good = SimulatedClock(), []
    calls = []
    def flaky(now_s):
        calls.append(now_s)
        if len(calls) % 3 == 0:
            raise RuntimeError(f"bad sample {len(calls)}")
    tasks = [Task("flaky", 10, 1e-3, flaky), Task("good", 100, 1e-3, recorder(good))]
    stats = FixedRateLoop(clock, 100, tasks).run(until_s=1.0)
    assert tasks[0].runs == 10 and tasks[0].errors == 3
    assert tasks[0].last_error == "RuntimeError: bad sample 9"
    assert len(good) == 100 and stats.ticks == 100
    assert stats.summary()["tasks"]["flaky"]["errors"] == 3


def test_fail_fast_reraises():
    def boom(now_s):
        raise ZeroDivisionError("boom")
    task = Task("boom", 100, 1e-3, boom)
    with pytest.raises(ZeroDivisionError, match="boom"):
        FixedRateLoop(SimulatedClock(), 100, [task], fail_fast=True).run(max_ticks=10)
    assert task.errors == 1 and task.runs == 1


def test_stop_event_stops_loop():
    stop, clock, times = threading.Event(), SimulatedClock(), []
    def cb(now_s):
        times.append(now_s)
        if len(times) == 5:
            stop.set()
    loop = FixedRateLoop(clock, 100, [Task("t", 100, 1e-3, cb)], stop_event=stop)
    assert loop.run().ticks == 5                     # no max_ticks/until_s: only the event stops it
    assert clock.now_s() == pytest.approx(0.04)      # stopped before sleeping to the next deadline
    assert loop.run().ticks == 5                     # still set: returns at once
    stop.clear()
    loop.stop()
    assert loop.run().ticks == 5 and loop.stop_event is stop


def test_max_ticks_and_until_s():
    clock = SimulatedClock(100.0)
    loop = FixedRateLoop(clock, 200, [Task("t", 50, 1e-3, lambda now_s: None)])
    assert loop.run(max_ticks=7).ticks == 7
    assert loop.run(until_s=clock.now_s() + 0.5).ticks == 7 + 100   # stats accumulate
    assert loop.tasks[0].runs == 2 + 25


def test_lateness_stats_on_injected_lateness():
    # 980 ticks 0.1 ms late, 20 ticks 2 ms late (< period: no overruns).
    clock = LateClock([1e-4] * 49 + [2e-3])
    stats = FixedRateLoop(clock, 100, [Task("t", 100, 1e-3, lambda now_s: None)]).run(max_ticks=1000)
    s = stats.summary()
    assert s["ticks"] == 1000 and s["overruns"] == 0
    assert s["lateness_ms_p50"] == pytest.approx(0.1, abs=0.011)
    assert s["lateness_ms_p99"] == pytest.approx(2.0, abs=0.011)   # rank 990 lands in the 2 ms tail
    assert s["lateness_ms_max"] == pytest.approx(2.0)
    assert s["lateness_ms_mean"] == pytest.approx(0.98 * 0.1 + 0.02 * 2.0)


def test_late_wakeup_past_next_deadline_is_an_overrun():
    clock = LateClock([0.0, 15e-3] + [0.0] * 100)   # only the 2nd tick wakes late, by > one period
    stats = FixedRateLoop(clock, 100, [Task("t", 100, 1e-3, lambda now_s: None)]).run(until_s=0.1)
    assert stats.overruns == 1 and stats.skipped_ticks == 1 and stats.ticks == 9
    assert stats.lateness_max_s == pytest.approx(15e-3)


def test_histogram_percentiles_match_numpy():
    rng = np.random.default_rng(1)
    lateness_s = np.concatenate([rng.exponential(2e-4, 100_000), rng.uniform(5e-3, 20e-3, 500)])
    stats = LoopStats(100, [])
    for x in lateness_s:
        stats.record_tick(float(x), 0.0)
    for q in (0.5, 0.9, 0.99, 0.999):
        exact = np.quantile(lateness_s, q, method="inverted_cdf")
        assert exact <= stats.lateness_quantile_s(q) <= exact + LATENESS_BIN_S + 1e-12
    assert stats.lateness_quantile_s(1.0) == stats.lateness_max_s == lateness_s.max()
    assert len(stats.lateness.bins) == 5001                        # memory fixed, not per sample


def test_histogram_overflow_and_empty():
    stats = LoopStats(100, [])
    assert math.isnan(stats.lateness_quantile_s(0.5))
    assert stats.summary()["ticks"] == 0 and stats.summary()["overrun_fraction"] == 0.0
    for x in [1e-4] * 98 + [0.2, 0.3]:                             # beyond the 50 ms range
        stats.record_tick(x, 0.0)
    assert stats.lateness_quantile_s(0.99) == pytest.approx(0.3)   # overflow bin -> exact max
    assert stats.lateness_quantile_s(0.98) == pytest.approx(1e-4, abs=LATENESS_BIN_S)  # bin edge
    stats.record_tick(-1e-5, 0.0)                                   # early wake-up: bin 0
    assert stats.lateness.bins[0] == 1


@pytest.mark.parametrize("task_rate_hz,match", [(30, "does not divide"), (33.333, "does not divide"),
                                                (0, "must be in"), (200, "must be in"),
                                                (-10, "must be in")])
def test_rate_validation_names_the_task(task_rate_hz, match):
    with pytest.raises(ValueError, match=f"task 'imu'.*{match}"):
        FixedRateLoop(SimulatedClock(), 100, [Task("ok", 50, 1e-3, print),
                                              Task("imu", task_rate_hz, 1e-3, print)])


def test_other_validation():
    FixedRateLoop(SimulatedClock(), 100, [Task("a", 0.5, 1e-3, print), Task("b", 20, 1e-3, print)])
    with pytest.raises(ValueError, match="duplicate"):
        FixedRateLoop(SimulatedClock(), 100, [Task("a", 1, 1e-3, print), Task("a", 2, 1e-3, print)])
    with pytest.raises(ValueError, match="task 'a': budget"):
        FixedRateLoop(SimulatedClock(), 100, [Task("a", 1, 0.0, print)])
    with pytest.raises(ValueError, match="loop rate"):
        FixedRateLoop(SimulatedClock(), 0, [])


def test_summary_and_table():
    clock = SimulatedClock()
    tasks = [Task("control", 100, 2e-3, lambda now_s: clock.advance(1e-3)),
             Task("telemetry", 10, 5e-3, lambda now_s: None)]
    loop = FixedRateLoop(clock, 100, tasks)
    assert "control" in loop.format_table()          # before running too (the daemon logs it)
    stats = loop.run(until_s=1.0)
    s = stats.summary()
    assert {"ticks", "overruns", "overrun_fraction", "skipped_ticks", "lateness_ms_p50",
            "lateness_ms_p99", "lateness_ms_max"} <= s.keys()
    assert s["tasks"]["control"] == {"runs": 100, "overruns": 0, "errors": 0,
                                     "max_ms": pytest.approx(1.0), "mean_ms": pytest.approx(1.0),
                                     "last_error": None}
    table = stats.format_table()
    assert "control" in table and "telemetry" in table and "100 ticks" in table
    assert len(table.splitlines()) == 4


# --- real time: loose facts only --------------------------------------------------------------

def test_monotonic_clock_runs_about_100_ticks_in_a_second():
    clock = MonotonicClock()
    loop = FixedRateLoop(clock, 100, [Task("t", 100, 5e-3, lambda now_s: None)])
    stats = loop.run(until_s=clock.now_s() + 1.0)
    assert 50 <= stats.ticks <= 110
    assert clock.now_s() >= 0  # and it returned


def test_monotonic_loop_stops_on_event_from_another_thread():
    clock, stop, started = MonotonicClock(), threading.Event(), threading.Event()
    runs = []
    def cb(now_s):
        runs.append(now_s)
        if len(runs) == 10:
            started.set()
    loop = FixedRateLoop(clock, 100, [Task("t", 100, 5e-3, cb)], stop_event=stop)
    returned_s = []
    thread = threading.Thread(target=lambda: (loop.run(), returned_s.append(clock.now_s())),
                              daemon=True)
    thread.start()
    assert started.wait(timeout=10.0)
    set_s = clock.now_s()
    stop.set()
    thread.join(timeout=5.0)
    assert not thread.is_alive()
    assert returned_s[0] - set_s < 0.5
    assert loop.stats.ticks >= 10


def test_monotonic_clock_sleep_until_past_returns_and_validates():
    clock = MonotonicClock(spin_s=0.0)
    t_s = clock.now_s()
    clock.sleep_until(t_s - 1.0)
    clock.sleep_until(clock.now_s() + 1e-3)
    assert clock.now_s() >= t_s + 1e-3
    with pytest.raises(ValueError):
        MonotonicClock(spin_s=0.01)


# --- mailbox ---------------------------------------------------------------------------------

def test_mailbox_latest_value_wins_and_age():
    box: Mailbox[str] = Mailbox()
    assert box.get() == (None, None) and box.age_s(10.0) == math.inf and box.count == 0
    box.put("a", 1.0)
    box.put("b", 2.0)
    assert box.get() == ("b", 2.0) and box.count == 2
    assert box.age_s(2.5) == pytest.approx(0.5)
    box.clear()
    assert box.get() == (None, None) and box.age_s(3.0) == math.inf
    assert box.count == 2                   # count is total puts, so readers still see change


def test_mailbox_thread_safety_smoke():
    box: Mailbox[int] = Mailbox()
    n_puts = 200_000
    done = threading.Event()
    seen, problems = [], []

    def writer():
        for i in range(n_puts):
            box.put(i, float(i))
        done.set()

    def reader():
        last = -1
        while True:
            finished = done.is_set()             # read the flag first: then one more get sees the end
            value, t_s = box.get()
            if value is not None:
                if t_s != float(value) or value < last:
                    problems.append((value, t_s, last))   # torn pair or time going backwards
                last = value
                seen.append(value)
            if finished:
                return

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30.0)
    assert not problems
    assert box.count == n_puts and box.get() == (n_puts - 1, float(n_puts - 1))
    assert seen and seen[-1] == n_puts - 1
