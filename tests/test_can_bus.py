"""The SocketCAN receive buffer and the kernel's count of what it dropped, on UDP sockets: this
host's kernel has no AF_CAN, and both options are the socket layer's, not CAN's (the VM tests
read them on vcan0's sockets)."""
from __future__ import annotations

import os
import socket
from pathlib import Path

import can
import pytest

from autopilot.config import load_config
from drivers.can_bus import (
    enlarge_receive_buffer,
    kernel_drops,
    open_bus,
    receive_drops,
)


def test_the_receive_buffer_is_what_the_config_asks_or_the_unprivileged_cap():
    request = load_config().can.rx_buffer_bytes
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        default = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = enlarge_receive_buffer(sock, request)
        # The kernel doubles a request for its bookkeeping; without CAP_NET_ADMIN it caps it first.
        assert granted == 2 * (request if os.geteuid() == 0 else min(request, rmem_max))
        assert granted > default


def test_an_unknown_role_is_refused():
    with pytest.raises(ValueError, match="role must be one of"):
        open_bus(load_config().can, "bridge")


def test_the_kernels_drops_are_what_a_full_receive_buffer_refused():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a few datagrams' worth
        rx.bind(("127.0.0.1", 0))
        assert receive_drops(rx) == 0
        sent = 200
        for i in range(sent):
            tx.sendto(i.to_bytes(2, "big") * 500, rx.getsockname())  # loopback: queued or dropped, at once
        rx.setblocking(False)
        received = 0
        while True:
            try:
                rx.recv(2048)
            except BlockingIOError:
                break
            received += 1
        assert 0 < received < sent and receive_drops(rx) == sent - received


def test_only_socketcan_reports_kernel_drops():
    bus = can.Bus(interface="virtual", channel="test-can-bus-drops")
    try:
        assert kernel_drops(bus) is None
    finally:
        bus.shutdown()
    closed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closed.close()
    assert receive_drops(closed) is None
