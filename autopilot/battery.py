"""The battery, as the daemon knows it, and the low-voltage failsafe. Pure: readings and times in.

The ESCs share one battery, and each esc.Status carries its bus voltage and its own current: the
battery's voltage is the mean of those known, its current their sum (unknown, NaN, if any ESC's
is: DroneCAN's NaN means unknown). A battery monitor's BatteryInfo, when one is configured
(`esc.battery_node_id`), fresh and knows the voltage, measures the battery itself and wins: its
voltage, current (the whole draw, electronics too), state of charge and temperature.

The failsafe (FS_BATT_VOLTAGE, FS_BATT_TIMER, FS_BATT_ACTION) triggers once the voltage has stayed
below the threshold for the timer's length, so that one sag under load does not; it then latches,
as ArduPilot's does: a battery whose voltage recovers once the thrusters stop is still low.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from autopilot.modes import Mode

BATTERY_INFO_TIMEOUT_S = 5.0  # BatteryInfo comes at 0.2-1 Hz (its DSDL): older is not the battery now
BATTERY_FAILSAFE_ACTIONS = ("none", "hold", "loiter", "rtl")
_ACTION_MODES = {"none": None, "hold": Mode.HOLD, "loiter": Mode.LOITER, "rtl": Mode.RTL}


@dataclass(frozen=True)
class BatteryReading:
    voltage_v: float
    current_a: float  # NaN: unknown
    remaining_pct: int | None = None  # None: unknown (only a battery monitor knows it)
    temperature_k: float = math.nan
    source: str = "escs"  # or "battery_info"


def battery_reading(esc_statuses, battery_info, now_s: float, esc_timeout_s: float) -> BatteryReading | None:
    """esc_statuses: per thruster (esc.Status or None, receive time or None); battery_info: the
    monitor's (BatteryInfo or None, receive time or None). None when nothing fresh says anything."""
    info, info_t_s = battery_info
    if info is not None and now_s - info_t_s <= BATTERY_INFO_TIMEOUT_S and info.voltage_v == info.voltage_v:
        return BatteryReading(info.voltage_v, info.current_a, info.state_of_charge_pct, info.temperature_k,
                              "battery_info")
    fresh = [status for status, t_s in esc_statuses if status is not None and now_s - t_s <= esc_timeout_s]
    if not fresh:
        return None
    known_v = [s.voltage_v for s in fresh if s.voltage_v == s.voltage_v]
    return BatteryReading(sum(known_v) / len(known_v) if known_v else math.nan, sum(s.current_a for s in fresh))


@dataclass
class BatteryFailsafe:
    """`check` is True once, when the voltage has been below threshold_v for timer_s without a
    break; unknown voltage (NaN) is a break, not a low. threshold_v 0: off."""

    threshold_v: float
    timer_s: float
    action: str = "rtl"
    triggered: bool = False
    _low_since_s: float | None = field(default=None, repr=False)

    def update_params(self, cfg) -> None:
        f = cfg.failsafe
        self.threshold_v, self.timer_s, self.action = f.batt_voltage_v, f.batt_timer_s, f.batt_action

    def params_in_use(self) -> dict:
        return {"failsafe.batt_voltage_v": self.threshold_v, "failsafe.batt_timer_s": self.timer_s,
                "failsafe.batt_action": self.action}

    def check(self, now_s: float, voltage_v: float) -> bool:
        if self.triggered or self.threshold_v <= 0:
            return False
        if not (math.isfinite(voltage_v) and voltage_v < self.threshold_v):
            self._low_since_s = None
            return False
        if self._low_since_s is None:
            self._low_since_s = now_s
        if now_s - self._low_since_s < self.timer_s:
            return False
        self.triggered = True
        return True

    def mode(self) -> Mode | None:
        """The mode the action asks for (None: none, warn only)."""
        return _ACTION_MODES[self.action]
