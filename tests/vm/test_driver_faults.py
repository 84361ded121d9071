"""The thruster driver through bus errors like those of a SocketCAN interface going down, on a
stand-in bus (runs anywhere; tests/vm/test_vcan.py does the same on a real vcan0)."""
from __future__ import annotations

import errno
import queue
import threading
import time

import can

from autopilot.runtime.clock import MonotonicClock
from drivers.dronecan_codec import EscStatus, encode_frames
from drivers.thruster_driver import ACTIVE, FAULTED, ThrusterDriver

TIMEOUT_S = 10.0


class FlakyBus(can.BusABC):
    """Hands out queued frames; `fail_next_recv` errors (python-can's or bare OSError) come first,
    and sends fail while `down` is set, as python-can's socketcan does with ENETDOWN."""

    def __init__(self):
        super().__init__(channel="flaky")
        self.rx: queue.Queue = queue.Queue()
        self.recv_errors: queue.Queue = queue.Queue()
        self.errors_raised = threading.Event()
        self.down = False
        self.sent = []

    def _recv_internal(self, timeout):
        try:
            error = self.recv_errors.get_nowait()
        except queue.Empty:
            pass
        else:
            if self.recv_errors.empty():
                self.errors_raised.set()
            raise error
        try:
            return self.rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg, timeout=None):
        if self.down:
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        self.sent.append(msg)


def _status_frames(index: int) -> list[can.Message]:
    status = EscStatus(error_count=0, voltage_v=12.0, current_a=1.0, temperature_k=300.0, rpm=600,
                       power_rating_pct=10, esc_index=index)
    return [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in encode_frames(status, 20 + index, 0)]


def test_send_failures_fault_the_driver_until_the_bus_takes_a_frame_again():
    bus = FlakyBus()
    driver = ThrusterDriver(bus, 10, (0, 1, 2, 3), 100.0, MonotonicClock(), esc_node_ids=(20, 21, 22, 23))
    assert driver.send([1.0] * 4) and driver.state == ACTIVE
    bus.down = True
    assert not driver.send([1.0] * 4) and not driver.send([1.0] * 4)
    assert driver.state == FAULTED and driver.send_errors == 2 and "Network is down" in driver.last_send_error
    bus.down = False
    assert driver.send([0.0] * 4) and driver.state == ACTIVE
    assert driver.frames_tx == len(bus.sent) == 2
    driver.close()


def test_the_receive_thread_survives_errors_from_a_downed_interface():
    bus = FlakyBus()
    driver = ThrusterDriver(bus, 10, (0, 1, 2, 3), 100.0, MonotonicClock(), esc_node_ids=(20, 21, 22, 23))
    for error in (can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN),
                  OSError(errno.ENETDOWN, "Network is down"), can.CanOperationError("Failed to receive")):
        bus.recv_errors.put(error)
    driver.start()
    try:
        assert bus.errors_raised.wait(TIMEOUT_S)
        for frame in _status_frames(2):  # the bus is back: the same thread still decodes
            bus.rx.put(frame)
        deadline, idle = time.monotonic() + TIMEOUT_S, threading.Event()
        while driver.esc_status[2].get()[0] is None and time.monotonic() < deadline:
            idle.wait(0.01)  # polling the mailbox the receive thread fills
        status, _ = driver.esc_status[2].get()
        assert status is not None and status.esc_index == 2 and status.rpm == 600
        assert driver.recv_errors == 3 and driver.frames_rx == 3 and driver._rx_thread.is_alive()
    finally:
        driver.close()


def test_a_receive_error_after_a_failed_send_does_not_become_the_send_faults_text():
    """Seen in the VM: the interface went down, a send failed, then the receive thread's read got
    its ENETDOWN; the daemon's fault read one shared last_error and said "send failed: Error
    receiving"."""
    bus = FlakyBus()
    driver = ThrusterDriver(bus, 10, (0, 1, 2, 3), 100.0, MonotonicClock(), esc_node_ids=(20, 21, 22, 23))
    bus.down = True
    assert not driver.send([1.0] * 4)
    bus.recv_errors.put(can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN))
    driver.start()
    try:
        assert bus.errors_raised.wait(TIMEOUT_S)
        deadline, idle = time.monotonic() + TIMEOUT_S, threading.Event()
        while driver.recv_errors == 0 and time.monotonic() < deadline:
            idle.wait(0.01)  # until the receive thread has counted it
        assert driver.recv_errors == 1 and driver.last_recv_error.startswith("Error receiving")
        assert driver.last_send_error.startswith("Failed to transmit: Network is down")
    finally:
        driver.close()
