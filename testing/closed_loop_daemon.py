"""A real daemon closed around the in-process plant: its control task, the body of its 100 Hz
task, tick by tick on a simulated clock (benchmarks/tick.py times it; tests probe it).

A real `Daemon` is built (its Zenoh session listens on a free loopback port nobody talks to)
with `can.interface = virtual` and a simulated clock. Each tick the in-process plant's sensor
samples and fresh esc.Status are put into the daemon's mailboxes as its receive threads
would, then `control(now)` is timed: read mailboxes, supervise (failsafe assessment), fuse the
fresh samples, estimate, guide, control, allocate, encode esc.RawCommand and hand the frame to
python-can's virtual bus. The plant follows the daemon's command, so the loop is closed.
"""
from __future__ import annotations

import logging
import tempfile
import time

from autopilot.config import load_config
from autopilot.runtime.clock import SimulatedClock
from autopilot.runtime.daemon import Daemon
from drivers.dronecan_codec import EscStatus
from simulator.plant import Plant
from simulator.sensors import SensorSuite
from testing.hil_support import free_port

WARMUP_S = 2.0


def tick_overrides() -> list[str]:
    # No ground-station endpoint (the link's thread is not what is timed) and a state folder of
    # its own, so no stored mission or parameters of the user's come in.
    return [f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
            f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
            "can.interface=virtual", "can.channel=bench-tick", "link.vessel_id=bench-tick",
            "mavlink.endpoints=[]", f"storage.state_dir={tempfile.mkdtemp(prefix='bench-tick-')}"]


def run_ticks(seconds: float, extra=(), on_tick=None) -> tuple[list[float], Daemon]:
    """Closed-loop ticks through a real Daemon's control(); returns (tick durations in us, the daemon).
    `extra`: more --set overrides; `on_tick(daemon)` runs after each tick (a test's probe)."""
    cfg = load_config(overrides=[*tick_overrides(), *extra])
    clock = SimulatedClock(100.0)
    logging.getLogger("autopilot").setLevel(logging.WARNING)
    daemon = Daemon(cfg, clock=clock, guidance="circle")
    plant, sensors = Plant(cfg, eta0=cfg.simulator.initial_pose), SensorSuite(cfg.sensors)
    dt_s = daemon.dt_s
    perf = time.perf_counter
    durations_us = []
    try:
        for k in range(int(round(seconds / dt_s))):
            now_s = clock.now_s()
            fix, heading = sensors.sample(plant.t_s, plant.state[:3])
            if fix is not None:
                daemon.mailboxes["position"].put(type(fix)(now_s, fix.x_n_m, fix.y_e_m), now_s)
            if heading is not None:
                daemon.mailboxes["heading"].put(type(heading)(now_s, heading.psi_rad), now_s)
            if k % 5 == 0:  # esc.Status at 20 Hz, as the ESCs send it
                for i, mailbox in enumerate(daemon.driver.esc_status):
                    mailbox.put(EscStatus(0, 12.0, 0.0, 293.15, 0, 0, i), now_s)
            start = perf()
            daemon.control(now_s)
            elapsed_us = (perf() - start) * 1e6
            if k * dt_s >= WARMUP_S:
                durations_us.append(elapsed_us)
            if on_tick is not None:
                on_tick(daemon)
            plant.command(daemon._last["n_rps"])
            plant.step(dt_s)
            clock.advance(dt_s)
    finally:
        daemon.close()
    return durations_us, daemon
