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
    # With the flight log (the default: guidance circle arms, so a log per arming runs) and with
    # log.when = off, in alternating runs so a neighbour's load falls on both alike.
    pairs = {"full": 3, "quick": 2, "smoke": 1}[ctx.mode]
    seconds = SECONDS[ctx.mode] / pairs
    with_log, without, log_bytes, log_s, dropped = [], [], 0, 0.0, 0
    for _ in range(pairs):
        durations_us, daemon = run_ticks(seconds)
        assert daemon.state == "active", f"the daemon never became active (state {daemon.state})"
        report = daemon.flightlog.report()
        with_log += durations_us
        log_bytes, log_s, dropped = log_bytes + report["log_bytes"], log_s + seconds, dropped + report["log_dropped"]
        without += run_ticks(seconds, extra=["log.when=off"])[0]
    n = len(with_log)
    how = (f"Daemon.control() with a virtual CAN bus: supervise, estimate, guide, control, encode and send "
           f"esc.RawCommand, and write the flight log; {n} closed-loop ticks at 100 Hz in {pairs} runs")
    off, on = median(without), median(with_log)
    return [Figure("tick_us_median", on, "us", f"median of {how}"),
            Figure("tick_us_p99", percentile(with_log, 0.99), "us", "99th percentile of the same ticks"),
            Figure("tick_us_max", max(with_log), "us", "largest of the same ticks (a preemption shows here)"),
            Figure("tick_nolog_us_median", off, "us", f"median of the same with log.when = off, {len(without)} "
                   "ticks in runs alternating with those"),
            Figure("tick_log_cost_fraction", (on - off) / off, "", "what the flight log adds to the median tick, "
                   "as a fraction of the tick without it (the issue asks < 0.10)"),
            Figure("tick_log_bytes_per_s", log_bytes / log_s, "B/s", "flight log bytes written per second of "
                   f"100 Hz control (header and configuration included); {dropped} records dropped")]
