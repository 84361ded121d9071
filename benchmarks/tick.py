"""One full control tick of the daemon: `Daemon.control`, the body of its 100 Hz task, on its
in-process ports (testing/closed_loop_daemon.py, simulator/inprocess.py): no socket, no free port.

A real `Daemon` is built on a simulated clock with the in-process plant and the simulated ESCs on
a python-can `virtual` bus. Each tick the world's part runs (the ESCs take the last command, the
plant steps, the sensors go through the daemon's intake, esc.Status at 20 Hz), then
`control(now)` is timed: read, supervise, estimate, command, guide, control, allocate, encode
esc.RawCommand and hand it to the bus. The world's part is timed apart.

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
    # With the flight log (the default: guidance circle arms, so a log per arming runs) and with
    # log.when = off, in alternating runs so a neighbour's load falls on both alike.
    pairs = {"full": 3, "quick": 2, "smoke": 1}[ctx.mode]
    seconds = SECONDS[ctx.mode] / pairs
    with_log, without, world_us, log_bytes, log_s, dropped = [], [], [], 0, 0.0, 0
    for _ in range(pairs):
        durations_us, daemon = run_ticks(seconds, world_us=world_us)
        assert daemon.state == "active", f"the daemon never became active (state {daemon.state})"
        report = daemon.flightlog.report()
        with_log += durations_us
        log_bytes, log_s, dropped = log_bytes + report["log_bytes"], log_s + seconds, dropped + report["log_dropped"]
        without += run_ticks(seconds, extra=["log.when=off"])[0]
    n = len(with_log)
    how = (f"Daemon.control() on its in-process ports (virtual CAN bus, simulated ESCs): read, supervise, "
           f"estimate, command, guide, control, encode and send esc.RawCommand, and write the flight log; "
           f"{n} closed-loop ticks at 100 Hz in {pairs} runs")
    off, on = median(without), median(with_log)
    paced_us, _ = run_ticks(PACED_SECONDS[ctx.mode], on_tick=_pacer(1.0 / daemon.cfg.loop.rate_hz))
    return [Figure("tick_us_median", on, "us", f"median of {how}"),
            Figure("tick_us_p99", percentile(with_log, 0.99), "us", "99th percentile of the same ticks"),
            Figure("tick_us_max", max(with_log), "us", "largest of the same ticks (a preemption shows here)"),
            Figure("tick_world_us_median", median(world_us), "us",
                   "median of the in-process world's part of the same ticks: the ESCs take the command, "
                   "the plant steps (RK4), the sensors go through the intake, esc.Status at 20 Hz"),
            Figure("tick_nolog_us_median", off, "us", f"median of the same with log.when = off, {len(without)} "
                   "ticks in runs alternating with those"),
            Figure("tick_log_cost_fraction", (on - off) / off, "", "what the flight log adds to the median tick, "
                   "as a fraction of the tick without it (the issue asks < 0.10)"),
            Figure("tick_log_bytes_per_s", log_bytes / log_s, "B/s", "flight log bytes written per second of "
                   f"100 Hz control (header and configuration included); {dropped} records dropped"),
            Figure("tick_paced_us_median", median(paced_us), "us",
                   f"the same ticks paced at 100 Hz of real time, asleep between ({len(paced_us)} ticks): "
                   "the in-process reference for the HIL control task"),
            Figure("tick_paced_us_mean", sum(paced_us) / len(paced_us), "us",
                   "their mean (the HIL figure is a mean)")]
