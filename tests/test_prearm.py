"""Pre-arm as ground stations see it, pure: SYS_STATUS's health bits (PREARM_CHECK healthy exactly
when an ARM would be accepted) and the periodic "PreArm: ..." texts."""
from __future__ import annotations

import dataclasses

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.prearm import PREARM_TEXT_PERIOD_S, PrearmTexts
from autopilot.mavlink.telemetry import sensor_health, sys_status
from autopilot.modes import Mode, VehicleHealth
from autopilot.runtime.commander import prearm_failures
from autopilot.vehicle import VehicleSnapshot

GOOD = VehicleHealth(sensors_fresh=True, escs_alive=True, position_ok=True, heading_ok=True, estimate_ok=True,
                     mission_items=3, home_set=True)
PREARM = mv.MAV_SYS_STATUS_PREARM_CHECK


def snapshot(health=GOOD, mode=Mode.HOLD, armed=False) -> VehicleSnapshot:
    return VehicleSnapshot(t_s=10.0, boot_t_s=0.0, armed=armed, mode=mode, state="active", health=health)


def bad(**changes) -> VehicleHealth:
    return dataclasses.replace(GOOD, **changes)


@pytest.mark.parametrize("health, mode, armed, armable", [
    (GOOD, Mode.HOLD, False, True),
    (GOOD, Mode.AUTO, False, True),
    (bad(escs_alive=False), Mode.HOLD, False, False),
    (bad(sensors_fresh=False), Mode.LOITER, False, False),
    (bad(faults=("position: stale",)), Mode.HOLD, False, False),
    (bad(mission_items=0), Mode.AUTO, False, False),  # AUTO needs a mission; HOLD does not
    (bad(mission_items=0), Mode.HOLD, False, True),
    (bad(battery_ok=False), Mode.HOLD, False, False),
    (bad(escs_alive=False), Mode.HOLD, True, True),  # armed: always healthy, as MAVLink defines the bit
])
def test_prearm_check_bit_is_healthy_exactly_when_arming_would_be_accepted(health, mode, armed, armable):
    s = snapshot(health, mode, armed)
    fields = sys_status(s, errors_comm=0)
    assert fields["onboard_control_sensors_present"] & PREARM and fields["onboard_control_sensors_enabled"] & PREARM
    assert bool(fields["onboard_control_sensors_health"] & PREARM) == armable
    if not armed:
        assert armable == (prearm_failures(health, mode) == [])


@pytest.mark.parametrize("field, bit", [
    ("position_ok", mv.MAV_SYS_STATUS_SENSOR_GPS), ("heading_ok", mv.MAV_SYS_STATUS_SENSOR_3D_MAG),
    ("estimate_ok", mv.MAV_SYS_STATUS_AHRS), ("escs_alive", mv.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)])
def test_each_sensor_bit_follows_its_health_field(field, bit):
    assert sensor_health(snapshot(GOOD)) & bit
    assert not sensor_health(snapshot(bad(**{field: False}))) & bit
    others = sensor_health(snapshot(bad(**{field: False}))) & ~bit & ~PREARM
    assert others == sensor_health(snapshot(GOOD)) & ~bit & ~PREARM


FAILING = snapshot(bad(escs_alive=False, sensors_fresh=False))


@pytest.mark.parametrize("steps, expected", [
    # (t_s, snapshot, gcs heard) per step -> texts per step
    ([(0.0, FAILING, False), (1.0, FAILING, False)], [[], []]),  # nobody listening yet
    ([(0.0, FAILING, False), (1.0, FAILING, True), (2.0, FAILING, True)],
     [[], ["PreArm: position or heading not fresh", "PreArm: ESCs silent"], []]),
    ([(0.0, FAILING, True), (PREARM_TEXT_PERIOD_S - 0.1, FAILING, True), (PREARM_TEXT_PERIOD_S, FAILING, True)],
     [["PreArm: position or heading not fresh", "PreArm: ESCs silent"], [],
      ["PreArm: position or heading not fresh", "PreArm: ESCs silent"]]),
    ([(0.0, snapshot(), True), (1.0, snapshot(bad(battery_ok=False)), True)], [[], ["PreArm: battery low"]]),
    ([(0.0, snapshot(bad(escs_alive=False), armed=True), True)], [[]]),  # armed: nothing to say
])
def test_prearm_texts_soon_after_a_gcs_is_heard_then_every_period(steps, expected):
    texts = PrearmTexts()
    assert [texts.due(t, s, heard) for t, s, heard in steps] == expected
