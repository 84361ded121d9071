"""An attacker on the ground link: a second UDP source on loopback, with frames built by hand.

It sends from its own port to the daemon's MAVLink socket (the address the real ground station
learned from the vessel's datagrams), so the daemon sees another sender, as it would on a radio.
"""
from __future__ import annotations

import hashlib
import os
import select
import socket
import struct
import threading
import time

from autopilot.mavlink.link import mavlink as mv

GCS_IDS = (255, 190)


def now_timestamp() -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 (kept here: the rig also runs against old code)."""
    return int((time.time() - 1420070400) * 100_000)  # the ids the real ground station uses (GroundClient's defaults)


def x25(data: bytes) -> int:
    """CRC-16/MCRF4XX, MAVLink's checksum (mavlink.io: serialization)."""
    crc = 0xFFFF
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def command_long_payload(command: int, params=(0, 0, 0, 0, 0, 0, 0), target=(1, 1), confirmation=0) -> bytes:
    """COMMAND_LONG's wire payload: param1..7 (float), command (uint16), target system, component,
    confirmation (uint8); MAVLink 2 strips trailing zero bytes."""
    raw = struct.pack("<7fHBBB", *params, command, *target, confirmation)
    return raw.rstrip(b"\x00") or b"\x00"


def signed_frame(msg_id: int, payload: bytes, crc_extra: int, *, system: int, component: int, link_id: int,
                 timestamp: int, key: bytes | None, seq: int = 0) -> bytes:
    """A MAVLink 2 frame with the signed flag, byte by byte; key None: a random signature."""
    header = struct.pack("<BBBBBBB", len(payload), 0x01, 0, seq, system, component, msg_id & 0xFF) + \
        struct.pack("<H", msg_id >> 8)
    body = header + payload
    crc = x25(body + bytes([crc_extra]))
    frame = b"\xfd" + body + struct.pack("<H", crc) + bytes([link_id]) + timestamp.to_bytes(6, "little")
    signature = os.urandom(6) if key is None else hashlib.sha256(key + frame).digest()[:6]
    return frame + signature


def forged_command(command: int, params, *, key: bytes | None, timestamp: int = 2**48 - 1,
                   ids=GCS_IDS, link_id: int = 0) -> bytes:
    return signed_frame(mv.MAVLINK_MSG_ID_COMMAND_LONG, command_long_payload(command, params),
                        mv.MAVLink_command_long_message.crc_extra, system=ids[0], component=ids[1],
                        link_id=link_id, timestamp=timestamp, key=key)


class Attacker:
    """A UDP socket of its own; `mav` encodes (and parses) as a system of the attacker's choosing."""

    def __init__(self, target: tuple, system_id: int = 200, component_id: int = 190, signing_key: bytes | None = None):
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mv.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = signing_key, True
            self.mav.signing.timestamp = now_timestamp()
        self.received: list = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def send(self, name: str, **fields) -> None:
        self.send_raw(getattr(self.mav, f"{name}_encode")(**fields).pack(self.mav))

    def recv(self, types: set[str], timeout_s: float, where=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.sock], [], [], min(left, 0.1))
            if ready:
                data, _ = self.sock.recvfrom(65535)
                for msg in self.mav.parse_buffer(data) or []:
                    self.received.append(msg)
                    if msg.get_type() in types and where(msg):
                        return msg
        return None

    def count_until_quiet(self, types: set[str], quiet_s: float = 1.0) -> int:
        """How many messages of `types` arrive before none has for quiet_s."""
        n = 0
        while self.recv(types, quiet_s) is not None:
            n += 1
        return n

    def in_background(self, send, period_s: float) -> None:
        """Call send() every period_s on a thread until close()."""
        def run():
            while not self._stop.wait(period_s):
                try:
                    send()
                except OSError:
                    pass
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        self._threads.append(thread)

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.sock.close()
