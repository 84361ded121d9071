"""State on disk against the daemon as a process: mission.json and params.json that are valid JSON
but not what they should be, stored missions an upload would refuse, temporary files left by kills
during a save, and binary files where text is expected."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from autopilot.offline.gcs_client import GroundClient
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from testing.hil_support import ROOT, START_TIMEOUT_S, bench_overrides, free_port, free_udp_port, spawn, stop

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0
DEEP = "[" * 100_000 + "]" * 100_000


class Started:
    """The ground station listening first, then the daemon: what it says at start is heard."""

    def __init__(self, tmp_path, state_dir):
        port = free_udp_port()
        self.gcs = GroundClient(f"udpin:127.0.0.1:{port}", target_system=1)  # its words before its first beat count
        self.log = tmp_path / "autopilot.log"
        overrides = bench_overrides([f'mavlink.endpoints=["udpout:127.0.0.1:{port}"]'], state_dir=state_dir)
        self.daemon = spawn("autopilot.cli", ["run"], overrides, self.log)

    def __enter__(self):
        try:
            self.gcs.wait_vehicle(START_TIMEOUT_S)
        except Exception:
            self.__exit__()
            raise AssertionError(self.log.read_text()[-3000:])
        return self

    def __exit__(self, *exc):
        self.gcs.close()
        assert stop(self.daemon) == 0, self.log.read_text()[-3000:]


def item(seq: int, **changes) -> dict:
    d = MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=100000 + 1000 * seq,
                    y=500 * seq).to_dict()
    d.update(changes)
    return d


def stored(items: list[dict]) -> str:
    return json.dumps({"format": 1, "items": items})


@pytest.mark.parametrize("mission, params", [("null", None), ("[]", None), (DEEP, None), ('{"format": 1, "items": ' + DEEP + "}", None),
                                             (None, DEEP), (None, "null"), (None, "[1, 2]")],
                         ids=["mission null", "mission []", "mission deep", "items deep", "params deep",
                              "params null", "params list"])
def test_a_state_file_of_the_wrong_shape_does_not_stop_the_start(tmp_path, mission, params):
    state = tmp_path / "state"
    state.mkdir()
    if mission is not None:
        (state / "mission.json").write_text(mission)
    if params is not None:
        (state / "params.json").write_text(params)
    with Started(tmp_path, state) as s:
        assert s.gcs.download() == []
    log = s.log.read_text()
    assert "Traceback" not in log
    assert ("stored mission" if mission is not None else "stored parameters") in log


@pytest.mark.parametrize("items, why", [
    ([item(0), item(1, frame=mi.FRAME_GLOBAL_INT, x=round((63.4389 + 3.42) * 1e7), y=103990000)], "INVALID_PARAM5_X"),
    (lambda: [item(i) for i in range(100_000)], "NO_SPACE"),  # built when it runs, not at collection
    ([item(0), item(1, x="634389000")], "unreadable"),  # a string coordinate
    ([item(0), item(1, param2=-3.0)], "INVALID_PARAM2"),
    ([item(0), item(1, command=mi.DO_JUMP, frame=mi.FRAME_MISSION, param1=7.0, param2=1.0)], "INVALID_PARAM1"),
], ids=["380 km away", "100000 items", "string x", "negative radius", "jump nowhere"])
def test_a_stored_mission_an_upload_would_refuse_is_set_aside_and_said(tmp_path, items, why):
    state = tmp_path / "state"
    state.mkdir()
    (state / "mission.json").write_text(stored(items() if callable(items) else items))
    with Started(tmp_path, state) as s:
        said = [t for t in s.gcs.statustexts if t.startswith("Stored mission")]
        said = said[0] if said else s.gcs.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text.startswith("Stored mission")).text
        assert why in said, s.gcs.statustexts
        assert s.gcs.download() == []  # started with none
        s.gcs.upload([MissionItem.from_dict(item(i)) for i in range(3)])  # and a new one is taken
    if why != "unreadable":
        assert (state / "mission.json.rejected").exists()  # set aside, not lost
    assert "Traceback" not in s.log.read_text()


def test_a_stored_mission_that_passes_is_loaded(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "mission.json").write_text(stored([item(i) for i in range(4)]))
    with Started(tmp_path, state) as s:
        assert [i.to_dict() for i in s.gcs.download()] == [item(i) for i in range(4)]


def test_temporary_files_left_by_kills_during_a_save_are_removed_at_start(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "mission.json").write_text(stored([item(i) for i in range(3)]))
    orphans = [state / ".mission.json.abc123.tmp", state / ".params.json.x_9.tmp", state / ".signing.json.q.tmp"]
    for orphan in orphans:
        orphan.write_text('{"half": ')
    keep = state / "notes.tmp"  # not ours
    keep.write_text("x")
    with Started(tmp_path, state) as s:
        assert len(s.gcs.download()) == 3
    assert not any(o.exists() for o in orphans) and keep.exists()


def test_a_binary_signing_key_file_is_named_in_the_error(tmp_path):
    key = tmp_path / "mavlink.key"
    key.write_bytes(bytes(range(256)))
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "run", "--duration", "1",
                           "--set", f"mavlink.signing_key_file={key}", "--set", f"storage.state_dir={tmp_path}",
                           "--set", f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
                           "--set", f"can.zenoh_endpoint=tcp/127.0.0.1:{free_port()}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and str(key) in done.stderr and "codec" not in done.stderr, done.stderr[-2000:]


def test_a_binary_plan_file_is_named_in_the_error(tmp_path):
    plan = tmp_path / "plan.waypoints"
    plan.write_bytes(b"QGC WPL 110\n\xff\xfe\x00garbage")
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "mission", "upload", str(plan), "--to",
                           f"udpin://127.0.0.1:{free_udp_port()}", "--timeout", "1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and str(plan) in done.stderr and "codec" not in done.stderr, done.stderr[-2000:]


def test_a_stored_parameter_the_ranges_now_refuse_is_dropped_at_start(tmp_path):
    """FS_SENSOR_TMO = 1e-45, stored by a version without ranges, left the daemon waiting for ever."""
    state = tmp_path / "state"
    state.mkdir()
    (state / "params.json").write_text(json.dumps({"failsafe.sensor_timeout_s": 1e-45,
                                                   "mission.cruise_speed_mps": 0.3}))
    with Started(tmp_path, state) as s:
        for name, want in (("FS_SENSOR_TMO", 0.5), ("WP_SPEED", 0.3)):
            s.gcs.link.send("param_request_read", {"target_system": 1, "target_component": 1,
                                                   "param_id": name.encode(), "param_index": -1})
            got = s.gcs.recv({"PARAM_VALUE"}, TIMEOUT_S, lambda m: m.param_id == name)
            assert got is not None and abs(got.param_value - want) < 1e-6, name
    assert "failsafe.sensor_timeout_s" in s.log.read_text()
