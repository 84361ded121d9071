"""A real daemon closed around the in-process plant on its in-process ports (simulator/inprocess.py):
its control task, the body of its 100 Hz task, tick by tick on a simulated clock
(benchmarks/tick.py times it; tests probe it). No socket, no free port, no thread.

Each tick the world's part runs first: the simulated ESCs take the daemon's last esc.RawCommand
frames off the python-can `virtual` bus, the plant steps by one period, the sensor samples due go
through the daemon's intake checks into its mailboxes, and the ESCs send esc.Status at 20 Hz.
Then `control(now)` is timed: read (the ESCs' frames), supervise, fuse the fresh samples,
estimate, command, guide, control, allocate, encode esc.RawCommand and hand it to the bus.
"""
from __future__ import annotations

import logging
import tempfile
import time

from autopilot.config import load_config
from simulator.inprocess import InProcessVessel

WARMUP_S = 2.0


def tick_overrides() -> list[str]:
    # A state folder of its own, so no stored mission or parameters of the user's come in.
    return [f"storage.state_dir={tempfile.mkdtemp(prefix='bench-tick-')}"]


def run_ticks(seconds: float, extra=(), on_tick=None, world_us=None):
    """Closed-loop ticks through a real Daemon's control(); returns (tick durations in us, the daemon).
    `extra`: more --set overrides; `on_tick(daemon)` runs after each tick (a test's probe);
    `world_us`: a list that gets the world's part of each tick (plant, sensors, ESCs), in us."""
    cfg = load_config(overrides=[*tick_overrides(), *extra])
    logging.getLogger("autopilot").setLevel(logging.WARNING)
    vessel = InProcessVessel(cfg, guidance="circle", ground=False)
    daemon, clock = vessel.daemon, vessel.clock
    rate_hz, t0_s = cfg.loop.rate_hz, clock.now_s()
    perf = time.perf_counter
    durations_us = []
    try:
        for k in range(int(round(seconds * rate_hz))):
            now_s = clock.now_s()
            start = perf()
            vessel.world(now_s)
            middle = perf()
            daemon.control(now_s)
            end = perf()
            if k / rate_hz >= WARMUP_S:
                durations_us.append((end - middle) * 1e6)
                if world_us is not None:
                    world_us.append((middle - start) * 1e6)
            if on_tick is not None:
                on_tick(daemon)
            clock.sleep_until(t0_s + (k + 1) / rate_hz)
    finally:
        vessel.close()
    return durations_us, daemon
