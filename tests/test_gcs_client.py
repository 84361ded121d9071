"""The ground station's own side of the link: it reads everything its vehicle sends. The
receive budget guards a vehicle against floods; a ground station that budgeted its vehicle
dropped the replies that came behind a burst of telemetry (LOG_DATA, in the flight-log HIL
test under load)."""
from __future__ import annotations

import threading

import pytest
from pymavlink import mavutil

from autopilot.mavlink.link import RxBudget
from autopilot.mavlink.link import mavlink as mv
from autopilot.offline.gcs_client import GroundClient
from testing.hil_support import free_udp_port

pytestmark = pytest.mark.unit
BURST = 1200  # datagrams: three times a vehicle-side budget's two-second burst (2 x 200)


def test_a_ground_station_drops_none_of_a_burst_from_its_vehicle():
    port = free_udp_port()
    client = GroundClient(f"udpin:127.0.0.1:{port}")
    vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    done = threading.Event()

    def send() -> None:
        # Until the client has read past where a budget would cut in (the kernel may drop some
        # while it is slow to read), then the answer.
        for _ in range(50 * BURST):
            if client.link.counters.messages_rx >= BURST or done.is_set():
                break
            vehicle.mav.heartbeat_send(mv.MAV_TYPE_SURFACE_BOAT, mv.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        while not done.wait(0.05):  # the answer after the burst, until it is read
            vehicle.mav.statustext_send(mv.MAV_SEVERITY_INFO, b"after the burst")

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        got = client.recv({"STATUSTEXT"}, 30.0, lambda m: m.text == "after the burst")
        assert got is not None
        assert client.link.counters.rx_over_budget == 0
        assert client.link.counters.messages_rx > BURST > 2 * RxBudget().peer_per_s
    finally:
        done.set()
        sender.join(10.0)
        vehicle.close()
        client.close()
