"""python-can interface ``zenoh``: CAN frames carried over Zenoh between processes.

    bus = can.Bus(interface="zenoh", channel="hil0",
                  listen=["tcp/127.0.0.1:7447"],   # or connect=[...]
                  receive_own_messages=False)

Every frame is one Zenoh put on key expression ``can/{channel}/frames``.
Wire format (little endian, ``struct`` ``<BBBxII`` header + data; 20 bytes
for a classic 8-byte frame)::

    offset size field
    0      1    version, always 1
    1      1    flags: bit0 extended id, bit1 remote (RTR), bit2 error frame,
                bit3 CAN FD, bit4 bit-rate switch, bit5 error state indicator;
                bits 6-7 zero
    2      1    dlc: data length in bytes (0..8, FD 0..64); for RTR the
                requested length
    3      1    reserved, zero
    4      4    arbitration id (11 bit, or 29 bit with the extended flag or
                for error frames)
    8      4    sender id: random per bus instance, nonzero
    12     n    data: n == dlc, or 0 for RTR

Anything else on the key is counted in ``malformed_frames`` and ignored.
Own frames never travel back through Zenoh (publisher and subscriber are
REMOTE-only, which also keeps the publisher's matching status meaningful for
:meth:`ZenohBus.wait_for_peers`); with ``receive_own_messages`` a copy is queued
locally on send, as python-can's virtual bus does.  Frames carrying our own
sender id are dropped.  ``send`` uses reliable delivery with congestion control
BLOCK: it waits while the link's queue is full (zenoh closes a link blocked
for 5 s) instead of losing frames.
"""

from __future__ import annotations

import contextlib
import queue
import re
import secrets
import struct
import threading
import time
from typing import Any

import can
import zenoh
from can import CanOperationError, CanProtocol, Message

from drivers.zenoh_session import open_session, wait_for_subscribers

HEADER = struct.Struct("<BBBxII")
VERSION = 1
EXT, RTR, ERR, FD, BRS, ESI = (1 << i for i in range(6))
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
_CHANNEL_RE = re.compile(r"[A-Za-z0-9_.\-]+\Z")


def encode_frame(msg: Message, sender_id: int) -> bytes:
    """Pack ``msg`` into the wire format; ``ValueError`` if it is not a valid frame."""
    flags = ((EXT if msg.is_extended_id else 0) | (RTR if msg.is_remote_frame else 0)
             | (ERR if msg.is_error_frame else 0) | (FD if msg.is_fd else 0)
             | (BRS if msg.bitrate_switch else 0) | (ESI if msg.error_state_indicator else 0))
    data = b"" if msg.is_remote_frame else bytes(msg.data or b"")
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    if not _valid(flags, dlc, msg.arbitration_id, len(data)):
        raise ValueError(f"cannot encode CAN frame {msg!r}")
    return HEADER.pack(VERSION, flags, dlc, msg.arbitration_id, sender_id) + data


def _valid(flags: int, dlc: int, arb_id: int, n: int) -> bool:
    if flags >> 6 or (flags & (BRS | ESI) and not flags & FD) or flags & RTR and flags & FD:
        return False
    max_id = 0x1FFFFFFF if flags & (EXT | ERR) else 0x7FF
    ok_len = dlc in FD_LENGTHS if flags & FD else 0 <= dlc <= 8
    return 0 <= arb_id <= max_id and ok_len and n == (0 if flags & RTR else dlc)


def decode_frame(payload: bytes, timestamp: float, channel: str | None = None,
                 is_rx: bool = True) -> tuple[Message, int]:
    """Unpack a payload into ``(Message, sender_id)``; ``ValueError`` if malformed."""
    if len(payload) < HEADER.size:
        raise ValueError(f"short payload ({len(payload)} bytes)")
    version, flags, dlc, arb_id, sender = HEADER.unpack_from(payload)
    data = payload[HEADER.size:]
    if version != VERSION or payload[3] != 0 or not _valid(flags, dlc, arb_id, len(data)):
        raise ValueError("malformed CAN frame payload")
    msg = Message(timestamp=timestamp, arbitration_id=arb_id, is_extended_id=bool(flags & EXT),
                  is_remote_frame=bool(flags & RTR), is_error_frame=bool(flags & ERR),
                  is_fd=bool(flags & FD), bitrate_switch=bool(flags & BRS),
                  error_state_indicator=bool(flags & ESI), dlc=dlc, data=data,
                  channel=channel, is_rx=is_rx, check=False)
    return msg, sender


def _as_bool(value: Any) -> bool:
    if isinstance(value, str):  # values from a python-can config file are strings
        return value.strip().lower() in ("1", "true", "yes", "on")
    return bool(value)


class ZenohBus(can.BusABC):
    """A CAN bus whose frames travel as Zenoh puts on ``can/{channel}/frames``."""

    def __init__(self, channel: Any = "hil0", can_filters: can.typechecking.CanFilters | None = None,
                 listen: Any = (), connect: Any = (), receive_own_messages: Any = False,
                 rx_queue_size: int = 10000, allow_remote: Any = False, fd: Any = False,
                 **kwargs: Any) -> None:
        self.channel_name = str("hil0" if channel is None else channel)
        if not _CHANNEL_RE.match(self.channel_name):
            raise ValueError(f"channel {self.channel_name!r} is not a plain key-expression chunk")
        self.key_expr = f"can/{self.channel_name}/frames"
        self.receive_own_messages = _as_bool(receive_own_messages)
        self.sender_id = secrets.randbits(32) or 1
        self.dropped_frames = 0
        self.malformed_frames = 0
        # SimpleQueue (C) rather than Queue (Python, a Condition per put and get): this runs
        # for every frame on a Zenoh thread, under the interpreter lock the control loop needs.
        self._queue: queue.SimpleQueue[Message] = queue.SimpleQueue()
        self._rx_queue_size = int(rx_queue_size)
        self._lock = threading.Lock()
        self._closed = False
        self._can_protocol = CanProtocol.CAN_FD if _as_bool(fd) else CanProtocol.CAN_20
        self._session = open_session(listen, connect, allow_remote=_as_bool(allow_remote))
        try:
            self._publisher = self._session.declare_publisher(
                self.key_expr, congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE)
            self._subscriber = self._session.declare_subscriber(
                self.key_expr, self._on_sample, allowed_origin=zenoh.Locality.REMOTE)
        except Exception as exc:
            self._session.close()
            raise can.CanInitializationError(f"zenoh declarations failed: {exc}") from exc
        self.channel_info = (f"Zenoh CAN channel {self.channel_name!r} on key {self.key_expr!r} "
                             f"(listen={listen!r}, connect={connect!r})")
        super().__init__(channel=self.channel_name, can_filters=can_filters, **kwargs)

    def _enqueue(self, msg: Message) -> None:
        if 0 < self._rx_queue_size <= self._queue.qsize():  # (Queue: a size <= 0 is unbounded)
            with self._lock:  # full: drop the oldest frame to make room
                while self._queue.qsize() >= self._rx_queue_size:
                    try:
                        self._queue.get_nowait()
                    except queue.Empty:
                        break
                    self.dropped_frames += 1
        self._queue.put(msg)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a zenoh thread: must never raise.
        try:
            if self._closed:
                return
            msg, sender = decode_frame(sample.payload.to_bytes(), time.time(), self.channel_name)
        except Exception:
            with self._lock:
                self.malformed_frames += 1
            return
        if sender != self.sender_id:
            self._enqueue(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._closed:
            raise CanOperationError("Cannot receive on a shut-down ZenohBus")
        try:
            return self._queue.get(timeout=None if timeout is None else max(0.0, timeout)), False
        except queue.Empty:
            return None, False

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Publish ``msg``; ``timeout`` is unused (delivery is reliable, BLOCK)."""
        if self._closed:
            raise CanOperationError("Cannot send on a shut-down ZenohBus")
        payload = encode_frame(msg, self.sender_id)
        try:
            self._publisher.put(payload)
        except Exception as exc:
            raise CanOperationError(f"zenoh put failed: {exc}") from exc
        if self.receive_own_messages:
            self._enqueue(decode_frame(payload, time.time(), self.channel_name, is_rx=False)[0])

    def wait_for_peers(self, timeout_s: float = 5.0) -> bool:
        """True once a remote subscriber matches our publisher (first put won't be lost)."""
        if self._closed:
            return False
        return wait_for_subscribers(self._publisher, timeout_s)

    def shutdown(self) -> None:
        """Undeclare subscriber and publisher and close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        for entity in (self._subscriber, self._publisher):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self._session.close()
