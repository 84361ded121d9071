"""The ground link's telemetry against bad values: a real GroundLink thread sending on a UDP
socket on 127.0.0.1, a pymavlink ground station receiving, and snapshots holding what a broken
estimate or ESC could put there. One bad value must never cost a stream."""
from __future__ import annotations

import logging
import math
import time

import pytest

from autopilot.config import load_config
from autopilot.offline.gcs_client import GroundClient
from autopilot.mavlink.fields import INT16_MAX, INT32_MAX, UINT8_MAX, UINT16_MAX
from autopilot.mavlink.link import MavlinkLink, mavlink as mv
from autopilot.mavlink.mission_protocol import MissionServer
from autopilot.mavlink.params import ParamServer
from autopilot.mavlink.server import GroundLink
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import Limits
from autopilot.modes import Mode, VehicleHealth
from autopilot.runtime.clock import MonotonicClock
from autopilot.common.mailbox import Mailbox
from autopilot.vehicle import EscReading, Inbox, VehicleSnapshot
from testing.hil_support import free_udp_port

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
STREAMS = ("HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD",
           "ESC_TELEMETRY_1_TO_4", "MISSION_CURRENT")
NAN, INF = math.nan, math.inf


class Link:
    """A GroundLink as the daemon builds it, fed snapshots by the test instead of the loop."""

    def __init__(self, tmp_path):
        port = free_udp_port()
        self.cfg = load_config(overrides=[f'mavlink.endpoints=["udpout:127.0.0.1:{port}"]',
                                          f"storage.state_dir={tmp_path}"])
        m, mc = self.cfg.mavlink, self.cfg.mission
        frame = LocalFrame(m.origin_lat_deg, m.origin_lon_deg)
        mission = MissionServer([], Limits(mc.max_items, mc.max_range_m, mc.max_speed_mps), save=lambda items: None)
        params = ParamServer(self.cfg, {}, save=lambda values: None)
        self.snapshots = Mailbox()
        self.clock = MonotonicClock()
        self.ground = GroundLink(self.cfg, MavlinkLink(list(m.endpoints), m.system_id, m.component_id), frame,
                                 mission, params, self.snapshots, Inbox(), Inbox(), self.clock)
        self.gcs = GroundClient(f"udpin:127.0.0.1:{port}")
        self.ground.start()

    def put(self, **fields) -> None:
        now = self.clock.now_s()
        values = dict(t_s=now, boot_t_s=now - 5.0, armed=False, mode=Mode.HOLD, state="active",
                      health=VehicleHealth(sensors_fresh=True, escs_alive=True)) | fields
        self.snapshots.put(VehicleSnapshot(**values), now)

    def every_stream(self, times: int = 2) -> dict:
        """Each stream `times` over (the last of each); fails naming the first that does not come."""
        last = {}
        for name in STREAMS:
            for _ in range(times):
                last[name] = self.gcs.recv({name}, TIMEOUT_S)
                assert last[name] is not None, (name, dict(self.ground.failures.counts))
        return last

    def close(self) -> None:
        self.ground.stop()
        self.gcs.close()
        self.ground.link.close()


@pytest.fixture
def link(tmp_path):
    rig = Link(tmp_path)
    yield rig
    rig.close()


BAD_ESC = EscReading(rpm=0, voltage_v=NAN, current_a=INF, temperature_k=-INF, age_s=NAN)


@pytest.mark.parametrize("bad", [NAN, INF, -INF, 1e300], ids=["nan", "inf", "-inf", "huge"])
def test_non_finite_estimate_and_esc_values_go_out_as_unknown_and_no_stream_stops(link, bad):
    """Seen before the fix: a NaN estimate made GLOBAL_POSITION_INT raise "cannot convert float NaN
    to integer" in the stream loop, and every stream after it (attitude, VFR_HUD, ESC,
    MISSION_CURRENT) stopped; a NaN in an esc.Status did the same to ESC telemetry and MISSION_CURRENT."""
    link.put(eta=(bad, bad, bad), eta_dot=(bad, -bad, bad), home_xy=(bad, bad), n_cmd_rps=(bad, 1.0, 2.0, 3.0),
             escs=(BAD_ESC, BAD_ESC, None, BAD_ESC), loop_load=bad)
    last = link.every_stream()
    unknown_ints = bad != 1e300  # a huge finite value is clamped to the field instead
    pos = last["GLOBAL_POSITION_INT"]
    assert (pos.lat, pos.lon) == (INT32_MAX, INT32_MAX)  # also 1e300 m: no place on Earth
    if unknown_ints:
        assert (pos.hdg, pos.vx, pos.vy) == (UINT16_MAX, INT16_MAX, INT16_MAX)
    else:
        assert pos.vx == INT16_MAX and pos.vy == -INT16_MAX - 1
    local, att, hud = last["LOCAL_POSITION_NED"], last["ATTITUDE"], last["VFR_HUD"]
    assert all(math.isnan(v) for v in (local.x, local.y, local.vx, local.vy, att.yaw, att.yawspeed, hud.groundspeed))
    assert hud.throttle == (UINT16_MAX if unknown_ints else 100)
    assert hud.heading == INT16_MAX if unknown_ints else 0 <= hud.heading < 360
    esc = last["ESC_TELEMETRY_1_TO_4"]
    assert list(esc.voltage) == [UINT16_MAX] * 4 and list(esc.current) == [UINT16_MAX] * 4
    assert list(esc.temperature) == [UINT8_MAX] * 4 and list(esc.rpm) == [0, 0, UINT16_MAX, 0]
    assert last["SYS_STATUS"].load == (UINT16_MAX if unknown_ints else 1000)
    assert link.gcs.command(mv.MAV_CMD_REQUEST_MESSAGE, mv.MAVLINK_MSG_ID_HOME_POSITION) == mv.MAV_RESULT_ACCEPTED
    home = link.gcs.recv({"HOME_POSITION"}, TIMEOUT_S)
    assert home is not None and (home.latitude, home.longitude) == (INT32_MAX, INT32_MAX) and math.isnan(home.x)
    assert dict(link.ground.failures.counts) == {} and link.ground.link.counters.send_errors == 0


def test_a_builder_that_fails_costs_only_its_own_message_counted_and_logged_once(link, caplog):
    caplog.set_level(logging.ERROR, logger="autopilot.mavlink")
    link.put(eta=(10.0, 0.0, 1.57), eta_dot=(0.0, 0.0, 0.0), escs=(object(),))  # not an EscReading
    others = [name for name in STREAMS if name != "ESC_TELEMETRY_1_TO_4"]
    for name in others * 3:
        assert link.gcs.recv({name}, TIMEOUT_S) is not None, name
    counts = dict(link.ground.failures.counts)
    assert set(counts) == {"esc_telemetry_1_to_4"} and counts["esc_telemetry_1_to_4"] >= 2
    logged = [r for r in caplog.records if "esc_telemetry_1_to_4 failed" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None
    assert link.ground.counters()["mavlink_stream_errors"] == counts
    # The ESCs recover: the message is back, with no new failure.
    link.put(eta=(10.0, 0.0, 1.57), escs=(EscReading(600, 12.0, 1.5, 300.0, 0.0),))
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        esc = link.gcs.recv({"ESC_TELEMETRY_1_TO_4"}, TIMEOUT_S)
        if esc is not None and esc.rpm[0] == 600:
            break
        assert time.monotonic() < deadline, "ESC_TELEMETRY_1_TO_4 did not come back"
    assert list(esc.voltage) == [1200, 0, 0, 0] and esc.temperature[0] == 27
