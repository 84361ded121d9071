"""Synthetic vessels for the router-alone benchmark: `python -m benchmarks.fleet_synthetic ROUTER
USER PASSWORD DURATION_S ID...`. Each vessel publishes what a simulator and a daemon put through
the router, at their real rates (position, heading and yaw rate at 100 Hz, truth at 50 Hz,
telemetry at 10 Hz, JSON of their real sizes) and subscribes to its own sensors as its daemon
would. All vessels of one process share its session (one process per user is what the ACL knows).
Prints one JSON line: samples sent and own sensor samples received."""
from __future__ import annotations

import json
import sys
import time

import zenoh

from drivers.zenoh_session import Security, zenoh_config

RATE_HZ = 100.0


def main(argv: list[str]) -> int:
    router, user, password, duration_s, *ids = argv
    session = zenoh.open(zenoh_config(connect=[router], mode="client", security=Security(user=user, password=password)))
    received = [0]

    def on_sample(_sample) -> None:
        received[0] += 1

    subs = [session.declare_subscriber(f"vessel/{v}/sensors/**", on_sample) for v in ids]
    pubs = {v: {topic: session.declare_publisher(f"vessel/{v}/{topic}") for topic in
                ("sensors/position", "sensors/heading", "sensors/yaw_rate", "truth", "telemetry")} for v in ids}
    telemetry = json.dumps({"t_s": 0.0, "state": "active", "eta": [1.0, 2.0, 3.0], "eta_d": [1.0, 2.0, 3.0],
                            "n_cmd_rps": [1.0] * 4, "faults": [], "mode": "AUTO", "armed": True, "pad": "x" * 700})
    sent, tick, period_s = 0, 0, 1.0 / RATE_HZ
    t0 = next_s = time.monotonic()
    while time.monotonic() - t0 < float(duration_s):
        now = time.monotonic()
        for v, p in pubs.items():
            p["sensors/position"].put(json.dumps({"t_s": now, "x_n_m": 1.0, "y_e_m": 2.0, "std_m": 0.01}))
            p["sensors/heading"].put(json.dumps({"t_s": now, "psi_rad": 0.5}))
            p["sensors/yaw_rate"].put(json.dumps({"t_s": now, "r_radps": 0.01}))
            sent += 3
            if tick % 2 == 0:
                p["truth"].put(json.dumps({"t_s": now, "eta": [1.0, 2.0, 0.5], "nu": [0.1, 0.0, 0.0], "n_rps": [1.0] * 4}))
                sent += 1
            if tick % 10 == 0:
                p["telemetry"].put(telemetry)
                sent += 1
        tick += 1
        next_s += period_s
        time.sleep(max(0.0, next_s - time.monotonic()))
    time.sleep(0.5)  # the last samples' way back
    print(json.dumps({"sent": sent, "received_own": received[0], "vessels": len(ids),
                      "wall_s": time.monotonic() - t0}), flush=True)
    for s in subs:
        s.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
