"""Real ground stations' fence tools against the daemon as a process.

MAVSDK's Geofence plugin, with the simulator: with the fence enabled and none defined the vessel
will not arm; a fence it is outside keeps it from arming and FENCE_STATUS says breached; MAVSDK
downloads what it uploaded; a fence around it lets it arm; a clear takes the fence away. A
pymavlink ground station beside it reads the texts and FENCE_STATUS.

MAVProxy's fence module: `fence load` of a classic ArduPilot fence file (return point, vertices,
closing point) goes up as MISSION_TYPE_FENCE (the daemon says MISSION_FENCE in its capabilities),
`fence enable` is MAV_CMD_DO_FENCE_ENABLE, and `fence list` reads it back."""
from __future__ import annotations

import asyncio

import pytest

from autopilot.config import Config
from autopilot.mavlink.link import mavlink as mv
from autopilot.mission import fence
from autopilot.mission import items as mi
from autopilot.mission.geo import LocalFrame
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel
from testing.mavproxy import Mavproxy
from testing.mavsdk_support import armable_becomes

pytest.importorskip("mavsdk.asyncio", reason="MAVSDK-Python is a test dependency (pyproject [test])")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.geofence import GeofenceAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point, Polygon

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
M = Config().mavlink
FRAME = LocalFrame(M.origin_lat_deg, M.origin_lon_deg)
START = Config().simulator.initial_pose[:2]  # where the simulated vessel starts (local, m)


def square(cx: float, cy: float, half_m: float, fence_type) -> Polygon:
    corners = [(cx - half_m, cy - half_m), (cx + half_m, cy - half_m), (cx + half_m, cy + half_m),
               (cx - half_m, cy + half_m)]
    return Polygon(points=[Point(*FRAME.to_global(x, y)) for x, y in corners], fence_type=fence_type)


@pytest.fixture
def vessel():
    """Vessel(...) for the test, closed at its end whatever failed: no process outlives a test."""
    made: list[Vessel] = []
    yield lambda *args, **kwargs: made.append(Vessel(*args, **kwargs)) or made[-1]
    for rig in made:
        rig.close()


def test_a_fence_from_mavsdk_keeps_the_vessel_from_arming_outside_it_and_lets_it_inside(tmp_path, vessel):
    rig = vessel(tmp_path, ports=2, extra=["fence.enable=true"])
    watcher = rig.client(1)

    def said(text: str) -> bool:
        return text in watcher.statustexts or watcher.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text == text)

    def fence_status(breached: int):
        return watcher.recv({"FENCE_STATUS"}, TIMEOUT_S, lambda m: m.breach_status == breached)

    async def scenario() -> None:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{rig.ports[0]}")
        system = await sdk.first_autopilot(START_TIMEOUT_S)
        assert system is not None, rig.logs()
        telemetry, action, geofence = TelemetryAsync(system), ActionAsync(system), GeofenceAsync(system)
        assert watcher.recv({"LOCAL_POSITION_NED"}, 60.0) is not None, rig.logs()  # sensors fresh
        assert said("PreArm: fence enabled but none defined"), watcher.statustexts
        assert not (await telemetry.health()).is_armable

        # A fence the vessel is outside of: 30 m south of where it floats.
        away = GeofenceData(polygons=[square(START[0] - 30.0, START[1], 10.0, FenceType.INCLUSION)], circles=[])
        await geofence.upload_geofence(away)
        assert said("Fence: outside inclusion polygon 1"), watcher.statustexts
        status = fence_status(1)
        assert status is not None and status.breach_count == 1 and status.breach_type == mv.FENCE_BREACH_BOUNDARY
        sys_status = watcher.recv({"SYS_STATUS"}, TIMEOUT_S)
        assert sys_status.onboard_control_sensors_enabled & mv.MAV_SYS_STATUS_GEOFENCE
        assert not sys_status.onboard_control_sensors_health & mv.MAV_SYS_STATUS_GEOFENCE
        with pytest.raises(ActionError):
            await action.arm()
        # The refusal's text goes to whoever asked: the pymavlink station asks too.
        assert watcher.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mv.MAV_RESULT_FAILED
        assert said("PreArm: fence: outside inclusion polygon 1"), "|".join(watcher.statustexts)
        back = await geofence.download_geofence()
        assert len(back.polygons) == 1 and back.polygons[0].fence_type == FenceType.INCLUSION
        for got, sent in zip(back.polygons[0].points, away.polygons[0].points, strict=True):
            assert got.latitude_deg == pytest.approx(sent.latitude_deg, abs=1e-7)
            assert got.longitude_deg == pytest.approx(sent.longitude_deg, abs=1e-7)

        # One around it, with a hole elsewhere: back inside, armable, and it arms.
        around = GeofenceData(polygons=[square(*START, 20.0, FenceType.INCLUSION)],
                              circles=[Circle(Point(*FRAME.to_global(START[0] + 15.0, START[1])), 3.0,
                                              FenceType.EXCLUSION)])
        await geofence.upload_geofence(around)
        assert said("Fence: back inside"), watcher.statustexts
        assert fence_status(0) is not None
        assert await armable_becomes(telemetry, True, TIMEOUT_S), watcher.statustexts
        await action.arm()
        await action.disarm()
        back = await geofence.download_geofence()
        assert len(back.polygons) == 1 and len(back.circles) == 1 and back.circles[0].radius == pytest.approx(3.0)

        await geofence.clear_geofence()
        assert await armable_becomes(telemetry, False, TIMEOUT_S)
        assert watcher.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mv.MAV_RESULT_FAILED
        assert watcher.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text == "PreArm: fence enabled but none defined")

    try:
        asyncio.run(scenario())
        report = rig.stop_daemon()
        assert report["fence_breaches"] == 1 and not report["faults"]  # disarmed: a warning, no fault
    finally:
        watcher.close()


def test_mavproxy_loads_a_classic_fence_file_enables_it_and_lists_it(tmp_path, vessel):
    rig = vessel(tmp_path, ports=2, simulator=False)  # the fence needs no sensors to be kept
    watcher = rig.client(1)
    corners = [(START[0] - 20.0, START[1] - 20.0), (START[0] + 20.0, START[1] - 20.0),
               (START[0] + 20.0, START[1] + 20.0), (START[0] - 20.0, START[1] + 20.0)]
    points = [FRAME.to_global(*START), *(FRAME.to_global(*c) for c in corners), FRAME.to_global(*corners[0])]
    plan = tmp_path / "fence.txt"
    plan.write_text("".join(f"{lat:.7f} {lon:.7f}\n" for lat, lon in points))
    mavproxy = Mavproxy(rig.ports[0], tmp_path)
    try:
        mavproxy.expect("Detected vehicle")
        mavproxy.send(f"fence load {plan}")
        mavproxy.expect("Sent all 5 fence items")
        stored = watcher.download(mission_type=mi.FENCE)
        assert [i.command for i in stored] == [fence.RETURN_POINT] + [fence.POLYGON_INCLUSION] * 4
        assert all(i.param1 == 4 for i in stored[1:])
        for item, (lat, lon) in zip(stored, points[:5], strict=True):  # MAVProxy truncates to 1e-7 degree
            assert abs(item.x - lat * 1e7) < 1 and abs(item.y - lon * 1e7) < 1
        mavproxy.send("fence enable")
        value = watcher.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == "FENCE_ENABLE")
        assert value is not None and value.param_value == 1.0
        mavproxy.send("fence list")
        mavproxy.expect("Requesting 5 fence items")
        mavproxy.expect("Saved 5 fence items")  # (MAVProxy's words for a finished download)
        mavproxy.expect("fence enabled")  # from SYS_STATUS's geofence bits
        assert rig.stop_daemon()["params_in_use"]["fence.enable"] is True
    finally:
        mavproxy.close()
        watcher.close()
