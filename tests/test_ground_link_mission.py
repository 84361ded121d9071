"""A mission sailed against the simulator while a ground station repeats MISSION_SET_CURRENT to
the item already running, hundreds of times a second: the vessel must still get there (each
repeat used to restart the leg from rest, and the vessel stopped making progress)."""
from __future__ import annotations

import math
import threading

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil

TARGET = (10.0, 2.0)  # 2 m east of the simulator's start pose (10, 0), which faces east


def local(seq: int, x: float, y: float) -> MissionItem:
    return MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x * 1e4),
                       y=round(y * 1e4), param2=0.3)


def test_repeated_set_current_to_the_running_item_does_not_stop_the_vessel(tmp_path):
    rig = Vessel(tmp_path, extra=["mission.accel_mps2=0.05", "mission.done_action=loiter"])
    stop = threading.Event()
    try:
        with rig.client() as gcs:
            gcs.upload([local(0, 10.0, 0.0), local(1, *TARGET)])
            gcs.arm_when_ready(START_TIMEOUT_S)
            gcs.set_mode(Mode.AUTO)
            assert gcs.recv({"HEARTBEAT"}, 10.0, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == Mode.AUTO)

            def repeat():
                while not stop.wait(0.002):
                    gcs._send("mission_set_current", seq=1)
            threading.Thread(target=repeat, daemon=True).start()
            reached = gcs.recv({"MISSION_ITEM_REACHED"}, 120.0, lambda m: m.seq == 1)
            assert reached is not None, (gcs.statustexts[-5:], rig.logs())
            position = gcs.recv({"LOCAL_POSITION_NED"}, 10.0)
            assert math.hypot(position.x - TARGET[0], position.y - TARGET[1]) < 0.6
            stop.set()
            gcs.set_mode(Mode.HOLD)
            gcs.arm(False)
        report = rig.stop_daemon()
        assert 1 in report["reached"]
    finally:
        stop.set()
        rig.close()
