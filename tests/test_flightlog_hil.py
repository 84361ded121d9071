"""The flight log end to end: the daemon and simulator as separate processes, a log per arming,
downloaded over MAVLink by MAVProxy (`log list`, `log download N` through its stdin) and by
MAVSDK-Python (`log_files`), byte for byte against the file on the vessel's disk, and read back
with pymavlink's DFReader; and the protocol's bad requests, answered over a real socket."""
from __future__ import annotations

import queue
import signal
import time
from pathlib import Path

import pytest
from pymavlink import DFReader

from autopilot.mavlink.link import mavlink as mv
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel
from testing.mavproxy import Mavproxy

pytestmark = pytest.mark.hil
TIMEOUT_S = 30.0


def wait_until(predicate, timeout_s: float = TIMEOUT_S, what: str = ""):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)  # polling the disk, not a test wait: the deadline above bounds it


def records(path: Path) -> dict[str, list]:
    """Every record by type, as pymavlink's DFReader (MAVExplorer's reader) parses the file."""
    reader = DFReader.DFReader_binary(str(path))
    out: dict[str, list] = {}
    while (m := reader.recv_msg()) is not None:
        out.setdefault(m.get_type(), []).append(m.to_dict())
    return out


def tick_count(path: Path) -> int:
    """The TICK records written so far; the writer flushes about once a second, so the file's
    size says little about its ticks."""
    try:
        reader = DFReader.DFReader_binary(str(path))
        count = 0
        while (m := reader.recv_msg()) is not None:
            count += m.get_type() == "TICK"
        return count
    except (OSError, ValueError, IndexError, KeyError):  # not yet written, or cut mid-record
        return 0


def set_armed(client, armed: bool) -> None:
    """Arm or disarm, and wait until the heartbeat says so (the log protocol reads that state)."""
    client.arm(armed)
    flag = mv.MAV_MODE_FLAG_SAFETY_ARMED
    assert client.recv({"HEARTBEAT"}, 10.0, lambda m: bool(m.base_mode & flag) == armed) is not None


@pytest.fixture(scope="module")
def logged_vessel(tmp_path_factory):
    """A vessel armed twice: log 1 is closed (log 2 was opened after it, in the writer's order)."""
    tmp = tmp_path_factory.mktemp("flightlog")
    rig = Vessel(tmp, ports=3, extra=["log.when=armed"])
    folder = rig.state_dir / "logs"
    client = rig.client(0)
    try:
        client.arm_when_ready(START_TIMEOUT_S)
        # The set must come after the arming's tick: a change before it is in the new file's
        # header, not a PARM record of its own (the ack of the arm comes before its tick).
        flag = mv.MAV_MODE_FLAG_SAFETY_ARMED
        assert client.recv({"HEARTBEAT"}, 10.0, lambda m: bool(m.base_mode & flag)) is not None
        wait_until(lambda: (folder / "00000001.BIN").exists(), what="log 1")
        client._send("param_set", param_id=b"PID_KD", param_value=1.5, param_type=mv.MAV_PARAM_TYPE_REAL32)
        assert client.recv({"PARAM_VALUE"}, 10.0, lambda m: m.param_id == "PID_KD") is not None
        wait_until(lambda: tick_count(folder / "00000001.BIN") > 150, what="log 1 to hold 150 ticks")
        client.arm(False)
        client.arm(True)
        wait_until(lambda: (folder / "00000002.BIN").exists(), what="log 2")
        set_armed(client, False)
        yield rig, client, folder
    finally:
        client.close()
        rig.close()


def test_a_log_per_arming_reads_back_with_dataflash_reader(logged_vessel):
    rig, client, folder = logged_vessel
    got = records(folder / "00000001.BIN")
    ticks = got["TICK"]
    assert len(ticks) > 100
    t = [m["T"] for m in ticks]
    assert all(b > a for a, b in zip(t, t[1:])), "one TICK a tick, in order"
    assert {m["Armed"] for m in ticks[:-1]} == {1}, "armed ticks only in a log per arming (and the disarm's)"
    assert ticks[-1]["GcsT"] > ticks[0]["T"] - 5.0, "the GCS failsafe's input: the ground station's heartbeat"
    assert [m["ArmState"] for m in got["ARM"]] == [1, 0]
    assert any("Armed" in m["Message"] for m in got["MSG"]) and any("Disarmed" in m["Message"] for m in got["MSG"])
    params = {m["Name"]: m["Value"] for m in got["PARM"]}  # the last value of each
    assert params["ANN_K"] == 500.0 and "FS_GCS_TIMEOUT" in params
    # A parameter set over MAVLink is a PARM record of its own, as ArduPilot writes it, and the
    # request that applied it a REQ record; so are the arming requests.
    assert [m["Value"] for m in got["PARM"] if m["Name"] == "PID_KD"] == [1.0, 1.5]
    assert any(m["Kind"] == "NewConfig" and m["Text"] == "pid.k_d" for m in got["REQ"])
    assert 0.0 in [m["A"] for m in got["REQ"] if m["Kind"] == "Arm"]  # the disarm (the arm opened the file)
    assert {m["Key"] for m in got["CFG"]} >= {"controller.type", "log.when", "loop.rate_hz"}
    assert len(got["SPOS"]) > 50 and len(got["SHDG"]) > 50 and len(got["ESC"]) > 50
    assert {m["Instance"] for m in got["ESC"]} == {0, 1, 2, 3}
    assert sum(m["Used"] for m in got["SPOS"]) > 0
    # The commands logged are the ones sent: finite, within the ESC's range, four a tick.
    assert len(got["THR"]) == len(ticks)
    assert all(abs(m[f"N{i}"]) <= 100 for m in got["THR"] for i in range(1, 5))
    assert got["LRN"] and got["EST"] and got["DSF"]
    assert got["DSF"][-1]["Dp"] == 0


def test_mavproxy_lists_and_downloads_a_log_byte_for_byte(logged_vessel, tmp_path):
    rig, _, folder = logged_vessel
    out = tmp_path / "log1.bin"
    mavproxy = Mavproxy(rig.ports[1], tmp_path)
    try:
        mavproxy.expect("Detected vehicle")
        mavproxy.send("log list")
        entry = mavproxy.expect("Log 1 ")
        assert "numLogs 2" in entry
        size = int(entry.split("size")[1].split()[0])
        assert size == (folder / "00000001.BIN").stat().st_size
        mavproxy.send(f"log download 1 {out}")
        mavproxy.expect("Finished downloading")
        assert out.read_bytes() == (folder / "00000001.BIN").read_bytes()
    finally:
        mavproxy.close()


def test_mavsdk_lists_and_downloads_a_log_byte_for_byte(logged_vessel, tmp_path):
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python is a test dependency (pyproject [test])")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.log_files import LogFiles, LogFilesResult

    rig, client, folder = logged_vessel
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{rig.ports[2]}")
    system = sdk.first_autopilot(START_TIMEOUT_S)
    assert system is not None, rig.logs()
    logs = LogFiles(system)
    entries = logs.get_entries()
    assert [e.size_bytes for e in entries][:1] == [(folder / "00000001.BIN").stat().st_size]
    done: queue.Queue = queue.Queue()
    out = tmp_path / "mavsdk1.bin"
    logs.download_log_file_async(entries[0], str(out),
                                 lambda result, progress, _: result != LogFilesResult.NEXT and done.put(result))
    assert done.get(timeout=120) == LogFilesResult.SUCCESS
    assert out.read_bytes() == (folder / "00000001.BIN").read_bytes()
    del mavsdk


def test_bad_requests_get_the_protocols_answers_and_erase_keeps_nothing_closed(logged_vessel):
    rig, client, folder = logged_vessel
    size = (folder / "00000001.BIN").stat().st_size

    def data(**fields):
        client._send("log_request_data", **fields)
        return client.recv({"LOG_DATA"}, 5.0)

    for fields in ({"id": 99, "ofs": 0, "count": 90}, {"id": 1, "ofs": size + 1000, "count": 90},
                   {"id": 1, "ofs": 0, "count": 0}, {"id": 0, "ofs": 0, "count": 0xFFFFFFFF}):
        reply = data(**fields)
        assert reply is not None and reply.count == 0 and reply.id == fields["id"], fields
    # The last bytes of the file, then its end said at once (MAVProxy's finish without a retry).
    last = (size - 1) // 90 * 90
    client._send("log_request_data", id=1, ofs=last, count=0xFFFFFFFF)
    tail = client.recv({"LOG_DATA"}, 5.0)
    assert (tail.ofs, tail.count) == (last, size - last)
    assert bytes(tail.data[:tail.count]) == (folder / "00000001.BIN").read_bytes()[last:]
    client._send("log_request_list", start=5, end=9)
    assert "No logs 5-9" in client.recv({"STATUSTEXT"}, 5.0, lambda m: "No logs" in m.text).text
    # Armed, every request is refused, as ArduPilot refuses it.
    set_armed(client, True)
    client._send("log_request_list", start=0, end=0xFFFF)
    assert client.recv({"STATUSTEXT"}, 5.0, lambda m: "Disarm for log download" in m.text) is not None
    set_armed(client, False)
    client._send("log_erase")
    assert client.recv({"STATUSTEXT"}, 5.0, lambda m: "Logs erased" in m.text) is not None
    client._send("log_request_list", start=0, end=0xFFFF)
    entry = client.recv({"LOG_ENTRY"}, 5.0)
    assert entry.num_logs == 0 and entry.id == 0
    assert rig.daemon.poll() is None, rig.logs()


def test_sigkill_loses_at_most_the_last_second_and_the_rest_parses(logged_vessel):
    rig, client, folder = logged_vessel
    set_armed(client, True)

    def newest():
        files = sorted(folder.glob("*.BIN"))
        return files[-1] if files else None

    wait_until(lambda: newest() is not None and newest().stat().st_size > 100_000, what="a log to grow")
    killed_s = time.monotonic()  # the daemon's clock is CLOCK_MONOTONIC too
    rig.daemon.send_signal(signal.SIGKILL)
    rig.daemon.wait(timeout=10)
    got = records(newest())
    assert got["TICK"][-1]["T"] >= killed_s - 1.0, (got["TICK"][-1]["T"], killed_s)
    assert got["ARM"][-1]["ArmState"] == 1  # it never disarmed: the file simply stops
