"""Hardware-in-the-loop through the sensors' real wires: the simulator speaks NMEA 0183 on a
pseudo-terminal or over UDP, u-blox UBX on a pseudo-terminal, MAVLink ODOMETRY as a motion-capture
system does, or DroneCAN Fix2 and MagneticFieldStrength2 on the thruster bus, and the daemon parses
it (pyserial, pynmea2, pyubx2, pymavlink, its own DroneCAN codec), both as processes."""
from __future__ import annotations

import json
import math
import signal

import pytest

from autopilot.config import load_config
from autopilot.guidance.legs import Arc
from drivers.sensor_sources import sensor_timeouts_s
from testing.hil_support import Bench, free_udp_port, longest_stall_s, stop

pytestmark = pytest.mark.hil

# The simulator's fixes claim HDOP 0.6; this UERE makes that the 1 cm the Zenoh path assumes.
UERE = "gnss.uere_m=0.0167"
# Tracking is judged from 5 s (settled) to END_S after the circle starts: 700 fixes through the
# wire at 100 Hz, and seven wires of real time in the suite.
END_S = 12.0
# What of a sensor's output may still be on its wire, queued or being parsed, at an instant.
ALLOWED_LAG_S = 0.25


def made_by(truth: list[dict], t_s: float, kind: str) -> int:
    """How many positions or headings the simulator's sensors had made at t_s (its truth stream)."""
    return max((s[f"{kind}_made"] for s in truth if s["t_s"] <= t_s), default=0)


def _cases(tmp_path):
    """case -> (gnss.source, heading.source, the rest of its settings)."""
    pty = f"gnss.device={tmp_path / 'gnss.pty'}"
    mocap_port = free_udp_port()
    # A compass 12 degrees to port with offsets and a 4.5 degree declination: the simulator adds
    # what the daemon is told to remove, so a wrong sign anywhere shows as a heading error.
    compass = ["heading.mag_std_rad=0.005", "heading.declination_deg=4.5", "heading.mount_yaw_deg=-12",
               "heading.hard_iron_ga=[0.05, -0.03, 0.1]"]
    return {"nmea_serial": ("nmea_serial", "nmea", [pty, UERE]),
            "nmea_udp": ("nmea_udp", "nmea", [f"gnss.udp_port={free_udp_port()}", UERE]),
            "ubx_serial": ("ubx_serial", "ubx", [pty]),
            "mavlink": ("mavlink", "mavlink", [f"simulator.odometry_to=127.0.0.1:{mocap_port}",
                                               f'mavlink.endpoints=["udpin:127.0.0.1:{mocap_port}", '
                                               f'"udpout:127.0.0.1:{free_udp_port()}"]']),
            "dronecan": ("dronecan", "dronecan_mag", compass),
            "dronecan_ahrs": ("dronecan", "dronecan_ahrs", ["heading.mount_yaw_deg=90"]),
            # A CAN compass beside a serial receiver: the heading is not on the gnss wire.
            "nmea_serial+dronecan_mag": ("nmea_serial", "dronecan_mag", [pty, UERE, *compass])}


@pytest.mark.parametrize("case", ["nmea_serial", "nmea_udp", "ubx_serial", "mavlink", "dronecan", "dronecan_ahrs",
                                  "nmea_serial+dronecan_mag"])
def test_the_circle_over_a_sensor_wire(tmp_path, case):
    source, heading_source, settings = _cases(tmp_path)[case]
    # What is tested is each wire's parsing and the tracking through it; staleness has tests of its
    # own (tests/test_integrity*.py). A longer sensor timeout than the default 0.5 s keeps a bench
    # hiccup out of it: in a full suite on two busy cores a pseudo-terminal once delivered nothing
    # for 0.5 s while both loops ran on time (its next read held a burst of superseded frames).
    extra = [f"gnss.source={source}", f"heading.source={heading_source}", "failsafe.sensor_timeout_s=1.5", *settings]
    report = tmp_path / "report.json"
    bench = Bench(tmp_path, guidance="circle", extra=extra, daemon_args=["--report", str(report)])
    try:
        start = bench.wait_active()
        t0 = start["guidance_t0_s"]
        guidance = Arc.circle(radius_m=10.0, speed_mps=0.2)
        assert bench.truth.wait_for(lambda s: s["t_s"] >= t0 + END_S, 60.0) is not None, bench.logs()
        errors = [math.hypot(s["eta"][0] - guidance.reference(s["t_s"] - t0).eta_d[0],
                             s["eta"][1] - guidance.reference(s["t_s"] - t0).eta_d[1])
                  for s in bench.truth.samples if t0 + 5.0 <= s["t_s"] <= t0 + END_S]
        assert errors and max(errors) < 1.0 and sum(errors) / len(errors) < 0.3  # as over Zenoh
        # The daemon's heading against the truth at the nearest instant: a sign or offset wrong on
        # the wire (a compass mounted 12 degrees off: 0.21 rad) would show here.
        truth = [(s["t_s"], s["eta"][2]) for s in bench.truth.samples if t0 + 5.0 <= s["t_s"] <= t0 + END_S]
        heading_errors = sorted(abs(math.remainder(seen["eta"][2] - min(truth, key=lambda p: abs(p[0] - seen["t_s"]))[1],
                                                   2 * math.pi))
                                for seen in bench.telemetry.samples
                                if seen["eta"] is not None and t0 + 5.0 <= seen["t_s"] <= t0 + END_S)
        assert heading_errors and heading_errors[len(heading_errors) // 2] < 0.02, heading_errors[-5:]
        assert stop(bench.daemon, signal.SIGINT) == 0
        summary = json.loads(report.read_text())
        simulator = bench.stop_simulator()
        assert summary["sensor_source"] == source and summary["heading_source"] == heading_source
        wire = summary["sensor_wire"]
        heading_wire = summary["can_sensors"] if heading_source.startswith("dronecan") else wire
        assert wire.get("connected", True) and heading_wire.get("connected", True), (wire, heading_wire)
        assert not wire.get("bad_checksum") and not wire.get("unparseable"), wire
        # Over the judged window the wire carried every fix and heading the simulator made, and
        # each once: its truth stream counts what left its sensors. A starved simulator skips
        # ticks and makes nothing in them (548 of 2543 in one suite run), so its count, not the
        # rate, is the yardstick. What may be in flight at the window's ends is allowed:
        # ALLOWED_LAG_S and any stall of either process, at the sensor's rate.
        cfg = load_config(None, overrides=bench.overrides)
        window = [seen for seen in bench.telemetry.samples if t0 + 5.0 <= seen["t_s"] <= t0 + END_S]
        first, last = window[0], window[-1]
        lag_s = ALLOWED_LAG_S + max(longest_stall_s(simulator), longest_stall_s(summary))
        heading_key = "can_sensors" if heading_source.startswith("dronecan") else "sensor_wire"
        for key, kind, rate_hz in (("sensor_wire", "positions", cfg.sensors.position_rate_hz),
                                   (heading_key, "headings", cfg.sensors.heading_rate_hz)):
            received = last[key][kind] - first[key][kind]
            made = made_by(bench.truth.samples, last["t_s"], kind) - made_by(bench.truth.samples, first["t_s"], kind)
            assert made > 0 and abs(received - made) <= lag_s * rate_hz, (kind, received, made, lag_s, last[key])
        if summary["faults"]:
            # Only a stalled process may explain one: on a starved machine a simulator (or daemon)
            # that did not run for longer than a sensor's timeout leaves it stale, and the daemon
            # is right to stop. Anything else, or a stale sensor without such a stall, is a defect.
            stalled_s = max(longest_stall_s(simulator), longest_stall_s(summary))
            timeout_s = min(sensor_timeouts_s(cfg).values())
            assert all(f["reason"].endswith((": stale", ": no data")) for f in summary["faults"]), summary["faults"]
            assert stalled_s >= timeout_s, (summary["faults"], stalled_s, timeout_s)
        if "dronecan" in case:  # nothing counted and ignored: every Fix2 and compass reading was good
            kinds = set(summary["can_sensors"]) - {"source", "connected"}
            assert kinds == ({"fixes", "positions"} if source == "dronecan" else set()) | (
                {"compass", "headings"} if heading_source == "dronecan_mag" else {"solutions", "headings"}), kinds
            # (The CAN sensors' own: a daemon that comes up before the simulator has made its
            # pseudo-terminal counts that receiver disconnected until it opens, 1 s later.)
            on_can = {"position"} if source == "dronecan" else set()
            on_can |= {"heading"} if heading_source.startswith("dronecan") else set()
            rejected = {k: v for k, v in summary["sensor_samples_rejected"].items() if k in on_can}
            assert rejected == {}, summary["sensor_samples_rejected"]
    finally:
        bench.close()
