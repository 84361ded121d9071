"""The commander: arming, modes, fault episodes and failsafes. Pure: health, requests and time in;
armed, mode, state, fault episodes and events out.

PX4's commander and ArduPilot's AP_Arming keep these decisions apart from the vehicle; so does
this one. It never touches a thruster, a socket or a clock: the daemon hands it each tick's
health (from the supervisor and the estimator's gates), the ground station's arm and mode
requests, the driver's CAN state and the battery's voltage, then reads what it decided:

    armed, mode      the vehicle mode (autopilot/modes.py's numbers) and whether it is armed
    state            waiting / active / fault, and `action()`: steer, dead reckon, stop or zero
    entries()        modes to (re)enter, in order: the daemon starts each one's reference
    events()         what to say: STATUSTEXT to the ground station and the log, or the log only
    faults           the fault episodes, {"t_s", "reason"} (for the report)
    mode_log         every arm, disarm and mode change, {"t_s", "mode", "armed", "why"}

Failsafes: the ground station lost (GcsFailsafe: no GCS heartbeat while armed in AUTO or GUIDED),
the battery low (autopilot/battery.py, latched), the geofence breached (FenceFailsafe, FENCE_ACTION),
the estimate unhealthy (FS_EKF_ACTION: dead reckoning for at most failsafe.dead_reckon_s, then zero
thrust), a stale or rejected sensor (zero thrust until fresh data), a CAN send failure and a
non-finite demand (episodes).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from autopilot.battery import BatteryFailsafe
from autopilot.mission.fence import Zone, breach
from autopilot.modes import GCS_FAILSAFE_MODES, Mode, VehicleHealth

WAITING, ACTIVE, FAULT = "waiting", "active", "fault"
CAN_FAULT = "can: send failed"
CONTROL_FAULT = "control: non-finite demand"
GCS_LOST = "ground station lost"
BATTERY_LOW = "battery low"
FENCE_BREACHED = "fence breached"
MAX_FAULTS_KEPT = 1000
CAPACITY_CLEAR_S = 1.0  # a beyond-capacity episode ends after this long within capacity

# What the thrusters do this tick (Commander.action).
STEER = "steer"              # the mode's output (zero when disarmed or in HOLD)
DEAD_RECKON = "dead_reckon"  # hold where the estimate went bad, on the prediction
STOP = "stop"                # the estimate is unhealthy and dead reckoning is over (or off): zero
ZERO = "zero"                # no estimate (waiting, or a sensor fault): zero


def prearm_failures(health: VehicleHealth, mode: Mode) -> list[str]:
    """Why the vessel may not arm now (empty: it may), one reason per failed check."""
    failures = []
    if not health.sensors_fresh:
        failures.append("position or heading not fresh")
    else:  # fresh, but are they believed? (an unhealthy estimate is in faults already)
        if not health.position_ok:
            failures.append("position glitch")
        if not health.heading_ok:
            failures.append("heading glitch")
    if not health.escs_alive:
        failures.append("ESCs silent")
    failures.extend(health.faults)
    if mode == Mode.AUTO and health.mission_items < 2:
        failures.append("no mission")
    if not health.battery_ok:
        failures.append("battery low")
    if health.fence:
        failures.append(health.fence)
    return failures


def mode_refusal(mode: Mode, health: VehicleHealth) -> str | None:
    """Why the vessel may not enter `mode` now (None: it may)."""
    if mode == Mode.AUTO and health.mission_items < 2:
        return "AUTO needs a mission"
    if mode == Mode.RTL and not health.home_set:
        return "RTL needs a home position"
    return None


@dataclass
class GcsFailsafe:
    """Loss of the ground station: no GCS heartbeat for timeout_s while armed in AUTO or GUIDED.

    Armed only once a ground station has been heard, as in ArduPilot: a vessel started without one
    is not in failsafe. `check` returns the mode to switch to when the failsafe triggers, once.
    """

    timeout_s: float
    action: str = "loiter"
    triggered: bool = False
    _last_heard_s: float | None = field(default=None, repr=False)

    def update_params(self, cfg) -> None:
        self.timeout_s, self.action = cfg.mavlink.gcs_timeout_s, cfg.mavlink.gcs_failsafe_action

    def params_in_use(self) -> dict:
        return {"mavlink.gcs_timeout_s": self.timeout_s, "mavlink.gcs_failsafe_action": self.action}

    def heard(self, t_s: float) -> None:
        """A ground-station heartbeat arrived at t_s (calling again with the same time is a no-op)."""
        if self._last_heard_s is None or t_s > self._last_heard_s:
            self._last_heard_s = t_s
            self.triggered = False

    def check(self, now_s: float, armed: bool, mode: Mode) -> Mode | None:
        if self.triggered or self._last_heard_s is None or not armed or mode not in GCS_FAILSAFE_MODES:
            return None
        if now_s - self._last_heard_s <= self.timeout_s:
            return None
        self.triggered = True
        return {"hold": Mode.HOLD, "loiter": Mode.LOITER, "rtl": Mode.RTL, "continue": mode}[self.action]


@dataclass
class FenceFailsafe:
    """The geofence over the uploaded zones (autopilot/mission/fence.py) and FENCE_RADIUS about home.

    `check` says when a breach begins, and when the vessel is back inside with margin_m to spare.
    A breach acts once: the operator may then steer back in any mode (ArduPilot's manual recovery),
    and the fence acts again only after the vessel was back inside.
    """

    enabled: bool
    action: str = "rtl"
    radius_m: float = 0.0
    margin_m: float = 2.0
    zones: tuple[Zone, ...] = ()
    breached: str = ""  # what is breached, while it lasts
    breaches: int = 0
    breach_t_s: float | None = None  # when the latest began

    @classmethod
    def from_cfg(cls, cfg) -> FenceFailsafe:
        f = cfg.fence
        return cls(f.enable, f.action, f.radius_m, f.margin_m)

    def update_params(self, cfg) -> None:
        f = cfg.fence
        self.enabled, self.action, self.radius_m, self.margin_m = f.enable, f.action, f.radius_m, f.margin_m
        if not self.enabled:
            self.breached = ""

    def params_in_use(self) -> dict:
        return {"fence.enable": self.enabled, "fence.action": self.action, "fence.radius_m": self.radius_m,
                "fence.margin_m": self.margin_m}

    @property
    def defined(self) -> bool:
        return bool(self.zones) or self.radius_m > 0

    def check(self, now_s: float, x_n_m: float, y_e_m: float, home_ne_m: tuple[float, float] | None) -> str | None:
        """"breach" when one begins, "clear" when it is over, else None."""
        if not self.enabled:
            return None
        if not self.breached:
            self.breached = breach(x_n_m, y_e_m, self.zones, home_ne_m, self.radius_m) or ""
            if not self.breached:
                return None
            self.breaches += 1
            self.breach_t_s = now_s
            return "breach"
        if breach(x_n_m, y_e_m, self.zones, home_ne_m, self.radius_m, self.margin_m) is None:
            self.breached = ""
            return "clear"
        return None

    def prearm(self) -> str:
        """Why the fence forbids arming ("": it does not)."""
        if not self.enabled:
            return ""
        if not self.defined:
            return "fence enabled but none defined"
        return f"fence: {self.breached}" if self.breached else ""

    def mode(self, home_set: bool) -> Mode | None:
        """What the action switches to (None: report only); RTL without a home holds."""
        if self.action == "report":
            return None
        return Mode.RTL if self.action == "rtl" and home_set else Mode.HOLD


@dataclass(frozen=True)
class Event:
    """Something to say. `text` goes to the ground station (STATUSTEXT) unless `status` is False;
    the log gets `log_text` (default: the same text)."""

    severity: int  # MAV_SEVERITY: 2 critical, 3 error, 4 warning, 5 notice, 6 info
    text: str
    status: bool = True
    log_text: str | None = None


class Commander:
    def __init__(self, cfg):
        self.armed = False
        self.mode = Mode.HOLD
        self.state = WAITING
        self.faults: list[dict] = []  # episodes: {"t_s", "reason"}, the latest MAX_FAULTS_KEPT
        self.fault_episodes = 0  # all of them
        self.mode_log: deque[dict] = deque(maxlen=1000)
        self.warnings: set[str] = set()
        self.gcs_failsafe = GcsFailsafe(cfg.mavlink.gcs_timeout_s, cfg.mavlink.gcs_failsafe_action)
        self.battery_failsafe = BatteryFailsafe(cfg.failsafe.batt_voltage_v, cfg.failsafe.batt_timer_s,
                                                cfg.failsafe.batt_action)
        self.fence = FenceFailsafe.from_cfg(cfg)
        self.estimate_action, self.dead_reckon_s = cfg.failsafe.estimate_action, cfg.failsafe.dead_reckon_s
        self.start_mode: Mode | None = None  # autopilot.guidance's mode, until it could arm
        self.active_faults: tuple[str, ...] = ()  # the supervisor's and the estimate's, this tick
        self.can_fault = False
        self.control_fault = False
        self.dead_reckon_since_s: float | None = None  # when the estimate went unhealthy
        self.beyond_capacity_ticks = 0
        self.capacity_episodes = 0
        self.heading_recoveries = 0
        self._recovering_heading = False
        self.capacity_since_s: float | None = None  # an episode of demand beyond capacity is on
        self._capacity_last_s = 0.0
        self._announced = False  # the active faults were said (the wait for the first samples is not)
        self._can_errors_before = 0  # the driver's send errors when the bus last worked
        self._events: list[Event] = []
        self._entries: list[Mode] = []

    # -- outputs -----------------------------------------------------------------------------
    def events(self) -> list[Event]:
        """What happened since the last call, in order."""
        out, self._events = self._events, []
        return out

    def entries(self) -> list[Mode]:
        """Modes entered (or re-entered on arming) since the last call, in order."""
        out, self._entries = self._entries, []
        return out

    def current_faults(self) -> list[str]:
        return (list(self.active_faults) + ([CAN_FAULT] if self.can_fault else [])
                + ([CONTROL_FAULT] if self.control_fault else []))

    def _say(self, severity: int, text: str, status: bool = True, log_text: str | None = None) -> None:
        self._events.append(Event(severity, text, status, log_text))

    def _episode(self, now_s: float, reason: str) -> None:
        self.fault_episodes += 1
        self.faults.append({"t_s": now_s, "reason": reason})
        if len(self.faults) > MAX_FAULTS_KEPT:  # months of uptime must not grow the list
            del self.faults[0]

    # -- health ------------------------------------------------------------------------------
    def note_can(self, now_s: float, faulted: bool, send_errors: int, detail: str = "") -> None:
        """The driver's last send failed (faulted) or went through: a CAN fault episode starts or ends."""
        if faulted and not self.can_fault:
            self._episode(now_s, CAN_FAULT)
            self._say(2, f"Fault: {CAN_FAULT}", log_text=f"FAULT: {CAN_FAULT}: {detail}")
        elif self.can_fault and not faulted:
            self._say(4, f"can: recovered ({send_errors - self._can_errors_before} failed sends)", status=False)
        if not faulted:
            self._can_errors_before = send_errors
        self.can_fault = faulted

    def note_health(self, now_s: float, faults: tuple[str, ...], warnings: tuple[str, ...], started: bool) -> None:
        """This tick's faults and warnings (started: estimation has begun, so losing data is news)."""
        new_faults = [f for f in faults if f not in self.active_faults]
        if new_faults and started:  # waiting for the first samples is not a fault episode; losing them later is
            for reason in new_faults:
                self._episode(now_s, reason)
                consequence = (f"dead reckoning, station keeping for at most {self.dead_reckon_s:g} s, then "
                               "thrusters stopped" if reason.startswith("estimate") and self.estimate_action == "dead_reckon"
                               else "thrusters stopped")
                self._say(2, f"Fault: {reason}: {consequence}", log_text=f"FAULT: {reason}: {consequence}")
        announced = self.active_faults if self._announced else ()
        if announced and not faults:
            self._say(5, "Estimate healthy again" if all(f.startswith("estimate") for f in announced)
                      else "Sensors fresh again")
        self._announced = bool(faults) and (self._announced or started)
        self.active_faults = tuple(faults)
        for warning in sorted(set(warnings) - self.warnings):
            self._say(4, warning, status=started)
        for warning in sorted(self.warnings - set(warnings)):
            self._say(6, f"{warning.split(':')[0]}: recovered", status=False)
        self.warnings = set(warnings)

    def note_control(self, now_s: float, finite: bool) -> None:
        """Whether the controller's demand was finite: a non-finite one is a fault episode (zero thrust)."""
        if not finite and not self.control_fault:
            self._episode(now_s, CONTROL_FAULT)
            self._say(2, f"Fault: {CONTROL_FAULT}: thrusters stopped",
                      log_text=f"FAULT: {CONTROL_FAULT}: thrusters stopped, controller reset")
        self.control_fault = not finite

    def note_capacity(self, now_s: float, beyond: bool) -> None:
        """An episode of demand beyond the thrusters' capacity: said once when it starts and once
        when it has been over for CAPACITY_CLEAR_S (a demand hovering at the edge would flap)."""
        if beyond:
            self.beyond_capacity_ticks += 1
            if self.capacity_since_s is None:
                self.capacity_since_s = now_s
                self.capacity_episodes += 1
                self._say(4, "Thrust: demand beyond thruster capacity, allocating the nearest")
            self._capacity_last_s = now_s
        elif self.capacity_since_s is not None and now_s - self._capacity_last_s >= CAPACITY_CLEAR_S:
            self._say(6, f"thrust: demand within capacity again after "
                      f"{self._capacity_last_s - self.capacity_since_s:.1f} s", status=False)
            self.capacity_since_s = None

    def note_heading_recovery(self, now_s: float, recovering: bool) -> None:
        """The controller braking to get back a heading its thrusters could not hold: said when
        it starts and when the heading is back (robust.heading_recovery_rad)."""
        if recovering and not self._recovering_heading:
            self.heading_recoveries += 1
            self._say(4, "Heading: beyond what the thrusters hold, braking to recover it")
        elif self._recovering_heading and not recovering:
            self._say(6, "heading recovered", status=False)
        self._recovering_heading = recovering

    def action(self, now_s: float, estimating: bool, estimate_ok: bool, controlling: bool) -> str:
        """What the thrusters do this tick, and the state: no estimate -> zero (waiting or fault);
        an unhealthy one -> FS_EKF_ACTION; a healthy one -> the mode steers (controlling: armed in
        a mode whose reference went through the controller last tick)."""
        if not estimating:
            self.state = FAULT if self.state != WAITING else WAITING
            return ZERO
        if estimate_ok:
            self.state = ACTIVE
            self.dead_reckon_since_s = None
            return STEER
        self.state = FAULT
        if self.dead_reckon_since_s is None:
            self.dead_reckon_since_s = now_s
        if (self.estimate_action == "dead_reckon" and controlling
                and now_s - self.dead_reckon_since_s <= self.dead_reckon_s):
            return DEAD_RECKON
        return STOP

    # -- requests ----------------------------------------------------------------------------
    def begin(self, start_mode: Mode | None) -> None:
        """Estimation has started: autopilot.guidance's start mode (None: wait for a ground station)."""
        self.start_mode = start_mode

    def request_arm(self, now_s: float, armed: bool, health: VehicleHealth, why: str = "ground station",
                    force: bool = False) -> bool:
        """True when the vessel armed or disarmed (arming re-enters the mode from where it is)."""
        if armed == self.armed:
            return False
        if armed:
            failures = [] if force else prearm_failures(health, self.mode)
            if failures:
                self._say(4, "PreArm: " + "; ".join(failures))
                return False
        self.armed = armed
        self.mode_log.append({"t_s": now_s, "mode": self.mode.name, "armed": armed, "why": why})
        self._say(6 if armed else 5, f"{'Armed' if armed else 'Disarmed'} ({why})")
        if armed:
            self._entries.append(self.mode)
        return True

    def request_mode(self, now_s: float, mode: Mode, health: VehicleHealth, why: str = "ground station") -> bool:
        """True when the mode was entered (again, if it was the mode already)."""
        refusal = mode_refusal(mode, health)
        if refusal:
            self._say(4, f"Mode {mode.name} refused: {refusal}")
            return False
        previous, self.mode = self.mode, mode
        self._entries.append(mode)
        self.mode_log.append({"t_s": now_s, "mode": mode.name, "armed": self.armed, "why": why})
        if mode != previous:
            self._say(6, f"Mode {mode.name} ({why})")
        return True

    def switch_silently(self, mode: Mode) -> None:
        """Not a request: AUTO starts over on a new mission, or falls back to LOITER when its
        mission is cleared (nothing said, nothing logged, as before the commander)."""
        self.mode = mode
        self._entries.append(mode)

    def auto_start(self, now_s: float, health: VehicleHealth, why: str) -> None:
        """Arm into the start mode as soon as the pre-arm checks pass."""
        if self.start_mode is None or self.armed or prearm_failures(health, self.start_mode):
            return
        self.request_mode(now_s, self.start_mode, health, why)
        self.request_arm(now_s, True, health, why)
        self.start_mode = None

    # -- failsafes ---------------------------------------------------------------------------
    def check_gcs(self, now_s: float, last_heard_s: float | None, health: VehicleHealth) -> None:
        if last_heard_s is not None:
            self.gcs_failsafe.heard(last_heard_s)
        mode = self.gcs_failsafe.check(now_s, self.armed, self.mode)
        if mode is None:
            return
        action = self.gcs_failsafe.action
        self._episode(now_s, GCS_LOST)
        self._say(2, f"Failsafe: GCS lost, {action}", log_text=(
            f"FAILSAFE: no ground-station heartbeat for {self.gcs_failsafe.timeout_s:.1f} s: {action}"))
        if mode != self.mode:
            self.request_mode(now_s, mode, health, "GCS failsafe")

    def check_battery(self, now_s: float, voltage_v: float, health: VehicleHealth) -> bool:
        """True when the battery failsafe triggers now (once; it latches)."""
        fs = self.battery_failsafe
        if not fs.check(now_s, voltage_v):
            return False
        self._episode(now_s, BATTERY_LOW)
        self._say(2, f"Failsafe: battery low {voltage_v:.2f} V, {fs.action}", log_text=(
            f"FAILSAFE: battery {voltage_v:.2f} V below {fs.threshold_v:.2f} V for {fs.timer_s:.1f} s: {fs.action}"))
        mode = fs.mode()
        if self.armed and mode is not None and mode != self.mode:
            self.request_mode(now_s, mode, health, "battery failsafe")
        return True

    def check_fence(self, now_s: float, x_n_m: float, y_e_m: float, home_ne_m: tuple[float, float] | None,
                    health: VehicleHealth) -> None:
        """The geofence at the estimated position (a healthy estimate's: a glitch must not breach)."""
        fs = self.fence
        change = fs.check(now_s, x_n_m, y_e_m, home_ne_m)
        if change == "clear":
            self._say(5, "Fence: back inside")
        if change != "breach":
            return
        if not self.armed:  # said, and arming refused; nothing to stop
            self._say(4, f"Fence: {fs.breached}")
            return
        mode = fs.mode(home_ne_m is not None)
        action = "report only" if mode is None else mode.name
        self._episode(now_s, FENCE_BREACHED)
        # (the mode change says itself: "Mode RTL (fence breached)"; STATUSTEXT holds 50 characters)
        self._say(2, f"Fence breached: {fs.breached}", log_text=(
            f"FAILSAFE: fence breached at [{x_n_m:.1f}, {y_e_m:.1f}] ({fs.breached}): {action}"))
        if mode is not None and mode != self.mode:
            self.request_mode(now_s, mode, health, "fence breached")

    # -- parameters --------------------------------------------------------------------------
    def update_params(self, cfg) -> None:
        self.estimate_action, self.dead_reckon_s = cfg.failsafe.estimate_action, cfg.failsafe.dead_reckon_s
        self.gcs_failsafe.update_params(cfg)
        self.battery_failsafe.update_params(cfg)
        self.fence.update_params(cfg)

    def params_in_use(self) -> dict:
        return {"failsafe.estimate_action": self.estimate_action, "failsafe.dead_reckon_s": self.dead_reckon_s,
                **self.gcs_failsafe.params_in_use(), **self.battery_failsafe.params_in_use(),
                **self.fence.params_in_use()}
