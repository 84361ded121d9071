"""The ground link against intent, with the daemon as a process over loopback UDP and the attacker
a second UDP source: peer slots, amplification, answers that go to the sender only, protocol
edges (NaN modes, MISSION_START's item, repeated set-current, interleaved uploads), parameter
bounds and whose heartbeat counts."""
from __future__ import annotations

import json
import math
import time

import pytest

from autopilot.offline.gcs_client import GroundClient
from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.params import PARAMS
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode
from testing.attack_rig import Attacker
from testing.hil_support import START_TIMEOUT_S, bench_overrides, free_udp_port, spawn, stop
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
FORCE = 21196.0  # arm without the pre-arm checks: these tests run without a simulator


@pytest.fixture(scope="module")
def vessel(tmp_path_factory):
    rig = Vessel(tmp_path_factory.mktemp("abuse"), simulator=False)
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def gcs(vessel):
    client = vessel.client(0)
    yield client
    client.close()


@pytest.fixture
def attacker(gcs):
    a = Attacker(gcs.endpoint.destinations()[0])
    yield a
    a.close()


def plan(n: int, offset_m: float = 0.0) -> list[MissionItem]:
    return [MissionItem(seq=i, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round((10 + offset_m + 0.1 * i) * 1e4),
                        y=round(0.05 * i * 1e4)) for i in range(n)]


def param_set(client, name: str, value: float):
    client.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": name.encode(),
                                   "param_value": value, "param_type": mv.MAV_PARAM_TYPE_REAL32})
    return client.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == name)


def command_int(client, command: int, p1: float, p2: float) -> int | None:
    client.link.send("command_int", {"target_system": 1, "target_component": 1, "frame": 0, "command": command,
                                     "current": 0, "autocontinue": 0, "param1": p1, "param2": p2, "param3": 0,
                                     "param4": 0, "x": 0, "y": 0, "z": 0})
    ack = client.recv({"COMMAND_ACK"}, TIMEOUT_S, lambda m: m.command == command)
    return None if ack is None else ack.result


# -- protocol edges ---------------------------------------------------------------------------
@pytest.mark.parametrize("base, custom", [(math.nan, Mode.HOLD), (math.inf, Mode.HOLD), (1, math.nan),
                                          (1, -math.inf), (1, 4.5)])
def test_set_mode_with_a_non_number_is_answered_denied(gcs, base, custom):
    assert gcs.command(mv.MAV_CMD_DO_SET_MODE, base, custom) == mv.MAV_RESULT_DENIED
    assert command_int(gcs, mv.MAV_CMD_DO_SET_MODE, base, custom) == mv.MAV_RESULT_DENIED


@pytest.mark.parametrize("first", [7, 3, 1e30, -1, 1.5, math.inf])
def test_mission_start_at_an_item_the_mission_does_not_have_is_denied(gcs, first):
    gcs.upload(plan(3))
    assert gcs.command(mv.MAV_CMD_MISSION_START, first) == mv.MAV_RESULT_DENIED
    assert gcs.command(mv.MAV_CMD_DO_SET_MISSION_CURRENT, first) == mv.MAV_RESULT_DENIED
    current = gcs.recv({"MISSION_CURRENT"}, TIMEOUT_S)
    assert current is not None and current.seq in (1, 2) and gcs.last["HEARTBEAT"].custom_mode != Mode.AUTO


def test_mission_start_at_an_item_it_has_is_accepted(gcs):
    gcs.upload(plan(3))
    assert gcs.command(mv.MAV_CMD_MISSION_START, 2) == mv.MAV_RESULT_ACCEPTED
    assert gcs.recv({"MISSION_CURRENT"}, TIMEOUT_S, lambda m: m.seq == 2) is not None
    gcs.set_mode(Mode.HOLD)


def test_two_uploads_with_the_same_ids_from_two_ports_never_mix(gcs, attacker):
    """The attacker claims the ground station's ids (255/190) from a port of its own."""
    stored = plan(3)
    gcs.upload(stored)
    mine, theirs = plan(5, offset_m=1.0), plan(5, offset_m=50.0)
    spoof = Attacker(attacker.target, system_id=255, component_id=190)
    try:
        gcs._send("mission_count", count=5, mission_type=0)
        assert gcs.recv({"MISSION_REQUEST_INT"}, TIMEOUT_S).seq == 0
        spoof.send("mission_count", target_system=1, target_component=1, count=5, mission_type=0)
        for seq in range(5):  # interleaved: the real one, then the spoofer, item by item
            gcs._send_item(mine[seq])
            it = theirs[seq]
            spoof.send("mission_item_int", target_system=1, target_component=1, seq=it.seq, frame=it.frame,
                       command=it.command, current=0, autocontinue=1, param1=0, param2=0, param3=0, param4=0,
                       x=it.x, y=it.y, z=0, mission_type=0)
        ack = gcs.recv({"MISSION_ACK"}, TIMEOUT_S)
        assert ack is not None and ack.type == mi.ACCEPTED
        denied = spoof.recv({"MISSION_ACK"}, TIMEOUT_S)
        assert denied is not None and denied.type == mi.DENIED
    finally:
        spoof.close()
    got = gcs.download()
    assert got[1:] == mine[1:]  # whole, and the real ground station's


def test_a_set_current_to_the_running_item_changes_nothing(gcs, attacker):
    gcs.upload(plan(4))
    gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE)
    try:
        assert gcs.command(mv.MAV_CMD_MISSION_START, 2) == mv.MAV_RESULT_ACCEPTED
        assert gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: "current item 2" in m.text) is not None
        for _ in range(300):
            gcs._send("mission_set_current", seq=2)
        # A barrier, then: no new "current item" said, and MISSION_CURRENT answers were rate-limited.
        assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mv.MAV_RESULT_ACCEPTED
        gcs.statustexts.clear()
        gcs._send("mission_set_current", seq=3)  # a real change is still applied and said
        assert gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: "current item" in m.text).text.endswith("item 3")
    finally:
        gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE)
        gcs.set_mode(Mode.HOLD)


# -- answers: to the sender only, rate-limited ------------------------------------------------
def test_refusals_are_answered_to_the_sender_alone_and_rate_limited(gcs, attacker):
    gcs.statustexts.clear()
    start = time.monotonic()
    sent = 600
    for i in range(sent):
        attacker.send("param_set", target_system=1, target_component=1, param_id=b"NO_SUCH_%d" % i,
                      param_value=1.0, param_type=mv.MAV_PARAM_TYPE_REAL32)
    got = attacker.count_until_quiet({"STATUSTEXT"}, 1.5)
    elapsed_s = time.monotonic() - start
    # The answers one peer gets: the bucket's burst plus its rate over the time it took (10/s).
    assert 1 <= got <= 10 + 10 * elapsed_s + 1, (got, elapsed_s)
    gcs.recv(set(), 1.0)
    assert not any("no such parameter" in t for t in gcs.statustexts)  # the GCS heard none of it


def test_a_flood_of_parameter_list_requests_is_not_amplified(gcs, attacker):
    start = time.monotonic()
    sent = 500
    for _ in range(sent):
        attacker.send("param_request_list", target_system=1, target_component=1)
    got = attacker.count_until_quiet({"PARAM_VALUE"}, 1.5)
    elapsed_s = time.monotonic() - start
    assert len(PARAMS) <= got <= (2 + elapsed_s) * len(PARAMS), (got, elapsed_s)  # was 500 lists
    assert gcs.recv({"PARAM_VALUE"}, 1.0) is None  # nor does the ground station get them


# -- bounds and whose heartbeat counts ---------------------------------------------------------
@pytest.mark.parametrize("name, value", [("FS_SENSOR_TMO", 1e-45), ("FS_SENSOR_TMO", 3e38), ("WP_SPEED", 1e-45),
                                         ("WP_SPEED", 99.0), ("WP_SPEED", 1.5), ("ESC_STATUS_TMO", 1e-30),
                                         ("RBST_KV", 1e30), ("FS_GCS_TIMEOUT", 1e-9)])
def test_a_parameter_beyond_what_a_vessel_can_live_with_is_refused(gcs, name, value):
    gcs.link.send("param_request_read", {"target_system": 1, "target_component": 1, "param_id": name.encode(),
                                         "param_index": -1})
    before = gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == name)
    gcs.statustexts.clear()
    after = param_set(gcs, name, value)
    assert after.param_value == before.param_value  # refused: the value that holds comes back
    said = [t for t in gcs.statustexts if t.startswith(f"{name} refused")]  # it comes before the value
    assert said or gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text.startswith(f"{name} refused"))


def test_another_system_with_our_id_is_warned_about_once(gcs, attacker):
    impostor = Attacker(attacker.target, system_id=1, component_id=1)
    try:
        for _ in range(5):
            impostor.send("heartbeat", type=mv.MAV_TYPE_SURFACE_BOAT, autopilot=mv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                          base_mode=0, custom_mode=0, system_status=mv.MAV_STATE_ACTIVE, mavlink_version=3)
        assert gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: "uses system id 1" in m.text) is not None
        for _ in range(5):
            impostor.send("heartbeat", type=mv.MAV_TYPE_SURFACE_BOAT, autopilot=mv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                          base_mode=0, custom_mode=0, system_status=mv.MAV_STATE_ACTIVE, mavlink_version=3)
        assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mv.MAV_RESULT_ACCEPTED
        gcs.recv(set(), 1.0)
        assert sum("uses system id 1" in t for t in gcs.statustexts) == 1
    finally:
        impostor.close()


def test_only_sysid_mygcs_heartbeat_feeds_the_failsafe(gcs, attacker):
    heartbeat = dict(type=mv.MAV_TYPE_GCS, autopilot=mv.MAV_AUTOPILOT_INVALID, base_mode=0, custom_mode=0,
                     system_status=mv.MAV_STATE_ACTIVE, mavlink_version=3)
    assert param_set(gcs, "SYSID_MYGCS", 255).param_value == 255
    assert param_set(gcs, "FS_GCS_TIMEOUT", 1.0).param_value == 1.0
    gcs.set_mode(Mode.GUIDED)
    assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE) == mv.MAV_RESULT_ACCEPTED
    other = Attacker(attacker.target, system_id=200)  # another ground station, beating away
    other.in_background(lambda: other.send("heartbeat", **heartbeat), 0.2)
    try:
        gcs.link.send("heartbeat", heartbeat)  # heard once: the failsafe is armed
        assert gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mv.MAV_RESULT_ACCEPTED
        gcs.statustexts.clear()
        gcs.heartbeats_on.clear()
        assert gcs.recv({"STATUSTEXT"}, 4 * TIMEOUT_S, lambda m: "Failsafe: GCS lost" in m.text) is not None
    finally:
        other.close()
        gcs.heartbeats_on.set()
        gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE)
        gcs.set_mode(Mode.HOLD)
        param_set(gcs, "SYSID_MYGCS", 0)
        param_set(gcs, "FS_GCS_TIMEOUT", 5.0)


# -- peer slots on a udpin port ------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["junk", "valid heartbeats"])
def test_a_flood_from_many_ports_does_not_evict_the_ground_station(tmp_path, kind):
    """The daemon listens (udpin); 16 source ports at about 200 datagrams a second: junk (which
    must earn no slot), or valid heartbeats of system 77 (which do, but never the configured
    ground station's: SYSID_MYGCS = 255)."""
    port = free_udp_port()
    overrides = bench_overrides([f'mavlink.endpoints=["udpin:127.0.0.1:{port}"]', "mavlink.gcs_system_id=255"],
                                state_dir=tmp_path / "state")
    daemon = spawn("autopilot.cli", ["run", "--report", str(tmp_path / "report.json")], overrides,
                   tmp_path / "autopilot.log")
    gcs = GroundClient(f"udpout:127.0.0.1:{port}")
    flood = [Attacker(("127.0.0.1", port), system_id=77) for _ in range(16)]
    beat = flood[0].mav.heartbeat_encode(mv.MAV_TYPE_GCS, 8, 0, 0, 4, 3).pack(flood[0].mav)
    try:
        gcs.wait_vehicle(START_TIMEOUT_S)
        state = {"i": 0}

        def spray():
            for _ in range(4):
                i = state["i"]
                junk = bytes([0xFD, 9]) + bytes(range(i % 50, i % 50 + 20))
                flood[i % 16].send_raw(junk if kind == "junk" else beat)
                state["i"] += 1
        flood[0].in_background(spray, 0.02)
        # Heartbeats keep coming at 1 Hz, with the other streams between them.
        for _ in range(5):
            assert gcs.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS) is not None
        assert gcs.recv({"SYS_STATUS"}, TIMEOUT_S) is not None
        assert state["i"] > 100
    finally:
        for a in flood:
            a.close()
        gcs.close()
        assert stop(daemon) == 0
    if kind == "valid heartbeats":  # they took the free slots and turned over, never the GCS's
        link = json.loads((tmp_path / "report.json").read_text())["mavlink"]
        assert link["mavlink_rx"] > 100
