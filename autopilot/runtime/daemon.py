"""`autopilot run`: the onboard daemon.

One fixed-rate loop (autopilot/runtime/loop.py) runs the schedule table below. Sensor samples
arrive on Zenoh and ESC status on CAN, each into a latest-value mailbox on its own thread; the
control task reads them, supervises, and either runs estimate -> guide -> control and writes
esc.RawCommand, or, in the fault state, commands zero. States:

    waiting  no fresh position and heading yet: thrusters at zero
    active   controlling
    fault    a sensor is stale or not finite: thrusters at zero until fresh data returns
"""
from __future__ import annotations

import logging
import math
import threading

import numpy as np

from autopilot.controllers import make_controller
from autopilot.estimator import make_estimator
from autopilot.guidance import CircleGuidance, StationKeepingGuidance
from autopilot.messages import Reference
from autopilot.pipeline import ControlPipeline
from autopilot.runtime.clock import MonotonicClock
from autopilot.runtime.latency import SensorToCommandLatency
from autopilot.runtime.loop import FixedRateLoop, Task, divisor_rate
from autopilot.runtime.mailbox import Mailbox
from autopilot.runtime.sdnotify import SystemdNotifier
from autopilot.runtime.supervisor import assess
from drivers.can_bus import open_bus
from drivers.sensor_link import Publisher, SensorSubscriber
from drivers.thruster_driver import ThrusterDriver
from drivers.zenoh_session import open_session

log = logging.getLogger("autopilot")

WAITING, ACTIVE, FAULT = "waiting", "active", "fault"
SENSORS = ("position", "heading")


class _Hold:
    """Guidance for `hold`: no reference; the daemon keeps the thrusters at zero."""


class _StartedGuidance:
    """Guidance whose time starts when the daemon first has its sensors."""

    def __init__(self, guidance, t0_s: float):
        self.guidance, self.t0_s = guidance, t0_s

    def reference(self, t_s: float) -> Reference:
        return self.guidance.reference(t_s - self.t0_s)


def make_guidance(name: str, eta):
    if name == "circle":
        return CircleGuidance(radius_m=10.0, speed_mps=0.2)  # Experiment I
    if name == "station_keeping":
        return StationKeepingGuidance(tuple(float(x) for x in eta))
    return _Hold()


class Daemon:
    def __init__(self, cfg, clock=None, guidance: str | None = None):
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.guidance_name = guidance or cfg.autopilot.guidance
        self.dt_s = 1.0 / cfg.loop.rate_hz
        self.state = WAITING
        self.faults: list[dict] = []  # episodes: {"t_s", "reason"}
        self.warnings: set[str] = set()
        self.mailboxes = {name: Mailbox() for name in (*SENSORS, "yaw_rate")}
        self.session = open_session(connect=[cfg.link.sensor_endpoint], listen=[cfg.link.telemetry_endpoint])
        self.subscriber = SensorSubscriber(self.session, cfg.link.vessel_id, self.mailboxes, self.clock)
        self.telemetry = Publisher(self.session, cfg.link.vessel_id)
        self.driver = ThrusterDriver(open_bus(cfg.can, role="autopilot"), cfg.can.node_id, cfg.esc.indices,
                                     cfg.esc.full_scale_rps, self.clock)
        self.notifier = SystemdNotifier()
        self.pipeline: ControlPipeline | None = None
        self.guidance_t0_s: float | None = None
        self._used = {name: None for name in SENSORS}  # the sample objects already fed in
        self._active_faults: tuple[str, ...] = ()
        self._last = {"nav": None, "ref": None, "n_rps": np.zeros(len(cfg.thrusters.names))}
        self.commands_sent = 0
        self.latency = SensorToCommandLatency()
        self.loop: FixedRateLoop | None = None

    # -- the control task --------------------------------------------------------------------
    def control(self, now_s: float) -> None:
        samples = {name: self.mailboxes[name].get() for name in SENSORS}
        health = assess(now_s, samples, self.driver.status_times(), sensor_timeout_s=self.cfg.failsafe.sensor_timeout_s,
                        esc_timeout_s=self.cfg.esc.status_timeout_s, thruster_names=self.cfg.thrusters.names)
        self._note_health(now_s, health)
        if not health.ok:
            self._command_zero(FAULT if self.state != WAITING else WAITING)
            return
        fix, heading = samples["position"][0], samples["heading"][0]
        if self.pipeline is None or self.state == FAULT:
            self._start(now_s, fix, heading)
        if isinstance(self.pipeline.guidance, _Hold):
            self._command_zero(ACTIVE)
            return
        fresh_t_s = []  # stamps of the samples this tick's command answers
        if fix is not self._used["position"]:
            self.pipeline.on_position(fix)
            self._used["position"] = fix
            fresh_t_s.append(fix.t_s)
        if heading is not self._used["heading"]:
            self.pipeline.on_heading(heading)
            self._used["heading"] = heading
            fresh_t_s.append(heading.t_s)
        nav, ref, out = self.pipeline.tick(now_s, self.dt_s)
        self._last.update(nav=nav, ref=ref, n_rps=out.n_rps)
        self.state = ACTIVE
        self.driver.send(out.n_rps)
        self.commands_sent += 1
        self.latency.answered(fresh_t_s, self.clock.now_s())

    def _start(self, now_s: float, fix, heading) -> None:
        """(Re)start estimation from the fresh samples; the controller keeps what it learned."""
        eta = np.array([fix.x_n_m, fix.y_e_m, heading.psi_rad])
        estimator = make_estimator(self.cfg.estimator)
        estimator.reset(max(fix.t_s, heading.t_s), eta)
        if self.pipeline is None:
            self.guidance_t0_s = now_s
            guidance = make_guidance(self.guidance_name, eta)
            if not isinstance(guidance, _Hold):
                guidance = _StartedGuidance(guidance, now_s)
            self.pipeline = ControlPipeline(estimator, guidance, make_controller(self.cfg, self.dt_s))
            log.info("sensors fresh: starting %s from [%.3f, %.3f, %.3f]", self.guidance_name, *eta)
            self.notifier.ready(f"{self.guidance_name}")
        else:
            self.pipeline.estimator = estimator
            log.warning("fresh data again: leaving fault state")
        self._used = {"position": fix, "heading": heading}

    def _command_zero(self, state: str) -> None:
        self.state = state
        self.driver.send([0.0] * len(self.cfg.thrusters.names))
        self._last["n_rps"] = np.zeros(len(self.cfg.thrusters.names))

    def _note_health(self, now_s: float, health) -> None:
        new_faults = [f for f in health.faults if f not in self._active_faults]
        # Waiting for the first samples is not a fault episode; losing them later is.
        if new_faults and self.pipeline is not None:
            for reason in new_faults:
                self.faults.append({"t_s": now_s, "reason": reason})
                log.error("FAULT: %s: thrusters stopped", reason)
        self._active_faults = health.faults
        for warning in set(health.warnings) - self.warnings:
            log.warning("%s", warning)
        for warning in self.warnings - set(health.warnings):
            log.info("%s: recovered", warning.split(":")[0])
        self.warnings = set(health.warnings)

    # -- slower tasks ------------------------------------------------------------------------
    def publish_telemetry(self, now_s: float) -> None:
        nav, ref = self._last["nav"], self._last["ref"]
        self.telemetry.put("telemetry", {
            "t_s": now_s, "state": self.state, "guidance": self.guidance_name, "guidance_t0_s": self.guidance_t0_s,
            "eta": None if nav is None else nav.eta.tolist(), "eta_d": None if ref is None else ref.eta_d.tolist(),
            "n_cmd_rps": np.asarray(self._last["n_rps"]).tolist(), "faults": list(self._active_faults),
            "warnings": sorted(self.warnings), "sensor_samples_rx": self.subscriber.samples_received,
            "sensor_samples_malformed": self.subscriber.malformed, "can_frames_rx": self.driver.frames_rx,
            "can_bad_frames": self.driver.bad_frames})

    def watchdog(self, now_s: float) -> None:
        self.notifier.watchdog()

    def status_line(self, now_s: float) -> None:
        stats = self.loop.stats.summary() if self.loop else {}
        log.info("state %s | ticks %s overruns %s lateness p99 %.3f ms | CAN tx %d rx %d bad %d | sensor samples %d bad %d",
                 self.state, stats.get("ticks"), stats.get("overruns"), stats.get("lateness_ms_p99", math.nan),
                 self.driver.frames_tx, self.driver.frames_rx, self.driver.bad_frames,
                 self.subscriber.samples_received, self.subscriber.malformed)

    # -- lifecycle ---------------------------------------------------------------------------
    def schedule(self) -> list[Task]:
        rate = self.cfg.loop.rate_hz
        tasks = [Task("control", rate, 0.5 * self.dt_s, self.control),
                 Task("telemetry", divisor_rate(self.cfg.autopilot.telemetry_rate_hz, rate), 0.002, self.publish_telemetry),
                 Task("status_log", divisor_rate(1.0 / self.cfg.autopilot.status_log_period_s, rate), 0.002,
                      self.status_line)]
        if self.notifier.watchdog_period_s:
            tasks.append(Task("watchdog", divisor_rate(1.0 / self.notifier.watchdog_period_s, rate), 0.001,
                              self.watchdog))
        return tasks

    def run(self, stop_event: threading.Event, duration_s: float | None = None) -> dict:
        self.driver.start()
        self.loop = FixedRateLoop(self.clock, self.cfg.loop.rate_hz, self.schedule(), stop_event=stop_event)
        log.info("autopilot running at %g Hz (%s, %s); CAN %s/%s; sensors from %s", self.cfg.loop.rate_hz,
                 self.cfg.controller.type, self.guidance_name, self.cfg.can.interface, self.cfg.can.channel,
                 self.cfg.link.sensor_endpoint)
        try:
            self.loop.run(until_s=None if duration_s is None else self.clock.now_s() + duration_s)
        finally:
            self.notifier.stopping()
            self.driver.stop()
            log.info("thrusters commanded to zero; schedule:\n%s", self.loop.format_table())
        return self.report()

    def report(self) -> dict:
        stats = self.loop.stats.summary()
        return {
            "loop_rate_hz": self.cfg.loop.rate_hz, "ticks": stats["ticks"], "overruns": stats["overruns"],
            "overrun_fraction": stats["overrun_fraction"], "skipped_ticks": stats["skipped_ticks"],
            "tick_lateness_p50_ms": stats["lateness_ms_p50"], "tick_lateness_p99_ms": stats["lateness_ms_p99"],
            "tick_lateness_max_ms": stats["lateness_ms_max"], "can_frames_tx": self.driver.frames_tx,
            "can_frames_rx": self.driver.frames_rx, "can_bad_frames": self.driver.bad_frames,
            "can_bad_frame_kinds": {k: v for k, v in self.driver.reassembler.counters.items() if v and k != "decoded"},
            "can_send_errors": self.driver.send_errors, "sensor_samples_rx": self.subscriber.samples_received,
            "sensor_samples_malformed": self.subscriber.malformed, "faults": self.faults,
            "warnings": sorted(self.warnings), "state": self.state, "guidance": self.guidance_name,
            "guidance_t0_s": self.guidance_t0_s, "commands_sent": self.commands_sent,
            "tasks": stats.get("tasks", {}), **self.latency.summary(),
        }

    def close(self) -> None:
        self.subscriber.close()
        self.telemetry.close()
        self.driver.close()
        self.session.close()
