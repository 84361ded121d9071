"""Bad sensor samples on the real wire: the daemon and simulator as processes, the test as a second
source publishing beside the simulator's receiver, as the defects were first reproduced."""
from __future__ import annotations

import json
import math
import threading
import time

import pytest
import zenoh
from pymavlink import mavutil

from drivers.sensor_link import encode, sensor_key
from drivers.zenoh_session import wait_for_subscribers
from testing.hil_support import START_TIMEOUT_S, Bench, stop, value

pytestmark = pytest.mark.hil


class _StatusTexts:
    """Every STATUSTEXT the daemon sends to its ground-station port."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
            if msg is not None:
                self.texts.append(msg.text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


def _max_displacement(bench, start: dict, after: int) -> float:
    x0, y0 = start["eta"][:2]
    return max(math.hypot(s["eta"][0] - x0, s["eta"][1] - y0) for s in bench.truth.samples[after:])


def test_bad_samples_are_rejected_by_kind_and_the_vessel_holds_its_station(tmp_path):
    report = tmp_path / "report.json"
    bench = Bench(tmp_path, guidance="station_keeping", daemon_args=["--report", str(report)],
                  extra=["current.velocity_mps=[0.05, 0.05]"])
    port = int(value(bench.overrides, "mavlink.endpoints").split(":")[-1].rstrip('"]'))
    texts = _StatusTexts(port)
    try:
        bench.wait_active()
        # BLOCK: the transport must not drop what the test counts (its default drops under congestion).
        position, heading, yaw_rate = (
            bench.session.declare_publisher(sensor_key(bench.vessel, topic), congestion_control=zenoh.CongestionControl.BLOCK)
            for topic in ("position", "heading", "yaw_rate"))
        for publisher in (position, heading, yaw_rate):
            assert wait_for_subscribers(publisher, START_TIMEOUT_S)
        assert bench.truth.wait_for(lambda s: True, START_TIMEOUT_S) is not None
        mark = bench.truth.count()
        start = bench.truth.samples[mark - 1]

        def truth_xy():
            return bench.truth.samples[-1]["eta"][:2]

        def put(pub, **fields):
            pub.put(encode(fields))

        # 1. Ten samples stamped an hour ahead, twenty whose stamps jump +-5 s, ten from 1e6 s ago.
        for k in range(10):
            x, y = truth_xy()
            put(position, t_s=time.monotonic() + 3600.0, x_n_m=x + 3.0, y_e_m=y - 3.0)
            put(heading, t_s=time.monotonic() + 3600.0, psi_rad=0.0)
        for k in range(20):
            x, y = truth_xy()
            put(position, t_s=time.monotonic() + (5.0 if k % 2 else -5.0), x_n_m=x + 2.0, y_e_m=y)
        for k in range(10):
            put(position, t_s=time.monotonic() - 1e6, x_n_m=0.0, y_e_m=0.0)
        # 2. NaN and inf in every field of every sensor.
        for bad in (math.nan, math.inf, -math.inf):
            now = time.monotonic()
            put(position, t_s=now, x_n_m=bad, y_e_m=0.0)
            put(position, t_s=now, x_n_m=0.0, y_e_m=bad)
            put(position, t_s=bad, x_n_m=0.0, y_e_m=0.0)
            put(heading, t_s=now, psi_rad=bad)
            put(heading, t_s=bad, psi_rad=0.0)
            put(yaw_rate, t_s=now, r_radps=bad)
        # 3. Oversize: a padded 10 MB sample and a 2.5-million-number array, twice each.
        padded = b'{"t_s": %f, "x_n_m": 0.0, "y_e_m": 0.0, "pad": "' % time.monotonic() + b"x" * 10_000_000 + b'"}'
        array = encode({"t_s": time.monotonic(), "x_n_m": 0.0, "y_e_m": [0.0] * 2_500_000})
        for payload in (padded, array, padded, array):
            position.put(payload)
        # 4. A glitch beside the true fixes: 100 m off for 1 s at about 50 Hz, then 1 km for 4 s.
        for offset_m, duration_s in ((100.0, 1.0), (1000.0, 4.0)):
            end = time.monotonic() + duration_s
            while time.monotonic() < end:
                x, y = truth_xy()
                put(position, t_s=time.monotonic(), x_n_m=x + offset_m, y_e_m=y + offset_m)
                time.sleep(0.02)  # the rate of this broken source, not a wait for the daemon

        # The gate sees only the newest sample of each tick: how many of the ~250 glitch samples
        # reach it depends on how they interleave with the simulator's true fixes (39 in a loaded
        # full suite). That the glitch was never believed is the displacement check below.
        seen = bench.telemetry.wait_for(
            lambda s: (s["sensor_samples_rejected"].get("position", {}).get("stamped in the future", 0) >= 10
                       and s["sensor_samples_rejected"]["position"].get("too old", 0) >= 10
                       and s["sensor_samples_rejected"]["position"].get("oversize", 0) >= 4
                       and s["estimator"]["position"]["rejected"] >= 10), 30.0, after=0)
        last = bench.telemetry.samples[-1]
        assert seen is not None, f"{last['sensor_samples_rejected']} {last['estimator']['position']} {last['state']}"
        rejected = seen["sensor_samples_rejected"]
        assert rejected["position"].get("not finite", 0) >= 6 and rejected["heading"].get("not finite", 0) >= 3
        assert rejected["heading"].get("stamped in the future", 0) >= 10 and rejected["yaw_rate"]["not finite"] >= 3
        # The +5 s half is from the future; the -5 s half is too old.
        assert rejected["position"]["stamped in the future"] >= 20 and rejected["position"]["too old"] >= 20
        assert seen["sensor_samples_malformed"] >= 3  # a NaN stamp is not a sample at all

        glitch_end_s = time.monotonic()  # the daemon's clock too: CLOCK_MONOTONIC of this host
        after = bench.telemetry.wait_for(lambda s: s["t_s"] > glitch_end_s + 2.0, 10.0, after=bench.telemetry.count())
        assert after["state"] == "active" and after["armed"] and not after["faults"]
        assert after["estimator"]["position"]["glitch_episodes"] >= 1 and not after["estimator"]["position"]["glitch"], after["estimator"]
        assert _max_displacement(bench, start, mark) < 0.5
        assert any(t.startswith("EKF: position glitch") for t in texts.texts), texts.texts
        assert stop(bench.daemon) == 0
        summary = json.loads(report.read_text())
        assert summary["sensor_to_command_ms_p99"] < 1000.0  # old stamps once made this 1e9 ms
        assert [e["kind"] for e in summary["estimator_events"]].count("reset") == 0
        assert summary["state"] == "active" and not summary["faults"]
    finally:
        texts.close()
        bench.close()
