"""Ground stations as users have them: MAVSDK-Python (the real client, its C++ core inside) against
the daemon and simulator as separate processes; missions and parameters across a restart;
MAVLink 2 signing; `autopilot mission upload/download` with QGC WPL plans."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import DFReader

from autopilot.offline.gcs_client import ClientError
from autopilot.mavlink.link import mavlink as mv
from autopilot.mission import items as mi
from autopilot.mission import wpl
from autopilot.mission.geo import LocalFrame
from autopilot.mission.items import MissionItem
from testing.hil_support import ROOT, START_TIMEOUT_S, free_port, free_udp_port
from testing.mavlink_rig import Vessel

mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python is a test dependency (pyproject [test])")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw  # noqa: E402

pytestmark = pytest.mark.hil

FRAME = LocalFrame(63.4389, 10.3990)  # the default origin
TIMEOUT_S = 10.0


def raw_item(seq: int, x_n_m: float, y_e_m: float, command=mi.NAV_WAYPOINT, **params) -> RawItem:
    """A MISSION_ITEM_INT as QGroundControl writes one: global frame, relative altitude."""
    lat, lon = FRAME.to_global(x_n_m, y_e_m)
    return RawItem(seq=seq, frame=mi.FRAME_GLOBAL_RELATIVE_ALT_INT, command=command, current=int(seq == 0),
                   autocontinue=1, x=round(lat * 1e7), y=round(lon * 1e7), z=0.0, mission_type=0, **params)


def fields(item) -> tuple:
    return (item.seq, item.frame, item.command, item.autocontinue, item.param1, item.param2, item.param3,
            item.param4, item.x, item.y, item.z, item.mission_type)


def retry(call, timeout_s: float = START_TIMEOUT_S):
    """MAVSDK calls refused while the vessel is still starting (ESCs not yet heard) are retried."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return call()
        except mavsdk.MavsdkError:
            if time.monotonic() > deadline:
                raise


@pytest.fixture
def mavsdk_vessel(tmp_path):
    # Port 0 for MAVSDK, port 1 for a pymavlink watcher that sees MISSION_ITEM_REACHED go by.
    rig = Vessel(tmp_path, ports=2, extra=["mission.accel_mps2=0.05"])
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{rig.ports[0]}")
    system = sdk.first_autopilot(START_TIMEOUT_S)
    assert system is not None, rig.logs()
    watcher = rig.client(1)
    yield rig, system, watcher
    watcher.close()
    sdk.destroy() if hasattr(sdk, "destroy") else None
    rig.close()


def test_mavsdk_uploads_downloads_clears_and_sails_a_mission(mavsdk_vessel):
    rig, system, watcher = mavsdk_vessel
    mission = MissionRaw(system)
    items = [raw_item(0, 10.0, 0.0)] + [raw_item(i, 10.0 + 0.2 * (i % 10), 0.3 * i, param1=float(i % 3),
                                                 param2=0.5) for i in range(1, 100)]
    mission.upload_mission(items)
    got = mission.download_mission()
    assert len(got) == 100
    # Item 0 reads back as the vessel's home, as on ArduPilot; the other 99 exactly as sent.
    assert [fields(a) for a in got[1:]] == [fields(b) for b in items[1:]]
    assert abs(got[0].x - round(FRAME.to_global(10.0, 0.0)[0] * 1e7)) < 2000  # within ~20 m: the start pose
    mission.clear_mission()
    assert len(mission.download_mission()) <= 1  # at most the home item, as ArduPilot answers

    # A short mission near the start (10, 0), heading east: speed 0.3, three waypoints.
    short = [raw_item(0, 10.0, 0.0), RawItem(seq=1, frame=mi.FRAME_MISSION, command=mi.DO_CHANGE_SPEED, current=0,
                                             autocontinue=1, param2=0.3, mission_type=0),
             raw_item(2, 10.0, 1.0), raw_item(3, 10.5, 2.0), raw_item(4, 10.5, 3.0, param2=0.4)]
    mission.upload_mission(short)
    action = Action(system)
    retry(action.arm)
    retry(mission.start_mission)
    hb = watcher.recv({"HEARTBEAT"}, TIMEOUT_S, lambda m: m.type != mv.MAV_TYPE_GCS and m.custom_mode == 10)
    assert hb is not None and hb.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED, watcher.statustexts
    reached = watcher.recv({"MISSION_ITEM_REACHED"}, 150.0, lambda m: m.seq == 4)
    assert reached is not None, (watcher.reached, watcher.statustexts, rig.logs())
    assert [s for s in watcher.reached if s in (2, 3, 4)] == [2, 3, 4]
    position = watcher.recv({"LOCAL_POSITION_NED"}, TIMEOUT_S)
    assert math.hypot(position.x - 10.5, position.y - 3.0) < 0.6
    action.disarm()
    report = rig.stop_daemon()
    assert report["reached"][-3:] == [2, 3, 4] and [m["mode"] for m in report["modes"]].count("AUTO") >= 1
    # No shaft-speed limit in the defaults: the demand never went beyond the thrusters.
    assert report["beyond_capacity_ticks"] == 0 and report["beyond_capacity_episodes"] == 0


def plan(n: int) -> list[MissionItem]:
    return [MissionItem(seq=i, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=100000 + 1000 * i, y=500 * i)
            for i in range(n)]


def test_mission_and_parameters_survive_a_restart(tmp_path):
    rig = Vessel(tmp_path, simulator=False)
    try:
        with rig.client() as gcs:
            gcs.upload(plan(12))
            gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": b"WP_SPEED",
                                        "param_value": 0.35, "param_type": mv.MAV_PARAM_TYPE_REAL32})
            assert gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == "WP_SPEED").param_value == \
                pytest.approx(0.35)
        rig.stop_daemon()
        assert (rig.state_dir / "mission.json").exists() and (rig.state_dir / "params.json").exists()
        rig.start_daemon()
        with rig.client() as gcs:
            assert gcs.download() == plan(12)  # no fix yet, so no home: item 0 as stored
            gcs.link.send("param_request_read", {"target_system": 1, "target_component": 1, "param_id": b"WP_SPEED",
                                                 "param_index": -1})
            assert gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == "WP_SPEED").param_value == \
                pytest.approx(0.35)
        assert "stored mission: 12 items" in (tmp_path / "autopilot2.log").read_text()
    finally:
        rig.close()


def test_with_signing_on_unsigned_and_wrongly_signed_messages_are_refused(tmp_path):
    key = bytes(range(32))
    (tmp_path / "key").write_text(key.hex() + "\n")
    rig = Vessel(tmp_path, simulator=False, extra=[f"mavlink.signing_key_file={tmp_path / 'key'}"])
    try:
        for name, client_key in (("unsigned", None), ("wrong key", bytes(32))):
            with rig.client(signing_key=client_key) as gcs:  # the vessel's heartbeats are seen either way
                with pytest.raises(ClientError):
                    gcs.upload(plan(3), timeout_s=0.5, retries=2)
                gcs.link.send("param_set", {"target_system": 1, "target_component": 1, "param_id": b"WP_SPEED",
                                            "param_value": 0.4, "param_type": mv.MAV_PARAM_TYPE_REAL32})
                assert gcs.recv({"PARAM_VALUE"}, 2.0) is None, name
                with pytest.raises(ClientError):
                    gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, timeout_s=0.5, retries=1)
        with rig.client(signing_key=key) as gcs:
            gcs.upload(plan(3))
            assert gcs.download() == plan(3)
            assert gcs.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mv.MAV_RESULT_ACCEPTED
        report = rig.stop_daemon()
        assert report["mavlink"]["mavlink_bad_signatures"] > 0
        assert report["mavlink"]["mission"]["uploads_accepted"] == 1
    finally:
        rig.close()


def test_mission_upload_and_download_commands_with_a_qgc_plan(tmp_path):
    rig = Vessel(tmp_path, simulator=False)
    items = [MissionItem(seq=0, frame=mi.FRAME_GLOBAL, command=mi.NAV_WAYPOINT, current=1, x=634389000, y=103990000),
             MissionItem(seq=1, frame=mi.FRAME_MISSION, command=mi.DO_CHANGE_SPEED, param1=1.0, param2=0.25),
             MissionItem(seq=2, frame=mi.FRAME_GLOBAL_RELATIVE_ALT, command=mi.NAV_WAYPOINT, param1=3.0,
                         x=634390000, y=103991000),
             MissionItem(seq=3, frame=mi.FRAME_GLOBAL_RELATIVE_ALT, command=mi.NAV_LOITER_TURNS, param1=2.0,
                         param3=-1.5, x=634391000, y=103991000),
             MissionItem(seq=4, frame=mi.FRAME_MISSION, command=mi.NAV_RETURN_TO_LAUNCH)]
    plan_path, back_path = tmp_path / "plan.waypoints", tmp_path / "back.waypoints"
    wpl.write(plan_path, items)
    url = f"udpin://127.0.0.1:{rig.ports[0]}"
    cli = [sys.executable, "-m", "autopilot.cli", "mission"]
    try:
        up = subprocess.run([*cli, "upload", str(plan_path), "--to", url], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
        assert up.returncode == 0 and "uploaded 5 items" in up.stdout, up.stderr
        down = subprocess.run([*cli, "download", str(back_path), "--from", url], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        assert down.returncode == 0, down.stderr
        assert wpl.read(back_path) == items
        bad = plan_path.read_text().replace("\t16\t", "\t22\t", 1)  # item 0 becomes a NAV_TAKEOFF
        plan_path.write_text(bad)
        refused = subprocess.run([*cli, "upload", str(plan_path), "--to", url], cwd=ROOT, capture_output=True,
                                 text=True, timeout=120)
        assert refused.returncode == 1 and "refused: UNSUPPORTED" in refused.stderr
        plan_path.write_text("QGC WPL 110\n0\t1\t0\t16\n")
        malformed = subprocess.run([*cli, "upload", str(plan_path), "--to", url], cwd=ROOT, capture_output=True,
                                   text=True, timeout=120)
        assert malformed.returncode == 2 and "plan.waypoints:2: expected 12 fields" in malformed.stderr
    finally:
        rig.close()


def test_the_demo_sails_its_mission_over_mavlink(tmp_path):
    """The README's main job, shortened: upload, arm, AUTO, the circle, mission complete."""
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "demo", "--duration", "15", "--out", str(out),
                           "--set", f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"can.zenoh_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f'mavlink.endpoints=["udpout:127.0.0.1:{free_udp_port()}"]'],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (done.stdout, done.stderr)
    assert "mission uploaded over MAVLink: 3 items" in done.stdout and "mission complete" in done.stdout
    report = json.loads((out / "report.json").read_text())
    # (No check on `faults`: on a starved machine a stalled simulator is a real stale-sensor fault,
    # handled and reported as such; the mission still completes.)
    assert report["items_reached"] == [2]
    assert any(m["mode"] == "AUTO" and m["armed"] for m in report["modes"])
    # The circle over MAVLink in separate processes tracks like the in-process run (measured 1.00x at 30 s).
    assert report["rse_ratio_to_inprocess"] < 2.0 and report["truth_samples"] > 500
    # The daemon's flight log of the run (one per arming), whole: `autopilot log plot` reads it.
    assert report["log_dropped"] == 0 and report["log_records"] > 1000
    assert Path(report["log_file"]).stat().st_size > 0 and Path(report["log_file"]).parent == out / "state" / "logs"
    # It ends with the disarm's tick, as the vessel did (pymavlink's reader, the reference).
    reader = DFReader.DFReader_binary(report["log_file"])
    ticks = []
    while (msg := reader.recv_match(type="TICK")) is not None:
        ticks.append(msg.Armed)
    assert ticks[-1] == 0 and 1 in ticks


@pytest.mark.parametrize("settings, message", [
    (['mavlink.endpoints=["udp:nowhere"]'], "expected udpout:HOST:PORT or udpin:HOST:PORT"),
    (["mavlink.signing_key_file=/nonexistent/key"], "No such file or directory"),
    # Fails after the ground link and the Zenoh session are open: they must close, not hang.
    (["can.interface=socketcan", "can.channel=nosuch0"], "can: cannot open SocketCAN channel 'nosuch0'"),
])
def test_a_bad_setting_at_start_is_a_clear_error_not_a_hang(tmp_path, settings, message):
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "run", "--duration", "1",
                           *(arg for setting in settings for arg in ("--set", setting)),
                           "--set", f"storage.state_dir={tmp_path}",
                           "--set", f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"can.zenoh_endpoint=tcp/127.0.0.1:{free_port()}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]
