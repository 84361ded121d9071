"""The ground-station link against the real daemon (and simulator) over UDP on loopback, at the
pymavlink level: telemetry, commands, parameters, every mission-protocol error path, uploads
through a lossy relay, and random bytes and wrong messages thrown at the link."""
from __future__ import annotations

import dataclasses
import math
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from autopilot.offline.gcs_client import ClientError, GroundClient
from autopilot.mavlink.link import mavlink as mv
from autopilot.config import Config, get_value
from autopilot.mavlink.params import PARAMS, to_float
from autopilot.mission import fence
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode
from testing.hil_support import START_TIMEOUT_S, free_udp_port
from testing.mavlink_rig import LossyRelay, Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0  # generous: a loaded 2-core machine


@pytest.fixture(scope="module")
def vessel(tmp_path_factory):
    # Port 0: the direct client; port 1: the lossy relay's. Quick re-requests keep lossy uploads short.
    rig = Vessel(tmp_path_factory.mktemp("mavlink"), ports=2,
                 extra=["mission.item_timeout_s=0.3", "mission.item_retries=6"])
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def gcs(vessel):
    client = vessel.client(0)
    yield client
    client.close()


def local(seq, x, y, command=mi.NAV_WAYPOINT, **kw) -> MissionItem:
    return MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x * 1e4), y=round(y * 1e4), **kw)


def plan(n: int, offset_m: float = 0.0) -> list[MissionItem]:
    return [local(0, 10, 0)] + [local(i, 10 + offset_m + 0.1 * i, 0.05 * i, param2=0.5) for i in range(1, n)]


def same_items(got: list[MissionItem], sent: list[MissionItem]) -> bool:
    """Item 0 reads back as the vehicle's home (as on ArduPilot); the rest exactly."""
    return len(got) == len(sent) and got[1:] == sent[1:]


def mission_ack(client: GroundClient):
    return client.recv({"MISSION_ACK"}, TIMEOUT_S)


def statustext(client: GroundClient, needle: str):
    """A STATUSTEXT containing needle: already seen (it may come before the reply it explains), or next."""
    seen = next((t for t in client.statustexts if needle in t), None)
    return seen or client.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: needle in m.text)


# -- telemetry -----------------------------------------------------------------------------
def test_heartbeat_says_surface_boat_with_rover_modes_and_telemetry_flows(gcs):
    hb = gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS)
    assert hb.type == mv.MAV_TYPE_SURFACE_BOAT and hb.autopilot == mv.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.get_header().srcComponent == 1
    assert hb.get_msgbuf()[0] == mv.PROTOCOL_MARKER_V2
    pos = gcs.recv({"GLOBAL_POSITION_INT"}, TIMEOUT_S)
    local_pos = gcs.recv({"LOCAL_POSITION_NED"}, TIMEOUT_S)
    att = gcs.recv({"ATTITUDE"}, TIMEOUT_S)
    assert pos is not None and local_pos is not None and att is not None
    # The simulator starts at Experiment I's pose (10, 0, 1.57) around the configured origin.
    assert 63.43 < pos.lat / 1e7 < 63.45 and 10.39 < pos.lon / 1e7 < 10.41
    assert abs(local_pos.x - 10.0) < 2.0 and abs(att.yaw - 1.57) < 0.5
    for name in ("SYS_STATUS", "VFR_HUD", "ESC_TELEMETRY_1_TO_4", "MISSION_CURRENT"):
        assert gcs.recv({name}, TIMEOUT_S) is not None, name
    sys_status = gcs.last["SYS_STATUS"]
    assert sys_status.onboard_control_sensors_health & mv.MAV_SYS_STATUS_SENSOR_GPS


def test_autopilot_version_and_home_on_request(gcs):
    assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mv.MAV_RESULT_ACCEPTED
    version = gcs.recv({"AUTOPILOT_VERSION"}, TIMEOUT_S)
    for capability in (mv.MAV_PROTOCOL_CAPABILITY_MISSION_INT, mv.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                       mv.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, mv.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert version.capabilities & capability
    # No home before the first fix ("no home position yet", FAILED): asked again, as a ground
    # station does, until the vessel just started has one.
    deadline = time.monotonic() + START_TIMEOUT_S
    while (result := gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_HOME_POSITION)) == mv.MAV_RESULT_FAILED \
            and time.monotonic() < deadline:
        gcs.recv(set(), 0.5)  # the vessel's messages meanwhile
    assert result == mv.MAV_RESULT_ACCEPTED
    home = gcs.recv({"HOME_POSITION"}, TIMEOUT_S)
    assert home is not None and abs(home.x - 10.0) < 2.0


def test_message_interval_is_set_and_read_back(gcs):
    msg_id = mv.MAVLINK_MSG_ID_ATTITUDE
    assert gcs.command(mv.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 50_000) == mv.MAV_RESULT_ACCEPTED
    assert gcs.command(mv.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id) == mv.MAV_RESULT_ACCEPTED
    assert gcs.recv({"MESSAGE_INTERVAL"}, TIMEOUT_S, lambda m: m.message_id == msg_id).interval_us == 50_000
    assert gcs.command(mv.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 0) == mv.MAV_RESULT_ACCEPTED  # the default again
    assert gcs.command(mv.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 50_000) == mv.MAV_RESULT_UNSUPPORTED


# -- commands and modes --------------------------------------------------------------------
def test_commands_are_acked_and_refusals_explained(gcs):
    assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mv.MAV_RESULT_ACCEPTED
    assert gcs.command(mv.MAV_CMD_DO_SET_MODE, mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 77) == mv.MAV_RESULT_DENIED
    assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.5) == mv.MAV_RESULT_DENIED
    assert gcs.command(mv.MAV_CMD_NAV_TAKEOFF) == mv.MAV_RESULT_UNSUPPORTED
    gcs.upload([])  # no mission: AUTO is refused, with the reason in a STATUSTEXT
    assert gcs.command(mv.MAV_CMD_DO_SET_MODE, mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.AUTO) == mv.MAV_RESULT_DENIED
    assert statustext(gcs, "AUTO needs a mission") is not None
    # A command for another system is not ours to answer.
    gcs.link.send("command_long", {"target_system": 42, "target_component": 1, "command": mv.MAV_CMD_COMPONENT_ARM_DISARM,
                                   "confirmation": 0, "param1": 1, "param2": 0, "param3": 0, "param4": 0, "param5": 0,
                                   "param6": 0, "param7": 0})
    assert gcs.recv({"COMMAND_ACK"}, 2.0) is None


def test_arm_hold_loiter_and_guided_target_by_command_int(gcs):
    gcs.set_mode(Mode.HOLD)
    result = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while result != mv.MAV_RESULT_ACCEPTED and time.monotonic() < deadline:  # ESCs answer within a second of start
        gcs.link.send("command_int", {"target_system": 1, "target_component": 1, "frame": 0,
                                      "command": mv.MAV_CMD_COMPONENT_ARM_DISARM, "current": 0, "autocontinue": 0,
                                      "param1": 1, "param2": 0, "param3": 0, "param4": 0, "x": 0, "y": 0, "z": 0})
        result = getattr(gcs.recv({"COMMAND_ACK"}, TIMEOUT_S), "result", None)
    assert result == mv.MAV_RESULT_ACCEPTED
    hb = gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.custom_mode == Mode.HOLD
    gcs.set_mode(Mode.GUIDED)
    start = gcs.recv({"LOCAL_POSITION_NED"}, TIMEOUT_S)
    target = (start.x + 0.6, start.y + 0.3)
    gcs.link.send("set_position_target_local_ned", {
        "time_boot_ms": 0, "target_system": 1, "target_component": 1, "coordinate_frame": mv.MAV_FRAME_LOCAL_NED,
        "type_mask": 0b110111111000, "x": target[0], "y": target[1], "z": 0, "vx": 0, "vy": 0, "vz": 0,
        "afx": 0, "afy": 0, "afz": 0, "yaw": 0, "yaw_rate": 0})
    near = gcs.recv({"LOCAL_POSITION_NED"}, 90.0, lambda m: math.hypot(m.x - target[0], m.y - target[1]) < 0.3)
    assert near is not None, gcs.statustexts
    # RTL: back to home (where it was armed), then station keeping there.
    # No home before the first fix ("no home position yet", FAILED): asked again, as a ground
    # station does, until the vessel just started has one.
    deadline = time.monotonic() + START_TIMEOUT_S
    while (result := gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_HOME_POSITION)) == mv.MAV_RESULT_FAILED \
            and time.monotonic() < deadline:
        gcs.recv(set(), 0.5)  # the vessel's messages meanwhile
    assert result == mv.MAV_RESULT_ACCEPTED
    home = gcs.recv({"HOME_POSITION"}, TIMEOUT_S)
    assert gcs.command(mv.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mv.MAV_RESULT_ACCEPTED
    back = gcs.recv({"LOCAL_POSITION_NED"}, 90.0, lambda m: math.hypot(m.x - home.x, m.y - home.y) < 0.3)
    assert back is not None and gcs.last["HEARTBEAT"].custom_mode == Mode.RTL
    gcs.set_mode(Mode.LOITER)
    gcs.arm(False)
    assert gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and not m.base_mode & 128)


def test_legacy_set_mode_as_mavproxy_sends_it(gcs):
    gcs.link.send("set_mode", {"target_system": 1, "base_mode": mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                               "custom_mode": Mode.LOITER})
    assert gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == Mode.LOITER)
    gcs.set_mode(Mode.HOLD)


def test_auto_right_after_an_upload_sees_the_new_mission(gcs):
    """`autopilot mission upload --start`: the upload's ACK, then at once arm and AUTO, before
    the control loop has published a snapshot with the mission in it."""
    gcs.upload([])
    gcs.upload(plan(3))
    gcs.arm_when_ready(START_TIMEOUT_S)
    gcs.set_mode(Mode.AUTO)
    assert gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == Mode.AUTO)
    gcs.set_mode(Mode.HOLD)
    gcs.arm(False)


def test_manual_sticks_drive_the_thrusters_and_stop_when_released(gcs):
    gcs.set_mode(Mode.MANUAL)
    gcs.arm_when_ready(START_TIMEOUT_S)
    try:
        def pushing(m) -> bool:
            gcs.link.send("manual_control", {"target": 1, "x": 500, "y": 0, "z": 0, "r": 0, "buttons": 0})
            return m.throttle > 0
        assert gcs.recv({"VFR_HUD"}, TIMEOUT_S * 3, pushing) is not None
        # Sticks stop coming: after 1 s the thrusters are commanded to zero.
        assert gcs.recv({"VFR_HUD"}, TIMEOUT_S, lambda m: m.throttle == 0) is not None
    finally:
        gcs.arm(False)
        gcs.set_mode(Mode.HOLD)


# -- parameters ----------------------------------------------------------------------------
def param_value(gcs: GroundClient, name: str):
    return gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == name)


def param_set(gcs: GroundClient, name: str, value: float, param_type=mv.MAV_PARAM_TYPE_REAL32):
    gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": name.encode(),
                                "param_value": value, "param_type": param_type})
    return param_value(gcs, name)


def test_parameters_list_read_and_set_with_ranges(gcs):
    gcs.link.send("param_request_list", {"target_system": 1, "target_component": 1})
    seen = {}
    while len(seen) < len(PARAMS):
        msg = gcs.recv({"PARAM_VALUE"}, TIMEOUT_S)
        assert msg is not None, seen
        seen[msg.param_id] = msg
    assert set(seen) == {p.name for p in PARAMS} and all(m.param_count == len(PARAMS) for m in seen.values())
    assert param_set(gcs, "WP_SPEED", 0.3).param_value == pytest.approx(0.3)
    gcs.link.send("param_request_read", {"target_system": 1, "target_component": 1, "param_id": b"WP_SPEED",
                                         "param_index": -1})
    assert param_value(gcs, "WP_SPEED").param_value == pytest.approx(0.3)
    for bad in (-1.0, math.nan, math.inf):
        assert param_set(gcs, "WP_SPEED", bad).param_value == pytest.approx(0.3)  # refused: the old value
    assert statustext(gcs, "WP_SPEED refused") is not None
    assert param_set(gcs, "FS_GCS_ACTION", 2, mv.MAV_PARAM_TYPE_INT32).param_value == 2  # rtl
    assert param_set(gcs, "FS_GCS_ACTION", 9, mv.MAV_PARAM_TYPE_INT32).param_value == 2
    gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": b"NO_SUCH_PARAM",
                                "param_value": 1.0, "param_type": mv.MAV_PARAM_TYPE_REAL32})
    assert statustext(gcs, "no such parameter") is not None
    param_set(gcs, "FS_GCS_ACTION", 1, mv.MAV_PARAM_TYPE_INT32)
    param_set(gcs, "WP_SPEED", 0.2)


# -- the mission protocol's error paths, over UDP ------------------------------------------
def send_count(client: GroundClient, n: int, mission_type: int = mi.MISSION) -> None:
    client._send("mission_count", count=n, mission_type=mission_type)


def send_item(client: GroundClient, item: MissionItem, **changes) -> None:
    fields = dict(seq=item.seq, frame=item.frame, command=item.command, current=item.current,
                  autocontinue=item.autocontinue, param1=item.param1, param2=item.param2, param3=item.param3,
                  param4=item.param4, x=item.x, y=item.y, z=item.z, mission_type=item.mission_type)
    fields.update(changes)
    client._send("mission_item_int", **fields)


def request(client: GroundClient):
    return client.recv({"MISSION_REQUEST_INT", "MISSION_ACK"}, TIMEOUT_S)


def test_upload_download_and_clear(gcs):
    items = plan(30)
    gcs.upload(items)
    assert same_items(gcs.download(), items)
    gcs.link.send("mission_clear_all", {"target_system": 1, "target_component": 1, "mission_type": mi.MISSION})
    assert mission_ack(gcs).type == mi.ACCEPTED
    assert gcs.download() == []


@pytest.mark.parametrize("bad, result", [
    (dict(command=22), mi.UNSUPPORTED),  # NAV_TAKEOFF
    (dict(frame=7), mi.UNSUPPORTED_FRAME),
    (dict(frame=mi.FRAME_GLOBAL_INT, x=int(95e7)), mi.INVALID_PARAM5_X),
    (dict(frame=mi.FRAME_GLOBAL_INT, x=int(64.5e7)), mi.INVALID_PARAM5_X),  # 118 km away
    (dict(param1=math.nan), mi.ACCEPTED),  # NaN hold time: the default (0 s)
    (dict(param2=-3.0), mi.INVALID_PARAM2),
    (dict(command=mi.NAV_LOITER_TURNS, param1=math.nan, param3=2.0), mi.INVALID_PARAM1),
])
def test_a_bad_item_is_refused_with_its_result_and_the_old_mission_stays(gcs, bad, result):
    old = plan(5)
    gcs.upload(old)
    new = plan(8, offset_m=1.0)
    send_count(gcs, len(new))
    msg = request(gcs)
    while msg.get_type() == "MISSION_REQUEST_INT":
        send_item(gcs, new[msg.seq], **(bad if msg.seq == 4 else {}))
        msg = request(gcs)
    assert msg.type == result
    got = gcs.download()
    if result != mi.ACCEPTED:
        assert same_items(got, old)
    else:  # the NaN is kept (it means "the default"), the rest as sent
        assert math.isnan(got[4].param1) and got[1:4] + got[5:] == new[1:4] + new[5:]


def test_out_of_order_items_are_requested_again_and_the_upload_completes(gcs):
    items = plan(6)
    send_count(gcs, len(items))
    assert request(gcs).seq == 0
    send_item(gcs, items[0])
    assert request(gcs).seq == 1
    send_item(gcs, items[3])  # skipped 1 and 2
    assert request(gcs).seq == 1
    for seq in range(1, len(items)):
        send_item(gcs, items[seq])
        msg = request(gcs)
    assert msg.get_type() == "MISSION_ACK" and msg.type == mi.ACCEPTED
    assert same_items(gcs.download(), items)


def test_a_silent_uploader_times_out_and_the_old_mission_stays(gcs):
    old = plan(4)
    gcs.upload(old)
    send_count(gcs, 10)
    first = request(gcs)
    assert first.get_type() == "MISSION_REQUEST_INT" and first.seq == 0
    repeats = []
    while (msg := request(gcs)) is not None and msg.get_type() == "MISSION_REQUEST_INT":
        repeats.append(msg.seq)
    assert repeats and set(repeats) == {0}  # asked again, then gave up
    assert msg.type == mi.OPERATION_CANCELLED
    assert same_items(gcs.download(), old)


def test_a_second_concurrent_uploader_is_denied(gcs):
    items = plan(5)
    send_count(gcs, len(items))
    assert request(gcs).seq == 0
    # A second ground station (system 200) on its own socket starts an upload of its own.
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    intruder.settimeout(TIMEOUT_S)
    mav = mv.MAVLink(None, srcSystem=200, srcComponent=190)
    mav.robust_parsing = True
    try:
        intruder.sendto(mav.mission_count_encode(1, 1, 3, 0).pack(mav), gcs.endpoint.destinations()[0])
        ack = None
        while ack is None:
            data, _ = intruder.recvfrom(65535)
            ack = next((m for m in mav.parse_buffer(data) or [] if m.get_type() == "MISSION_ACK"), None)
    finally:
        intruder.close()
    assert ack.type == mi.DENIED and ack.target_system == 200
    for seq in range(len(items)):  # the first upload goes on undisturbed
        send_item(gcs, items[seq])
        msg = request(gcs)
    assert msg.get_type() == "MISSION_ACK" and msg.type == mi.ACCEPTED
    assert same_items(gcs.download(), items)


def test_legacy_mission_item_and_nan_positions(gcs):
    old = plan(3)
    gcs.upload(old)
    items = [MissionItem(seq=i, frame=mi.FRAME_GLOBAL_RELATIVE_ALT, command=mi.NAV_WAYPOINT,
                         x=round((63.4390 + 1e-6 * i) * 1e7), y=round(10.3990 * 1e7)) for i in range(3)]
    send_count(gcs, 3)
    msg = request(gcs)
    while msg.get_type() == "MISSION_REQUEST_INT":
        gcs._send_item(items[msg.seq], legacy=True)
        msg = request(gcs)
    assert msg.type == mi.ACCEPTED
    downloaded = gcs.download()
    # MISSION_ITEM carries float32 degrees: 63.4 deg is only good to 3.8e-6 deg (0.4 m), which is
    # why ground stations use MISSION_ITEM_INT.
    assert all(abs(a.x - b.x) <= 40 for a, b in zip(downloaded[1:], items[1:])) and len(downloaded) == 3
    send_count(gcs, 3)
    assert request(gcs).seq == 0
    gcs._send_item(items[0], legacy=True)
    assert request(gcs).seq == 1
    gcs._send("mission_item", seq=1, frame=mi.FRAME_GLOBAL, command=mi.NAV_WAYPOINT, current=0, autocontinue=1,
              param1=0, param2=0, param3=0, param4=0, x=math.nan, y=10.399, z=0, mission_type=0)
    assert request(gcs).type == mi.INVALID_PARAM5_X
    assert [i.x for i in gcs.download()] == [i.x for i in downloaded]


def test_rally_points_are_unsupported_and_say_so(gcs):
    send_count(gcs, 4, mi.RALLY)
    ack = mission_ack(gcs)
    assert ack.type == mi.UNSUPPORTED and ack.mission_type == mi.RALLY
    gcs._send("mission_request_list", mission_type=mi.RALLY)
    count = gcs.recv({"MISSION_COUNT"}, TIMEOUT_S)
    assert count.count == 0 and count.mission_type == mi.RALLY


def test_a_fence_goes_up_and_down_beside_the_mission_and_a_bad_one_is_refused(gcs):
    mission = gcs.download()
    circle = MissionItem(seq=0, frame=mi.FRAME_GLOBAL_INT, command=fence.CIRCLE_INCLUSION, param1=50.0,
                         x=634389000, y=103990000, mission_type=mi.FENCE)
    gcs.upload([circle], mission_type=mi.FENCE)
    assert gcs.download(mission_type=mi.FENCE) == [circle] and gcs.download() == mission
    with pytest.raises(ClientError, match="INVALID_PARAM1"):
        gcs.upload([dataclasses.replace(circle, param1=-5.0)], mission_type=mi.FENCE)
    assert gcs.download(mission_type=mi.FENCE) == [circle]
    gcs._send("mission_clear_all", mission_type=mi.FENCE)
    assert mission_ack(gcs).type == mi.ACCEPTED and gcs.download(mission_type=mi.FENCE) == []


def test_too_big_a_mission_has_no_space(gcs):
    send_count(gcs, 5000)
    assert mission_ack(gcs).type == mi.NO_SPACE


def test_set_current_out_of_range_answers_the_unchanged_current(gcs):
    gcs.upload(plan(4))
    gcs._send("mission_set_current", seq=50)
    assert statustext(gcs, "no mission item 50") is not None
    assert gcs.recv({"MISSION_CURRENT"}, TIMEOUT_S).seq != 50
    assert gcs.command(mv.MAV_CMD_DO_SET_MISSION_CURRENT, 50) == mv.MAV_RESULT_DENIED


# -- a lossy link ---------------------------------------------------------------------------
def test_uploads_through_a_lossy_relay_arrive_whole_or_not_at_all(vessel, gcs):
    client_port = free_udp_port()
    relay = LossyRelay(vessel.ports[1], client_port, drop=0.2, seed=11)
    lossy = GroundClient(f"udpin:127.0.0.1:{client_port}", system_id=250)
    try:
        lossy.wait_vehicle(START_TIMEOUT_S)
        outcomes = []
        stored = plan(3)
        gcs.upload(stored)
        for attempt in range(4):
            new = plan(40, offset_m=attempt + 1.0)
            try:
                lossy.upload(new, timeout_s=0.5, retries=12)
                outcomes.append("accepted")
            except ClientError:
                outcomes.append("refused or unknown")
            got = gcs.download()  # over the clean link: what the vessel really holds
            assert same_items(got, new) or same_items(got, stored), (attempt, len(got))
            stored = new if same_items(got, new) else stored
        assert relay.dropped > 0.1 * (relay.dropped + relay.passed)
        assert "accepted" in outcomes, outcomes
        # An upload the lossy client gave up on holds the vessel's one upload slot until it times
        # out (item timeout x retries); then the clean link's upload is no longer DENIED.
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            try:
                gcs.upload(plan(3))
                break
            except ClientError as exc:
                if "DENIED" not in str(exc) or time.monotonic() > deadline:
                    raise
                gcs.recv(set(), 0.2)  # the vessel's messages meanwhile, then ask again
    finally:
        lossy.close()
        relay.close()


# -- random bytes and valid-but-wrong messages -----------------------------------------------
WRONG_MESSAGES = st.one_of(
    st.builds(lambda seq, frame, cmd, x, p1: ("mission_item_int", dict(target_system=1, target_component=1, seq=seq,
                                                                    frame=frame, command=cmd, current=0, autocontinue=1,
                                                                    param1=p1, param2=0, param3=0, param4=0, x=x, y=0,
                                                                    z=0, mission_type=0)),
              st.integers(0, 65535), st.integers(0, 255), st.integers(0, 65535), st.integers(-2**31, 2**31 - 1),
              st.floats(allow_nan=True, allow_infinity=True, width=32)),
    st.builds(lambda n, t: ("mission_count", dict(target_system=1, target_component=1, count=n, mission_type=t)),
              st.integers(0, 65535), st.integers(0, 255)),
    st.builds(lambda seq, t: ("mission_request_int", dict(target_system=1, target_component=1, seq=seq, mission_type=t)),
              st.integers(0, 65535), st.integers(0, 255)),
    st.builds(lambda c, p: ("command_long", dict(target_system=1, target_component=1, command=c, confirmation=0,
                                                 param1=p, param2=p, param3=0, param4=0, param5=p, param6=0, param7=0)),
              st.sampled_from([400, 176, 300, 20, 17, 224, 178, 192, 511, 512, 510, 520, 0, 65535]),
              st.floats(allow_nan=True, allow_infinity=True, width=32)),
    st.builds(lambda name, v: ("param_set", dict(target_system=1, target_component=1, param_id=name, param_value=v,
                                                 param_type=9)),
              st.sampled_from([p.name.encode() for p in PARAMS] + [b"", b"\xff\xfe", b"X" * 16]),
              st.floats(allow_nan=True, allow_infinity=True, width=32)),
    st.builds(lambda x, y, r: ("manual_control", dict(target=1, x=x, y=y, z=0, r=r, buttons=0)),
              st.integers(-32768, 32767), st.integers(-32768, 32767), st.integers(-32768, 32767)),
    st.builds(lambda seq: ("mission_set_current", dict(target_system=1, target_component=1, seq=seq)),
              st.integers(0, 65535)),
)


FUZZ_CASES = st.one_of(st.binary(min_size=0, max_size=300).map(lambda b: ("raw", b)), WRONG_MESSAGES)


def test_fuzz_random_bytes_and_wrong_messages_only_move_counters(vessel, gcs):
    errors_before = gcs.recv({"SYS_STATUS"}, TIMEOUT_S).errors_comm

    @settings(max_examples=150, deadline=None, derandomize=True,  # the same cases every run: no flakes
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(FUZZ_CASES)
    def throw(case):
        kind, payload = case
        if kind == "raw":
            gcs.endpoint.sock.sendto(payload, gcs.endpoint.destinations()[0])
        else:
            gcs.link.send(kind, payload)
        assert vessel.daemon.poll() is None  # no case kills the daemon

    throw()
    # A barrier: the link answers in order, so once this read is answered every fuzz reply is in.
    gcs.link.send("param_request_read", {"target_system": 1, "target_component": 1, "param_id": b"WP_RADIUS",
                                         "param_index": -1})
    assert param_value(gcs, "WP_RADIUS") is not None
    # The fuzz may have set any parameter to any value in its range (e.g. ESC_STATUS_TMO tiny):
    # valid, accepted, and persisted. Back to the defaults, by PARAM_SET as a ground station would.
    for spec in PARAMS:
        default = to_float(spec, get_value(Config(), spec.key))
        assert param_set(gcs, spec.name, default, spec.param_type).param_value == pytest.approx(default), spec.name
    gcs.set_mode(Mode.HOLD)
    gcs.arm(False)
    gcs.upload(plan(3))
    assert same_items(gcs.download(), plan(3))
    assert vessel.daemon.poll() is None
    status = gcs.recv({"SYS_STATUS"}, TIMEOUT_S)
    assert status.errors_comm > errors_before  # bad frames are counted, and shown to the ground station


# -- ground-station loss --------------------------------------------------------------------
def test_losing_the_ground_station_in_guided_triggers_the_failsafe(gcs):
    assert param_set(gcs, "FS_GCS_TIMEOUT", 1.0).param_value == pytest.approx(1.0)
    assert param_set(gcs, "FS_GCS_ACTION", 1, mv.MAV_PARAM_TYPE_INT32).param_value == 1  # loiter
    gcs.set_mode(Mode.GUIDED)
    gcs.arm_when_ready(START_TIMEOUT_S)
    gcs.statustexts.clear()
    gcs.heartbeats_on.clear()  # the ground station falls silent
    try:
        assert statustext(gcs, "Failsafe: GCS lost") is not None
        hb = gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == Mode.LOITER)
        assert hb is not None and hb.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED  # still armed, holding position
    finally:
        gcs.heartbeats_on.set()
    gcs.set_mode(Mode.HOLD)
    gcs.arm(False)
    param_set(gcs, "FS_GCS_TIMEOUT", 5.0)
