"""The real Daemon in-process on a simulated clock: its control task against the in-process plant.

The daemon is built as `autopilot run` builds it, with a virtual CAN bus and no ground link (its
Zenoh session listens on a free loopback port that nobody talks to). Each tick the plant's
sensor samples, possibly transformed by the test (a glitch), go into the daemon's mailboxes as
its receive threads would put them, and esc.Status at 20 Hz; then `control(now)` runs and the
plant follows the shaft speeds the daemon commanded. Deterministic and far faster than real
time, so a test can walk a table of faults.
"""
from __future__ import annotations

import logging
import math
import tempfile

from autopilot.config import load_config
from autopilot.messages import HeadingSample, PositionFix
from autopilot.runtime.clock import SimulatedClock
from autopilot.runtime.daemon import Daemon
from drivers.dronecan_codec import EscStatus
from simulator.plant import Plant
from simulator.sensors import SensorSuite
from testing.hil_support import free_port


def overrides(extra=()) -> list[str]:
    return [f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
            f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
            "can.interface=virtual", f"can.channel=inprocess-{free_port()}", "link.vessel_id=inprocess",
            "mavlink.endpoints=[]", f"storage.state_dir={tempfile.mkdtemp(prefix='inprocess-')}", *extra]


class InProcessVessel:
    """`position(t, fix) -> fix | None` and `heading(t, sample) -> sample | None` may replace what
    the sensors say (None: no sample this tick)."""

    def __init__(self, extra=(), guidance: str = "station_keeping"):
        self.cfg = load_config(overrides=overrides(extra))
        self.clock = SimulatedClock(100.0)
        logging.getLogger("autopilot").setLevel(logging.ERROR)
        self.daemon = Daemon(self.cfg, clock=self.clock, guidance=guidance)
        self.plant = Plant(self.cfg, eta0=self.cfg.simulator.initial_pose)
        self.sensors = SensorSuite(self.cfg.sensors)
        self.position = self.heading = None
        self.escs_alive = True
        self._k = 0

    def tick(self) -> None:
        d, now_s = self.daemon, self.clock.now_s()
        fix, heading = self.sensors.sample(self.plant.t_s, self.plant.state[:3])
        if fix is not None:
            fix = PositionFix(now_s, fix.x_n_m, fix.y_e_m)
            fix = self.position(now_s, fix) if self.position else fix
            if fix is not None:
                d.mailboxes["position"].put(fix, now_s)
        if heading is not None:
            heading = HeadingSample(now_s, heading.psi_rad)
            heading = self.heading(now_s, heading) if self.heading else heading
            if heading is not None:
                d.mailboxes["heading"].put(heading, now_s)
        if self.escs_alive and self._k % 5 == 0:  # esc.Status at 20 Hz, as the ESCs send it
            for i, mailbox in enumerate(d.driver.esc_status):
                mailbox.put(EscStatus(0, 12.0, 0.0, 293.15, 0, 0, i), now_s)
        self._k += 1
        d.control(now_s)
        self.plant.command(d._last["n_rps"])
        self.plant.step(d.dt_s)
        self.clock.advance(d.dt_s)

    def run(self, seconds: float, each=None) -> None:
        """Tick for `seconds` of simulated time; `each(vessel)` after every tick."""
        for _ in range(int(round(seconds / self.daemon.dt_s))):
            self.tick()
            if each is not None:
                each(self)

    @property
    def true_xy(self) -> tuple[float, float]:
        return float(self.plant.state[0]), float(self.plant.state[1])

    def distance_from(self, xy) -> float:
        x, y = self.true_xy
        return math.hypot(x - xy[0], y - xy[1])

    def close(self) -> None:
        self.daemon.close()
