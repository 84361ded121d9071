"""Ground stations see the receiver: the simulator's NMEA on a pseudo-terminal, the daemon as a
separate process, MAVSDK-Python reading the GPS fix it shows (GPS_RAW_INT) and a pymavlink ground
station the estimator's gates (ESTIMATOR_STATUS) and the GPS bit of SYS_STATUS."""
from __future__ import annotations

import asyncio
import math
import time

import pytest

from autopilot.mavlink.link import mavlink as mv
from testing.hil_support import START_TIMEOUT_S
from testing.mavlink_rig import Vessel

pytest.importorskip("mavsdk.asyncio", reason="MAVSDK-Python is a test dependency (pyproject [test])")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.telemetry import FixType  # noqa: E402

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0


def test_mavsdk_shows_the_receivers_rtk_fix_and_satellites(tmp_path):
    rig = Vessel(tmp_path, ports=2, extra=["gnss.source=nmea_serial", f"gnss.device={tmp_path / 'gnss.pty'}",
                                           "heading.source=nmea", "gnss.uere_m=0.0167"])
    watcher = rig.client(1)

    async def scenario() -> None:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{rig.ports[0]}")
        system = await sdk.first_autopilot(START_TIMEOUT_S)
        assert system is not None, rig.logs()
        telemetry = TelemetryAsync(system)
        deadline = time.monotonic() + START_TIMEOUT_S
        info = await telemetry.gps_info()
        while info.fix_type != FixType.RTK_FIXED and time.monotonic() < deadline:
            await asyncio.sleep(0.2)  # poll interval; the deadline bounds it
            info = await telemetry.gps_info()
        assert info.fix_type == FixType.RTK_FIXED and info.num_satellites == 12, (info, rig.logs())
        raw = await telemetry.raw_gps()
        assert abs(raw.latitude_deg - 63.4389) < 0.01 and raw.horizontal_uncertainty_m < 0.05, raw

    try:
        asyncio.run(scenario())
        status = watcher.recv({"ESTIMATOR_STATUS"}, TIMEOUT_S)
        assert status is not None and status.pos_horiz_ratio < 1.0 and status.mag_ratio < 1.0
        assert status.flags & mv.ESTIMATOR_POS_HORIZ_ABS and not status.flags & mv.ESTIMATOR_GPS_GLITCH
        sys_status = watcher.recv({"SYS_STATUS"}, TIMEOUT_S,
                                  lambda m: m.onboard_control_sensors_health & mv.MAV_SYS_STATUS_SENSOR_GPS)
        assert sys_status is not None
        report = rig.stop_daemon()
        assert report["sensor_source"] == "nmea_serial" and not report["faults"]
        assert not math.isnan(report["estimator"]["position"]["test_ratio"])
    finally:
        watcher.close()
        rig.close()
