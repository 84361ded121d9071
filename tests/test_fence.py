"""The geofence: its geometry against matplotlib's point-in-polygon, the checks a fence upload
makes, the protocol with MISSION_TYPE_FENCE beside the mission, the commander's breach and its
recovery, the store, and the real daemon in-process leaving a fence and coming home."""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import random
import tempfile

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from autopilot import vehicle as v
from autopilot.config import load_config
from autopilot.mavlink import telemetry
from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.mission_protocol import MissionServer, fence_plan
from autopilot.mavlink.params import BY_NAME, from_float, to_float
from autopilot.mission import fence as f
from autopilot.mission import items as mi
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import Limits, MissionItem
from autopilot.mission.store import fence_store
from autopilot.modes import Mode, VehicleHealth
from autopilot.runtime import counters
from autopilot.runtime.commander import Commander, prearm_failures
from simulator.inprocess import InProcessVessel

FRAME = LocalFrame(63.4389, 10.3990)
LIMITS = Limits(max_items=200)
GCS = (255, 190)
GOOD = VehicleHealth(sensors_fresh=True, escs_alive=True, position_ok=True, heading_ok=True, estimate_ok=True,
                     mission_items=3, home_set=True)


def at(seq, command, x_n_m, y_e_m, p1=0.0, frame=FRAME) -> MissionItem:
    lat, lon = frame.to_global(x_n_m, y_e_m)
    return MissionItem(seq=seq, frame=mi.FRAME_GLOBAL_INT, command=command, param1=p1, x=round(lat * 1e7),
                       y=round(lon * 1e7), mission_type=mi.FENCE)


def polygon(first_seq, vertices, command=f.POLYGON_INCLUSION, frame=FRAME) -> list[MissionItem]:
    return [at(first_seq + i, command, x, y, len(vertices), frame) for i, (x, y) in enumerate(vertices)]


def square(cx, cy, half_m):
    return [(cx - half_m, cy - half_m), (cx + half_m, cy - half_m), (cx + half_m, cy + half_m),
            (cx - half_m, cy + half_m)]


# -- geometry ------------------------------------------------------------------------------------
def star_polygon(rng: random.Random, n: int) -> list[tuple[float, float]]:
    """A simple polygon (concave more often than not): vertices at sorted angles, random radii."""
    angles = sorted(rng.uniform(0, 2 * math.pi) for _ in range(n))
    return [(r * math.cos(a), r * math.sin(a)) for a, r in ((a, rng.uniform(2.0, 20.0)) for a in angles)]


def test_inside_is_what_matplotlib_says_for_random_simple_polygons():
    rng = random.Random(3)
    checked = 0
    for _ in range(200):
        vertices = star_polygon(rng, rng.randint(3, 12))
        zone = f.Polygon(tuple(vertices), True, 1)
        reference = MplPath(vertices + [vertices[0]], closed=True)
        for _ in range(50):
            p = (rng.uniform(-25, 25), rng.uniform(-25, 25))
            d = zone.signed_distance_m(*p)
            if abs(d) < 1e-6:
                continue  # on the line: either answer is right
            assert (d > 0) == reference.contains_point(p), (vertices, p)
            checked += 1
    assert checked > 9000


def test_the_distance_is_to_the_nearest_edge_inside_and_out():
    rng = random.Random(4)
    for _ in range(30):
        vertices = star_polygon(rng, rng.randint(3, 8))
        zone = f.Polygon(tuple(vertices), True, 1)
        # The boundary, densely: the nearest of 2000 points an edge is within 1/2000 of an edge's length.
        t = np.linspace(0.0, 1.0, 2001)[:, None]
        ring = np.array(vertices + [vertices[0]])
        dense = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(ring)])
        for _ in range(20):
            p = np.array([rng.uniform(-25, 25), rng.uniform(-25, 25)])
            want = np.min(np.hypot(*(dense - p).T))
            assert abs(zone.signed_distance_m(*p)) == pytest.approx(want, abs=0.03)
    box = f.Polygon(tuple(square(0, 0, 5)), True, 1)
    assert box.signed_distance_m(1.0, 2.0) == pytest.approx(3.0)
    assert box.signed_distance_m(8.0, 9.0) == pytest.approx(-5.0)  # to the corner (5, 5)
    ring_ = f.Circle((1.0, 1.0), 4.0, False, 1)
    assert ring_.signed_distance_m(1.0, 4.0) == pytest.approx(1.0)


def test_breach_names_the_zone_and_the_margin_asks_for_room_inside():
    zones = (f.Polygon(tuple(square(0, 0, 10)), True, 1), f.Circle((5.0, 5.0), 2.0, False, 1))
    assert f.breach(0.0, 0.0, zones, None, 0.0) is None
    assert f.breach(11.0, 0.0, zones, None, 0.0) == "outside inclusion polygon 1"
    assert f.breach(5.5, 5.0, zones, None, 0.0) == "inside exclusion circle 1"
    assert f.breach(9.0, 0.0, zones, None, 0.0) is None and f.breach(9.0, 0.0, zones, None, 0.0, margin_m=2.0) is not None
    assert f.breach(5.0, 7.5, zones, None, 0.0) is None and f.breach(5.0, 7.5, zones, None, 0.0, margin_m=1.0) is not None
    # FENCE_RADIUS about home, and only once there is a home.
    assert f.breach(0.0, 6.0, (), (0.0, 0.0), 5.0) == "beyond FENCE_RADIUS 5 m"
    assert f.breach(0.0, 6.0, (), None, 5.0) is None


def test_zones_are_made_in_the_local_frame_from_lat_lon_items():
    items = polygon(0, square(10, 0, 3)) + [at(4, f.CIRCLE_EXCLUSION, 10.0, 1.0, 0.5),
                                            at(5, f.RETURN_POINT, 10.0, 0.0)]
    zones = f.zones(items, FRAME.item_position)
    assert [z.describe() for z in zones] == ["inclusion polygon 1", "exclusion circle 1"]
    assert np.allclose(zones[0].vertices_ne_m, square(10, 0, 3), atol=0.01)  # 1e-7 degree is 1.1 cm
    assert zones[1].centre_ne_m == pytest.approx((10.0, 1.0), abs=0.01) and zones[1].radius_m == 0.5


# -- the checks a fence upload makes -------------------------------------------------------------
@pytest.mark.parametrize("item, result", [
    (at(0, f.CIRCLE_INCLUSION, 0, 0, 10.0), mi.ACCEPTED),
    (at(0, f.RETURN_POINT, 0, 0), mi.ACCEPTED),
    (at(0, mi.NAV_WAYPOINT, 0, 0), mi.UNSUPPORTED),
    (dataclasses.replace(at(0, f.CIRCLE_INCLUSION, 0, 0, 10.0), frame=mi.FRAME_MISSION), mi.UNSUPPORTED_FRAME),
    (at(0, f.CIRCLE_INCLUSION, 0, 0, 0.0), mi.INVALID_PARAM1),
    (at(0, f.CIRCLE_EXCLUSION, 0, 0, math.nan), mi.INVALID_PARAM1),
    (at(0, f.CIRCLE_EXCLUSION, 0, 0, 1e9), mi.INVALID_PARAM1),
    (at(0, f.POLYGON_INCLUSION, 0, 0, 2.0), mi.INVALID_PARAM1),
    (at(0, f.POLYGON_INCLUSION, 0, 0, 3.5), mi.INVALID_PARAM1),
    (at(0, f.POLYGON_EXCLUSION, 0, 0, 101.0), mi.INVALID_PARAM1),
    (at(0, f.CIRCLE_INCLUSION, 20_000.0, 0, 10.0), mi.INVALID_PARAM5_X),  # beyond mission.max_range_m
    (dataclasses.replace(at(0, f.CIRCLE_INCLUSION, 0, 0, 10.0), x=int(91e7)), mi.INVALID_PARAM5_X),
])
def test_each_fence_item_is_checked(item, result):
    assert f.check_item(item, LIMITS, FRAME.distance_m) == result


def test_a_polygon_is_a_run_of_its_vertex_count():
    good = polygon(0, square(0, 0, 5)) + [at(4, f.CIRCLE_INCLUSION, 0, 0, 50.0)] + polygon(5, square(0, 0, 1),
                                                                                          f.POLYGON_EXCLUSION)
    assert f.check_fence(good) == (mi.ACCEPTED, None)
    short = polygon(0, square(0, 0, 5))[:3]  # says 4, has 3
    assert f.check_fence(short) == (mi.INVALID_PARAM1, 0)
    mixed = polygon(0, square(0, 0, 5))
    mixed[2] = dataclasses.replace(mixed[2], command=f.POLYGON_EXCLUSION)
    assert f.check_fence(mixed) == (mi.INVALID_PARAM1, 2)
    assert f.check_whole_fence(good, LIMITS, FRAME.distance_m) is None
    assert f.check_whole_fence([dataclasses.replace(good[0], mission_type=mi.MISSION)], LIMITS)[0] == mi.INVALID


# -- the protocol ----------------------------------------------------------------------------------
class Vehicle:
    def __init__(self, mission=(), fence=()):
        self.saved = {"mission": [], "fence": []}
        self.changed = []
        self.server = MissionServer(list(mission), LIMITS, save=self.saved["mission"].append,
                                    distance_m=FRAME.distance_m,
                                    fence=fence_plan(list(fence), LIMITS, save=self.saved["fence"].append,
                                                     distance_m=FRAME.distance_m, on_change=self.changed.append))

    def send(self, msg, source=GCS):
        return self.server.handle(msg.get_type(), msg, source, 0.0)

    def upload(self, items, mission_type=mi.FENCE, source=GCS):
        outs = self.send(mv.MAVLink_mission_count_message(1, 1, len(items), mission_type), source)
        while outs and outs[-1].name == "mission_request_int":
            assert outs[-1].fields["mission_type"] == mission_type
            it = items[outs[-1].fields["seq"]]
            outs = self.send(mv.MAVLink_mission_item_int_message(
                1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3,
                it.param4, it.x, it.y, it.z, it.mission_type), source)
        assert outs[-1].name == "mission_ack" and outs[-1].fields["mission_type"] == mission_type, outs
        return outs[-1].fields["type"]

    def download(self, mission_type=mi.FENCE):
        count = self.send(mv.MAVLink_mission_request_list_message(1, 1, mission_type))[-1].fields["count"]
        return [MissionItem(**{k: o.fields[k] for k in ("seq", "frame", "command", "param1", "param2", "param3",
                                                        "param4", "x", "y", "z", "current", "autocontinue",
                                                        "mission_type")})
                for o in (self.send(mv.MAVLink_mission_request_int_message(1, 1, s, mission_type))[-1]
                          for s in range(count))]


def waypoints(n):
    return [MissionItem(seq=i, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=i * 10_000) for i in range(n)]


def test_a_fence_upload_is_stored_downloaded_and_leaves_the_mission_alone():
    vh = Vehicle(mission=waypoints(3))
    fence_items = polygon(0, square(10, 0, 3)) + [at(4, f.CIRCLE_EXCLUSION, 10.0, 1.0, 0.5)]
    assert vh.upload(fence_items) == mi.ACCEPTED
    assert vh.saved["fence"] == [fence_items] and vh.changed == [fence_items] and vh.saved["mission"] == []
    assert vh.download() == fence_items and vh.download(mi.MISSION) == waypoints(3)
    # A mission upload leaves the fence alone.
    assert vh.upload(waypoints(2), mi.MISSION) == mi.ACCEPTED and vh.download() == fence_items
    # Clearing the fence clears only it; ALL clears both.
    assert vh.send(mv.MAVLink_mission_clear_all_message(1, 1, mi.FENCE))[-1].fields["type"] == mi.ACCEPTED
    assert vh.download() == [] and vh.download(mi.MISSION) == waypoints(2) and vh.changed[-1] == []
    assert vh.upload(fence_items) == mi.ACCEPTED
    ack = vh.send(mv.MAVLink_mission_clear_all_message(1, 1, mi.ALL))[-1]
    assert ack.fields == {"type": mi.ACCEPTED, "mission_type": mi.ALL}
    assert vh.download() == [] and vh.download(mi.MISSION) == []


def test_a_bad_fence_is_refused_with_its_result_and_the_old_one_kept():
    old = [at(0, f.CIRCLE_INCLUSION, 10.0, 0.0, 30.0)]
    vh = Vehicle(fence=old)
    assert vh.upload(polygon(0, square(10, 0, 3))[:3]) == mi.INVALID_PARAM1  # a 4-gon of 3 vertices
    assert vh.upload([dataclasses.replace(old[0], param1=-1.0)]) == mi.INVALID_PARAM1
    assert vh.upload([dataclasses.replace(old[0], mission_type=mi.MISSION)]) == mi.INVALID
    assert vh.upload([at(0, mi.NAV_WAYPOINT, 0, 0)]) == mi.UNSUPPORTED
    assert vh.download() == old and vh.saved["fence"] == []
    # Rally points stay unsupported, and say so.
    assert vh.upload([at(0, f.RETURN_POINT, 0, 0)], mi.RALLY) == mi.UNSUPPORTED


def test_a_second_ground_station_is_denied_during_a_fence_upload():
    vh = Vehicle()
    vh.send(mv.MAVLink_mission_count_message(1, 1, 4, mi.FENCE))
    other = vh.send(mv.MAVLink_mission_count_message(1, 1, 2, mi.MISSION), source=(254, 1))[-1]
    assert other.fields == {"type": mi.DENIED, "mission_type": mi.MISSION}


def test_the_fence_store_round_trips_and_sets_a_bad_file_aside():
    folder = tempfile.mkdtemp(prefix="fence-")
    store = fence_store(folder)
    items = polygon(0, square(10, 0, 3))
    store.save(items)
    assert store.load_checked(LIMITS, FRAME.distance_m) == (items, None)
    payload = json.loads(store.path.read_text())
    payload["items"][1]["param1"] = 2.0  # a vertex count no upload takes
    store.path.write_text(json.dumps(payload))
    loaded, problem = store.load_checked(LIMITS, FRAME.distance_m)
    assert loaded == [] and problem.startswith("Stored fence refused: INVALID_PARAM1")
    assert store.path.with_name("fence.json.rejected").exists() and not store.path.exists()


# -- the commander ---------------------------------------------------------------------------------
BOX = (f.Polygon(tuple(square(0, 0, 10)), True, 1),)  # 20 m square about the origin


def commander(*overrides: str, zones=BOX) -> Commander:
    k = Commander(load_config(overrides=["fence.enable=true", *overrides]))
    k.fence.zones = zones
    return k


def texts(k: Commander) -> list[str]:
    return [e.text for e in k.events() if e.status]


@pytest.mark.parametrize("action, start, mode", [("rtl", Mode.AUTO, Mode.RTL), ("hold", Mode.GUIDED, Mode.HOLD),
                                                  ("report", Mode.AUTO, Mode.AUTO)])
def test_a_breach_armed_acts_once_then_clears_with_the_margin(action, start, mode):
    k = commander(f"fence.action={action}")
    k.request_mode(0.0, start, GOOD)
    k.request_arm(0.0, True, GOOD)
    texts(k)
    k.check_fence(1.0, 9.0, 0.0, (0.0, 0.0), GOOD)
    assert k.mode == start and texts(k) == []
    k.check_fence(2.0, 10.5, 0.0, (0.0, 0.0), GOOD)
    said = texts(k)
    assert k.mode == mode and said == ["Fence breached: outside inclusion polygon 1"] + (
        [] if action == "report" else [f"Mode {mode.name} (fence breached)"])
    assert all(len(text) <= 50 for text in said)  # STATUSTEXT's length
    assert [x["reason"] for x in k.faults] == ["fence breached"] and k.fence.breaches == 1
    # The operator steers back in: no second action while still outside or within the margin.
    k.request_mode(3.0, start, GOOD)
    for t, x in ((4.0, 11.0), (5.0, 9.0)):
        k.check_fence(t, x, 0.0, (0.0, 0.0), GOOD)
        assert k.mode == start
    texts(k)
    k.check_fence(6.0, 7.9, 0.0, (0.0, 0.0), GOOD)  # 2.1 m inside: back
    assert texts(k) == ["Fence: back inside"] and not k.fence.breached
    k.check_fence(7.0, 10.2, 0.0, (0.0, 0.0), GOOD)  # and a new breach acts again
    assert k.mode == mode and k.fence.breaches == 2


def test_rtl_without_a_home_holds():
    k = commander("fence.radius_m=5", zones=())
    k.request_mode(0.0, Mode.AUTO, GOOD)
    k.request_arm(0.0, True, GOOD)
    k.check_fence(1.0, 0.0, 6.0, None, GOOD)  # no home: no FENCE_RADIUS circle either
    assert k.mode == Mode.AUTO
    k.fence.zones = (f.Circle((0.0, 0.0), 5.0, True, 1),)
    k.check_fence(2.0, 0.0, 6.0, None, GOOD)
    assert k.mode == Mode.HOLD


def test_disarmed_a_breach_is_a_warning_and_refuses_arming():
    k = commander()
    k.check_fence(1.0, 12.0, 0.0, (0.0, 0.0), GOOD)
    assert texts(k) == ["Fence: outside inclusion polygon 1"] and k.faults == []
    health = dataclasses.replace(GOOD, fence=k.fence.prearm())
    assert prearm_failures(health, Mode.HOLD) == ["fence: outside inclusion polygon 1"]
    assert not k.request_arm(2.0, True, health)
    empty = commander(zones=())
    assert empty.fence.prearm() == "fence enabled but none defined"
    assert commander("fence.enable=false").fence.prearm() == ""


def test_the_fence_parameters_travel_as_ardupilot_numbers_and_apply_live():
    enable, action = BY_NAME["FENCE_ENABLE"], BY_NAME["FENCE_ACTION"]
    assert enable.param_type == mv.MAV_PARAM_TYPE_INT32 and to_float(enable, True) == 1.0
    assert from_float(enable, 1.0) is True and from_float(enable, 0.0) is False
    with pytest.raises(ValueError, match="not 0 or 1"):
        from_float(enable, 2.0)
    assert [from_float(action, x) for x in (0.0, 1.0, 2.0)] == ["report", "rtl", "hold"]  # Rover's FENCE_ACTION
    k = commander()
    k.check_fence(1.0, 12.0, 0.0, None, GOOD)
    k.update_params(load_config(overrides=["fence.action=hold", "fence.radius_m=30", "fence.margin_m=1"]))
    used = k.params_in_use()
    assert (used["fence.enable"], used["fence.action"], used["fence.radius_m"], used["fence.margin_m"]) == (
        False, "hold", 30.0, 1.0)
    assert not k.fence.breached  # turned off: nothing is breached


# -- the real daemon, in-process --------------------------------------------------------------------
def test_the_daemon_leaving_its_fence_in_guided_goes_home_and_says_when_it_is_back():
    # Brisk legs (0.4 m/s, 0.5 rad/s turns) keep the simulated minute short.
    cfg = load_config(overrides=[f"storage.state_dir={tempfile.mkdtemp(prefix='fence-')}", "fence.enable=true",
                                 "mission.cruise_speed_mps=0.4", "mission.turn_rate_radps=0.5"])
    vs = InProcessVessel(cfg, guidance="hold")
    try:
        vs.run(1.0)
        vs.ground.send(v.Arm(True))
        vs.run(0.1)
        assert not vs.daemon.armed and "PreArm: fence enabled but none defined" in vs.ground.texts()
        home = cfg.simulator.initial_pose[:2]
        assert vs.ground.upload_fence(polygon(0, square(*home, 3.0), frame=vs.daemon.frame)) is None
        vs.run(0.1)
        assert vs.daemon.fence_store.load() == vs.daemon.fence_items and len(vs.daemon.fence_items) == 4
        vs.ground.send(v.Arm(True))
        vs.ground.send(v.SetMode(Mode.GUIDED))
        vs.run(0.1)
        vs.ground.send(v.GuidedTarget(home[0], home[1] + 6.0))
        assert vs.daemon.armed
        modes = []
        vs.run(45.0, each=lambda s: modes.append(s.daemon.commander.mode))
        texts_ = vs.ground.texts()
        assert "Fence breached: outside inclusion polygon 1" in texts_ and "Mode RTL (fence breached)" in texts_, texts_
        assert Mode.RTL in modes and "Fence: back inside" in texts_
        assert [x["reason"] for x in vs.daemon.faults] == ["fence breached"]
        assert vs.distance_from(home) < 1.0  # RTL brought it home
        vs.daemon.publish_snapshot(vs.clock.now_s())  # what the ground link would send now
        snapshot = vs.daemon.snapshots.get()[0]
        status = telemetry.fence_status(snapshot)
        assert status["breach_count"] == 1 and status["breach_status"] == 0
        assert status["breach_time"] > 0 and status["breach_type"] == mv.FENCE_BREACH_NONE
        sys_status = telemetry.sys_status(snapshot, 0)
        assert sys_status["onboard_control_sensors_enabled"] & mv.MAV_SYS_STATUS_GEOFENCE
        assert sys_status["onboard_control_sensors_health"] & mv.MAV_SYS_STATUS_GEOFENCE
        assert counters.counters(vs.daemon, vs.clock.now_s())["fence_breaches"] == 1
    finally:
        vs.close()
