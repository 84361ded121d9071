"""One full control tick of the daemon: `Daemon.control`, the body of its 100 Hz task, minus
real I/O.

A real `Daemon` is built (its Zenoh session listens on a free loopback port nobody talks to)
with `can.interface = virtual` and a simulated clock. Each tick the in-process plant's sensor
samples and fresh esc.Status are put into the daemon's mailboxes as its receive threads
would, then `control(now)` is timed: read mailboxes, supervise (failsafe assessment), fuse the
fresh samples, estimate, guide, control, allocate, encode esc.RawCommand and hand the frame to
python-can's virtual bus. The plant follows the daemon's command, so the loop is closed.
"""
from __future__ import annotations


from benchmarks.common import Context, Figure, median, percentile
from testing.closed_loop_daemon import run_ticks

SECONDS = {"full": 120.0, "quick": 30.0, "smoke": 5.0}


def run(ctx: Context) -> list[Figure]:
    durations_us, daemon = run_ticks(SECONDS[ctx.mode])
    assert daemon.state == "active", f"the daemon never became active (state {daemon.state})"
    n = len(durations_us)
    how = (f"Daemon.control() with a virtual CAN bus: supervise, estimate, guide, control, encode and send "
           f"esc.RawCommand; {n} closed-loop ticks at 100 Hz")
    return [Figure("tick_us_median", median(durations_us), "us", f"median of {how}"),
            Figure("tick_us_p99", percentile(durations_us, 0.99), "us", "99th percentile of the same ticks"),
            Figure("tick_us_max", max(durations_us), "us", "largest of the same ticks (a preemption shows here)")]
