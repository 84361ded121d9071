"""The DroneCAN GNSS/compass path on a real Linux CAN stack: Fix2 and MagneticFieldStrength2 frames,
encoded by the independent `dronecan` package and written to vcan0 with a raw AF_CAN socket as a
real module's would arrive, read by the thruster driver through python-can's `socketcan` and turned
into samples by drivers/dronecan_sensors.py.

Marked `socketcan`: skipped unless vcan0 exists; tests/test_socketcan_vm.py runs it in the VM.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import time
from pathlib import Path

import pytest

from autopilot.config import load_config
from autopilot.mission.geo import LocalFrame
from autopilot.runtime.clock import MonotonicClock
from autopilot.common.mailbox import Mailbox
from drivers.can_bus import open_bus
from drivers.sensor_sources import sensor_timeouts_s
from drivers.dronecan_sensors import open_can_sensors
from drivers.sensor_intake import SampleIntake
from drivers.thruster_driver import ThrusterDriver

CHANNEL = os.environ.get("CAN_TEST_CHANNEL", "vcan0")
TIMEOUT_S = 30.0  # for what takes milliseconds natively (Python under emulation is slow)
CAN_EFF_FLAG = 0x80000000
CAN_FRAME = struct.Struct("=IB3x8s")

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not (hasattr(socket, "AF_CAN") and os.path.exists(f"/sys/class/net/{CHANNEL}")),
                       reason=f"needs SocketCAN ({CHANNEL}): tests/test_socketcan_vm.py runs these in a VM"),
]
dronecan = pytest.importorskip("dronecan")
from dronecan.transport import Transfer  # noqa: E402


def dronecan_frames(payload, node: int, tid: int) -> list[tuple[int, bytes]]:
    transfer = Transfer(transfer_id=tid, source_node_id=node, payload=payload, transfer_priority=16)
    return [(f.message_id, bytes(f.bytes)) for f in transfer.to_frames()]


def fix2(lat_deg: float, lon_deg: float, **fields):
    values = dict(latitude_deg_1e8=round(lat_deg * 1e8), longitude_deg_1e8=round(lon_deg * 1e8), status=3, mode=2,
                  sub_mode=1, sats_used=21, covariance=[0.0001, 0.0001, 0.0004, 0.01, 0.01, 0.01], pdop=1.5) | fields
    return dronecan.uavcan.equipment.gnss.Fix2(**values)


def wait_until(predicate, timeout_s: float = TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)  # polls the receive thread's mailboxes, with a deadline
    return True


@pytest.fixture
def path():
    """The daemon's pieces for gnss.source = dronecan and heading.source = dronecan_mag on vcan0."""
    cfg = load_config(overrides=["can.interface=socketcan", f"can.channel={CHANNEL}", "gnss.source=dronecan",
                                 "heading.source=dronecan_mag", "heading.declination_deg=4.5"])
    clock = MonotonicClock()
    mailboxes = {name: Mailbox() for name in ("position", "heading", "yaw_rate")}
    intake = SampleIntake(mailboxes, clock, max_age_s=TIMEOUT_S)
    frame = LocalFrame(cfg.mavlink.origin_lat_deg, cfg.mavlink.origin_lon_deg)
    sensors = open_can_sensors(cfg, frame, intake, clock)
    driver = ThrusterDriver(open_bus(cfg.can, "autopilot"), cfg.can.node_id, cfg.esc.indices, cfg.esc.full_scale_rps,
                            clock, esc_node_ids=cfg.esc.node_ids, on_sensor=sensors.take)
    raw = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    raw.bind((CHANNEL,))
    driver.start()

    def send(frames) -> None:
        for can_id, data in frames:
            raw.send(CAN_FRAME.pack(can_id | CAN_EFF_FLAG, len(data), data.ljust(8, b"\x00")))

    yield cfg, frame, mailboxes, sensors, driver, send
    driver.close()
    raw.close()


def test_dronecan_fix2_and_compass_frames_on_vcan0_become_samples(path):
    cfg, frame, mailboxes, sensors, driver, send = path
    assert type(driver.bus).__name__ == "SocketcanBus"
    lat, lon = frame.to_global(3.0, -4.0)
    send(dronecan_frames(fix2(lat, lon), cfg.gnss.can_node_id, 0))
    # A level compass at magnetic heading 85.5 degrees: true 90 with the 4.5 degree declination.
    psi_m = math.radians(85.5)
    field = [0.14 * math.cos(psi_m), -0.14 * math.sin(psi_m), 0.5]
    send(dronecan_frames(dronecan.uavcan.equipment.ahrs.MagneticFieldStrength2(magnetic_field_ga=field),
                         cfg.heading.can_node_id, 0))
    assert wait_until(lambda: mailboxes["position"].get()[0] is not None and mailboxes["heading"].get()[0] is not None), \
        (sensors.counters(), driver.reassembler.counters)
    position, heading = mailboxes["position"].get()[0], mailboxes["heading"].get()[0]
    assert abs(position.x_n_m - 3.0) < 0.002 and abs(position.y_e_m + 4.0) < 0.002
    assert position.satellites == 21 and abs(position.std_m - 0.01) < 1e-4
    assert abs(math.degrees(heading.psi_rad) - 90.0) < 0.1
    counters = sensors.counters()
    assert counters["connected"] and counters["positions"] == 1 and counters["headings"] == 1
    assert driver.reassembler.counters["decoded"] == 2 and driver.bad_frames == 0


def test_on_vcan0_a_wrong_node_a_bad_latitude_and_a_cut_transfer_are_counted_and_never_a_sample(path):
    cfg, frame, mailboxes, sensors, driver, send = path
    lat, lon = frame.to_global(1.0, 1.0)
    send(dronecan_frames(fix2(lat, lon), 77, 0))                                   # not the receiver's node
    send(dronecan_frames(fix2(95.0, lon), cfg.gnss.can_node_id, 1))               # beyond the pole
    send(dronecan_frames(fix2(lat, lon), cfg.gnss.can_node_id, 2)[:6])             # 6 of 10 frames
    nan_pdop = fix2(lat, lon, pdop=float("nan"))
    send(dronecan_frames(nan_pdop, cfg.gnss.can_node_id, 3))                       # supersedes the cut one
    assert wait_until(lambda: sensors.kinds["fix2_pdop_not_finite"] == 1), (sensors.counters(),
                                                                            driver.reassembler.counters)
    assert sensors.kinds["foreign_fix2"] == 1 and sensors.foreign == {"fix2 from node 77": 1}
    assert sensors.kinds["fix2_latitude_out_of_range"] == 1
    assert driver.reassembler.counters["incomplete"] == 1
    assert mailboxes["position"].get()[0] is None and sensors.kinds["positions"] == 0
    send(dronecan_frames(fix2(lat, lon), cfg.gnss.can_node_id, 4))                 # and then a good one
    assert wait_until(lambda: mailboxes["position"].get()[0] is not None), sensors.counters()


def test_hil_circle_with_the_dronecan_gnss_and_compass_over_vcan0(tmp_path):
    """`simulator run` plays the GNSS/compass module on vcan0 (nodes 40 and 41) beside its ESCs;
    `autopilot run --guidance circle` steers by it. Fixes and headings at 10 Hz: the emulated CPU
    is scarce, and a real module sends 5-10 Hz."""
    from testing.hil_support import Watch, bench_overrides, longest_stall_s, session_for, spawn, stop, value
    from tests.vm.test_vcan import START_TIMEOUT_S, VM_RATES, RawCanMonitor
    from drivers.sensor_link import key

    overrides = bench_overrides(("can.interface=socketcan", f"can.channel={CHANNEL}", *VM_RATES,
                                 "gnss.source=dronecan", "heading.source=dronecan_mag", "heading.mag_std_rad=0.005",
                                 "heading.mount_yaw_deg=30", "sensors.position_rate_hz=10",
                                 "sensors.heading_rate_hz=10"), state_dir=tmp_path / "state")
    report_path = tmp_path / "report.json"
    monitor = RawCanMonitor(CHANNEL)
    simulator_report = tmp_path / "simulator.json"
    simulator = spawn("simulator.cli", ["run", "--report", str(simulator_report)], overrides, tmp_path / "simulator.log")
    session = session_for(value(overrides, "link.sensor_endpoint"), value(overrides, "link.telemetry_endpoint"))
    telemetry = Watch(session, key(value(overrides, "link.vessel_id"), "telemetry"))
    daemon = spawn("autopilot.cli", ["run", "--guidance", "circle", "--report", str(report_path)], overrides,
                   tmp_path / "autopilot.log")

    def logs() -> str:
        return f"last telemetry: {telemetry.samples[-1:]}\n" + "\n".join(
            f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(tmp_path.glob("*.log")))
    try:
        active = telemetry.wait_for(lambda s: s["state"] == "active" and s["armed"] and not s["faults"],
                                    START_TIMEOUT_S)
        assert active is not None, logs()
        # 10 s of circle and 50 more fixes and headings (an emulated plant on a loaded host runs slow).
        first = active["sensor_wire"]

        def sailed(s) -> bool:
            w = s["sensor_wire"]
            return (s["t_s"] >= active["t_s"] + 10.0 and w["positions"] >= first["positions"] + 50
                    and w["headings"] >= first["headings"] + 50)
        later = telemetry.wait_for(sailed, START_TIMEOUT_S)
        assert later is not None and later["state"] == "active" and not later["faults"], logs()
        wire = later["sensor_wire"]
        assert wire["connected"], wire
        assert wire["positions"] == wire["fixes"] and not wire.get("foreign"), wire
        fix2_id = CAN_EFF_FLAG | 16 << 24 | 1063 << 8 | 40
        compass_id = CAN_EFF_FLAG | 16 << 24 | 1002 << 8 | 41
        assert monitor.count(fix2_id) >= 10 * wire["fixes"] and monitor.count(compass_id) >= wire["headings"]
        assert stop(daemon) == 0, logs()
        report = json.loads(report_path.read_text())
        assert report["sensor_source"] == "dronecan" and report["heading_source"] == "dronecan_mag"
        assert report["sensor_samples_rejected"] == {}, report["sensor_samples_rejected"]
        if report["faults"]:
            # As tests/test_sensor_wires_hil.py: only a stalled process explains one. The emulated
            # machine, on a host whose other worker runs tests too, can stop either process for
            # longer than a sensor's timeout; the daemon is then right to stop. Anything else, or a
            # stale sensor without such a stall, is a defect.
            assert stop(simulator, signal.SIGINT) == 0, logs()
            sim = json.loads(simulator_report.read_text())
            stalled_s = max(longest_stall_s(sim), longest_stall_s(report))
            timeout_s = min(sensor_timeouts_s(load_config(None, overrides=overrides)).values())
            explained = all(f["reason"].endswith((": stale", ": no data")) or
                            f["reason"].startswith("estimate: no position accepted") for f in report["faults"])
            # What the next one needs to find the cause: where the frames went, and when.
            where = {"kernel_drops": report["can_rx_kernel_drops"], "bad_frames": report["can_bad_frame_kinds"],
                     "can_sensors": report["can_sensors"], "sim_can_sensors": sim["can_sensors"],
                     "sim_can_send_errors": sim["can_send_errors"], "sailed_until_s": later["t_s"],
                     "softnet": Path("/proc/net/softnet_stat").read_text()}
            assert explained and stalled_s >= timeout_s, (report["faults"], stalled_s, timeout_s, where, logs())
        assert set(report["can_sensors"]) == {"source", "connected", "fixes", "positions", "compass", "headings"}
    finally:
        for process in (daemon, simulator):
            stop(process)
        telemetry.close()
        session.close()
        monitor.close()
