"""Signing under attack, against the daemon as a process over loopback UDP: a forged frame that
must not lock the real ground station out, unsigned heartbeats that must not keep the GCS-loss
failsafe quiet, a replay after a restart, and telemetry for signed peers only. Two keys: the
vessel's (A) and an attacker's (B); the forged frames are built byte by byte (testing/attack_rig.py)."""
from __future__ import annotations

import json

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.modes import Mode
from testing.attack_rig import Attacker, forged_command
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
KEY_A, KEY_B = bytes(range(32)), bytes(range(100, 132))
ARM, DISARM = (1.0, 21196.0, 0, 0, 0, 0, 0), (0.0, 21196.0, 0, 0, 0, 0, 0)  # forced: no sensors needed


@pytest.fixture
def signed_vessel(tmp_path):
    (tmp_path / "key").write_text(KEY_A.hex() + "\n")
    rig = Vessel(tmp_path, simulator=False, extra=[f"mavlink.signing_key_file={tmp_path / 'key'}"])
    yield rig
    rig.close()


def vehicle_heartbeat(gcs, armed: bool):
    return gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS
                    and bool(m.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED) == armed)


def test_a_forged_frame_with_the_largest_timestamp_does_not_lock_the_ground_station_out(signed_vessel):
    with signed_vessel.client(signing_key=KEY_A) as gcs:
        assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *DISARM) == mv.MAV_RESULT_ACCEPTED
        attacker = Attacker(gcs.endpoint.destinations()[0])
        try:
            # The GCS's own stream (link 0, 255/190), timestamp 2^48-1: one with a random signature,
            # one signed with another key. pymavlink recorded the timestamp before checking either.
            attacker.send_raw(forged_command(mv.MAV_CMD_COMPONENT_ARM_DISARM, ARM, key=None))
            attacker.send_raw(forged_command(mv.MAV_CMD_COMPONENT_ARM_DISARM, ARM, key=KEY_B))
            # The real ground station, correctly signed, is still heard: its arm, then its disarm.
            assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *ARM) == mv.MAV_RESULT_ACCEPTED
            assert vehicle_heartbeat(gcs, armed=True) is not None
            assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *DISARM) == mv.MAV_RESULT_ACCEPTED
            assert vehicle_heartbeat(gcs, armed=False) is not None
            assert attacker.recv({"COMMAND_ACK"}, 1.0) is None  # the forgeries got no answer
        finally:
            attacker.close()
    report = signed_vessel.stop_daemon()
    assert report["mavlink"]["mavlink_bad_signatures"] >= 2


def test_with_signing_on_unsigned_heartbeats_do_not_keep_the_gcs_failsafe_quiet(signed_vessel):
    with signed_vessel.client(signing_key=KEY_A) as gcs:
        gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": b"FS_GCS_TIMEOUT",
                                    "param_value": 1.0, "param_type": mv.MAV_PARAM_TYPE_REAL32})
        assert gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == "FS_GCS_TIMEOUT").param_value == 1.0
        gcs.set_mode(Mode.GUIDED)
        assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *ARM) == mv.MAV_RESULT_ACCEPTED
        attacker = Attacker(gcs.endpoint.destinations()[0], system_id=255)  # even the GCS's own id
        heartbeat = dict(type=mv.MAV_TYPE_GCS, autopilot=mv.MAV_AUTOPILOT_INVALID, base_mode=0, custom_mode=0,
                         system_status=mv.MAV_STATE_ACTIVE, mavlink_version=3)
        attacker.in_background(lambda: attacker.send("heartbeat", **heartbeat), 0.2)
        try:
            # The failsafe arms once a ground station was heard: one signed beat, then a barrier.
            gcs.link.send("heartbeat", heartbeat)
            assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                mv.MAV_RESULT_ACCEPTED
            gcs.statustexts.clear()
            gcs.heartbeats_on.clear()  # the real ground station falls silent; only unsigned beats go on
            seen = gcs.recv({"STATUSTEXT"}, 4 * TIMEOUT_S, lambda m: "Failsafe: GCS lost" in m.text)
            assert seen is not None, gcs.statustexts
            assert gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS
                            and m.custom_mode == Mode.LOITER) is not None
        finally:
            attacker.close()
            gcs.heartbeats_on.set()
        gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *DISARM)
    report = signed_vessel.stop_daemon()
    assert report["mavlink"]["mavlink_ignored"].get("unsigned heartbeat (signing on)", 0) > 0


def test_a_signed_arm_replayed_after_a_restart_is_refused(signed_vessel):
    with signed_vessel.client(signing_key=KEY_A) as gcs:
        daemon = gcs.endpoint.destinations()[0]
        captured = []  # what an eavesdropper on the radio records: the signed bytes
        for params in (ARM, (mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.GUIDED, 0, 0, 0, 0, 0)):
            command = mv.MAV_CMD_COMPONENT_ARM_DISARM if params is ARM else mv.MAV_CMD_DO_SET_MODE
            msg = gcs.endpoint.mav.command_long_encode(1, 1, command, 0, *params)
            captured.append(msg.pack(gcs.endpoint.mav))
            gcs.endpoint.sock.sendto(captured[-1], daemon)
            assert gcs.recv({"COMMAND_ACK"}, TIMEOUT_S, lambda m, c=command: m.command == c).result == \
                mv.MAV_RESULT_ACCEPTED
        assert vehicle_heartbeat(gcs, armed=True) is not None
        assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *DISARM) == mv.MAV_RESULT_ACCEPTED
    signed_vessel.stop_daemon()
    stored_path = signed_vessel.state_dir / "signing.json"
    stored = json.loads(stored_path.read_text()) if stored_path.exists() else None
    signed_vessel.start_daemon()
    with signed_vessel.client(signing_key=KEY_A) as gcs:  # a fresh client: its clock is now
        attacker = Attacker(gcs.endpoint.destinations()[0])
        try:
            for frame in captured:  # well within the minute a new stream would be given
                attacker.send_raw(frame)
            # A barrier: the link reads its socket in order, so once this is answered the replays were seen.
            assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                mv.MAV_RESULT_ACCEPTED
            assert attacker.recv({"COMMAND_ACK"}, 1.0) is None
            assert vehicle_heartbeat(gcs, armed=False).custom_mode == Mode.HOLD
            # The ground station itself goes on: signed, with timestamps newer than any stored.
            assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, *DISARM) == mv.MAV_RESULT_ACCEPTED
        finally:
            attacker.close()
    report = signed_vessel.stop_daemon()
    assert report["mavlink"]["mavlink_bad_signatures"] >= 2 and not report["armed"]
    # The GCS's stream was on disk, and our own timestamp went on rising across the restart.
    assert stored is not None and any(row[1:3] == [255, 190] for row in stored["streams"])
    assert json.loads(stored_path.read_text())["own_timestamp"] > stored["own_timestamp"]


def test_telemetry_to_signed_streams_only_to_a_peer_that_signed(tmp_path):
    (tmp_path / "key").write_text(KEY_A.hex() + "\n")
    rig = Vessel(tmp_path, ports=2, simulator=False,
                 extra=[f"mavlink.signing_key_file={tmp_path / 'key'}", "mavlink.telemetry_to=signed"])
    try:
        with rig.client(0, signing_key=KEY_A) as signed, rig.client(1) as unsigned:
            # HEARTBEAT goes to everyone (a ground station must find the vessel to speak to it);
            # the streams go to the peer whose messages carried a valid signature.
            assert signed.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                mv.MAV_RESULT_ACCEPTED
            assert signed.recv({"SYS_STATUS"}, TIMEOUT_S) is not None
            assert signed.recv({"MISSION_CURRENT"}, TIMEOUT_S) is not None
            assert unsigned.recv({"SYS_STATUS", "MISSION_CURRENT"}, 3.0) is None
            assert unsigned.recv({"HEARTBEAT"}, TIMEOUT_S) is not None
    finally:
        rig.close()
