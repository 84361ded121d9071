"""The commander, pure: tables of health, requests and time against what it decides and says."""
from __future__ import annotations

import dataclasses

import pytest

from autopilot.config import load_config
from autopilot.modes import Mode, VehicleHealth
from autopilot.runtime import commander as c
from autopilot.runtime.commander import Commander

GOOD = VehicleHealth(sensors_fresh=True, escs_alive=True, position_ok=True, heading_ok=True, estimate_ok=True,
                     mission_items=3, home_set=True)


def commander(*overrides: str) -> Commander:
    return Commander(load_config(overrides=list(overrides)))


def texts(k: Commander) -> list[str]:
    return [e.text for e in k.events() if e.status]


def bad(**changes) -> VehicleHealth:
    return dataclasses.replace(GOOD, **changes)


@pytest.mark.parametrize("health, mode, reasons", [
    (bad(sensors_fresh=False), Mode.HOLD, ["position or heading not fresh"]),
    (bad(position_ok=False), Mode.HOLD, ["position glitch"]),
    (bad(heading_ok=False), Mode.HOLD, ["heading glitch"]),
    (bad(escs_alive=False), Mode.HOLD, ["ESCs silent"]),
    (bad(faults=("position: stale",)), Mode.HOLD, ["position: stale"]),
    (bad(faults=("estimate: no position accepted for 1 s",)), Mode.LOITER, ["estimate: no position accepted for 1 s"]),
    (bad(mission_items=1), Mode.AUTO, ["no mission"]),
    (bad(battery_ok=False), Mode.HOLD, ["battery low"]),
    (bad(escs_alive=False, battery_ok=False), Mode.HOLD, ["ESCs silent", "battery low"]),
])
def test_each_failed_check_refuses_arming_with_its_reason(health, mode, reasons):
    k = commander()
    k.mode = mode
    assert c.prearm_failures(health, mode) == reasons
    assert not k.request_arm(10.0, True, health) and not k.armed
    assert texts(k) == ["PreArm: " + "; ".join(reasons)]
    assert k.entries() == [] and not k.mode_log
    # Forced, the same vessel arms (MAV_CMD_COMPONENT_ARM_DISARM's magic number).
    assert k.request_arm(10.0, True, health, force=True) and k.armed and k.entries() == [mode]


def test_arming_healthy_re_enters_the_mode_and_disarming_does_not():
    k = commander()
    assert k.request_mode(1.0, Mode.LOITER, GOOD) and k.entries() == [Mode.LOITER]
    assert k.request_arm(2.0, True, GOOD, why="test") and k.entries() == [Mode.LOITER]
    assert not k.request_arm(3.0, True, GOOD)  # already armed: nothing happens, nothing said
    assert k.request_arm(4.0, False, GOOD) and not k.armed and k.entries() == []
    assert texts(k) == ["Mode LOITER (ground station)", "Armed (test)", "Disarmed (ground station)"]
    assert [(e["mode"], e["armed"]) for e in k.mode_log] == [("LOITER", False), ("LOITER", True), ("LOITER", False)]


@pytest.mark.parametrize("mode, health, refusal", [
    (Mode.AUTO, bad(mission_items=0), "AUTO needs a mission"),
    (Mode.AUTO, bad(mission_items=1), "AUTO needs a mission"),  # item 0 is home: one item is no mission
    (Mode.RTL, bad(home_set=False), "RTL needs a home position"),
])
def test_mode_refusals_keep_the_mode_and_say_why(mode, health, refusal):
    k = commander()
    k.request_mode(0.0, Mode.LOITER, GOOD)
    k.events(), k.entries()
    assert not k.request_mode(1.0, mode, health) and k.mode == Mode.LOITER and k.entries() == []
    assert texts(k) == [f"Mode {mode.name} refused: {refusal}"]


@pytest.mark.parametrize("mode", [Mode.MANUAL, Mode.HOLD, Mode.LOITER, Mode.CIRCLE, Mode.AUTO, Mode.RTL,
                                  Mode.GUIDED])
def test_every_mode_is_entered_when_healthy(mode):
    k = commander()
    assert k.request_mode(1.0, mode, GOOD) and k.mode == mode and k.entries() == [mode]


@pytest.mark.parametrize("action, mode", [("hold", Mode.HOLD), ("loiter", Mode.LOITER), ("rtl", Mode.RTL),
                                          ("continue", Mode.AUTO)])
def test_gcs_loss_in_auto_switches_to_the_failsafe_action_once(action, mode):
    k = commander("mavlink.gcs_timeout_s=5", f"mavlink.gcs_failsafe_action={action}")
    k.request_mode(0.0, Mode.AUTO, GOOD)
    k.request_arm(0.0, True, GOOD)
    k.events(), k.entries()
    k.check_gcs(1.0, 1.0, GOOD)  # heard at 1 s
    k.check_gcs(6.0, 1.0, GOOD)  # 5 s: not yet (more than the timeout triggers)
    assert k.mode == Mode.AUTO and not k.faults
    k.check_gcs(6.1, 1.0, GOOD)
    assert k.mode == mode and [f["reason"] for f in k.faults] == [c.GCS_LOST]
    said = texts(k)
    assert said[0] == f"Failsafe: GCS lost, {action}"
    assert k.entries() == ([] if mode == Mode.AUTO else [mode])
    k.check_gcs(20.0, 1.0, GOOD)  # once per loss
    assert len(k.faults) == 1
    k.request_mode(21.0, Mode.AUTO, GOOD)
    k.check_gcs(22.0, 21.5, GOOD)  # heard again, then lost again: a second episode
    k.check_gcs(27.0, 21.5, GOOD)
    assert len(k.faults) == 2


@pytest.mark.parametrize("armed, mode, heard", [
    (False, Mode.AUTO, 1.0),   # disarmed
    (True, Mode.LOITER, 1.0),  # not a mode that needs the ground station
    (True, Mode.AUTO, None),   # never heard: started without one
])
def test_gcs_loss_is_no_failsafe_disarmed_outside_auto_or_never_heard(armed, mode, heard):
    k = commander("mavlink.gcs_timeout_s=5")
    k.request_mode(0.0, mode, GOOD)
    k.request_arm(0.0, armed, GOOD)
    k.check_gcs(1.0, heard, GOOD)
    k.check_gcs(100.0, heard, GOOD)
    assert k.mode == mode and not k.faults


def test_battery_low_for_the_timer_triggers_rtl_once_latches_and_refuses_arming():
    k = commander("failsafe.batt_voltage_v=11", "failsafe.batt_timer_s=2", "failsafe.batt_action=rtl")
    k.request_mode(0.0, Mode.AUTO, GOOD)
    k.request_arm(0.0, True, GOOD)
    k.events(), k.entries()
    assert not k.check_battery(1.0, 10.5, GOOD)
    assert not k.check_battery(2.0, 11.5, GOOD)  # a break: the timer starts over
    assert not k.check_battery(3.0, 10.5, GOOD) and not k.check_battery(4.9, 10.5, GOOD)
    assert k.check_battery(5.0, 10.5, GOOD)
    assert k.mode == Mode.RTL and k.entries() == [Mode.RTL] and k.faults[-1]["reason"] == c.BATTERY_LOW
    assert texts(k) == ["Failsafe: battery low 10.50 V, rtl", "Mode RTL (battery failsafe)"]
    assert not k.check_battery(6.0, 12.5, GOOD) and k.battery_failsafe.triggered  # latched
    k.request_arm(7.0, False, GOOD)
    assert not k.request_arm(8.0, True, bad(battery_ok=not k.battery_failsafe.triggered))


def test_estimate_unhealthy_dead_reckons_for_its_time_then_stops_and_recovers():
    k = commander("failsafe.estimate_action=dead_reckon", "failsafe.dead_reckon_s=5")
    assert k.action(0.0, estimating=False, estimate_ok=False, controlling=False) == c.ZERO and k.state == c.WAITING
    assert k.action(1.0, True, True, True) == c.STEER and k.state == c.ACTIVE
    table = [(2.0, c.DEAD_RECKON), (4.0, c.DEAD_RECKON), (7.0, c.DEAD_RECKON), (7.01, c.STOP), (9.0, c.STOP)]
    for t_s, expected in table:
        assert k.action(t_s, True, False, True) == expected and k.state == c.FAULT, t_s
    assert k.action(10.0, True, True, True) == c.STEER and k.state == c.ACTIVE  # healthy: a fresh episode next
    assert k.action(11.0, True, False, True) == c.DEAD_RECKON
    assert k.action(12.0, True, False, False) == c.STOP  # nothing was being controlled (disarmed, HOLD)
    assert k.action(13.0, False, False, False) == c.ZERO and k.state == c.FAULT  # a sensor fault after data


def test_estimate_action_stop_never_dead_reckons():
    k = commander("failsafe.estimate_action=stop")
    k.action(0.0, True, True, True)
    assert k.action(0.1, True, False, True) == c.STOP


def test_sensor_faults_are_episodes_once_started_and_recovery_is_said():
    k = commander()
    k.note_health(0.0, ("position: no data",), (), started=False)  # waiting for the first samples: no episode
    assert not k.faults and texts(k) == []
    k.note_health(1.0, (), (), started=True)
    assert texts(k) == []  # the end of the wait is not news
    k.note_health(2.0, ("position: stale",), (), started=True)
    assert k.faults == [{"t_s": 2.0, "reason": "position: stale"}]
    assert texts(k) == ["Fault: position: stale: thrusters stopped"]
    k.note_health(2.1, ("position: stale",), (), started=True)  # the same episode
    assert len(k.faults) == 1 and texts(k) == []
    k.note_health(3.0, (), (), started=True)
    assert texts(k) == ["Sensors fresh again"] and k.current_faults() == []
    k.note_health(4.0, ("estimate: no position accepted for 1 s",), (), started=True)
    assert texts(k) == ["Fault: estimate: no position accepted for 1 s: dead reckoning, station keeping for at "
                        "most 5 s, then thrusters stopped"]
    k.note_health(5.0, (), (), started=True)
    assert texts(k) == ["Estimate healthy again"]


def test_a_silent_esc_is_a_warning_said_once_and_its_recovery_logged():
    k = commander()
    k.note_health(1.0, (), ("esc 2 (stern): silent",), started=True)
    assert texts(k) == ["esc 2 (stern): silent"] and k.warnings == {"esc 2 (stern): silent"} and not k.faults
    k.note_health(1.1, (), ("esc 2 (stern): silent",), started=True)
    assert k.events() == []
    k.note_health(2.0, (), (), started=True)
    assert [(e.text, e.status) for e in k.events()] == [("esc 2 (stern): recovered", False)]


def test_can_send_failures_are_one_episode_until_a_frame_goes_through():
    k = commander()
    k.note_can(0.0, False, 0)
    k.note_can(1.0, True, 1, "Network is down")
    k.note_can(1.1, True, 5, "Network is down")
    assert k.current_faults() == [c.CAN_FAULT] and k.faults == [{"t_s": 1.0, "reason": c.CAN_FAULT}]
    k.note_can(2.0, False, 7)
    assert not k.can_fault and k.current_faults() == []
    events = k.events()
    assert [(e.text, e.status) for e in events] == [("Fault: can: send failed", True),
                                                    ("can: recovered (7 failed sends)", False)]
    assert events[0].log_text == "FAULT: can: send failed: Network is down"


def test_a_non_finite_demand_is_one_episode_until_a_finite_one():
    k = commander()
    for t_s, finite in [(1.0, False), (1.01, False), (1.02, True), (2.0, False)]:
        k.note_control(t_s, finite)
    assert [f["t_s"] for f in k.faults] == [1.0, 2.0] and k.control_fault
    assert texts(k) == ["Fault: control: non-finite demand: thrusters stopped"] * 2


def test_a_capacity_episode_is_said_once_and_ends_after_a_second_within_capacity():
    k = commander()
    for t_s, beyond in [(0.0, True), (0.01, True), (0.5, False), (0.6, True), (1.5, False), (1.61, False)]:
        k.note_capacity(t_s, beyond)
    assert k.capacity_episodes == 1 and k.beyond_capacity_ticks == 3 and k.capacity_since_s is None
    assert texts(k) == ["Thrust: demand beyond thruster capacity, allocating the nearest"]


def test_a_heading_recovery_is_said_when_it_starts_and_when_the_heading_is_back():
    k = commander()
    for t_s, recovering in [(0.0, False), (0.01, True), (0.02, True), (0.5, False), (0.6, True)]:
        k.note_heading_recovery(t_s, recovering)
    assert k.heading_recoveries == 2
    assert [(e.text, e.status) for e in k.events()] == [
        ("Heading: beyond what the thrusters hold, braking to recover it", True), ("heading recovered", False),
        ("Heading: beyond what the thrusters hold, braking to recover it", True)]


def test_the_start_mode_arms_as_soon_as_the_checks_pass():
    k = commander()
    k.auto_start(0.0, GOOD, "start")  # not begun: estimation has not started
    assert not k.armed
    k.begin(Mode.CIRCLE)
    k.auto_start(1.0, bad(escs_alive=False), "start")
    assert not k.armed and texts(k) == []  # waits quietly
    k.auto_start(2.0, GOOD, "start")
    assert k.armed and k.mode == Mode.CIRCLE and k.entries() == [Mode.CIRCLE, Mode.CIRCLE]
    k.request_arm(3.0, False, GOOD)
    k.auto_start(4.0, GOOD, "start")  # once only
    assert not k.armed


def test_parameters_apply_live_and_are_reported_in_use():
    k = commander()
    cfg = load_config(overrides=["mavlink.gcs_timeout_s=9", "failsafe.dead_reckon_s=2", "failsafe.batt_voltage_v=10"])
    k.update_params(cfg)
    used = k.params_in_use()
    assert used["mavlink.gcs_timeout_s"] == 9 and used["failsafe.dead_reckon_s"] == 2
    assert used["failsafe.batt_voltage_v"] == 10
    k.action(0.0, True, True, True)
    assert k.action(1.0, True, False, True) == c.DEAD_RECKON and k.action(3.01, True, False, True) == c.STOP
