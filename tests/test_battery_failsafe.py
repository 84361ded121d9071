"""The battery failsafe with the simulator and the daemon as processes: the simulated ESCs draw on a
tiny battery (0.03 Ah: drained in seconds by the circle's thrust), report its sagging voltage in
esc.Status, and the daemon, past FS_BATT_TIMER below FS_BATT_VOLTAGE (both set over MAVLink), says
so and returns home; a ground station sees the battery in SYS_STATUS and BATTERY_STATUS, and arming
is refused afterwards."""
from __future__ import annotations

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.modes import Mode
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
THRESHOLD_V = 11.8  # the battery starts at 12.6 V open circuit: about 30 % of it used


@pytest.fixture
def draining_vessel(tmp_path):
    # The failsafe itself is off (the default) until the ground station sets its parameters.
    rig = Vessel(tmp_path, extra=["autopilot.guidance=circle", "simulator.battery_capacity_ah=0.03"])
    yield rig
    rig.close()


def test_a_draining_battery_triggers_the_failsafe_once_and_the_vessel_returns_home(draining_vessel):
    rig = draining_vessel
    with rig.client() as gcs:
        for name, value in (("FS_BATT_TIMER", 1.0), ("FS_BATT_ACTION", 3.0), ("FS_BATT_VOLTAGE", THRESHOLD_V)):
            gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": name.encode(),
                                        "param_value": value, "param_type": mv.MAV_PARAM_TYPE_REAL32})
            echo = gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == name)
            assert echo is not None and echo.param_value == pytest.approx(value), name
        # Full, armed in CIRCLE by autopilot.guidance: the battery is known and healthy.
        status = gcs.recv({"SYS_STATUS"}, START_TIMEOUT_S,
                          lambda m: m.onboard_control_sensors_present & mv.MAV_SYS_STATUS_SENSOR_BATTERY)
        assert status is not None, rig.logs()
        assert status.onboard_control_sensors_health & mv.MAV_SYS_STATUS_SENSOR_BATTERY
        assert THRESHOLD_V * 1000 < status.voltage_battery <= 12602 and status.battery_remaining == -1  # 12.6 V in float16
        battery = gcs.recv({"BATTERY_STATUS"}, TIMEOUT_S)
        assert battery.charge_state == mv.MAV_BATTERY_CHARGE_STATE_OK and battery.voltages[1] == 65535
        armed = gcs.recv({"HEARTBEAT"}, START_TIMEOUT_S,
                         lambda m: m.type != mv.MAV_TYPE_GCS and m.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED)
        assert armed is not None and armed.custom_mode == Mode.CIRCLE, rig.logs()

        text = gcs.recv({"STATUSTEXT"}, 120.0, lambda m: m.text.startswith("Failsafe: battery low"))
        assert text is not None, (gcs.statustexts, rig.logs())
        assert text.text.endswith(", rtl") and text.severity == mv.MAV_SEVERITY_CRITICAL
        volts = float(text.text.split("low ")[1].split(" V")[0])
        assert volts < THRESHOLD_V
        rtl = gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == Mode.RTL)
        assert rtl is not None and rtl.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED, gcs.statustexts
        low = gcs.recv({"SYS_STATUS"}, TIMEOUT_S)
        assert not low.onboard_control_sensors_health & mv.MAV_SYS_STATUS_SENSOR_BATTERY
        assert gcs.recv({"BATTERY_STATUS"}, TIMEOUT_S).charge_state == mv.MAV_BATTERY_CHARGE_STATE_LOW

        # Latched: disarmed, the thrusters stop and the voltage recovers, yet arming is refused.
        assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mv.MAV_RESULT_ACCEPTED
        assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) != mv.MAV_RESULT_ACCEPTED
        refusal = gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text.startswith("PreArm") and "battery low" in m.text)
        assert refusal is not None, gcs.statustexts
        assert not gcs.recv({"SYS_STATUS"}, TIMEOUT_S).onboard_control_sensors_health & mv.MAV_SYS_STATUS_PREARM_CHECK
    report = rig.stop_daemon()
    assert [f["reason"] for f in report["faults"]].count("battery low") == 1
    assert any(m["mode"] == "RTL" and m["why"] == "battery failsafe" for m in report["modes"])
    assert report["battery_failsafe"] and report["battery_source"] == "escs"
    assert report["mavlink"]["params"]["sets_accepted"] == 3
    assert sum(t.startswith("Failsafe: battery low") for t in gcs.statustexts) == 1
