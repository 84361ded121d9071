"""`autopilot run`: the onboard daemon.

One fixed-rate loop (autopilot/runtime/loop.py) runs the schedule table below. The daemon is
given its ports (autopilot/runtime/ports.py): on the vessel and in hardware-in-the-loop sensor
samples arrive on Zenoh (or a serial, UDP or CAN wire) and ESC status on CAN, each into a
latest-value mailbox on its own thread, and the ground-station link (autopilot/mavlink/server.py)
runs on a thread of its own and queues requests (arm, mode, mission, parameters, targets); in
process (simulator/inprocess.py) the plant, the simulated ESCs on a virtual CAN bus and a
ground-station queue stand in, on the simulated clock. Each control tick is read -> update -> write:

    read     the ports, the mailboxes; supervise (runtime/supervisor.py), estimate
    update   the commander (runtime/commander.py: arming, modes, failsafes, fault episodes)
             decides; the running mode's update() (guidance/navigator.py) gives a reference for
             the controller, MANUAL's open-loop command, or nothing
    write    the thrusters, once: esc.RawCommand of the shaft speeds, or of zeros

States:

    waiting  no fresh position and heading yet: thrusters at zero
    active   estimating (and controlling when armed)
    fault    a sensor is stale or its samples are rejected: thrusters at zero until fresh data
             returns; or the estimate is unhealthy (no sample accepted by the estimator's
             gates for failsafe.estimate_timeout_s, or an inconsistent state): FS_EKF_ACTION,
             station keeping on dead reckoning for failsafe.dead_reckon_s, or zero thrust

A CAN send failure (the bus refused a frame, e.g. its interface is down) is a fault episode of
its own, "can: send failed", reported while it lasts (log, telemetry `faults`, the report's
`faults`, STATUSTEXT); it ends at the next frame the bus takes.
"""
from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot import vehicle as v
from autopilot.allocation import NonFiniteDemand
from autopilot.battery import battery_reading
from autopilot.controllers import make_controller
from autopilot.estimation.registry import ESTIMATORS, estimator_for, make_checked_estimator
from autopilot.flightlog.recorder import FlightRecorder
from autopilot.guidance.governor import make_governor
from autopilot.mavlink.params import ParamStore, apply_stored
from autopilot.messages import Reference
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import Limits
from autopilot.mission import fence
from autopilot.mission.store import MissionStore, fence_store
from autopilot.modes import Mode, VehicleHealth
from autopilot.pipeline import ControlPipeline
from autopilot.runtime import commander as cmd
from autopilot.runtime import counters
from autopilot.guidance.navigator import ManualMap, Navigator, OpenLoop, mission_settings
from autopilot.runtime.clock import MonotonicClock
from autopilot.runtime.commander import Commander
from autopilot.runtime.latency import SensorToCommandLatency
from autopilot.runtime.loop import FixedRateLoop, SampleTrigger, Task, divisor_rate
from autopilot.common.mailbox import Mailbox
from autopilot.runtime.ports import socket_ports
from autopilot.common.files import remove_orphaned_temporaries
from autopilot.runtime.sdnotify import SystemdNotifier
from autopilot.runtime.supervisor import assess
from drivers.sensor_intake import SampleIntake
from drivers.sensor_sources import sensor_timeouts_s
from drivers.thruster_driver import FAULTED as DRIVER_FAULTED

log = logging.getLogger("autopilot")

WAITING, ACTIVE, FAULT = cmd.WAITING, cmd.ACTIVE, cmd.FAULT
SENSORS = ("position", "heading")
CAN_FAULT, CONTROL_FAULT = cmd.CAN_FAULT, cmd.CONTROL_FAULT


STATE_FILES = ("mission.json", "fence.json", "params.json", "signing.json")
START_MODES = {"hold": None, "station_keeping": Mode.LOITER, "circle": Mode.CIRCLE}
_LOG_LEVEL = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.ERROR, 3: logging.ERROR, 4: logging.WARNING}


def state_dir(cfg) -> Path:
    return Path(cfg.storage.state_dir).expanduser()


class Daemon:
    def __init__(self, cfg, clock=None, guidance: str | None = None, ports=None):
        """ports: a factory, called with the daemon, that returns its Ports (default: sockets)."""
        for name in STATE_FILES:  # a kill during a save leaves its temporary file behind
            remove_orphaned_temporaries(state_dir(cfg) / name)
        self.params_store = ParamStore(state_dir(cfg))
        cfg = apply_stored(cfg, self.params_store.load())  # values set over MAVLink survive restarts
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.boot_t_s = self.clock.now_s()
        self.guidance_name = guidance or cfg.autopilot.guidance
        self.dt_s = 1.0 / cfg.loop.rate_hz
        self.commander = Commander(cfg)  # armed, mode, state, fault episodes and failsafes
        self.sample_trigger = SampleTrigger()  # a fresh fix or heading starts the tick (loop.sample_trigger_window)
        # Only where ticks start on samples: on the fixed grid (the in-process ports) nobody waits
        # for the notification, and it cost 2% of an experiment's tick.
        triggered = cfg.loop.sample_trigger_window > 0
        self.mailboxes = {name: Mailbox(self.sample_trigger.notifier(name) if triggered and name in SENSORS else None)
                          for name in (*SENSORS, "yaw_rate")}
        self.intake = SampleIntake(self.mailboxes, self.clock, max_future_s=cfg.failsafe.max_future_s)
        self._set_timeouts(cfg)
        self.notifier = SystemdNotifier()
        self.pipeline: ControlPipeline | None = None
        self.guidance_t0_s: float | None = None  # when the start mode (or the last mode) began
        self._used = {name: None for name in SENSORS}  # the sample objects already fed in
        self._sensor_fault = False  # last tick's sensors were stale or rejected: restart the estimator
        self._dead_reckon_eta: np.ndarray | None = None  # where station keeping holds meanwhile
        self.estimator_events: deque[dict] = deque(maxlen=1000)  # glitches and resets, for the report
        self._last = {"nav": None, "ref": None, "n_rps": np.zeros(len(cfg.thrusters.names))}
        self.commands_sent = 0
        self.latency = SensorToCommandLatency()
        # The same from the sample's arrival in its mailbox: the daemon's own part of it.
        self.latency_in_daemon = SensorToCommandLatency("arrival_to_command")
        self._fresh_arrival_s: list[float] = []
        self._fresh_t_s: list[float] = []  # stamps of the samples this tick's command answers
        self.loop: FixedRateLoop | None = None
        # Vehicle state: armed, mode, home, mission; and the link to ground stations.
        self.frame = LocalFrame(cfg.mavlink.origin_lat_deg, cfg.mavlink.origin_lon_deg,
                                first_fix=cfg.gnss.origin == "first_fix" and cfg.gnss.source != "zenoh")
        self.mission_store = MissionStore(state_dir(cfg))
        self.navigator = Navigator(self.frame, mission_settings(cfg), make_governor(cfg), stick_map=ManualMap(cfg))
        # Loaded through the upload's checks: a mission an upload would refuse is set aside.
        self.navigator.mission, mission_problem = self.mission_store.load_checked(self.limits(), self.frame.distance_m)
        self.fence_store = fence_store(state_dir(cfg))  # the geofence's items (MISSION_TYPE_FENCE)
        self.fence_items, fence_problem = self.fence_store.load_checked(self.limits(), self.frame.distance_m)
        self._fence_origin = None  # the local origin the commander's fence zones were made in
        self._make_fence_zones()
        self.reached: deque[int] = deque(maxlen=1000)  # mission items reached, in order (the latest 1000)
        self._battery = None  # this tick's BatteryReading (None: unknown)
        self._health = VehicleHealth(sensors_fresh=False, escs_alive=False)
        self._zero = np.zeros(len(cfg.thrusters.names))
        self.snapshots: Mailbox = Mailbox()
        self.requests, self.events = v.Inbox(), v.Inbox()
        self.flightlog = FlightRecorder(cfg, self.clock, self.boot_t_s, say=self._say,  # docs/logging.md
                                        mission=lambda: self.navigator.mission, frame=self.frame,
                                        guidance=self.guidance_name)
        self.events = self.flightlog.tap(self.events)  # STATUSTEXTs and items reached go into the log too
        for problem in (mission_problem, fence_problem):
            if problem:
                self._say(4, problem)
        # The ports: sensors, thrusters, ground link (sockets by default; in-process ones in
        # simulator/inprocess.py). A factory that fails closes what it opened.
        self.ports = (ports or socket_ports)(self)
        p = self.ports
        self.driver, self.telemetry, self.ground = p.driver, p.telemetry, p.ground
        if self.ground is not None and hasattr(self.ground, "logs"):
            self.ground.logs = self.flightlog.transfer()  # log download (LOG_REQUEST_LIST, ...)
        self.wire, self.can_sensors = p.wire, p.can_sensors
        if self.navigator.mission:
            log.info("stored mission: %d items (%s)", len(self.navigator.mission), self.mission_store.path)

    # What the commander decided, as the daemon's own (the report, the link and tests read these).
    state = property(lambda self: self.commander.state)
    armed = property(lambda self: self.commander.armed)
    faults = property(lambda self: self.commander.faults)
    warnings = property(lambda self: self.commander.warnings)
    mode_log = property(lambda self: self.commander.mode_log)
    # What the last tick did: the shaft speeds written (zeros when it stopped the thrusters), the
    # reference it steered to (None: none) and its estimate (None while it had none).
    last_n_rps = property(lambda self: self._last["n_rps"])
    last_reference = property(lambda self: self._last["ref"])
    last_nav = property(lambda self: self._last["nav"])

    def limits(self) -> Limits:
        mc = self.cfg.mission
        return Limits(mc.max_items, mc.max_range_m, mc.max_speed_mps)

    def home_item(self):
        home = self.navigator.home_xy
        if home is None:
            return None
        from autopilot.mission.items import FRAME_GLOBAL_INT, NAV_WAYPOINT, MissionItem

        lat, lon = self.frame.to_global(*home)
        return MissionItem(seq=0, frame=FRAME_GLOBAL_INT, command=NAV_WAYPOINT, x=round(lat * 1e7), y=round(lon * 1e7))

    # -- the control task --------------------------------------------------------------------
    def control(self, now_s: float) -> None:
        """One tick: read (ports, mailboxes, supervise, estimate) -> update (commander, the mode's
        update(), controller) -> write (the thrusters, once)."""
        started_s = self.clock.now_s()
        if self.ports.read is not None:
            self.ports.read(now_s)
        self._note_can(now_s)
        samples = {name: self.mailboxes[name].get() for name in SENSORS}
        escs = [m.get() for m in self.driver.esc_status]  # read once a tick: what the log says it saw
        battery = self.driver.battery.get()
        health = assess(now_s, samples, [t for _, t in escs], sensor_timeout_s=self.sensor_timeout_s,
                        esc_timeout_s=self.cfg.esc.status_timeout_s, thruster_names=self.cfg.thrusters.names,
                        rejections=self.intake.latest_rejection)
        nav = estimate = None
        if health.ok:
            fix, heading = samples["position"][0], samples["heading"][0]
            if self.pipeline is None or self._sensor_fault:
                self._start(now_s, fix, heading)
            self._feed(fix, heading, samples["position"][1], samples["heading"][1])
            nav = self.pipeline.estimate(now_s)
            estimate = self._check_estimate(now_s)
            if not estimate.ok:
                health = replace(health, faults=(f"estimate: {estimate.reason}",))
            self._last["nav"] = nav
        self._sensor_fault = estimate is None and self.pipeline is not None
        c = self.commander
        c.note_health(now_s, tuple(health.faults), tuple(health.warnings), started=self.pipeline is not None)
        self._health = VehicleHealth(sensors_fresh=nav is not None, escs_alive=not health.warnings,
                                     faults=tuple(health.faults), warnings=tuple(health.warnings),
                                     position_ok=estimate is not None and not estimate.position_glitch,
                                     heading_ok=estimate is not None and not estimate.heading_glitch,
                                     estimate_ok=estimate is not None and estimate.ok,
                                     battery_ok=not c.battery_failsafe.triggered, fence=c.fence.prearm(),
                                     mission_items=len(self.navigator.mission),
                                     home_set=self.navigator.home_xy is not None)
        self._apply_requests(now_s, nav)
        live = self._live_health()  # after the requests: a mission or home may just have changed
        if c.start_mode is not None:
            c.auto_start(now_s, live, f"autopilot.guidance = {self.guidance_name}")
            self._enter_modes(now_s, nav)
        heard_s = None if self.ground is None else self.ground.gcs_last_heard_s
        if self.ground is not None:
            c.check_gcs(now_s, heard_s, live)
            self._enter_modes(now_s, nav)
        self._check_battery(now_s, nav, live, escs, battery)
        if c.fence.enabled and estimate is not None and estimate.ok:
            self._check_fence(now_s, nav, live)
        controlling = c.armed and self._last["ref"] is not None and c.mode != Mode.MANUAL
        action = c.action(now_s, estimate is not None, estimate is not None and estimate.ok, controlling)
        # update: the mode's output (or the failsafe's reference) -> shaft speeds
        out = None
        if action == cmd.STEER:
            self._dead_reckon_eta = None
            out = self.navigator.update(nav, now_s) if c.armed else None  # the mode's update(), once a tick
            self._last["ref"] = out if isinstance(out, Reference) else None
        elif action != cmd.ZERO:
            out = self._dead_reckon(now_s, nav, action)
        n_rps, by, beyond_capacity = None, None, False
        if isinstance(out, Reference):
            n_rps, beyond_capacity = self._control(nav, out)
            by = None if n_rps is None else "control"
        elif isinstance(out, OpenLoop):
            n_rps, by = out.n_rps, "open_loop"
        if by != "control" and self.pipeline is not None:
            self.pipeline.coast()  # the controller does not drive the thrusters: the estimator's input is zero
        # write: once a tick, whatever was decided
        self._write(n_rps, by)
        c.note_capacity(now_s, beyond_capacity)
        self.navigator.note_capacity(beyond_capacity, self.dt_s)  # the path-speed governor
        self._publish_events()
        self.flightlog.tick(now_s, now_s - getattr(self.loop, "due_s", now_s), started_s, c.state, c.armed, c.mode,
                            beyond_capacity, nav, self._last["ref"] if nav is not None else None, self._last["n_rps"],
                            self.pipeline and self.pipeline.controller, self.intake, escs, c.faults, heard_s, c.mode_log,
                            samples=samples, battery=battery, driver=self.driver)

    def _check_estimate(self, now_s: float):
        """The estimator's glitch and reset events as STATUSTEXT, and its health now."""
        estimator = self.pipeline.estimator
        for event in estimator.events():
            self._say(event.severity, event.text)
            if event.kind in ("glitch", "reset", "inconsistent"):
                self.estimator_events.append({"t_s": now_s, "kind": event.kind, "channel": event.channel,
                                              "text": event.text})
        return estimator.health(now_s, self.estimate_timeout_s)

    def _dead_reckon(self, now_s: float, nav, action: str):
        """FS_EKF_ACTION while the estimate is unhealthy (the commander decides how long): hold the
        position where it went bad on the prediction, else zero thrust."""
        if self._dead_reckon_eta is None:
            self._dead_reckon_eta = np.array(nav.eta, dtype=float)
        if action == cmd.STOP:
            self._last["ref"] = None
            return None
        ref = Reference(t_s=now_s, eta_d=self._dead_reckon_eta, eta_d_dot=np.zeros(3))
        self._last["ref"] = ref
        return ref

    def _control(self, nav, ref) -> tuple[np.ndarray | None, bool]:
        """Controller -> shaft speeds and whether the demand was beyond capacity. A non-finite
        demand or command is a fault with zero thrust and a fresh controller (what it learned may
        be what went non-finite), never thrust and never an exception."""
        try:
            out = self.pipeline.control(nav, ref, self.dt_s)
            finite = all(math.isfinite(x) for x in out.n_rps.tolist())
        except NonFiniteDemand:
            finite = False
        self.commander.note_control(self.clock.now_s(), finite)
        if finite:
            self.flightlog.control(out)
            self.commander.note_heading_recovery(self.clock.now_s(), out.recovering_heading)
        if not finite:
            self.pipeline.controller.reset()
            return None, False
        return out.n_rps, out.beyond_capacity

    def _feed(self, fix, heading, fix_arrival_s=None, heading_arrival_s=None) -> None:
        self._fresh_t_s, self._fresh_arrival_s = [], []
        if fix is not self._used["position"]:
            self.pipeline.on_position(fix)
            self.flightlog.position(fix, math.nan if fix_arrival_s is None else fix_arrival_s,
                                    self.pipeline.estimator.position)
            self._used["position"] = fix
            self._fresh_t_s.append(fix.t_s)
            if fix_arrival_s is not None:
                self._fresh_arrival_s.append(fix_arrival_s)
        if heading is not self._used["heading"]:
            self.pipeline.on_heading(heading)
            self.flightlog.heading(heading, math.nan if heading_arrival_s is None else heading_arrival_s,
                                   self.pipeline.estimator.heading)
            self._used["heading"] = heading
            self._fresh_t_s.append(heading.t_s)
            if heading_arrival_s is not None:
                self._fresh_arrival_s.append(heading_arrival_s)

    def _write(self, n_rps, by: str | None) -> None:
        """The one write of the thrusters, at the end of every tick. by: what decided it, "control"
        (the controller), "open_loop" (MANUAL's sticks) or None (zero: disarmed, HOLD, a fault)."""
        if by is None:
            n_rps = self._zero
        self._last["n_rps"] = n_rps
        self.driver.send(n_rps)
        if by is not None:
            self.commands_sent += 1
        if by == "control":
            sent_s = self.clock.now_s()
            self.latency.answered(self._fresh_t_s, sent_s)
            self.latency_in_daemon.answered(self._fresh_arrival_s, sent_s)

    def _start(self, now_s: float, fix, heading) -> None:
        """(Re)start estimation from the fresh samples; the controller keeps what it learned."""
        eta = np.array([fix.x_n_m, fix.y_e_m, heading.psi_rad])
        estimator = make_checked_estimator(self.cfg.estimator, auto=ESTIMATORS[self.cfg.controller.type])
        estimator.reset(max(fix.t_s, heading.t_s), eta)
        self.flightlog.restarted(estimator.position, estimator.heading)
        if self.pipeline is None:
            self.pipeline = ControlPipeline(estimator, make_controller(self.cfg, self.dt_s))
            self.navigator.home_xy = (float(eta[0]), float(eta[1]))  # as ArduPilot: home at the first fix
            log.info("sensors fresh at [%.3f, %.3f, %.3f]; home set", *eta)
            self.notifier.ready(f"{self.guidance_name}")
            # autopilot.guidance may ask to go without a ground station: as soon as the checks pass
            self.commander.begin(START_MODES[self.guidance_name])
        else:
            self.pipeline.estimator = estimator
            log.warning("fresh data again: leaving fault state")
        self._used = {"position": fix, "heading": heading}

    # -- requests from the ground station (and the start mode), applied between ticks --------
    def _apply_requests(self, now_s: float, nav) -> None:
        for request in self.requests.drain():
            self.flightlog.request(now_s, request)
            try:
                self._apply(request, now_s, nav)
            except Exception:  # a request that cannot be applied must not stop the loop
                log.exception("request %r failed", request)
                self._say(3, f"{type(request).__name__} failed")

    def _apply(self, r, now_s: float, nav) -> None:
        c = self.commander
        if isinstance(r, v.Arm):
            if c.request_arm(now_s, r.armed, self._live_health(), r.why, r.force) and r.armed and nav is not None:
                self.navigator.home_xy = (float(nav.eta[0]), float(nav.eta[1]))
        elif isinstance(r, v.SetMode):
            c.request_mode(now_s, r.mode, self._live_health(), r.why)
        elif isinstance(r, v.NewMission):
            self.navigator.set_mission(list(r.items))
            if c.mode == Mode.AUTO:  # in AUTO the new mission starts over from item 1 at once
                c.switch_silently(Mode.AUTO if len(r.items) > 1 else Mode.LOITER)
            log.info("mission replaced: %d items", len(r.items))
        elif isinstance(r, v.NewFence):
            self.set_fence(list(r.items))
        elif isinstance(r, v.SetMissionCurrent):
            if self.navigator.set_current(r.seq, nav, now_s):  # the running item again: nothing to do
                self._say(6, f"mission: current item {r.seq}")
        elif isinstance(r, v.GuidedTarget):
            if c.mode == Mode.GUIDED and nav is not None:
                self.navigator.guided_target(r.x_n_m, r.y_e_m, r.psi_rad, nav, now_s)
                log.info("GUIDED target [%.2f, %.2f]", r.x_n_m, r.y_e_m)
        elif isinstance(r, v.GuidedReference):
            if c.mode == Mode.GUIDED and nav is not None:
                self.navigator.modes[Mode.GUIDED].follow(r.reference)
        elif isinstance(r, v.ChangeSpeed):
            self.navigator.change_speed(r.speed_mps)
        elif isinstance(r, v.NewConfig):
            self._retune(r.cfg, r.key)
        elif isinstance(r, v.ManualSticks):
            self.navigator.modes[Mode.MANUAL].sticks = r
        self._enter_modes(now_s, nav)

    def _enter_modes(self, now_s: float, nav) -> None:
        """Start the reference of each mode the commander entered (armed: from where the vessel is;
        disarmed: none until it arms)."""
        for mode in self.commander.entries():
            self.navigator.enter(mode, nav if self.commander.armed else None, now_s)
            self.guidance_t0_s = now_s

    def _live_health(self) -> VehicleHealth:
        """This tick's sensor and ESC health with the mission and home as they are now (a request
        earlier in the same tick may just have changed them)."""
        h, items, home_set = self._health, len(self.navigator.mission), self.navigator.home_xy is not None
        if h.mission_items == items and h.home_set == home_set:
            return h  # (dataclasses.replace costs 5 us, and this runs every tick)
        self._health = h = replace(h, mission_items=items, home_set=home_set)
        return h

    def _set_timeouts(self, cfg) -> None:
        """Per sensor, how old is stale (and too old to fuse); and how long without an accepted
        sample the estimate is unhealthy: never shorter than a sensor's own period."""
        self.sensor_timeout_s = sensor_timeouts_s(cfg)
        self.intake.set_max_age(self.sensor_timeout_s)
        self.estimate_timeout_s = max(cfg.failsafe.estimate_timeout_s, self.sensor_timeout_s["position"],
                                      self.sensor_timeout_s["heading"])

    def _retune(self, cfg, key: str) -> None:
        """A parameter set over MAVLink, between ticks: every running object takes what it uses
        from the new configuration (PX4's updateParams()); the supervisor reads self.cfg each tick."""
        self.cfg = cfg
        self.flightlog.params(self.clock.now_s(), cfg)
        self._set_timeouts(cfg)
        for part in (self.pipeline, self.navigator, self.commander, self.ground):
            if part is not None:
                part.update_params(cfg)

    def params_in_use(self) -> dict:
        """The live parameters as the running objects hold them (what the parameter test checks)."""
        used = {"failsafe.sensor_timeout_s": min(self.sensor_timeout_s.values()),
                "esc.status_timeout_s": self.cfg.esc.status_timeout_s,
                # (the floor of self.estimate_timeout_s)
                "failsafe.estimate_timeout_s": self.cfg.failsafe.estimate_timeout_s}
        for part in (self.pipeline, self.navigator, self.commander, self.ground):
            if part is not None:
                used.update(part.params_in_use())
        return used

    def _check_battery(self, now_s: float, nav, live: VehicleHealth, escs, battery) -> None:
        """The battery from this tick's ESC status (or monitor), and its failsafe (autopilot/battery.py)."""
        self._battery = battery_reading(escs, battery, now_s, self.cfg.esc.status_timeout_s)
        voltage_v = math.nan if self._battery is None else self._battery.voltage_v
        if self.commander.check_battery(now_s, voltage_v, live):
            self._health = replace(self._health, battery_ok=False)
            self._enter_modes(now_s, nav)

    def _check_fence(self, now_s: float, nav, live: VehicleHealth) -> None:
        """The geofence at a healthy estimate (a glitch rejected by the gates never breaches it)."""
        if (self.frame.lat0_deg, self.frame.lon0_deg) != self._fence_origin:  # moved at the first fix
            self._make_fence_zones()
        self.commander.check_fence(now_s, float(nav.eta[0]), float(nav.eta[1]), self.navigator.home_xy, live)
        self._enter_modes(now_s, nav)

    def set_fence(self, items: list) -> None:
        """A new geofence (already checked and stored): in use from the next tick."""
        self.fence_items = list(items)
        self._make_fence_zones()
        log.info("fence replaced: %d items", len(items))

    def _make_fence_zones(self) -> None:
        """The fence's items are lat/lon: its zones are made in the local frame as it is now."""
        self.commander.fence.zones = fence.zones(self.fence_items, self.frame.item_position)
        self._fence_origin = (self.frame.lat0_deg, self.frame.lon0_deg)

    # -- what the link sees ------------------------------------------------------------------
    def _say(self, severity: int, text: str) -> None:
        (log.warning if severity <= 4 else log.info)("%s", text)
        self.events.put(v.StatusText(severity, text))

    def _publish_events(self) -> None:
        for event in self.commander.events():
            log.log(_LOG_LEVEL.get(event.severity, logging.INFO), "%s", event.log_text or event.text)
            if event.status:
                self.events.put(v.StatusText(event.severity, event.text))
        for kind, seq in self.navigator.events():
            if kind == "reached":
                self.reached.append(seq)
                self.events.put(v.ItemReached(seq))
                log.info("mission item %d reached", seq)
            elif kind == "finished":
                self._say(6, f"Mission complete (item {seq})")
        if self.ground is None:
            self.events.drain()  # no ground link reads them: they must not pile up

    def publish_snapshot(self, now_s: float) -> None:
        """The vehicle as the ground-station link sees it (a task of its own: 20 Hz is plenty)."""
        nav = self._last["nav"] if self.state == ACTIVE else None
        eta = eta_dot = None
        if nav is not None:
            psi = float(nav.eta[2])
            c, s_ = math.cos(psi), math.sin(psi)
            u, vv, r = (float(x) for x in nav.nu)
            eta, eta_dot = tuple(float(x) for x in nav.eta), (c * u - s_ * vv, s_ * u + c * vv, r)
        ref = self._last["ref"]
        nav_ = self.navigator
        total = len(nav_.mission)
        state = (v.MISSION_STATE_NO_MISSION if total < 2 else v.MISSION_STATE_COMPLETE if nav_.mission_finished
                 else v.MISSION_STATE_ACTIVE if self.commander.mode == Mode.AUTO and self.armed
                 else v.MISSION_STATE_PAUSED if nav_.mission_seq > 1 else v.MISSION_STATE_NOT_STARTED)
        self.snapshots.put(v.VehicleSnapshot(
            t_s=now_s, boot_t_s=self.boot_t_s, armed=self.armed, mode=self.commander.mode, state=self.state,
            health=self._live_health(), eta=eta, eta_dot=eta_dot, eta_d=None if ref is None else tuple(map(float, ref.eta_d)),
            home_xy=nav_.home_xy, mission_seq=nav_.mission_seq if total else 0, mission_total=total,
            mission_state=state, n_cmd_rps=tuple(float(x) for x in self._last["n_rps"]),
            n_limit_rps=min(self.cfg.plant.max_shaft_speed_rps, self.cfg.esc.full_scale_rps),
            **counters.readings(self, now_s)), now_s)

    def _note_can(self, now_s: float) -> None:
        d = self.driver
        self.commander.note_can(now_s, d.state == DRIVER_FAULTED, d.send_errors, d.last_send_error)

    # -- slower tasks ------------------------------------------------------------------------
    def publish_telemetry(self, now_s: float) -> None:
        nav, ref = self._last["nav"], self._last["ref"]
        leg = self.navigator.leg() if self.armed else None
        self.telemetry.put("telemetry", {
            "t_s": now_s, "eta": None if nav is None else nav.eta.tolist(),
            "eta_d": None if ref is None else ref.eta_d.tolist(), "n_cmd_rps": np.asarray(self._last["n_rps"]).tolist(),
            "faults": self.commander.current_faults(), "reached": list(self.reached)[-20:],
            "leg": type(leg).__name__ if leg is not None else None, "leg_t0_s": getattr(leg, "t0_s", None),
            **counters.vehicle(self), **counters.counters(self, now_s)})

    def watchdog(self, now_s: float) -> None:
        self.notifier.watchdog()

    def status_line(self, now_s: float) -> None:
        stats = self.loop.stats.summary() if self.loop else {}
        log.info("state %s | ticks %s overruns %s lateness p99 %.3f ms | CAN tx %d rx %d bad %d | sensor samples %d bad %d",
                 self.state, stats.get("ticks"), stats.get("overruns"), stats.get("lateness_ms_p99", math.nan),
                 self.driver.frames_tx, self.driver.frames_rx, self.driver.bad_frames,
                 self.intake.samples_received, self.ports.malformed)

    # -- lifecycle ---------------------------------------------------------------------------
    def schedule(self) -> list[Task]:
        rate = self.cfg.loop.rate_hz
        tasks = [*self.ports.tasks, Task("control", rate, 0.5 * self.dt_s, self.control),
                 Task("telemetry", divisor_rate(self.cfg.autopilot.telemetry_rate_hz, rate), 0.002, self.publish_telemetry),
                 Task("status_log", divisor_rate(1.0 / self.cfg.autopilot.status_log_period_s, rate), 0.002,
                      self.status_line)]
        if self.ground is not None:
            tasks.append(Task("mavlink_snapshot", divisor_rate(20.0, rate), 0.002, self.publish_snapshot))
        if self.notifier.watchdog_period_s:
            tasks.append(Task("watchdog", divisor_rate(1.0 / self.notifier.watchdog_period_s, rate), 0.001,
                              self.watchdog))
        return tasks + list(self.ports.after)

    def run(self, stop_event: threading.Event, duration_s: float | None = None) -> dict:
        self.ports.start()
        self.loop = FixedRateLoop(self.clock, self.cfg.loop.rate_hz, self.schedule(), stop_event=stop_event,
                                  trigger=self.sample_trigger,
                                  trigger_window_s=self.cfg.loop.sample_trigger_window / self.cfg.loop.rate_hz,
                                  trigger_gather_s=min(self.cfg.loop.sample_gather_s,
                                                       self.cfg.loop.sample_trigger_window / self.cfg.loop.rate_hz),
                                  phase_lock=self.cfg.loop.sample_phase_lock)
        log.info("autopilot running at %g Hz (%s controller, %s estimator, %s); CAN %s/%s; sensors from %s",
                 self.cfg.loop.rate_hz, self.cfg.controller.type, estimator_for(self.cfg), self.guidance_name,
                 self.cfg.can.interface, self.cfg.can.channel, self.cfg.link.sensor_endpoint)
        # A woken control thread waits for the GIL up to the switch interval while a receive
        # thread decodes; Python's 5 ms is half a period at 100 Hz.
        sys.setswitchinterval(self.cfg.autopilot.gil_switch_interval_s)
        cpu0_s, wall0_s = time.process_time(), self.clock.now_s()  # the process's CPU use while it runs
        try:
            self.loop.run(until_s=None if duration_s is None else self.clock.now_s() + duration_s)
        finally:
            wall_s = self.clock.now_s() - wall0_s
            self.cpu_fraction = (time.process_time() - cpu0_s) / wall_s if wall_s > 0 else None
            self.notifier.stopping()
            self.driver.stop()
            self.flightlog.close()
            if self.ground is not None:
                self.ground.stop()
            log.info("thrusters commanded to zero; schedule:\n%s", self.loop.format_table())
        return self.report()

    def report(self) -> dict:
        stats = self.loop.stats.summary()
        return {
            "loop_rate_hz": self.cfg.loop.rate_hz, "ticks": stats["ticks"], "overruns": stats["overruns"],
            "overrun_fraction": stats["overrun_fraction"], "skipped_ticks": stats["skipped_ticks"],
            "tick_lateness_p50_ms": stats["lateness_ms_p50"], "tick_lateness_p99_ms": stats["lateness_ms_p99"],
            "tick_lateness_max_ms": stats["lateness_ms_max"], "tick_start_gap_max_ms": stats["start_gap_ms_max"],
            "triggered_ticks": stats["triggered_ticks"],
            "phase_shifts": stats["phase_shifts"], "phase_shift_ms_total": stats["phase_shift_ms_total"],
            "tasks": stats.get("tasks", {}), "cpu_fraction_of_one_core": getattr(self, "cpu_fraction", None),
            "sensor_source": self.cfg.gnss.source, "heading_source": self.cfg.heading.source,
            "estimator_events": list(self.estimator_events), "faults": self.faults,
            "modes": list(self.mode_log), "reached": list(self.reached),
            **counters.vehicle(self), **counters.counters(self, self.clock.now_s()),
            **self.latency.summary(), **self.latency_in_daemon.summary(),
            "params_in_use": self.params_in_use(), **self.flightlog.report(),
        }

    def close(self) -> None:
        """Close the ports (whatever is open) and the flight log."""
        self.ports.close()
        self.flightlog.close()
