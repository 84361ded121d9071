"""The in-process CAN bus's receive queues are told apart by identity: python-can's VirtualBus
removes its own from the channel's list with ==, and two empty deques are equal."""
from __future__ import annotations

import can

from simulator.inprocess import InProcessBus


def test_a_bus_shut_down_beside_another_removes_its_own_queue():
    a, b = InProcessBus("identity-check"), InProcessBus("identity-check")
    b.shutdown()  # both queues empty: b must take its own out of the channel, not a's
    a.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=True))  # nobody left to receive it
    assert a.queue in a.channel and len(a.channel) == 1 and len(a.queue) == 0
    a.shutdown()
