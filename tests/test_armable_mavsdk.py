"""MAVSDK's health.is_armable against the daemon and simulator as separate processes: False while
the ESCs are silent and the sensors not fresh, True once they are (and arming then succeeds),
False again when the simulator dies (and arming is refused). A pymavlink ground station beside it
sees the "PreArm: ..." texts that say why, before anyone tries to arm."""
from __future__ import annotations

import asyncio

import pytest

from autopilot.mavlink.link import mavlink as mv
from testing.hil_support import START_TIMEOUT_S, spawn, stop
from testing.mavlink_rig import Vessel
from testing.mavsdk_support import armable_becomes

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio", reason="MAVSDK-Python is a test dependency (pyproject [test])")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.action import ActionError  # noqa: E402

pytestmark = pytest.mark.hil

TIMEOUT_S = 10.0


def test_is_armable_is_true_exactly_when_arming_would_be_accepted(tmp_path):
    # Port 0 for MAVSDK, port 1 for a pymavlink ground station; no simulator yet: no sensors, no ESCs.
    rig = Vessel(tmp_path, ports=2, simulator=False)
    watcher = rig.client(1)

    async def scenario() -> None:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{rig.ports[0]}")
        system = await sdk.first_autopilot(START_TIMEOUT_S)
        assert system is not None, rig.logs()
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        # Not armable, and every SYS_STATUS says so (the bit is present and enabled, not healthy).
        for _ in range(3):
            status = watcher.recv({"SYS_STATUS"}, TIMEOUT_S)
            assert status.onboard_control_sensors_present & mv.MAV_SYS_STATUS_PREARM_CHECK
            assert not status.onboard_control_sensors_health & mv.MAV_SYS_STATUS_PREARM_CHECK
        assert not (await telemetry.health()).is_armable
        # Why, before anyone tried: one text per failing check, soon after the ground station was heard.
        for reason in ("PreArm: position or heading not fresh", "PreArm: ESCs silent"):
            seen = reason in watcher.statustexts or watcher.recv({"STATUSTEXT"}, TIMEOUT_S, lambda m: m.text == reason)
            assert seen, (reason, watcher.statustexts)
        with pytest.raises(ActionError):
            await action.arm()

        rig.simulator = spawn("simulator.cli", ["run"], rig.overrides, tmp_path / "simulator.log")
        assert await armable_becomes(telemetry, True, START_TIMEOUT_S), rig.logs()
        battery = await telemetry.battery()  # BATTERY_STATUS: the simulated ESCs' full 3S battery
        assert 11.0 < battery.voltage_v <= 12.61, battery  # 12.6 V is 12.6016 V in a float16
        await action.arm()
        hb = watcher.recv({"HEARTBEAT"}, TIMEOUT_S,
                          lambda m: m.type != mv.MAV_TYPE_GCS and m.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, watcher.statustexts
        await action.disarm()
        assert await armable_becomes(telemetry, True, TIMEOUT_S)  # disarmed, and still ready

        stop(rig.simulator)  # sensors stale, ESCs silent
        assert await armable_becomes(telemetry, False, TIMEOUT_S), rig.logs()
        with pytest.raises(ActionError):
            await action.arm()

    try:
        asyncio.run(scenario())
        report = rig.stop_daemon()
        assert not report["armed"]
        assert [m["armed"] for m in report["modes"]] == [True, False]  # the one accepted arm, and its disarm
    finally:
        watcher.close()
        rig.close()
