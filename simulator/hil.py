"""`simulator run`: the plant as its own real-time process, standing in for the vessel.

It listens for the daemon on two loopback endpoints: Zenoh for the sensor samples it publishes
(drivers/sensor_link.py), and the CAN bus on which its emulated ESCs take esc.RawCommand and
answer with esc.Status and NodeStatus (simulator/esc.py), drawing on one simulated battery
(simulator/battery.py) whose voltage they report. With gnss.source = dronecan or heading.source =
dronecan_mag / dronecan_ahrs, a simulated CAN GNSS/compass module sends its fixes and headings on
that bus too (simulator/can_sensors.py).
"""
from __future__ import annotations

import logging
import math
import threading

import can

from autopilot.mission.geo import LocalFrame
from autopilot.runtime.clock import MonotonicClock
from autopilot.runtime.loop import FixedRateLoop, Task, divisor_rate
from drivers.can_bus import open_bus
from autopilot.messages import HeadingSample, PositionFix
from drivers.sensor_link import Publisher, YawRateSample
from drivers.zenoh_session import link_session
from simulator.battery import Battery
from simulator.can_sensors import open_can_sensor_nodes
from simulator.esc import EscBank
from simulator.plant import Plant
from simulator.sensors import SensorSuite
from simulator.wires import open_sensor_wire

log = logging.getLogger("simulator")

NODE_STATUS_RATE_HZ = 1.0


class Simulator:
    def __init__(self, cfg, clock=None):
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.plant = Plant(cfg, eta0=cfg.simulator.initial_pose)
        self.sensors = SensorSuite(cfg.sensors)
        self.escs = EscBank(cfg.esc, cfg.thrusters.names, self.clock)
        sc = cfg.simulator
        self.battery = Battery(sc.battery_capacity_ah, sc.battery_full_v, sc.battery_empty_v, sc.battery_resistance_ohm)
        self._battery_t_s: float | None = None
        self.session = link_session(cfg.link, listen=[cfg.link.sensor_endpoint])
        self.publisher = Publisher(self.session, cfg.link.vessel_id)
        self._binary = cfg.simulator.sensor_payload == "binary"
        self.bus = open_bus(cfg.can, role="simulator")
        # Position (and heading) on the wire gnss.source names, through the daemon's own origin.
        frame = LocalFrame(cfg.mavlink.origin_lat_deg, cfg.mavlink.origin_lon_deg)
        self.wire = open_sensor_wire(cfg, frame)
        self.can_sensors = open_can_sensor_nodes(cfg, frame)  # a GNSS/compass module on the CAN bus
        self.frames_tx = 0
        self.frames_rx = 0
        self.send_errors = 0
        self.dt_s = 1.0 / cfg.simulator.rate_hz
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive, name="sim-can-rx", daemon=True)

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except can.CanError:
                continue
            if msg is not None:
                self.frames_rx += 1
                self.escs.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)

    def _send(self, frames) -> None:
        for arbitration_id, data in frames:
            try:
                self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))
                self.frames_tx += 1
            except can.CanError:
                self.send_errors += 1

    # -- tasks -------------------------------------------------------------------------------
    def physics(self, now_s: float) -> None:
        # The samples of the state at the step's start first, then the integration to its end:
        # a sample stamped now_s holds the state of now_s, and leaves without waiting for the
        # step (the daemon's sensor-to-command latency counts from the stamp).
        fix, heading = self.sensors.sample(self.plant.t_s, self.plant.state[:3])
        wire, can_sensors = self.wire, self.can_sensors
        if fix is not None:
            if can_sensors is not None and can_sensors.gnss:
                self._send(can_sensors.fix_frames(fix.x_n_m, fix.y_e_m, *self._ned_velocity()))
            elif wire is None:
                self.publisher.put_sample("position", PositionFix(now_s, fix.x_n_m, fix.y_e_m), self._binary)
            else:
                wire.fix(self.plant.t_s, fix.x_n_m, fix.y_e_m)
        if heading is not None:
            if can_sensors is not None and can_sensors.heading:
                self._send(can_sensors.heading_frames(heading.psi_rad))
            elif wire is not None and wire.with_heading:
                wire.heading(heading.psi_rad)
            else:
                self.publisher.put_sample("heading", HeadingSample(now_s, heading.psi_rad), self._binary)
            self.publisher.put_sample("yaw_rate", YawRateSample(now_s, float(self.plant.state[5])), self._binary)
        self.plant.command(self.escs.shaft_targets())
        self.plant.step(self.dt_s)

    def _ned_velocity(self) -> tuple[float, float]:
        """The plant's true velocity over ground [north, east] (m/s), as a receiver reports it."""
        psi, u, v = self.plant.state[2], self.plant.state[3], self.plant.state[4]
        return u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi)

    def esc_status(self, now_s: float) -> None:
        thrust_n = self.plant.thrust_n()
        # The draw since the last status is taken at today's current: the thrust changes slowly
        # against the status period, and the battery is drained over minutes (or seconds in tests).
        dt_s = 0.0 if self._battery_t_s is None else now_s - self._battery_t_s
        self._battery_t_s = now_s
        self.battery.draw(sum(self.escs.currents_a(thrust_n)), dt_s)
        self._send(self.escs.status_frames(self.plant.thrusters.n_rps, thrust_n, self.battery.voltage_v))

    def node_status(self, now_s: float) -> None:
        self._send(self.escs.node_status_frames())

    def truth(self, now_s: float) -> None:
        """Ground truth for test rigs and the demo; never read by the daemon."""
        self.publisher.put("truth", {
            "t_s": now_s, "sim_t_s": self.plant.t_s, "eta": self.plant.state[:3], "nu": self.plant.state[3:],
            "n_rps": list(self.plant.thrusters.n_rps), "thrust_n": self.plant.thrust_n().tolist(),
            "esc_timed_out": self.escs.timed_out, "esc_cut_after_s": self.escs.cut_after_s,
            "battery_v": self.battery.voltage_v, "battery_used_ah": self.battery.used_ah,
            "positions_made": self.sensors.positions_made, "headings_made": self.sensors.headings_made})

    def run(self, stop_event: threading.Event, duration_s: float | None = None) -> dict:
        rate = self.cfg.simulator.rate_hz
        tasks = [
            Task("physics", rate, 0.6 * self.dt_s, self.physics),
            Task("esc_status", divisor_rate(self.cfg.esc.status_rate_hz, rate), 0.002, self.esc_status),
            Task("node_status", divisor_rate(NODE_STATUS_RATE_HZ, rate), 0.002, self.node_status),
            Task("truth", divisor_rate(self.cfg.simulator.truth_rate_hz, rate), 0.002, self.truth),
        ]
        loop = FixedRateLoop(self.clock, rate, tasks, stop_event=stop_event)
        self._rx.start()
        log.info("simulator running at %g Hz: sensors on %s, CAN %s/%s, vessel id %s", rate,
                 self.cfg.link.sensor_endpoint, self.cfg.can.interface, self.cfg.can.channel, self.cfg.link.vessel_id)
        try:
            loop.run(until_s=None if duration_s is None else self.clock.now_s() + duration_s)
        finally:
            self._stop.set()
            self._rx.join(timeout=1.0)
        summary = loop.stats.summary()
        summary.update(frames_tx=self.frames_tx, frames_rx=self.frames_rx, can_send_errors=self.send_errors,
                       esc_commands_rx=self.escs.commands_rx,
                       esc_timeouts=self.escs.timeouts, bad_frames=self.escs.reassembler.bad_frames,
                       sensor_source=self.cfg.gnss.source,
                       sensor_wire=None if self.wire is None else self.wire.report(),
                       can_sensors=None if self.can_sensors is None else self.can_sensors.report(),
                       battery_used_ah=self.battery.used_ah, battery_v=self.battery.voltage_v)
        log.info("simulator stopped; schedule:\n%s", loop.format_table())
        return summary

    def close(self) -> None:
        if self.wire is not None:
            self.wire.close()
        self.publisher.close()
        self.bus.shutdown()
        self.session.close()
