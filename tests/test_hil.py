"""Hardware-in-the-loop: `simulator run` and `autopilot run` as real, separate processes on
loopback, over Zenoh sensors and the Zenoh CAN transport, with DroneCAN frames on the wire."""
from __future__ import annotations

import math
import signal
import time

import can
import pytest

from autopilot.guidance.legs import Arc
from drivers.dronecan_codec import DATA_TYPE_IDS, RawCommand, TransferReassembler, encode_frames
from drivers.sensor_link import sensor_key
from drivers.zenoh_session import wait_for_subscribers
from testing.hil_support import START_TIMEOUT_S, Bench, SensorSource, stop

pytestmark = pytest.mark.hil

ESC_TIMEOUT_S = 0.5


@pytest.fixture
def bench(tmp_path):
    rig = Bench(tmp_path)
    yield rig
    rig.close()


def raw_commands(frames) -> list[tuple[float, tuple[int, ...]]]:
    reassembler = TransferReassembler()
    out = []
    for t, msg in frames:
        decoded = reassembler.feed(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, t)
        if decoded is not None and isinstance(decoded.message, RawCommand):
            out.append((t, decoded.message.cmd))
    return out


def test_the_bench_tracks_the_circle_and_stops_cleanly(bench):
    start = bench.wait_active()
    t0 = start["guidance_t0_s"]
    guidance = Arc.circle(radius_m=10.0, speed_mps=0.2)
    assert bench.truth.wait_for(lambda s: s["t_s"] >= t0 + 20.0, 60.0) is not None, bench.logs()
    errors = []
    for s in bench.truth.samples:
        if t0 + 5.0 <= s["t_s"] <= t0 + 20.0:
            ref = guidance.reference(s["t_s"] - t0).eta_d
            errors.append(math.hypot(s["eta"][0] - ref[0], s["eta"][1] - ref[1]))
    # In-process the same 20 s stay within about 0.3 m after the first seconds of learning.
    assert errors and max(errors) < 1.0 and sum(errors) / len(errors) < 0.3
    commands = raw_commands(bench.monitor.drain())
    assert len(commands) > 1000 and any(any(c) for _, c in commands)
    assert stop(bench.daemon, signal.SIGINT) == 0
    last = raw_commands(bench.monitor.drain())
    assert last and last[-1][1] == (0, 0, 0, 0), "SIGINT must leave the thrusters commanded to zero"


def test_killing_the_simulator_faults_the_daemon_with_zero_commands(bench):
    bench.wait_active()
    bench.simulator.kill()
    killed_s = time.monotonic()
    fault = bench.telemetry.wait_for(lambda s: s["state"] == "fault", 10.0, after=bench.telemetry.count())
    assert fault is not None, bench.logs()
    assert fault["t_s"] - killed_s < 1.0
    assert any("stale" in f for f in fault["faults"])
    bench.monitor.drain()  # commands sent before the fault was declared
    later = bench.telemetry.wait_for(lambda s: s["t_s"] > fault["t_s"] + 0.5, 10.0, after=bench.telemetry.count())
    assert later is not None and later["state"] == "fault"
    commands = raw_commands(bench.monitor.drain())
    assert len(commands) >= 20 and all(c == (0, 0, 0, 0) for _, c in commands)


def test_killing_the_daemon_stops_the_simulated_thrusters_within_the_esc_timeout(bench):
    bench.wait_active()
    assert bench.truth.wait_for(lambda s: any(abs(n) > 1.0 for n in s["n_rps"]), 30.0) is not None
    bench.daemon.kill()
    killed_s = time.monotonic()
    stopped = bench.truth.wait_for(lambda s: s["esc_timed_out"], 10.0, after=bench.truth.count())
    assert stopped is not None, bench.logs()
    assert all(n == 0.0 for n in stopped["n_rps"])
    # Measured on the simulator's own clock: the ESCs cut out at the timeout, not later.
    assert ESC_TIMEOUT_S < stopped["esc_cut_after_s"] <= ESC_TIMEOUT_S + 0.1
    assert stopped["t_s"] - killed_s < ESC_TIMEOUT_S + 1.0


def test_garbage_on_the_bus_and_the_sensor_topics_is_counted_not_fatal(bench):
    bench.wait_active()
    publisher = bench.session.declare_publisher(sensor_key(bench.vessel, "position"))
    assert wait_for_subscribers(publisher, START_TIMEOUT_S)
    garbage = [b"not json", b"\xff\xfe", b"[1, 2]", b'{"t_s": 1.0}', b'{"t_s": "x", "x_n_m": 1, "y_e_m": 2}',
               b'{"t_s": true, "x_n_m": 1, "y_e_m": 2}']
    for payload in garbage:
        publisher.put(payload)
    bus = bench.monitor.bus
    node_status_id = (16 << 24) | (DATA_TYPE_IDS["NodeStatus"] << 8) | 50
    esc_status_start = encode_frames(_esc_status(), 51, 0)[0]
    bad_frames = [
        can.Message(arbitration_id=(16 << 24) | (1234 << 8) | 50, data=b"\x01\x02\xc0"),  # unknown type
        can.Message(arbitration_id=node_status_id, data=b"\x01\x02\xc0"),  # NodeStatus too short
        can.Message(arbitration_id=esc_status_start[0], data=esc_status_start[1]),  # transfer never finished
        can.Message(arbitration_id=0x123, data=b"\x00", is_extended_id=False),  # not DroneCAN at all
        can.Message(arbitration_id=node_status_id, data=b""),  # empty
    ]
    for msg in bad_frames:
        msg.is_extended_id = msg.arbitration_id > 0x7FF
        bus.send(msg)
    seen = bench.telemetry.wait_for(lambda s: s["sensor_samples_malformed"] >= len(garbage) and s["can_bad_frames"] >= 4,
                                    20.0)
    assert seen is not None, (bench.telemetry.samples[-1:], bench.logs())
    assert seen["state"] == "active" and bench.daemon.poll() is None
    after = bench.telemetry.wait_for(lambda s: s["t_s"] > seen["t_s"] + 1.0, 10.0, after=bench.telemetry.count())
    assert after["state"] == "active" and any(n != 0 for n in after["n_cmd_rps"])


def _esc_status():
    from drivers.dronecan_codec import EscStatus

    return EscStatus(error_count=0, voltage_v=12.0, current_a=1.0, temperature_k=300.0, rpm=600,
                     power_rating_pct=10, esc_index=0)


def test_a_nan_sample_stops_the_thrusters_until_fresh_data_returns(tmp_path):
    rig = Bench(tmp_path, guidance="station_keeping", with_simulator=False)
    source = SensorSource(rig.session, rig.vessel)
    try:
        assert wait_for_subscribers(source.position, START_TIMEOUT_S)
        source.thread.start()
        rig.wait_active()
        source.nan.set()
        fault = rig.telemetry.wait_for(lambda s: s["state"] == "fault", 10.0, after=rig.telemetry.count())
        assert fault is not None and "position: not finite" in fault["faults"]
        rig.monitor.drain()
        held = rig.telemetry.wait_for(lambda s: s["t_s"] > fault["t_s"] + 0.5, 10.0, after=rig.telemetry.count())
        assert held["state"] == "fault"
        commands = raw_commands(rig.monitor.drain())
        assert commands and all(c == (0, 0, 0, 0) for _, c in commands)
        source.nan.clear()
        back = rig.telemetry.wait_for(lambda s: s["state"] == "active", 10.0, after=rig.telemetry.count())
        assert back is not None
        # No simulator, so no ESC answers: reported, while the daemon keeps controlling.
        assert any("silent" in w for w in back["warnings"])
    finally:
        source.done.set()
        rig.close()


def test_systemd_readiness_watchdog_and_sigterm(tmp_path):
    import socket as socketlib

    notify_path = tmp_path / "notify.sock"
    listener = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_DGRAM)
    listener.bind(str(notify_path))
    listener.settimeout(START_TIMEOUT_S)
    rig = Bench(tmp_path, guidance="station_keeping", with_simulator=False,
                daemon_env={"NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": "400000"})
    source = SensorSource(rig.session, rig.vessel)
    try:
        assert wait_for_subscribers(source.position, START_TIMEOUT_S)
        source.thread.start()
        messages = []
        while not ("READY=1" in " ".join(messages) and sum("WATCHDOG=1" in m for m in messages) >= 3):
            messages.append(listener.recv(4096).decode())
        assert stop(rig.daemon, signal.SIGTERM) == 0
        listener.settimeout(5.0)
        rest = []
        try:
            while not any("STOPPING=1" in m for m in rest):
                rest.append(listener.recv(4096).decode())
        except OSError:  # timeout: the daemon never said it was stopping
            pass
        assert any("STOPPING=1" in m for m in rest), rest
        commands = raw_commands(rig.monitor.drain())
        assert commands[-1][1] == (0, 0, 0, 0)
    finally:
        source.done.set()
        rig.close()
        listener.close()
