"""`autopilot run`: the onboard daemon.

One fixed-rate loop (autopilot/runtime/loop.py) runs the schedule table below. Sensor samples
arrive on Zenoh and ESC status on CAN, each into a latest-value mailbox on its own thread; the
ground-station link (autopilot/mavlink/server.py) runs on a thread of its own and queues requests
(arm, mode, mission, parameters, targets) that the control task applies between ticks. The control
task reads the mailboxes, supervises, estimates, and, armed in a mode with a reference, runs
guide -> control and writes esc.RawCommand; otherwise it commands zero. States:

    waiting  no fresh position and heading yet: thrusters at zero
    active   estimating (and controlling when armed)
    fault    a sensor is stale or its samples are rejected: thrusters at zero until fresh data
             returns; or the estimate is unhealthy (no sample accepted by the estimator's
             gates for failsafe.estimate_timeout_s, or an inconsistent state): FS_EKF_ACTION,
             station keeping on dead reckoning for failsafe.dead_reckon_s, or zero thrust

Modes and arming are autopilot/modes.py's (ArduPilot Rover's numbers). A CAN send failure (the bus
refused a frame, e.g. its interface is down) is a fault episode of its own, "can: send failed",
reported while it lasts (log, telemetry `faults`, the report's `faults`, STATUSTEXT); it ends at
the next frame the bus takes.
"""
from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot import vehicle as v
from autopilot.allocation import (
    NonFiniteDemand,
    PseudoInverseAllocator,
    saturate,
    thrust_to_shaft_speed,
)
from autopilot.battery import BatteryFailsafe, battery_reading
from autopilot.controllers import make_controller
from autopilot.estimation.registry import (
    ESTIMATORS,
    estimator_for,
    make_checked_estimator,
)
from autopilot.guidance.governor import make_governor
from autopilot.mavlink.params import ParamStore, apply_stored
from autopilot.messages import Reference
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import Limits
from autopilot.mission.store import MissionStore
from autopilot.modes import (
    GcsFailsafe,
    Mode,
    VehicleHealth,
    mode_refusal,
    prearm_failures,
)
from autopilot.pipeline import ControlPipeline
from autopilot.runtime.clock import MonotonicClock
from autopilot.runtime.latency import SensorToCommandLatency
from autopilot.runtime.loop import FixedRateLoop, SampleTrigger, Task, divisor_rate
from autopilot.common.mailbox import Mailbox
from autopilot.runtime.navigator import Navigator, mission_settings
from autopilot.common.files import remove_orphaned_temporaries
from autopilot.runtime.sdnotify import SystemdNotifier
from autopilot.runtime.supervisor import assess
from drivers.can_bus import open_bus
from drivers.dronecan_sensors import open_can_sensors
from drivers.sensor_intake import SampleIntake
from drivers.sensor_link import Publisher, SensorSubscriber
from drivers.sensor_sources import open_wire_source, sensor_timeouts_s, zenoh_sensors
from drivers.thruster_driver import FAULTED as DRIVER_FAULTED
from drivers.thruster_driver import ThrusterDriver
from drivers.zenoh_session import open_session

log = logging.getLogger("autopilot")

WAITING, ACTIVE, FAULT = "waiting", "active", "fault"
SENSORS = ("position", "heading")
CAN_FAULT = "can: send failed"
CONTROL_FAULT = "control: non-finite demand"


STATE_FILES = ("mission.json", "params.json", "signing.json")
LINK_SWITCH_INTERVAL_S = 0.0005
START_MODES = {"hold": None, "station_keeping": Mode.LOITER, "circle": Mode.CIRCLE}
MANUAL_TIMEOUT_S = 1.0  # sticks older than this count as released
CAPACITY_CLEAR_S = 1.0  # a beyond-capacity episode ends after this long within capacity


class _ManualMap:
    """MANUAL mode: stick fractions -> force demand -> shaft speeds, open loop, through the
    pseudo-inverse and the nominal thruster map (the paper's K_T): no controller, no learning."""

    def __init__(self, cfg):
        self.max_force = np.array(cfg.mavlink.manual_max_force_n)
        self.allocator = PseudoInverseAllocator(np.array(cfg.thrusters.configuration))
        self.gain = np.array(cfg.pid.k_t_assumed) * cfg.vessel.rho_kgpm3 * np.asarray(cfg.thrusters.diameter_m) ** 4
        self.limit_rps = min(cfg.plant.max_shaft_speed_rps, cfg.esc.full_scale_rps)

    def shaft_speeds(self, sticks) -> np.ndarray:
        if sticks is None:
            return np.zeros(len(self.gain))
        tau = self.max_force * np.array([sticks.surge, sticks.sway, sticks.yaw])
        n_rps, _ = saturate(thrust_to_shaft_speed(self.allocator.allocate(tau), self.gain), self.limit_rps)
        return n_rps


def state_dir(cfg) -> Path:
    return Path(cfg.storage.state_dir).expanduser()


class Daemon:
    def __init__(self, cfg, clock=None, guidance: str | None = None):
        for name in STATE_FILES:  # a kill during a save leaves its temporary file behind
            remove_orphaned_temporaries(state_dir(cfg) / name)
        self.params_store = ParamStore(state_dir(cfg))
        cfg = apply_stored(cfg, self.params_store.load())  # values set over MAVLink survive restarts
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.boot_t_s = self.clock.now_s()
        self.guidance_name = guidance or cfg.autopilot.guidance
        self.dt_s = 1.0 / cfg.loop.rate_hz
        self.state = WAITING
        self.faults: list[dict] = []  # episodes: {"t_s", "reason"}
        self.warnings: set[str] = set()
        self.sample_trigger = SampleTrigger()  # a fresh fix or heading starts the tick (loop.sample_trigger_window)
        self.mailboxes = {name: Mailbox(self.sample_trigger.notifier(name) if name in SENSORS else None)
                          for name in (*SENSORS, "yaw_rate")}
        self.intake = SampleIntake(self.mailboxes, self.clock, max_future_s=cfg.failsafe.max_future_s)
        self._set_timeouts(cfg)
        self.notifier = SystemdNotifier()
        self.pipeline: ControlPipeline | None = None
        self.guidance_t0_s: float | None = None  # when the start mode (or the last mode) began
        self._used = {name: None for name in SENSORS}  # the sample objects already fed in
        self._active_faults: tuple[str, ...] = ()
        self._announced = False  # the active faults were said (the wait for the first samples is not)
        self._sensor_fault = False  # last tick's sensors were stale or rejected: restart the estimator
        self._dead_reckon_since_s: float | None = None  # when the estimate went unhealthy
        self._dead_reckon_eta: np.ndarray | None = None  # where station keeping holds meanwhile
        self._control_fault = False
        self.estimator_events: deque[dict] = deque(maxlen=1000)  # glitches and resets, for the report
        self._can_fault = False
        self._can_errors_before = 0  # the driver's send_errors when the bus last worked
        self._last = {"nav": None, "ref": None, "n_rps": np.zeros(len(cfg.thrusters.names))}
        self.commands_sent = 0
        self.beyond_capacity_ticks = 0  # ticks whose force demand was more than the thrusters have
        self.capacity_episodes = 0
        self._capacity_episode_since_s: float | None = None
        self._capacity_last_s = 0.0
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
        self.navigator = Navigator(self.frame, mission_settings(cfg), make_governor(cfg))
        # Loaded through the upload's checks: a mission an upload would refuse is set aside.
        self.navigator.mission, mission_problem = self.mission_store.load_checked(self._limits(), self.frame.distance_m)
        self.armed = False
        self.mode_log: deque[dict] = deque(maxlen=1000)  # {"t_s", "mode", "armed", "why"}
        self.reached: deque[int] = deque(maxlen=1000)  # mission items reached, in order (the latest 1000)
        self.gcs_failsafe = GcsFailsafe(cfg.mavlink.gcs_timeout_s, cfg.mavlink.gcs_failsafe_action)
        self.battery_failsafe = BatteryFailsafe(cfg.failsafe.batt_voltage_v, cfg.failsafe.batt_timer_s,
                                                cfg.failsafe.batt_action)
        self._battery = None  # this tick's BatteryReading (None: unknown)
        self._health = VehicleHealth(sensors_fresh=False, escs_alive=False)
        self._sticks: v.ManualSticks | None = None
        self._start_mode: Mode | None = None  # autopilot.guidance's mode, until it could arm
        self._manual = _ManualMap(cfg)
        self.snapshots: Mailbox = Mailbox()
        self.requests, self.events = v.Inbox(), v.Inbox()
        if mission_problem:
            self._say(4, mission_problem)
        # The ground link first: a bad endpoint or signing key fails here with a clear error,
        # before Zenoh and CAN threads exist that would keep a failed start from exiting.
        self.ground = self._open_ground_link() if cfg.mavlink.endpoints else None
        self.session = self.subscriber = self.telemetry = self.driver = self.wire = self.can_sensors = None
        try:
            self.session = open_session(connect=[cfg.link.sensor_endpoint], listen=[cfg.link.telemetry_endpoint])
            self.subscriber = SensorSubscriber(self.session, cfg.link.vessel_id, self.intake,
                                               max_payload_bytes=cfg.link.max_payload_bytes,
                                               sensors=zenoh_sensors(cfg))
            self.wire = open_wire_source(cfg, self.frame, self.intake, self.clock)
            self.can_sensors = open_can_sensors(cfg, self.frame, self.intake, self.clock)  # a CAN GNSS/compass
            self.telemetry = Publisher(self.session, cfg.link.vessel_id)
            self.driver = ThrusterDriver(open_bus(cfg.can, role="autopilot"), cfg.can.node_id, cfg.esc.indices,
                                         cfg.esc.full_scale_rps, self.clock, esc_node_ids=cfg.esc.node_ids,
                                         battery_node_id=cfg.esc.battery_node_id,
                                         on_sensor=None if self.can_sensors is None else self.can_sensors.take)
        except BaseException:
            # Whatever opened must close, or its threads keep a failed start from exiting.
            self.close()
            raise
        if self.navigator.mission:
            log.info("stored mission: %d items (%s)", len(self.navigator.mission), self.mission_store.path)

    def _limits(self) -> Limits:
        mc = self.cfg.mission
        return Limits(mc.max_items, mc.max_range_m, mc.max_speed_mps)

    def _open_ground_link(self):
        from autopilot.mavlink.link import MavlinkLink, RxBudget, load_signing_key
        from autopilot.mavlink.mission_protocol import MissionServer
        from autopilot.mavlink.params import ParamServer
        from autopilot.mavlink.server import GroundLink
        from autopilot.mavlink.signing import SigningStore

        m = self.cfg.mavlink
        # A busy link thread keeps the interpreter until the switch interval (5 ms by default) when
        # the loop wakes: under a flood that was the loop's lateness. 0.5 ms bounds that wait.
        sys.setswitchinterval(LINK_SWITCH_INTERVAL_S)
        key = load_signing_key(os.path.expanduser(m.signing_key_file)) if m.signing_key_file else None
        signing_store = SigningStore(state_dir(self.cfg)) if key else None
        link = MavlinkLink(list(m.endpoints), m.system_id, m.component_id, signing_key=key,
                           signing_streams=signing_store.load() if signing_store else None,
                           rx_budget=RxBudget(m.peer_rx_per_s, m.rx_total_per_s), gcs_system_id=m.gcs_system_id)
        mc = self.cfg.mission
        mission = MissionServer(self.navigator.mission, self._limits(),
                                save=self.mission_store.save, distance_m=self.frame.distance_m,
                                home_item=self._home_item, on_change=lambda items: self.requests.put(v.NewMission(tuple(items))),
                                item_timeout_s=mc.item_timeout_s, retries=mc.item_retries)
        params = ParamServer(self.cfg, self.params_store.load(), save=self.params_store.save,
                             on_change=lambda cfg, key: self.requests.put(v.NewConfig(cfg, key)))
        log.info("MAVLink: system %d component %d, %s%s", m.system_id, m.component_id, ", ".join(m.endpoints),
                 ", signing on" if key else "")
        ground = GroundLink(self.cfg, link, self.frame, mission, params, self.snapshots, self.requests,
                            self.events, self.clock, signing_store=signing_store)
        ground.external_nav = self._external_nav(key is not None)
        return ground

    def _external_nav(self, signing: bool):
        """Position and heading from MAVLink (motion capture, a companion computer), where configured."""
        sensors = tuple(s for s, source in (("position", self.cfg.gnss.source), ("heading", self.cfg.heading.source))
                        if source == "mavlink")
        if not sensors:
            return None
        from autopilot.mavlink.external_nav import ExternalNavDecoder, ExternalNavSource

        decoder = ExternalNavDecoder(self.frame, delay_s=self.cfg.gnss.delay_s)
        return ExternalNavSource(decoder, self.intake, sensors, system_id=self.cfg.gnss.mavlink_system_id,
                                 signing=signing)

    def _home_item(self):
        home = self.navigator.home_xy
        if home is None:
            return None
        from autopilot.mission.items import FRAME_GLOBAL_INT, NAV_WAYPOINT, MissionItem

        lat, lon = self.frame.to_global(*home)
        return MissionItem(seq=0, frame=FRAME_GLOBAL_INT, command=NAV_WAYPOINT, x=round(lat * 1e7), y=round(lon * 1e7))

    # -- the control task --------------------------------------------------------------------
    def control(self, now_s: float) -> None:
        self._note_can(now_s)
        samples = {name: self.mailboxes[name].get() for name in SENSORS}
        health = assess(now_s, samples, self.driver.status_times(), sensor_timeout_s=self.sensor_timeout_s,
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
        self._note_health(now_s, health)
        self._health = VehicleHealth(sensors_fresh=nav is not None, escs_alive=not health.warnings,
                                     faults=tuple(health.faults), warnings=tuple(health.warnings),
                                     position_ok=estimate is not None and not estimate.position_glitch,
                                     heading_ok=estimate is not None and not estimate.heading_glitch,
                                     estimate_ok=estimate is not None and estimate.ok,
                                     battery_ok=not self.battery_failsafe.triggered)
        self._apply_requests(now_s, nav)
        self._auto_start(now_s, nav)
        self._check_gcs(now_s, nav)
        self._check_battery(now_s, nav)
        beyond_capacity = False
        if estimate is None:
            self._command_zero(FAULT if self.state != WAITING else WAITING)
        elif not estimate.ok:
            self.state = FAULT
            beyond_capacity = self._dead_reckon(now_s, nav)
        else:
            self.state = ACTIVE
            self._dead_reckon_since_s = None
            beyond_capacity = self._steer(now_s, nav)
        self._note_capacity(now_s, beyond_capacity)
        self.navigator.note_capacity(beyond_capacity, self.dt_s)  # the path-speed governor
        self._publish_events()

    def _check_estimate(self, now_s: float):
        """The estimator's glitch and reset events as STATUSTEXT, and its health now."""
        estimator = self.pipeline.estimator
        for event in estimator.events():
            self._say(event.severity, event.text)
            if event.kind in ("glitch", "reset", "inconsistent"):
                self.estimator_events.append({"t_s": now_s, "kind": event.kind, "channel": event.channel,
                                              "text": event.text})
        return estimator.health(now_s, self.estimate_timeout_s)

    def _dead_reckon(self, now_s: float, nav) -> bool:
        """FS_EKF_ACTION while the estimate is unhealthy: hold the position where it went bad on
        the prediction for at most failsafe.dead_reckon_s (only where the mode was controlling),
        else zero thrust. True when the demand was beyond capacity."""
        fs = self.cfg.failsafe
        if self._dead_reckon_since_s is None:
            self._dead_reckon_since_s, self._dead_reckon_eta = now_s, np.array(nav.eta, dtype=float)
        controlling = (self.armed and self._last["ref"] is not None and self.navigator.mode != Mode.MANUAL)
        if not (fs.estimate_action == "dead_reckon" and controlling
                and now_s - self._dead_reckon_since_s <= fs.dead_reckon_s):
            self._last["ref"] = None
            self.pipeline.coast()
            self._command_zero(FAULT)
            return False
        ref = Reference(t_s=now_s, eta_d=self._dead_reckon_eta, eta_d_dot=np.zeros(3))
        self._last["ref"] = ref
        return self._control(nav, ref)

    def _control(self, nav, ref) -> bool:
        """Controller -> thrusters. A non-finite demand or command is a fault with zero thrust
        and a fresh controller (what it learned may be what went non-finite), never thrust and
        never an exception. True when the demand was beyond capacity."""
        try:
            out = self.pipeline.control(nav, ref, self.dt_s)
            finite = all(math.isfinite(x) for x in out.n_rps.tolist())
        except NonFiniteDemand:
            finite = False
        if not finite:
            if not self._control_fault:
                self.faults.append({"t_s": self.clock.now_s(), "reason": CONTROL_FAULT})
                log.error("FAULT: %s: thrusters stopped, controller reset", CONTROL_FAULT)
                self.events.put(v.StatusText(2, f"Fault: {CONTROL_FAULT}: thrusters stopped"))
            self._control_fault = True
            self.pipeline.controller.reset()
            self.pipeline.coast()
            self._command_zero(self.state)
            return False
        self._control_fault = False
        self._send(out.n_rps)
        sent_s = self.clock.now_s()
        self.latency.answered(self._fresh_t_s, sent_s)
        self.latency_in_daemon.answered(self._fresh_arrival_s, sent_s)
        return out.beyond_capacity

    def _feed(self, fix, heading, fix_arrival_s=None, heading_arrival_s=None) -> None:
        self._fresh_t_s, self._fresh_arrival_s = [], []
        if fix is not self._used["position"]:
            self.pipeline.on_position(fix)
            self._used["position"] = fix
            self._fresh_t_s.append(fix.t_s)
            if fix_arrival_s is not None:
                self._fresh_arrival_s.append(fix_arrival_s)
        if heading is not self._used["heading"]:
            self.pipeline.on_heading(heading)
            self._used["heading"] = heading
            self._fresh_t_s.append(heading.t_s)
            if heading_arrival_s is not None:
                self._fresh_arrival_s.append(heading_arrival_s)

    def _steer(self, now_s: float, nav) -> bool:
        """Armed: the mode's reference through the controller (or the sticks); else zero.
        True when the controller ran and asked for more force than the thrusters have."""
        ref = self.navigator.reference(nav, now_s) if self.armed else None
        self._last["ref"] = ref
        if self.armed and self.navigator.mode == Mode.MANUAL:
            sticks = self._sticks if self._sticks and now_s - self._sticks.t_s <= MANUAL_TIMEOUT_S else None
            n_rps = self._manual.shaft_speeds(sticks)
            self._send(n_rps)
            self.pipeline.coast()
            return False
        if ref is None:
            self.pipeline.coast()
            self._command_zero(ACTIVE)
            return False
        return self._control(nav, ref)

    def _note_capacity(self, now_s: float, beyond: bool) -> None:
        """An episode of demand beyond the thrusters' capacity: said once when it starts and once
        when it has been over for CAPACITY_CLEAR_S (a demand hovering at the edge would flap)."""
        if beyond:
            self.beyond_capacity_ticks += 1
            if self._capacity_episode_since_s is None:
                self._capacity_episode_since_s = now_s
                self.capacity_episodes += 1
                self._say(4, "Thrust: demand beyond thruster capacity, allocating the nearest")
            self._capacity_last_s = now_s
        elif (self._capacity_episode_since_s is not None
              and now_s - self._capacity_last_s >= CAPACITY_CLEAR_S):
            log.info("thrust: demand within capacity again after %.1f s",
                     self._capacity_last_s - self._capacity_episode_since_s)
            self._capacity_episode_since_s = None

    def _send(self, n_rps) -> None:
        self._last["n_rps"] = n_rps
        self.driver.send(n_rps)
        self.commands_sent += 1

    def _start(self, now_s: float, fix, heading) -> None:
        """(Re)start estimation from the fresh samples; the controller keeps what it learned."""
        eta = np.array([fix.x_n_m, fix.y_e_m, heading.psi_rad])
        estimator = make_checked_estimator(self.cfg.estimator, auto=ESTIMATORS[self.cfg.controller.type])
        estimator.reset(max(fix.t_s, heading.t_s), eta)
        if self.pipeline is None:
            self.pipeline = ControlPipeline(estimator, None, make_controller(self.cfg, self.dt_s))
            self.navigator.home_xy = (float(eta[0]), float(eta[1]))  # as ArduPilot: home at the first fix
            log.info("sensors fresh at [%.3f, %.3f, %.3f]; home set", *eta)
            self.notifier.ready(f"{self.guidance_name}")
            # autopilot.guidance may ask to go without a ground station: as soon as the checks pass
            self._start_mode = START_MODES[self.guidance_name]
        else:
            self.pipeline.estimator = estimator
            log.warning("fresh data again: leaving fault state")
        self._used = {"position": fix, "heading": heading}

    # -- requests from the ground station (and the start mode), applied between ticks --------
    def _apply_requests(self, now_s: float, nav) -> None:
        for request in self.requests.drain():
            try:
                self._apply(request, now_s, nav)
            except Exception:  # a request that cannot be applied must not stop the loop
                log.exception("request %r failed", request)
                self._say(3, f"{type(request).__name__} failed")

    def _apply(self, r, now_s: float, nav) -> None:
        if isinstance(r, v.Arm):
            self._arm(r, now_s, nav)
        elif isinstance(r, v.SetMode):
            self._set_mode(r.mode, now_s, nav, r.why)
        elif isinstance(r, v.NewMission):
            self.navigator.set_mission(list(r.items), nav, now_s)
            log.info("mission replaced: %d items", len(r.items))
        elif isinstance(r, v.SetMissionCurrent):
            if self.navigator.set_current(r.seq, nav, now_s):  # the running item again: nothing to do
                self._say(6, f"mission: current item {r.seq}")
        elif isinstance(r, v.GuidedTarget):
            if self.navigator.mode == Mode.GUIDED and nav is not None:
                self.navigator.guided_target(r.x_n_m, r.y_e_m, r.psi_rad, nav, now_s)
                log.info("GUIDED target [%.2f, %.2f]", r.x_n_m, r.y_e_m)
        elif isinstance(r, v.ChangeSpeed):
            self.navigator.change_speed(r.speed_mps)
        elif isinstance(r, v.NewConfig):
            self._retune(r.cfg, r.key)
        elif isinstance(r, v.ManualSticks):
            self._sticks = r

    def _live_health(self) -> VehicleHealth:
        """This tick's sensor and ESC health with the mission and home as they are now (a request
        earlier in the same tick may just have changed them)."""
        return replace(self._health, mission_items=len(self.navigator.mission),
                       home_set=self.navigator.home_xy is not None)

    def _auto_start(self, now_s: float, nav) -> None:
        if self._start_mode is None or self.armed or prearm_failures(self._live_health(), self._start_mode):
            return
        why = f"autopilot.guidance = {self.guidance_name}"
        self._set_mode(self._start_mode, now_s, nav, why)
        self._arm(v.Arm(True, why=why), now_s, nav)
        self._start_mode = None

    def _arm(self, r: v.Arm, now_s: float, nav) -> None:
        if r.armed == self.armed:
            return
        if r.armed:
            failures = [] if r.force else prearm_failures(self._live_health(), self.navigator.mode)
            if failures:
                self._say(4, "PreArm: " + "; ".join(failures))
                return
            if nav is not None:
                self.navigator.home_xy = (float(nav.eta[0]), float(nav.eta[1]))
        self.armed = r.armed
        self.mode_log.append({"t_s": now_s, "mode": self.navigator.mode.name, "armed": self.armed, "why": r.why})
        self._say(6 if r.armed else 5, f"{'Armed' if r.armed else 'Disarmed'} ({r.why})")
        if r.armed:  # the mode starts afresh from where the vessel is now
            self.navigator.enter(self.navigator.mode, nav, now_s)
            self.guidance_t0_s = now_s

    def _set_mode(self, mode: Mode, now_s: float, nav, why: str) -> None:
        refusal = mode_refusal(mode, self._live_health())
        if refusal:
            self._say(4, f"Mode {mode.name} refused: {refusal}")
            return
        previous = self.navigator.mode
        self.navigator.enter(mode, nav if self.armed else None, now_s)
        if not self.armed:
            self.navigator.guidance = None  # (re)entered when armed
        self.guidance_t0_s = now_s
        self.mode_log.append({"t_s": now_s, "mode": mode.name, "armed": self.armed, "why": why})
        if mode != previous:
            self._say(6, f"Mode {mode.name} ({why})")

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
        self._set_timeouts(cfg)
        for part in (self.pipeline, self.navigator, self.gcs_failsafe, self.battery_failsafe, self.ground):
            if part is not None:
                part.update_params(cfg)

    def params_in_use(self) -> dict:
        """The live parameters as the running objects hold them (what the parameter test checks)."""
        f = self.cfg.failsafe
        used = {"failsafe.sensor_timeout_s": min(self.sensor_timeout_s.values()),
                "esc.status_timeout_s": self.cfg.esc.status_timeout_s,
                "failsafe.estimate_timeout_s": f.estimate_timeout_s,  # (the floor of self.estimate_timeout_s)
                "failsafe.estimate_action": f.estimate_action, "failsafe.dead_reckon_s": f.dead_reckon_s}
        for part in (self.pipeline, self.navigator, self.gcs_failsafe, self.battery_failsafe, self.ground):
            if part is not None:
                used.update(part.params_in_use())
        return used

    def _check_gcs(self, now_s: float, nav) -> None:
        if self.ground is None:
            return
        if self.ground.gcs_last_heard_s is not None:
            self.gcs_failsafe.heard(self.ground.gcs_last_heard_s)
        mode = self.gcs_failsafe.check(now_s, self.armed, self.navigator.mode)
        if mode is None:
            return
        self.faults.append({"t_s": now_s, "reason": "ground station lost"})
        log.error("FAILSAFE: no ground-station heartbeat for %.1f s: %s", self.cfg.mavlink.gcs_timeout_s,
                  self.cfg.mavlink.gcs_failsafe_action)
        self._say(2, f"Failsafe: GCS lost, {self.cfg.mavlink.gcs_failsafe_action}")
        if mode != self.navigator.mode:
            self._set_mode(mode, now_s, nav, "GCS failsafe")

    def _check_battery(self, now_s: float, nav) -> None:
        """The battery from this tick's ESC status (or monitor), and its failsafe (autopilot/battery.py)."""
        self._battery = battery_reading([m.get() for m in self.driver.esc_status], self.driver.battery.get(), now_s,
                                        self.cfg.esc.status_timeout_s)
        voltage_v = math.nan if self._battery is None else self._battery.voltage_v
        if not self.battery_failsafe.check(now_s, voltage_v):
            return
        action = self.battery_failsafe.action
        self._health = replace(self._health, battery_ok=False)
        self.faults.append({"t_s": now_s, "reason": "battery low"})
        log.error("FAILSAFE: battery %.2f V below %.2f V for %.1f s: %s", voltage_v,
                  self.battery_failsafe.threshold_v, self.battery_failsafe.timer_s, action)
        self._say(2, f"Failsafe: battery low {voltage_v:.2f} V, {action}")
        mode = self.battery_failsafe.mode()
        if self.armed and mode is not None and mode != self.navigator.mode:
            self._set_mode(mode, now_s, nav, "battery failsafe")

    # -- what the link sees ------------------------------------------------------------------
    def _say(self, severity: int, text: str) -> None:
        (log.warning if severity <= 4 else log.info)("%s", text)
        self.events.put(v.StatusText(severity, text))

    def _publish_events(self) -> None:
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
                 else v.MISSION_STATE_ACTIVE if nav_.mode == Mode.AUTO and self.armed
                 else v.MISSION_STATE_PAUSED if nav_.mission_seq > 1 else v.MISSION_STATE_NOT_STARTED)
        self.snapshots.put(v.VehicleSnapshot(
            t_s=now_s, boot_t_s=self.boot_t_s, armed=self.armed, mode=nav_.mode, state=self.state,
            health=self._live_health(), eta=eta, eta_dot=eta_dot, eta_d=None if ref is None else tuple(map(float, ref.eta_d)),
            home_xy=nav_.home_xy, mission_seq=nav_.mission_seq if total else 0, mission_total=total,
            mission_state=state, n_cmd_rps=tuple(float(x) for x in self._last["n_rps"]),
            n_limit_rps=min(self.cfg.plant.max_shaft_speed_rps, self.cfg.esc.full_scale_rps),
            escs=self._esc_readings(now_s), loop_load=self._loop_load(), battery=self._battery,
            gnss=self._gnss_reading(now_s), estimator=self._estimator_reading(now_s)), now_s)

    def _gnss_reading(self, now_s: float):
        fix, received_s = self.mailboxes["position"].get()
        if fix is None:
            return None
        return v.GnssReading(now_s - received_s, fix.x_n_m, fix.y_e_m, fix.fix_type, fix.satellites, fix.std_m)

    def _estimator_reading(self, now_s: float):
        if self.pipeline is None:
            return None
        est = self.pipeline.estimator
        health = est.health(now_s, self.estimate_timeout_s)
        return v.EstimatorReading(health.ok, est.position.test_ratio, est.heading.test_ratio,
                                  health.position_glitch, health.heading_glitch)

    def _esc_readings(self, now_s: float):
        readings = []
        for mailbox in self.driver.esc_status:
            status, t_s = mailbox.get()
            readings.append(None if status is None else v.EscReading(
                status.rpm, status.voltage_v, status.current_a, status.temperature_k, now_s - t_s))
        return tuple(readings)

    def _loop_load(self) -> float:
        stats = self.loop.stats if self.loop else None
        return stats.work_total_s / stats.ticks / self.dt_s if stats and stats.ticks else 0.0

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
                consequence = ("dead reckoning, station keeping for at most "
                               f"{self.cfg.failsafe.dead_reckon_s:g} s, then thrusters stopped"
                               if reason.startswith("estimate") and self.cfg.failsafe.estimate_action == "dead_reckon"
                               else "thrusters stopped")
                log.error("FAULT: %s: %s", reason, consequence)
                self.events.put(v.StatusText(2, f"Fault: {reason}: {consequence}"))
        announced = self._active_faults if self._announced else ()
        if announced and not health.faults:
            cleared = ("Estimate healthy again" if all(f.startswith("estimate") for f in announced)
                       else "Sensors fresh again")
            log.warning("%s", cleared)
            self.events.put(v.StatusText(5, cleared))
        # (Waiting for the first samples was never announced, so its end is not news either.)
        self._announced = bool(health.faults) and (self._announced or self.pipeline is not None)
        self._active_faults = health.faults
        for warning in set(health.warnings) - self.warnings:
            log.warning("%s", warning)
            if self.pipeline is not None:
                self.events.put(v.StatusText(4, warning))
        for warning in self.warnings - set(health.warnings):
            log.info("%s: recovered", warning.split(":")[0])
        self.warnings = set(health.warnings)

    def _note_can(self, now_s: float) -> None:
        """Start or end a CAN fault episode as the driver's last send failed or went through."""
        faulted = self.driver.state == DRIVER_FAULTED
        if faulted and not self._can_fault:
            self.faults.append({"t_s": now_s, "reason": CAN_FAULT})
            log.error("FAULT: %s: %s", CAN_FAULT, self.driver.last_error)
            self.events.put(v.StatusText(2, f"Fault: {CAN_FAULT}"))
        elif self._can_fault and not faulted:
            log.warning("can: recovered (%d failed sends)", self.driver.send_errors - self._can_errors_before)
        if not faulted:
            self._can_errors_before = self.driver.send_errors
        self._can_fault = faulted

    # -- slower tasks ------------------------------------------------------------------------
    def publish_telemetry(self, now_s: float) -> None:
        nav, ref = self._last["nav"], self._last["ref"]
        leg = self.navigator.leg() if self.armed else None
        self.telemetry.put("telemetry", {
            "t_s": now_s, "state": self.state, "guidance": self.guidance_name, "guidance_t0_s": self.guidance_t0_s,
            "eta": None if nav is None else nav.eta.tolist(), "eta_d": None if ref is None else ref.eta_d.tolist(),
            "n_cmd_rps": np.asarray(self._last["n_rps"]).tolist(),
            "faults": self._current_faults(),
            "warnings": sorted(self.warnings), "beyond_capacity": self._capacity_episode_since_s is not None,
            "sensor_samples_rx": self.intake.samples_received,
            "sensor_samples_malformed": self.subscriber.malformed,
            "sensor_samples_rejected": self.intake.rejected_by_kind(),
            "sensor_wire": self._wire_counters(), "can_sensors": self._can_sensor_counters(),
            "estimator": self._estimator_summary(now_s), "can_frames_rx": self.driver.frames_rx,
            "can_bad_frames": self.driver.bad_frames, "can_send_errors": self.driver.send_errors,
            "esc_foreign_status": sum(dict(self.driver.foreign_esc_status).values()),
            **self._battery_fields(), "armed": self.armed, "mode": self.navigator.mode.name, "mission_seq": self.navigator.mission_seq,
            "mission_items": len(self.navigator.mission), "mission_finished": self.navigator.mission_finished,
            "reached": list(self.reached)[-20:], "leg": type(leg).__name__ if leg is not None else None,
            "leg_t0_s": getattr(leg, "t0_s", None)})

    def _can_sensor_counters(self) -> dict | None:
        return None if self.can_sensors is None else self.can_sensors.counters()

    def _current_faults(self) -> list[str]:
        return (list(self._active_faults) + ([CAN_FAULT] if self._can_fault else [])
                + ([CONTROL_FAULT] if self._control_fault else []))

    def _wire_counters(self) -> dict | None:
        """The position's wire: a serial or UDP source, the CAN receiver, or the ground link's
        external navigation (None: Zenoh)."""
        if self.wire is not None:
            return self.wire.counters()
        if self.cfg.gnss.source == "dronecan":
            return self.can_sensors.counters()
        nav = self.ground.external_nav if self.ground is not None else None
        return None if nav is None else nav.counters()

    def _estimator_summary(self, now_s: float) -> dict | None:
        """Innovations, test ratios, ages of the last accepted samples, rejections and resets."""
        return None if self.pipeline is None else self.pipeline.estimator.summary(now_s)

    def watchdog(self, now_s: float) -> None:
        self.notifier.watchdog()

    def status_line(self, now_s: float) -> None:
        stats = self.loop.stats.summary() if self.loop else {}
        log.info("state %s | ticks %s overruns %s lateness p99 %.3f ms | CAN tx %d rx %d bad %d | sensor samples %d bad %d",
                 self.state, stats.get("ticks"), stats.get("overruns"), stats.get("lateness_ms_p99", math.nan),
                 self.driver.frames_tx, self.driver.frames_rx, self.driver.bad_frames,
                 self.intake.samples_received, self.subscriber.malformed)

    # -- lifecycle ---------------------------------------------------------------------------
    def schedule(self) -> list[Task]:
        rate = self.cfg.loop.rate_hz
        tasks = [Task("control", rate, 0.5 * self.dt_s, self.control),
                 Task("telemetry", divisor_rate(self.cfg.autopilot.telemetry_rate_hz, rate), 0.002, self.publish_telemetry),
                 Task("status_log", divisor_rate(1.0 / self.cfg.autopilot.status_log_period_s, rate), 0.002,
                      self.status_line)]
        if self.ground is not None:
            tasks.append(Task("mavlink_snapshot", divisor_rate(20.0, rate), 0.002, self.publish_snapshot))
        if self.notifier.watchdog_period_s:
            tasks.append(Task("watchdog", divisor_rate(1.0 / self.notifier.watchdog_period_s, rate), 0.001,
                              self.watchdog))
        return tasks

    def run(self, stop_event: threading.Event, duration_s: float | None = None) -> dict:
        self.driver.start()
        if self.wire is not None:
            self.wire.start()
        if self.ground is not None:
            self.ground.start()
        self.loop = FixedRateLoop(self.clock, self.cfg.loop.rate_hz, self.schedule(), stop_event=stop_event,
                                  trigger=self.sample_trigger,
                                  trigger_window_s=self.cfg.loop.sample_trigger_window / self.cfg.loop.rate_hz,
                                  trigger_gather_s=min(self.cfg.loop.sample_gather_s,
                                                       self.cfg.loop.sample_trigger_window / self.cfg.loop.rate_hz))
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
            "tick_lateness_max_ms": stats["lateness_ms_max"], "can_frames_tx": self.driver.frames_tx,
            "can_frames_rx": self.driver.frames_rx, "can_bad_frames": self.driver.bad_frames,
            "can_bad_frame_kinds": self.driver.bad_frame_kinds(),
            "esc_foreign_status": {str(node): n for node, n in dict(self.driver.foreign_esc_status).items()},
            "battery_foreign_info": {str(node): n for node, n in dict(self.driver.foreign_battery_info).items()},
            "can_send_errors": self.driver.send_errors, "sensor_samples_rx": self.intake.samples_received,
            "sensor_samples_malformed": self.subscriber.malformed,
            "sensor_samples_rejected": self.intake.rejected_by_kind(),
            "sensor_source": self.cfg.gnss.source, "heading_source": self.cfg.heading.source,
            "sensor_wire": self._wire_counters(), "can_sensors": self._can_sensor_counters(),
            "estimator": self._estimator_summary(self.clock.now_s()),
            "estimator_events": list(self.estimator_events), "faults": self.faults,
            "warnings": sorted(self.warnings), "state": self.state, "guidance": self.guidance_name,
            "guidance_t0_s": self.guidance_t0_s, "commands_sent": self.commands_sent,
            "tasks": stats.get("tasks", {}), "armed": self.armed, "mode": self.navigator.mode.name,
            "modes": list(self.mode_log), "reached": list(self.reached), "mission_items": len(self.navigator.mission),
            "mavlink": None if self.ground is None else self.ground.counters(), **self.latency.summary(),
            **self.latency_in_daemon.summary(),
            "beyond_capacity_ticks": self.beyond_capacity_ticks, "beyond_capacity_episodes": self.capacity_episodes,
            "triggered_ticks": stats["triggered_ticks"], "cpu_fraction_of_one_core": getattr(self, "cpu_fraction", None),
            **self._battery_fields(),
            "params_in_use": self.params_in_use(),
        }

    def _battery_fields(self) -> dict:
        b = self._battery
        return {"battery_v": None if b is None else b.voltage_v, "battery_a": None if b is None else b.current_a,
                "battery_source": None if b is None else b.source,
                "battery_failsafe": self.battery_failsafe.triggered}

    def close(self) -> None:
        """Close whatever is open (also a half-opened start)."""
        for part in (self.wire, self.can_sensors, self.subscriber, self.telemetry, self.driver, self.session):
            if part is not None:
                part.close()
        if self.ground is not None:
            self.ground.link.close()
