"""A fleet across real (virtual) network interfaces: two network namespaces joined by a veth pair
with addresses of their own stand in for the shore and a vessel's board. The router and vessel 1
are in one, vessel 2 in the other; vessel 2's sensor samples cross the veth to the router and back.
Only the addresses created here are used; nothing is multicast."""
from __future__ import annotations

import os
import subprocess

import pytest

from testing.fleet_rig import RouterProcess, VesselProcesses, credentials, vessel_sets, wait_for

pytestmark = [pytest.mark.hil, pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root")]
TIMEOUT_S = 60.0


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def two_hosts():
    """(namespace A, its address, namespace B, its address); removed even when the test fails."""
    tag = os.getpid() % 200 + 20  # one /30 per pytest worker: 10.217.<tag>.0/30
    shore, board = f"fleet{tag}a", f"fleet{tag}b"
    addr_a, addr_b = f"10.217.{tag}.1", f"10.217.{tag}.2"
    in_use = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
    assert f"10.217.{tag}." not in in_use, "the test's addresses are taken on this machine"
    try:
        _ip("netns", "add", shore)
        _ip("netns", "add", board)
        _ip("link", "add", f"veth{tag}a", "type", "veth", "peer", "name", f"veth{tag}b")
        for ns, dev, addr in ((shore, f"veth{tag}a", addr_a), (board, f"veth{tag}b", addr_b)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")  # each vessel's own CAN link is loopback
        yield shore, addr_a, board, addr_b
    finally:
        for ns in (shore, board):  # deleting a namespace deletes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_two_vessels_on_two_hosts_through_one_router(tmp_path, two_hosts):
    shore, addr_a, board, addr_b = two_hosts
    files = credentials(tmp_path)
    listen = f"tcp/{addr_a}:7450"
    router = RouterProcess(tmp_path, [f"router.users_file={files['users_file']}", f"router.acl_file={files['acl_file']}",
                                      "link.allow_remote=true"], listen=listen, netns=shore)
    vessels = [VesselProcesses(tmp_path, "v1", vessel_sets(tmp_path, "v1", 1, listen, remote=True), netns=shore),
               VesselProcesses(tmp_path, "v2", vessel_sets(tmp_path, "v2", 2, listen, remote=True), netns=board)]
    try:
        for vessel in vessels:  # armed on fresh sensors (station keeping): the samples came through the router
            wait_for(lambda: "LOITER" in vessel.log.read_text() or vessel.daemon.poll() is not None, TIMEOUT_S,
                     f"{vessel.name} controlling")
            assert vessel.daemon.poll() is None, vessel.logs()
        reports = [vessel.stop_daemon() for vessel in vessels]
    finally:
        for vessel in vessels:
            vessel.close()
        router_report = router.stop()
    for report in reports:
        assert report["commands_sent"] > 0 and report["sensor_samples_rx"] > 0
    remote = [link for link in router_report["links"] + [] if link["address"].startswith(f"tcp/{addr_b}:")]
    # Whoever is still connected from the board (its simulator) came over the veth, not loopback.
    assert router_report["connects"] >= 4
    assert all(link["interfaces"] != ["lo"] for link in remote)
    log = router.log.read_text()
    assert f"from tcp/{addr_b}:" in log and "veth" in log  # who connected, from where, logged
