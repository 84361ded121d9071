"""Vehicle modes and the health the arming checks read: what the vessel is asked to do.

Mode numbers are ArduPilot Rover's custom modes, so ground stations that know Rover (QGroundControl,
Mission Planner, MAVProxy, MAVSDK) show their names:

    MANUAL   0   the ground station's MANUAL_CONTROL sticks, as force demands (open loop)
    HOLD     4   thrusters off: the vessel drifts
    LOITER   5   station keeping where the vessel was when the mode began (Experiment II)
    CIRCLE   9   Experiment I: the 10 m circle at 0.2 m/s around the local origin
    AUTO    10   the stored mission
    RTL     11   back to home (where the vessel was armed), then station keeping there
    GUIDED  15   a position target from SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT

Disarmed, whatever the mode, the thrusters are commanded to zero. The arming checks, mode refusals
and failsafes are the commander's (autopilot/runtime/commander.py). Pure: no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass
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
    fence: str = ""  # why the geofence forbids arming ("": it does not)
