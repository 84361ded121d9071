"""One full control tick of the daemon: `Daemon.control`, the body of its 100 Hz task, on its
in-process ports (simulator/inprocess.py): no socket, no free port, no thread.

A real `Daemon` is built on a simulated clock with the in-process plant, and the simulated ESCs on
a python-can `virtual` bus. Each tick the plant steps by one period under the shaft speeds the
ESCs decoded from the daemon's last esc.RawCommand, its sensor samples go through the daemon's
intake checks into the mailboxes, the ESCs send esc.Status at 20 Hz; then `control(now)` is
timed: read (take the ESCs' frames off the bus), supervise, fuse the fresh samples, estimate,
command, guide, control, allocate, encode esc.RawCommand and hand it to the virtual bus. The
world's part of the tick (plant, sensors, ESCs) is timed apart.
"""
from __future__ import annotations

import logging
import tempfile
import time

from autopilot.config import load_config
from benchmarks.common import Context, Figure, median, percentile
from simulator.inprocess import InProcessVessel

SECONDS = {"full": 120.0, "quick": 30.0, "smoke": 5.0}
WARMUP_S = 2.0


def tick_overrides() -> list[str]:
    # A state folder of its own, so no stored mission or parameters of the user's come in.
    return [f"storage.state_dir={tempfile.mkdtemp(prefix='bench-tick-')}"]


def run_ticks(seconds: float, extra=(), on_tick=None, world_us=None):
    """Closed-loop ticks through a real Daemon's control(); returns (tick durations in us, the daemon).
    `extra`: more --set overrides; `on_tick(daemon)` runs after each tick (a test's probe);
    `world_us`: a list that gets the plant's, sensors' and ESCs' part of each tick."""
    cfg = load_config(overrides=[*tick_overrides(), *extra])
    logging.getLogger("autopilot").setLevel(logging.WARNING)
    vessel = InProcessVessel(cfg, guidance="circle", ground=False)
    daemon, clock, dt_s = vessel.daemon, vessel.clock, vessel.dt_s
    perf = time.perf_counter
    durations_us = []
    try:
        for k in range(int(round(seconds / dt_s))):
            now_s = clock.now_s()
            start = perf()
            vessel.world(now_s)
            middle = perf()
            daemon.control(now_s)
            end = perf()
            if k * dt_s >= WARMUP_S:
                durations_us.append((end - middle) * 1e6)
                if world_us is not None:
                    world_us.append((middle - start) * 1e6)
            if on_tick is not None:
                on_tick(daemon)
            clock.advance(dt_s)
    finally:
        vessel.close()
    return durations_us, daemon


def run(ctx: Context) -> list[Figure]:
    world_us: list[float] = []
    durations_us, daemon = run_ticks(SECONDS[ctx.mode], world_us=world_us)
    assert daemon.state == "active", f"the daemon never became active (state {daemon.state})"
    n = len(durations_us)
    how = (f"Daemon.control() on its in-process ports (virtual CAN bus, simulated ESCs): read, supervise, "
           f"estimate, command, guide, control, encode and send esc.RawCommand; {n} closed-loop ticks at 100 Hz")
    return [Figure("tick_us_median", median(durations_us), "us", f"median of {how}"),
            Figure("tick_us_p99", percentile(durations_us, 0.99), "us", "99th percentile of the same ticks"),
            Figure("tick_us_max", max(durations_us), "us", "largest of the same ticks (a preemption shows here)"),
            Figure("tick_world_us_median", median(world_us), "us",
                   "median of the in-process world's part of the same ticks: the ESCs take the command, "
                   "the plant steps (RK4), the sensors are offered to the intake, esc.Status at 20 Hz")]
