"""Sample-triggered ticks: a fresh sample starts the tick early, within a bounded window; the
grid, the tick count and the schedule table stay exactly as on the fixed grid."""
from __future__ import annotations

import threading

import pytest

from autopilot.runtime.clock import MonotonicClock, SimulatedClock
from autopilot.runtime.loop import FixedRateLoop, SampleTrigger, Task
from autopilot.common.mailbox import Mailbox


class ArrivalsClock(SimulatedClock):
    """Simulated time with samples arriving at given times: waiting on the trigger's event
    jumps to the next arrival, if it comes before the deadline, and notifies it."""

    def __init__(self, trigger: SampleTrigger, arrivals_s):
        super().__init__(0.0)
        self.trigger, self.arrivals_s = trigger, sorted(arrivals_s)

    def wait_event_until(self, event, t_s):
        pending = [a for a in self.arrivals_s if a >= self.now_s()]
        if not event.is_set() and pending and pending[0] <= t_s:
            self.sleep_until(pending[0])
            self.arrivals_s.remove(pending[0])
            self.trigger.notify(pending[0])
        return super().wait_event_until(event, t_s)


def _loop(clock, trigger, window_s, ticks=8):
    starts, slow = [], []
    tasks = [Task("control", 100.0, 1.0, lambda now: starts.append(round(now, 6))),
             Task("slow", 50.0, 1.0, lambda now: slow.append(round(now, 6)))]
    loop = FixedRateLoop(clock, 100.0, tasks, trigger=trigger, trigger_window_s=window_s)
    return loop.run(max_ticks=ticks), starts, slow


def test_samples_start_their_tick_at_arrival_and_the_grid_stays():
    trigger = SampleTrigger()
    stats, starts, slow = _loop(ArrivalsClock(trigger, [0.0153, 0.0371, 0.0565]), trigger, 0.004)
    # 0.0153 is 4.7 ms before tick 2's deadline, outside a 4 ms window: tick 2 waits for 0.02.
    # 0.0371 and 0.0565 are within the windows of ticks 4 and 6: those ticks start at arrival.
    assert starts == [0.0, 0.01, 0.02, 0.03, 0.0371, 0.05, 0.0565, 0.07]
    assert slow == [0.0, 0.02, 0.0371, 0.0565]  # every other tick, as on the fixed grid
    assert stats.ticks == 8 and stats.triggered_ticks == 2 and stats.overruns == 0
    assert stats.lateness_max_s == pytest.approx(0.0, abs=1e-12)  # due = arrival or deadline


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
    starts = []

    def control(now_s):
        starts.append(now_s)
        if len(starts) == 2:  # a receive thread puts a fix just after tick 1 started
            threading.Thread(target=lambda: position.put("fix", clock.now_s())).start()

    loop = FixedRateLoop(clock, 2.0, [Task("control", 2.0, 10.0, control)], trigger=trigger,
                         trigger_window_s=0.5)
    t0 = clock.now_s()
    stats = loop.run(max_ticks=4)
    # Tick 2 is due at t0 + 1.0 s; the fix came about 0.5 s before that and started it.
    assert stats.triggered_ticks == 1 and stats.ticks == 4
    assert starts[2] < t0 + 0.95
    assert starts[3] >= t0 + 1.5  # and tick 3 is back on the grid


def test_a_triggered_tick_gathers_the_rest_of_the_sensor_step():
    trigger = SampleTrigger()
    clock = ArrivalsClock(trigger, [0.0371, 0.0374])  # a fix, then the heading of the same step
    starts = []
    loop = FixedRateLoop(clock, 100.0, [Task("control", 100.0, 1.0, lambda now: starts.append(round(now, 6)))],
                         trigger=trigger, trigger_window_s=0.004, trigger_gather_s=0.001)
    stats = loop.run(max_ticks=7)
    # Tick 4 starts 1 ms after the fix, with the heading in; tick 5 is back on the grid.
    assert starts == [0.0, 0.01, 0.02, 0.03, 0.0381, 0.05, 0.06]
    assert stats.triggered_ticks == 1
    with pytest.raises(ValueError):
        FixedRateLoop(clock, 100.0, [], trigger=trigger, trigger_window_s=0.004, trigger_gather_s=0.005)
