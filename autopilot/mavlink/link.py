"""MAVLink 2 over UDP, several endpoints at once, with optional signing (pymavlink).

Endpoints are written as MAVProxy writes them:

    udpout:HOST:PORT   we send there from an ephemeral port (a ground station listens:
                       QGroundControl, `mavproxy.py --master=udpin:127.0.0.1:14550`, MAVSDK
                       `udpin://0.0.0.0:14550`); its replies come back to that port
    udpin:HOST:PORT    we listen there and answer whoever last sent to us from each address

Each endpoint has its own parser (pymavlink parsers keep state across datagrams) with robust
parsing on: a bad frame, a bad CRC or a refused signature is counted, never raised. With a
signing key, every incoming message must carry a valid signature, except HEARTBEAT (so a ground
station is seen, and its loss noticed, before it has the key); outgoing messages are signed.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402  (ArduPilot's dialect includes common)

log = logging.getLogger("autopilot.mavlink")

MAX_PEERS_PER_ENDPOINT = 8  # udpin: the ground stations we answer on one port
_UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT})


class EndpointError(ValueError):
    """An endpoint string is malformed or names an address off this machine's loopback rules."""


def parse_endpoint(text: str) -> tuple[str, str, int]:
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udpout", "udpin") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EndpointError(f"endpoint {text!r}: expected udpout:HOST:PORT or udpin:HOST:PORT")
    return kind, host, int(port)


def load_signing_key(path: str) -> bytes:
    """A 32-byte key from a file holding it as 64 hex digits (docs/mavlink.md: set-up)."""
    text = open(path).read().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"signing key {path}: expected 64 hex digits") from None
    if len(key) != 32:
        raise ValueError(f"signing key {path}: expected 32 bytes (64 hex digits), got {len(key)}")
    return key


@dataclass
class Counters:
    messages_rx: int = 0
    messages_tx: int = 0
    bad_frames: int = 0
    bad_signatures: int = 0
    send_errors: int = 0


@dataclass
class Received:
    msg: object
    endpoint: "Endpoint"
    address: tuple  # the UDP peer it came from


@dataclass
class Endpoint:
    text: str
    sock: socket.socket
    mav: object
    default_peer: tuple | None  # udpout: where to send
    peers: dict = field(default_factory=dict)  # udpin: address -> last heard (monotonic s)

    def destinations(self) -> list[tuple]:
        return [self.default_peer] if self.default_peer else list(self.peers)


class MavlinkLink:
    def __init__(self, endpoints: list[str], system_id: int, component_id: int, signing_key: bytes | None = None):
        self.system_id, self.component_id = system_id, component_id
        self.signing_key = signing_key
        self.counters = Counters()
        self._send_lock = threading.Lock()
        self.endpoints = [self._open(text) for text in endpoints]

    def _open(self, text: str) -> Endpoint:
        kind, host, port = parse_endpoint(text)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if kind == "udpin":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
        else:
            sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        sock.settimeout(0.05)
        mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        mav.robust_parsing = True
        if self.signing_key is not None:
            mav.signing.secret_key = self.signing_key
            mav.signing.link_id = len(getattr(self, "endpoints", ()))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = _signing_timestamp()
            mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _UNSIGNED_OK
        log.info("MAVLink endpoint %s (local %s:%d)", text, *sock.getsockname())
        return Endpoint(text, sock, mav, (host, port) if kind == "udpout" else None)

    # -- receive -----------------------------------------------------------------------------
    def receive(self, endpoint: Endpoint) -> Iterator[Received]:
        """Messages from one datagram on `endpoint` (blocks up to 50 ms)."""
        try:
            data, address = endpoint.sock.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return
        except OSError as exc:  # e.g. ECONNREFUSED from an earlier send to a closed port
            log.debug("%s: %s", endpoint.text, exc)
            return
        if endpoint.default_peer is None:
            endpoint.peers[address] = time.monotonic()
            if len(endpoint.peers) > MAX_PEERS_PER_ENDPOINT:
                del endpoint.peers[min(endpoint.peers, key=endpoint.peers.get)]
        badsig_before = endpoint.mav.signing.badsig_count + endpoint.mav.signing.reject_count
        try:
            messages = endpoint.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises a few non-MAVError types on hostile bytes
            self.counters.bad_frames += 1
            log.debug("%s: unparsable datagram: %s", endpoint.text, exc)
            return
        self.counters.bad_signatures += (endpoint.mav.signing.badsig_count + endpoint.mav.signing.reject_count
                                         - badsig_before)
        for msg in messages:
            if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.counters.bad_frames += 1
                continue
            self.counters.messages_rx += 1
            yield Received(msg, endpoint, address)

    # -- send --------------------------------------------------------------------------------
    def send(self, name: str, fields: dict, endpoint: Endpoint | None = None, address: tuple | None = None) -> None:
        """Encode message `name` (e.g. "heartbeat") and send it on one endpoint or all."""
        targets = [endpoint] if endpoint is not None else self.endpoints
        with self._send_lock:
            for ep in targets:
                try:
                    msg = getattr(ep.mav, f"{name}_encode")(**fields)
                    buf = msg.pack(ep.mav)
                except Exception as exc:  # a value out of its field's range is our bug: say which
                    self.counters.send_errors += 1
                    log.error("cannot encode %s %s: %s", name, fields, exc)
                    return
                for dest in ([address] if address is not None else ep.destinations()):
                    try:
                        ep.sock.sendto(buf, dest)
                        self.counters.messages_tx += 1
                    except OSError as exc:
                        self.counters.send_errors += 1
                        log.debug("%s: send to %s failed: %s", ep.text, dest, exc)

    def close(self) -> None:
        for ep in self.endpoints:
            ep.sock.close()


def _signing_timestamp() -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 (mavlink.io: message signing)."""
    return int((time.time() - 1420070400) * 100_000)
