"""One full control tick of the daemon: `Daemon.control`, the body of its 100 Hz task, minus
real I/O.

A real `Daemon` is built (its Zenoh session listens on a free loopback port nobody talks to)
with `can.interface = virtual` and a simulated clock. Each tick the in-process plant's sensor
samples and fresh esc.Status are put into the daemon's mailboxes as its receive threads
would, then `control(now)` is timed: read mailboxes, supervise (failsafe assessment), fuse the
fresh samples, estimate, guide, control, allocate, encode esc.RawCommand and hand the frame to
python-can's virtual bus. The plant follows the daemon's command, so the loop is closed.

Twice: back to back (as fast as the CPU allows, caches hot), and paced, one tick every loop
period of real time with the process asleep in between, as the daemon runs. On this 2-core VM
the same robust controller step took 22 us back to back and 160 us with a 9 ms sleep between
steps (thread CPU time, not a wait): whatever runs in the gap evicts the tick's code and data.
The paced figure is the in-process reference for the hardware-in-the-loop control task.
"""
from __future__ import annotations

import time

from benchmarks.common import Context, Figure, median, percentile
from testing.closed_loop_daemon import run_ticks

SECONDS = {"full": 120.0, "quick": 30.0, "smoke": 5.0}
PACED_SECONDS = {"full": 30.0, "quick": 10.0, "smoke": 3.0}  # simulated = real seconds when paced


def _pacer(period_s: float):
    """on_tick for run_ticks: sleep to the next period boundary of real time."""
    next_s = [time.monotonic()]

    def pace(daemon) -> None:
        next_s[0] += period_s
        delay_s = next_s[0] - time.monotonic()
        if delay_s > 0:
            time.sleep(delay_s)
        else:
            next_s[0] = time.monotonic()

    return pace


def run(ctx: Context) -> list[Figure]:
    durations_us, daemon = run_ticks(SECONDS[ctx.mode])
    assert daemon.state == "active", f"the daemon never became active (state {daemon.state})"
    n = len(durations_us)
    how = (f"Daemon.control() with a virtual CAN bus: supervise, estimate, guide, control, encode and send "
           f"esc.RawCommand; {n} closed-loop ticks at 100 Hz")
    paced_us, _ = run_ticks(PACED_SECONDS[ctx.mode], on_tick=_pacer(0.01))
    return [Figure("tick_us_median", median(durations_us), "us", f"median of {how}"),
            Figure("tick_us_p99", percentile(durations_us, 0.99), "us", "99th percentile of the same ticks"),
            Figure("tick_us_max", max(durations_us), "us", "largest of the same ticks (a preemption shows here)"),
            Figure("tick_paced_us_median", median(paced_us), "us",
                   f"the same ticks paced at 100 Hz of real time, asleep between ({len(paced_us)} ticks): "
                   "the in-process reference for the HIL control task"),
            Figure("tick_paced_us_mean", sum(paced_us) / len(paced_us), "us",
                   "their mean (the HIL figure is a mean)")]
