"""Hardware-in-the-loop through the sensors' real wires: the simulator speaks NMEA 0183 on a
pseudo-terminal or over UDP, u-blox UBX on a pseudo-terminal, or MAVLink ODOMETRY as a
motion-capture system does, and the daemon parses it (pyserial, pynmea2, pyubx2, pymavlink), both
as processes."""
from __future__ import annotations

import json
import math
import signal

import pytest

from autopilot.guidance import CircleGuidance
from tests.hil_support import free_udp_port, stop
from tests.test_hil import Bench

# The simulator's fixes claim HDOP 0.6; this UERE makes that the 1 cm the Zenoh path assumes.
UERE = "gnss.uere_m=0.0167"


def _wires(tmp_path):
    mocap_port = free_udp_port()
    return {"mavlink": ["heading.source=mavlink", f"simulator.odometry_to=127.0.0.1:{mocap_port}",
                        f'mavlink.endpoints=["udpin:127.0.0.1:{mocap_port}", "udpout:127.0.0.1:{free_udp_port()}"]'],
            "nmea_serial": [f"gnss.device={tmp_path / 'gnss.pty'}", "heading.source=nmea", UERE],
            "nmea_udp": [f"gnss.udp_port={free_udp_port()}", "heading.source=nmea", UERE],
            "ubx_serial": [f"gnss.device={tmp_path / 'gnss.pty'}", "heading.source=ubx"]}


@pytest.mark.parametrize("source", ["nmea_serial", "nmea_udp", "ubx_serial", "mavlink"])
def test_the_circle_over_a_sensor_wire(tmp_path, source):
    report = tmp_path / "report.json"
    extra = [f"gnss.source={source}", *_wires(tmp_path)[source]]
    bench = Bench(tmp_path, guidance="circle", extra=extra, daemon_args=["--report", str(report)])
    try:
        start = bench.wait_active()
        t0 = start["guidance_t0_s"]
        guidance = CircleGuidance(radius_m=10.0, speed_mps=0.2)
        assert bench.truth.wait_for(lambda s: s["t_s"] >= t0 + 20.0, 60.0) is not None, bench.logs()
        errors = [math.hypot(s["eta"][0] - guidance.reference(s["t_s"] - t0).eta_d[0],
                             s["eta"][1] - guidance.reference(s["t_s"] - t0).eta_d[1])
                  for s in bench.truth.samples if t0 + 5.0 <= s["t_s"] <= t0 + 20.0]
        assert errors and max(errors) < 1.0 and sum(errors) / len(errors) < 0.3  # as over Zenoh
        seen = bench.telemetry.samples[-1]
        wire = seen["sensor_wire"]
        assert wire.get("connected", True) and wire["positions"] > 1000 and wire["headings"] > 1000, wire
        assert not wire.get("bad_checksum") and not wire.get("unparseable"), wire
        assert stop(bench.daemon, signal.SIGINT) == 0
        summary = json.loads(report.read_text())
        assert summary["sensor_source"] == source and summary["heading_source"] == source.split("_")[0]
        assert not summary["faults"], summary["faults"]
    finally:
        bench.close()
