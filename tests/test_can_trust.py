"""Trust no CAN frame: the daemon as its own process, a ground station on MAVLink, and the test
as the other nodes on the Zenoh CAN bus, sending what a broken or foreign node would."""
from __future__ import annotations

import math
import threading

import can
import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.telemetry import SENSOR_BITS
from drivers.dronecan_codec import BatteryInfo, EscStatus, encode_frames
from drivers.zenoh_session import open_session, wait_for_subscribers
from drivers.sensor_link import key
from testing.hil_support import START_TIMEOUT_S, SensorSource, Watch, session_for, value
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0


class EscImpostor:
    """The test as ESC nodes: esc.Status for every thruster index at about 20 Hz, from given nodes."""

    def __init__(self, can_endpoint: str, nodes, **fields):
        self.bus = can.Bus(interface="zenoh", channel="hil0", connect=[can_endpoint])
        assert self.bus.wait_for_peers(START_TIMEOUT_S), "no CAN peer: the daemon did not start"
        self.nodes, self.fields = tuple(nodes), fields
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        tid = 0
        while not self.done.wait(0.05):  # the status rate of these fake ESCs, not a test wait
            for index, node in enumerate(self.nodes):
                status = EscStatus(**(dict(error_count=0, voltage_v=12.0, current_a=1.0, temperature_k=300.0,
                                            rpm=0, power_rating_pct=0, esc_index=index) | self.fields))
                for arbitration_id, data in encode_frames(status, node, tid):
                    self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))
            tid = (tid + 1) % 32

    def close(self) -> None:
        self.done.set()
        self.thread.join(timeout=2.0)
        self.bus.shutdown()


@pytest.fixture
def vessel_without_escs(tmp_path, request):
    """The daemon, the test as its sensors (fresh, finite), and no simulator: no ESC answers."""
    rig = Vessel(tmp_path, simulator=False, extra=getattr(request, "param", ()))
    session = open_session(listen=[value(rig.overrides, "link.sensor_endpoint")])
    source = SensorSource(session, value(rig.overrides, "link.vessel_id"))
    assert wait_for_subscribers(source.position, START_TIMEOUT_S), rig.logs()
    source.thread.start()
    watcher = session_for(value(rig.overrides, "link.telemetry_endpoint"))
    rig.telemetry = Watch(watcher, key(value(rig.overrides, "link.vessel_id"), "telemetry"))
    yield rig
    source.done.set()
    source.thread.join(timeout=2.0)
    rig.telemetry.close()
    watcher.close()
    rig.close()
    session.close()


def wait_heard(rig, frames: int = 60) -> None:
    """Until the daemon has taken `frames` CAN frames (some rounds of the impostor's esc.Status)."""
    assert rig.telemetry.wait_for(lambda s: s["can_frames_rx"] >= frames, START_TIMEOUT_S) is not None, rig.logs()


def test_esc_status_from_a_node_not_configured_for_the_thruster_does_not_let_the_vessel_arm(vessel_without_escs):
    rig = vessel_without_escs
    impostor = EscImpostor(value(rig.overrides, "can.zenoh_endpoint"), nodes=(99, 99, 99, 99))
    try:
        wait_heard(rig)
        with rig.client() as gcs:
            # The sensors are fresh: the position stream is the estimator's, so the vessel is running.
            assert gcs.recv({"GLOBAL_POSITION_INT"}, START_TIMEOUT_S) is not None, rig.logs()
            result = gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            assert result != mv.MAV_RESULT_ACCEPTED, rig.logs()
            said = any(t.startswith("PreArm") and "ESCs silent" in t for t in gcs.statustexts) or \
                gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text.startswith("PreArm") and "ESCs silent" in m.text)
            assert said, gcs.statustexts
            hb = gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS)
            assert not hb.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        impostor.close()
    report = rig.stop_daemon()
    assert not report["armed"] and report["esc_foreign_status"]["99"] > 0
    assert any("silent" in w for w in report["warnings"])
    assert "node 99 claims ESC index 0" in (rig.tmp_path / "autopilot1.log").read_text()


@pytest.mark.parametrize("field, telemetry, unknown", [("voltage_v", "voltage", 65535),
                                                      ("current_a", "current", 65535),
                                                      ("temperature_k", "temperature", 255)])
def test_a_nan_in_esc_status_is_unknown_the_escs_are_alive_and_telemetry_goes_on(vessel_without_escs, field,
                                                                                telemetry, unknown):
    """NaN is the DSDL's "unknown" (an ESC without that sensor): the status is believed, the field
    shown unknown. Seen before an earlier fix: round(NaN) raised in the MAVLink thread once a second
    and took MISSION_CURRENT and ESC_TELEMETRY_1_TO_4 with it, while HEARTBEAT went on."""
    rig = vessel_without_escs
    impostor = EscImpostor(value(rig.overrides, "can.zenoh_endpoint"), nodes=(20, 21, 22, 23), rpm=1234,
                           **{field: math.nan})
    try:
        wait_heard(rig)
        with rig.client() as gcs:
            assert gcs.recv({"GLOBAL_POSITION_INT"}, START_TIMEOUT_S) is not None, rig.logs()
            for name in ("MISSION_CURRENT", "ESC_TELEMETRY_1_TO_4"):  # three of each, at 1 Hz
                for _ in range(3):
                    assert gcs.recv({name}, TIMEOUT_S) is not None, (name, rig.logs())
            esc = gcs.last["ESC_TELEMETRY_1_TO_4"]
            assert list(esc.rpm) == [1234] * 4 and list(getattr(esc, telemetry)) == [unknown] * 4
            escs_bit = SENSOR_BITS["escs"]  # alive: SYS_STATUS says the ESCs are healthy
            assert gcs.recv({"SYS_STATUS"}, TIMEOUT_S, lambda m: m.onboard_control_sensors_health & escs_bit), rig.logs()
    finally:
        impostor.close()
    report = rig.stop_daemon()
    assert not any(kind.startswith("esc_status") for kind in report["can_bad_frame_kinds"]), report["can_bad_frame_kinds"]
    assert report["mavlink"]["mavlink_stream_errors"] == {}
    assert all("esc" not in f.get("reason", "") for f in report["faults"])


MONITOR = 30


@pytest.mark.parametrize("vessel_without_escs", [[f"esc.battery_node_id={MONITOR}"]], indirect=True)
def test_a_battery_monitors_battery_info_wins_over_the_escs_and_only_from_its_node(vessel_without_escs):
    rig = vessel_without_escs
    escs = EscImpostor(value(rig.overrides, "can.zenoh_endpoint"), nodes=(20, 21, 22, 23), voltage_v=12.5, current_a=1.25)
    bus = escs.bus
    try:
        wait_heard(rig)
        with rig.client() as gcs:
            # ESCs only: their mean voltage, their summed current, no state of charge.
            status = gcs.recv({"SYS_STATUS"}, TIMEOUT_S, lambda m: m.voltage_battery != 65535)
            assert status is not None, rig.logs()
            assert (status.voltage_battery, status.current_battery, status.battery_remaining) == (12500, 500, -1)
            # A BatteryInfo from another node is not the monitor's; then the monitor's own.
            for node, volts in ((31, 10.0), (MONITOR, 11.75)):
                info = BatteryInfo(300.0, volts, 7.5, 88.0, 20.0, 50.0, 0.0, 1, 127, 42, 2, model_name=b"3S")
                for arbitration_id, data in encode_frames(info, node, 0):
                    bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))
            status = gcs.recv({"SYS_STATUS"}, TIMEOUT_S, lambda m: m.voltage_battery == 11750)
            assert status is not None, rig.logs()
            assert (status.current_battery, status.battery_remaining) == (750, 42)
            battery = gcs.recv({"BATTERY_STATUS"}, TIMEOUT_S, lambda m: m.voltages[0] == 11750)
            assert battery.temperature == 2685 and battery.battery_remaining == 42
    finally:
        escs.close()
    report = rig.stop_daemon()
    assert report["battery_foreign_info"] == {"31": 1}
