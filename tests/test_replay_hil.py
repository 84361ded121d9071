"""The proof that the log holds every input that decides a command: the daemon and the simulator
as separate processes (Zenoh sensor samples, ESCs over the Zenoh CAN transport), a real pymavlink
ground station arming, changing mode, setting a parameter and uploading a mission, `log.when =
always`; the daemon stopped with SIGINT; its log replayed through a fresh daemon gives the very
commands it sent, every tick."""
from __future__ import annotations

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mission import items as mi
from autopilot.modes import Mode
from autopilot.offline.replay import format_result, replay
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel

pytestmark = pytest.mark.hil
TIMEOUT_S = 60.0


def waypoint(seq: int, x_m: float, y_m: float) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x_m * 1e4),
                          y=round(y_m * 1e4))


def test_a_hil_run_replays_bit_for_bit(tmp_path):
    rig = Vessel(tmp_path, extra=["log.when=always"])
    client = rig.client(0)
    try:
        client.arm_when_ready(START_TIMEOUT_S)
        client.set_mode(Mode.LOITER)
        assert client.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.custom_mode == int(Mode.LOITER)) is not None
        client._send("param_set", param_id=b"RBST_KV", param_value=0.8, param_type=mv.MAV_PARAM_TYPE_REAL32)
        assert client.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == "RBST_KV") is not None
        client.upload([waypoint(0, 10.0, 0.0), waypoint(1, 10.4, 0.6), waypoint(2, 10.8, 0.0)])
        client.set_mode(Mode.AUTO)
        reached = client.recv({"MISSION_ITEM_REACHED"}, TIMEOUT_S, lambda m: m.seq == 1)
        assert reached is not None, rig.logs()
        client.set_mode(Mode.HOLD)
        client.arm(False)
        report = rig.stop_daemon()  # SIGINT: the log is closed whole
    finally:
        client.close()
        rig.close()
    assert report["log_dropped"] == 0 and report["log_error"] is None
    result = replay(report["log_file"])
    assert result["bit_exact_expected"] is True
    assert result["max_command_diff_rps"] == 0.0, format_result(result)
    assert result["mode_ticks_disagreeing"] == 0 and result["armed_ticks_disagreeing"] == 0
    assert result["samples_refused_in_replay"] == 0
    # Every tick the daemon ran is in the log and was compared (the one SIGINT cut may be missing).
    assert report["ticks"] - 2 <= result["ticks_compared"] <= report["ticks"]
    assert result["logged"]["command_max_rps"] > 1.0  # it sailed: real commands were compared
