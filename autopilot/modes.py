"""Vehicle modes, arming checks and the ground-station failsafe: what the vessel is asked to do.

Mode numbers are ArduPilot Rover's custom modes, so ground stations that know Rover (QGroundControl,
Mission Planner, MAVProxy, MAVSDK) show their names:

    MANUAL   0   the ground station's MANUAL_CONTROL sticks, as force demands (open loop)
    HOLD     4   thrusters off: the vessel drifts
    LOITER   5   station keeping where the vessel was when the mode began (Experiment II)
    CIRCLE   9   Experiment I: the 10 m circle at 0.2 m/s around the local origin
    AUTO    10   the stored mission
    RTL     11   back to home (where the vessel was armed), then station keeping there
    GUIDED  15   a position target from SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT

Disarmed, whatever the mode, the thrusters are commanded to zero. Pure: no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum


class Mode(IntEnum):
    MANUAL = 0
    HOLD = 4
    LOITER = 5
    CIRCLE = 9
    AUTO = 10
    RTL = 11
    GUIDED = 15


MODE_BY_NAME = {m.name.lower(): m for m in Mode}
# Modes in which losing the ground station triggers the failsafe (as ArduPilot's FS_GCS).
GCS_FAILSAFE_MODES = frozenset({Mode.AUTO, Mode.GUIDED})
FAILSAFE_ACTIONS = ("hold", "loiter", "rtl", "continue")


@dataclass(frozen=True)
class VehicleHealth:
    """What the arming checks look at, from the daemon's supervisor."""

    sensors_fresh: bool
    escs_alive: bool
    faults: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    home_set: bool = False
    mission_items: int = 0
    position_ok: bool = False  # a fresh, finite position the estimator accepts
    heading_ok: bool = False  # a fresh, finite heading the estimator accepts
    estimate_ok: bool = False  # the estimate is healthy (the estimate failsafe is not active)
    battery_ok: bool = True  # the battery failsafe has not triggered (true while it is off or the voltage unknown)


def prearm_failures(health: VehicleHealth, mode: Mode) -> list[str]:
    """Why the vessel may not arm now (empty: it may)."""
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
