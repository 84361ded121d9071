"""The SocketCAN receive buffer, on a UDP socket: this host's kernel has no AF_CAN, and the option is
the socket layer's, not CAN's (the VM test checks it on vcan0's socket)."""
from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from autopilot.config import load_config
from drivers.can_bus import enlarge_receive_buffer, open_bus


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
