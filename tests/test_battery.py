"""The battery, pure: what the daemon makes of esc.Status and BatteryInfo, the low-voltage
failsafe's decisions as a table, the simulator's battery model, and the MAVLink fields."""
from __future__ import annotations

import math

import pytest

from autopilot.battery import BATTERY_INFO_TIMEOUT_S, BatteryFailsafe, BatteryReading, battery_reading
from autopilot.config import Config, ConfigError, load_config
from autopilot.mavlink.fields import INT16_MAX, UINT16_MAX
from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.params import BY_NAME, from_float, to_float
from autopilot.mavlink.telemetry import battery_status, sys_status
from autopilot.modes import Mode, VehicleHealth
from autopilot.vehicle import VehicleSnapshot
from drivers.dronecan_codec import BatteryInfo, EscStatus
from simulator.battery import Battery


def esc(voltage_v: float, current_a: float, index: int = 0) -> EscStatus:
    return EscStatus(0, voltage_v, current_a, 300.0, 0, 0, index)


INFO = BatteryInfo(301.15, 11.75, 6.5, 76.0, 20.0, 50.0, 0.0, 1, 127, 40, 3)
NOW = 100.0


@pytest.mark.parametrize("escs, info, expected", [
    ([(None, None)] * 4, (None, None), None),
    ([(esc(12.0, 1.0), NOW - 0.1), (esc(11.0, 2.5), NOW - 0.2), (None, None), (esc(13.0, 0.5), NOW - 0.3)],
     (None, None), BatteryReading(12.0, 4.0)),
    ([(esc(12.0, 1.0), NOW - 0.1), (esc(6.0, 9.0), NOW - 0.6)], (None, None), BatteryReading(12.0, 1.0)),  # stale
    ([(esc(12.0, 1.0), NOW - 0.6)], (None, None), None),
    ([(esc(12.0, 1.0), NOW - 0.1)], (INFO, NOW - 1.0), BatteryReading(11.75, 6.5, 40, 301.15, "battery_info")),
    ([(esc(12.0, 1.0), NOW - 0.1)], (INFO, NOW - BATTERY_INFO_TIMEOUT_S - 0.1), BatteryReading(12.0, 1.0)),
    ([(None, None)], (INFO, NOW - 2.0), BatteryReading(11.75, 6.5, 40, 301.15, "battery_info")),
])
def test_battery_reading_is_the_escs_mean_voltage_and_summed_current_or_the_monitors(escs, info, expected):
    assert battery_reading(escs, info, NOW, esc_timeout_s=0.5) == expected


def test_an_unknown_nan_reading_is_left_out_of_the_mean_and_makes_the_total_current_unknown():
    nan = math.nan
    reading = battery_reading([(esc(12.0, 1.0), NOW), (esc(nan, 2.0), NOW), (esc(11.0, nan), NOW)], (None, None), NOW,
                              esc_timeout_s=0.5)
    assert reading.voltage_v == 11.5 and math.isnan(reading.current_a)
    nothing_known = battery_reading([(esc(nan, nan), NOW)], (None, None), NOW, esc_timeout_s=0.5)
    assert math.isnan(nothing_known.voltage_v) and not BatteryFailsafe(11.0, 0.0).check(NOW, nothing_known.voltage_v)
    # A monitor that does not know the voltage does not win over ESCs that do.
    blind = BatteryInfo(301.15, nan, 6.5, 76.0, 20.0, 50.0, 0.0, 1, 127, 40, 3)
    assert battery_reading([(esc(12.0, 1.0), NOW)], (blind, NOW), NOW, esc_timeout_s=0.5) == BatteryReading(12.0, 1.0)


# (t_s, voltage) per step -> whether check() fires at that step; threshold 11 V, timer 2 s.
FAILSAFE_CASES = {
    "off at 0 V threshold": (0.0, [(0, 5.0), (10, 5.0), (20, 5.0)], [False, False, False]),
    "a sag shorter than the timer": (11.0, [(0, 10.5), (1.9, 10.5), (2.0, 11.2), (3.0, 10.5), (4.9, 10.5)],
                                     [False] * 5),
    "low for the timer": (11.0, [(0, 12.0), (1, 10.9), (2, 10.8), (3, 10.8), (4, 10.8)],
                          [False, False, False, True, False]),  # once: it latches
    "unknown voltage is a break": (11.0, [(0, 10.5), (1, math.nan), (2, 10.5), (3.9, 10.5), (4.0, 10.5)],
                                   [False, False, False, False, True]),
    "at the threshold is not low": (11.0, [(0, 11.0), (5, 11.0)], [False, False]),
}


@pytest.mark.parametrize("threshold, steps, fires", FAILSAFE_CASES.values(), ids=FAILSAFE_CASES)
def test_battery_failsafe_table(threshold, steps, fires):
    failsafe = BatteryFailsafe(threshold_v=threshold, timer_s=2.0)
    assert [failsafe.check(t, v) for t, v in steps] == fires
    assert failsafe.triggered == any(fires)


def test_a_triggered_failsafe_stays_triggered_when_the_voltage_recovers():
    failsafe = BatteryFailsafe(threshold_v=11.0, timer_s=1.0)
    assert not failsafe.check(0.0, 10.0) and failsafe.check(1.0, 10.0)
    assert not failsafe.check(2.0, 12.4) and failsafe.triggered  # thrusters stopped: no sag, still low


@pytest.mark.parametrize("action, mode", [("none", None), ("hold", Mode.HOLD), ("loiter", Mode.LOITER),
                                          ("rtl", Mode.RTL)])
def test_battery_failsafe_actions(action, mode):
    assert BatteryFailsafe(11.0, 1.0, action).mode() == mode


def test_the_failsafe_parameters_are_exposed_with_their_config_ranges():
    cfg = Config()
    assert (cfg.failsafe.batt_voltage_v, cfg.failsafe.batt_timer_s, cfg.failsafe.batt_action) == (0.0, 10.0, "rtl")
    action = BY_NAME["FS_BATT_ACTION"]
    assert action.choices == ("none", "hold", "loiter", "rtl")
    assert [from_float(action, to_float(action, a)) for a in action.choices] == list(action.choices)
    assert BY_NAME["FS_BATT_VOLTAGE"].key == "failsafe.batt_voltage_v"
    assert BY_NAME["FS_BATT_TIMER"].key == "failsafe.batt_timer_s"
    assert all(len(name) <= 16 for name in BY_NAME)
    with pytest.raises(ConfigError, match="expected one of 'none', 'hold', 'loiter', 'rtl'"):
        load_config(overrides=["failsafe.batt_action=land"])
    with pytest.raises(ConfigError, match="expected simulator.battery_empty_v below simulator.battery_full_v"):
        load_config(overrides=["simulator.battery_empty_v=13.0"])


def test_the_simulated_battery_falls_with_the_charge_used_and_sags_under_load():
    b = Battery(capacity_ah=2.0, full_v=12.6, empty_v=9.9, resistance_ohm=0.1)
    assert b.voltage_v == 12.6 and b.remaining_pct == 100.0
    b.draw(10.0, 360.0)  # 1 Ah: half
    assert b.used_ah == pytest.approx(1.0) and b.open_circuit_v == pytest.approx(11.25)
    assert b.voltage_v == pytest.approx(11.25 - 1.0)  # 10 A through 0.1 ohm
    b.draw(0.0, 10.0)
    assert b.voltage_v == pytest.approx(11.25)  # no draw, no sag
    b.draw(10.0, 3600.0)  # far past empty: it stays at the empty voltage, never below
    assert b.used_ah == 2.0 and b.open_circuit_v == pytest.approx(9.9) and b.remaining_pct == 0.0
    b.draw(math.nan, 1.0)  # a broken current reading draws nothing
    assert b.current_a == 0.0 and b.used_ah == 2.0
    with pytest.raises(ValueError):
        Battery(1.0, 9.0, 10.0, 0.0)


def snapshot(battery, battery_ok=True) -> VehicleSnapshot:
    health = VehicleHealth(sensors_fresh=True, escs_alive=True, battery_ok=battery_ok)
    return VehicleSnapshot(t_s=1.0, boot_t_s=0.0, armed=False, mode=Mode.HOLD, state="active", health=health,
                           battery=battery)


def test_sys_status_and_battery_status_report_the_battery_and_unknown_without_one():
    none = sys_status(snapshot(None), 0)
    assert (none["voltage_battery"], none["current_battery"], none["battery_remaining"]) == (UINT16_MAX, -1, -1)
    assert not none["onboard_control_sensors_present"] & mv.MAV_SYS_STATUS_SENSOR_BATTERY
    assert battery_status(snapshot(None)) is None
    escs = sys_status(snapshot(BatteryReading(12.3456, 4.567)), 0)
    assert (escs["voltage_battery"], escs["current_battery"], escs["battery_remaining"]) == (12346, 457, -1)
    assert escs["onboard_control_sensors_present"] & escs["onboard_control_sensors_health"] & \
        mv.MAV_SYS_STATUS_SENSOR_BATTERY
    low = sys_status(snapshot(BatteryReading(10.0, 4.0), battery_ok=False), 0)
    assert not low["onboard_control_sensors_health"] & mv.MAV_SYS_STATUS_SENSOR_BATTERY
    status = battery_status(snapshot(BatteryReading(11.75, 6.5, 40, 301.15, "battery_info")))
    assert status["voltages"] == [11750] + [UINT16_MAX] * 9 and status["current_battery"] == 650
    assert status["battery_remaining"] == 40 and status["temperature"] == 2800
    assert status["charge_state"] == mv.MAV_BATTERY_CHARGE_STATE_OK
    from_escs = battery_status(snapshot(BatteryReading(12.0, 1.0), battery_ok=False))
    assert from_escs["temperature"] == INT16_MAX and from_escs["battery_remaining"] == -1
    assert from_escs["charge_state"] == mv.MAV_BATTERY_CHARGE_STATE_LOW
    high = battery_status(snapshot(BatteryReading(80.0, 1.0)))  # beyond 65.534 V: the rest in cell 1
    assert high["voltages"][:3] == [65534, 14466, UINT16_MAX]
    for bad in (math.nan, math.inf):
        fields = battery_status(snapshot(BatteryReading(bad, bad)))
        assert fields["voltages"][0] == UINT16_MAX and fields["current_battery"] == -1
