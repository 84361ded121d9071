"""Open the CAN bus config names. Every backend is a python-can Bus; only config differs.

    socketcan  the vessel's can0 or a bench's vcan0 (Linux SocketCAN)
    virtual    python-can's in-process bus (unit tests)
    zenoh      frames carried over Zenoh between processes (hardware-in-the-loop on one
               machine, where this kernel has no SocketCAN): drivers/zenoh_can.py
"""
from __future__ import annotations

import socket
import struct

import can

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux's values; Python 3.11 names neither
SO_MEMINFO = 55
SK_MEMINFO = struct.Struct("9I")  # the socket's memory counters (linux/sock_diag.h); the last: drops

ROLES = ("autopilot", "simulator")


def open_bus(can_cfg, role: str) -> can.BusABC:
    """The bus for the autopilot or for the simulator's ESCs.

    Over zenoh the autopilot listens and every other node (simulated ESCs, a bus monitor)
    connects to it: Zenoh peers do not relay, so the node whose frames everyone must see is
    the one they all link to, as every node on a real bus hears the autopilot.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if can_cfg.interface == "zenoh":
        endpoints = {"listen" if role == "autopilot" else "connect": [can_cfg.zenoh_endpoint]}
        return can.Bus(interface="zenoh", channel=can_cfg.channel, **endpoints)
    if can_cfg.interface == "virtual":
        return can.Bus(interface="virtual", channel=can_cfg.channel, receive_own_messages=False)
    try:
        bus = can.Bus(interface="socketcan", channel=can_cfg.channel)
    except OSError as exc:  # no such interface, or no SocketCAN in this kernel: say which bus
        raise OSError(exc.errno, f"can: cannot open SocketCAN channel {can_cfg.channel!r} "
                                 f"(can.interface = socketcan): {exc.strerror or exc}") from exc
    enlarge_receive_buffer(bus.socket, can_cfg.rx_buffer_bytes)
    return bus


def enlarge_receive_buffer(sock: socket.socket, size_bytes: int) -> int:
    """Ask for size_bytes of receive buffer; returns what the kernel granted (it doubles the request
    for its bookkeeping). A full buffer drops every frame that arrives, and one lost frame spoils a
    whole multi-frame transfer (a GNSS Fix2 takes ten frames or more): a stall of the process longer than the
    kernel's default buffer lasts must delay frames, not lose them. Only root may exceed
    net.core.rmem_max (SO_RCVBUFFORCE); anyone else gets at most that."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size_bytes)
    except OSError:  # EPERM without CAP_NET_ADMIN
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size_bytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def receive_drops(sock: socket.socket) -> int | None:
    """What the kernel dropped for this socket because its receive buffer was full (sk_drops), or
    None where the kernel does not say (not Linux, a closed socket)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, SK_MEMINFO.size)
    except OSError:
        return None
    return SK_MEMINFO.unpack(raw)[8] if len(raw) == SK_MEMINFO.size else None


def kernel_drops(bus: can.BusABC) -> int | None:
    """Frames SocketCAN dropped before the daemon read them: a process too slow or stalled for its
    receive buffer (can.rx_buffer_bytes). None on the other interfaces, which queue in-process."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", None):
        return None
    return receive_drops(sock)
