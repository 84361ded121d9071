"""`autopilot fleet`: two vessels, each a simulator and a daemon with its own mission uploaded over
MAVLink, through a router; a ground station on one UDP port sees both as separate systems;
`fleet status` reads both from the router; fleet.json and the figure are written."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from testing.hil_support import ROOT, free_udp_port

pytestmark = pytest.mark.hil
DURATION_S = 12


def test_fleet_of_two_seen_by_one_ground_station_and_by_fleet_status(tmp_path):
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
    out = tmp_path / "fleet"
    run = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "fleet", "--vessels", "2", "--duration",
                            str(DURATION_S), "--out", str(out), "--gcs-port", str(port)], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    systems, lines, status = set(), [], None
    try:
        deadline = time.monotonic() + 240
        while run.poll() is None and time.monotonic() < deadline:
            msg = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if msg is not None and msg.get_srcComponent() == 1:
                systems.add(msg.get_srcSystem())
            if status is None and len(systems) == 2 and (out / "cybership2-2-daemon.log").exists():
                router = json.loads("{}")
                for line in iter(run.stdout.readline, ""):
                    lines.append(line)
                    if line.startswith("router: "):
                        router = line.split()[1]
                        break
                status = subprocess.run([sys.executable, "-m", "autopilot.cli", "fleet", "status", "--once",
                                         "--set", f"link.router={router}", "--set", "link.user=shore", "--set",
                                         f"link.password_file={out / 'credentials' / 'shore.password'}"],
                                        cwd=ROOT, capture_output=True, text=True, timeout=60)
        rest, _ = run.communicate(timeout=120)
        lines.append(rest)
    finally:
        if run.poll() is None:
            run.kill()
        gcs.close()
    assert run.returncode == 0, "".join(lines)[-3000:]
    assert systems == {1, 2}  # one port, two systems
    assert status is not None and status.returncode == 0, status and status.stderr
    rows = {line.split()[0]: line for line in status.stdout.splitlines()[1:]}
    assert set(rows) == {"cybership2", "cybership2-2"}, status.stdout
    for vessel, row in rows.items():  # live (its token), heard (its telemetry), and where it is
        fields = row.split()
        assert "gone" not in row and fields[2] in ("active", "waiting") and fields[1] in ("1", "2"), row
    fleet = json.loads((out / "fleet.json").read_text())
    by_id = {v["vessel"]: v for v in fleet["vessels"]}
    assert set(by_id) == {"cybership2", "cybership2-2"}
    for vessel, system_id in (("cybership2", 1), ("cybership2-2", 2)):
        v = by_id[vessel]
        assert v["system_id"] == system_id and v["ticks"] > 0 and v["telemetry_samples"] > 0
        assert set(v) >= {"vessel", "system_id", "rse_mean_m", "ticks", "overruns", "faults"}
        assert v["faults"] == [], v["faults"]
    assert fleet["router_denied_total"] == 0  # nobody stepped outside its own keys
    assert (out / "fleet.png").stat().st_size > 10_000
