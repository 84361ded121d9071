"""GPS_INPUT and ODOMETRY sent by pymavlink over a real UDP socket into the daemon as a process, as a
companion computer or motion-capture bridge would: the daemon becomes active on them, shows the
fix to a ground station (GPS_RAW_INT), and ignores another system's messages once one is named."""
from __future__ import annotations

import json
import math
import os
import threading

import pytest

os.environ.setdefault("MAVLINK20", "1")  # GPS_INPUT's yaw is a MAVLink 2 extension: mavutil must speak 2
from pymavlink import mavutil  # noqa: E402

from autopilot.mavlink.link import mavlink as mv  # noqa: E402
from autopilot.mission.geo import LocalFrame  # noqa: E402
from drivers.sensor_link import key  # noqa: E402
from testing.hil_support import (START_TIMEOUT_S, Watch, bench_overrides, free_udp_port, session_for,  # noqa: E402
                               spawn, stop, value)

pytestmark = pytest.mark.hil

FRAME = LocalFrame(63.4389, 10.399)


def test_gps_input_from_a_companion_computer_drives_the_estimate(tmp_path):
    nav_port, gcs_port = free_udp_port(), free_udp_port()
    overrides = bench_overrides(["gnss.source=mavlink", "heading.source=mavlink", "gnss.mavlink_system_id=42",
                                 f'mavlink.endpoints=["udpin:127.0.0.1:{nav_port}", "udpout:127.0.0.1:{gcs_port}"]'],
                                state_dir=tmp_path / "state")
    report = tmp_path / "report.json"
    daemon = spawn("autopilot.cli", ["run", "--report", str(report)], overrides, tmp_path / "autopilot.log")
    session = session_for(value(overrides, "link.telemetry_endpoint"))
    telemetry = Watch(session, key(value(overrides, "link.vessel_id"), "telemetry"))
    companion = mavutil.mavlink_connection(f"udpout:127.0.0.1:{nav_port}", source_system=42, source_component=196)
    intruder = mavutil.mavlink_connection(f"udpout:127.0.0.1:{nav_port}", source_system=99, source_component=196)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    done = threading.Event()

    def send() -> None:
        lat, lon = FRAME.to_global(3.0, 4.0)
        far_lat, far_lon = FRAME.to_global(300.0, 400.0)
        while not done.wait(0.05):  # a 20 Hz companion computer (its rate, not a test wait)
            companion.mav.gps_input_send(0, 0, 0, 0, 0, 6, round(lat * 1e7), round(lon * 1e7), 0.0, 0.6, 0.6,
                                         0, 0, 0, 0.1, 0.02, 0.05, 17, 9000)  # RTK fixed, yaw 90 degrees
            intruder.mav.gps_input_send(0, 0, 0, 0, 0, 6, round(far_lat * 1e7), round(far_lon * 1e7), 0.0, 0.6, 0.6,
                                        0, 0, 0, 0.1, 0.02, 0.05, 17, 18000)

    sender = threading.Thread(target=send, daemon=True)
    try:
        sender.start()
        active = telemetry.wait_for(lambda s: s["state"] == "active" and s["eta"] is not None, START_TIMEOUT_S)
        assert active is not None, (tmp_path / "autopilot.log").read_text()[-3000:]
        x, y, psi = active["eta"]
        assert math.hypot(x - 3.0, y - 4.0) < 0.05 and abs(psi - math.pi / 2) < 0.01  # the companion's, not 99's
        raw = gcs.recv_match(type="GPS_RAW_INT", blocking=True, timeout=10.0)
        assert raw is not None and raw.fix_type == mv.GPS_FIX_TYPE_RTK_FIXED and raw.satellites_visible == 17
        assert raw.h_acc == 20  # mm
        done.set()
        sender.join(timeout=2.0)
        assert stop(daemon) == 0
        summary = json.loads(report.read_text())
        assert summary["sensor_source"] == "mavlink"
        assert summary["sensor_wire"]["refused: another system"] > 0 and summary["sensor_wire"]["positions"] > 0
    finally:
        done.set()
        stop(daemon)
        for conn in (companion, intruder, gcs):
            conn.close()
        telemetry.close()
        session.close()
