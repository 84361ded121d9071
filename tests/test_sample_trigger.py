"""Sample-triggered ticks: a fresh sample starts the tick early, within a bounded window; the
grid, the tick count and the schedule table stay exactly as on the fixed grid."""
from __future__ import annotations

import threading

import pytest

from autopilot.runtime.clock import MonotonicClock, SimulatedClock
from autopilot.runtime.loop import FixedRateLoop, PhaseLock, SampleTrigger, Task
from autopilot.common.mailbox import Mailbox


class ArrivalsClock(SimulatedClock):
    """Simulated time with samples arriving at given times, each through its notifier: every
    arrival is notified at its time, whether the loop sleeps, waits or works through it (work
    takes no simulated time, so it is notified when the loop next sleeps or waits)."""

    def __init__(self, arrivals):
        super().__init__(0.0)
        self.arrivals = sorted(arrivals, key=lambda a: a[0])  # [(t_s, notify)]

    def _deliver(self, t_s):
        while self.arrivals and self.arrivals[0][0] <= t_s:
            arrival_s, notify = self.arrivals.pop(0)
            super().sleep_until(arrival_s)
            notify(arrival_s)

    def sleep_until(self, t_s):
        self._deliver(t_s)
        super().sleep_until(t_s)

    def wait_event_until(self, event, t_s):
        while not event.is_set() and self.arrivals and self.arrivals[0][0] <= t_s:
            self._deliver(self.arrivals[0][0])
        return super().wait_event_until(event, t_s)


def steps(notify, first_s, period_s, n):
    return [(round(first_s + j * period_s, 9), notify) for j in range(n)]


def _loop(clock, trigger, window_s, ticks=8):
    starts, slow = [], []
    tasks = [Task("control", 100.0, 1.0, lambda now: starts.append(round(now, 6))),
             Task("slow", 50.0, 1.0, lambda now: slow.append(round(now, 6)))]
    loop = FixedRateLoop(clock, 100.0, tasks, trigger=trigger, trigger_window_s=window_s)
    return loop.run(max_ticks=ticks), starts, slow


def test_samples_start_their_tick_at_arrival_and_the_grid_stays():
    trigger = SampleTrigger()
    clock = ArrivalsClock([(t, trigger.notify) for t in (0.0153, 0.0371, 0.0565)])
    stats, starts, slow = _loop(clock, trigger, 0.004)
    # 0.0153 comes after tick 1 and before tick 2's 4 ms window opens (0.016): tick 2 starts as
    # it opens. 0.0371 and 0.0565 are within the windows of ticks 4 and 6: those start at arrival.
    assert starts == [0.0, 0.01, 0.016, 0.03, 0.0371, 0.05, 0.0565, 0.07]
    assert slow == [0.0, 0.016, 0.0371, 0.0565]  # every other tick, as on the fixed grid
    assert stats.ticks == 8 and stats.triggered_ticks == 3 and stats.overruns == 0
    assert stats.lateness_max_s == pytest.approx(0.0, abs=1e-12)  # due = arrival, opening or deadline


def test_without_samples_the_triggered_loop_is_the_fixed_grid_bit_for_bit():
    _, fixed, _ = _loop(SimulatedClock(0.0), None, 0.0, ticks=50)
    _, triggered, _ = _loop(SimulatedClock(0.0), SampleTrigger(), 0.01, ticks=50)
    assert triggered == fixed


def test_window_is_bounded_by_one_period():
    with pytest.raises(ValueError):
        FixedRateLoop(SimulatedClock(), 100.0, [], trigger=SampleTrigger(), trigger_window_s=0.02)


def test_a_sample_put_from_another_thread_wakes_the_real_time_loop_early():
    trigger = SampleTrigger()
    position = Mailbox(trigger.notify)
    clock = MonotonicClock()
    starts, put_at = [], []

    def put_fix():
        put_at.append(clock.now_s())
        position.put("fix", put_at[0])

    def control(now_s):
        starts.append(now_s)
        if len(starts) == 2:  # a receive thread puts a fix during tick 1 (joined: no race with the loop)
            helper = threading.Thread(target=put_fix)
            helper.start()
            helper.join(10.0)

    loop = FixedRateLoop(clock, 1.0, [Task("control", 1.0, 10.0, control)], trigger=trigger,
                         trigger_window_s=1.0)
    t0 = clock.now_s()
    stats = loop.run(max_ticks=4)
    # The fix came within tick 2's window (it opens at tick 1's deadline): tick 2 started on it,
    # after it and before its own deadline (t0 + 2 s) instead of at it; tick 3 is back on the grid.
    assert stats.triggered_ticks == 1 and stats.ticks == 4
    assert put_at[0] <= starts[2] < t0 + 2.0
    assert starts[3] >= t0 + 3.0


def _sensor_loop(arrivals, ticks, window_s=0.01, gather_s=0.001, phase_lock=False, slow=None):
    trigger = SampleTrigger()
    notifiers = {name: trigger.notifier(name) for name in ("position", "heading")}
    clock = ArrivalsClock([(t, notifiers[name]) for name, times in arrivals.items() for t in times])
    starts = []
    tasks = [Task("control", 100.0, 1.0, lambda now: starts.append(round(now, 6)))]
    if slow is not None:
        tasks.append(Task("slow", 50.0, 1.0, lambda now: slow.append(round(now, 6))))
    loop = FixedRateLoop(clock, 100.0, tasks, trigger=trigger, trigger_window_s=window_s,
                         trigger_gather_s=gather_s, phase_lock=phase_lock)
    return loop.run(max_ticks=ticks), starts


def test_a_triggered_tick_starts_once_every_due_sensor_has_delivered():
    # A fix at 7.0 ms into each 10 ms step and the heading of the same step 0.3 ms later.
    stats, starts = _sensor_loop({"position": [round(0.007 + 0.01 * j, 9) for j in range(8)],
                                  "heading": [round(0.0073 + 0.01 * j, 9) for j in range(8)]}, ticks=9)
    # Tick 0 runs at t0 on the grid. Until a sensor has an interval nobody knows it is due:
    # tick 1 starts at the fix, and the heading it missed starts tick 2 as its window opens.
    # From then on the heading is due with the fix and each tick starts when it arrives, 0.3 ms
    # after the fix: no gather time spent waiting for nothing.
    assert starts == [0.0, 0.007, 0.01, 0.0273, 0.0373, 0.0473, 0.0573, 0.0673, 0.0773]
    assert stats.triggered_ticks == 8
    assert stats.lateness_max_s == pytest.approx(0.0, abs=1e-12)


def test_a_sensor_slower_than_the_loop_is_waited_for_only_when_it_is_due():
    # Heading at 50 Hz, 0.5 ms after every other fix: once both intervals are known (tick 5 on)
    # the ticks with a heading due wait for it, the ticks in between start at the fix alone.
    _, starts = _sensor_loop({"position": [round(0.004 + 0.01 * j, 9) for j in range(10)],
                              "heading": [round(0.0045 + 0.02 * j, 9) for j in range(5)]}, ticks=11)
    assert starts[5:] == [0.0445, 0.054, 0.0645, 0.074, 0.0845, 0.094]
    # A heading that stops (last at 34.5 ms) is waited for at most the gather time (1 ms), and
    # not at all once it has been silent for two of its intervals.
    _, starts = _sensor_loop({"position": [round(0.004 + 0.01 * j, 9) for j in range(10)],
                              "heading": [round(0.0045 + 0.01 * j, 9) for j in range(4)]}, ticks=11)
    assert starts[3:] == [0.0245, 0.0345, 0.045, 0.055, 0.064, 0.074, 0.084, 0.094]


def test_a_sample_left_over_from_the_last_step_does_not_lock_the_ticks_a_step_behind():
    # Fixes at 7.0 ms into each step. In step 3 a heading at 30.5 ms starts tick 4 before that
    # step's fix (37.0 ms) arrives: the fix is left over when tick 5's window opens at 40 ms.
    # Starting tick 5 on it would start every later tick as its window opens, on a fix one step
    # old (the phase the daemon locked into in HIL: 4.7 ms from stamp to command instead of 2).
    # Its successor is due within the window, so tick 5 waits for it, and so do the others.
    fixes = [round(0.007 + 0.01 * j, 9) for j in range(9)]
    stats, starts = _sensor_loop({"position": fixes, "heading": [0.0305]}, ticks=10)
    assert starts == [0.0, 0.007, 0.017, 0.027, 0.0305, 0.047, 0.057, 0.067, 0.077, 0.087]
    assert stats.triggered_ticks == 9


def test_a_left_over_sample_starts_the_tick_when_its_window_opens_if_none_is_due_in_it():
    # A fix every 20 ms (slower than the loop) that arrives 0.5 ms after a heading started the
    # tick: no newer fix is due within the next window, so tick 4 starts on it as its window
    # opens (30 ms) rather than leave it for its deadline.
    _, starts = _sensor_loop({"position": [0.007, 0.027, 0.047], "heading": [0.0065, 0.0265, 0.0405]}, ticks=6)
    assert starts == [0.0, 0.0065, 0.01, 0.0265, 0.03, 0.0405]


def test_the_gather_time_is_bounded_by_the_window():
    with pytest.raises(ValueError):
        FixedRateLoop(SimulatedClock(), 100.0, [], trigger=SampleTrigger(), trigger_window_s=0.004,
                      trigger_gather_s=0.005)


def test_the_phase_lock_moves_the_grid_only_for_steady_arrivals_at_a_window_edge():
    lock = PhaseLock(0.01)
    # Left over from just before each window opened (the lead is beyond the window): after
    # STEADY of them the deadlines come half a window earlier, at most.
    assert [lock.observe(0.0103) for _ in range(PhaseLock.STEADY)] == [0.0] * 7 + [-0.005]
    # Just before each deadline: later deadlines, to half a window after the arrivals.
    assert [lock.observe(0.0005) for _ in range(PhaseLock.STEADY)][-1] == pytest.approx(0.0045)
    # Mid-window, or two sensors of different phases: the grid stays.
    assert not any(lock.observe(0.004 + 0.0001 * (j % 3)) for j in range(40))
    assert not any(lock.observe(0.001 if j % 2 else 0.009) for j in range(40))


def test_a_tick_locked_a_step_behind_by_arrivals_just_before_its_window_moves_its_grid_to_them():
    # Fixes 9.7 ms into each step. A heading at 30.5 ms starts tick 4 before step 3's fix
    # (39.7 ms) arrives, 0.3 ms before tick 5's window opens: within the gather time, it starts
    # tick 5 as that opens, and so every later tick, each on a fix 0.3 ms old (the HIL daemon's
    # median wait was 0.75 ms this way). The phase lock sees eight ticks in a row read samples
    # 9.5-10.3 ms before their deadlines (the heading's, then these), and moves the grid half a
    # window earlier after tick 11: from then on each tick starts at its fix's arrival.
    fixes = [round(0.0097 + 0.01 * j, 9) for j in range(20)]
    stats, starts = _sensor_loop({"position": fixes, "heading": [0.0305]}, ticks=20)
    assert starts[5:] == [round(0.01 * k, 6) for k in range(4, 19)]  # without the lock
    slow = []
    stats, starts = _sensor_loop({"position": fixes, "heading": [0.0305]}, ticks=20, phase_lock=True,
                                 slow=slow)
    assert starts[5:12] == [round(0.01 * k, 6) for k in range(4, 11)]
    assert starts[12:] == fixes[10:18]  # the next fix starts its tick: none is skipped
    assert stats.phase_shifts == 1 and stats.phase_shift_total_s == pytest.approx(-0.005)
    assert stats.ticks == 20 and stats.overruns == 0 and stats.skipped_ticks == 0
    assert slow == starts[::2]  # the schedule table is the grid's: every other tick
    assert stats.lateness_max_s == pytest.approx(0.0, abs=1e-12)


def test_arrivals_just_before_their_deadlines_move_the_grid_later():
    # Fixes 0.2 ms before each deadline start their ticks at arrival, but one a little late
    # would miss its slot and answer a tick late. After the shift the deadlines lie 5 ms after
    # the fixes, and the fix of step 14, 1 ms late, still starts its own tick.
    fixes = [round(0.0098 + 0.01 * j, 9) for j in range(20)]
    fixes[14] += 0.001
    stats, starts = _sensor_loop({"position": fixes}, ticks=20, phase_lock=True)
    assert stats.phase_shifts == 1 and stats.phase_shift_total_s == pytest.approx(0.0048)
    assert starts[-6:] == [round(f, 6) for f in fixes[13:19]]
