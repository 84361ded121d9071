"""The mission items' checks, QGC WPL plans, the atomic store and the vehicle's side of the mission
protocol, driven message by message with pymavlink's own message classes (no sockets: the
protocol is pure; tests/test_mavlink_link.py runs it over UDP against the daemon)."""
from __future__ import annotations

import json
import math

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.mission_protocol import MissionServer
from autopilot.mission import items as mi
from autopilot.mission import wpl
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import Limits, MissionItem
from autopilot.mission.store import MissionStore

FRAME = LocalFrame(63.4389, 10.3990)
GCS, OTHER = (255, 190), (254, 190)


def local(seq, x, y, command=mi.NAV_WAYPOINT, **kw) -> MissionItem:
    return MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x * 1e4), y=round(y * 1e4), **kw)


def glob(seq, lat, lon, command=mi.NAV_WAYPOINT, **kw) -> MissionItem:
    return MissionItem(seq=seq, frame=mi.FRAME_GLOBAL_RELATIVE_ALT_INT, command=command, x=round(lat * 1e7),
                       y=round(lon * 1e7), **kw)


def mission(n: int = 4) -> list[MissionItem]:
    return [local(0, 0, 0)] + [local(i, i, 0.5 * i, param2=0.5) for i in range(1, n)]


# -- item checks -------------------------------------------------------------------------------
def check(item):
    return mi.check_item(item, Limits(), FRAME.distance_m)


@pytest.mark.parametrize("item, result", [
    (local(1, 3, 4), mi.ACCEPTED),
    (glob(1, 63.4390, 10.3991), mi.ACCEPTED),
    (MissionItem(seq=1, frame=mi.FRAME_MISSION, command=mi.DO_CHANGE_SPEED, param2=0.3), mi.ACCEPTED),
    (MissionItem(seq=1, frame=mi.FRAME_MISSION, command=mi.NAV_RETURN_TO_LAUNCH), mi.ACCEPTED),
    (MissionItem(seq=1, frame=mi.FRAME_LOCAL_NED, command=22), mi.UNSUPPORTED),  # NAV_TAKEOFF
    (MissionItem(seq=1, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, param1=math.nan), mi.ACCEPTED),
    (local(1, 1, 1, param1=-1.0), mi.INVALID_PARAM1),
    (local(1, 1, 1, param2=math.inf), mi.INVALID_PARAM2),
    (MissionItem(seq=1, frame=mi.FRAME_MISSION, command=mi.NAV_WAYPOINT), mi.UNSUPPORTED_FRAME),
    (MissionItem(seq=1, frame=7, command=mi.NAV_WAYPOINT), mi.UNSUPPORTED_FRAME),  # LOCAL_ENU
    (glob(1, 91.0, 10.0), mi.INVALID_PARAM5_X),
    (glob(1, 63.0, 181.0), mi.INVALID_PARAM6_Y),
    (glob(1, 64.0, 10.0), mi.INVALID_PARAM5_X),  # 62 km from the origin
    (local(1, 1, 1, command=mi.NAV_LOITER_TURNS, param1=0.0, param3=2.0), mi.INVALID_PARAM1),
    (local(1, 1, 1, command=mi.NAV_LOITER_TURNS, param1=1.0, param3=0.0), mi.INVALID_PARAM3),
    (local(1, 1, 1, command=mi.NAV_LOITER_TIME, param1=math.nan), mi.INVALID_PARAM1),
    (MissionItem(seq=1, frame=2, command=mi.DO_CHANGE_SPEED, param2=5.0), mi.INVALID_PARAM2),
    (MissionItem(seq=1, frame=2, command=mi.DO_CHANGE_SPEED, param2=-1.0), mi.ACCEPTED),
    (MissionItem(seq=1, frame=2, command=mi.DO_JUMP, param1=0.5, param2=1), mi.INVALID_PARAM1),
    (MissionItem(seq=1, frame=2, command=mi.DO_JUMP, param1=1, param2=-2), mi.INVALID_PARAM2),
    (MissionItem(seq=1, frame=2, command=mi.CONDITION_DELAY, param1=-3), mi.INVALID_PARAM1),
    (MissionItem(seq=0, frame=mi.FRAME_GLOBAL_RELATIVE_ALT_INT, command=mi.NAV_WAYPOINT), mi.ACCEPTED),  # home 0,0
])
def test_item_checks(item, result):
    assert check(item) == result


def test_jump_targets_are_checked_once_all_items_are_in():
    items = mission(3) + [MissionItem(seq=3, frame=2, command=mi.DO_JUMP, param1=7, param2=1)]
    assert mi.check_mission(items) == (mi.INVALID_PARAM1, 3)
    items[3] = MissionItem(seq=3, frame=2, command=mi.DO_JUMP, param1=1, param2=1)
    assert mi.check_mission(items) == (mi.ACCEPTED, None)


def test_legacy_float_item_with_nan_position_is_refused():
    msg = mv.MAVLink_mission_item_message(1, 1, 1, mi.FRAME_GLOBAL, mi.NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                          math.nan, 10.0, 0.0, 0)
    assert MissionItem.from_float_message(msg) == mi.INVALID_PARAM5_X


# -- plain-text plans and the store --------------------------------------------------------
def test_wpl_round_trip_is_exact(tmp_path):
    items = [glob(0, 63.4389, 10.399, current=1), glob(1, 63.43901234, 10.39912345, param1=2.5, param2=0.7),
             MissionItem(seq=2, frame=2, command=mi.DO_CHANGE_SPEED, param1=1, param2=0.3, param3=-1),
             local(3, 1.2345, -6.789, command=mi.NAV_LOITER_TURNS, param1=1.5, param3=-2.0, param4=math.nan)]
    path = tmp_path / "plan.waypoints"
    wpl.write(path, items)
    again = wpl.read(path)
    assert [i.to_dict() for i in again[:3]] == [i.to_dict() for i in items[:3]]
    assert again[3].x == items[3].x and math.isnan(again[3].param4)


@pytest.mark.parametrize("text, where", [
    ("QGC WPL 100\n", ":1:"),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t63.4\t10.4\t0\n", ":2: expected 12 fields"),
    ("QGC WPL 110\n1\t1\t0\t16\t0\t0\t0\t0\t63.4\t10.4\t0\t1\n", ":2: item 1 out of sequence"),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\tnan\t10.4\t0\t1\n", ":2: position"),
    ("QGC WPL 110\n0\t1\t0\tsixteen\t0\t0\t0\t0\t63.4\t10.4\t0\t1\n", ":2:"),
])
def test_wpl_errors_name_the_line(text, where):
    with pytest.raises(wpl.PlanError, match=where):
        wpl.parse(text, "plan")


def test_store_is_atomic_and_survives_a_corrupt_file(tmp_path, caplog):
    store = MissionStore(tmp_path)
    store.save(mission(5))
    assert store.load() == mission(5)
    assert [p.name for p in tmp_path.iterdir()] == ["mission.json"]  # no temporary file left behind
    store.path.write_text("{ not json")
    assert store.load() == [] and "unreadable" in caplog.text
    assert store.path.read_text() == "{ not json"  # kept for a human to look at
    store.path.write_text(json.dumps({"format": 1, "items": [mission(2)[1].to_dict()]}))
    assert store.load() == []  # out of sequence


# -- the protocol, message by message ------------------------------------------------------
class Vehicle:
    def __init__(self, items=(), item_timeout_s=1.0, retries=3, fail_save=False):
        self.saved = []

        def save(new):
            if fail_save:
                raise OSError("disk full")
            self.saved.append(list(new))

        self.server = MissionServer(list(items), Limits(max_items=200), save=save, distance_m=FRAME.distance_m,
                                    item_timeout_s=item_timeout_s, retries=retries)
        self.t_s = 0.0

    def send(self, msg, source=GCS):
        return self.server.handle(msg.get_type(), msg, source, self.t_s)

    def upload(self, items, source=GCS, legacy=False):
        outs = self.send(count(len(items)), source)
        while outs and outs[-1].name == "mission_request_int":
            seq = outs[-1].fields["seq"]
            outs = self.send(as_message(items[seq], legacy), source)
        return outs


def count(n, mission_type=mi.MISSION):
    return mv.MAVLink_mission_count_message(1, 1, n, mission_type)


def as_message(item: MissionItem, legacy=False):
    if legacy:
        x, y = item.float_xy()
        return mv.MAVLink_mission_item_message(1, 1, item.seq, item.frame, item.command, item.current,
                                               item.autocontinue, item.param1, item.param2, item.param3, item.param4,
                                               x, y, item.z, item.mission_type)
    return mv.MAVLink_mission_item_int_message(1, 1, item.seq, item.frame, item.command, item.current,
                                               item.autocontinue, item.param1, item.param2, item.param3, item.param4,
                                               item.x, item.y, item.z, item.mission_type)


def ack_of(outs):
    assert outs and outs[-1].name == "mission_ack", outs
    return outs[-1].fields["type"]


def test_upload_accepted_and_stored():
    v = Vehicle()
    assert ack_of(v.upload(mission(10))) == mi.ACCEPTED
    assert v.server.items == mission(10) and v.saved == [mission(10)]


def test_legacy_mission_item_upload_is_accepted():
    v = Vehicle()
    items = [glob(0, 63.4389, 10.399)] + [glob(i, 63.4389 + 1e-5 * i, 10.399) for i in range(1, 4)]
    assert ack_of(v.upload(items, legacy=True)) == mi.ACCEPTED
    assert [i.x for i in v.server.items] == [i.x for i in items]


@pytest.mark.parametrize("bad, result", [
    (local(2, 1, 1, command=22), mi.UNSUPPORTED),
    (MissionItem(seq=2, frame=7, command=mi.NAV_WAYPOINT), mi.UNSUPPORTED_FRAME),
    (glob(2, 95.0, 10.0), mi.INVALID_PARAM5_X),
    (local(2, 1, 1, command=mi.NAV_LOITER_TURNS, param1=math.nan, param3=1.0), mi.INVALID_PARAM1),
])
def test_a_bad_item_ends_the_upload_and_the_old_mission_stays(bad, result):
    v = Vehicle(items=mission(3))
    new = mission(5)
    new[2] = bad
    assert ack_of(v.upload(new)) == result
    assert v.server.items == mission(3) and v.saved == [] and not v.server.busy


def test_nan_position_in_a_legacy_item_is_refused():
    v = Vehicle(items=mission(3))
    v.send(count(3))
    assert v.send(as_message(mission(3)[0]))[-1].fields["seq"] == 1
    msg = as_message(mission(3)[1], legacy=True)
    msg.x = math.nan
    assert ack_of(v.send(msg)) == mi.INVALID_PARAM5_X and v.server.items == mission(3)


def test_out_of_order_items_are_requested_again():
    v = Vehicle()
    items = mission(4)
    outs = v.send(count(4))
    outs = v.send(as_message(items[0]))
    assert outs[-1].fields["seq"] == 1
    outs = v.send(as_message(items[2]))  # item 1 lost: the vehicle asks for it again
    assert outs[-1].name == "mission_request_int" and outs[-1].fields["seq"] == 1
    outs = v.send(as_message(items[0]))  # a duplicate of an earlier one: the same
    assert outs[-1].fields["seq"] == 1
    for seq in (1, 2, 3):
        outs = v.send(as_message(items[seq]))
    assert ack_of(outs) == mi.ACCEPTED and v.server.items == items


def test_missing_items_are_requested_again_then_the_upload_is_cancelled():
    v = Vehicle(items=mission(2), item_timeout_s=1.0, retries=3)
    v.send(count(4))
    v.send(as_message(mission(4)[0]))
    requests = []
    for step in range(1, 10):
        v.t_s = step * 1.01
        requests += v.server.poll(v.t_s)
    assert [o.fields.get("seq") for o in requests[:3]] == [1, 1, 1]
    assert requests[3].name == "mission_ack" and requests[3].fields["type"] == mi.OPERATION_CANCELLED
    assert len(requests) == 4 and v.server.items == mission(2) and not v.server.busy


def test_a_second_uploader_is_denied_while_the_first_goes_on():
    v = Vehicle()
    items = mission(3)
    v.send(count(3))
    assert ack_of(v.send(count(5), OTHER)) == mi.DENIED
    assert v.send(as_message(items[0], False), OTHER) == []  # its items are not ours to take
    outs = v.send(as_message(items[0]))
    for seq in (1, 2):
        outs = v.send(as_message(items[seq]))
    assert ack_of(outs) == mi.ACCEPTED


def test_lost_final_ack_is_repeated_when_the_last_item_comes_again():
    v = Vehicle()
    items = mission(3)
    assert ack_of(v.upload(items)) == mi.ACCEPTED
    assert ack_of(v.send(as_message(items[2]))) == mi.ACCEPTED
    assert v.saved == [items]


def test_too_many_items_and_a_failing_disk():
    assert ack_of(Vehicle().send(count(201))) == mi.NO_SPACE
    v = Vehicle(items=mission(2), fail_save=True)
    assert ack_of(v.upload(mission(3))) == mi.ERROR and v.server.items == mission(2)


def test_count_zero_and_clear_all_empty_the_mission():
    v = Vehicle(items=mission(3))
    assert ack_of(v.send(count(0))) == mi.ACCEPTED and v.server.items == []
    v = Vehicle(items=mission(3))
    assert ack_of(v.send(mv.MAVLink_mission_clear_all_message(1, 1, mi.MISSION))) == mi.ACCEPTED
    assert v.server.items == [] and v.saved == [[]]


def test_fence_and_rally_are_answered_as_unsupported():
    v = Vehicle(items=mission(3))
    for kind in (mi.FENCE, mi.RALLY):
        outs = v.send(count(4, kind))
        assert ack_of(outs) == mi.UNSUPPORTED and outs[-1].fields["mission_type"] == kind
        outs = v.send(mv.MAVLink_mission_request_list_message(1, 1, kind))
        assert outs[-1].name == "mission_count" and outs[-1].fields == {"count": 0, "mission_type": kind}
        assert ack_of(v.send(mv.MAVLink_mission_clear_all_message(1, 1, kind))) == mi.ACCEPTED
    assert v.server.items == mission(3)


def test_download_int_and_legacy_and_a_bad_seq():
    v = Vehicle(items=mission(3))
    outs = v.send(mv.MAVLink_mission_request_list_message(1, 1, mi.MISSION))
    assert outs[-1].fields["count"] == 3
    item = v.send(mv.MAVLink_mission_request_int_message(1, 1, 2, mi.MISSION))[-1]
    assert item.name == "mission_item_int" and (item.fields["x"], item.fields["y"]) == (mission(3)[2].x, mission(3)[2].y)
    legacy = v.send(mv.MAVLink_mission_request_message(1, 1, 2, mi.MISSION))[-1]
    assert legacy.name == "mission_item" and legacy.fields["x"] == pytest.approx(2.0)
    assert ack_of(v.send(mv.MAVLink_mission_request_int_message(1, 1, 9, mi.MISSION))) == mi.INVALID_SEQUENCE


def test_every_parameter_is_documented_with_its_key():
    from pathlib import Path

    from autopilot.mavlink.params import PARAMS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "mavlink.md").read_text()
    for p in PARAMS:
        assert f"| {p.name} | {p.key}" in doc, p.name


def test_the_example_plan_is_a_valid_mission():
    from pathlib import Path

    items = wpl.read(Path(__file__).resolve().parents[1] / "configs" / "missions" / "square.waypoints")
    assert all(check(item) == mi.ACCEPTED for item in items) and mi.check_mission(items)[0] == mi.ACCEPTED
    assert items[-1].command == mi.NAV_RETURN_TO_LAUNCH
