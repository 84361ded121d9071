"""Vessels on a router: a duplicate id or system id refused at start with a clear error; a router
restart, through which a daemon whose sensors come over the router faults safely and recovers by
itself while one whose sensors are local (DroneCAN on its own bus) keeps controlling."""
from __future__ import annotations

import subprocess
import sys

import pytest

from testing.fleet_rig import RouterProcess, VesselProcesses, vessel_sets, wait_for
from testing.hil_support import ROOT, START_TIMEOUT_S

pytestmark = pytest.mark.hil
TIMEOUT_S = 60.0
NO_AUTH = ["link.user=", "link.password_file="]  # these tests are about identity, not credentials


def _controlling(vessel) -> bool:
    return "LOITER" in vessel.log.read_text() or vessel.daemon.poll() is not None


def _start_twin(overrides) -> subprocess.CompletedProcess:
    sets = [a for o in overrides for a in ("--set", o)]
    return subprocess.run([sys.executable, "-m", "autopilot.cli", "run", "--duration", "5", *sets], cwd=ROOT,
                          capture_output=True, text=True, timeout=START_TIMEOUT_S)


def test_a_second_vessel_with_the_same_id_or_system_id_is_refused(tmp_path):
    router = RouterProcess(tmp_path)
    first = VesselProcesses(tmp_path, "v1", vessel_sets(tmp_path, "v1", 1, router.endpoint, extra=NO_AUTH))
    try:
        wait_for(lambda: _controlling(first), TIMEOUT_S, "the first vessel")
        assert first.daemon.poll() is None, first.logs()
        for vessel_id, system_id, why in (("v1", 2, "vessel id 'v1' is already live"),
                                          ("v9", 1, "MAVLink system id 1 is already live")):
            twin = _start_twin(vessel_sets(tmp_path, vessel_id, system_id, router.endpoint, extra=NO_AUTH))
            assert twin.returncode == 2, twin.stderr[-2000:]
            assert "refusing to start" in twin.stderr and why in twin.stderr
        assert first.daemon.poll() is None  # the first one never noticed
    finally:
        first.close()
        router.close()


def test_router_restart_remote_sensors_fault_and_recover_local_ones_keep_controlling(tmp_path):
    router = RouterProcess(tmp_path)
    remote = VesselProcesses(tmp_path, "remote", vessel_sets(tmp_path, "v1", 1, router.endpoint, extra=NO_AUTH))
    local = VesselProcesses(tmp_path, "local", vessel_sets(tmp_path, "v2", 2, router.endpoint, extra=[
        *NO_AUTH, "gnss.source=dronecan", "heading.source=dronecan_mag"]))
    try:
        for vessel in (remote, local):
            wait_for(lambda: _controlling(vessel), TIMEOUT_S, f"{vessel.name} controlling")
            assert vessel.daemon.poll() is None, vessel.logs()
        router.kill()  # a crash: no client is told
        wait_for(lambda: "fault" in remote.log.read_text().lower(), TIMEOUT_S, "the remote-sensor vessel's fault")
        router.start()  # the same endpoint; no vessel process is restarted
        wait_for(lambda: "fresh data again" in remote.log.read_text(), TIMEOUT_S, "its recovery")
        reports = {vessel.name: vessel.stop_daemon() for vessel in (remote, local)}
    finally:
        for vessel in (remote, local):
            vessel.close()
        router.close()
    assert reports["remote"]["faults"] and reports["remote"]["state"] == "active"
    assert any("stale" in f["reason"] or "position" in f["reason"] for f in reports["remote"]["faults"])
    assert reports["local"]["faults"] == [], reports["local"]["faults"]  # its sensors never went through the router
    assert reports["local"]["state"] == "active" and reports["local"]["armed"]


def test_a_vessel_that_disconnects_and_returns(tmp_path):
    from autopilot.fleet.presence import live_vessels
    from testing.fleet_rig import Collector, client

    router = RouterProcess(tmp_path)
    vessel = VesselProcesses(tmp_path, "v1", vessel_sets(tmp_path, "v1", 1, router.endpoint, extra=NO_AUTH))
    shore = client(router.endpoint)
    try:
        telemetry = Collector(shore, "vessel/v1/telemetry")
        telemetry.wait(lambda s: len(s) > 0, TIMEOUT_S, "telemetry")
        assert [v.vessel_id for v in live_vessels(shore)] == ["v1"]
        vessel.daemon.kill()  # a crash: its session ends without a goodbye
        vessel.daemon.wait()
        wait_for(lambda: live_vessels(shore) == [], TIMEOUT_S, "the router to drop the crashed vessel's token")
        seen = len(telemetry.samples)
        vessel.start_daemon()  # back with the same id: not a duplicate of its former self
        telemetry.wait(lambda s: len(s) > seen, TIMEOUT_S, "telemetry from the returned daemon")
        assert [v.vessel_id for v in live_vessels(shore)] == ["v1"]
        # Its sensor side (the simulator) drops out and returns: the daemon faults, then recovers.
        wait_for(lambda: _controlling(vessel), TIMEOUT_S, "the returned daemon controlling")
        vessel.simulator.kill()
        vessel.simulator.wait()
        wait_for(lambda: "fault" in vessel.log.read_text().lower(), TIMEOUT_S, "the fault without sensors")
        vessel.start_simulator()
        wait_for(lambda: "fresh data again" in vessel.log.read_text(), TIMEOUT_S, "recovery with the simulator back")
        report = vessel.stop_daemon()
    finally:
        shore.close()
        vessel.close()
        router.close()
    assert report["state"] == "active" and report["faults"]
